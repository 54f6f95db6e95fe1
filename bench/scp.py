"""Benchmark of the SCP planner (guidance.scp): optimality, per-agent QP, 200-agent plan.

Prints, in one run, each figure with its baseline measured in the same run:

1. **Optimality** on issue 12's experiment A (Umax = Vmax = 1, T = 12 s, dt = 0.2 s, starts at rest
   at (+-1.6, +-1.6, 1), diagonal goals, bars at (+-0.8, +-0.8) of 0.5 m, Rcol 0.35, z in 0.5-2 m):
   ``J = sum_agents sum_k dt |u_k|^2`` of our plan against the issue's centralised optimum 0.7774
   and against a centralised SCP solved here with cvxpy + Clarabel (all agents at once, true norm
   cones, exact pairwise linearisation, iterated from our plan); the ellipsoid's cost too.
2. **Per-agent QP**: every QP the 200-agent plan solves, timed through qpsolvers (DAQP), median and
   95th percentile; the same QPs written in cvxpy and solved by Clarabel (a sample of them).
3. **200-agent plan** of one PSG iteration (5 x 5 bins of 2.5 m, 20 steps of 0.5 s, Rcol 250 mm):
   median of a few runs, wall clock and CPU time (the CPU time is the figure on a shared
   machine); baseline: the same plan with Clarabel as the QP back end.

Run: ``nice python bench/scp.py [--repeats 3] [--cvxpy-sample 40]``.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

import guidance.agent_qp as agent_qp
from guidance.certificate import certify, certify_bars
from guidance.scp import ScpSettings, plan

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from test_scp import _psg_iteration  # noqa: E402  (the tests' PSG iteration, one definition)

REFERENCE_J = 0.7774  # issue 12: centralised optimum with exact norm cones
BARS = np.array([[0.8, 0.8], [-0.8, 0.8], [-0.8, -0.8], [0.8, -0.8]])
STARTS = np.array([[1.6, 1.6, 1.0], [-1.6, 1.6, 1.0], [-1.6, -1.6, 1.0], [1.6, -1.6, 1.0]])
GOALS = np.column_stack([-STARTS[:, :2], STARTS[:, 2]])
A_SETTINGS = ScpSettings(umax=1.0, vmax=1.0, rcol=0.35, obstacle_radius=0.5, dt=0.2, steps=60,
                         room_lo=(-3.0, -3.0, 0.5), room_hi=(3.0, 3.0, 2.0), max_iters=30,
                         goal_tolerance=1e-3)
SWARM = ScpSettings(umax=2.0, vmax=4.0, rcol=0.25, dt=0.5, steps=20,
                    room_lo=(-0.5, -0.5, 0.0), room_hi=(13.0, 13.0, 3.0))


def energy(trajs, dt: float) -> float:
    """J = sum over agents and steps of dt |u|^2."""
    return float(sum(np.sum(dt * np.sum(tr.accelerations[:-1] ** 2, axis=1)) for tr in trajs))


def centralised(u0: np.ndarray, s: ScpSettings, iters: int = 15) -> float:
    """All agents at once in cvxpy (states, true cones, room, bars and pairs linearised about the
    previous iterate at every knot), iterated from ``u0`` (N, T, 3) until J settles."""
    import cvxpy as cp

    n, t_count = u0.shape[0], u0.shape[1]
    dt = s.dt
    # The knots are 0.2 s apart at <= 1 m/s: 0.1 m between them; the pair and bar radii are
    # inflated by the chord dip of constant acceleration (a h^2 / 8) like ours.
    r_pair, r_bar = s.rcol + 2 * s.umax * dt**2 / 8, s.obstacle_radius + s.umax * dt**2 / 8
    x0 = np.hstack([STARTS, np.zeros((n, 3))])
    pbar = None
    j_prev = np.inf
    u_val = u0
    for _ in range(iters):
        from guidance.dynamics import Prediction
        pred = Prediction.build(np.full(t_count, dt))
        if pbar is None:
            pbar = np.array([pred.knots(x0[j], u_val[j])[0] for j in range(n)])
        x = [cp.Variable((t_count + 1, 6)) for _ in range(n)]
        u = [cp.Variable((t_count, 3)) for _ in range(n)]
        cons = []
        for j in range(n):
            cons += [x[j][0] == x0[j], x[j][1:, :3] == x[j][:-1, :3] + dt * x[j][:-1, 3:]
                     + 0.5 * dt**2 * u[j], x[j][1:, 3:] == x[j][:-1, 3:] + dt * u[j],
                     cp.norm(u[j], axis=1) <= s.umax, cp.norm(x[j][:, 3:], axis=1) <= s.vmax,
                     x[j][t_count, 3:] == 0, x[j][t_count, :3] == GOALS[j],
                     x[j][:, 2] >= s.room_lo[2], x[j][:, 2] <= s.room_hi[2]]
            for b in BARS:
                nb = pbar[j, 1:, :2] - b
                nb /= np.linalg.norm(nb, axis=1, keepdims=True)
                cons.append(cp.sum(cp.multiply(nb, x[j][1:, :2] - b), axis=1) >= r_bar)
            for i in range(j):
                d = pbar[j] - pbar[i]
                nd = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
                cons.append(cp.sum(cp.multiply(nd[1:], x[j][1:, :3] - x[i][1:, :3]), axis=1)
                            >= r_pair)
        cost = sum(dt * cp.sum_squares(uj) for uj in u)
        prob = cp.Problem(cp.Minimize(cost), cons)
        prob.solve(solver=cp.CLARABEL)
        if prob.status not in ("optimal", "optimal_inaccurate"):
            return float("nan")
        pbar = np.array([xj.value[:, :3] for xj in x])
        j_now = float(prob.value)
        if abs(j_prev - j_now) < 1e-6:
            break
        j_prev = j_now
    return j_now


def optimality() -> None:
    t = time.perf_counter()
    res = plan(STARTS, GOALS, BARS, A_SETTINGS)
    wall = time.perf_counter() - t
    j_ours = energy(res.trajectories, A_SETTINGS.dt)
    pair = certify(res.trajectories, A_SETTINGS.rcol, t_from=0.0)
    bar = certify_bars(res.trajectories, BARS, A_SETTINGS.obstacle_radius, t_from=0.0)
    u0 = np.array([tr.accelerations[:-1] for tr in res.trajectories])
    t = time.perf_counter()
    j_central = centralised(u0, A_SETTINGS)
    wall_c = time.perf_counter() - t
    print("1. optimality, issue 12's experiment A (sphere):")
    print(f"   ours J = {j_ours:.4f} in {wall:.2f} s ({res.solves} QPs); certified: pairs "
          f"{pair.ok}, bars {bar.ok} (closest bar {bar.closest_separation:.3f} m)")
    print(f"   ratio to the issue's centralised optimum {REFERENCE_J}: {j_ours / REFERENCE_J:.4f}")
    print(f"   centralised cvxpy+Clarabel SCP from our plan, same run: J = {j_central:.4f} in "
          f"{wall_c:.1f} s; ratio ours / centralised {j_ours / j_central:.4f}")
    ell = ScpSettings(**{**A_SETTINGS.__dict__, "separation": "ellipsoid",
                         "vertical_radius": 0.8})
    res_e = plan(STARTS, GOALS, BARS, ell)
    cert_e = certify(res_e.trajectories, 0.35, 0.8, t_from=0.0)
    print(f"   with the 0.35 m x 0.8 m ellipsoid: J = {energy(res_e.trajectories, ell.dt):.4f}, "
          f"certified {cert_e.ok}")


def qp_times(repeats: int, sample: int) -> None:
    starts, goals, _ = _psg_iteration(np.random.default_rng(7))
    captured: list[tuple] = []
    times: list[float] = []
    original = agent_qp._qp

    def timed(*args):
        t = time.perf_counter()
        x = original(*args)
        times.append(time.perf_counter() - t)
        captured.append(args)
        return x

    plan_times, cpu_times = [], []
    for r in range(repeats):
        agent_qp._qp = timed if r == 0 else original
        t, c = time.perf_counter(), time.process_time()
        res = plan(starts, goals, None, SWARM)
        plan_times.append(time.perf_counter() - t)
        cpu_times.append(time.process_time() - c)
    agent_qp._qp = original
    ours = float(np.median(times))
    print(f"2. per-agent QP (the {len(times)} QPs of one 200-agent plan, {SWARM.solver} through "
          f"qpsolvers): median {1e3 * ours:.3f} ms, p95 {1e3 * np.percentile(times, 95):.3f} ms")
    import cvxpy as cp

    rng = np.random.default_rng(0)
    pick = rng.choice(len(captured), size=min(sample, len(captured)), replace=False)
    cv_times = []
    for k in pick:
        _, p_diag, q, g, h, a, b, lb, ub = captured[k][:9]
        x = cp.Variable(q.size)
        cons = [g @ x <= h, a @ x == b, x >= lb]
        fin = np.isfinite(ub)
        if fin.any():
            cons.append(x[np.flatnonzero(fin)] <= ub[fin])
        t = time.perf_counter()
        cp.Problem(cp.Minimize(0.5 * cp.sum(cp.multiply(p_diag, cp.square(x))) + q @ x),
                   cons).solve(solver=cp.CLARABEL)
        cv_times.append(time.perf_counter() - t)
    cv = float(np.median(cv_times))
    print(f"   the same QPs in cvxpy + Clarabel ({len(pick)} of them): median {1e3 * cv:.3f} ms; "
          f"ratio cvxpy+Clarabel / ours {cv / ours:.1f}x")
    base = ScpSettings(**{**SWARM.__dict__, "solver": "clarabel"})
    t, c = time.perf_counter(), time.process_time()
    res_c = plan(starts, goals, None, base)
    wall_c, cpu_c = time.perf_counter() - t, time.process_time() - c
    med, cpu = float(np.median(plan_times)), float(np.median(cpu_times))
    print(f"3. 200-agent plan of one PSG iteration: median {med:.3f} s wall, {cpu:.3f} s CPU over "
          f"{repeats} runs ({res.solves} QPs, {res.iterations} rounds, converged {res.converged}, "
          f"certified closest {res.min_separation:.3f} m)")
    print(f"   baseline, the same planner with Clarabel through qpsolvers: {wall_c:.3f} s wall, "
          f"{cpu_c:.3f} s CPU ({res_c.solves} QPs); ratio {cpu_c / cpu:.1f}x; the QPs alone in "
          f"cvxpy+Clarabel would take about {len(times) * cv:.1f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="runs of the 200-agent plan")
    ap.add_argument("--cvxpy-sample", type=int, default=40, help="QPs re-solved in cvxpy")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    optimality()
    qp_times(args.repeats, args.cvxpy_sample)


if __name__ == "__main__":
    main()
