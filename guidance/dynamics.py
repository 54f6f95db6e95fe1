"""Double-integrator model of one agent and its condensed prediction.

State ``x = [p (3); v (3)]`` in the world frame (m, m/s), input ``u`` = acceleration (m/s^2), held
constant over each step (zero-order hold). One step of length ``dt``::

    x[k+1] = A x[k] + B u[k],   A = [[I, dt I], [0, I]],   B = [[dt^2/2 I], [dt I]]

(``ALGORITHMS.md`` section 2: the paper's eq. (20) prints the blocks of B in the wrong order.)

The *condensed* prediction eliminates the states: with the inputs stacked per step,
``U = [u_0; ...; u_{T-1}]`` (shape ``(T, 3)``), every position and velocity is an affine function of
the initial state and ``U``. Because the three axes are decoupled and share the same coefficients,
the prediction is stored as scalar matrices acting on each axis alike::

    p_k = p_0 + t_k v_0 + Gp[k] @ U          v_k = v_0 + Gv[k] @ U

and, inside step ``k`` at a time ``tau`` in ``[0, dt_k]`` after ``t_k`` (constant acceleration)::

    p(t_k + tau) = p_k + tau v_k + tau^2/2 u_k

Steps may have different lengths (Problem 3 uses ``dt1`` inside the horizon and ``dt2`` after it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["zoh_matrices", "Prediction", "simulate"]


def zoh_matrices(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Discrete ``A`` (6, 6) and ``B`` (6, 3) of the double integrator for one step ``dt`` s."""
    if not dt > 0.0:
        raise ValueError(f"step length must be > 0 s, got {dt!r}")
    eye = np.eye(3)
    a = np.block([[eye, dt * eye], [np.zeros((3, 3)), eye]])
    b = np.vstack([0.5 * dt * dt * eye, dt * eye])
    return a, b


def simulate(x0: np.ndarray, inputs: np.ndarray, dts: np.ndarray) -> np.ndarray:
    """States ``(T+1, 6)`` from ``x0`` (6,) under ``inputs`` (T, 3) held for ``dts`` (T,) seconds.

    Plain recursion with :func:`zoh_matrices`; the reference the condensed form is tested against.
    """
    x = np.asarray(x0, dtype=float).reshape(6)
    inputs = np.asarray(inputs, dtype=float).reshape(-1, 3)
    out = [x]
    for u, dt in zip(inputs, np.asarray(dts, dtype=float)):
        a, b = zoh_matrices(float(dt))
        x = a @ x + b @ u
        out.append(x)
    return np.array(out)


@dataclass(frozen=True)
class Prediction:
    """Condensed prediction over a grid of ``T`` steps (lengths ``dts``), for ``subsamples`` points
    per step.

    Attributes (all numpy arrays, seconds and the scalar coefficients of the module docstring):

    - ``dts`` (T,): step lengths; ``times`` (T+1,): knot times relative to the start
      (``times[0] = 0``).
    - ``gp`` (T+1, T), ``gv`` (T+1, T): position and velocity rows at the knots.
    - ``taus`` (T, Q): offsets of the ``Q = subsamples + 1`` check points inside each step
      (``0, dt_k/s, ..., dt_k``); ``sub_t`` (T, Q): their times relative to the start;
      ``sub_gp`` (T, Q, T): position rows at those points (so ``p = p_0 + sub_t v_0 + sub_gp @ U``).
    """

    dts: np.ndarray
    times: np.ndarray
    gp: np.ndarray
    gv: np.ndarray
    taus: np.ndarray
    sub_t: np.ndarray
    sub_gp: np.ndarray

    @classmethod
    def build(cls, dts: np.ndarray, subsamples: int = 1) -> "Prediction":
        """Prediction for step lengths ``dts`` (T,) s, ``subsamples >= 1`` sub-intervals a step."""
        dts = np.asarray(dts, dtype=float).reshape(-1)
        if dts.size == 0 or not np.all(dts > 0.0) or not np.all(np.isfinite(dts)):
            raise ValueError("step lengths must be a non-empty array of positive numbers (s)")
        if subsamples < 1:
            raise ValueError(f"subsamples must be >= 1, got {subsamples}")
        t_count = dts.size
        times = np.concatenate([[0.0], np.cumsum(dts)])
        k = np.arange(t_count + 1)[:, None]
        m = np.arange(t_count)[None, :]
        past = m < k
        gv = np.where(past, dts[None, :], 0.0)
        # Contribution of u_m to p_k: dt_m^2/2 at the end of step m, then dt_m (t_k - t_{m+1}).
        later = times[:, None] - times[None, 1:]
        gp = np.where(past, 0.5 * dts[None, :] ** 2 + dts[None, :] * later, 0.0)
        frac = np.arange(subsamples + 1) / subsamples
        taus = dts[:, None] * frac[None, :]
        sub_t = times[:-1, None] + taus
        eye = np.eye(t_count)
        sub_gp = (
            gp[:-1, None, :]
            + taus[:, :, None] * gv[:-1, None, :]
            + 0.5 * (taus**2)[:, :, None] * eye[:, None, :]
        )
        for arr in (dts, times, gp, gv, taus, sub_t, sub_gp):
            arr.setflags(write=False)
        return cls(dts, times, gp, gv, taus, sub_t, sub_gp)

    @property
    def steps(self) -> int:
        """Number of steps ``T``."""
        return int(self.dts.size)

    def knots(self, x0: np.ndarray, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions and velocities at the ``T+1`` knots, each (T+1, 3), from ``x0`` (6,) and
        ``inputs`` (T, 3)."""
        x0 = np.asarray(x0, dtype=float)
        p = x0[:3] + self.times[:, None] * x0[3:] + self.gp @ inputs
        v = x0[3:] + self.gv @ inputs
        return p, v

    def subsample_positions(self, x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """Positions (T, Q, 3) at the check points of every step."""
        x0 = np.asarray(x0, dtype=float)
        return (
            x0[:3]
            + self.sub_t[:, :, None] * x0[3:]
            + np.einsum("kqm,ma->kqa", self.sub_gp, inputs, optimize=False)
        )
