"""Collision-free minimum-energy trajectories by SCP (the paper's Problem 2 and Method 2).

Each agent ``j`` solves a small dense QP (the *condensed* form of :mod:`guidance.dynamics`: the
accelerations ``U`` (T, 3) are the only variables)::

    minimise   sum_k dt_k ||u_k||^2
    subject to u_k in P_U (inner polytope of the ball ||u|| <= umax), k = 0..T-1
               v_k in P_V (inner polytope of the ball ||v|| <= vmax), k = 1..T-1;  v_T = 0
               p_k inside the room (shrunk, see below), k = 1..T;  p_T inside the target box
               n . (p_j(t) - p_i(t)) >= R_eff  at both ends of every segment (agents i it avoids)
               n . (p_j(t) - c)_xy  >= R_eff  at both ends of every segment (vertical bars)

**Norm bounds.** ``P_U`` and ``P_V`` are *inscribed* polytopes (:func:`inner_ball_polytope`):
every point of them satisfies the true 2-norm bound, so a QP solution does too. ``faces`` faces
per ring of azimuth times ``rings`` rings of elevation; in the horizontal plane the loss is
``cos(pi/faces)`` at worst (3.4 % for 12 faces), straight up or down there is none. The rows of a
step are written lazily: only where the true norm of a solution exceeds its bound is the step's
polytope added and the QP solved again, so the final plan meets every bound in the true 2-norm
(checked) and is never more conservative than the full polytope.

**Separation between samples.** The planner guarantees separation on the *continuous* trajectory
(constant acceleration between samples), not only at the samples. Each step is cut into
``subsamples`` segments; a pair's linearised half-space uses *one* normal ``n`` per segment,
imposed at both of its ends. ``n . d(t)`` is then a scalar quadratic whose second derivative is
bounded by the relative acceleration (``2 umax`` between agents, ``umax`` to a bar), so inside a
segment of length ``h`` it dips below its chord by at most ``a_rel h^2 / 8``. The radius is
therefore inflated: ``R_eff = Rcol + 2 umax h^2/8`` (``h = dt/subsamples``) between agents and
``R_obs + umax h^2/8`` to a bar; then ``||d(t)|| >= n . d(t) >= Rcol`` at every instant. With the
defaults (2 segments per step) and the paper's 0.5 s steps, 2 m/s^2: 15.6 mm. The room is shrunk by
``umax dt^2/8`` per axis for the same reason. The only point not covered is the start of the
plan itself (the measured state is given).

**Linearisation.** ``n`` points from the other agent (or the bar axis) to the nominal (previous
iterate) at the middle of the segment. Where the nominal itself is in a *moving* conflict, e.g.
head-on, this normal lies along the line of approach and its half-space forbids passing; there the
normal is tilted sideways, perpendicular to the nominal relative velocity, by an amount that fades
out as the nominal leaves the conflict; the side is chosen per pair (the side where the nominal
already is, the right when exactly symmetric). Any unit ``n`` gives a valid (conservative)
constraint.

**Which constraints, and the check.** Half-spaces are written for the (pair, segment) whose nominal
is within ``R_eff + avoid_margin``; pairs whose plans' bounding boxes are farther apart are not
considered at all. Every solution is checked by this module: true norms, room, target, rest at the
end, and a separation certificate against *every* pair and segment; a missed pair is added and the
QP solved again. A solver's point that violates its own rows is rejected.

**Infeasibility** never raises: a hard QP that fails (or whose solution fails the check) is
re-solved with slack (one per step on the avoidance rows, one per axis on the target box, one on
the room) at a large linear+quadratic penalty (``slack_penalty`` per metre, ten times that on
avoidance: a plan rather misses its target than closes in on another agent); if that fails too
the agent brakes at ``umax`` and holds (or keeps its previous plan in MPC). An agent that stays
stuck with slack (squeezed between two others) is restarted from nominals bent sideways around the
conflict; one that cannot enter a wide target box (its near edge lined with agents at rest) aims at
the free point of the box closest to where it got to. Every remaining case is an
:class:`InfeasibilityEvent` (agent, time, kind).

**The SCP loop (Method 2), Gauss-Seidel in priority order.** First every agent is planned without
avoidance. Then sweeps go through the agents in index order (index 0 has the highest priority).
Agent ``j`` is skipped when its current plan is certified against the current plans of the agents
it avoids (``i < j``) and its last iteration had converged; otherwise it iterates (solve,
re-linearise about the new plan) until its plan changes by at most ``eps`` (infinity norm of its
segment end points, the paper's criterion) or ``max_iters``. Gauss-Seidel (each agent sees the
plans already updated in the same sweep) rather than Jacobi (everyone sees the previous iterate):
agent ``j``'s half-spaces are built about the *actual* plans of ``i < j``, which do not change after
``j`` in that sweep, so after every sweep the whole plan is collision-free and, when every agent
converged, one sweep is enough (the next only confirms it); it is also what a decentralised swarm
does when agents broadcast in priority order. Jacobi would linearise about plans that have since
moved, needs more sweeps and can oscillate between two symmetric solutions. The loop stops after a
sweep that changed nothing (``converged`` when no agent hit ``max_iters``) or ``max_sweeps``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import qpsolvers

from guidance.dynamics import Prediction
from guidance.trajectory import Trajectory

__all__ = [
    "ScpSettings",
    "Target",
    "InfeasibilityEvent",
    "ScpResult",
    "inner_ball_polytope",
    "target_boxes",
    "obstacle_arrays",
    "plan",
    "solve_agent",
    "others_from",
    "AgentProblem",
]

log = logging.getLogger(__name__)

_TOL = 1e-6  # m: tolerance of the certificate and of the terminal/room checks
_NORM_RTOL = 1e-7  # relative tolerance of the true-norm checks


@dataclass(frozen=True)
class ScpSettings:
    """Settings of the SCP planner (Problem 2 and the loop of Method 2). SI units.

    ``plan`` uses ``steps`` steps of ``dt``; :mod:`guidance.mpc` uses its own time grid with the
    other fields. Agents avoid each other with ``rcol`` and the vertical bars with
    ``obstacle_radius`` (horizontal distance to the bar axis).
    """

    umax: float = field(default=2.0, metadata={"gt": 0.0, "le": 50.0, "unit": "m/s^2",
                                               "doc": "acceleration bound (2-norm)"})
    vmax: float = field(default=1.0, metadata={"gt": 0.0, "le": 50.0, "unit": "m/s",
                                               "doc": "velocity bound (2-norm)"})
    rcol: float = field(default=0.35, metadata={"gt": 0.0, "le": 10.0, "unit": "m",
                                                "doc": "minimum distance between agents"})
    obstacle_radius: float = field(default=0.5, metadata={"gt": 0.0, "le": 10.0, "unit": "m",
                                                          "doc": "clearance to a bar axis"})
    dt: float = field(default=0.2, metadata={"gt": 0.0, "le": 10.0, "unit": "s"})
    steps: int = field(default=40, metadata={"ge": 2, "le": 400})
    faces: int = field(default=12, metadata={"ge": 3, "le": 64,
                                             "doc": "polytope faces per ring of azimuth"})
    rings: int = field(default=4, metadata={"ge": 2, "le": 16,
                                            "doc": "polytope rings of elevation"})
    subsamples: int = field(default=2, metadata={"ge": 1, "le": 16,
                                                 "doc": "check points per step, minus one"})
    solver: str = field(default="daqp", metadata={"doc": "qpsolvers back end"})
    eps: float = field(default=0.05, metadata={"gt": 0.0, "unit": "m",
                                               "doc": "SCP convergence: plan change"})
    max_iters: int = field(default=10, metadata={"ge": 1, "le": 1000,
                                                 "doc": "cap on one agent's SCP iterations"})
    max_sweeps: int = field(default=4, metadata={"ge": 1, "le": 1000,
                                                 "doc": "cap on Gauss-Seidel sweeps"})
    room_lo: tuple[float, float, float] = field(default=(-50.0, -50.0, 0.0),
                                                metadata={"unit": "m", "length": 3})
    room_hi: tuple[float, float, float] = field(default=(50.0, 50.0, 20.0),
                                                metadata={"unit": "m", "length": 3})
    goal_tolerance: float = field(default=0.02, metadata={"gt": 0.0, "unit": "m",
                                                          "doc": "for targets given as points"})
    target_margin: float = field(default=0.1, metadata={"ge": 0.0, "unit": "m",
                                                        "doc": "keep-in margin of target boxes"})
    avoid_margin: float = field(default=0.6, metadata={"ge": 0.0, "unit": "m",
                                                       "doc": "write half-spaces within this"})
    slack_penalty: float = field(default=1e4, metadata={"gt": 0.0,
                                                        "doc": "per metre of slack"})
    inactive: Literal["obstacle", "ignore"] = field(
        default="obstacle", metadata={"doc": "inactive agents: held obstacles, or ignored"})

    def __post_init__(self) -> None:
        if self.solver not in qpsolvers.available_solvers:
            raise ValueError(
                f"solver {self.solver!r} is not available; installed: "
                + ", ".join(sorted(qpsolvers.available_solvers))
            )
        if len(self.room_lo) != 3 or len(self.room_hi) != 3:
            raise ValueError("room_lo and room_hi need 3 numbers each (m)")
        if not all(lo < hi for lo, hi in zip(self.room_lo, self.room_hi)):
            raise ValueError(f"room_lo {self.room_lo} must be below room_hi {self.room_hi}")


@dataclass(frozen=True)
class Target:
    """Where an agent must come to rest: the box ``lo <= p <= hi`` (m, world frame)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    @classmethod
    def box(cls, lo: Sequence[float], hi: Sequence[float]) -> "Target":
        """A box target (e.g. a PSG bin)."""
        lo_t = tuple(float(x) for x in lo)
        hi_t = tuple(float(x) for x in hi)
        if len(lo_t) != 3 or len(hi_t) != 3 or not all(a <= b for a, b in zip(lo_t, hi_t)):
            raise ValueError(f"target box needs lo <= hi, 3 numbers each; got {lo_t}, {hi_t}")
        return cls(lo_t, hi_t)  # type: ignore[arg-type]

    @classmethod
    def point(cls, p: Sequence[float], tolerance: float) -> "Target":
        """A point ``p`` reached within ``tolerance`` m (2-norm): the inscribed cube is used."""
        if not tolerance > 0.0:
            raise ValueError(f"tolerance must be > 0 m, got {tolerance!r}")
        half = tolerance / math.sqrt(3.0)
        p_arr = np.asarray(p, dtype=float).reshape(3)
        return cls(tuple(p_arr - half), tuple(p_arr + half))  # type: ignore[arg-type]


@dataclass(frozen=True)
class InfeasibilityEvent:
    """Something the planner could not do as asked, and what it did instead.

    ``kind`` is one of: ``start_conflict`` (the agent starts closer than the radius to an agent it
    must avoid or to a bar), ``collision_slack`` (an avoidance constraint needed slack; ``time`` is
    the first step that needed it, ``amount`` the largest slack in m), ``unreachable_target`` (the
    plan ends outside its target; ``amount`` m), ``room_slack``, ``target_outside_room`` (the target
    was clipped to the room), ``fallback_brake`` / ``fallback_previous`` (no QP solution: the agent
    brakes and holds / keeps its previous plan), ``iteration_cap`` (the agent's plan still changed
    by more than ``eps`` when the sweeps ran out; the plan is still collision-checked).
    """

    agent: int
    time: float
    kind: str
    amount: float = 0.0
    detail: str = ""


@dataclass(frozen=True)
class ScpResult:
    """Output of :func:`plan`: one trajectory per agent (index order, all starting at ``t0`` and
    ending at rest), ``iterations`` = Gauss-Seidel sweeps run (the last one only confirms when
    ``converged``), whether the loop converged, the infeasibility events, and counters
    (``solves``: QPs solved; ``agent_solves`` (N,); ``slack_agents``: agents whose final plan
    needed slack or a fallback)."""

    trajectories: tuple[Trajectory, ...]
    iterations: int
    converged: bool
    events: tuple[InfeasibilityEvent, ...]
    solves: int = 0
    agent_solves: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    slack_agents: tuple[int, ...] = ()


# ---------------------------------------------------------------------------------------------
# Geometry
# ---------------------------------------------------------------------------------------------
def inner_ball_polytope(faces: int, rings: int) -> tuple[np.ndarray, np.ndarray]:
    """Polytope ``{x : normals @ x <= offsets}`` inscribed in the unit ball (every point of it
    has ``||x|| <= 1``), with ``faces * rings`` faces. Returns unit normals (F, 3) and offsets (F,).

    Construction: in the plane (rho, z), with ``rho`` the gauge of the regular ``faces``-gon
    ``max_i a_i . x_xy``, a polygon with its ``rings + 1`` vertices on the ellipse
    ``(rho/cos(pi/faces))^2 + z^2 = 1`` (from the south to the north pole); each of its ``rings``
    edges gives ``faces`` faces, one per azimuth ``a_i``. Since ``||x_xy|| <= rho/cos(pi/faces)``,
    every point is inside the unit ball; the horizontal polygon touches the circle at its corners.
    """
    if faces < 3 or rings < 2:
        raise ValueError("need at least 3 faces per ring and 2 rings")
    c = math.cos(math.pi / faces)
    psi = -math.pi / 2 + np.arange(rings + 1) * math.pi / rings
    verts = np.stack([c * np.cos(psi), np.sin(psi)], axis=1)
    verts[0] = (0.0, -1.0)
    verts[-1] = (0.0, 1.0)
    edge = verts[1:] - verts[:-1]
    nrm2 = np.stack([edge[:, 1], -edge[:, 0]], axis=1)  # outward (rho >= 0 side)
    nrm2 /= np.linalg.norm(nrm2, axis=1, keepdims=True)
    off2 = np.einsum("ij,ij->i", nrm2, verts[:-1])
    phi = 2.0 * math.pi * np.arange(faces) / faces
    az = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    normals = np.concatenate(
        [
            np.concatenate([alpha * az, np.full((faces, 1), beta)], axis=1)
            for alpha, beta in nrm2
        ]
    )
    offsets = np.repeat(off2, faces)
    scale = np.linalg.norm(normals, axis=1)
    return normals / scale[:, None], offsets / scale


def target_boxes(
    targets: Any, n: int, settings: ScpSettings
) -> tuple[np.ndarray, np.ndarray]:
    """Target boxes ``lo``, ``hi`` (each (n, 3) m) from: a sequence of :class:`Target`; an (n, 3)
    array of points (reached within ``settings.goal_tolerance``); an (n, 2, 3) array of boxes; or a
    pair ``(lo (n, 3), hi (n, 3))``. Boxes wider than ``2 target_margin`` are shrunk by it."""
    if isinstance(targets, tuple) and len(targets) == 2 and np.ndim(targets[0]) == 2:
        lo, hi = (np.asarray(x, dtype=float) for x in targets)
        shrink = True
    elif isinstance(targets, Sequence) and len(targets) > 0 and isinstance(targets[0], Target):
        lo = np.array([t.lo for t in targets], dtype=float)
        hi = np.array([t.hi for t in targets], dtype=float)
        shrink = True
    else:
        arr = np.asarray(targets, dtype=float)
        if arr.shape == (n, 3):
            half = settings.goal_tolerance / math.sqrt(3.0)
            lo, hi = arr - half, arr + half
            shrink = False
        elif arr.shape == (n, 2, 3):
            lo, hi = arr[:, 0], arr[:, 1]
            shrink = True
        else:
            raise ValueError(f"targets: expected {n} targets as points (n,3) or boxes (n,2,3), "
                             f"got shape {arr.shape}")
    if lo.shape != (n, 3) or hi.shape != (n, 3):
        raise ValueError(f"targets: expected {n} boxes, got lo {lo.shape}, hi {hi.shape}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
        raise ValueError("targets: every box needs finite lo <= hi")
    if shrink and settings.target_margin > 0.0:
        m = settings.target_margin
        wide = (hi - lo) > 2.0 * m
        lo = np.where(wide, lo + m, lo)
        hi = np.where(wide, hi - m, hi)
    return lo.copy(), hi.copy()


def obstacle_arrays(obstacles: Any, settings: ScpSettings) -> tuple[np.ndarray, np.ndarray]:
    """Vertical bars as axes ``xy`` (M, 2) m and clearance radii (M,) m, from ``None``, an (M, 2)
    array of axes (radius ``settings.obstacle_radius``) or an (M, 3) array ``[x, y, radius]``."""
    if obstacles is None:
        return np.zeros((0, 2)), np.zeros(0)
    arr = np.asarray(obstacles, dtype=float)
    if arr.size == 0:
        return np.zeros((0, 2)), np.zeros(0)
    if arr.ndim != 2 or arr.shape[1] not in (2, 3):
        raise ValueError(f"obstacles: expected (M, 2) axes or (M, 3) [x, y, r], got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("obstacles must be finite")
    if arr.shape[1] == 3:
        if not np.all(arr[:, 2] > 0.0):
            raise ValueError("obstacle radii must be > 0 m")
        return arr[:, :2].copy(), arr[:, 2].copy()
    return arr.copy(), np.full(arr.shape[0], settings.obstacle_radius)


# ---------------------------------------------------------------------------------------------
# One agent's QP
# ---------------------------------------------------------------------------------------------
class AgentProblem:
    """The parts of Problem 2 that depend only on the time grid, built once per grid and shared
    by every agent: condensed prediction, norm-polytope rows, room rows, terminal rows."""

    def __init__(self, dts: np.ndarray, settings: ScpSettings) -> None:
        s = settings
        self.settings = s
        self.pred = pred = Prediction.build(dts, s.subsamples)
        t_count = pred.steps
        self.T = t_count
        self.Q = 2  # check points per segment: its two ends
        self.S = t_count * s.subsamples  # segments (sub-steps), each with its own normal
        nrm, off = inner_ball_polytope(s.faces, s.rings)
        f_count = nrm.shape[0]
        n_var = 3 * t_count
        self.n_var = n_var
        # Acceleration rows: block diagonal.
        self.nrm = nrm
        g_acc = np.zeros((t_count, f_count, t_count, 3))
        idx = np.arange(t_count)
        g_acc[idx, :, idx, :] = nrm[None]
        self.g_acc3 = g_acc.reshape(t_count, f_count, n_var)
        self.h_acc3 = np.broadcast_to(off * s.umax, (t_count, f_count)).copy()
        # Velocity rows for k = 1..T-1 (v_T = 0 is an equality); rhs vmax*off - nrm @ v0.
        gv = pred.gv[1:t_count]
        self.g_vel3 = (gv[:, None, :, None] * nrm[None, :, None, :]).reshape(
            t_count - 1, f_count, n_var)
        self.h_vel3 = np.broadcast_to(off * s.vmax, (t_count - 1, f_count)).copy()
        # Position rows p_k[a] for k = 1..T: (T*3, n_var), row (k-1)*3 + a.
        eye3 = np.eye(3)
        self.g_pos = (pred.gp[1:, None, :, None] * eye3[None, :, None, :]).reshape(
            3 * t_count, n_var)
        self.pos_t = np.repeat(pred.times[1:], 3)
        self.a_eq = (pred.gv[t_count][None, :, None] * eye3[:, None, :]).reshape(3, n_var)
        # Continuous-time margins (module docstring).
        h_sub = pred.dts / s.subsamples
        self.seg_step = np.repeat(np.arange(t_count), s.subsamples)  # (S,) step of a segment
        self.infl_agent = (2.0 * s.umax * h_sub**2 / 8.0)[self.seg_step]  # (S,)
        self.infl_bar = (s.umax * h_sub**2 / 8.0)[self.seg_step]
        widest = np.maximum(np.append(pred.dts, 0.0), np.insert(pred.dts, 0, 0.0))[1:]
        shrink = np.repeat(s.umax * widest**2 / 8.0, 3)  # per position row (k = 1..T)
        lo = np.tile(np.asarray(s.room_lo, float), t_count) + shrink
        hi = np.tile(np.asarray(s.room_hi, float), t_count) - shrink
        self.room_lo, self.room_hi = lo, hi
        self.end_lo, self.end_hi = lo[-3:].copy(), hi[-3:].copy()
        self.cost = np.repeat(pred.dts / pred.dts.mean(), 3)
        self.p_mat = np.diag(self.cost)
        self.q_vec = np.zeros(n_var)
        # Avoidance row template: row for (segment, end) is -(seg_gp[seg, end] kron n).
        self.seg_gp = np.stack([pred.sub_gp[:, :-1], pred.sub_gp[:, 1:]], axis=2).reshape(
            self.S, 2, t_count)
        self.seg_t = np.stack([pred.sub_t[:, :-1], pred.sub_t[:, 1:]], axis=2).reshape(self.S, 2)
        skip = np.zeros((self.S, self.Q), dtype=bool)
        skip[0, 0] = True  # the start itself is fixed
        self.skip = skip

    # -- helpers on one agent -------------------------------------------------------------
    def knots(self, x0: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Knot positions and velocities (T+1, 3)."""
        return self.pred.knots(x0, u)

    def points(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Positions at the two ends of every segment (S, 2, 3)."""
        sub = self.pred.subsample_positions(x0, u)  # (T, s+1, 3)
        return np.stack([sub[:, :-1], sub[:, 1:]], axis=2).reshape(self.S, 2, 3)

    def hold_points(self, position: np.ndarray) -> np.ndarray:
        """Check points of an agent at rest at ``position``."""
        return np.broadcast_to(np.asarray(position, float), (self.S, self.Q, 3)).copy()


@dataclass
class _Others:
    """Everything agent ``j`` must avoid, as check points: ``pts`` (M, T, Q, 3); ``radius``
    (M, T) inflated radius per step; ``horizontal`` (M,) bars (distance in x-y only); ``active``
    (M, T) which steps carry constraints (horizon); ``label`` (M,) agent index or -1-bar."""

    pts: np.ndarray
    radius: np.ndarray
    horizontal: np.ndarray
    active: np.ndarray
    label: np.ndarray


def others_from(
    prob: AgentProblem,
    t0: float,
    trajectories: Sequence[Trajectory] = (),
    bars_xy: np.ndarray | None = None,
    bars_r: np.ndarray | None = None,
) -> _Others:
    """What one agent must avoid on ``prob``'s grid starting at ``t0``: the given agents'
    trajectories (radius ``rcol``) and the bars (axes (M, 2), radii (M,)), on every step."""
    s = prob.settings
    times = (t0 + prob.seg_t).reshape(-1)
    parts = [tr.sample(times)[0].reshape(prob.S, 2, 3) for tr in trajectories]
    pts = [np.array(parts).reshape(len(parts), prob.S, 2, 3)]
    radius = [np.broadcast_to(s.rcol + prob.infl_agent, (len(parts), prob.S))]
    horiz = [np.zeros(len(parts), bool)]
    labels = [np.arange(len(parts))]
    if bars_xy is not None and len(bars_xy):
        bars_xy = np.asarray(bars_xy, float).reshape(-1, 2)
        r = np.full(len(bars_xy), s.obstacle_radius) if bars_r is None else np.asarray(bars_r)
        b = np.zeros((len(bars_xy), prob.S, 2, 3))
        b[..., :2] = bars_xy[:, None, None, :]
        pts.append(b)
        radius.append(r[:, None] + prob.infl_bar[None, :])
        horiz.append(np.ones(len(bars_xy), bool))
        labels.append(-1 - np.arange(len(bars_xy)))
    m = sum(x.shape[0] for x in pts)
    return _Others(np.concatenate(pts), np.concatenate(radius).astype(float),
                   np.concatenate(horiz), np.ones((m, prob.S), bool), np.concatenate(labels))


def _relative(own: np.ndarray, others: _Others) -> np.ndarray:
    d = own[None] - others.pts
    if np.any(others.horizontal):
        d[others.horizontal, ..., 2] = 0.0
    return d


def _normals(d: np.ndarray, others: _Others, conflict_pad: np.ndarray, salt: int) -> np.ndarray:
    """Unit normals (M, S, 3) from nominal relative segment ends ``d`` (M, S, 2, 3) (module
    docstring: radial, tilted sideways where the nominal is in a moving conflict)."""
    centre = 0.5 * (d[:, :, 0] + d[:, :, 1])
    dist = np.sqrt(np.einsum("msi,msi->ms", centre, centre))
    conflict = dist < conflict_pad
    n = centre.copy()
    rows = np.nonzero(conflict.any(axis=1))[0]
    if rows.size:
        c_r, d_r, pad_r = centre[rows], d[rows], conflict_pad[rows]
        w = d_r[:, :, 1, :2] - d_r[:, :, 0, :2]
        wn = np.sqrt(np.einsum("msi,msi->ms", w, w))
        perp = np.stack([w[..., 1], -w[..., 0]], axis=2) / np.maximum(wn, 1e-12)[..., None]
        # The tilt fades out as the nominal leaves the conflict (normals vary continuously) and
        # when the pair hardly moves relative to each other (no head-on to break: push apart).
        weight = (np.clip(1.0 - dist[rows] / pad_r, 0.0, 1.0)
                  * np.clip(wn / (0.5 * pad_r), 0.0, 1.0))
        along = np.einsum("msj,msj->ms", c_r[..., :2], perp)
        side = np.sign(np.sum(weight * along, axis=1))
        side[side == 0.0] = 1.0
        n[rows, :, :2] += (side[:, None] * weight * pad_r)[..., None] * perp
    norm = np.sqrt(np.einsum("msi,msi->ms", n, n))
    tiny = norm < 1e-9
    if np.any(tiny):
        ang = 2.399963 * (salt + np.nonzero(tiny)[0])  # golden angle: any fixed side
        n[tiny] = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1)
        norm[tiny] = 1.0
    return n / norm[..., None]


def _certify(own: np.ndarray, others: _Others, normals: np.ndarray, use_given: np.ndarray,
             skip: np.ndarray) -> np.ndarray:
    """Shortfall (M, S) of the separation certificate (> 0 means not certified), m: the larger of
    the bounds given by the segment's own radial normal and by ``normals`` where ``use_given``."""
    d = _relative(own, others)
    centre = 0.5 * (d[:, :, 0] + d[:, :, 1])
    cn = np.sqrt(np.einsum("msi,msi->ms", centre, centre))
    own_n = centre / np.maximum(cn, 1e-12)[..., None]
    proj = np.einsum("msqj,msj->msq", d, own_n)
    proj[:, skip] = np.inf
    worst = proj.min(axis=2)
    if np.any(use_given):
        # Either normal certifies the segment (any unit normal gives a valid bound).
        given = np.einsum("msqj,msj->msq", d, normals)
        given[:, skip] = np.inf
        worst = np.where(use_given, np.maximum(worst, given.min(axis=2)), worst)
    short = others.radius - worst
    return np.where(others.active, short, -np.inf)


@dataclass
class _AgentOutcome:
    u: np.ndarray
    events: list[InfeasibilityEvent]
    solves: int
    slack: bool
    normals: np.ndarray | None = None
    selected: np.ndarray | None = None
    norm_steps: tuple[np.ndarray, ...] | None = None
    avoid_active: bool = True


def _qp(prob: AgentProblem, p_mat: np.ndarray, q_vec: np.ndarray, g: np.ndarray, h: np.ndarray,
        a: np.ndarray, b: np.ndarray, init: np.ndarray | None) -> np.ndarray | None:
    s = prob.settings
    opts: dict[str, Any] = {}
    if s.solver == "osqp":
        import scipy.sparse as sp  # OSQP takes sparse matrices; convert once here

        opts = dict(eps_abs=1e-7, eps_rel=1e-7, max_iter=100000, polishing=True,
                    polish_refine_iter=10, raise_error=False)
        p_mat, g, a = sp.csc_matrix(p_mat), sp.csc_matrix(g), sp.csc_matrix(a)
    elif s.solver == "clarabel":
        opts = dict(tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    problem = qpsolvers.Problem(p_mat, q_vec, g, h, a, b)
    try:
        sol = qpsolvers.solve_problem(problem, solver=s.solver, initvals=init, **opts)
    except Exception as exc:  # noqa: BLE001 - a solver failure is an infeasibility, not a crash
        log.debug("QP solver %s raised %s", s.solver, exc)
        return None
    if not sol.found or sol.x is None or not np.all(np.isfinite(sol.x)):
        return None
    return np.asarray(sol.x, dtype=float)


def _check_basic(prob: AgentProblem, x0: np.ndarray, u: np.ndarray, lo: np.ndarray,
                 hi: np.ndarray, soft: bool) -> bool:
    """Rest at the end and the terminal box of a solution (slack allowed on the target when
    ``soft``). The norm bounds and the room are checked by the caller."""
    p, v = prob.knots(x0, u)
    if np.any(np.abs(v[-1]) > 1e-6):
        return False
    if soft:
        return True
    return bool(np.all(p[-1] <= hi + _TOL) and np.all(p[-1] >= lo - _TOL))


def solve_agent(
    prob: AgentProblem,
    x0: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    others: _Others | None = None,
    nominal: np.ndarray | None = None,
    *,
    agent: int = 0,
    t0: float = 0.0,
    init: np.ndarray | None = None,
    previous: Trajectory | None = None,
    norm_steps: tuple[np.ndarray, ...] | None = None,
    margin: float | None = None,
) -> _AgentOutcome:
    """Solve Problem 2 for one agent from state ``x0`` (6,) into the box ``lo``..``hi`` (3,),
    avoiding ``others`` linearised about ``nominal`` check points (T, Q, 3). Never raises for an
    infeasible problem: see the module docstring. ``u`` of the outcome is (T, 3) m/s^2.

    Rows are generated lazily: the polytope rows of a step's acceleration or velocity are added
    when the true norm there exceeds its bound (``norm_steps`` seeds them, e.g. from the previous
    solve), avoidance rows when the certificate fails; the QP is re-solved until the solution
    meets every bound in true norm and every certificate, so the rows left out are exactly the ones
    the solution satisfies anyway.
    """
    s = prob.settings
    t_count, n_var = prob.T, prob.n_var
    x0 = np.asarray(x0, dtype=float)
    p0, v0 = x0[:3], x0[3:]
    events: list[InfeasibilityEvent] = []
    # Room rows (one per knot, axis and side) are written lazily like the norm rows.
    base = np.tile(p0, t_count) + prob.pos_t * np.tile(v0, t_count)
    hi_room = prob.room_hi - base
    lo_room = base - prob.room_lo
    end_lo = np.maximum(lo, prob.end_lo)
    end_hi = np.minimum(hi, prob.end_hi)
    if np.any(end_lo > end_hi):
        mid = np.clip((lo + hi) / 2.0, prob.end_lo, prob.end_hi)
        bad = end_lo > end_hi
        end_lo = np.where(bad, mid, end_lo)
        end_hi = np.where(bad, mid, end_hi)
        events.append(InfeasibilityEvent(agent, t0 + float(prob.pred.times[-1]),
                                         "target_outside_room", 0.0, "target clipped to room"))
    g_end = prob.g_pos[-3:]
    base_t = base[-3:]
    g_fixed = np.vstack([g_end, -g_end])
    h_fixed = np.concatenate([end_hi - base_t, base_t - end_lo])
    h_vel_all = prob.h_vel3 - np.einsum("fa,a->f", prob.nrm, v0)[None, :]
    a_eq, b_eq = prob.a_eq, -v0

    m_count = 0 if others is None else others.pts.shape[0]
    if m_count:
        if nominal is None:
            nominal = prob.hold_points(p0)
        d_nom = _relative(nominal, others)
        normals = _normals(d_nom, others, others.radius, agent)
        pad = s.avoid_margin if margin is None else margin
        near = (np.einsum("msqi,msqi->msq", d_nom, d_nom).min(axis=2)
                < (others.radius + pad) ** 2)
        selected = near & others.active
    else:
        normals = np.zeros((0, prob.S, 3))
        selected = np.zeros((0, prob.S), dtype=bool)

    def avoid_rows(sel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        mi, ki = np.nonzero(sel)
        if mi.size == 0:
            return np.zeros((0, n_var)), np.zeros(0), np.zeros(0, dtype=int)
        n = normals[mi, ki]  # (P, 3)
        sg = prob.seg_gp[ki]  # (P, 2, T)
        rows = -(sg[..., None] * n[:, None, None, :]).reshape(mi.size * prob.Q, n_var)
        const = p0[None, None] + prob.seg_t[ki][..., None] * v0[None, None]
        hvec = (np.einsum("pqj,pj->pq", const - others.pts[mi, ki], n)
                - others.radius[mi, ki][:, None]).reshape(-1)
        keep = ~prob.skip[ki].reshape(-1)
        interval = np.repeat(prob.seg_step[ki], prob.Q)
        return rows[keep], hvec[keep], interval[keep]

    if norm_steps is None:
        acc0 = np.zeros(t_count, bool)
        vel0 = np.zeros(t_count - 1, bool)
        rhi0 = np.zeros(3 * t_count, bool)
        rlo0 = np.zeros(3 * t_count, bool)
    else:
        acc0, vel0, rhi0, rlo0 = (np.array(x, bool) for x in norm_steps)
    solves = 0
    for soft in (False, True):
        sel = selected.copy()
        acc_on, vel_on, rhi_on, rlo_on = acc0.copy(), vel0.copy(), rhi0.copy(), rlo0.copy()
        x = None
        for _round in range(12):
            g_av, h_av, k_av = avoid_rows(sel)
            g_room = np.vstack([prob.g_pos[rhi_on], -prob.g_pos[rlo_on]])
            h_room = np.concatenate([hi_room[rhi_on], lo_room[rlo_on]])
            n_room = h_room.size
            g_acc = prob.g_acc3[acc_on].reshape(-1, n_var)
            h_acc = prob.h_acc3[acc_on].reshape(-1)
            g_vel = prob.g_vel3[vel_on].reshape(-1, n_var)
            h_vel = h_vel_all[vel_on].reshape(-1)
            g = np.vstack([g_fixed, g_room, g_acc, g_vel, g_av])
            h = np.concatenate([h_fixed, h_room, h_acc, h_vel, h_av])
            if not soft:
                x = _qp(prob, prob.p_mat, prob.q_vec, g, h, a_eq, b_eq, init)
                solves += 1
                if x is None:
                    break
                u = x.reshape(t_count, 3)
            else:
                # Extra variables: sigma (T) on avoidance, tau (3) on the target box, r on the room.
                n_s = t_count + 3 + 1
                rho = s.slack_penalty
                g_sl = np.zeros((g.shape[0], n_s))
                g_sl[0:3, t_count:t_count + 3] = -np.eye(3)
                g_sl[3:6, t_count:t_count + 3] = -np.eye(3)
                g_sl[6:6 + n_room, t_count + 3] = -1.0
                off = g.shape[0] - k_av.size
                g_sl[off + np.arange(k_av.size), k_av] = -1.0
                g_soft = np.vstack([np.hstack([g, g_sl]),
                                    np.hstack([np.zeros((n_s, n_var)), -np.eye(n_s)])])
                h_soft = np.concatenate([h, np.zeros(n_s)])
                pm = np.zeros((n_var + n_s, n_var + n_s))
                pm[:n_var, :n_var] = prob.p_mat
                # Safety first: avoidance slack costs ten times more than missing the target.
                weights = np.concatenate([np.full(t_count, 10.0 * rho), np.full(4, rho)])
                pm[n_var:, n_var:] = np.diag(weights)
                qv = np.concatenate([prob.q_vec, weights])
                aq = np.hstack([a_eq, np.zeros((3, n_s))])
                ini = None if init is None else np.concatenate([init, np.zeros(n_s)])
                x = _qp(prob, pm, qv, g_soft, h_soft, aq, b_eq, ini)
                solves += 1
                if x is None:
                    break
                u = x[:n_var].reshape(t_count, 3)
                slack = x[n_var:]
            # Bounds in true norms; add the polytope rows where they are exceeded.
            p_k, v = prob.knots(x0, u)
            pos = p_k[1:].reshape(-1)
            room_slack = slack[-1] if soft else 0.0
            hi_bad = pos > prob.room_hi + room_slack + _TOL
            lo_bad = pos < prob.room_lo - room_slack - _TOL
            if np.any(hi_bad & rhi_on) or np.any(lo_bad & rlo_on):
                x = None  # the solver's point violates its own rows
                break
            acc_bad = np.linalg.norm(u, axis=1) > s.umax * (1 + _NORM_RTOL)
            vel_bad = np.linalg.norm(v[1:-1], axis=1) > s.vmax * (1 + _NORM_RTOL)
            acc_bad_new = acc_bad & ~acc_on
            vel_bad_new = vel_bad & ~vel_on
            if np.any(acc_bad & acc_on) or np.any(vel_bad & vel_on):
                x = None  # the solver's point violates its own rows
                break
            added = bool(np.any(acc_bad_new) or np.any(vel_bad_new) or np.any(hi_bad)
                         or np.any(lo_bad))
            acc_on |= acc_bad_new
            vel_on |= vel_bad_new
            rhi_on |= hi_bad
            rlo_on |= lo_bad
            if not _check_basic(prob, x0, u, end_lo, end_hi, soft):
                x = None
                break
            if m_count:
                own = prob.points(x0, u)
                short = _certify(own, others, normals, sel, prob.skip)
                missed = (short > _TOL) & ~sel
                if not soft and np.any((short > _TOL) & sel):
                    x = None
                    break
                if np.any(missed):
                    sel |= missed
                    added = True
            if not added:
                break
        else:
            x = None
        if x is None:
            continue
        steps_used = (acc_on, vel_on, rhi_on, rlo_on)
        if not soft:
            # No avoidance row binds: the plan is the optimum without avoidance, and certified,
            # so it is also the optimum of the non-convex problem (no SCP iteration needed).
            binding = bool(h_av.size) and bool(np.any(h_av - g_av @ x < 1e-7))
            return _AgentOutcome(u, events, solves, False, normals, sel, steps_used, binding)
        sig, tau, room = slack[:t_count], slack[t_count:t_count + 3], slack[-1]
        if np.any(sig > _TOL):
            k_first = int(np.argmax(sig > _TOL))
            events.append(InfeasibilityEvent(
                agent, t0 + float(prob.pred.times[k_first]), "collision_slack",
                float(sig.max()), "avoidance constraints relaxed"))
        if np.any(tau > _TOL):
            events.append(InfeasibilityEvent(
                agent, t0 + float(prob.pred.times[-1]), "unreachable_target",
                float(np.linalg.norm(tau)), "plan ends outside its target"))
        if room > _TOL:
            events.append(InfeasibilityEvent(agent, t0, "room_slack", float(room),
                                             "room bounds relaxed"))
        if not (np.any(sig > _TOL) or np.any(tau > _TOL) or room > _TOL):
            # The hard attempt failed for numerical reasons only.
            return _AgentOutcome(u, events, solves, False, normals, sel, steps_used)
        for ev in events:
            log.debug("SCP agent %d at t=%.2f s: %s (%.3g)", ev.agent, ev.time, ev.kind,
                      ev.amount)
        return _AgentOutcome(u, events, solves, True, normals, sel, steps_used)
    # No QP solution at all: brake (or keep the previous plan when it starts where we are).
    if previous is not None:
        ps = previous.state(t0)
        if np.linalg.norm(ps[:3] - p0) < 0.05 and np.linalg.norm(ps[3:] - v0) < 0.1:
            events.append(InfeasibilityEvent(agent, t0, "fallback_previous", 0.0,
                                             "no QP solution: previous plan kept"))
            log.debug("SCP agent %d at t=%.2f s: no QP solution, previous plan kept", agent, t0)
            return _AgentOutcome(_resample_inputs(prob, previous, t0), events, solves, True)
    events.append(InfeasibilityEvent(agent, t0, "fallback_brake", 0.0,
                                     "no QP solution: braking to rest"))
    log.debug("SCP agent %d at t=%.2f s: no QP solution, braking", agent, t0)
    return _AgentOutcome(_brake_inputs(prob, x0), events, solves, True)


def _brake_inputs(prob: AgentProblem, x0: np.ndarray) -> np.ndarray:
    """Inputs on the grid that decelerate at umax along -v until rest (exact on knots when the
    stop falls on a knot; otherwise the stopping step uses the exact average deceleration)."""
    s = prob.settings
    v = np.asarray(x0[3:], float).copy()
    u = np.zeros((prob.T, 3))
    for k, dt in enumerate(prob.pred.dts):
        sp = float(np.linalg.norm(v))
        if sp < 1e-12:
            break
        dv = min(sp, s.umax * dt)
        u[k] = -v / sp * dv / dt
        v = v + u[k] * dt
    return u


def _resample_inputs(prob: AgentProblem, traj: Trajectory, t0: float) -> np.ndarray:
    """Inputs on this grid that reproduce ``traj`` at the knots as closely as a ZOH allows (the
    velocity differences over each step)."""
    t = t0 + prob.pred.times
    _, v, _ = traj.sample(t)
    return np.diff(v, axis=0) / prob.pred.dts[:, None]


# ---------------------------------------------------------------------------------------------
# The SCP loop
# ---------------------------------------------------------------------------------------------
def _scp_loop(
    prob: AgentProblem,
    x0s: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    bars_xy: np.ndarray,
    bars_r: np.ndarray,
    bar_mask: np.ndarray,
    neighbours: np.ndarray,
    active: np.ndarray,
    avoid_steps: int,
    t0: float,
    nominal_init: dict[int, np.ndarray] | None = None,
    previous: Sequence[Trajectory | None] | None = None,
    order: Sequence[int] | None = None,
) -> tuple[np.ndarray, list[InfeasibilityEvent], int, bool, int, np.ndarray, set[int]]:
    """Method 2 on one grid. ``neighbours[j, i]``: agent j avoids agent i; ``bar_mask[j, b]``:
    agent j avoids bar b; ``avoid_steps``: avoidance on steps ``k < avoid_steps``; ``order``: the
    Gauss-Seidel order (default: index order, which is the priority of ``neighbours``). Returns
    inputs (N, T, 3), events, sweeps, converged, solves, per-agent solves, agents with slack."""
    s = prob.settings
    n = x0s.shape[0]
    t_count, q_count = prob.T, prob.Q
    events: list[InfeasibilityEvent] = []
    u_all = np.zeros((n, t_count, 3))
    pts = np.empty((n, prob.S, q_count, 3))
    agent_solves = np.zeros(n, dtype=int)
    slack_agents: set[int] = set()
    solves = 0
    step_on = prob.seg_step < avoid_steps

    # Start conflicts (the paper's first iteration from random positions).
    p0 = x0s[:, :3]
    if n > 1:
        dd = np.linalg.norm(p0[:, None] - p0[None], axis=2)
        close = (dd < s.rcol - _TOL) & neighbours
        for j, i in zip(*np.nonzero(close)):
            events.append(InfeasibilityEvent(int(j), t0, "start_conflict", float(dd[j, i]),
                                             f"starts {dd[j, i]:.3f} m from agent {i}"))
    if bars_xy.shape[0]:
        db = np.linalg.norm(p0[:, None, :2] - bars_xy[None], axis=2)
        close = (db < bars_r[None] - _TOL) & bar_mask
        for j, b in zip(*np.nonzero(close)):
            events.append(InfeasibilityEvent(int(j), t0, "start_conflict", float(db[j, b]),
                                             f"starts {db[j, b]:.3f} m from bar {b}"))

    norm_steps: list[tuple[np.ndarray, ...] | None] = [None] * n
    last_rows: list[tuple[np.ndarray, np.ndarray] | None] = [None] * n
    agent_iters = np.zeros(n, dtype=int)
    # Initial plans without avoidance (agents already at rest inside their target: U = 0).
    for j in range(n):
        if not active[j]:
            pts[j] = prob.hold_points(p0[j])
            continue
        x0 = x0s[j]
        at_rest = (np.linalg.norm(x0[3:]) < 1e-9 and np.all(x0[:3] >= lo[j]) and
                   np.all(x0[:3] <= hi[j]))
        if at_rest:
            u = np.zeros((t_count, 3))
        else:
            out = solve_agent(prob, x0, lo[j], hi[j], None, agent=j, t0=t0,
                              previous=None if previous is None else previous[j])
            solves += out.solves
            agent_solves[j] += out.solves
            u = out.u
            norm_steps[j] = out.norm_steps
            events.extend(out.events)
            if out.slack:
                slack_agents.add(j)
        u_all[j] = u
        pts[j] = prob.points(x0, u)
    nominal = pts.copy()
    for j, arr in (nominal_init or {}).items():
        nominal[j] = arr

    bar_pts = None
    if bars_xy.shape[0]:
        bar_pts = np.zeros((bars_xy.shape[0], prob.S, q_count, 3))
        bar_pts[..., :2] = bars_xy[:, None, None, :]

    # Axis-aligned boxes around each plan: a pair whose boxes are farther apart than the radius
    # cannot conflict, so it is left out of the QP and of the certificate.
    boxes = np.stack([pts.min(axis=(1, 2)), pts.max(axis=(1, 2))], axis=1)  # (n, 2, 3)
    reach = float(np.max(s.rcol + prob.infl_agent))
    bar_reach = (bars_r.max() + float(np.max(prob.infl_bar))) if bars_xy.shape[0] else 0.0

    def region(*arrays: np.ndarray) -> np.ndarray:
        return np.stack([np.min([a.min(axis=(0, 1)) for a in arrays], axis=0),
                         np.max([a.max(axis=(0, 1)) for a in arrays], axis=0)])

    not_self = ~np.eye(n, dtype=bool)

    def candidates(j: int, reg: np.ndarray, pad: float) -> tuple[np.ndarray, np.ndarray]:
        lo_r, hi_r = reg[0] - pad, reg[1] + pad
        overlap = np.all((boxes[:, 0] <= hi_r + reach) & (boxes[:, 1] >= lo_r - reach), axis=1)
        ids = np.nonzero(neighbours[j] & not_self[j] & overlap)[0]
        if bar_pts is not None:
            near_bar = np.all((bars_xy <= hi_r[:2] + bar_reach) & (bars_xy >= lo_r[:2] - bar_reach),
                              axis=1)
            bars = np.nonzero(bar_mask[j] & near_bar)[0]
        else:
            bars = np.zeros(0, int)
        return ids, bars

    def others_of(j: int, reg: np.ndarray, pad: float) -> _Others | None:
        ids, bars = candidates(j, reg, pad)
        if ids.size == 0 and bars.size == 0:
            return None
        parts = [pts[ids]]
        radius = [np.broadcast_to(s.rcol + prob.infl_agent, (ids.size, prob.S))]
        horiz = [np.zeros(ids.size, bool)]
        labels = [ids]
        if bars.size:
            parts.append(bar_pts[bars])
            radius.append(bars_r[bars][:, None] + prob.infl_bar[None, :])
            horiz.append(np.ones(bars.size, bool))
            labels.append(-1 - bars)
        m = ids.size + bars.size
        return _Others(
            np.concatenate(parts), np.concatenate(radius).astype(float),
            np.concatenate(horiz), np.broadcast_to(step_on, (m, prob.S)).copy(),
            np.concatenate(labels),
        )

    def run_inner(j: int, x0: np.ndarray, oth: _Others | None, start_pts: np.ndarray):
        """Inner SCP iterations of agent j against the (fixed) plans of the agents it avoids."""
        nonlocal solves
        out, change = None, 0.0
        for it in range(s.max_iters):
            if oth is None:
                break
            # Late iterations move little: write half-spaces only near the nominal (missed pairs
            # are still added by the certificate).
            margin = None if it == 0 else min(s.avoid_margin, max(0.15, 3.0 * change))
            out = solve_agent(prob, x0, lo[j], hi[j], oth, nominal[j], agent=j, t0=t0,
                              init=u_all[j].reshape(-1),
                              previous=None if previous is None else previous[j],
                              norm_steps=norm_steps[j], margin=margin)
            if out.norm_steps is not None:
                norm_steps[j] = out.norm_steps
            last_rows[j] = (None if out.normals is None
                            else (out.normals, out.selected, oth.label))
            solves += out.solves
            agent_solves[j] += out.solves
            agent_iters[j] += 1
            new_pts = prob.points(x0, out.u)
            change = float(np.max(np.abs(new_pts - pts[j])))
            u_all[j] = out.u
            pts[j] = new_pts
            nominal[j] = new_pts
            boxes[j] = region(new_pts)
            g_ids, g_bars = candidates(j, boxes[j], 0.0)
            labels = set(oth.label.tolist())
            if not (labels.issuperset(g_ids.tolist())
                    and labels.issuperset((-1 - g_bars).tolist())):
                # The plan moved next to agents or bars the QP did not see: add them.
                oth = others_of(j, region(new_pts, start_pts), s.avoid_margin)
                continue
            if change <= s.eps or not out.avoid_active:
                break  # converged, or stuck in a conflict (slack): the caller decides
        return out, change, oth

    def rescue(j: int, x0: np.ndarray, oth: _Others, start_pts: np.ndarray,
               out: _AgentOutcome, change: float):
        """Stuck with slack (e.g. squeezed between two agents): restart the inner iterations
        from nominals bent sideways around the conflict, keep the first one without slack."""
        ev = next(e for e in out.events if e.kind == "collision_slack")
        t_c = ev.time - t0
        best = (ev.amount, out, change, oth, u_all[j].copy(), pts[j].copy())
        base = pts[j].copy()
        vel = base[:, 1] - base[:, 0]
        k_c = int(np.clip(np.searchsorted(prob.seg_t[:, 0], t_c), 0, prob.S - 1))
        heading = vel[max(k_c - 2, 0):k_c + 3, :2].sum(axis=0)
        if np.linalg.norm(heading) < 1e-9:
            heading = np.array([1.0, 0.0])
        side = np.array([heading[1], -heading[0]]) / np.linalg.norm(heading)
        width = max(1.0, 4.0 * float(prob.pred.dts.max()))
        bump = np.exp(-(((prob.seg_t - t_c) / width) ** 2))[..., None]
        for amp in (1.0, -1.0, 2.0, -2.0):
            trial = base.copy()
            trial[..., :2] += amp * (s.rcol + s.avoid_margin * 0.5) * bump * side
            nominal[j] = trial
            o2, c2, oth2 = run_inner(j, x0, oth, start_pts)
            if oth2 is None or o2 is None:
                continue
            slack_now = max((e.amount for e in o2.events if e.kind == "collision_slack"),
                            default=0.0)
            if not o2.slack:
                return o2, c2, oth2
            if slack_now < best[0]:
                best = (slack_now, o2, c2, oth2, u_all[j].copy(), pts[j].copy())
        _, out, change, oth, u_best, p_best = best
        u_all[j] = u_best
        pts[j] = p_best
        nominal[j] = p_best.copy()
        boxes[j] = region(p_best)
        return out, change, oth

    def retarget(j: int, x0: np.ndarray, oth: _Others, start_pts: np.ndarray,
                 out: _AgentOutcome, change: float):
        """The target box is wide but its reachable part is taken (e.g. a bin whose near edge is
        lined with agents already at rest): aim at a free point of the box instead, the closest
        to where the plan ended, and keep it if the plan then needs no slack."""
        tol = s.goal_tolerance / math.sqrt(3.0)
        wide = hi[j] - lo[j]
        if np.max(wide[:2]) < 2.0 * s.rcol:
            return out, change, oth
        agents = oth.label[oth.label >= 0]
        ends = pts[agents, -1, 1] if agents.size else np.zeros((0, 3))
        bars = -1 - oth.label[oth.label < 0]
        end_now = pts[j, -1, 1]
        gx = np.linspace(lo[j, 0], hi[j, 0], 9)
        gy = np.linspace(lo[j, 1], hi[j, 1], 9)
        cand = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1).reshape(-1, 2)
        cand = np.column_stack([cand, np.full(len(cand), np.clip(end_now[2], lo[j, 2], hi[j, 2]))])
        free = np.ones(len(cand), bool)
        clear = s.rcol + float(np.max(prob.infl_agent)) + 0.1
        if ends.size:
            free &= np.min(np.linalg.norm(cand[:, None] - ends[None], axis=2), axis=1) >= clear
        if bars.size:
            dxy = np.linalg.norm(cand[:, None, :2] - bars_xy[bars][None], axis=2)
            free &= np.all(dxy >= bars_r[bars][None] + 0.1, axis=1)
        order_c = np.argsort(np.linalg.norm(cand - end_now, axis=1))
        keep = (lo[j].copy(), hi[j].copy(), u_all[j].copy(), pts[j].copy(), out, change, oth)
        for c in [cand[i] for i in order_c if free[i]][:3]:
            lo[j], hi[j] = c - tol, c + tol
            # Linearise about a fresh plan to the new point, not about the stuck one.
            free_plan = solve_agent(prob, x0, lo[j], hi[j], None, agent=j, t0=t0)
            nominal[j] = prob.points(x0, free_plan.u)
            o2, c2, oth2 = run_inner(j, x0, oth, start_pts)
            if o2 is not None and not o2.slack:
                log.debug("SCP agent %d: target moved to the free point %s of its box", j, c)
                return o2, c2, oth2
            u_all[j], pts[j] = keep[2], keep[3]
        lo[j], hi[j] = keep[0], keep[1]
        u_all[j], pts[j] = keep[2], keep[3]
        nominal[j] = pts[j].copy()
        boxes[j] = region(pts[j])
        return keep[4], keep[5], keep[6]

    dirty = active.copy()
    sweeps = 0
    converged = False
    order = [int(j) for j in (range(n) if order is None else order) if active[j]]
    while sweeps < s.max_sweeps:
        sweeps += 1
        changed_any = False
        for j in order:
            oth = others_of(j, region(pts[j]), 0.0)
            if (not dirty[j] or sweeps == 1) and oth is None:
                dirty[j] = False
                continue
            if not dirty[j] or sweeps == 1:
                given_n = np.zeros((oth.pts.shape[0], prob.S, 3))
                given_sel = np.zeros((oth.pts.shape[0], prob.S), bool)
                if last_rows[j] is not None:
                    # The normals of j's last QP, matched by label (the sets can differ).
                    l_n, l_sel, l_lab = last_rows[j]
                    where = {int(lab): r for r, lab in enumerate(l_lab)}
                    idx = np.array([where.get(int(lab), -1) for lab in oth.label])
                    hit = idx >= 0
                    given_n[hit] = l_n[idx[hit]]
                    given_sel[hit] = l_sel[idx[hit]]
                short = _certify(pts[j], oth, given_n, given_sel, prob.skip)
                if not np.any(short > _TOL):
                    dirty[j] = False
                    continue
            x0 = x0s[j]
            start_pts = pts[j].copy()
            oth = others_of(j, region(pts[j], nominal[j]), s.avoid_margin)
            out, change, oth = run_inner(j, x0, oth, start_pts)
            if oth is not None and out.slack and any(e.kind == "collision_slack"
                                                     for e in out.events):
                out, change, oth = rescue(j, x0, oth, start_pts, out, change)
            if oth is not None and out.slack and any(e.kind == "unreachable_target"
                                                     for e in out.events):
                out, change, oth = retarget(j, x0, oth, start_pts, out, change)
            if oth is None:
                dirty[j] = False
                continue
            # Keep only the events of the last solve of this agent (no duplicates).
            events[:] = [e for e in events if not (e.agent == j and e.kind in _SOLVE_KINDS)]
            events.extend(out.events)
            if out.slack:
                slack_agents.add(int(j))
            else:
                slack_agents.discard(int(j))
            dirty[j] = change > s.eps and out.avoid_active
            changed_any |= bool(np.max(np.abs(pts[j] - start_pts)) > s.eps)
        if not changed_any:
            converged = not np.any(dirty)
            break
    if not converged:
        for j in np.nonzero(dirty)[0]:
            events.append(InfeasibilityEvent(int(j), t0, "iteration_cap", 0.0,
                                             f"plan still changing after {agent_iters[j]} "
                                             "iterations"))
    return u_all, events, sweeps, converged, solves, agent_solves, slack_agents


def _scp_repaired(
    prob: AgentProblem,
    x0s: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    bars_xy: np.ndarray,
    bars_r: np.ndarray,
    bar_mask: np.ndarray,
    neighbours: np.ndarray,
    active: np.ndarray,
    avoid_steps: int,
    t0: float,
    nominal_init: dict[int, np.ndarray] | None = None,
    previous: Sequence[Trajectory | None] | None = None,
) -> tuple[np.ndarray, list[InfeasibilityEvent], int, bool, int, np.ndarray, set[int]]:
    """:func:`_scp_loop`, then a priority repair when some agents needed slack or a fallback.

    With the index as priority, an agent whose plan is relaxed (or is a braking/previous-plan
    fallback) is invisible to the agents before it, which may then fly into it. So the loop is
    run once more with those agents first: everyone else now plans around them, linearised about
    the plans just found. The repaired result is kept unless it needs slack for a new agent.
    """
    first = _scp_loop(prob, x0s, lo, hi, bars_xy, bars_r, bar_mask, neighbours, active,
                      avoid_steps, t0, nominal_init, previous)
    slack = first[6]
    if not slack or len(slack) == int(active.sum()):
        return first
    n = x0s.shape[0]
    order = sorted(slack) + [j for j in range(n) if j not in slack]
    rank = np.empty(n, dtype=int)
    rank[order] = np.arange(n)
    pairs = (neighbours | neighbours.T) & active[None, :] & active[:, None]
    repaired = (pairs & (rank[None, :] < rank[:, None])) | (neighbours & ~active[None, :])
    nominal = {j: prob.points(x0s[j], first[0][j]) for j in range(n) if active[j]}
    second = _scp_loop(prob, x0s, lo, hi, bars_xy, bars_r, bar_mask, repaired, active,
                       avoid_steps, t0, nominal, previous, order=order)
    log.debug("SCP priority repair: %d agents with slack before, %d after", len(slack),
              len(second[6]))
    # The repaired plans are kept when no new agent needs slack: the ones that still do now come
    # first, so every other agent has planned around them.
    best = second if (len(second[6]) < len(slack) or set(second[6]) <= set(slack)) else first
    u, events, sweeps, conv, _, _, slack_best = best
    return (u, events, first[2] + second[2], conv, first[4] + second[4], first[5] + second[5],
            slack_best)


_SOLVE_KINDS = frozenset({"collision_slack", "unreachable_target", "room_slack",
                          "fallback_brake", "fallback_previous", "target_outside_room"})


def _as_states(starts: np.ndarray) -> np.ndarray:
    arr = np.asarray(starts, dtype=float)
    if arr.ndim != 2 or arr.shape[1] not in (3, 6):
        raise ValueError(f"starts: expected (N, 3) positions or (N, 6) states, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("starts must be finite")
    if arr.shape[1] == 3:
        arr = np.hstack([arr, np.zeros_like(arr)])
    return arr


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
    :func:`obstacle_arrays`. ``active`` (N,) bool: inactive agents are not planned (they get a
    hold at their start) and, with ``settings.inactive == "obstacle"``, every active agent avoids
    them as held obstacles of radius ``rcol``; with ``"ignore"`` they are left out entirely.
    Agent index is priority (0 highest). Every trajectory spans ``steps * dt`` s and ends at rest.
    """
    s = settings or ScpSettings()
    x0s = _as_states(starts)
    n = x0s.shape[0]
    lo, hi = target_boxes(targets, n, s)
    bars_xy, bars_r = obstacle_arrays(obstacles, s)
    act = np.ones(n, bool) if active is None else np.asarray(active, bool).reshape(n)
    prob = AgentProblem(np.full(s.steps, s.dt), s)
    neighbours = _neighbour_mask(act, s.inactive)
    bar_mask = np.broadcast_to(act[:, None], (n, bars_xy.shape[0]))
    u, events, sweeps, conv, solves, agent_solves, slack = _scp_repaired(
        prob, x0s, lo, hi, bars_xy, bars_r, bar_mask, neighbours, act, prob.T, t0)
    trajs = tuple(
        Trajectory.from_inputs(t0, prob.pred.dts, x0s[j], u[j]) if act[j]
        else Trajectory.hold(t0, x0s[j, :3])
        for j in range(n)
    )
    return ScpResult(trajs, sweeps, conv, tuple(events), solves, agent_solves, tuple(sorted(slack)))


def _neighbour_mask(active: np.ndarray, inactive_policy: str) -> np.ndarray:
    """``mask[j, i]``: active agent j avoids agent i: every active i < j, and every inactive i
    when inactive agents are obstacles."""
    n = active.size
    idx = np.arange(n)
    lower = idx[None, :] < idx[:, None]
    mask = lower & active[None, :]
    if inactive_policy == "obstacle":
        mask |= ~active[None, :]
    mask &= active[:, None]
    mask &= idx[None, :] != idx[:, None]
    return mask
