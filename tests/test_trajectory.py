"""Trajectories with constant acceleration between samples (guidance.trajectory)."""

import numpy as np
import pytest

from guidance.trajectory import Trajectory, TrajectorySet, sample_many


def _random_traj(rng, knots, t0=0.0):
    dts = rng.uniform(0.1, 0.6, knots - 1)
    x0 = rng.normal(size=6)
    u = rng.normal(size=(knots - 1, 3))
    return Trajectory.from_inputs(t0, dts, x0, u), dts, x0, u


def test_sample_is_exact_between_knots_and_holds_after_end():
    rng = np.random.default_rng(0)
    tr, dts, x0, u = _random_traj(rng, 6, t0=2.0)
    t = 2.0 + dts[0] + 0.3 * dts[1]
    p, v, a = tr.sample(t)
    tau = 0.3 * dts[1]
    p1, v1 = tr.positions[1], tr.velocities[1]
    np.testing.assert_allclose(p, p1 + tau * v1 + 0.5 * tau**2 * u[1], atol=1e-12)
    np.testing.assert_allclose(v, v1 + tau * u[1], atol=1e-12)
    np.testing.assert_allclose(a, u[1])
    # Continuity at every knot (the stored knots are consistent with the accelerations).
    for k in range(1, 5):
        tk = tr.times[k]
        pl, vl, _ = tr.sample(tk - 1e-9)
        np.testing.assert_allclose(pl, tr.positions[k], atol=1e-7)
        np.testing.assert_allclose(vl, tr.velocities[k], atol=1e-7)
    # After the end: last position, at rest. Before the start: the first state.
    p, v, a = tr.sample(tr.t_end + 5.0)
    np.testing.assert_array_equal(p, tr.positions[-1])
    assert not v.any() and not a.any()
    p, v, _ = tr.sample(0.0)
    np.testing.assert_array_equal(p, x0[:3])
    np.testing.assert_array_equal(v, x0[3:])


def test_vectorised_sample_equals_scalar_sample():
    rng = np.random.default_rng(1)
    tr, *_ = _random_traj(rng, 8, t0=1.0)
    ts = np.linspace(0.0, tr.t_end + 1.0, 57)
    p, v, a = tr.sample(ts)
    assert p.shape == (57, 3)
    for i, t in enumerate(ts):
        ps, vs, as_ = tr.sample(float(t))
        np.testing.assert_array_equal(p[i], ps)
        np.testing.assert_array_equal(v[i], vs)
        np.testing.assert_array_equal(a[i], as_)


def test_trajectory_set_matches_each_trajectory():
    rng = np.random.default_rng(2)
    trajs = [_random_traj(rng, int(k), t0=float(t0))[0]
             for k, t0 in zip(rng.integers(1, 12, 40), rng.uniform(0, 2, 40))]
    trajs.append(Trajectory.hold(0.5, [1.0, 2.0, 3.0]))
    tset = TrajectorySet(trajs)
    for t in (0.0, 0.7, 1.3, 2.9, 7.5, 50.0):
        p, v, a = tset.sample(t)
        assert p.shape == (len(trajs), 3)
        for i, tr in enumerate(trajs):
            ps, vs, as_ = tr.sample(t)
            np.testing.assert_allclose(p[i], ps, atol=1e-12)
            np.testing.assert_allclose(v[i], vs, atol=1e-12)
            np.testing.assert_allclose(a[i], as_, atol=1e-12)
    p2, _, _ = sample_many(trajs, 1.3)
    np.testing.assert_allclose(p2, tset.sample(1.3)[0])


def test_splice_flies_old_then_new():
    old = Trajectory.from_inputs(0.0, np.full(5, 0.5), np.zeros(6), np.tile([1.0, 0, 0], (5, 1)))
    t_cut = 1.2
    new = Trajectory.from_inputs(t_cut, np.full(3, 0.4), old.state(t_cut),
                                 np.tile([0, 1.0, 0], (3, 1)))
    flown = old.spliced(new)
    np.testing.assert_allclose(flown.sample(0.7)[0], old.sample(0.7)[0], atol=1e-12)
    np.testing.assert_allclose(flown.sample(1.5)[0], new.sample(1.5)[0], atol=1e-12)
    np.testing.assert_allclose(flown.sample(t_cut - 1e-9)[0], new.sample(t_cut)[0], atol=1e-8)
    cut = old.until(t_cut)
    assert cut.t_end == t_cut
    np.testing.assert_allclose(cut.positions[-1], old.sample(t_cut)[0])


def test_brake_stops_with_umax():
    tr = Trajectory.brake(0.0, np.array([0, 0, 1.0, 1.2, -1.6, 0.0]), umax=2.0)
    assert tr.t_end == pytest.approx(1.0)
    np.testing.assert_allclose(np.linalg.norm(tr.accelerations[0]), 2.0)
    p_end = tr.sample(5.0)[0]
    assert np.linalg.norm(p_end[:2]) == pytest.approx(2.0**2 / (2 * 2.0))


def test_bad_trajectories_are_refused():
    with pytest.raises(ValueError):
        Trajectory([0.0, 0.0], np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError):
        Trajectory([0.0, 1.0], np.zeros((3, 3)), np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError):
        Trajectory([0.0, np.nan], np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(AttributeError):
        Trajectory.hold(0.0, [0, 0, 0]).times = np.zeros(1)
