"""MPC-SCP (guidance.mpc): the paper's experiment B, the time grid, neighbours and sensing."""

import numpy as np
import pytest

from drones.config import ConfigError, from_table
from guidance.mpc import MpcScp, MpcSettings, execute, mpc_grid
from guidance.scp import ScpSettings
from guidance.trajectory import TrajectorySet

DT_CHECK = 0.01

# Experiment B (paper Section V, Fig. 6-8): 3 agents on a triangle 2 m around one bar at the
# origin, each to the opposite side; 350 mm between agents, 500 mm to the bar; the bar is sensed
# within 1.5 m, other agents heard within 3 m; re-plan every 0.4 s with a 2 s horizon.
Z = 1.0
ANG = np.deg2rad([90.0, 210.0, 330.0])
STARTS_B = np.column_stack([2.0 * np.cos(ANG), 2.0 * np.sin(ANG), np.full(3, Z)])
GOALS_B = np.column_stack([-STARTS_B[:, :2], np.full(3, Z)])
BAR = np.array([[0.0, 0.0]])
SCP_B = ScpSettings(umax=2.0, vmax=1.0, rcol=0.35, obstacle_radius=0.5,
                    room_lo=(-3.0, -3.0, 0.0), room_hi=(3.0, 3.0, 3.0))
MPC_B = MpcSettings(horizon_steps=10, dt1=0.2, dt2=0.5, rcomm=3.0, sensing_radius=1.5,
                    replan_period=0.4)


def _sampled(trajs, t_end):
    ts = TrajectorySet(trajs)
    return np.array([ts.sample(t)[0] for t in np.arange(0.0, t_end, DT_CHECK)])


@pytest.fixture(scope="module")
def run_b():
    mpc = MpcScp(SCP_B, MPC_B, 3)
    return execute(mpc, STARTS_B, GOALS_B, BAR, t0=0.0, final_time=10.0)


def test_experiment_b_first_plan_crosses_the_bar_but_the_flight_does_not(run_b):
    flown, steps = run_b
    first = steps[0]
    assert not first.sensed.any()  # 2 m away: the bar is not sensed yet
    p_first = _sampled(first.trajectories, 11.0)
    assert np.linalg.norm(p_first[..., :2], axis=2).min() < 0.5
    p = _sampled(flown, 11.0)
    assert np.linalg.norm(p[..., :2], axis=2).min() >= 0.5
    for i, j in ((0, 1), (0, 2), (1, 2)):
        assert np.linalg.norm(p[:, i] - p[:, j], axis=1).min() >= 0.35
    assert any(st.sensed.all() for st in steps)  # every agent sensed the bar on the way
    assert np.linalg.norm(p[-1] - GOALS_B, axis=1).max() <= 0.05
    assert all(np.abs(tr.sample(10.5)[1]).max() < 1e-9 for tr in flown)
    assert not [e for st in steps for e in st.events]


def test_flown_trajectory_respects_the_bounds(run_b):
    flown, _ = run_b
    ts = TrajectorySet(flown)
    for t in np.arange(0.0, 11.0, DT_CHECK):
        _, v, a = ts.sample(t)
        assert np.linalg.norm(v, axis=1).max() <= 1.0 * (1 + 1e-6)
        assert np.linalg.norm(a, axis=1).max() <= 2.0 * (1 + 1e-6)


def test_grid_horizon_then_coarse_steps_to_the_final_time():
    dts, n_h = mpc_grid(1.0, 10.0, MPC_B)
    assert n_h == 10 and np.all(dts[:10] == 0.2)
    assert np.all(dts[10:] <= 0.5 + 1e-12) and dts.sum() == pytest.approx(9.0)
    dts, n_h = mpc_grid(9.3, 10.0, MPC_B)  # near the end: to the final time, no sliver step
    assert dts.sum() == pytest.approx(0.7) and dts.min() >= 0.1 - 1e-12
    dts, n_h = mpc_grid(9.95, 10.0, MPC_B)  # past it: stretched to min_duration
    assert dts.sum() == pytest.approx(MPC_B.min_duration) and n_h == 10
    dts, n_h = mpc_grid(0.0, 2.05, MPC_B)  # no sliver step at the end
    assert dts.sum() == pytest.approx(2.05) and dts.min() >= 0.1 - 1e-12


def test_neighbours_only_within_rcomm_and_priority():
    starts = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [5.0, 0.0, 1.0]])
    mpc = MpcScp(SCP_B, MPC_B, 3)
    step = mpc.replan(0.0, starts, starts, None, final_time=5.0)
    assert step.neighbours.tolist() == [[False, False, False], [True, False, False],
                                        [False, False, False]]
    assert not mpc.due(0.2) and mpc.due(0.4)


def test_inactive_agent_is_avoided():
    starts = np.array([[-1.5, 0.0, 1.0], [0.0, 0.0, 1.0]])
    goals = np.array([[1.5, 0.0, 1.0], [0.0, 0.0, 1.0]])
    mpc = MpcScp(SCP_B, MPC_B, 2)
    flown, _ = execute(mpc, starts, goals, None, t0=0.0, final_time=8.0,
                       active=np.array([True, False]))
    p = _sampled(flown, 9.0)
    assert np.linalg.norm(p[:, 0] - starts[1], axis=1).min() >= 0.35
    assert np.linalg.norm(p[-1, 0] - goals[0]) <= 0.05


def test_noisy_measurements_never_crash_and_events_name_agent_and_time():
    # Motion capture noise (3 cm, 5 cm/s) on every measured state; re-planned every 0.4 s.
    rng = np.random.default_rng(0)
    mpc = MpcScp(SCP_B, MPC_B, 3)
    states = np.hstack([STARTS_B, np.zeros((3, 3))])
    events = []
    for k in range(30):
        t = 0.4 * k
        step = mpc.replan(t, states, GOALS_B, BAR, final_time=10.0)
        events += step.events
        states = np.array([tr.state(t + 0.4) for tr in step.trajectories])
        states[:, :3] += rng.normal(0.0, 0.03, (3, 3))
        states[:, 3:] += rng.normal(0.0, 0.05, (3, 3))
        assert all(np.linalg.norm(tr.accelerations, axis=1).max() <= 2.0 * (1 + 1e-6)
                   for tr in step.trajectories)
    for e in events:
        assert isinstance(e.agent, int) and 0 <= e.agent < 3
        assert 0.0 <= e.time <= 10.0 + MPC_B.min_duration
    assert np.linalg.norm(states[:, :3] - GOALS_B, axis=1).max() < 0.2


def test_settings_validation():
    with pytest.raises(ConfigError, match="replan_period"):
        from_table(MpcSettings, {"replan_period": 5.0}, "exp.toml", "mpc")
    with pytest.raises(ConfigError, match="dt2"):
        from_table(MpcSettings, {"dt1": 0.5, "dt2": 0.2}, "exp.toml", "mpc")
