"""Vehicle models from data/vehicles: loading, sources, derived quantities, URDF, errors."""

from __future__ import annotations

import re

import numpy as np
import pybullet as p
import pytest

from drones.config import ConfigError, data_path, from_table
from drones.model import GRAVITY, QuadrotorModel, load_vehicle, vehicle_names
from testbed.world import WorldConfig, vehicle_urdf


def test_both_airframes_load_and_px4_250_is_the_default():
    assert {"crazyflie2", "px4_250"} <= set(vehicle_names())
    assert WorldConfig().vehicle == "px4_250"
    cf, px = load_vehicle("crazyflie2"), load_vehicle("px4_250")
    assert cf.name == "crazyflie2" and cf.mass_kg == pytest.approx(0.027)
    # a 250 mm frame: 0.25 m motor to motor; along body x the propeller discs stay inside half
    # the paper's 0.35 m collision radius (along a motor diagonal they reach 0.189 m)
    assert 2 * px.arm_length_m == pytest.approx(0.25)
    half_span_x = px.arm_length_m * np.cos(np.radians(45)) + px.prop_radius_m
    assert 2 * half_span_x < 0.35 < 2 * px.bounding_radius_m
    for m in (cf, px):
        assert 2.0 < m.thrust_to_weight < 4.0
        assert 0.3 < m.hover_rotor_speed_rad_s / m.rotor_speed_max_rad_s < 0.7
        assert 4 * m.thrust_coefficient * m.hover_rotor_speed_rad_s**2 == pytest.approx(m.mass_kg * GRAVITY)


def test_every_value_in_a_vehicle_file_has_a_source_comment():
    for name in vehicle_names():
        lines = data_path("vehicles", f"{name}.toml").read_text().splitlines()
        for i, line in enumerate(lines):
            m = re.match(r"^([a-z_0-9]+)\s*=", line)
            if not m or lines[:i] and any(l.startswith("[") for l in lines[:i]):
                continue  # tuning tables below the model are not physical values
            above = lines[i - 1].strip() if i else ""
            assert "#" in line or above.startswith("#"), f"{name}.toml: {m.group(1)} has no source"


def test_allocation_maps_rotor_thrusts_to_wrench():
    m = load_vehicle("px4_250")
    A = m.allocation_matrix
    f = np.full(4, m.weight_n / 4)
    assert np.allclose(A @ f, [m.weight_n, 0, 0, 0])
    left = np.array([m.rotor_positions[j, 1] > 0 for j in range(4)], dtype=float)
    assert (A @ (left * 0.1))[1] > 0  # left rotors harder: positive roll torque (right side down)
    front = np.array([m.rotor_positions[j, 0] > 0 for j in range(4)], dtype=float)
    assert (A @ (front * 0.1))[2] < 0  # front harder: nose up = negative pitch torque about y
    ccw = (np.array(m.rotor_spins) > 0).astype(float)
    assert (A @ (ccw * 0.1))[3] < 0  # counter-clockwise rotors push the body clockwise


def test_bad_values_are_config_errors_naming_file_key_and_range(tmp_path):
    good = {k: v for k, v in __import__("tomllib").loads(
        data_path("vehicles", "px4_250.toml").read_text()).items() if k != "controller"}
    with pytest.raises(ConfigError, match=r"v.toml: mass_kg: .*> 0"):
        from_table(QuadrotorModel, {**good, "name": "v", "mass_kg": -1.0}, "v.toml")
    with pytest.raises(ConfigError, match=r"thrust-to-weight"):
        from_table(QuadrotorModel, {**good, "name": "v", "rotor_speed_max_rad_s": 1000.0}, "v.toml")
    with pytest.raises(ConfigError, match=r"rotor_spins"):
        from_table(QuadrotorModel, {**good, "name": "v", "rotor_spins": [1, 1, 1, -1]}, "v.toml")
    with pytest.raises(ConfigError, match="known vehicles: .*px4_250"):
        load_vehicle("no_such_vehicle")


@pytest.mark.parametrize("name", ["crazyflie2", "px4_250"])
def test_generated_urdf_carries_mass_and_inertia(tmp_path, name):
    m = load_vehicle(name)
    path = tmp_path / "v.urdf"
    path.write_text(vehicle_urdf(m))
    cid = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(path), flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
        info = p.getDynamicsInfo(body, -1, physicsClientId=cid)
        assert info[0] == pytest.approx(m.mass_kg)
        assert np.allclose(info[2], m.inertia_kg_m2, rtol=1e-9)
        assert np.allclose(info[3], 0.0)  # inertial frame at the body origin
        lo, hi = p.getAABB(body, physicsClientId=cid)
        span = hi[0] - lo[0]  # the collision discs of the propellers, plus Bullet's margin
        half = m.arm_length_m * np.cos(np.radians(45)) + m.prop_radius_m
        assert 2 * half <= span < 2 * half + 0.012
    finally:
        p.disconnect(cid)
