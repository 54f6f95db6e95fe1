"""The PyBullet world: no damping, forces re-applied, per-rotor forces equal to their wrench,
rotor drag torque, determinism, contact episodes and the configuration checks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pybullet as p
import pytest

from drones.config import ConfigError, from_table
from drones.model import GRAVITY, load_vehicle
from testbed.world import BarConfig, VehicleStart, World, WorldConfig


def _world(starts, model=None, **kw) -> World:
    return World(WorldConfig(vehicles=tuple(starts), **kw), model=model)


def test_free_fall_is_exact_and_spin_is_undamped():
    model = dataclasses.replace(load_vehicle("px4_250"), drag_coefficients_n_s_m=(0.0, 0.0, 0.0))
    w = _world([VehicleStart("a", (0, 0, 2.0))], model=model)
    z0 = w.positions[0, 2]
    # spin about the principal z axis and drift sideways: with zero damping both persist
    p.resetBaseVelocity(w.bodies[0], [0.3, 0.0, 0.0], [0.0, 0.0, 2.0], physicsClientId=w.client_id)
    w._read_states()
    n = 120
    for _ in range(n):
        w.step(np.zeros((1, 4)), np.zeros(1, dtype=bool))
    t = n * w.dt
    # semi-implicit Euler: z_n = z0 - g dt^2 n (n+1) / 2
    expected = z0 - GRAVITY * w.dt**2 * n * (n + 1) / 2
    assert abs(w.positions[0, 2] - expected) < 1e-9
    assert abs(w.velocities[0, 2] + GRAVITY * t) < 1e-9
    assert abs(w.velocities[0, 0] - 0.3) < 1e-12
    assert abs(w.angular_velocities[0, 2] - 2.0) < 1e-9
    w.close()


def test_hover_speed_balances_gravity_and_yaw_torque_has_the_rotor_drag_sign():
    model = load_vehicle("px4_250")
    w = _world([VehicleStart("a", (0, 0, 1.0))], model=model)
    wh = model.hover_rotor_speed_rad_s
    w.motors.speeds[:] = wh
    for _ in range(48):
        w.step(np.full((1, 4), wh), np.ones(1, dtype=bool))
    assert np.abs(w.velocities[0]).max() < 1e-9
    assert np.abs(w.angular_velocities[0]).max() < 1e-9
    # counter-clockwise rotors (spin +1) faster: their drag turns the body clockwise (yaw rate < 0)
    spins = np.array(model.rotor_spins)
    cmd = np.where(spins > 0, wh * 1.05, wh * 0.95)[None]
    for _ in range(24):
        w.step(cmd, np.ones(1, dtype=bool))
    assert w.angular_velocities[0, 2] < -0.05
    assert np.abs(w.angular_velocities[0, :2]).max() < 1e-6
    w.close()


def test_per_rotor_forces_and_resultant_wrench_give_the_same_motion():
    model = load_vehicle("px4_250")
    rng = np.random.default_rng(0)
    cmds = model.hover_rotor_speed_rad_s * (1.0 + 0.05 * rng.standard_normal((240, 2, 4)))
    traj = {}
    for mode in ("per_rotor", "wrench"):
        w = _world([VehicleStart("a", (0, 0, 1.0)), VehicleStart("b", (1, 0, 1.0), 0.7)],
                   rotor_forces=mode)
        out = []
        for c in cmds:
            w.step(c, np.ones(2, dtype=bool))
            out.append(np.hstack([w.positions, w.quaternions]))
        traj[mode] = np.array(out)
        w.close()
    moved = np.abs(traj["per_rotor"][-1] - traj["per_rotor"][0]).max()
    assert moved > 0.05  # the commands really tumble the vehicles
    assert np.abs(traj["per_rotor"] - traj["wrench"]).max() < 1e-6


def test_motor_lag_in_the_world_is_first_order():
    model = load_vehicle("px4_250")
    w = _world([VehicleStart("a", (0, 0, 0))], model=model)
    k = int(round(model.motor_time_constant_s / w.dt))
    for _ in range(k):
        w.step(np.full((1, 4), 1000.0), np.ones(1, dtype=bool))
    expected = 1000.0 * (1 - np.exp(-k * w.dt / model.motor_time_constant_s))
    assert np.allclose(w.motors.speeds, expected)
    w.close()


def test_resting_on_floor_is_not_a_collision_a_drop_is_and_a_bar_hit_names_the_bar():
    bars = (BarConfig((1.0, 0.0), radius_m=0.03, name="pole"),)
    w = _world([VehicleStart("rest", (-1.0, 0, 0)), VehicleStart("drop", (0.0, 1.0, 1.5)),
                VehicleStart("ram", (0.5, 0.0, 0.8))], bars=bars)
    p.resetBaseVelocity(w.bodies[2], [1.5, 0.0, 0.0], [0, 0, 0], physicsClientId=w.client_id)
    w._read_states()
    for _ in range(240):
        w.step(np.zeros((3, 4)), np.zeros(3, dtype=bool))
    col = w.truth.collisions()
    kinds = {(c.body_a, c.body_b): c for c in col}
    assert ("drop", "floor") in kinds
    # a fall of 1.5 m against the model's linear vertical drag (k = D_z / m)
    k = w.model.drag_coefficients_n_s_m[2] / w.model.mass_kg
    t = np.sqrt(2 * 1.5 / GRAVITY)
    for _ in range(20):  # Newton on x(t) = g t / k - g (1 - exp(-k t)) / k^2 = 1.5
        x = GRAVITY * t / k - GRAVITY * (1 - np.exp(-k * t)) / k**2 - 1.5
        t -= x / (GRAVITY / k * (1 - np.exp(-k * t)))
    v_impact = GRAVITY / k * (1 - np.exp(-k * t))
    assert v_impact < 0.97 * np.sqrt(2 * GRAVITY * 1.5)
    assert kinds[("drop", "floor")].impact_speed_m_s == pytest.approx(v_impact, rel=0.03)
    assert ("ram", "pole") in kinds and kinds[("ram", "pole")].kind == "vehicle-bar"
    assert 0.0 < kinds[("ram", "pole")].start_time < 0.5
    assert not any(c.body_a == "rest" for c in col)
    resting = [c for c in w.truth.contacts if c.body_a == "rest"]
    assert len(resting) == 1 and resting[0].end_time is None  # one episode, still touching
    w.close()


def test_same_commands_give_identical_states():
    rng = np.random.default_rng(1)
    cmds = 900.0 + 50 * rng.standard_normal((120, 2, 4))
    runs = []
    for _ in range(2):
        w = _world([VehicleStart("a", (0, 0, 0)), VehicleStart("b", (0.4, 0, 0))])
        for c in cmds:
            w.step(c, np.ones(2, dtype=bool))
        runs.append(w.truth.history().positions)
        w.close()
    assert np.array_equal(runs[0], runs[1])


def test_configuration_errors_name_the_key_and_range():
    with pytest.raises(ConfigError, match=r"exp.toml: world.physics_hz: .*>= 60"):
        from_table(WorldConfig, {"physics_hz": 10.0}, "exp.toml", "world")
    with pytest.raises(ConfigError, match=r"world.bars\[0\].radius_m"):
        from_table(WorldConfig, {"bars": [{"position_m": [0, 0], "radius_m": -1.0}]}, "exp.toml", "world")
    with pytest.raises(ConfigError, match="hi_m"):
        from_table(WorldConfig, {"room": {"lo_m": [0, 0, 0], "hi_m": [-1, 1, 1]}}, "exp.toml", "world")
    with pytest.raises(ConfigError, match="unique"):
        from_table(WorldConfig, {"vehicles": [{"name": "a", "position_m": [0, 0, 0]},
                                              {"name": "a", "position_m": [1, 0, 0]}]}, "exp.toml", "world")
    cfg = from_table(WorldConfig, {"vehicle": "crazyflie2", "bars": [{"position_m": [0.8, 0.8]}],
                                   "vehicles": [{"name": "cf1", "position_m": [0, 0, 0]}]}, "exp.toml")
    w = World(cfg)
    assert w.model.name == "crazyflie2" and w.names == ("cf1",)
    assert w.body_names[w.bars[0]] == "bar0"
    w.close()


@pytest.mark.parametrize("n", [6, 30])
def test_min_separation_from_near_pairs_equals_the_all_pairs_minimum(n):
    """Truth keeps the run's minimum separation among vehicles in the air from a fixed pair
    list below 16 vehicles and a near-pair list from 16 on: two groups flying through each
    other (the closest pairs are far apart at the start), some vehicles on the ground at times,
    give the brute-force minimum over every airborne pair and step."""
    from testbed.truth import Truth

    for seed in range(3):
        rng = np.random.default_rng(seed)
        half = n // 2
        truth = Truth(tuple(f"v{i}" for i in range(n)), np.full(3, -50.0), np.full(3, 50.0),
                      history_every=0)
        pos = np.column_stack([np.repeat([0.0, 4.0], half), rng.uniform(0, 3, n), rng.uniform(0, 3, n)])
        vel = np.repeat([[0.01, 0.0, 0.0], [-0.01, 0.0, 0.0]], half, axis=0)
        best = np.inf
        for k in range(400):
            pos = pos + vel + rng.normal(0.0, 0.002, pos.shape)
            z = np.zeros((n, 3))
            in_air = rng.random(n) > 0.3 if k % 2 else np.ones(n, dtype=bool)
            truth.record(0.0, pos, np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)), z, z, in_air=in_air)
            d = np.linalg.norm(pos[:, None] - pos[None], axis=2)
            d[~(in_air[:, None] & in_air[None, :])] = np.inf
            best = min(best, d[np.triu_indices(n, 1)].min())
        assert truth.min_separation_m == pytest.approx(best, abs=1e-12)


def test_truth_history_keeps_every_record_across_its_preallocated_chunks():
    """The history is written into preallocated chunks: 5000 records of 3 vehicles (several
    chunks) come back exactly, in order, every second one when ``history_every`` is 2."""
    from testbed.truth import Truth

    rng = np.random.default_rng(0)
    n, k = 3, 5000
    states = rng.normal(size=(k, n, 13))
    for every in (1, 2):
        truth = Truth(tuple("abc"), np.full(3, -50.0), np.full(3, 50.0), history_every=every)
        for j in range(k):
            s = states[j]
            truth.record(j * 0.01, s[:, 0:3], s[:, 3:7], s[:, 7:10], s[:, 10:13],
                         packed=s if every == 1 else None)  # the world's packed read, or not
        h = truth.history()
        kept = states[::every]
        assert len(truth._chunks) > 1  # the records span chunks
        np.testing.assert_array_equal(h.times, np.arange(0, k, every) * 0.01)
        np.testing.assert_array_equal(h.positions, kept[:, :, 0:3])
        np.testing.assert_array_equal(h.quaternions, kept[:, :, 3:7])
        np.testing.assert_array_equal(h.velocities, kept[:, :, 7:10])
        np.testing.assert_array_equal(h.angular_velocities, kept[:, :, 10:13])
        np.testing.assert_array_equal(truth.state().positions, states[-1][:, 0:3])


def test_room_exit_recorded_once_per_exit_with_its_time_and_position():
    """A vehicle leaving the room is recorded when it leaves, once per exit (not on every step
    outside); leaving again after coming back is a new exit; the other vehicle never leaves."""
    from testbed.truth import Truth

    truth = Truth(("a", "b"), np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 2.0]), history_every=0)
    xs = np.concatenate([np.linspace(0.0, 1.5, 16), np.linspace(1.5, 0.0, 16), np.linspace(0.0, -1.5, 16)])
    z, q = np.zeros((2, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (2, 1))
    for k, x in enumerate(xs):
        truth.record(0.1 * k, np.array([[x, 0.0, 1.0], [0.0, 0.5, 1.0]]), q, z, z)
    assert [(e.vehicle, round(e.time, 6)) for e in truth.room_exits] == [("a", 1.1), ("a", 4.3)]
    assert truth.room_exits[0].position == pytest.approx((xs[11], 0.0, 1.0))
