"""MPC-SCP (Problem 3, Method 2 of the paper): receding-horizon re-planning from measured states.

At every re-plan time ``t`` (``k0`` in the paper) each agent plans from its *measured* state to its
target, ending at rest at the final time of the current PSG iteration. The grid has
``horizon_steps`` steps of ``dt1`` (the horizon ``TH``), then steps of at most ``dt2`` up to the
final time (stretched evenly so that the grid ends exactly there). Collision avoidance is imposed
only on the horizon; agent ``j`` avoids only the agents ``i < j`` within ``rcomm`` of it at ``t``
(the paper's ``N_j``) and only the bars within ``sensing_radius`` of it (horizontal distance to the
axis). A bar once sensed stays known when ``remember_obstacles`` (bars do not move; a real vehicle
keeps its map), otherwise it is forgotten as soon as it leaves the sensing radius.

Each re-plan runs Method 2 of :mod:`guidance.swarm` (priority SCP, then an exact pairwise certificate
of every returned plan on the horizon, repaired until it holds) on the new grid, linearised about the
previous plans where there are any, so an agent keeps the side it chose to pass on. A pair found in
conflict on the horizon avoids each other even outside ``rcomm`` (the ground station certifies every
pair); an agent with no solution keeps its previous plan (when it starts where the agent is) or
brakes, and the others plan around it. The returned trajectories start at ``t``; the caller streams them until the next
re-plan (``replan_period`` later, see :meth:`MpcScp.due`). Once less than ``dt1`` is left before
the final time (an agent late because of tracking errors), plans last ``min_duration``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from guidance.agent_problem import AgentProblem
from guidance.scp import avoid_mask
from guidance.scp_types import (
    InfeasibilityEvent,
    ScpSettings,
    as_states,
    obstacle_arrays,
    target_boxes,
)
from guidance.swarm import SwarmProblem, solve_swarm
from guidance.trajectory import Trajectory

__all__ = ["MpcSettings", "MpcStep", "MpcScp", "mpc_grid", "execute"]


@dataclass(frozen=True)
class MpcSettings:
    """Receding-horizon settings (SI units)."""

    horizon_steps: int = field(default=10, metadata={"ge": 1, "le": 200,
                                                     "doc": "TH, steps of dt1"})
    dt1: float = field(default=0.2, metadata={"gt": 0.0, "le": 10.0, "unit": "s"})
    dt2: float = field(default=0.5, metadata={"gt": 0.0, "le": 10.0, "unit": "s"})
    rcomm: float = field(default=3.0, metadata={"gt": 0.0, "unit": "m",
                                                "doc": "communication radius"})
    sensing_radius: float = field(default=1.5, metadata={"gt": 0.0, "unit": "m",
                                                         "doc": "bars sensed within this"})
    replan_period: float = field(default=0.4, metadata={"gt": 0.0, "unit": "s"})
    remember_obstacles: bool = field(default=True, metadata={"doc": "keep sensed bars"})
    min_duration: float = field(default=2.0, metadata={"gt": 0.0, "unit": "s",
                                                       "doc": "shortest plan past final time"})

    def __post_init__(self) -> None:
        if self.dt2 < self.dt1:
            raise ValueError(f"dt2 ({self.dt2} s) must not be shorter than dt1 ({self.dt1} s)")
        if self.replan_period > self.horizon_steps * self.dt1:
            raise ValueError("replan_period must not exceed the horizon horizon_steps * dt1: the "
                             "vehicles would fly parts of plans that were never collision-checked")


@dataclass(frozen=True)
class MpcStep:
    """One re-plan: trajectories (index order, starting at ``time``), events, certification rounds,
    whether it converged, QPs solved, the bars each agent knew (N, M), its neighbours (N, N), the
    agents whose plan is a fallback (kept or braking), and the certified closest approach on the
    horizon (scaled metric, m)."""

    time: float
    trajectories: tuple[Trajectory, ...]
    events: tuple[InfeasibilityEvent, ...]
    iterations: int
    converged: bool
    solves: int
    sensed: np.ndarray
    neighbours: np.ndarray
    fallbacks: tuple[int, ...] = ()
    min_separation: float = math.inf


def mpc_grid(t: float, final_time: float, settings: MpcSettings) -> tuple[np.ndarray, int]:
    """Step lengths (s) from ``t`` to ``final_time`` (to ``t + min_duration`` once less than
    ``dt1`` is left) and the number of horizon steps (the first ones, of ``dt1``)."""
    s = settings
    span = final_time - t
    if span < s.dt1 - 1e-9:  # at or past the final time: stretch to stop safely
        span = s.min_duration
    n1 = min(s.horizon_steps, int(math.floor(span / s.dt1 + 1e-6)))
    if n1 == 0:  # less than one step left: one short step
        return np.array([span]), 1
    rem = span - n1 * s.dt1
    if rem < 1e-6:  # the horizon reaches the end (up to rounding of t)
        return np.full(n1, span / n1), n1
    n2 = int(math.ceil(rem / s.dt2 - 1e-9))
    if rem / n2 < 0.5 * s.dt1 and n1 > 1:
        n1 -= 1  # fold a sliver into the coarse part instead of a tiny step
        rem += s.dt1
        n2 = int(math.ceil(rem / s.dt2 - 1e-9))
    return np.concatenate([np.full(n1, s.dt1), np.full(n2, rem / n2)]), n1


class MpcScp:
    """Receding-horizon MPC-SCP for ``n_agents`` agents (index = priority, 0 highest).

    Keeps the latest plans (used to linearise the next re-plan, and as a fallback) and the bars
    each agent has sensed. Inactive agents (``active`` False: lost or landed) are not planned; with
    ``scp.inactive == "obstacle"`` they are held obstacles for the others (within ``rcomm``),
    with ``"ignore"`` they are left out.
    """

    def __init__(self, scp: ScpSettings, mpc: MpcSettings, n_agents: int) -> None:
        if n_agents < 1:
            raise ValueError("need at least one agent")
        self.scp = scp
        self.mpc = mpc
        self.n = n_agents
        self.plans: list[Trajectory | None] = [None] * n_agents
        self._sensed: np.ndarray | None = None
        self.last_time: float | None = None

    def reset(self) -> None:
        """Forget plans, sensed bars and the re-plan clock."""
        self.plans = [None] * self.n
        self._sensed = None
        self.last_time = None

    def due(self, t: float) -> bool:
        """True when a re-plan is due at time ``t`` s (never planned, or a period has passed)."""
        return self.last_time is None or t >= self.last_time + self.mpc.replan_period - 1e-9

    def replan(
        self,
        t: float,
        measured_states: np.ndarray,
        targets: Any,
        obstacles: Any = None,
        *,
        final_time: float,
        active: np.ndarray | None = None,
        deadline: float | None = None,
    ) -> MpcStep:
        """Re-plan every active agent from ``measured_states`` (N, 6) ``[p, v]`` (or (N, 3) at
        rest) at time ``t`` s to ``targets`` (see :func:`guidance.scp.target_boxes`), ending at rest
        at ``final_time`` s; ``obstacles`` are the vertical bars (see
        :func:`guidance.scp.obstacle_arrays`). Returns the new trajectories, starting at ``t``.
        ``deadline`` (``time.monotonic()`` s): see :func:`guidance.swarm.solve_swarm` (anytime)."""
        s, m = self.scp, self.mpc
        x0s = as_states(measured_states)
        if x0s.shape[0] != self.n:
            raise ValueError(f"expected {self.n} measured states, got {x0s.shape[0]}")
        n = self.n
        act = np.ones(n, bool) if active is None else np.asarray(active, bool).reshape(n)
        lo, hi = target_boxes(targets, n, s)
        bars_xy, bars_r = obstacle_arrays(obstacles, s)
        dts, n_h = mpc_grid(t, final_time, m)
        prob = AgentProblem(dts, s)

        p = x0s[:, :3]
        dist = np.linalg.norm(p[:, None] - p[None], axis=2)
        neighbours = avoid_mask(act, s.inactive) & (dist <= m.rcomm)
        if bars_xy.shape[0]:
            seen = np.linalg.norm(p[:, None, :2] - bars_xy[None], axis=2) <= m.sensing_radius
            if (m.remember_obstacles and self._sensed is not None
                    and self._sensed.shape == seen.shape):
                seen |= self._sensed
        else:
            seen = np.zeros((n, 0), bool)
        self._sensed = seen.copy()

        nominal = np.zeros((n, prob.S, 2, 3))
        has = np.zeros(n, bool)
        seg_times = (t + prob.seg_t).reshape(-1)
        for j, tr in enumerate(self.plans):
            # the previous plan is the linearisation point while it goes to this target (it
            # keeps its side); for a new target, the free plan is (a hold would be a poor one)
            same = tr is not None and bool(np.all(tr.final_position >= lo[j] - s.eps)
                                           and np.all(tr.final_position <= hi[j] + s.eps))
            if same and act[j]:
                nominal[j] = tr.sample(seg_times)[0].reshape(prob.S, 2, 3)
                has[j] = True
        sp = SwarmProblem(prob, x0s, t, lo, hi, bars_xy, bars_r, seen & act[:, None], neighbours,
                          act, act | (s.inactive == "obstacle"), n_h, nominal, has,
                          tuple(self.plans))
        res = solve_swarm(sp, deadline=deadline)
        trajs = res.trajectories
        self.plans = list(trajs)
        self.last_time = t
        return MpcStep(t, trajs, res.events, res.rounds, res.converged, res.solves, seen,
                       neighbours, res.frozen, res.min_separation)


def execute(
    mpc: MpcScp,
    starts: np.ndarray,
    targets: Any,
    obstacles: Any,
    *,
    t0: float,
    final_time: float,
    until: float | None = None,
    active: np.ndarray | None = None,
) -> tuple[list[Trajectory], list[MpcStep]]:
    """Fly the MPC loop with perfect tracking (the measured state is the planned state): re-plan
    every ``replan_period`` from ``t0`` to ``until`` (default ``final_time``) and return what each
    agent flew (the plans spliced at every re-plan) and every step. For tests, rehearsals and
    figures; on a real fleet the measured states come from motion capture."""
    states = as_states(starts)
    t = t0
    flown: list[Trajectory] | None = None
    steps: list[MpcStep] = []
    end = final_time if until is None else until
    while True:
        step = mpc.replan(t, states, targets, obstacles, final_time=final_time, active=active)
        steps.append(step)
        if flown is None:
            flown = list(step.trajectories)
        else:
            flown = [old.spliced(new) for old, new in zip(flown, step.trajectories)]
        t_next = t0 + len(steps) * mpc.mpc.replan_period  # no drift from repeated sums
        if t_next > end + 1e-9:
            break
        states = np.array([tr.state(t_next) for tr in step.trajectories])
        t = t_next
    return flown, steps

