"""The onboard estimator with late poses: predicts to the present, health, resets, bias."""

from __future__ import annotations

import numpy as np

from drones.estimator import Estimator, EstimatorConfig
from drones.model import GRAVITY
from drones.rotations import quat_from_yaw

DT = 1 / 240


def _fly(est: Estimator, t0: float, seconds: float, vel: np.ndarray, latency: float = 0.01,
         gyro_bias=None, every: int = 2, gap=None, noise: float = 0.0, rng=None, offset=None,
         accel_bias=None):
    """Truth: constant velocity ``vel`` (p = vel t), level attitude; perfect IMU (plus a gyro
    bias); a pose captured every ``every`` steps (none in ``gap``) and fused ``latency`` s later.
    Returns the true positions at the end, t0 + seconds."""
    n = est.n
    accel = np.tile([0.0, 0.0, GRAVITY], (n, 1))  # specific force of unaccelerated flight
    if accel_bias is not None:
        accel = accel + accel_bias
    gyro = np.zeros((n, 3)) if gyro_bias is None else np.tile(gyro_bias, (n, 1))
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    k0 = int(round(t0 / DT))
    k_end = k0 + int(round(seconds / DT))
    pending = []
    for k in range(k0 + 1, k_end + 1):
        t = k * DT
        est.predict(t, gyro, accel)
        if k % every == 0 and not (gap and gap[0] <= t < gap[1]):
            z = vel * t + (rng.normal(0, noise, (n, 3)) if noise else 0.0)
            pending.append((t + latency, t, z))
        while pending and pending[0][0] <= t + 1e-9:
            _, tc, z = pending.pop(0)
            est.fuse(t, np.arange(n), np.full(n, tc), z, q)
    return vel * (k_end * DT)


def test_present_estimate_not_the_late_pose():
    est = Estimator(2, DT)
    vel = np.array([[1.0, 0.0, 0.0], [0.0, -0.5, 0.2]])
    truth = _fly(est, 0.0, 3.0, vel, latency=0.030)
    err = np.linalg.norm(est.position - truth, axis=1)
    # a filter that took the late pose for the present would be off by v * latency (30 mm)
    assert err.max() < 0.002
    assert np.allclose(est.velocity, vel, atol=0.01)
    assert not est.degraded(3.0).any()
    assert np.allclose(est.mean_latency(), 0.030, atol=DT)


def test_health_before_first_pose_on_a_gap_and_after_recovery():
    cfg = EstimatorConfig(degraded_after_s=0.25, recover_samples=3)
    vel = np.array([[0.5, 0.0, 0.0]])
    est = Estimator(1, DT, cfg)
    assert est.degraded(0.0).all()
    _fly(est, 0.0, 1.0, vel)
    assert not est.degraded(1.0).any()
    _fly(est, 1.0, 0.2, vel, gap=(1.0, 9.0))
    assert not est.degraded(1.2).any()  # 0.2 s without poses: still fine
    _fly(est, 1.2, 0.1, vel, gap=(1.0, 9.0))
    assert est.degraded(1.3).all()  # 0.3 s: degraded
    _fly(est, 1.3, 0.02, vel)  # poses return, fewer than recover_samples fused
    assert est.degraded(1.32).all()
    _fly(est, 1.32, 0.05, vel)
    assert not est.degraded(1.37).any()


def test_first_pose_after_a_long_gap_resets_position():
    est = Estimator(1, DT, EstimatorConfig(degraded_after_s=0.25))
    vel = np.array([[0.4, 0.0, 0.0]])
    _fly(est, 0.0, 1.0, vel)
    _fly(est, 1.0, 0.5, vel, gap=(1.0, 1.5))
    est.position += [[0.5, 0.0, 0.0]]  # dead-reckoning error accumulated in the blackout
    truth = _fly(est, 1.5, 0.03, vel, latency=0.0, every=1)
    # the offset is gone at once, not pulled back slowly over seconds
    assert np.abs(est.position[0] - truth[0]).max() < 0.005


def test_gyro_bias_is_learned_and_attitude_follows_the_poses():
    bias = np.array([0.01, -0.02, 0.015])  # rad/s
    est = Estimator(1, DT)
    _fly(est, 0.0, 20.0, np.zeros((1, 3)), gyro_bias=bias)
    assert np.allclose(est.gyro_bias[0], bias, atol=2e-3)
    tilt = np.hypot(est.rotation[0, 0, 2], est.rotation[0, 1, 2])
    assert tilt < 2e-3


def test_noisy_poses_are_smoothed_below_their_noise():
    rng = np.random.default_rng(4)
    est = Estimator(1, DT)
    vel = np.array([[0.3, 0.0, 0.0]])
    errs = []
    t = 0.0
    for _ in range(20):
        truth = _fly(est, t, 0.25, vel, noise=0.002, rng=rng)
        t += 0.25
        errs.append(np.linalg.norm(est.position[0] - truth[0]))
    rms = np.sqrt(np.mean(np.square(errs[4:])))
    assert rms < 0.002, rms  # 3-D pose noise is 2 mm per axis, 3.5 mm in norm


def test_accelerometer_bias_is_learned_and_a_3s_blackout_drifts_centimetres_not_decimetres():
    """0.1 m/s^2 of accelerometer bias on every axis: learned from the poses within 10 s; dead
    reckoning through a 3 s blackout then drifts by the residual only. Without the bias state
    the same blackout drifts 0.5 g t^2 = 0.45 m per axis."""
    bias = np.array([[0.1, -0.1, 0.1]])
    drift = {}
    for gain in (30.0, 0.0):
        est = Estimator(1, DT, EstimatorConfig(accel_bias_gain_1_s3=gain))
        _fly(est, 0.0, 10.0, np.zeros((1, 3)), accel_bias=bias)
        if gain:
            assert np.allclose(est.accel_bias[0], bias[0], atol=0.005)
        truth = _fly(est, 10.0, 3.0, np.zeros((1, 3)), accel_bias=bias, gap=(10.0, 13.5))
        drift[gain] = float(np.linalg.norm(est.position[0] - truth[0]))
    print(f"3 s blackout with 0.1 m/s^2 bias: drift {drift[30.0] * 100:.1f} cm with the bias "
          f"state, {drift[0.0] * 100:.0f} cm without")
    assert drift[30.0] < 0.03
    assert drift[0.0] > 0.5


def test_filter_predicts_at_its_rate_on_the_summed_imu_samples():
    """PX4's EKF2 structure: the IMU samples are summed, the filter predicts every
    round(240 / 120) = 2nd sample on their sums. A constant yaw rate and a constant body-frame
    acceleration are integrated as exactly as sample by sample (taking only the last sample of
    each pair would turn half as far)."""
    est = Estimator(1, DT)
    assert est.every == 2 and est.filter_dt == 2 * DT
    rate, acc = 1.5, 0.8  # rad/s about z, m/s^2 along body x
    gyro = np.array([[0.0, 0.0, rate]])
    accel = np.array([[acc, 0.0, GRAVITY]])
    updates = [est.predict(k * DT, gyro, accel) for k in range(1, 241)]
    assert updates == [False, True] * 120
    yaw = np.arctan2(est.rotation[0, 1, 0], est.rotation[0, 0, 0])
    assert abs(yaw - rate * 1.0) < 1e-9
    # the body x axis turns: v = (a / w) (sin wt, 1 - cos wt), p its integral
    v = acc / rate * np.array([np.sin(rate), 1.0 - np.cos(rate), 0.0])
    p = acc / rate * np.array([1.0 / rate - np.cos(rate) / rate, 1.0 - np.sin(rate) / rate, 0.0])
    assert np.abs(est.velocity[0] - v).max() < 2e-5
    assert np.abs(est.position[0] - p).max() < 2e-5


def test_a_whole_frame_fuses_as_each_pose_alone():
    """The fast path of a motion-capture frame (every vehicle in order: slices, one history
    look-up) and the general one (index arrays) give the same estimates, also when the
    capture times differ between vehicles."""
    rng = np.random.default_rng(7)
    n = 5
    for same_time in (True, False):
        ests = [Estimator(n, DT), Estimator(n, DT)]
        vel = rng.normal(0, 0.5, (n, 3))
        for est in ests:
            _fly(est, 0.0, 1.0, vel)
        t = 1.0 + DT * 2
        for est in ests:
            est.predict(t - DT, np.zeros((n, 3)), np.tile([0, 0, GRAVITY], (n, 1)))
            est.predict(t, np.zeros((n, 3)), np.tile([0, 0, GRAVITY], (n, 1)))
        # (increasing with the index: the frame stays in vehicle order, no sort)
        tc = np.full(n, t - 0.01) if same_time else t - np.sort(rng.uniform(0.001, 0.015, n))[::-1]
        z = vel * tc[:, None] + rng.normal(0, 0.003, (n, 3))
        q = quat_from_yaw(rng.normal(0, 0.01, n))
        ests[0].fuse(t, np.arange(n), tc, z, q)
        for i in rng.permutation(n):
            ests[1].fuse(t, np.array([i]), tc[i:i + 1], z[i:i + 1], q[i:i + 1])
        a, b = ests
        for name in ("position", "velocity", "rotation", "gyro_bias", "accel_bias", "latency_sum"):
            # (1e-9: the small-angle attitude correction of a single pose is exact to 2e-10)
            assert np.allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-9), name
        assert (a.since_gap == b.since_gap).all()


def test_the_innovation_gate_rejects_far_and_non_finite_poses_at_fusion():
    est = Estimator(2, DT)
    vel = np.zeros((2, 3))
    _fly(est, 0.0, 1.0, vel)
    before = est.position.copy()
    t = 1.0
    z = np.array([[0.5, 0.0, 0.0], [np.nan, 0.0, 0.0]])
    rejected = est.fuse(t, np.arange(2), np.full(2, t - 0.01), z,
                        np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)), gate_m=0.3)
    assert sorted(rejected.vehicles.tolist()) == [0, 1]
    d = dict(zip(rejected.vehicles.tolist(), rejected.distances_m.tolist()))
    assert abs(d[0] - 0.5) < 0.01 and np.isnan(d[1])
    assert np.array_equal(est.position, before)  # neither touched the estimate
    # without the gate the far pose is fused
    assert est.fuse(t, np.array([0]), np.array([t - 0.005]), z[:1], np.array([[0.0, 0, 0, 1]])) is None
    assert est.position[0, 0] > before[0, 0] + 0.05


def test_several_poses_of_a_vehicle_in_one_call_fuse_in_capture_order():
    """Two frames arrived within one filter period (radio jitter): one call with both fuses
    each vehicle's poses in capture order, as two calls one frame each would."""
    rng = np.random.default_rng(11)
    n = 3
    vel = rng.normal(0, 0.5, (n, 3))
    ests = [Estimator(n, DT), Estimator(n, DT)]
    for est in ests:
        _fly(est, 0.0, 1.0, vel)
    t = 1.0
    t1, t2 = t - 0.012, t - 0.004
    z1, z2 = vel * t1 + 0.002, vel * t2 - 0.002
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    # one call, newest first and vehicles mixed; vehicle 2 has only its older pose
    ests[0].fuse(t, np.array([1, 0, 2, 0, 1]), np.array([t2, t2, t1, t1, t1]),
                 np.array([z2[1], z2[0], z1[2], z1[0], z1[1]]), q[[0, 0, 0, 0, 0]])
    ests[1].fuse(t, np.arange(n), np.full(n, t1), z1, q)
    ests[1].fuse(t, np.array([0, 1]), np.full(2, t2), z2[:2], q[:2])
    for name in ("position", "velocity", "last_capture", "latency_sum"):
        assert np.allclose(getattr(ests[0], name), getattr(ests[1], name), rtol=0, atol=1e-9), name
    assert (ests[0].dropped_old == 0).all() and (ests[0].latency_count == ests[1].latency_count).all()
