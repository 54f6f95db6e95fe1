"""One agent's Problem 2: one always-feasible condensed QP, iterated by SCP with a trust region.

**The QP.** The variables are the accelerations ``U`` (T, 3) (the states are eliminated, see
:mod:`guidance.dynamics`) and a few slacks ``s >= 0``::

    minimise   sum_k dt_k ||u_k||^2  +  10 rho sum_k sigma_k  +  rho (tau + r)  (+ eps ||s||^2)
    subject to u_k in P_U, v_k in P_V (inscribed polytopes of the norm balls), v_T = 0,
               |U - Ubar| <= Delta (trust region, per component), |u| <= umax (per component),
               lo - tau <= p_T <= hi + tau,   room_lo - r <= p_k <= room_hi + r,
               w . (p_j(t) - p_i(t)) >= R_eff(t) - sigma_k   at both ends of every segment

The slacks make every QP feasible whatever the start (the dynamics, the norm bounds and rest at
the end are hard; a start too fast to satisfy them has no solution, and the caller brakes). The
penalty is an *exact* L1 penalty: when the hard problem is feasible and ``rho`` exceeds its
multipliers, the slacks are zero at the optimum, so nothing is lost by always solving the soft
problem; the tiny quadratic ``eps`` keeps the Hessian positive definite for DAQP.

**Norm bounds.** The faces of inscribed polytopes (:func:`inner_ball_polytope`) are cutting planes
of the norm balls: where a solution exceeds a bound in the true 2-norm, the faces it violates are
written and the QP solved again, until the solution meets every bound in the true norm. A point
outside the ball violates a face of the inscribed polytope, so this ends; the final plan is never
more conservative than the full polytope. The room rows are written lazily the same way.

**Avoidance rows.** Against another agent (metric of :mod:`guidance.separation`: offsets scaled by
``(1, 1, R/Rz)``) or a bar (offsets scaled by ``(1, 1, 0)``: horizontal distance to the axis), on
every segment (``subsamples`` per step) the unit normal ``n`` of the scaled nominal offset at the
segment's middle gives ``w = scale * n``, imposed at both ends of the segment. Since ``n . d(t)``
(``d`` the scaled offset) is quadratic in time with curvature at most the scaled relative
acceleration (``2 umax max(1, R/Rz)`` between agents, ``umax`` to a bar), it dips below its chord by
at most ``a h^2 / 8`` on a segment of length ``h``: the radius is inflated by that
(``R_eff = R + a h^2 / 8``), and then ``||d(t)|| >= n . d(t) >= R`` at every instant of the
continuous trajectory. The room is shrunk by ``umax dt^2 / 8`` for the same reason. The
linearisation is an inner approximation (``||d|| >= n . d`` for any unit ``n``), so a plan with zero
slack is safe against the plans it was given, whatever the nominal. A degenerate nominal
(``d = 0``) takes the normal to the right of the relative motion.

**SCP (SCvx-style).** :func:`solve_agent` linearises about the nominal, solves, and accepts the
step when the true merit (energy plus the penalty on the true violations at the check points)
decreases by at least a tenth of what the QP predicted; otherwise it halves the trust region and
solves again. Accepted steps re-linearise about the new plan; the iterations stop when the plan
moves by less than ``eps`` (the paper's criterion, infinity norm of positions) or the predicted
decrease vanishes. Because the linearisation is conservative, the true merit never exceeds the
predicted one, and accepted steps decrease it monotonically.
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import qpsolvers

from guidance.dynamics import Prediction
from guidance.scp_types import ScpSettings
from guidance.separation import norm3

__all__ = ["inner_ball_polytope", "AgentProblem", "Obstacles", "AgentPlan", "solve_agent",
           "solve_qp", "QpSolution"]

log = logging.getLogger(__name__)

_TOL = 1e-6  # m: tolerance of the solution checks
_NORM_RTOL = 1e-7  # relative tolerance of the true-norm checks
_SLACK_EPS = 1.0  # quadratic weight on the slacks, 1/m^2 (positive-definite Hessian)
_BIG = np.inf  # no upper bound on a slack
_STALL = 1e-2  # SCP stops when the predicted decrease is below this fraction of the merit


def inner_ball_polytope(faces: int, rings: int) -> tuple[np.ndarray, np.ndarray]:
    """Polytope ``{x : normals @ x <= offsets}`` inscribed in the unit ball (every point of it
    has ``||x|| <= 1``), with ``faces * rings`` faces. Returns unit normals (F, 3) and offsets (F,).

    In the plane (rho, z), with ``rho`` the gauge of the regular ``faces``-gon, a polygon with its
    ``rings + 1`` vertices on the ellipse ``(rho/cos(pi/faces))^2 + z^2 = 1`` (pole to pole); each of
    its edges gives ``faces`` faces, one per azimuth. The horizontal polygon touches the circle at
    its corners (loss ``cos(pi/faces)`` at worst); straight up or down there is none.
    """
    if faces < 3 or rings < 2:
        raise ValueError("need at least 3 faces per ring and 2 rings")
    c = math.cos(math.pi / faces)
    psi = -math.pi / 2 + np.arange(rings + 1) * math.pi / rings
    verts = np.stack([c * np.cos(psi), np.sin(psi)], axis=1)
    verts[0], verts[-1] = (0.0, -1.0), (0.0, 1.0)
    edge = verts[1:] - verts[:-1]
    nrm2 = np.stack([edge[:, 1], -edge[:, 0]], axis=1)
    nrm2 /= np.linalg.norm(nrm2, axis=1, keepdims=True)
    off2 = np.einsum("ij,ij->i", nrm2, verts[:-1])
    phi = 2.0 * math.pi * np.arange(faces) / faces
    az = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    normals = np.concatenate([np.concatenate([a * az, np.full((faces, 1), b)], axis=1)
                              for a, b in nrm2])
    offsets = np.repeat(off2, faces)
    scale = np.linalg.norm(normals, axis=1)
    return normals / scale[:, None], offsets / scale


class AgentProblem:
    """The parts of Problem 2 that depend only on the time grid ``dts`` (T,) s, built once and
    shared by every agent: condensed prediction, polytope rows, room and terminal rows, inflation.
    ``zscale`` is ``R / Rz`` of the separation metric."""

    def __init__(self, dts: np.ndarray, settings: ScpSettings) -> None:
        s = self.settings = settings
        self.pred = pred = Prediction.build(dts, s.subsamples)
        t_count = self.T = pred.steps
        self.S = t_count * s.subsamples
        self.n_u = n_u = 3 * t_count
        self.zscale = s.rcol / s.rz
        nrm, off = inner_ball_polytope(s.faces, s.rings)
        self.nrm, self.nrm_t, self.face_off = nrm, np.ascontiguousarray(nrm.T), off
        f_count = nrm.shape[0]
        g_acc = np.zeros((t_count, f_count, t_count, 3))
        idx = np.arange(t_count)
        g_acc[idx, :, idx, :] = nrm[None]
        gv = pred.gv[1:t_count]  # velocity rows for k = 1..T-1 (v_T = 0 is an equality)
        g_vel = gv[:, None, :, None] * nrm[None, :, None, :]
        eye3 = np.eye(3)
        self.g_pos = (pred.gp[1:, None, :, None] * eye3[None, :, None, :]).reshape(3 * t_count,
                                                                                  n_u)
        # The rows written lazily, one bank: room above, room below, input faces, velocity faces.
        self.bank = np.vstack([self.g_pos, -self.g_pos, g_acc.reshape(-1, n_u),
                               g_vel.reshape(-1, n_u)])
        self.bank_room = np.zeros(self.bank.shape[0])
        self.bank_room[:6 * t_count] = -1.0  # the room slack's column on the room rows
        self.h_acc = np.tile(off * s.umax, t_count)
        self.h_vel = np.tile(off * s.vmax, t_count - 1)
        self.g_end = np.vstack([self.g_pos[-3:], -self.g_pos[-3:]])
        self.a_eq = (pred.gv[t_count][None, :, None] * eye3[:, None, :]).reshape(3, n_u)
        self.gv_inner = np.ascontiguousarray(gv)
        self.knot_t = pred.times[1:, None]
        h_sub = pred.dts / s.subsamples
        self.seg_step = np.repeat(np.arange(t_count), s.subsamples)
        a_agents = 2.0 * s.umax * max(1.0, self.zscale)
        self.infl_agent = (a_agents * h_sub**2 / 8.0)[self.seg_step]  # (S,) m
        self.infl_bar = (s.umax * h_sub**2 / 8.0)[self.seg_step]
        widest = np.maximum(np.append(pred.dts, 0.0), np.insert(pred.dts, 0, 0.0))[1:]
        shrink = np.repeat(s.umax * widest**2 / 8.0, 3)
        self.room_lo = np.tile(np.asarray(s.room_lo, float), t_count) + shrink
        self.room_hi = np.tile(np.asarray(s.room_hi, float), t_count) - shrink
        self.cost_u = np.repeat(pred.dts, 3)  # J = sum cost_u * U^2
        # Variables [U, tau, room, sigma_k...]: the Hessian diagonal and the linear cost, sliced.
        self.p_diag = np.concatenate([2.0 * self.cost_u, np.full(t_count + 2, 2.0 * _SLACK_EPS)])
        self.q = np.concatenate([np.zeros(n_u), np.full(2, s.slack_penalty),
                                 np.full(t_count, 10.0 * s.slack_penalty)])
        self.seg_gp = np.stack([pred.sub_gp[:, :-1], pred.sub_gp[:, 1:]], axis=2).reshape(
            self.S, 2, t_count)
        self.seg_t = np.stack([pred.sub_t[:, :-1], pred.sub_t[:, 1:]], axis=2).reshape(self.S, 2)
        self.seg_flat = np.ascontiguousarray(self.seg_gp.reshape(2 * self.S, t_count))
        self.seg_t_flat = self.seg_t.reshape(-1, 1).copy()
        self.skip = np.zeros((self.S, 2), dtype=bool)
        self.skip[0, 0] = True  # the start itself is given

    def knots(self, x0: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Knot positions and velocities (T+1, 3)."""
        return self.pred.knots(x0, u)

    def points(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Positions at the two ends of every segment (S, 2, 3)."""
        x0 = np.asarray(x0, dtype=float)
        flat = x0[:3] + self.seg_t_flat * x0[3:] + self.seg_flat @ np.asarray(u, dtype=float)
        return flat.reshape(self.S, 2, 3)

    def energy(self, u: np.ndarray) -> float:
        """``sum_k dt_k ||u_k||^2`` (m^2/s^3)."""
        return float(np.dot(self.cost_u, np.asarray(u).reshape(-1) ** 2))


@dataclass(frozen=True)
class Obstacles:
    """What one agent must avoid, on its problem's grid: check points ``pts`` (M, S, 2, 3) of the
    others (a bar: its axis at z = 0), required scaled distance ``radius`` (M, S) m (inflated; 0
    where nothing is required, e.g. past the horizon), offset ``scale`` (M, 3) (an agent:
    ``(1, 1, R/Rz)``, a bar: ``(1, 1, 0)``: only the vertical axis is scaled) and ``label`` (M,)
    (agent index, or ``-1 - bar``)."""

    pts: np.ndarray
    radius: np.ndarray
    scale: np.ndarray
    label: np.ndarray

    def __post_init__(self) -> None:
        if (self.scale[:, :2] != 1.0).any():
            raise ValueError("Obstacles.scale: the horizontal scale must be 1 (only z is scaled)")

    def offsets(self, own: np.ndarray) -> np.ndarray:
        """Scaled offsets (M, S, 2, 3) from the others to ``own`` check points (S, 2, 3)."""
        d = own[None] - self.pts
        d[..., 2] *= self.scale[:, 2, None, None]
        return d


@dataclass(frozen=True)
class QpSolution:
    """One QP's answer: inputs ``u`` (T, 3), slacks (per step ``sigma`` (T,), terminal ``tau``,
    room ``room``, m), its model merit, the lazily written rows (bool over ``AgentProblem.bank``,
    to seed the next solve) and the QPs solved."""

    u: np.ndarray
    sigma: np.ndarray
    tau: float
    room: float
    model: float
    rows: np.ndarray
    solves: int


@dataclass(frozen=True)
class AgentPlan:
    """Result of :func:`solve_agent`: inputs ``u`` (T, 3) m/s^2 (None: no QP solution), the
    largest avoidance slack and the first step that needed one, terminal and room slacks (m),
    QPs solved, SCP iterations, whether the plan stopped moving (``converged``), and the lazily
    written rows of its last QP (to seed the agent's next solve on the same grid)."""

    u: np.ndarray | None
    sigma: float
    sigma_step: int
    tau: float
    room: float
    solves: int
    iterations: int
    converged: bool
    rows: np.ndarray | None = None


def _normals(d_nom: np.ndarray) -> np.ndarray:
    """Unit normals (M, S, 3) from nominal scaled offsets (M, S, 2, 3): the offset at the middle of
    each segment; where it vanishes, the right-hand perpendicular of the relative motion."""
    centre = 0.5 * (d_nom[:, :, 0] + d_nom[:, :, 1])
    norm = norm3(centre)
    tiny = norm < 1e-9
    if tiny.any():
        w = d_nom[:, :, 1] - d_nom[:, :, 0]
        right = np.stack([w[..., 1], -w[..., 0], np.zeros_like(w[..., 0])], axis=2)
        rn = norm3(right)
        fallback = np.where((rn > 1e-12)[..., None], right / np.maximum(rn, 1e-12)[..., None],
                            np.array([1.0, 0.0, 0.0]))
        centre = np.where(tiny[..., None], fallback, centre)
        norm = np.where(tiny, 1.0, norm)
    return centre / norm[..., None]


def _qp(s: ScpSettings, p_diag: np.ndarray, q: np.ndarray, g: np.ndarray, h: np.ndarray,
        a: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray,
        init: np.ndarray | None) -> np.ndarray | None:
    """One QP through qpsolvers; None when the back end finds no point (or raises)."""
    opts: dict[str, Any] = {}
    p_mat: Any = np.diag(p_diag)
    if s.solver == "osqp":
        import scipy.sparse as sp  # OSQP takes sparse matrices

        opts = dict(eps_abs=1e-8, eps_rel=1e-8, max_iter=200000, polishing=True,
                    polish_refine_iter=10, raise_error=False)
        p_mat, g, a = sp.csc_matrix(p_mat), sp.csc_matrix(g), sp.csc_matrix(a)
    elif s.solver == "clarabel":
        opts = dict(tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    problem = qpsolvers.Problem(p_mat, q, g, h, a, b, lb, ub)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sol = qpsolvers.solve_problem(problem, solver=s.solver, initvals=init, **opts)
    except Exception as exc:  # noqa: BLE001 - a solver failure is no solution, not a crash
        log.debug("QP solver %s raised %s", s.solver, exc)
        return None
    if not sol.found or sol.x is None or not np.isfinite(sol.x).all():
        return None
    return np.asarray(sol.x, dtype=float)


def solve_qp(prob: AgentProblem, x0: np.ndarray, lo: np.ndarray, hi: np.ndarray,
             obst: Obstacles | None, nominal: np.ndarray | None,
             trust: tuple[np.ndarray, float] | None = None,
             rows: np.ndarray | None = None,
             init: np.ndarray | None = None) -> QpSolution | None:
    """The QP of the module docstring for one agent from state ``x0`` (6,) into the box
    ``lo``..``hi`` (3,), linearised about ``nominal`` check points (S, 2, 3), with the trust region
    ``(Ubar (T, 3), Delta m/s^2)``. ``rows`` (bool over ``prob.bank``) seeds the lazily written
    rows. Returns None when the back end gives no point, or a point that violates its own rows (a
    solution is checked, never trusted)."""
    s = prob.settings
    t_count, n_u = prob.T, prob.n_u
    p0, v0 = x0[:3], x0[3:]
    base = (p0 + prob.knot_t * v0).reshape(-1)
    end_lo, end_hi = np.maximum(lo, prob.room_lo[-3:]), np.minimum(hi, prob.room_hi[-3:])
    bad = end_lo > end_hi
    if bad.any():  # a target outside the room: its point of the room nearest the box
        mid = np.clip((lo + hi) / 2.0, prob.room_lo[-3:], prob.room_hi[-3:])
        end_lo, end_hi = np.where(bad, mid, end_lo), np.where(bad, mid, end_hi)
    h_end = np.concatenate([end_hi - base[-3:], base[-3:] - end_lo])
    h_bank = np.concatenate([prob.room_hi - base, base - prob.room_lo, prob.h_acc,
                             (prob.h_vel.reshape(t_count - 1, -1) - prob.nrm @ v0).reshape(-1)])
    on = np.zeros(prob.bank.shape[0], bool) if rows is None else rows.copy()
    sel, w, w_t, rhs_all = None, np.zeros(0), np.zeros(0), np.zeros(0)
    if obst is not None and obst.pts.shape[0]:
        nom = prob.points(x0, np.zeros((t_count, 3))) if nominal is None else nominal
        d_nom = obst.offsets(nom)
        w = _normals(d_nom)
        w[..., 2] *= obst.scale[:, 2, None]  # (M, S, 3): row direction in world offsets
        sq = d_nom * d_nom
        near2 = (sq[..., 0] + sq[..., 1] + sq[..., 2]).min(axis=2)
        sel = (near2 < (obst.radius + s.avoid_margin) ** 2) & (obst.radius > 0.0)
        const = p0 + prob.seg_t[..., None] * v0  # (S, 2, 3) free motion of the check points
        # w . (p_own - p_other) >= R  ->  -w . (seg_gp U) <= w . (const - p_other) - R
        w_t = np.ascontiguousarray(w.transpose(1, 2, 0))  # (S, 3, M): batched products over S
        other = sum(obst.pts[..., c] * w[:, :, c, None] for c in range(3))  # (M, S, 2)
        rhs_all = np.matmul(const, w_t).transpose(2, 0, 1) - other - obst.radius[..., None]
    n_max = n_u + 2 + t_count
    lb, ub = np.zeros(n_max), np.full(n_max, _BIG)
    lb[:n_u], ub[:n_u] = -s.umax, s.umax
    if trust is not None:
        ubar = trust[0].reshape(-1)
        np.maximum(lb[:n_u], ubar - trust[1], out=lb[:n_u])
        np.minimum(ub[:n_u], ubar + trust[1], out=ub[:n_u])
    x_init = None
    if init is not None:
        x_init = np.zeros(n_max)
        x_init[:n_u] = init.reshape(-1)
    av, fresh = None, sel is not None
    for solves in range(1, 17):
        if fresh:  # the avoidance rows change only when rows are added to ``sel``
            av, fresh = _avoid_rows(prob, w, rhs_all, sel), False
        n_var = n_u + 2 + (0 if av is None else av.steps.size)
        lazy = prob.bank[on]
        n_lazy = lazy.shape[0]
        n_av = 0 if av is None else av.h.size
        g = np.zeros((6 + n_lazy + n_av, n_var))
        g[:6, :n_u] = prob.g_end
        g[:6, n_u] = -1.0  # tau on the terminal box
        g[6:6 + n_lazy, :n_u] = lazy
        g[6:6 + n_lazy, n_u + 1] = prob.bank_room[on]
        if av is None:
            h = np.concatenate([h_end, h_bank[on]])
        else:
            g[6 + n_lazy:, :n_u] = av.g_u
            g[6 + n_lazy + np.arange(n_av), n_u + 2 + av.col] = -1.0
            h = np.concatenate([h_end, h_bank[on], av.h])
        a_eq = np.zeros((3, n_var))
        a_eq[:, :n_u] = prob.a_eq
        b_eq = -v0
        lb_v, ub_v = lb[:n_var], ub[:n_var]
        x = _qp(s, prob.p_diag[:n_var], prob.q[:n_var], g, h, a_eq, b_eq, lb_v, ub_v,
                None if x_init is None else x_init[:n_var])
        if x is None or not _own_rows_hold(x, g, h, a_eq, b_eq, lb_v, ub_v):
            return None
        u = x[:n_u].reshape(t_count, 3)
        tau, room = float(x[n_u]), float(x[n_u + 1])
        new = _lazy_violations(prob, base + prob.g_pos @ x[:n_u], u,
                               v0 + prob.gv_inner @ u, room) & ~on
        added = bool(new.any())
        on |= new
        if sel is not None:
            missed = _uncertified(obst, w_t, rhs_all, prob, u) & ~sel
            if missed.any():
                sel |= missed
                added = fresh = True
        if not added:
            sigma = np.zeros(t_count)
            if av is not None:
                sigma[av.steps] = x[n_u + 2:]
            sigma[sigma <= _TOL] = 0.0
            model = (prob.energy(u) + 10.0 * s.slack_penalty * float(sigma.sum())
                     + s.slack_penalty * (max(tau, 0.0) + max(room, 0.0)))
            return QpSolution(u, sigma, tau if tau > _TOL else 0.0, room if room > _TOL else 0.0,
                              model, on, solves)
    return None


@dataclass(frozen=True)
class _AvoidRows:
    """Avoidance rows of a QP: input part ``g_u`` (P, 3T), right-hand sides ``h`` (P,) m, the
    slack column of each row ``col`` (P,), and the step of each slack column ``steps``."""

    g_u: np.ndarray
    h: np.ndarray
    col: np.ndarray
    steps: np.ndarray


def _avoid_rows(prob: AgentProblem, w: np.ndarray, rhs_all: np.ndarray, sel: np.ndarray
                ) -> _AvoidRows | None:
    """The avoidance rows of the segments ``sel`` (M, S), both ends of each (the start point,
    given, has none); None when no segment is selected."""
    mi, ki = np.nonzero(sel)
    if mi.size == 0:
        return None
    has = np.zeros(prob.T, bool)
    has[prob.seg_step[ki]] = True
    steps = np.flatnonzero(has)
    gp = prob.seg_gp[ki].reshape(-1, prob.T)  # (2P, T): both ends of each segment
    ww = -np.repeat(w[mi, ki], 2, axis=0)  # (2P, 3)
    g_u = np.empty((gp.shape[0], prob.T, 3))
    for c in range(3):  # three 2-D products: much cheaper than one broadcast over a last axis of 3
        np.multiply(gp, ww[:, c, None], out=g_u[:, :, c])
    g_u = g_u.reshape(-1, prob.n_u)
    h_av = rhs_all[mi, ki].reshape(-1)
    col = np.repeat((np.cumsum(has) - 1)[prob.seg_step[ki]], 2)
    if ki.min() == 0:
        keep = ~prob.skip[ki].reshape(-1)
        g_u, h_av, col = g_u[keep], h_av[keep], col[keep]
    return _AvoidRows(g_u, h_av, col, steps)


def _lazy_violations(prob: AgentProblem, pos: np.ndarray, u: np.ndarray, vel: np.ndarray,
                     room: float) -> np.ndarray:
    """Over ``prob.bank``: the rows violated by knot positions ``pos`` (3T,), inputs ``u`` (T, 3)
    and inner velocities ``vel`` (T-1, 3) with room slack ``room``: room bounds, and every face a
    vector violates on the rows whose true 2-norm exceeds its bound."""
    out = np.zeros(prob.bank.shape[0], bool)
    n3 = pos.size
    np.greater(pos, prob.room_hi + (room + _TOL), out=out[:n3])
    np.less(pos, prob.room_lo - (room + _TOL), out=out[n3:2 * n3])
    f_count = prob.face_off.size
    start = 2 * n3
    for x, bound in ((u, prob.settings.umax), (vel, prob.settings.vmax)):
        over = np.flatnonzero(norm3(x) > bound * (1 + _NORM_RTOL))
        if over.size:
            block = out[start:start + x.shape[0] * f_count].reshape(x.shape[0], f_count)
            block[over] = x[over] @ prob.nrm_t > prob.face_off * bound
        start += x.shape[0] * f_count
    return out


def _own_rows_hold(x: np.ndarray, g: np.ndarray, h: np.ndarray, a: np.ndarray, b: np.ndarray,
                   lb: np.ndarray, ub: np.ndarray) -> bool:
    """The back end's point meets the rows it was given (garbage or a wrong 'solved' is caught)."""
    return bool((g @ x - h <= 1e-6 * (1.0 + np.abs(h))).all()
                and (np.abs(a @ x - b) <= 1e-6).all()
                and (x >= lb - 1e-6).all() and (x <= ub + 1e-6).all())


def _uncertified(obst: Obstacles, w_t: np.ndarray, rhs: np.ndarray, prob: AgentProblem,
                 u: np.ndarray) -> np.ndarray:
    """(M, S) segments whose row (directions ``w_t`` (S, 3, M), right-hand sides ``rhs``
    (M, S, 2)) the inputs ``u`` violate: the rows to add."""
    own = (prob.seg_flat @ u).reshape(prob.S, 2, 3)  # input part of the own check points
    short = -np.matmul(own, w_t) - rhs.transpose(1, 2, 0) > _TOL  # (S, 2, M)
    short[prob.skip] = False
    return short.any(axis=1).T & (obst.radius > 0.0)


def true_violation(prob: AgentProblem, own: np.ndarray, obst: Obstacles | None) -> np.ndarray:
    """Per step (T,): the largest shortfall (m) of the scaled distance at the check points of
    ``own`` (S, 2, 3) below the inflated radius (the start point excluded)."""
    out = np.zeros(prob.T)
    if obst is None or obst.pts.shape[0] == 0:
        return out
    dist = norm3(obst.offsets(own))  # (M, S, 2)
    dist[:, prob.skip] = np.inf
    short = np.maximum(obst.radius - dist.min(axis=2), 0.0).max(axis=0)  # (S,)
    return short.reshape(prob.T, -1).max(axis=1)  # the segments of a step are consecutive


def solve_agent(prob: AgentProblem, x0: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                obst: Obstacles | None = None, nominal: np.ndarray | None = None,
                u_init: np.ndarray | None = None, rows: np.ndarray | None = None) -> AgentPlan:
    """SCP for one agent (module docstring) from state ``x0`` (6,) into ``lo``..``hi`` (3,) m,
    avoiding ``obst`` (fixed), linearised first about ``nominal`` (S, 2, 3) (default: the plan of
    ``u_init``, or of zero inputs); ``rows`` seeds the lazily written rows (an earlier plan's
    ``rows`` on this grid). Never raises for an infeasible problem: ``u`` is None when no QP had a
    solution. An agent at rest inside its box and the room, with every check point of staying put
    clear of ``obst``, stays: zero inputs cost nothing and violate nothing, the optimum without a
    QP (certified by the caller like every plan)."""
    s = prob.settings
    x0 = np.asarray(x0, dtype=float)
    rho = s.slack_penalty
    if _stays(prob, x0, lo, hi, obst):
        return AgentPlan(np.zeros((prob.T, 3)), 0.0, -1, 0.0, 0.0, 0, 0, True, rows)

    def merit(pts_u: np.ndarray, u: np.ndarray, tau: float, room: float) -> float:
        """The true merit of inputs ``u`` with check points ``pts_u``: energy plus the penalties
        on the true violations."""
        viol = true_violation(prob, pts_u, obst)
        return prob.energy(u) + 10.0 * rho * float(viol.sum()) + rho * (tau + room)

    if nominal is None and u_init is not None:
        nominal = prob.points(x0, u_init)
    sol = solve_qp(prob, x0, lo, hi, obst, nominal, None, rows, u_init)
    if sol is None:
        return AgentPlan(None, 0.0, -1, 0.0, 0.0, 1, 1, False)
    solves, iters = sol.solves, 1
    best = sol
    pts = prob.points(x0, sol.u)
    # no obstacles, or the linearisation point is already the solution: nothing to iterate
    converged = obst is None or (nominal is not None and sol.sigma.max() <= _TOL
                                 and float(np.max(np.abs(pts - nominal))) <= s.eps)
    delta = s.trust_radius * s.umax
    true_here = merit(pts, best.u, best.tau, best.room) if not converged else 0.0
    while not converged and iters < s.max_iters:
        trial = solve_qp(prob, x0, lo, hi, obst, pts, (best.u, delta), best.rows, best.u)
        iters += 1
        if trial is None:
            solves += 1
            delta *= 0.5
            continue
        solves += trial.solves
        predicted = true_here - trial.model
        if predicted <= _STALL * true_here + 1e-6:
            converged = True  # nothing left to gain inside the trust region
            break
        new_pts = prob.points(x0, trial.u)
        true_trial = merit(new_pts, trial.u, trial.tau, trial.room)
        actual = true_here - true_trial
        log.debug("SCP iteration %d: merit %.6g, predicted %.3g, actual %.3g, delta %.3g", iters,
                  true_here, predicted, actual, delta)
        if actual < 0.1 * predicted:
            delta *= 0.5  # rejected: the linearisation was not good enough this far out
            continue
        if actual > 0.75 * predicted:
            delta *= 2.0
        change = float(np.max(np.abs(new_pts - pts)))
        best, pts, true_here = trial, new_pts, true_trial
        converged = change <= s.eps and best.sigma.max() <= _TOL
    k_sig = np.flatnonzero(best.sigma > _TOL)
    return AgentPlan(best.u, float(best.sigma.max()), int(k_sig[0]) if k_sig.size else -1,
                     best.tau, best.room, solves, iters, converged, best.rows)


def _stays(prob: AgentProblem, x0: np.ndarray, lo: np.ndarray, hi: np.ndarray,
           obst: Obstacles | None) -> bool:
    """Zero inputs are feasible with zero slack: at rest, inside the box ``lo``..``hi`` and the
    (shrunk) room at every knot, every check point of the hold at least the inflated radius from
    ``obst``."""
    p0 = x0[:3]
    if (x0[3:] != 0.0).any() or (p0 < lo).any() or (p0 > hi).any():
        return False
    if (prob.room_lo > np.tile(p0, prob.T)).any() or (prob.room_hi < np.tile(p0, prob.T)).any():
        return False
    hold = np.broadcast_to(p0, (prob.S, 2, 3))
    return not true_violation(prob, hold, obst).any()
