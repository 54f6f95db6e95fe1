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

**Norm bounds.** The faces of inscribed polytopes
(:func:`guidance.agent_problem.inner_ball_polytope`) are cutting planes of the norm balls: where a
solution exceeds a bound in the true 2-norm, the faces it violates are written and the QP solved
again, until the solution meets every bound in the true norm. A point
outside the ball violates a face of the inscribed polytope, so this ends; the final plan is never
more conservative than the full polytope. The room rows are written lazily the same way, and a
re-plan starts from the rows its previous plan wrote.

**Warm starts.** Every QP after the first of an agent's SCP starts DAQP from the previous QP's
multipliers (rows and bounds matched by id; the new ones start inactive), and from its point: the
answer is the same (the QP is strictly convex), reached in fewer active-set iterations.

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
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import qpsolvers

from guidance.agent_problem import AgentProblem, Obstacles, true_violation
from guidance.scp_types import ScpSettings
from guidance.separation import norm3

__all__ = ["AgentPlan", "solve_agent", "solve_qp", "QpSolution"]

log = logging.getLogger(__name__)

_TOL = 1e-6  # m: tolerance of the solution checks
_NORM_RTOL = 1e-7  # relative tolerance of the true-norm checks
_BIG = np.inf  # no upper bound on a slack
_STALL = 1e-2  # SCP stops when the predicted decrease is below this fraction of the merit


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
    duals: "_Duals | None" = None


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
        a: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray, init: np.ndarray | None,
        dual: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None] | None:
    """One QP through qpsolvers: the point and, from DAQP, its multipliers (bounds, rows,
    equalities; ``dual`` is such a vector to start from); None when the back end finds no point
    (or raises)."""
    opts: dict[str, Any] = {}
    p_mat: Any = np.diag(p_diag)
    if s.solver == "daqp" and dual is not None:
        opts = dict(dual_start=dual)  # forwarded to DAQP: its starting active set
    elif s.solver == "osqp":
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
    lam = None
    if s.solver == "daqp" and sol.z is not None and sol.z_box is not None and sol.y is not None:
        lam = np.concatenate([sol.z_box, sol.z, sol.y])
    return np.asarray(sol.x, dtype=float), lam


def solve_qp(prob: AgentProblem, x0: np.ndarray, lo: np.ndarray, hi: np.ndarray,
             obst: Obstacles | None, nominal: np.ndarray | None,
             trust: tuple[np.ndarray, float] | None = None,
             rows: np.ndarray | None = None,
             init: np.ndarray | None = None, duals: "_Duals | None" = None) -> QpSolution | None:
    """The QP of the module docstring for one agent from state ``x0`` (6,) into the box
    ``lo``..``hi`` (3,), linearised about ``nominal`` check points (S, 2, 3), with the trust region
    ``(Ubar (T, 3), Delta m/s^2)``. ``rows`` (bool over ``prob.bank``) seeds the lazily written
    rows; ``duals`` (an earlier answer's, same obstacles) warm-starts the back end. Returns None
    when the back end gives no point, or a point that violates its own rows (a solution is
    checked, never trusted)."""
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
    h_vel = prob.h_vel.reshape(t_count - 1, prob.nrm.shape[0]) - prob.nrm @ v0  # none for T = 1
    h_bank = np.concatenate([prob.room_hi - base, base - prob.room_lo, prob.h_acc, h_vel.reshape(-1)])
    on = np.zeros(prob.bank.shape[0], bool) if rows is None else rows.copy()
    sel, w, w_t, rhs_all = None, np.zeros(0), np.zeros(0), np.zeros(0)
    need = np.zeros(0, bool)
    if obst is not None and obst.pts.shape[0]:
        need = obst.radius > 0.0
        nom = prob.points(x0, np.zeros((t_count, 3))) if nominal is None else nominal
        d_nom = obst.offsets(nom)
        w = _normals(d_nom)
        w[..., 2] *= obst.scale[:, 2, None]  # (M, S, 3): row direction in world offsets
        sq = d_nom * d_nom
        both = sq[..., 0] + sq[..., 1] + sq[..., 2]  # (M, S, 2): a min over 2 is cheaper by hand
        near2 = np.minimum(both[..., 0], both[..., 1])
        sel = (near2 < (obst.radius + s.avoid_margin) ** 2) & need
        const = p0 + prob.seg_t[..., None] * v0  # (S, 2, 3) free motion of the check points
        # w . (p_own - p_other) >= R  ->  -w . (seg_gp U) <= w . (const - p_other) - R
        w_t = np.ascontiguousarray(w.transpose(1, 2, 0))  # (S, 3, M): batched products over S
        o_pts = obst.pts
        other = (o_pts[..., 0] * w[:, :, 0, None] + o_pts[..., 1] * w[:, :, 1, None]
                 + o_pts[..., 2] * w[:, :, 2, None])  # (M, S, 2)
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
        rid = np.concatenate([np.arange(6), 6 + np.flatnonzero(on)]
                             + ([] if av is None else [6 + on.size + av.ids]))
        vid = np.arange(n_var) if av is None else np.concatenate([np.arange(n_u + 2),
                                                                  n_u + 2 + av.steps])
        out = _qp(s, prob.p_diag[:n_var], prob.q[:n_var], g, h, a_eq, b_eq, lb_v, ub_v,
                  None if x_init is None else x_init[:n_var],
                  None if duals is None else duals.start(rid, vid))
        if out is None or not _own_rows_hold(out[0], g, h, a_eq, b_eq, lb_v, ub_v):
            return None
        x = out[0]
        if out[1] is not None:
            duals = _Duals.of(rid, out[1], vid)
        u = x[:n_u].reshape(t_count, 3)
        tau, room = float(x[n_u]), float(x[n_u + 1])
        new = _lazy_violations(prob, base + prob.g_pos @ x[:n_u], u,
                               v0 + prob.gv_inner @ u, room) & ~on
        added = bool(new.any())
        on |= new
        if sel is not None:
            missed = _uncertified(w_t, rhs_all, prob, u) & need & ~sel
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
                              model, on, solves, duals)
    return None


@dataclass(frozen=True)
class _Duals:
    """DAQP's multipliers of one QP, by row id ``rid`` (terminal 0-5, then ``6 + bank row``, then
    ``6 + bank size +`` the avoidance rows' ids) and variable id ``vid`` (``U``, tau, room, then
    ``3T + 2 + step``), and of the equalities: what the next QP on the same obstacles starts
    from."""

    rid: np.ndarray
    rlam: np.ndarray
    vid: np.ndarray
    vlam: np.ndarray
    ylam: np.ndarray

    @classmethod
    def of(cls, rid: np.ndarray, lam: np.ndarray, vid: np.ndarray) -> "_Duals":
        """From DAQP's multipliers ``lam`` (bounds, rows, equalities) of a QP with rows ``rid``
        and variables ``vid`` (both increasing)."""
        n_var = vid.size
        return cls(rid, lam[n_var:n_var + rid.size], vid, lam[:n_var], lam[-3:])

    def start(self, rid: np.ndarray, vid: np.ndarray) -> np.ndarray:
        """DAQP's ``dual_start`` for a QP with rows ``rid`` and variables ``vid``: the
        multipliers of the rows and bounds this one had, zero for the new ones."""
        return np.concatenate([_carry(self.vid, self.vlam, vid), _carry(self.rid, self.rlam, rid),
                               self.ylam])


def _carry(ids: np.ndarray, lam: np.ndarray, new: np.ndarray) -> np.ndarray:
    """``lam`` (on sorted ``ids``) at the ids ``new``; zero where absent."""
    if ids.size == 0:
        return np.zeros(new.size)
    pos = np.minimum(np.searchsorted(ids, new), ids.size - 1)
    return np.where(ids[pos] == new, lam[pos], 0.0)


@dataclass(frozen=True)
class _AvoidRows:
    """Avoidance rows of a QP: input part ``g_u`` (P, 3T), right-hand sides ``h`` (P,) m, the
    slack column of each row ``col`` (P,), the step of each slack column ``steps``, and the id of
    each row ``ids`` (``2 (m S + k) + end``: increasing, and the same for one ``Obstacles``)."""

    g_u: np.ndarray
    h: np.ndarray
    col: np.ndarray
    steps: np.ndarray
    ids: np.ndarray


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
    ids = np.repeat(2 * (mi * prob.S + ki), 2)
    ids[1::2] += 1
    if ki.min() == 0:
        keep = ~prob.skip[ki].reshape(-1)
        g_u, h_av, col, ids = g_u[keep], h_av[keep], col[keep], ids[keep]
    return _AvoidRows(g_u, h_av, col, steps, ids)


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
        sq = x * x  # the sum over 3 columns by hand: numpy's small-axis reduction is slower
        over = np.flatnonzero(sq[:, 0] + sq[:, 1] + sq[:, 2] > (bound * (1 + _NORM_RTOL)) ** 2)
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


def _uncertified(w_t: np.ndarray, rhs: np.ndarray, prob: AgentProblem,
                 u: np.ndarray) -> np.ndarray:
    """(M, S) segments whose row (directions ``w_t`` (S, 3, M), right-hand sides ``rhs``
    (M, S, 2)) the inputs ``u`` violate: the rows to add."""
    own = (prob.seg_flat @ u).reshape(prob.S, 2, 3)  # input part of the own check points
    short = -np.matmul(own, w_t) - rhs.transpose(1, 2, 0) > _TOL  # (S, 2, M)
    short[prob.skip] = False
    return (short[:, 0] | short[:, 1]).T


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
        trial = solve_qp(prob, x0, lo, hi, obst, pts, (best.u, delta), best.rows, best.u,
                         best.duals)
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
