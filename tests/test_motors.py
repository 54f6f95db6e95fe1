"""Rotors and mixer: first-order lag, saturation, spin-down, exact allocation, priorities."""

from __future__ import annotations

import numpy as np
import pytest

from drones.model import load_vehicle
from drones.motors import Motors, mix, thrusts_to_speeds

MODEL = load_vehicle("px4_250")


def test_lag_is_exact_first_order_and_commands_saturate():
    m = Motors(MODEL, 3)
    dt = 1 / 240
    cmd = np.array([[1000.0] * 4, [1e5] * 4, [-50.0] * 4])
    for _ in range(10):
        m.step(cmd, dt)
    frac = 1 - np.exp(-10 * dt / MODEL.motor_time_constant_s)
    assert np.allclose(m.speeds[0], 1000.0 * frac)
    assert np.allclose(m.speeds[1], MODEL.rotor_speed_max_rad_s * frac)
    assert np.allclose(m.speeds[2], 0.0)
    for _ in range(2000):
        m.step(cmd, dt)
    assert np.allclose(m.speeds[1], MODEL.rotor_speed_max_rad_s)


def test_unpowered_rotors_spin_down_whatever_the_command():
    m = Motors(MODEL, 2, speeds=np.full((2, 4), 1500.0))
    for _ in range(240):
        m.step(np.full((2, 4), 2000.0), 1 / 240, powered=np.array([True, False]))
    assert np.allclose(m.speeds[0], 2000.0, rtol=1e-3)
    assert m.speeds[1].max() < 1500.0 * np.exp(-1.0 / MODEL.motor_time_constant_s) * 1.01
    assert np.allclose(m.thrusts(), MODEL.thrust_coefficient * m.speeds**2)


def test_mix_inverts_the_allocation_when_feasible():
    rng = np.random.default_rng(0)
    n = 200
    collective = MODEL.weight_n * rng.uniform(0.8, 1.5, n)
    torques = rng.normal(0, [0.05, 0.05, 0.005], (n, 3))
    f = mix(MODEL, collective, torques)
    inside = (f > MODEL.min_rotor_thrust_n + 1e-9).all(1) & (f < MODEL.max_rotor_thrust_n - 1e-9).all(1)
    assert inside.mean() > 0.9
    w = f[inside] @ MODEL.allocation_matrix.T
    assert np.allclose(w, np.column_stack([collective, torques])[inside])


def test_saturation_gives_up_yaw_then_collective_and_keeps_roll_pitch():
    A = MODEL.allocation_matrix
    # a yaw demand far beyond what the rotors can do, at hover
    f = mix(MODEL, np.array([MODEL.weight_n]), np.array([[0.1, 0.0, 5.0]]))
    assert (f >= MODEL.min_rotor_thrust_n - 1e-12).all() and (f <= MODEL.max_rotor_thrust_n + 1e-12).all()
    w = A @ f[0]
    assert w[0] == pytest.approx(MODEL.weight_n)
    assert w[1] == pytest.approx(0.1)
    assert 0 < w[3] < 5.0
    # full collective plus roll: collective gives way, roll is kept
    f = mix(MODEL, np.array([4 * MODEL.max_rotor_thrust_n]), np.array([[0.5, 0.0, 0.0]]))
    w = A @ f[0]
    assert w[1] == pytest.approx(0.5)
    assert w[0] < 4 * MODEL.max_rotor_thrust_n
    # thrust to speed round trip
    s = thrusts_to_speeds(MODEL, np.array([[MODEL.weight_n / 4] * 4]))
    assert np.allclose(s, MODEL.hover_rotor_speed_rad_s)
