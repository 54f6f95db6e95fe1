"""Method 2 for a swarm on one time grid: priority SCP, then certify every pair and repair.

1. **Free plans.** Every active agent is planned without avoidance (an agent at rest inside its
   target stays put). An agent without a QP solution gets a *fallback*: its previous plan when it
   starts where the agent is (MPC), else a brake to rest at ``umax``; a fallback is frozen (never
   re-planned in this call) and the others plan around it.
2. **Certify.** Every returned plan (fallbacks, holds of inactive agents and kept plans included)
   is certified against every other on the continuous trajectory, exactly
   (:func:`guidance.certificate.certify`, metric of :mod:`guidance.separation`), on the avoidance
   window (the whole plan; the MPC horizon), from the start state on; and against the bars
   (:func:`guidance.certificate.certify_bars`).
3. **Repair.** For each uncertified pair the agent of lower priority (higher index) re-plans with
   the other added to what it avoids; when that agent already avoided the other and still could not
   clear it (slack), the other re-plans around it too; a frozen agent is always the one avoided.
   The agents to re-plan go in priority order (Gauss-Seidel: each sees the plans already updated),
   each by SCP (:func:`guidance.agent_qp.solve_agent`) linearised about its current plan. Steps 2-3
   repeat up to ``max_sweeps`` rounds.
4. **What cannot be cleared** holds: both agents of a pair still uncertified brake to rest (frozen,
   a kept previous plan included; a ``conflict`` event names the pair), the agents those brakes
   conflict with re-plan once more, and any pair still uncertified then is reported.

**Symmetry is broken once, in the initial guess**: the first avoiding solve of an agent is
linearised about its previous plan (MPC; it keeps the side it chose) or its free plan, moved where it
conflicts to the right of the relative motion by the collision radius (:func:`_keep_right`). Four
agents crossing a square at once then form a roundabout; two meeting head-on pass right shoulder to
right shoulder; an agent flying at a held one passes it on its right.

**Start conflicts.** A pair that starts closer than the radius (a measured start) is reported
(``start_conflict``); its required distance ramps from the start distance to the inflated radius
over the time needed to open the gap at ``umax / 2`` (a bar: at ``umax``), and the certificate
checks that pair from then on.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from guidance.agent_problem import AgentProblem, Obstacles
from guidance.agent_qp import AgentPlan, solve_agent
from guidance.certificate import certify, certify_bars
from guidance.scp_types import InfeasibilityEvent
from guidance.separation import norm3
from guidance.trajectory import Trajectory

__all__ = ["SwarmProblem", "SwarmResult", "solve_swarm"]

log = logging.getLogger(__name__)

_SOLVE_KINDS = frozenset({"collision_slack", "unreachable_target", "room_slack",
                          "fallback_brake", "fallback_previous", "iteration_cap", "conflict"})


@dataclass(frozen=True)
class SwarmProblem:
    """One call of Method 2: states ``x0s`` (N, 6) at ``t0`` s; target boxes ``lo``, ``hi`` (N, 3);
    bars ``bars_xy`` (M, 2), ``bars_r`` (M,); ``bar_mask`` (N, M): agent j avoids bar b;
    ``avoid`` (N, N): agent j avoids agent i (priority, communication range, inactive obstacles);
    ``active`` (N,); ``included`` (N,): agents taking part in the certificate (active, and the
    inactive ones when they are obstacles); ``horizon_steps``: avoidance on the first steps only;
    ``nominal`` (N, S, 2, 3) or None: previous plans on this grid to linearise about;
    ``previous``: previous trajectories (fallbacks)."""

    prob: AgentProblem
    x0s: np.ndarray
    t0: float
    lo: np.ndarray
    hi: np.ndarray
    bars_xy: np.ndarray
    bars_r: np.ndarray
    bar_mask: np.ndarray
    avoid: np.ndarray
    active: np.ndarray
    included: np.ndarray
    horizon_steps: int
    nominal: np.ndarray | None = None
    has_nominal: np.ndarray | None = None
    previous: tuple[Trajectory | None, ...] | None = None


@dataclass(frozen=True)
class SwarmResult:
    """Trajectories (N, all from ``t0``), events, certification rounds, whether every agent
    converged and every pair is certified, QPs solved (total and (N,)), the agents whose plans
    needed slack or a fallback, and the certified closest approach (scaled metric, m)."""

    trajectories: tuple[Trajectory, ...]
    events: tuple[InfeasibilityEvent, ...]
    rounds: int
    converged: bool
    solves: int
    agent_solves: np.ndarray
    slack_agents: tuple[int, ...]
    min_separation: float = math.inf
    frozen: tuple[int, ...] = field(default=())


class _State:
    """The plans being built: per agent its trajectory, check points, inputs and status."""

    def __init__(self, sp: SwarmProblem) -> None:
        self.sp = sp
        prob = sp.prob
        n = sp.x0s.shape[0]
        self.times = sp.t0 + prob.seg_t.reshape(-1)
        self.traj: list[Trajectory] = [Trajectory.hold(sp.t0, sp.x0s[j, :3]) for j in range(n)]
        self.pts = np.repeat(sp.x0s[:, None, None, :3], prob.S, axis=1).repeat(2, axis=2)
        self.u = np.zeros((n, prob.T, 3))
        self.box_lo, self.box_hi = sp.x0s[:, :3].copy(), sp.x0s[:, :3].copy()
        self.frozen = ~sp.active.copy()
        self.bent = np.zeros(n, bool)
        self.guess: dict[int, np.ndarray] = {}
        if sp.nominal is not None:
            self.guess = {int(j): sp.nominal[j] for j in np.flatnonzero(sp.has_nominal)}
        self.plans: dict[int, AgentPlan] = {}
        self.events: dict[int, list[InfeasibilityEvent]] = {j: [] for j in range(n)}
        self.solves = np.zeros(n, dtype=int)
        self.avoid = sp.avoid.copy()
        step_on = prob.seg_step < sp.horizon_steps
        r_agent = sp.prob.settings.rcol + prob.infl_agent
        self.r_agent = np.where(step_on, r_agent, 0.0)
        self.r_bar = np.where(step_on[None], sp.bars_r[:, None] + prob.infl_bar[None], 0.0)
        self.ramp: dict[tuple[int, int], np.ndarray] = {}
        self.t_open: dict[tuple[int, int], float] = {}
        self.kept: set[int] = set()  # agents flying their previous plan (no solution now)

    def set_inputs(self, j: int, u: np.ndarray) -> None:
        sp = self.sp
        self.u[j] = u
        self.pts[j] = sp.prob.points(sp.x0s[j], u)
        self.traj[j] = Trajectory.from_inputs(sp.t0, sp.prob.pred.dts, sp.x0s[j], u)
        self._box(j)

    def _box(self, j: int) -> None:
        self.box_lo[j], self.box_hi[j] = self.pts[j].min(axis=(0, 1)), self.pts[j].max(axis=(0, 1))

    def set_trajectory(self, j: int, tr: Trajectory) -> None:
        self.traj[j] = tr
        self.pts[j] = tr.sample(self.times)[0].reshape(self.sp.prob.S, 2, 3)
        self.frozen[j] = True
        self._box(j)

    def note(self, j: int, events: list[InfeasibilityEvent]) -> None:
        self.events[j] = [e for e in self.events[j] if e.kind not in _SOLVE_KINDS] + events


def _start_conflicts(st: _State) -> None:
    """Pairs (and bars) closer than the radius at the start: reported, with an opening ramp."""
    sp, s = st.sp, st.sp.prob.settings
    p0 = sp.x0s[:, :3]
    scale = np.array([1.0, 1.0, sp.prob.zscale])
    d = np.linalg.norm((p0[:, None] - p0[None]) * scale, axis=2)
    pairs = (d < s.rcol) & (st.avoid | st.avoid.T) & np.triu(np.ones_like(st.avoid), 1)
    pairs &= sp.included[:, None] & sp.included[None]
    t_mid = sp.prob.seg_t.mean(axis=1)
    for i, j in zip(*np.nonzero(pairs)):
        gap = float(st.r_agent.max() - d[i, j])
        t_open = 2.0 * math.sqrt(2.0 * gap / s.umax)  # both halves at umax/2 relative each way
        frac = np.clip(t_mid / t_open, 0.0, 1.0)
        st.ramp[(int(i), int(j))] = d[i, j] + frac * (st.r_agent - d[i, j])
        st.t_open[(int(i), int(j))] = sp.t0 + t_open
        for a, b in ((i, j), (j, i)):
            if sp.active[a]:
                st.events[int(a)].append(InfeasibilityEvent(
                    int(a), sp.t0, "start_conflict", float(d[i, j]),
                    f"starts {d[i, j]:.3f} m from agent {b}"))
    if sp.bars_xy.shape[0]:
        db = np.linalg.norm(p0[:, None, :2] - sp.bars_xy[None], axis=2)
        for j, b in zip(*np.nonzero((db < sp.bars_r[None]) & sp.bar_mask)):
            gap = float(st.r_bar[b].max() - db[j, b])
            t_open = 2.0 * math.sqrt(gap / s.umax)
            frac = np.clip(t_mid / t_open, 0.0, 1.0)
            st.ramp[(int(j), -1 - int(b))] = db[j, b] + frac * (st.r_bar[b] - db[j, b])
            st.t_open[(int(j), -1 - int(b))] = sp.t0 + t_open
            st.events[int(j)].append(InfeasibilityEvent(
                int(j), sp.t0, "start_conflict", float(db[j, b]),
                f"starts {db[j, b]:.3f} m from bar {b}"))


def _obstacles(st: _State, j: int) -> Obstacles | None:
    """What agent j avoids now: the agents of ``avoid[j]`` and its bars whose plans come near."""
    sp, prob = st.sp, st.sp.prob
    s = prob.settings
    lo_j, hi_j = st.box_lo[j], st.box_hi[j]
    reach = float(st.r_agent.max()) + s.avoid_margin
    gap = np.maximum(0.0, np.maximum(st.box_lo - hi_j, lo_j - st.box_hi)) * [1, 1, prob.zscale]
    near = np.linalg.norm(gap, axis=1) < reach
    ids = np.flatnonzero(st.avoid[j] & near & sp.included)
    ids = ids[ids != j]
    if ids.size:  # near at the same time, not only in space
        d = norm3((st.pts[j][None] - st.pts[ids]) * [1, 1, prob.zscale])
        ids = ids[d.min(axis=(1, 2)) < reach + s.vmax * float(prob.pred.dts.max())]
    bars = np.flatnonzero(sp.bar_mask[j]) if sp.bars_xy.shape[0] else np.zeros(0, int)
    if bars.size:
        bgap = np.maximum(0.0, np.maximum(sp.bars_xy - hi_j[:2], lo_j[:2] - sp.bars_xy))
        bars = bars[np.linalg.norm(bgap, axis=1) < sp.bars_r[bars] + reach]
    if ids.size == 0 and bars.size == 0:
        return None
    radius = np.broadcast_to(st.r_agent, (ids.size, prob.S)).copy()
    for r, i in enumerate(ids):
        ramp = st.ramp.get((min(i, j), max(i, j)))
        if ramp is not None:
            radius[r] = ramp
    bar_pts = np.zeros((bars.size, prob.S, 2, 3))
    bar_pts[..., :2] = sp.bars_xy[bars][:, None, None, :]
    scale = np.vstack([np.tile([1.0, 1.0, prob.zscale], (ids.size, 1)),
                       np.tile([1.0, 1.0, 0.0], (bars.size, 1))])
    bar_radius = st.r_bar[bars].copy()
    for r, b in enumerate(bars):
        ramp = st.ramp.get((j, -1 - int(b)))
        if ramp is not None:
            bar_radius[r] = ramp
    return Obstacles(np.concatenate([st.pts[ids], bar_pts]),
                     np.concatenate([radius, bar_radius]), scale,
                     np.concatenate([ids, -1 - bars]))


def _keep_right(st: _State, pts: np.ndarray, obst: Obstacles) -> np.ndarray:
    """The initial guess of an agent: its check points ``pts`` (S, 2, 3), moved where they conflict with
    what it avoids (closer than the radius) to the right of the relative motion (of its own
    motion, against a bar; straight away when neither moves) by the radius, smoothly in time.
    Every agent keeping right of every other breaks the symmetry of head-on and crossing
    encounters the same way for all: two agents pass right shoulder to right shoulder, several
    crossing at once form a roundabout."""
    d = obst.offsets(pts)  # (M, S, 2, 3) scaled
    mid = 0.5 * (d[:, :, 0] + d[:, :, 1])
    close = (norm3(mid) < obst.radius) & (obst.radius > 0.0)
    if not close.any():
        return pts
    motion = d[:, :, 1, :2] - d[:, :, 0, :2]  # relative motion over the segment (a bar: own)
    right = np.stack([motion[..., 1], -motion[..., 0]], axis=2)
    away = mid[..., :2]
    push = np.where((np.hypot(right[..., 0], right[..., 1]) > 1e-9)[..., None], right, away)
    push = push / np.maximum(np.hypot(push[..., 0], push[..., 1]), 1e-12)[..., None]
    push = np.where((np.hypot(push[..., 0], push[..., 1]) > 0.5)[..., None], push, [1.0, 0.0])
    shift = np.sum(np.where(close[..., None], push, 0.0), axis=0)  # (S, 2)
    shift /= np.maximum(np.linalg.norm(shift, axis=1, keepdims=True), 1e-12)
    # Smooth in time: a triangle window as wide as the conflict is long (at least 2 s a side).
    t = st.sp.prob.seg_t.mean(axis=1)
    width = max(2.0, float(np.ptp(t[np.any(close, axis=0)])))
    wgt = np.clip(1.0 - np.abs(t[:, None] - t[None, :]) / width, 0.0, None)
    wgt *= np.any(close, axis=0)[None, :]
    amount = wgt @ shift / np.maximum(wgt.sum(axis=1, keepdims=True), 1e-12)
    amount *= np.clip(wgt.max(axis=1), 0.0, 1.0)[:, None]
    out = pts.copy()
    out[..., :2] += float(st.r_agent.max()) * amount[:, None, :]
    return out


def _fallback(st: _State, j: int) -> None:
    """No QP solution for agent j: its previous plan if it starts where j is, else a brake."""
    sp = st.sp
    x0 = sp.x0s[j]
    prev = None if sp.previous is None else sp.previous[j]
    if prev is not None:
        ps = prev.state(sp.t0)
        if np.linalg.norm(ps[:3] - x0[:3]) < 0.05 and np.linalg.norm(ps[3:] - x0[3:]) < 0.1:
            st.set_trajectory(j, prev)
            st.kept.add(j)
            st.note(j, [InfeasibilityEvent(j, sp.t0, "fallback_previous", 0.0,
                                           "no QP solution: previous plan kept")])
            return
    st.set_trajectory(j, Trajectory.brake(sp.t0, x0, sp.prob.settings.umax))
    st.note(j, [InfeasibilityEvent(j, sp.t0, "fallback_brake", 0.0,
                                   "no QP solution: braking to rest")])


def _solve(st: _State, j: int, avoiding: bool) -> None:
    """(Re-)plan agent j against what it avoids now; record its events."""
    sp = st.sp
    prob = sp.prob
    obst = _obstacles(st, j) if avoiding else None
    nominal = None
    if obst is not None and not st.bent[j]:  # the previous plan (keeps its side), kept right
        nominal = _keep_right(st, st.guess.pop(j, st.pts[j]), obst)
        st.bent[j] = True
    elif obst is not None:
        nominal = st.pts[j]
    before = st.plans.get(j)
    plan = solve_agent(prob, sp.x0s[j], sp.lo[j], sp.hi[j], obst, nominal,
                       st.u[j] if avoiding else None, None if before is None else before.rows)
    st.solves[j] += plan.solves
    st.plans[j] = plan
    if plan.u is None:
        _fallback(st, j)
        return
    st.set_inputs(j, plan.u)
    t_end = sp.t0 + float(prob.pred.times[-1])
    ev = []
    if plan.sigma > 1e-6:
        ev.append(InfeasibilityEvent(j, sp.t0 + float(prob.pred.times[plan.sigma_step]),
                                     "collision_slack", plan.sigma,
                                     "avoidance constraints relaxed"))
    if plan.tau > 1e-6:
        ev.append(InfeasibilityEvent(j, t_end, "unreachable_target", plan.tau,
                                     "plan ends outside its target"))
    if plan.room > 1e-6:
        ev.append(InfeasibilityEvent(j, sp.t0, "room_slack", plan.room, "room bounds relaxed"))
    if obst is not None and not plan.converged:
        ev.append(InfeasibilityEvent(j, sp.t0, "iteration_cap", 0.0,
                                     f"plan still changing after {plan.iterations} iterations"))
    st.note(j, ev)


def _conflicts(st: _State) -> tuple[list[tuple[int, int]], list[tuple[int, int]], float]:
    """Uncertified agent pairs (i < j), uncertified (agent, bar) pairs, closest approach (m)."""
    sp, s = st.sp, st.sp.prob.settings
    t_to = sp.t0 + float(sp.prob.pred.times[sp.horizon_steps])
    cert = certify(st.traj, s.rcol, s.rz, t_from=sp.t0, t_to=t_to, include=sp.included)
    pairs = []
    for i, j in cert.pairs:
        key = (int(min(i, j)), int(max(i, j)))
        if not (st.avoid[key] or st.avoid[key[::-1]]):
            if not (sp.active[key[0]] and sp.active[key[1]]):
                continue  # an inactive agent ignored by the other
        if key in st.t_open:
            late = certify([st.traj[key[0]], st.traj[key[1]]], s.rcol, s.rz,
                           t_from=min(st.t_open[key], t_to), t_to=t_to)
            if late.ok:
                continue
        pairs.append(key)
    bar_pairs = []
    for r in np.unique(sp.bars_r):
        which = np.flatnonzero(sp.bars_r == r)
        cb = certify_bars(st.traj, sp.bars_xy[which], float(r), t_from=sp.t0, t_to=t_to,
                          include=sp.active)
        for a, b in cb.pairs:
            bar = int(which[b])
            if not sp.bar_mask[a, bar]:
                continue
            t_open = st.t_open.get((int(a), -1 - bar))
            if t_open is not None and certify_bars(
                    [st.traj[a]], sp.bars_xy[bar:bar + 1], float(r),
                    t_from=min(t_open, t_to), t_to=t_to).ok:
                continue
            bar_pairs.append((int(a), bar))
    return sorted(set(pairs)), sorted(set(bar_pairs)), cert.closest_separation


def _name(k: int) -> str:
    return f"agent {k}" if k >= 0 else f"bar {-1 - k}"


def _repair_set(st: _State, pairs: list[tuple[int, int]], bar_pairs: list[tuple[int, int]]
                ) -> tuple[set[int], list[tuple[int, int]]]:
    """Who re-plans for the uncertified pairs (and what they avoid from now on), and the pairs
    that nobody can re-plan (both frozen)."""
    dirty: set[int] = set()
    stuck = []
    for i, j in pairs:
        movable = [a for a in (j, i) if not st.frozen[a]]  # the lower priority agent first
        if not movable:
            stuck.append((i, j))
            continue
        a = movable[0]
        b = i if a == j else j
        again = bool(st.avoid[a, b])
        st.avoid[a, b] = True
        dirty.add(a)
        if again and len(movable) == 2:  # it could not clear the other alone: both re-plan
            st.avoid[b, a] = True
            dirty.add(b)
    dirty |= {a for a, _ in bar_pairs if not st.frozen[a]}
    return dirty, stuck


def solve_swarm(sp: SwarmProblem, *, deadline: float | None = None) -> SwarmResult:
    """Method 2 on one grid (module docstring). ``deadline`` (``time.monotonic()`` s): no repair
    round starts after it; the pairs still uncertified then are reported (``conflict``) and their
    plans returned as they are, for the caller to certify (anytime)."""
    s = sp.prob.settings
    st = _State(sp)
    _start_conflicts(st)
    for j in np.flatnonzero(sp.active):
        x0 = sp.x0s[j]
        resting = (np.linalg.norm(x0[3:]) < 1e-9 and np.all(x0[:3] >= sp.lo[j])
                   and np.all(x0[:3] <= sp.hi[j]))
        if not resting:
            _solve(st, int(j), avoiding=False)
    rounds, closest, held = 0, math.inf, False
    stuck: list[tuple[int, int]] = []
    while True:
        pairs, bar_pairs, closest = _conflicts(st)
        remaining = pairs + [(a, -1 - b) for a, b in bar_pairs]
        if not remaining:
            break
        if deadline is not None and time.monotonic() >= deadline:
            stuck = remaining
            break
        if rounds >= s.max_sweeps:
            if held:
                stuck = remaining
                break
            held = True  # what cannot be cleared holds; the others re-plan around it once more
            for a, b in remaining:
                for who, other in ((a, b), (b, a)):
                    if who >= 0 and (not st.frozen[who] or who in st.kept):
                        st.kept.discard(who)
                        st.set_trajectory(who, Trajectory.brake(sp.t0, sp.x0s[who], s.umax))
                        st.note(who, [InfeasibilityEvent(who, sp.t0, "conflict", 0.0,
                                                         f"braking: not certified against "
                                                         f"{_name(other)}")])
            rounds -= 1
            continue
        rounds += 1
        dirty, _ = _repair_set(st, pairs, bar_pairs)
        if not dirty:
            stuck = remaining
            break
        for j in sorted(dirty):
            _solve(st, j, avoiding=True)
    # Slack on a linearised row is not a conflict: the exact certificate decides. It is reported
    # only for the agents of pairs it could not certify.
    unsafe = {x for pair in stuck for x in pair if x >= 0}
    events = [e for j in range(len(st.traj)) for e in st.events[j]
              if e.kind != "collision_slack" or j in unsafe]
    for a, b in stuck:
        for who, other in ((a, b), (b, a)):
            if who >= 0 and sp.active[who]:
                events.append(InfeasibilityEvent(who, sp.t0, "conflict", 0.0,
                                                 f"still not certified against {_name(other)}"))
    slack = sorted({j for j, p in st.plans.items() if p.u is None or max(p.tau, p.room) > 1e-6}
                   | set(int(j) for j in np.flatnonzero(st.frozen & sp.active)) | unsafe)
    converged = not stuck and all(p.converged or p.u is None for p in st.plans.values()) \
        and not any(e.kind == "iteration_cap" for e in events)
    converged = converged and not held
    return SwarmResult(tuple(st.traj), tuple(events), rounds, converged, int(st.solves.sum()),
                       st.solves.copy(), tuple(slack), closest,
                       tuple(int(j) for j in np.flatnonzero(st.frozen & sp.active)))
