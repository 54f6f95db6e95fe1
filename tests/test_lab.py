"""The Lab in lockstep: pre-flight checks, measured latency, VICON blackout, determinism,
collisions reported by the physics engine's contact monitor, kill and landing."""

from __future__ import annotations

import numpy as np
import pytest

from testbed.lab import Lab, LabConfig
from testbed.radio import RadioConfig
from testbed.vicon import ViconBlackout, ViconConfig
from testbed.world import RoomConfig, VehicleStart, WorldConfig

QUIET_VICON = dict(dropout_probability=0.0, occlusion_rate_hz=0.0)


def _lab(starts, vicon=None, radio=None, seed=5, **world) -> Lab:
    w = WorldConfig(vehicles=tuple(starts), room=RoomConfig((-3.0, -3.0, 0.0), (3.0, 3.0, 3.0)), **world)
    return Lab(LabConfig(world=w, vicon=vicon or ViconConfig(**QUIET_VICON),
                         radio=radio or RadioConfig()), seed=seed)


def _fly(lab: Lab, altitude=1.0) -> None:
    lab.advance_to(0.3)
    assert lab.arm() == {}
    assert lab.takeoff(altitude) == {}
    lab.advance_to(lab.time + altitude / 0.5 + 2.5)


def _stream(lab: Lab, until: float, positions, velocities=None, rate_hz=50.0) -> None:
    next_send = lab.time
    while lab.time < until - 1e-9:
        if lab.time >= next_send - 1e-9:
            p = positions(lab.time) if callable(positions) else positions
            v = velocities(lab.time) if callable(velocities) else velocities
            lab.send_setpoints(p, v)
            next_send += 1.0 / rate_hz
        lab.step()


def test_arm_and_takeoff_refused_without_motion_capture_then_accepted():
    lab = _lab([VehicleStart("a", (0, 0, 0)), VehicleStart("b", (1, 0, 0))])
    refused = lab.arm()
    assert set(refused) == {"a", "b"} and "motion-capture" in refused["a"]
    assert lab.takeoff(1.0) == {"a": "not armed", "b": "not armed"}
    lab.advance_to(0.2)
    assert lab.arm("a") == {}
    assert lab.takeoff(1.0, "a") == {}
    assert [s.mode for s in lab.status()] == ["takeoff", "disarmed"]
    with pytest.raises(KeyError, match="unknown vehicle"):
        lab.arm("zz")
    lab.advance_to(3.5)
    st = lab.status()
    assert st[0].mode == "hold" and st[0].in_air and st[0].armed and not st[0].degraded
    z = lab.truth.state().positions[:, 2]
    assert abs(z[0] - (1.0 + lab.model.rest_height_m)) < 0.03
    assert abs(z[1] - lab.model.rest_height_m) < 0.005
    assert lab.truth.collisions() == []
    lab.close()


def test_latency_seen_equals_configured():
    vicon = ViconConfig(latency_s=0.012, jitter_s=0.001, position_noise_m=0.0005, **QUIET_VICON)
    radio = RadioConfig(latency_s=0.008, jitter_s=0.001, loss_probability=0.0)
    lab = _lab([VehicleStart("a", (0, 0, 0))], vicon=vicon, radio=radio)
    _fly(lab)
    lab.vicon_samples()  # forget the samples of the take-off
    lab.onboard.estimator.latency_sum[:] = 0.0
    lab.onboard.estimator.latency_count[:] = 0
    p0 = lab.truth.state().positions.copy()
    t0 = lab.time
    # fly a line at 0.8 m/s so that a wrong latency shows as a position offset
    speed = 0.8
    _stream(lab, t0 + 3.0, lambda t: p0 + [[min(speed * (t - t0), 2.0), 0.0, 0.0]],
            lambda t: [[speed if speed * (t - t0) < 2.0 else 0.0, 0.0, 0.0]])
    s = lab.vicon_samples()
    h = lab.truth.history()
    moving = (s.capture_times > t0 + 0.5) & (s.capture_times < t0 + 2.0)
    assert moving.sum() > 100
    lat = s.arrival_times[moving] - s.capture_times[moving]
    assert abs(lat.mean() - 0.012) < 0.0003
    # From the truth: the sample matches the true pose at its capture time (noise only), and the
    # lag that best explains the samples seen at their arrival is the configured latency.
    pos = s.positions[moving]
    true_at_capture = h.positions_at(s.capture_times[moving])[:, 0]
    assert np.sqrt(np.mean(np.sum((pos - true_at_capture) ** 2, axis=1))) < 0.0015
    lags = np.arange(0.0, 0.030, 0.0005)
    rms = [np.sqrt(np.mean(np.sum((pos - h.positions_at(s.arrival_times[moving] - lag)[:, 0]) ** 2, axis=1)))
           for lag in lags]
    assert abs(lags[int(np.argmin(rms))] - 0.012) <= 0.001
    # Onboard: poses forwarded over the radio are delivered VICON + radio latency after their
    # capture, exactly (not rounded up to the physics step: that gave 0.020 + up to 2 steps).
    seen = lab.onboard.estimator.mean_latency()[0]
    assert abs(seen - 0.020) < 0.0005, seen
    # 100 Hz frames on the 240 Hz world: every capture 10 ms after the previous one
    assert np.allclose(np.diff(np.unique(s.capture_times)), 0.010, atol=1e-9)
    lab.close()


def test_default_vicon_and_radio_delivered_within_1ms_of_the_configured_sum():
    """Default lab (VICON 6 +/- 1 ms, radio 10 +/- 2 ms): each pose reaches the vehicle
    16 ms after its capture, within the jitter; the mean within 1 ms (the issue measured 25 ms)."""
    lab = _lab([VehicleStart("a", (0, 0, 0)), VehicleStart("b", (1, 0, 0))])
    lab.advance_to(3.0)
    c = lab.config
    total = c.vicon.latency_s + c.radio.latency_s
    seen = lab.onboard.estimator.mean_latency()
    print(f"capture to onboard delivery: {seen * 1000} ms, configured {total * 1000:.0f} ms")
    assert np.all(np.abs(seen - total) < 0.001)
    assert np.all(lab.onboard.estimator.latency_count > 250)
    frames = np.unique(lab.vicon_samples().capture_times)
    assert np.allclose(np.diff(frames), 1.0 / c.vicon.rate_hz, atol=1e-9)
    lab.close()


def test_vicon_blackout_half_second_holds_stays_in_room_and_recovers():
    names = ["a", "b"]
    vicon = ViconConfig(blackouts=(ViconBlackout("a", 5.0, 5.5),), **QUIET_VICON)
    lab = _lab([VehicleStart(n, (i * 1.0, 0, 0)) for i, n in enumerate(names)], vicon=vicon)
    _fly(lab)
    assert lab.time < 5.0
    hold = lab.truth.state().positions.copy()
    modes = []
    errors = []
    next_send = lab.time
    while lab.time < 9.0:
        if lab.time >= next_send - 1e-9:
            lab.send_setpoints(hold)
            next_send += 0.02
        lab.step()
        modes.append((lab.time, lab.status()[0].mode, lab.status()[0].degraded))
        errors.append((lab.time, np.linalg.norm(lab.truth.state().positions[0] - hold[0])))
    t = np.array([m[0] for m in modes])
    degraded = np.array([m[2] for m in modes])
    err = np.array([e[1] for e in errors])
    # degraded during the blackout (after the estimator's limit), healthy before and after
    assert degraded[(t > 5.0 + 0.3) & (t < 5.5)].all()
    assert not degraded[(t > 4.0) & (t < 5.0)].any()
    assert not degraded[t > 5.8].any()
    assert {m[1] for m in modes if 5.35 < m[0] < 5.5} == {"failsafe_hold"}
    assert modes[-1][1] == "offboard"
    # the vehicle holds on dead reckoning: small drift, no crash, in the room; then recovers
    print(f"blackout: largest deviation {err.max() * 1000:.0f} mm, after recovery "
          f"{err[t > 7.0].max() * 1000:.1f} mm")
    assert err.max() < 0.10, err.max()
    assert err[t > 7.0].max() < 0.02
    assert lab.truth.collisions() == [] and lab.truth.room_exits == []
    kinds = [e[2] for e in lab.events() if e[1] == "a"]
    assert "mocap_lost" in kinds and "mocap_recovered" in kinds
    lab.close()


def _run(seed: int) -> np.ndarray:
    vicon = ViconConfig(position_noise_m=0.001)
    lab = _lab([VehicleStart("a", (0, 0, 0)), VehicleStart("b", (1, 0, 0))], vicon=vicon, seed=seed)
    lab.advance_to(0.2)
    lab.arm()
    lab.takeoff(0.6)
    lab.advance_to(2.5)
    out = lab.truth.history().positions
    lab.close()
    return out


def test_same_seed_identical_different_seed_differs():
    a, b, c = _run(1), _run(1), _run(2)
    assert np.array_equal(a, b)
    diff = np.abs(a - c).max()
    assert diff > 1e-5
    assert diff < 0.05  # the same flight, different noise


def test_two_vehicles_sent_to_the_same_point_collide_and_both_are_reported():
    lab = _lab([VehicleStart("left", (-0.6, 0, 0)), VehicleStart("right", (0.6, 0, 0))])
    _fly(lab)
    assert lab.truth.collisions() == []
    t0 = lab.time
    meet = np.array([[0.0, 0.0, 1.0 + lab.model.rest_height_m]] * 2)
    _stream(lab, t0 + 4.0, meet)
    hits = [c for c in lab.truth.collisions() if c.kind == "vehicle-vehicle"]
    assert hits, "no vehicle-vehicle contact reported"
    first = hits[0]
    assert set(first.names) == {"left", "right"}
    assert t0 < first.start_time < t0 + 4.0
    # at that time the true centres were about one vehicle span apart
    h = lab.truth.history()
    k = int(np.argmin(np.abs(h.times - first.start_time)))
    gap = np.linalg.norm(h.positions[k, 0] - h.positions[k, 1])
    assert gap < 2 * lab.model.bounding_radius_m + 0.01
    assert lab.truth.min_separation_m <= gap + 1e-9
    lab.close()


def test_kill_falls_and_hits_the_floor_land_touches_down_softly():
    lab = _lab([VehicleStart("k", (0, 0, 0)), VehicleStart("l", (1.0, 0, 0))])
    _fly(lab, altitude=1.0)
    lab.kill("k")
    assert lab.land("l") == {}
    lab.advance_to(lab.time + 5.0)
    st = {s.name: s for s in lab.status()}
    assert st["k"].mode == "killed" and not st["k"].armed
    assert st["l"].mode == "disarmed" and not st["l"].in_air
    floor = [c for c in lab.truth.contacts if c.kind == "vehicle-floor" and c.start_time > 1.0]
    by_name = {c.body_a: c for c in floor}
    assert by_name["k"].collision and by_name["k"].impact_speed_m_s > 3.0  # free fall from 1 m: 4.4 m/s
    assert not by_name["l"].collision and by_name["l"].impact_speed_m_s < 1.0
    assert [c.body_a for c in lab.truth.collisions()] == ["k"]
    z = lab.truth.state().positions[:, 2]
    assert np.all(np.abs(z - lab.model.rest_height_m) < 0.01)
    lab.close()


def test_long_blackout_descends_and_lands_softly_then_setpoint_loss_holds():
    vicon = ViconConfig(blackouts=(ViconBlackout("a", 5.0, 20.0),), **QUIET_VICON)
    lab = _lab([VehicleStart("a", (0, 0, 0)), VehicleStart("b", (1.0, 0, 0))], vicon=vicon)
    _fly(lab)
    start_xy = lab.truth.state().positions[0, :2].copy()
    hold = lab.truth.state().positions.copy()
    _stream(lab, 6.0, hold)
    assert [s.mode for s in lab.status()] == ["failsafe_hold", "offboard"]
    # "b" loses its setpoint stream (the ground stops sending): offboard-loss failsafe -> hold
    lab.advance_to(11.0)
    st = {s.name: s for s in lab.status()}
    assert st["a"].mode == "disarmed" and not st["a"].in_air and st["a"].degraded
    assert st["b"].mode == "hold" and st["b"].in_air
    kinds = [(e[1], e[2]) for e in lab.events()]
    assert ("a", "failsafe_land") in kinds and ("a", "landed") in kinds
    assert ("b", "setpoints_lost") in kinds
    touch = [c for c in lab.truth.contacts if c.body_a == "a" and c.start_time > 5.0]
    assert touch and not touch[0].collision and touch[0].impact_speed_m_s < 0.6
    final = lab.truth.state().positions
    assert np.linalg.norm(final[0, :2] - start_xy) < 0.2  # dead reckoning kept it near its spot
    assert abs(final[1, 2] - hold[1, 2]) < 0.02
    assert lab.truth.collisions() == [] and lab.truth.room_exits == []
    lab.close()


def test_cameras_render_at_their_rate_with_vehicles_in_the_mask():
    from testbed.camera import CameraConfig

    w = WorldConfig(vehicles=(VehicleStart("a", (0, 0, 0)), VehicleStart("b", (0.6, 0, 0))))
    cam = CameraConfig(position=(-2.5, -2.5, 2.0), target=(0.3, 0.0, 0.3), width=160, height=120,
                       rate_hz=2.0)
    lab = Lab(LabConfig(world=w, vicon=ViconConfig(**QUIET_VICON), cameras=(cam,)), seed=0)
    lab.advance_to(1.2)
    frames = lab.frames()
    assert [round(f.time, 3) for f in frames] == [0.0, 0.5, 1.0]
    ids = lab.body_ids
    assert frames[-1].mask(ids["a"]).sum() > 10 and frames[-1].mask(ids["b"]).sum() > 10
    now = lab.capture()
    assert now.time == pytest.approx(lab.time) and now.rgb.shape == (120, 160, 3)
    lab.close()


def test_lab_configuration_from_a_toml_table_with_errors_naming_the_key():
    import tomllib

    from drones.config import ConfigError, from_table

    text = """
    onboard_mass_scale = 1.0
    [world]
    vehicle = "crazyflie2"
    vehicles = [{ name = "cf1", position_m = [0.0, 0.0, 0.0] }]
    bars = [{ position_m = [1.0, 1.0], radius_m = 0.03 }]
    [vicon]
    latency_s = 0.01
    [radio]
    loss_probability = 0.01
    [controller]
    max_tilt_deg = 20.0
    """
    cfg = from_table(LabConfig, tomllib.loads(text), "exp.toml", "lab")
    assert cfg.controller.max_tilt_deg == 20.0 and cfg.world.vehicle == "crazyflie2"
    lab = Lab(cfg, seed=0)
    assert lab.names == ("cf1",) and lab.model.name == "crazyflie2"
    lab.close()
    bad = tomllib.loads(text.replace("max_tilt_deg = 20.0", "max_tilt_deg = 95.0"))
    with pytest.raises(ConfigError, match=r"exp.toml: lab.controller.max_tilt_deg: .*< 90"):
        from_table(LabConfig, bad, "exp.toml", "lab")
    with pytest.raises(ConfigError, match=r"lab.onboard_mass_scale"):
        from_table(LabConfig, {"onboard_mass_scale": 3.0}, "exp.toml", "lab")


def test_non_finite_setpoints_are_refused_before_the_radio():
    """A NaN or infinite setpoint raises ValueError naming the problem, and nothing leaves the
    ground; a finite batch (positions, velocities, yaws) goes out, one packet a vehicle."""
    with _lab([VehicleStart("a", (0, 0, 0)), VehicleStart("b", (1, 0, 0))]) as lab:
        for bad in (dict(positions=[[0, 0, 1], [np.nan, 0, 1]]),
                    dict(positions=[[0, 0, 1], [1, 0, 1]], velocities=[[0, 0, np.inf], [0, 0, 0]]),
                    dict(positions=[[0, 0, 1], [1, 0, 1]], yaws=[0.0, np.nan])):
            with pytest.raises(ValueError, match="finite"):
                lab.send_setpoints(**bad)
        assert lab.radio.sent.sum() == 0
        lab.send_setpoints([[0, 0, 1], [1, 0, 1]], velocities=[[0.1, 0, 0], [0, 0, 0]], yaws=[0.0, 1.0])
        np.testing.assert_array_equal(lab.radio.sent, [1, 1])
