"""Time-stamped trajectories with constant acceleration between samples: what the planner outputs
and what the hardware interface streams as setpoints.

A :class:`Trajectory` holds knot times ``t_0 < ... < t_{K-1}`` (s) and, at each knot, position,
velocity and acceleration (world frame, m, m/s, m/s^2). On ``[t_k, t_{k+1})`` the acceleration is
``a_k`` (constant), so position and velocity follow exactly::

    p(t) = p_k + (t - t_k) v_k + (t - t_k)^2 / 2 a_k,      v(t) = v_k + (t - t_k) a_k

Before ``t_0`` the trajectory returns its first state unchanged (it is not extrapolated backwards);
from ``t_{K-1}`` on it holds the last position at rest (velocity and acceleration zero). The planner
always ends its trajectories at rest, so this is continuous for its output.

:class:`TrajectorySet` samples many trajectories at one time into ``(N, 3)`` arrays with no Python
loop over agents (the ground station does this at 50 Hz for up to 200 agents).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["Trajectory", "TrajectorySet", "sample_many"]


class Trajectory:
    """Piecewise constant-acceleration trajectory (see the module docstring). Immutable."""

    __slots__ = ("times", "positions", "velocities", "accelerations")

    def __init__(
        self,
        times: np.ndarray,
        positions: np.ndarray,
        velocities: np.ndarray,
        accelerations: np.ndarray,
    ) -> None:
        t = np.array(times, dtype=float).reshape(-1)
        p = np.array(positions, dtype=float).reshape(-1, 3)
        v = np.array(velocities, dtype=float).reshape(-1, 3)
        a = np.array(accelerations, dtype=float).reshape(-1, 3)
        if t.size == 0:
            raise ValueError("a trajectory needs at least one knot")
        if not (p.shape[0] == v.shape[0] == a.shape[0] == t.size):
            raise ValueError(
                f"times ({t.size}), positions ({p.shape[0]}), velocities ({v.shape[0]}) and "
                f"accelerations ({a.shape[0]}) must have the same number of knots"
            )
        if not (np.isfinite(t).all() and np.isfinite(p).all() and np.isfinite(v).all()
                and np.isfinite(a).all()):
            raise ValueError("trajectory values must be finite")
        if t.size > 1 and not (t[1:] > t[:-1]).all():
            raise ValueError("knot times must be strictly increasing")
        for arr in (t, p, v, a):
            arr.setflags(write=False)
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "positions", p)
        object.__setattr__(self, "velocities", v)
        object.__setattr__(self, "accelerations", a)

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError("Trajectory is immutable")

    def __repr__(self) -> str:
        return (
            f"Trajectory({self.times.size} knots, t=[{self.t_start:.3f}, {self.t_end:.3f}] s, "
            f"end={np.round(self.positions[-1], 3).tolist()} m)"
        )

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def from_inputs(
        cls, t0: float, dts: np.ndarray, x0: np.ndarray, inputs: np.ndarray
    ) -> "Trajectory":
        """Integrate ``inputs`` (T, 3) m/s^2, each held for ``dts`` (T,) s, from state ``x0`` (6,)
        at time ``t0``. The last knot carries zero acceleration."""
        dts = np.asarray(dts, dtype=float).reshape(-1)
        inputs = np.asarray(inputs, dtype=float).reshape(-1, 3)
        if inputs.shape[0] != dts.size:
            raise ValueError("one input per step is needed")
        x0 = np.asarray(x0, dtype=float).reshape(6)
        times = t0 + np.concatenate([[0.0], np.cumsum(dts)])
        vel = np.vstack([x0[3:], x0[3:] + np.cumsum(dts[:, None] * inputs, axis=0)])
        steps = dts[:, None] * vel[:-1] + 0.5 * dts[:, None] ** 2 * inputs
        pos = np.vstack([x0[:3], x0[:3] + np.cumsum(steps, axis=0)])
        acc = np.vstack([inputs, np.zeros((1, 3))])
        return cls(times, pos, vel, acc)

    @classmethod
    def hold(cls, t0: float, position: np.ndarray) -> "Trajectory":
        """At rest at ``position`` (3,) m from ``t0`` on."""
        p = np.asarray(position, dtype=float).reshape(1, 3)
        return cls(np.array([t0]), p, np.zeros((1, 3)), np.zeros((1, 3)))

    @classmethod
    def brake(cls, t0: float, state: np.ndarray, umax: float) -> "Trajectory":
        """Stop from ``state`` (6,) with the largest allowed deceleration ``umax`` m/s^2 along
        the velocity, then hold."""
        state = np.asarray(state, dtype=float).reshape(6)
        speed = float(np.linalg.norm(state[3:]))
        if speed < 1e-12:
            return cls.hold(t0, state[:3])
        t_stop = speed / umax
        acc = -state[3:] / speed * umax
        return cls.from_inputs(t0, np.array([t_stop]), state, acc[None, :])

    # -- queries -----------------------------------------------------------------------------
    @property
    def t_start(self) -> float:
        """Time of the first knot, s."""
        return float(self.times[0])

    @property
    def t_end(self) -> float:
        """Time of the last knot, s (after it, the trajectory holds at rest)."""
        return float(self.times[-1])

    @property
    def final_position(self) -> np.ndarray:
        """Position where the trajectory comes to rest, (3,) m."""
        return self.positions[-1].copy()

    def state(self, t: float) -> np.ndarray:
        """State ``[p; v]`` (6,) at time ``t``."""
        p, v, _ = self.sample(float(t))
        return np.concatenate([p, v])

    def sample(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity, acceleration at ``t`` (s): each (3,) for a scalar ``t``, (M, 3) for
        an array of M times."""
        scalar = np.ndim(t) == 0
        tt = np.atleast_1d(np.asarray(t, dtype=float))
        k = np.searchsorted(self.times, tt, side="right") - 1
        before = k < 0
        k = np.clip(k, 0, self.times.size - 1)
        tau = np.where(before, 0.0, tt - self.times[k])[:, None]
        last = (k == self.times.size - 1)[:, None]
        a = np.where(last, 0.0, self.accelerations[k])
        v = np.where(last, 0.0, self.velocities[k] + tau * a)
        moving_p = self.positions[k] + tau * self.velocities[k] + 0.5 * tau**2 * a
        p = np.where(last, self.positions[-1], moving_p)
        # Before the first knot: the first state itself.
        if np.any(before):
            a = np.where(before[:, None], self.accelerations[0], a)
            v = np.where(before[:, None], self.velocities[0], v)
            p = np.where(before[:, None], self.positions[0], p)
        if scalar:
            return p[0], v[0], a[0]
        return p, v, a

    def until(self, t: float) -> "Trajectory":
        """This trajectory cut at ``t``: the knots before ``t`` plus a knot at ``t`` carrying the
        state there (with the acceleration of the segment that contains ``t``)."""
        keep = self.times < t
        if not np.any(keep):
            p, v, a = self.sample(t)
            return Trajectory(np.array([t]), p[None], v[None], a[None])
        p, v, a = self.sample(t)
        return Trajectory(
            np.append(self.times[keep], t),
            np.vstack([self.positions[keep], p]),
            np.vstack([self.velocities[keep], v]),
            np.vstack([self.accelerations[keep], a]),
        )

    def spliced(self, new: "Trajectory") -> "Trajectory":
        """This trajectory up to ``new.t_start``, then ``new``: what a vehicle that tracks every
        re-plan perfectly flies. The state at the junction is ``new``'s first state."""
        t = new.t_start
        keep = self.times < t
        return Trajectory(
            np.concatenate([self.times[keep], new.times]),
            np.vstack([self.positions[keep], new.positions]),
            np.vstack([self.velocities[keep], new.velocities]),
            np.vstack([self.accelerations[keep], new.accelerations]),
        )


class TrajectorySet:
    """Many trajectories packed into padded arrays, sampled together at one time.

    ``sample(t)`` returns positions, velocities and accelerations, each ``(N, 3)``, row ``i`` for
    trajectory ``i``; the same semantics as :meth:`Trajectory.sample` for every row.
    """

    def __init__(self, trajectories: Sequence[Trajectory]) -> None:
        if len(trajectories) == 0:
            raise ValueError("a trajectory set needs at least one trajectory")
        n = len(trajectories)
        kmax = max(tr.times.size for tr in trajectories)
        self._count = np.array([tr.times.size for tr in trajectories])
        self._times = np.full((n, kmax), np.inf)
        self._p = np.zeros((n, kmax, 3))
        self._v = np.zeros((n, kmax, 3))
        self._a = np.zeros((n, kmax, 3))
        for i, tr in enumerate(trajectories):
            k = tr.times.size
            self._times[i, :k] = tr.times
            self._p[i, :k] = tr.positions
            self._v[i, :k] = tr.velocities
            self._a[i, :k] = tr.accelerations
        self._rows = np.arange(n)

    def __len__(self) -> int:
        return int(self._rows.size)

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions, velocities, accelerations of every trajectory at time ``t`` s, each (N, 3)."""
        k = np.count_nonzero(self._times <= t, axis=1) - 1
        before = k < 0
        k = np.maximum(k, 0)
        last = (k == self._count - 1) & ~before
        rows = self._rows
        t_k = self._times[rows, k]
        tau = np.where(before, 0.0, t - t_k)[:, None]
        p_k, v_k, a_k = self._p[rows, k], self._v[rows, k], self._a[rows, k]
        moving = ~last[:, None]
        a = np.where(moving, a_k, 0.0)
        v = np.where(moving, v_k + tau * a, 0.0)
        p = np.where(moving, p_k + tau * v_k + 0.5 * tau**2 * a, p_k)
        return p, v, a


def sample_many(
    trajectories: Sequence[Trajectory], t: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample every trajectory at time ``t``: positions, velocities, accelerations, each (N, 3).

    Builds a :class:`TrajectorySet` each call; keep the set when sampling the same plans often.
    """
    return TrajectorySet(trajectories).sample(t)
