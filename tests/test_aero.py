"""Ground effect and downwash (testbed.aero) in the PyBullet world and in closed-loop flight:
the documented figures of the module, measured from the physics."""

from __future__ import annotations

import numpy as np
import pytest

from drones.model import GRAVITY, load_vehicle
from testbed.aero import AIR_DENSITY, ground_effect_factor, inflow_thrust_ratio, wake_velocity
from testbed.lab import Lab, LabConfig
from testbed.world import RoomConfig, VehicleStart, World, WorldConfig

MODEL = load_vehicle("px4_250")
ROOM = RoomConfig((-3.0, -3.0, 0.0), (3.0, 3.0, 4.0))


def _needed_thrust_ratio(model, below_m: float) -> float:
    """The model's answer: rotor 'thrust' kf w^2 over the weight's share for a rotor hovering
    ``below_m`` straight under the same rotor of a hovering vehicle (fixed point)."""
    t_free = model.weight_n / 4
    area = np.pi * model.prop_radius_m**2
    w = wake_velocity(model, t_free, below_m, 0.0, model.prop_radius_m)
    s = 1.0
    for _ in range(200):
        v_h = np.sqrt(s * t_free / (2 * AIR_DENSITY * area))
        s = 1.0 / inflow_thrust_ratio(w / v_h, model.blade_pitch_inflow_ratio)
    return float(s)


def _hovering_world(heights, downwash=True, ground_effect=True, speeds=None) -> World:
    starts = [VehicleStart(f"v{i}", (0.0, 0.0, h)) for i, h in enumerate(heights)]
    world = World(WorldConfig(vehicles=tuple(starts), room=ROOM, downwash=downwash,
                              ground_effect=ground_effect))
    world.motors.speeds[:] = MODEL.hover_rotor_speed_rad_s if speeds is None else speeds
    return world


def _fly(world: World, seconds: float, speeds) -> np.ndarray:
    z0 = world.positions[:, 2].copy()
    cmd = np.broadcast_to(np.asarray(speeds, float).reshape(-1, 1), (world.n, 4)).copy()
    for _ in range(int(round(seconds / world.dt))):
        world.step(cmd)
    return world.positions[:, 2] - z0


def test_documented_figures_of_the_models():
    # Cheeseman-Bennett: 1 / (1 - (R / 4z)^2)
    r = MODEL.prop_radius_m
    assert ground_effect_factor(MODEL, r) == pytest.approx(1 / (1 - 1 / 16))
    assert ground_effect_factor(MODEL, 4 * r) == pytest.approx(1.0039, abs=1e-4)
    assert ground_effect_factor(MODEL, 0.0) == ground_effect_factor(MODEL, 0.5 * r)  # held
    # blade-element momentum: hover unchanged, slope -1 / (2 kappa - 1), zero at u = kappa
    assert inflow_thrust_ratio(np.array(0.0), 4.0) == pytest.approx(1.0)
    assert inflow_thrust_ratio(np.array(1e-4), 4.0) == pytest.approx(1 - 1e-4 / 7, abs=1e-8)
    assert inflow_thrust_ratio(np.array(4.0), 4.0) == pytest.approx(0.0, abs=1e-12)
    # the wake carries the rotor's thrust as momentum flux, far below the rotor
    t, x = 1.7, 3.0
    sigma = MODEL.downwash_spread_rate * x / np.sqrt(2 * np.log(2))
    u_c = wake_velocity(MODEL, t, x, 0.0, 1e-9)
    assert AIR_DENSITY * u_c**2 * np.pi * sigma**2 == pytest.approx(t, rel=1e-6)
    # documented in testbed.aero: +28 % at 0.5 m, +22 % at 0.8 m, +12 % at 1.5 m for px4_250
    assert [round(_needed_thrust_ratio(MODEL, d), 2) for d in (0.5, 0.8, 1.5)] == [1.28, 1.22, 1.12]


def test_under_another_vehicle_at_hover_speed_it_sinks_and_the_upper_one_does_not():
    """Two px4_250 0.5 m apart, one straight above the other, rotors at free-air hover speed."""
    world = _hovering_world([1.5, 1.0])
    dz = _fly(world, 0.4, MODEL.hover_rotor_speed_rad_s)
    inflow = world.aero.last_inflow[1]
    world.close()
    loss = 1 - inflow_thrust_ratio(
        inflow[0] / np.sqrt(MODEL.weight_n / 4 / (2 * AIR_DENSITY * np.pi * MODEL.prop_radius_m**2)),
        MODEL.blade_pitch_inflow_ratio)
    print(f"0.5 m below at hover speed: wake {inflow.mean():.1f} m/s, thrust loss {loss:.0%}, "
          f"sank {-dz[1] * 100:.1f} cm in 0.4 s; upper moved {dz[0] * 1000:.2f} mm")
    assert abs(dz[0]) < 1e-3
    assert dz[1] < -0.5 * loss * GRAVITY * 0.4**2 * 0.8  # falls at about loss * g
    world = _hovering_world([1.5, 1.0], downwash=False)
    dz_off = _fly(world, 0.4, MODEL.hover_rotor_speed_rad_s)
    world.close()
    assert np.all(np.abs(dz_off) < 1e-3)


def test_near_the_floor_less_thrust_is_needed():
    """5 cm above the floor (hubs 0.095 m up, z/R = 1.5) the rotor speed that balances the
    weight is sqrt(1 - k (R/z)^2) = 0.986 of the free-air one: at the free-air speed the vehicle
    climbs away from the floor, at the reduced speed it stays."""
    height = 0.05
    hub = height + MODEL.rest_height_m + MODEL.rotor_height_m
    w_free = MODEL.hover_rotor_speed_rad_s
    w_ground = w_free / np.sqrt(float(ground_effect_factor(MODEL, hub)))
    assert w_ground / w_free == pytest.approx(0.986, abs=0.001)
    world = _hovering_world([height], speeds=w_ground)
    stay = _fly(world, 0.1, w_ground)[0]
    world.close()
    world = _hovering_world([height])
    climb = _fly(world, 0.1, w_free)[0]
    world.close()
    world = _hovering_world([height], ground_effect=False)
    free = _fly(world, 0.1, w_free)[0]
    world.close()
    print(f"5 cm above the floor over 0.1 s: at the reduced speed {stay * 1000:.2f} mm, at the "
          f"free-air speed {climb * 1000:.2f} mm, without ground effect {free * 1000:.2f} mm")
    assert abs(stay) < 2e-4 and abs(free) < 2e-4
    assert climb > 1e-3  # about 0.5 * 0.028 g * 0.1^2 = 1.4 mm


@pytest.mark.slow
def test_hovering_half_a_metre_under_another_needs_the_documented_extra_thrust():
    """Closed loop (VICON, radio, estimator, hover-thrust estimator, integrator): the lower
    vehicle holds 0.5 m under the upper one with 1.28 times the upper one's rotor 'thrust'."""
    starts = (VehicleStart("up", (0.0, 0.0, 0.0)), VehicleStart("low", (1.0, 0.0, 0.0)))
    lab = Lab(LabConfig(world=WorldConfig(vehicles=starts, room=ROOM)), seed=2)
    lab.advance_to(0.3)
    assert lab.arm() == {} and lab.takeoff(1.5, "up") == {} and lab.takeoff(1.0, "low") == {}
    lab.advance_to(4.5)
    rest = MODEL.rest_height_m
    target = np.array([[0.0, 0.0, 1.5 + rest], [0.0, 0.0, 1.0 + rest]])
    start = lab.poses().positions
    t0 = lab.time
    thrust, zs = [], []
    while lab.time < t0 + 10.0:
        if lab.world.steps % 5 == 0:
            a = min((lab.time - t0) / 3.0, 1.0)  # the lower one slides under in 3 s
            lab.send_setpoints(start + (target - start) * a)
        lab.step()
        if lab.time > t0 + 6.0:
            thrust.append(lab.world.motors.speeds.copy() ** 2)
            zs.append(lab.truth.state().positions[:, 2].copy())
    lab.close()
    sq = np.mean(thrust, axis=0).sum(axis=1)  # sum of w^2 per vehicle: kf w^2 = free-air thrust
    ratio = sq[1] / sq[0]
    sag = target[1, 2] - np.array(zs)[:, 1]
    print(f"0.5 m under another: rotor thrust ratio {ratio:.3f} (model "
          f"{_needed_thrust_ratio(MODEL, 0.5):.3f}), altitude error {sag.mean() * 1000:.1f} mm "
          f"mean, {np.abs(sag).max() * 1000:.1f} mm max")
    assert ratio == pytest.approx(_needed_thrust_ratio(MODEL, 0.5), abs=0.04)
    assert np.abs(sag).max() < 0.03
    assert lab.truth.collisions() == []


@pytest.mark.parametrize("n", [6, 40])
def test_verlet_pair_list_finds_every_pair_a_dense_search_finds(n):
    """The wake pairs come from a Verlet list: over a random walk of a layered swarm the pairs
    are exactly those of the all-pairs search at every step."""
    from testbed.aero import Aerodynamics

    rng = np.random.default_rng(7)
    aero = Aerodynamics(MODEL, n)
    side = 3.0 if n > 16 else 0.8
    pos = np.column_stack([rng.uniform(0, side, n), rng.uniform(0, side, n),
                           rng.choice([0.8, 1.2, 1.6], n)])
    found = 0
    for _ in range(300):
        pos += rng.normal(0.0, 0.02, pos.shape)  # up to a few m/s at 240 Hz
        got = set(zip(*(a.tolist() for a in aero._pairs(pos))))
        want = set(zip(*(a.tolist() for a in aero._near(pos, None, None, 0.0))))
        assert got == want
        found += len(want)
    assert found > 0
