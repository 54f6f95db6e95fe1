"""SCP planner (guidance.scp): the paper's experiment A, the 200-agent PSG iteration, solvers,
infeasibility. Everything is checked on the continuous trajectory sampled every 10 ms."""

import dataclasses
import math

import numpy as np
import pytest

from drones.config import ConfigError, from_table
from guidance.agent_problem import AgentProblem, Obstacles
from guidance.agent_qp import solve_agent
from guidance.certificate import certify, min_separation
from guidance.scp import ScpSettings, Target, inner_ball_polytope, plan
from guidance.separation import scaled_separation
from guidance.slots import assign_slots
from guidance.trajectory import Trajectory, TrajectorySet

DT_CHECK = 0.01


def _sampled(trajs, t_end):
    ts = TrajectorySet(trajs)
    times = np.arange(0.0, t_end + DT_CHECK / 2, DT_CHECK)
    p, v, a = (np.array(x) for x in zip(*(ts.sample(t) for t in times)))
    return times, p, v, a


def _min_pair(p):
    n = p.shape[1]
    iu = np.triu_indices(n, 1)
    d = np.linalg.norm(p[:, iu[0]] - p[:, iu[1]], axis=2)
    return float(d.min())


# --- experiment A (paper Section V): 4 agents cross a square of 4 bars ------------------------
# A 250 mm quadrotor indoors: Umax 2 m/s^2, Vmax 1 m/s; flight altitude 1.0 m; bars at the
# corners of a 1600 mm square; each agent starts 0.5 m outside a corner (on the diagonal) and
# goes to the point outside the opposite corner, so all four cross the square at once.
HALF = 0.8
CORNER = 1.3
Z = 1.0
BARS = np.array([[-HALF, -HALF], [HALF, -HALF], [HALF, HALF], [-HALF, HALF]])
STARTS_A = np.array([[-CORNER, -CORNER, Z], [CORNER, -CORNER, Z], [CORNER, CORNER, Z],
                     [-CORNER, CORNER, Z]])
GOALS_A = np.column_stack([-STARTS_A[:, :2], np.full(4, Z)])
SETTINGS_A = ScpSettings(umax=2.0, vmax=1.0, rcol=0.35, obstacle_radius=0.5, dt=0.2, steps=50,
                         room_lo=(-3.0, -3.0, 0.0), room_hi=(3.0, 3.0, 3.0), max_iters=20)


@pytest.fixture(scope="module")
def plan_a():
    return plan(STARTS_A, GOALS_A, BARS, SETTINGS_A)


def test_experiment_a_is_collision_free_and_feasible(plan_a):
    res = plan_a
    assert res.converged, res.events
    assert res.events == ()
    t_end = SETTINGS_A.steps * SETTINGS_A.dt + 1.0
    _, p, v, a = _sampled(res.trajectories, t_end)
    assert _min_pair(p) >= 0.35
    bar_d = np.linalg.norm(p[:, :, None, :2] - BARS[None, None], axis=3)
    assert bar_d.min() >= 0.5
    assert np.linalg.norm(a, axis=2).max() <= 2.0 * (1 + 1e-6)
    assert np.linalg.norm(v, axis=2).max() <= 1.0 * (1 + 1e-6)
    # Ends within 5 cm of the goal, at rest.
    assert np.linalg.norm(p[-1] - GOALS_A, axis=1).max() <= 0.05
    assert np.abs(v[-1]).max() < 1e-9
    # The straight lines would have hit the bars and each other: the plan had to bend.
    lengths = [np.linalg.norm(np.diff(p[:, j], axis=0), axis=1).sum() for j in range(4)]
    assert min(lengths) > np.linalg.norm(GOALS_A[0] - STARTS_A[0]) + 0.05


def test_osqp_matches_default_solver_within_1mm():
    # Two agents swap places past a bar: the same plan from OSQP (tight tolerance, polishing,
    # warm start) and from the default DAQP.
    assert ScpSettings().solver == "daqp"
    starts = np.array([[-1.5, -0.1, 1.0], [1.5, 0.1, 1.0]])
    goals = np.array([[1.5, 0.0, 1.0], [-1.5, 0.0, 1.0]])
    bars = np.array([[0.0, 0.9]])
    base = dict(dt=0.3, steps=20, room_lo=(-3, -3, 0), room_hi=(3, 3, 3))
    res = {name: plan(starts, goals, bars, ScpSettings(**base, solver=name))
           for name in ("daqp", "osqp")}
    times = np.arange(0.0, 7.0, DT_CHECK)
    for name, r in res.items():
        assert r.converged and r.events == (), name
        _, p, _, _ = _sampled(r.trajectories, 7.0)
        assert _min_pair(p) >= 0.35
    for a, b in zip(res["daqp"].trajectories, res["osqp"].trajectories):
        assert np.abs(a.sample(times)[0] - b.sample(times)[0]).max() <= 1e-3


# --- 200 agents, one PSG iteration of the paper's simulation (Section IV) ---------------------
def _psg_iteration(rng, n=200, side=2.5, z=1.0):
    """A collision-free random start (>= 0.5 m apart) and one PSG step (eq. 1, 3, 4, distances in
    bin steps) towards the paper's 'I' over 5 x 5 bins; movers get a random point in their target
    bin (>= 0.45 m from every other end point); agents that stay keep their position."""
    def spaced(gen, sep, taken):
        while True:
            p = gen()
            if not taken or np.min(np.linalg.norm(np.array(taken) - p, axis=1)) >= sep:
                return p
    starts = []
    for _ in range(n):
        starts.append(spaced(lambda: rng.uniform(0.3, 5 * side - 0.3, 2), 0.5, starts))
    starts = np.array(starts)
    cur = (np.minimum(starts[:, 1] // side, 4) * 5
           + np.minimum(starts[:, 0] // side, 4)).astype(int)
    mask = np.zeros((5, 5))
    mask[0, :] = mask[4, :] = mask[:, 2] = 1.0
    pi = mask.reshape(-1) / mask.sum()
    f = np.bincount(cur, minlength=25) / n
    xi = math.sqrt(0.5 * np.sum((np.sqrt(pi) - np.sqrt(f)) ** 2))
    rc = np.array([(b // 5, b % 5) for b in range(25)], float)
    dis = np.linalg.norm(rc[:, None] - rc[None], axis=2)
    goals = starts.copy()
    taken = []
    movers = []
    nxt = np.empty(n, int)
    for j in range(n):
        alpha = 1.0 - dis[cur[j]] / (dis[cur[j]].max() + 1.0)
        row = xi * pi * alpha / (pi @ alpha)
        row[cur[j]] += 1.0 - xi
        nxt[j] = rng.choice(25, p=row / row.sum())
    taken = [starts[j] for j in range(n) if nxt[j] == cur[j]]
    for j in np.nonzero(nxt != cur)[0]:
        lo = np.array([nxt[j] % 5, nxt[j] // 5]) * side
        goals[j] = spaced(lambda: lo + rng.uniform(0.2, side - 0.2, 2), 0.45, taken)
        taken.append(goals[j])
        movers.append(j)
    zc = np.full((n, 1), z)
    return np.hstack([starts, zc]), np.hstack([goals, zc]), len(movers)


def test_200_agents_one_psg_iteration_keep_rcol(capsys):
    starts, goals, movers = _psg_iteration(np.random.default_rng(7))
    assert movers > 60
    s = ScpSettings(umax=2.0, vmax=4.0, rcol=0.25, dt=0.5, steps=20,
                    room_lo=(-0.5, -0.5, 0.0), room_hi=(13.0, 13.0, 3.0))
    res = plan(starts, goals, None, s)
    capped = sorted({e.agent for e in res.events if e.kind == "iteration_cap"})
    with capsys.disabled():
        print(f"\n200 agents: {movers} move, {res.iterations} sweeps, {res.solves} QPs, "
              f"iteration cap {len(capped)}, slack {len(res.slack_agents)}")
    assert res.slack_agents == ()
    assert capped == []
    times = np.arange(0.0, 10.0 + DT_CHECK / 2, DT_CHECK)
    ts = TrajectorySet(res.trajectories)
    iu = np.triu_indices(200, 1)
    worst = min(
        float(np.linalg.norm(p[iu[0]] - p[iu[1]], axis=1).min())
        for p in (ts.sample(t)[0] for t in times)
    )
    assert worst >= 0.25
    ends = np.array([tr.final_position for tr in res.trajectories])
    assert np.linalg.norm(ends - goals, axis=1).max() <= s.goal_tolerance + 1e-9


def test_exactly_symmetric_swap_keeps_right_in_one_roundabout():
    # Six agents swap antipodal places through the centre: every pair meets head-on, and the
    # straight nominals all pass through one point at one time (the degenerate linearisation).
    # The symmetry is broken once, in the initial guess (every agent keeps right of every other):
    # all six turn the same way round the centre, in their flight plane. (Linearised about the
    # straight lines instead, they pass over and under each other, both ways round.)
    a = np.linspace(0.0, 2 * np.pi, 6, endpoint=False)
    starts = np.column_stack([2 * np.cos(a), 2 * np.sin(a), np.full(6, 1.0)])
    goals = starts * np.array([-1.0, -1.0, 1.0])
    s = ScpSettings(dt=0.2, steps=40, room_lo=(-5, -5, 0), room_hi=(5, 5, 3))
    res = plan(starts, goals, None, s)
    assert res.converged and res.events == ()
    _, p, v, a_ = _sampled(res.trajectories, 9.0)
    assert _min_pair(p) >= 0.35
    assert np.linalg.norm(v, axis=2).max() <= 1.0 * (1 + 1e-6)
    assert np.linalg.norm(a_, axis=2).max() <= 2.0 * (1 + 1e-6)
    assert np.linalg.norm(p[-1] - goals, axis=1).max() <= 0.05
    spin = np.sum(p[..., 0] * v[..., 1] - p[..., 1] * v[..., 0], axis=0) * DT_CHECK  # (6,)
    assert spin.min() > -0.05 and spin.sum() > 6.0  # one roundabout, counter-clockwise
    assert np.abs(p[..., 2] - 1.0).max() < 0.01  # in the flight plane


def test_agent_qp_keeps_rcol_between_coarse_samples():
    # One agent's QP against a neighbour that zig-zags at umax (steps of 0.8 s, one segment per
    # step): the neighbour bulges 0.16 m towards it between the samples. The radius inflated by the
    # chord dip (a h^2 / 8) keeps Rcol on the continuous trajectory, exactly (without it: 0.24 m).
    s = ScpSettings(umax=2.0, vmax=1.5, rcol=0.35, dt=0.8, steps=10, subsamples=1,
                    room_lo=(-5, -5, 0), room_hi=(5, 5, 3))
    prob = AgentProblem(np.full(s.steps, s.dt), s)
    acc = np.array([[0.0, 2.0 * (-1) ** k, 0.0] for k in range(10)])
    other = Trajectory.from_inputs(0.0, np.full(10, 0.8), np.array([-4.0, 0, 1.0, 1.0, -0.8, 0]),
                                   acc)
    pts = other.sample(prob.seg_t.reshape(-1))[0].reshape(prob.S, 2, 3)
    obst = Obstacles(pts[None], (s.rcol + prob.infl_agent)[None], np.array([[1.0, 1.0, 1.0]]),
                     np.array([0]))
    for y in (0.40, 0.45, 0.50):
        p0 = np.array([0.4, y, 1.0])
        out = solve_agent(prob, np.r_[p0, 0, 0, 0], p0 - 0.3, p0 + 0.3, obst)
        assert out.sigma == 0.0
        own = Trajectory.from_inputs(0.0, prob.pred.dts, np.r_[p0, 0, 0, 0], out.u)
        _, d = min_separation(own, other, s.rcol, t_from=0.0)
        assert d >= s.rcol
        _, p, _, _ = _sampled([own, other], 8.0)
        assert np.linalg.norm(p[:, 0] - p[:, 1], axis=1).min() >= s.rcol


def test_an_agent_at_rest_and_clear_stays_without_a_qp_and_dodges_when_crossed():
    # Zero inputs cost nothing and violate nothing: the optimum, returned without a QP. An agent
    # flying straight through the spot makes it solve, and its plan keeps Rcol on the continuous
    # trajectory (exact minimum); a horizontal scale other than 1 is refused.
    s = ScpSettings(umax=2.0, vmax=2.0, rcol=0.25, dt=0.5, steps=12,
                    room_lo=(-5, -5, 0), room_hi=(5, 5, 3))
    prob = AgentProblem(np.full(s.steps, s.dt), s)
    p0 = np.array([0.0, 0.0, 1.0])
    x0 = np.r_[p0, 0.0, 0.0, 0.0]
    radius = (s.rcol + prob.infl_agent)[None]
    held = Obstacles(np.broadcast_to([0.6, 0.0, 1.0], (1, prob.S, 2, 3)).copy(), radius,
                     np.array([[1.0, 1.0, 1.0]]), np.array([0]))
    out = solve_agent(prob, x0, p0 - 0.05, p0 + 0.05, held)
    assert out.solves == 0 and out.converged and not out.u.any()
    crossing = Trajectory.from_inputs(0.0, prob.pred.dts, np.array([-3.0, 0.05, 1.0, 1.0, 0, 0]),
                                      np.zeros((s.steps, 3)))
    pts = crossing.sample(prob.seg_t.reshape(-1))[0].reshape(prob.S, 2, 3)
    out = solve_agent(prob, x0, p0 - 0.05, p0 + 0.05,
                      Obstacles(pts[None], radius, np.array([[1.0, 1.0, 1.0]]), np.array([0])))
    assert out.solves > 0 and out.sigma == 0.0
    own = Trajectory.from_inputs(0.0, prob.pred.dts, x0, out.u)
    assert min_separation(own, crossing, s.rcol, t_from=0.0)[1] >= s.rcol
    with pytest.raises(ValueError, match="horizontal scale"):
        Obstacles(pts[None], radius, np.array([[2.0, 1.0, 1.0]]), np.array([0]))


def test_an_agent_without_solution_brakes_and_the_others_plan_around_it():
    # Agent 1 is measured at 3 m/s with vmax 1 m/s: no plan exists; it brakes at umax and stops
    # 2.25 m on, where agent 0 (higher priority, which the paper's order never asks to avoid it)
    # was going to cross. The certificate of every returned plan sends agent 0 round the brake.
    s = ScpSettings(umax=2.0, vmax=1.0, rcol=0.35, dt=0.2, steps=30,
                    room_lo=(-5, -5, 0), room_hi=(5, 5, 3))
    starts = np.array([[2.25, -1.5, 1.0, 0, 0, 0], [0.0, 0.0, 1.0, 3.0, 0, 0]])
    goals = np.array([[2.25, 1.5, 1.0], [3.0, 0.0, 1.0]])
    res = plan(starts, goals, None, s)
    assert [(e.agent, e.kind) for e in res.events] == [(1, "fallback_brake")]
    assert res.trajectories[1].final_position == pytest.approx([2.25, 0.0, 1.0])
    _, d = min_separation(*res.trajectories, s.rcol, t_from=0.0)
    assert d >= s.rcol
    _, p, _, _ = _sampled(res.trajectories, 7.0)
    assert np.linalg.norm(p[:, 0] - p[:, 1], axis=1).min() >= s.rcol
    assert np.linalg.norm(p[-1, 0] - goals[0]) <= 0.05


def test_200_agents_into_whole_bins():
    # The same PSG iteration with the bins themselves as targets (as PSG-MPC flies it): free to
    # rest anywhere in their bin, arrivals would line up along the near edges; each agent gets its
    # own terminal slot in its bin (assigned at the hand-off), and everyone gets in without slack.
    starts, goals, _ = _psg_iteration(np.random.default_rng(7))
    side = 2.5
    cell = np.minimum(goals[:, :2] // side, 4)
    lo = np.column_stack([cell * side, np.full(200, 0.5)])
    hi = np.column_stack([(cell + 1) * side, np.full(200, 1.5)])
    s = ScpSettings(umax=2.0, vmax=4.0, rcol=0.25, dt=0.5, steps=20,
                    room_lo=(-0.5, -0.5, 0.0), room_hi=(13.0, 13.0, 3.0))
    slots, got = assign_slots(starts, lo, hi, 2.0 * s.rcol, 1.25 * s.rcol,
                              s.goal_tolerance)  # the hand-off
    assert got.all()
    res = plan(starts, slots, None, s)
    assert res.slack_agents == () and res.converged
    ends = np.array([tr.final_position for tr in res.trajectories])
    assert np.all(ends >= lo - 1e-6) and np.all(ends <= hi + 1e-6)
    gaps = np.linalg.norm(ends[:, None] - ends[None], axis=2) + 9.0 * np.eye(200)
    assert gaps.min() >= s.rcol  # (2 rcol within a bin; arrivals rcol inside its edges)
    ts = TrajectorySet(res.trajectories)
    iu = np.triu_indices(200, 1)
    worst = min(float(np.linalg.norm(p[iu[0]] - p[iu[1]], axis=1).min())
                for p in (ts.sample(t)[0] for t in np.arange(0.0, 10.0 + DT_CHECK / 2, DT_CHECK)))
    assert worst >= 0.25


# --- the parts --------------------------------------------------------------------------------
@pytest.mark.parametrize("faces,rings", [(3, 2), (8, 2), (12, 4), (24, 6)])
def test_polytope_is_inscribed_in_the_ball(faces, rings):
    normals, offsets = inner_ball_polytope(faces, rings)
    assert normals.shape == (faces * rings, 3)
    dirs = np.random.default_rng(0).normal(size=(20000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    proj = dirs @ normals.T
    radius = np.min(np.where(proj > 1e-12, offsets / np.maximum(proj, 1e-12), np.inf), axis=1)
    assert radius.max() <= 1.0 + 1e-12  # every boundary point inside the unit ball
    # Horizontally the loss is at most cos(pi/faces); straight up it is none.
    horiz = np.array([[math.cos(a), math.sin(a), 0.0] for a in np.linspace(0, 2 * np.pi, 360)])
    ph = horiz @ normals.T
    rh = np.min(np.where(ph > 1e-12, offsets / np.maximum(ph, 1e-12), np.inf), axis=1)
    assert rh.min() >= math.cos(math.pi / faces) - 1e-12
    up = normals @ np.array([0, 0, 1.0])
    assert np.min(offsets[up > 0] / up[up > 0]) == pytest.approx(1.0)


def test_box_target_and_room():
    s = ScpSettings(room_lo=(-1.0, -1.0, 0.0), room_hi=(1.0, 1.0, 2.0), dt=0.25, steps=24)
    box = Target.box((0.2, 0.2, 0.8), (0.9, 0.9, 1.2))
    res = plan(np.array([[-0.8, -0.8, 1.0]]), [box], None, s)
    assert res.events == ()
    _, p, v, _ = _sampled(res.trajectories, 7.0)
    end = p[-1, 0]
    assert np.all(end >= np.array(box.lo) + s.target_margin - 1e-6)
    assert np.all(end <= np.array(box.hi) - s.target_margin + 1e-6)
    assert np.all(p >= np.array(s.room_lo) - 1e-9) and np.all(p <= np.array(s.room_hi) + 1e-9)


def test_start_closer_than_rcol_is_reported_and_resolved():
    s = ScpSettings(rcol=0.35, dt=0.2, steps=30, room_lo=(-3, -3, 0), room_hi=(3, 3, 3))
    starts = np.array([[0.0, 0.0, 1.0], [0.2, 0.0, 1.0]])
    goals = np.array([[1.5, 0.0, 1.0], [-1.5, 0.0, 1.0]])
    res = plan(starts, goals, None, s)
    kinds = {(e.agent, e.kind) for e in res.events}
    assert (1, "start_conflict") in kinds
    ev = next(e for e in res.events if e.kind == "start_conflict")
    assert ev.time == 0.0 and ev.amount == pytest.approx(0.2)
    times, p, _, _ = _sampled(res.trajectories, 7.0)
    d = np.linalg.norm(p[:, 0] - p[:, 1], axis=1)
    assert d[times >= 1.0].min() >= 0.35 - 1e-6  # separated after the first second
    assert np.linalg.norm(p[-1] - goals, axis=1).max() <= 0.05


def test_unreachable_target_is_reported_and_the_plan_still_ends_at_rest():
    s = ScpSettings(umax=2.0, vmax=1.0, dt=0.2, steps=10,
                    room_lo=(-30, -30, 0), room_hi=(30, 30, 3))
    res = plan(np.array([[0.0, 0.0, 1.0]]), np.array([[20.0, 0.0, 1.0]]), None, s)
    ev = [e for e in res.events if e.kind == "unreachable_target"]
    assert len(ev) == 1 and ev[0].agent == 0 and ev[0].time == pytest.approx(2.0)
    tr = res.trajectories[0]
    _, p, v, a = _sampled([tr], 3.0)
    assert np.linalg.norm(a, axis=2).max() <= 2.0 * (1 + 1e-6)
    assert np.linalg.norm(v, axis=2).max() <= 1.0 * (1 + 1e-6)
    assert np.abs(v[-1]).max() < 1e-9
    assert p[-1, 0, 0] > 1.0  # it went as far as it could


def test_infeasible_qp_falls_back_to_braking():
    # Measured at 6 m/s with vmax 1 m/s and umax 2 m/s^2: no plan can respect vmax after one step.
    s = ScpSettings(umax=2.0, vmax=1.0, dt=0.2, steps=20,
                    room_lo=(-30, -30, 0), room_hi=(30, 30, 3))
    res = plan(np.array([[0.0, 0.0, 1.0, 6.0, 0.0, 0.0]]), np.array([[2.0, 0.0, 1.0]]), None, s)
    ev = [e for e in res.events if e.kind == "fallback_brake"]
    assert len(ev) == 1 and ev[0].agent == 0 and ev[0].time == 0.0
    tr = res.trajectories[0]
    assert np.linalg.norm(tr.accelerations, axis=1).max() <= 2.0 * (1 + 1e-9)
    assert tr.sample(4.0)[1] == pytest.approx(np.zeros(3), abs=1e-9)


def test_target_on_an_obstacle_misses_the_target_not_the_obstacle():
    # Agent 0 is sent to where a lost (inactive) agent hovers: the plan must keep Rcol from it and
    # report the target as unreachable, with the agent and the time.
    starts = np.array([[-1.5, 0.0, 1.0], [0.0, 0.0, 1.0]])
    goals = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    s = ScpSettings(dt=0.2, steps=30, room_lo=(-3, -3, 0), room_hi=(3, 3, 3))
    res = plan(starts, goals, None, s, active=np.array([True, False]))
    ev = [e for e in res.events if e.kind == "unreachable_target"]
    assert ev and ev[0].agent == 0 and ev[0].time == pytest.approx(6.0)
    assert 0 in res.slack_agents
    _, p, v, _ = _sampled(res.trajectories, 7.0)
    assert np.linalg.norm(p[:, 0] - starts[1], axis=1).min() >= 0.35 - 1e-6
    assert np.abs(v[-1]).max() < 1e-9


def test_inactive_agent_is_an_obstacle_or_ignored():
    starts = np.array([[-1.5, 0.0, 1.0], [0.0, 0.0, 1.0]])
    goals = np.array([[1.5, 0.0, 1.0], [0.0, 0.0, 1.0]])
    active = np.array([True, False])
    base = dict(dt=0.2, steps=30, room_lo=(-3, -3, 0), room_hi=(3, 3, 3))
    res = plan(starts, goals, None, ScpSettings(**base), active=active)
    _, p, _, _ = _sampled(res.trajectories, 7.0)
    assert np.linalg.norm(p[:, 0] - starts[1], axis=1).min() >= 0.35
    assert np.array_equal(res.trajectories[1].positions, starts[1:2])
    ign = plan(starts, goals, None, ScpSettings(**base, inactive="ignore"), active=active)
    _, p, _, _ = _sampled(ign.trajectories, 7.0)
    assert np.linalg.norm(p[:, 0] - starts[1], axis=1).min() < 0.05


def test_settings_validate_through_the_config_loader():
    import hil.run.config  # noqa: F401  (names the planner's keys with their units)

    s = from_table(ScpSettings, {"umax_m_s2": 3.0, "faces": 16, "separation": "ellipsoid",
                                 "vertical_radius_m": 0.8}, "exp.toml", "scp")
    assert s.umax == 3.0 and s.faces == 16 and s.rz == 0.8
    with pytest.raises(ConfigError, match="scp.rcol_m"):
        from_table(ScpSettings, {"rcol_m": -0.1}, "exp.toml", "scp")
    with pytest.raises(ConfigError, match="not available"):
        from_table(ScpSettings, {"solver": "gurobi"}, "exp.toml", "scp")
    with pytest.raises(ConfigError, match="room_lo"):
        from_table(ScpSettings, {"room_lo_m": [0, 0, 5], "room_hi_m": [1, 1, 1]}, "exp.toml",
                   "scp")
    with pytest.raises(ConfigError, match="separation"):
        from_table(ScpSettings, {"separation": "cylinder"}, "exp.toml", "scp")


def test_experiment_a_with_the_downwash_ellipsoid_keeps_every_pair_out_of_it():
    # Issue 14: with the 0.35 m x 0.8 m ellipsoid no pair of experiment A comes inside it, on the
    # continuous trajectory (exact certificate and 10 ms samples), and the bars are kept.
    s = dataclasses.replace(SETTINGS_A, separation="ellipsoid", vertical_radius=0.8)
    res = plan(STARTS_A, GOALS_A, BARS, s)
    assert res.converged and res.events == ()
    cert = certify(res.trajectories, 0.35, 0.8, t_from=0.0)
    assert cert.ok
    _, p, _, _ = _sampled(res.trajectories, s.steps * s.dt + 1.0)
    iu = np.triu_indices(4, 1)
    assert scaled_separation(p[:, iu[0]] - p[:, iu[1]], 0.35, 0.8).min() >= 0.35
    assert np.linalg.norm(p[:, :, None, :2] - BARS[None, None], axis=3).min() >= 0.5


def test_downwash_ellipsoid_keeps_a_vehicle_out_of_the_wake_of_one_above():
    # Head-on at 1.0 m and 1.5 m: the sphere (0.35 m) lets them pass one over the other, 0.5 m
    # apart, the lower one in the upper one's wash; the ellipsoid (0.8 m vertical) does not.
    starts = np.array([[-2.0, 0.0, 1.0], [2.0, 0.0, 1.5]])
    goals = np.array([[2.0, 0.0, 1.0], [-2.0, 0.0, 1.5]])
    base = dict(dt=0.2, steps=30, room_lo=(-3, -3, 0), room_hi=(3, 3, 3))
    sphere = plan(starts, goals, None, ScpSettings(**base))
    assert not certify(sphere.trajectories, 0.35, 0.8, t_from=0.0).ok
    ell = plan(starts, goals, None, ScpSettings(**base, separation="ellipsoid",
                                                vertical_radius=0.8))
    assert ell.converged and ell.events == ()
    assert certify(ell.trajectories, 0.35, 0.8, t_from=0.0).ok
    _, p, _, _ = _sampled(ell.trajectories, 7.0)
    assert scaled_separation(p[:, 0] - p[:, 1], 0.35, 0.8).min() >= 0.35
    assert np.linalg.norm(p[-1] - goals, axis=1).max() <= 0.05


def test_a_one_step_horizon_is_planned_not_a_crash():
    """A re-plan near the end of a real-time run can have one step left (T = 1): no velocity rows
    between the knots. The QP is still built and solved (at rest at the end: nobody moves)."""
    s = ScpSettings(umax=2.0, vmax=4.0, rcol=0.25, dt=0.5, steps=1,
                    room_lo=(-3.0, -3.0, 0.0), room_hi=(3.0, 3.0, 3.0))
    starts = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]])
    res = plan(starts, np.array([[0.2, 0.0, 1.0], [0.8, 0.0, 1.0]]), None, s)
    assert res.converged and len(res.trajectories) == 2
    for tr, p in zip(res.trajectories, starts):
        np.testing.assert_allclose(tr.positions[-1], p, atol=1e-9)  # rest at the end, one step
