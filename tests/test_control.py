"""The SE(3) controller: hover equilibrium, restoring torques, limits, vectorisation, and the
limits honoured in flight (tilt on a far setpoint, descent without position)."""

from __future__ import annotations

import numpy as np
import pytest

from drones.config import ConfigError
from drones.control import Controller, load_controller
from drones.model import load_vehicle
from drones.rotations import exp_so3, quat_to_matrix, yaw_of
from testbed.lab import Lab, LabConfig
from testbed.vicon import ViconConfig
from testbed.world import VehicleStart, WorldConfig

MODEL = load_vehicle("px4_250")


def _update(ctrl, p, v, R, w, pd, vd=None, ad=None, yaw=None):
    n = len(p)
    z = np.zeros((n, 3))
    return ctrl.update(p, v, R, w, pd, z if vd is None else vd, z if ad is None else ad,
                       np.zeros(n) if yaw is None else yaw, 1 / 240, np.zeros(n, dtype=bool))


def test_hover_equilibrium_gives_equal_rotor_thrusts():
    c = Controller(MODEL, 1)
    f = _update(c, np.zeros((1, 3)), np.zeros((1, 3)), np.eye(3)[None], np.zeros((1, 3)), np.zeros((1, 3)))
    assert np.allclose(f, MODEL.weight_n / 4)


def test_errors_give_restoring_commands():
    c = Controller(MODEL, 1)
    A = MODEL.allocation_matrix
    # rolled right (positive roll about x): torque about x must be negative
    R = exp_so3(np.array([[0.2, 0.0, 0.0]]))
    w = A @ _update(c, np.zeros((1, 3)), np.zeros((1, 3)), R, np.zeros((1, 3)), np.zeros((1, 3)))[0]
    assert w[1] < 0
    # setpoint ahead in +x: pitch the nose down (positive torque about y) from level
    w = A @ _update(c, np.zeros((1, 3)), np.zeros((1, 3)), np.eye(3)[None], np.zeros((1, 3)),
                    np.array([[0.5, 0, 0]]))[0]
    assert w[2] > 0
    # below the setpoint: more than hover thrust; yaw setpoint +: positive yaw torque
    w = A @ _update(c, np.zeros((1, 3)), np.zeros((1, 3)), np.eye(3)[None], np.zeros((1, 3)),
                    np.array([[0, 0, 0.3]]), yaw=np.array([0.5]))[0]
    assert w[0] > MODEL.weight_n and w[3] > 0


def test_vectorised_update_equals_one_vehicle_at_a_time():
    rng = np.random.default_rng(2)
    n = 50
    p, v, pd, vd, ad = (rng.normal(0, 0.5, (n, 3)) for _ in range(5))
    R = exp_so3(rng.normal(0, 0.3, (n, 3)))
    w = rng.normal(0, 0.5, (n, 3))
    yaw = rng.uniform(-3, 3, n)
    batch = _update(Controller(MODEL, n), p, v, R, w, pd, vd, ad, yaw)
    one = np.vstack([_update(Controller(MODEL, 1), p[i:i + 1], v[i:i + 1], R[i:i + 1], w[i:i + 1],
                             pd[i:i + 1], vd[i:i + 1], ad[i:i + 1], yaw[i:i + 1]) for i in range(n)])
    assert np.allclose(batch, one, rtol=1e-12, atol=1e-12)


def test_vehicle_tuning_from_file_and_overrides_are_validated():
    assert load_controller("crazyflie2").attitude_wn_rad_s == pytest.approx(9.0)
    assert load_controller("px4_250", {"max_tilt_deg": 20.0}).max_tilt_deg == 20.0
    with pytest.raises(ConfigError, match="max_tilt_deg"):
        load_controller("px4_250", {"max_tilt_deg": 95.0})


def test_far_setpoint_flies_within_tilt_and_acceleration_limits():
    cfg = LabConfig(world=WorldConfig(vehicles=(VehicleStart("a", (-2.0, 0, 0)),)),
                    vicon=ViconConfig(dropout_probability=0.0, occlusion_rate_hz=0.0),
                    controller=load_controller("px4_250", {"max_tilt_deg": 25.0}))
    lab = Lab(cfg, seed=0)
    lab.advance_to(0.2)
    lab.arm()
    lab.takeoff(1.0)
    lab.advance_to(4.5)
    t0 = lab.time
    goal = lab.truth.state().positions + [[4.0, 0.0, 0.0]]
    while lab.time < t0 + 6.0:
        if int(round(lab.time / lab.dt)) % 12 == 0:
            lab.send_setpoints(goal)
        lab.step()
    h = lab.truth.history()
    sel = h.times > t0
    q = h.quaternions[sel, 0]
    tilt = np.degrees(np.arccos(np.clip(1 - 2 * (q[:, 0] ** 2 + q[:, 1] ** 2), -1, 1)))
    assert tilt.max() < 25.0 + 3.0  # the attitude loop overshoots the limit by little
    assert tilt.max() > 15.0  # and does use it
    assert np.linalg.norm(h.positions[-1, 0] - goal[0]) < 0.05
    z = h.positions[sel, 0, 2]
    assert np.abs(z - goal[0, 2]).max() < 0.1  # altitude kept while accelerating hard
    lab.close()


def test_control_rate_is_physics_rate_over_control_every():
    from drones.onboard import Onboard, OnboardConfig

    ob = Onboard(MODEL, 2, 1 / 480, load_controller("px4_250"), config=OnboardConfig(control_every=2))
    q = np.tile([0.0, 0.0, 0.0, 1.0], (2, 1))
    f = np.tile([0.0, 0.0, 9.80665], (2, 1))
    rng = np.random.default_rng(0)
    for k in range(-4, 1):  # the estimator needs a few poses before it is healthy
        ob.receive_mocap(np.arange(2), np.full(2, k / 480), np.zeros((2, 3)), q)
        ob.step(k / 480, np.zeros((2, 3)), f)
    assert ob.arm() == {} and ob.takeoff(1.0) == {}
    cmds = []
    for k in range(1, 41):
        ob.receive_mocap(np.arange(2), np.full(2, k / 480), np.zeros((2, 3)), q)
        cmds.append(ob.step(k / 480, rng.normal(0, 0.05, (2, 3)), f).copy())
    changed = np.array([not np.array_equal(a, b) for a, b in zip(cmds, cmds[1:])])
    # a new command every second physics step (240 Hz control on 480 Hz physics), held between
    assert len(changed) % 2 == 1
    assert changed[::2].all() != changed[1::2].all()  # one phase always changes ...
    assert not changed[::2].any() or not changed[1::2].any()  # ... the other never does


def test_yaw_step_of_pi_settles_within_1_5_s():
    """PX4's quaternion attitude error (tilt first, yaw weighted) does not vanish at 180 degrees:
    a yaw step of pi turns at full effort (Lee's sin(angle) error took about 4 s), and the
    vehicle keeps its place while it turns."""
    lab = Lab(LabConfig(world=WorldConfig(vehicles=(VehicleStart("v0", (0.0, 0.0, 0.0)),))), seed=1)
    lab.advance_to(0.3)
    assert lab.arm() == {} and lab.takeoff(1.0) == {}
    lab.advance_to(5.0)
    here = lab.poses().positions
    t0 = lab.time
    times, yaws, drift = [], [], []
    while lab.time < t0 + 3.0:
        if lab.world.steps % 5 == 0:
            lab.send_setpoints(here, yaws=np.array([np.pi]))
        lab.step()
        s = lab.truth.state()
        times.append(lab.time - t0)
        yaws.append(yaw_of(quat_to_matrix(s.quaternions))[0])
        drift.append(np.linalg.norm(s.positions[0] - here[0]))
    lab.close()
    err = np.abs(np.angle(np.exp(1j * (np.array(yaws) - np.pi))))
    times = np.array(times)
    last_out = np.flatnonzero(err > 0.05).max()
    settled = times[last_out + 1] if last_out + 1 < len(times) else np.inf
    print(f"yaw step of pi: within 0.05 rad from {settled:.2f} s; position drift "
          f"{max(drift) * 1000:.0f} mm")
    assert settled < 1.5
    assert max(drift) < 0.05


def test_attitude_control_turns_the_held_setpoint_by_the_delta_angle():
    """The position control runs at the filter's rate and holds its attitude setpoint; the
    attitude control at every step carries it to the present attitude with the delta angle
    turned since (EKF2's output predictor): to second order in the angle the same torques as a
    setpoint recomputed at the present attitude, ten times closer than the held one unturned."""
    rng = np.random.default_rng(5)
    n = 50
    c = Controller(MODEL, n, load_controller("px4_250"))
    R = exp_so3(rng.normal(0, 0.3, (n, 3)))
    w = rng.normal(0, 1.0, (n, 3))
    d = rng.normal(0, 0.004, (n, 3))  # a 240 Hz step at about 1 rad/s
    args = (rng.normal(0, 0.2, (n, 3)), rng.normal(0, 0.2, (n, 3)))
    sp = (np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)), rng.uniform(-3, 3, n), 0.0,
          np.zeros(n, dtype=bool))
    c.position_control(*args, R @ exp_so3(d), *sp)
    exact = c.attitude_control(w, None)
    c.position_control(*args, R, *sp)
    turned = c.attitude_control(w, d)
    held = c.attitude_control(w, None)
    err_turned = np.abs(turned - exact).max()
    err_held = np.abs(held - exact).max()
    print(f"rotor thrust error: turned {err_turned * 1e3:.3f} mN, held {err_held * 1e3:.1f} mN")
    assert err_turned < 0.1 * err_held
    assert err_turned < 2e-3 * MODEL.weight_n / 4
