"""Collision-free minimum-energy trajectories by SCP (the paper's Problem 2 and Method 2).

The planner is split by concern:

- :mod:`guidance.scp_types`: settings, targets, events, results;
- :mod:`guidance.agent_problem`: what one agent's QPs share on a time grid (prediction, lazily
  written rows, inflation) and what it avoids;
- :mod:`guidance.agent_qp`: one agent's Problem 2 as one always-feasible condensed QP (exact L1
  penalty on slack, trust region with accept/reject, lazily written norm rows, avoidance
  half-spaces in the separation metric with the radius inflated for the continuous trajectory);
- :mod:`guidance.swarm`: Method 2 for the swarm (priority SCP, exact pairwise certificate of every
  returned plan, repair, fallbacks that are certified and avoided);
- :mod:`guidance.separation`: the metric (sphere or downwash ellipsoid);
- :mod:`guidance.slots`: terminal slots inside a bin, assigned at the PSG to SCP hand-off.

:func:`plan` is Problem 2 for ``steps`` steps of ``dt``; :mod:`guidance.mpc` is Problem 3 on its
own grid with the same machinery.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from guidance.agent_problem import AgentProblem, inner_ball_polytope
from guidance.scp_types import (
    InfeasibilityEvent,
    ScpResult,
    ScpSettings,
    Target,
    as_states,
    obstacle_arrays,
    target_boxes,
)
from guidance.swarm import SwarmProblem, solve_swarm

__all__ = ["ScpSettings", "Target", "InfeasibilityEvent", "ScpResult", "inner_ball_polytope",
           "target_boxes", "obstacle_arrays", "plan", "avoid_mask"]


def avoid_mask(active: np.ndarray, inactive_policy: str) -> np.ndarray:
    """``mask[j, i]``: active agent j avoids agent i: every active i < j (priority), and every
    inactive i when inactive agents are obstacles."""
    n = active.size
    idx = np.arange(n)
    mask = (idx[None, :] < idx[:, None]) & active[None, :]
    if inactive_policy == "obstacle":
        mask |= ~active[None, :]
    return mask & active[:, None] & (idx[None, :] != idx[:, None])


def plan(
    starts: np.ndarray,
    targets: Any,
    obstacles: Any = None,
    settings: ScpSettings | None = None,
    *,
    t0: float = 0.0,
    active: np.ndarray | None = None,
) -> ScpResult:
    """Plan collision-free trajectories for N agents (Problem 2 with the loop of Method 2).

    ``starts``: (N, 3) positions at rest or (N, 6) states ``[p, v]`` (m, m/s, world frame) at time
    ``t0`` s. ``targets``: see :func:`target_boxes`. ``obstacles``: vertical bars, see
    :func:`obstacle_arrays`. ``active`` (N,) bool: inactive agents are not planned (they hold at
    their start) and, with ``settings.inactive == "obstacle"``, every active agent avoids them;
    with ``"ignore"`` they are left out. Agent index is priority (0 highest). Every trajectory
    spans ``steps * dt`` s, ends at rest, and every pair is certified on the continuous
    trajectory (or reported in a ``conflict`` event).
    """
    s = settings or ScpSettings()
    x0s = as_states(starts)
    n = x0s.shape[0]
    lo, hi = target_boxes(targets, n, s)
    bars_xy, bars_r = obstacle_arrays(obstacles, s)
    act = np.ones(n, bool) if active is None else np.asarray(active, bool).reshape(n)
    prob = AgentProblem(np.full(s.steps, s.dt), s)
    included = act | (s.inactive == "obstacle")
    sp = SwarmProblem(prob, x0s, t0, lo, hi, bars_xy, bars_r,
                      np.broadcast_to(act[:, None], (n, bars_xy.shape[0])),
                      avoid_mask(act, s.inactive), act, included, prob.T)
    res = solve_swarm(sp)
    return ScpResult(res.trajectories, res.rounds, res.converged, res.events, res.solves,
                     res.agent_solves, res.slack_agents, res.min_separation)
