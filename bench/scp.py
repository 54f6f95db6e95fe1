"""Benchmark of the SCP planner (guidance.scp).

Prints, in one run:
- the per-agent subproblem (Problem 2 for one agent, linearised about the final 200-agent plan),
  median and 95th percentile per qpsolvers back end;
- the same subproblem written plainly in cvxpy (states, inputs, dynamics, true second-order cones
  for the norm bounds, the same avoidance half-spaces) and solved with Clarabel: what a user
  would otherwise write; its median and the ratio to ours;
- the full 200-agent plan of one PSG iteration (5 x 5 bins of 2.5 m, 20 steps of 0.5 s,
  Rcol 250 mm), median of a few runs.

Run: ``python bench/scp.py [--agents 40] [--repeats 3]``.
"""

from __future__ import annotations

import argparse
import math
import time
import warnings

import numpy as np

from guidance.scp import AgentProblem, ScpSettings, others_from, plan, solve_agent, target_boxes
from guidance.trajectory import TrajectorySet


def psg_iteration(rng: np.random.Generator, n: int = 200, side: float = 2.5, z: float = 1.0):
    """Collision-free random start (>= 0.5 m apart) and one PSG step towards an 'I' (eq. 1, 3, 4
    with distances in bin steps); movers get a random point in their target bin."""

    def spaced(gen, sep, taken):
        while True:
            p = gen()
            if not taken or np.min(np.linalg.norm(np.array(taken) - p, axis=1)) >= sep:
                return p

    starts: list[np.ndarray] = []
    for _ in range(n):
        starts.append(spaced(lambda: rng.uniform(0.3, 5 * side - 0.3, 2), 0.5, starts))
    st = np.array(starts)
    cur = (np.minimum(st[:, 1] // side, 4) * 5 + np.minimum(st[:, 0] // side, 4)).astype(int)
    mask = np.zeros((5, 5))
    mask[0, :] = mask[4, :] = mask[:, 2] = 1.0
    pi = mask.reshape(-1) / mask.sum()
    f = np.bincount(cur, minlength=25) / n
    xi = math.sqrt(0.5 * np.sum((np.sqrt(pi) - np.sqrt(f)) ** 2))
    rc = np.array([(b // 5, b % 5) for b in range(25)], float)
    dis = np.linalg.norm(rc[:, None] - rc[None], axis=2)
    nxt = np.empty(n, int)
    for j in range(n):
        alpha = 1.0 - dis[cur[j]] / (dis[cur[j]].max() + 1.0)
        row = xi * pi * alpha / (pi @ alpha)
        row[cur[j]] += 1.0 - xi
        nxt[j] = rng.choice(25, p=row / row.sum())
    goals = st.copy()
    taken = [st[j] for j in range(n) if nxt[j] == cur[j]]
    for j in np.nonzero(nxt != cur)[0]:
        lo = np.array([nxt[j] % 5, nxt[j] // 5]) * side
        goals[j] = spaced(lambda: lo + rng.uniform(0.2, side - 0.2, 2), 0.45, taken)
        taken.append(goals[j])
    zc = np.full((n, 1), z)
    return np.hstack([st, zc]), np.hstack([goals, zc])


SETTINGS = ScpSettings(umax=2.0, vmax=4.0, rcol=0.25, dt=0.5, steps=20,
                       room_lo=(-0.5, -0.5, 0.0), room_hi=(13.0, 13.0, 3.0))


def cvxpy_subproblem(prob: AgentProblem, x0, lo, hi, others, normals, selected):
    """Problem 2 for one agent written plainly in cvxpy, solved with Clarabel; returns U (T, 3)."""
    import cvxpy as cp

    s = prob.settings
    t_count = prob.T
    dts = prob.pred.dts
    x = cp.Variable((t_count + 1, 6))
    u = cp.Variable((t_count, 3))
    cons = [x[0] == x0]
    for k in range(t_count):
        dt = dts[k]
        cons += [
            x[k + 1, :3] == x[k, :3] + dt * x[k, 3:] + 0.5 * dt**2 * u[k],
            x[k + 1, 3:] == x[k, 3:] + dt * u[k],
            cp.norm(u[k]) <= s.umax,
        ]
        if k >= 1:
            cons.append(cp.norm(x[k, 3:]) <= s.vmax)
    cons += [x[t_count, 3:] == 0, x[t_count, :3] >= lo, x[t_count, :3] <= hi,
             x[1:, :3] >= np.array(s.room_lo), x[1:, :3] <= np.array(s.room_hi)]
    sub = s.subsamples
    for m, seg in zip(*np.nonzero(selected)):
        k = seg // sub
        for end in (0, 1):
            if prob.skip[seg, end]:
                continue
            tau = prob.seg_t[seg, end] - prob.pred.times[k]
            p = x[k, :3] + tau * x[k, 3:] + 0.5 * tau**2 * u[k]
            cons.append(normals[m, seg] @ (p - others.pts[m, seg, end]) >= others.radius[m, seg])
    cost = cp.sum(cp.multiply(np.repeat(dts[:, None], 3, axis=1), cp.square(u)))
    problem = cp.Problem(cp.Minimize(cost), cons)
    problem.solve(solver=cp.CLARABEL)
    return None if u.value is None else np.asarray(u.value)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=40, help="subproblems timed per solver")
    ap.add_argument("--repeats", type=int, default=3, help="runs of the full 200-agent plan")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    starts, goals = psg_iteration(np.random.default_rng(7))

    plan_times = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        res = plan(starts, goals, None, SETTINGS)
        plan_times.append(time.perf_counter() - t)
    print(f"200-agent plan (one PSG iteration): median {np.median(plan_times):.3f} s over "
          f"{args.repeats} runs (min {min(plan_times):.3f} s); {res.iterations} sweeps, "
          f"{res.solves} QPs, converged {res.converged}, slack agents {len(res.slack_agents)}")

    # Subproblems: the agents that avoid others, linearised about the final plan.
    n = starts.shape[0]
    lo, hi = target_boxes(goals, n, SETTINGS)
    cases = []
    for j in range(1, n):
        tr = res.trajectories
        prob0 = AgentProblem(np.full(SETTINGS.steps, SETTINGS.dt), SETTINGS)
        pts_j = prob0.points(np.r_[starts[j], 0, 0, 0],
                             np.diff(tr[j].velocities, axis=0) / SETTINGS.dt)
        near = [i for i in range(j) if np.min(np.linalg.norm(
            tr[i].sample(prob0.seg_t.reshape(-1))[0] - pts_j.reshape(-1, 3), axis=1)) < 1.0]
        if near:
            cases.append((j, [tr[i] for i in near], pts_j))
        if len(cases) >= args.agents:
            break
    results: dict[str, list[float]] = {}
    sols: dict[str, list[np.ndarray]] = {}
    for solver in ("daqp", "osqp", "clarabel", "highs"):
        s = ScpSettings(**{**SETTINGS.__dict__, "solver": solver})
        prob = AgentProblem(np.full(s.steps, s.dt), s)
        times, us = [], []
        for j, trs, nom in cases:
            oth = others_from(prob, 0.0, trs)
            x0 = np.r_[starts[j], 0.0, 0.0, 0.0]
            t = time.perf_counter()
            out = solve_agent(prob, x0, lo[j], hi[j], oth, nom, agent=j)
            times.append(time.perf_counter() - t)
            us.append(out.u)
        results[solver] = times
        sols[solver] = us
    ref = sols["daqp"]
    print(f"per-agent subproblem ({len(cases)} agents, {SETTINGS.steps} steps, "
          f"{3 * SETTINGS.steps} variables):")
    for solver, times in results.items():
        diff = max(float(np.abs(a - b).max()) for a, b in zip(sols[solver], ref))
        print(f"  {solver:9s} median {1e3 * np.median(times):7.3f} ms   p95 "
              f"{1e3 * np.percentile(times, 95):7.3f} ms   max |U - U_daqp| {diff:.1e} m/s^2")

    # cvxpy + Clarabel, with the same linearised avoidance rows (taken from our solve).
    prob = AgentProblem(np.full(SETTINGS.steps, SETTINGS.dt), SETTINGS)
    cv_times, cv_diff = [], []
    for (j, trs, nom), u_ours in zip(cases, ref):
        oth = others_from(prob, 0.0, trs)
        x0 = np.r_[starts[j], 0.0, 0.0, 0.0]
        out = solve_agent(prob, x0, lo[j], hi[j], oth, nom, agent=j)
        t = time.perf_counter()
        u_cv = cvxpy_subproblem(prob, x0, lo[j], hi[j], oth, out.normals, out.selected)
        cv_times.append(time.perf_counter() - t)
        if u_cv is not None:
            p1, _ = prob.knots(x0, u_cv)
            p2, _ = prob.knots(x0, out.u)
            cv_diff.append(float(np.abs(p1 - p2).max()))
    ours = float(np.median(results[SETTINGS.solver]))
    cv = float(np.median(cv_times))
    worst = max(cv_diff, default=float("nan"))
    print(f"  cvxpy+clarabel median {1e3 * cv:7.3f} ms   p95 "
          f"{1e3 * np.percentile(cv_times, 95):7.3f} ms   (true cones; max position difference "
          f"to ours {worst:.4f} m)")
    print(f"ratio cvxpy+clarabel / ours ({SETTINGS.solver}) per subproblem: {cv / ours:.1f}x")

    # The ground station samples every plan at 50 Hz: one TrajectorySet.sample for 200 agents,
    # against a Python loop over Trajectory.sample.
    tset = TrajectorySet(res.trajectories)
    ts = np.linspace(0.0, 10.0, 500)
    t = time.perf_counter()
    for tt in ts:
        tset.sample(float(tt))
    vec = (time.perf_counter() - t) / ts.size
    t = time.perf_counter()
    for tt in ts[:50]:
        for tr in res.trajectories:
            tr.sample(float(tt))
    loop = (time.perf_counter() - t) / 50
    print(f"sampling 200 trajectories at one time: TrajectorySet {1e6 * vec:.0f} us, loop over "
          f"Trajectory.sample {1e6 * loop:.0f} us, ratio {loop / vec:.1f}x")


if __name__ == "__main__":
    main()
