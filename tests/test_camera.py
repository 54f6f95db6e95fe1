"""Off-screen room camera: pixels where the geometry says, masks, times, shadow, renderers."""

from __future__ import annotations

import logging
import math

import numpy as np
import pybullet as p
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drones.config import ConfigError, from_table
from testbed.camera import Camera, CameraConfig, load_egl

W, H = 320, 240
CFG = CameraConfig(position=(4.0, -3.0, 3.0), target=(0.0, 0.0, 0.8), width=W, height=H,
                   fov_deg=60.0, rate_hz=10.0)
SPHERE_AT, SPHERE_R = np.array([-1.0, 1.0, 1.2]), 0.2
BOX_AT, BOX_HALF = np.array([1.0, 0.5, 0.5]), 0.15


def build_scene(cid: int) -> dict[str, int]:
    """Floor (thin box), a red box, a blue sphere and a wooden bar, on client ``cid``."""
    def body(shape, pos, color, **kw):
        vis = p.createVisualShape(shape, rgbaColor=color, physicsClientId=cid, **kw)
        return p.createMultiBody(0, -1, vis, list(pos), physicsClientId=cid)
    return {
        "floor": body(p.GEOM_BOX, (0, 0, -0.01), (0.8, 0.8, 0.8, 1), halfExtents=[6, 6, 0.01]),
        "box": body(p.GEOM_BOX, BOX_AT, (1, 0, 0, 1), halfExtents=[BOX_HALF] * 3),
        "sphere": body(p.GEOM_SPHERE, SPHERE_AT, (0, 0, 1, 1), radius=SPHERE_R),
        "bar": body(p.GEOM_BOX, (0.0, -1.5, 1.0), (0.6, 0.4, 0.2, 1), halfExtents=[0.03, 0.03, 1]),
    }


@pytest.fixture()
def scene():
    cid = p.connect(p.DIRECT)
    bodies = build_scene(cid)
    yield cid, bodies
    p.disconnect(cid)


def test_bodies_appear_where_projection_says(scene):
    cid, bodies = scene
    cam = Camera(cid, CFG)
    frame = cam.capture(1.25)
    assert frame.time == 1.25 and frame.rgb.shape == (H, W, 3) and frame.rgb.dtype == np.uint8
    assert set(np.unique(frame.segmentation)) == {-1, *bodies.values()}
    for name, centre in (("box", BOX_AT), ("sphere", SPHERE_AT)):
        mask = frame.mask(bodies[name])
        (col, row), = cam.project(centre[None])[0]
        assert mask[int(row), int(col)], name
        rows, cols = np.nonzero(mask)
        assert abs(cols.mean() + 0.5 - col) < 2.0 and abs(rows.mean() + 0.5 - row) < 2.0, name
    # the colours under the masks are the bodies' own
    red = frame.rgb[frame.mask(bodies["box"])].astype(int)
    blue = frame.rgb[frame.mask(bodies["sphere"])].astype(int)
    assert np.all(red[:, 0] > red[:, 1] + 50) and np.all(blue[:, 2] > blue[:, 0] + 50)


def test_sphere_covers_the_area_optics_predicts(scene):
    cid, bodies = scene
    cam = Camera(cid, CFG)
    mask = cam.capture(0.0).mask(bodies["sphere"])
    d = np.linalg.norm(SPHERE_AT - np.array(CFG.position))
    f_px = (H / 2) / math.tan(math.radians(CFG.fov_deg) / 2)
    radius_px = f_px * SPHERE_R / math.sqrt(d**2 - SPHERE_R**2)  # near the image centre
    assert mask.sum() == pytest.approx(math.pi * radius_px**2, rel=0.12)


def test_moved_body_moves_in_the_mask_and_depth_is_metric(scene):
    cid, bodies = scene
    cam = Camera(cid, CFG)
    new = np.array([0.5, -0.5, 1.5])
    p.resetBasePositionAndOrientation(bodies["sphere"], new.tolist(), [0, 0, 0, 1],
                                      physicsClientId=cid)
    frame = cam.capture(2.0)
    (col, row), = cam.project(new[None])[0]
    rows, cols = np.nonzero(frame.mask(bodies["sphere"]))
    assert abs(cols.mean() + 0.5 - col) < 2.0 and abs(rows.mean() + 0.5 - row) < 2.0
    # the nearest point of the sphere lies r in front of its centre along the view ray
    forward = np.subtract(CFG.target, CFG.position)
    forward /= np.linalg.norm(forward)
    centre_depth = float(np.dot(new - np.array(CFG.position), forward))
    depth = frame.depth_m()[int(row), int(col)]
    assert centre_depth - SPHERE_R - 0.03 < depth < centre_depth


def test_capture_if_due_records_simulated_times(scene):
    cid, _ = scene
    cam = Camera(cid, CameraConfig(width=64, height=48, rate_hz=10.0))
    frames = [f for k in range(480) if (f := cam.capture_if_due(k / 240.0)) is not None]
    times = np.array([f.time for f in frames])
    assert len(frames) == 20
    # frame k at the first physics step at or after k / 10 s
    np.testing.assert_allclose(times, np.ceil(np.arange(20) / 10.0 * 240 - 1e-6) / 240)


def test_shadow_is_set_on_every_call(scene):
    cid, bodies = scene
    plain = Camera(cid, CFG).capture(0.0)
    shadowed = Camera(cid, CameraConfig(**{**CFG.__dict__, "shadow": True})).capture(0.0)
    again = Camera(cid, CFG).capture(0.0)
    floor = plain.mask(bodies["floor"])
    darker = (shadowed.rgb.astype(int).sum(axis=2) < plain.rgb.astype(int).sum(axis=2) - 30)
    assert np.count_nonzero(darker & floor) > 100  # the box and sphere cast shadows
    np.testing.assert_array_equal(again.rgb, plain.rgb)  # shadow=False did not stick off
    np.testing.assert_array_equal(again.segmentation, plain.segmentation)


def test_project_marks_points_behind_or_outside():
    cid = p.connect(p.DIRECT)
    try:
        cam = Camera(cid, CFG)
        behind = np.array(CFG.position) * 2.0  # behind the camera
        far_left = np.array([0.0, 40.0, 0.0])
        _, ok = cam.project(np.array([CFG.target, behind, far_left]))
        np.testing.assert_array_equal(ok, [True, False, False])
        (col, row), = cam.project(np.array([CFG.target]))[0]
        assert col == pytest.approx(W / 2) and row == pytest.approx(H / 2)
    finally:
        p.disconnect(cid)


def test_egl_falls_back_when_not_loaded_first(scene, caplog):
    cid, bodies = scene
    cam = Camera(cid, CameraConfig(**{**CFG.__dict__, "renderer": "egl"}))
    with caplog.at_level(logging.WARNING, logger="testbed.camera"):
        frame = cam.capture(0.0)
    assert cam.renderer_used == "tiny" and "EGL not loaded" in caplog.text
    assert frame.mask(bodies["box"]).any()


def test_egl_renders_the_same_scene_when_loaded_first():
    cid = p.connect(p.DIRECT)
    try:
        if not load_egl(cid):
            pytest.skip("EGL plugin does not load on this machine")
        bodies = build_scene(cid)
        tiny = Camera(cid, CFG).capture(0.0)
        egl_cam = Camera(cid, CameraConfig(**{**CFG.__dict__, "renderer": "egl"}))
        egl = egl_cam.capture(0.0)
        assert egl_cam.renderer_used == "egl"
        for b in bodies.values():
            a, c = tiny.mask(b), egl.mask(b)
            assert np.count_nonzero(a & c) / np.count_nonzero(a | c) > 0.85
        # a plane shape would crash EGL: the camera must refuse it and fall back
        p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid), -1,
                          [0, 0, -5], physicsClientId=cid)
        egl_cam.capture(1.0)
        assert egl_cam.renderer_used == "tiny"
    finally:
        p.disconnect(cid)


def test_config_checks():
    with pytest.raises(ConfigError, match=r"camera: camera target must differ"):
        from_table(CameraConfig, {"position": [1, 1, 1], "target": [1, 1, 1]}, "e.toml", "camera")
    with pytest.raises(ConfigError, match=r"camera.width: 8 is out of range"):
        from_table(CameraConfig, {"width": 8}, "e.toml", "camera")
    with pytest.raises(ConfigError, match=r"camera.renderer"):
        from_table(CameraConfig, {"renderer": "opengl"}, "e.toml", "camera")
    with pytest.raises(ValueError, match="parallel"):
        CameraConfig(position=(0, 0, 5), target=(0, 0, 0))
    with pytest.raises(ValueError, match="not connected"):
        Camera(12345, CFG)


# ---- property tests -----------------------------------------------------------------------

coord = st.floats(-10.0, 10.0)


@st.composite
def camera_configs(draw):
    pos = np.array([draw(coord), draw(coord), draw(st.floats(0.5, 8.0))])
    target = np.array([draw(coord), draw(coord), draw(st.floats(0.0, 3.0))])
    forward = target - pos
    if np.linalg.norm(forward) < 0.5:
        target = pos + np.array([1.0, 0.0, -0.5])
        forward = target - pos
    # keep the view away from straight down, where world z cannot be "up"
    if np.linalg.norm(np.cross(forward / np.linalg.norm(forward), [0, 0, 1])) < 0.05:
        target = target + np.array([1.0, 0.0, 0.0])
    return CameraConfig(position=tuple(pos), target=tuple(target),
                        fov_deg=draw(st.floats(20.0, 120.0)), width=draw(st.integers(16, 1920)),
                        height=draw(st.integers(16, 1080)))


@pytest.fixture(scope="module")
def client():
    cid = p.connect(p.DIRECT)
    yield cid
    p.disconnect(cid)


@settings(max_examples=80, deadline=None)
@given(cfg=camera_configs(), u=st.floats(0.01, 0.99), v=st.floats(0.01, 0.99),
       depth=st.floats(0.2, 30.0))
def test_property_points_on_a_pixel_ray_project_to_that_pixel(client, cfg, u, v, depth):
    cam = Camera(client, cfg)
    (col, row), = cam.project(np.array([cfg.target]))[0]
    assert col == pytest.approx(cfg.width / 2, abs=1e-6)
    assert row == pytest.approx(cfg.height / 2, abs=1e-6)
    # the ray through image point (u, v), built from the camera's own axes
    eye = np.array(cfg.position)
    rot = cam.view[:3, :3]  # rows: right, up, back
    tan_half = np.tan(np.radians(cfg.fov_deg) / 2)
    x = (2 * u - 1) * tan_half * cfg.width / cfg.height
    y = (1 - 2 * v) * tan_half
    direction = rot.T @ np.array([x, y, -1.0])
    point = eye + depth * direction
    pix, ok = cam.project(point[None])
    assert ok[0] == (cfg.near_m <= depth <= cfg.far_m)
    assert pix[0, 0] == pytest.approx(u * cfg.width, abs=1e-6 * cfg.width)
    assert pix[0, 1] == pytest.approx(v * cfg.height, abs=1e-6 * cfg.height)


@settings(max_examples=60, deadline=None)
@given(cfg=camera_configs(), shadow=st.booleans(), renderer=st.sampled_from(["tiny", "egl"]))
def test_property_config_round_trips_through_a_toml_table(cfg, shadow, renderer):
    table = {k: list(v) if isinstance(v, tuple) else v for k, v in cfg.__dict__.items()}
    table.update(shadow=shadow, renderer=renderer)
    back = from_table(CameraConfig, table, "exp.toml", "camera")
    assert back == CameraConfig(**{**cfg.__dict__, "shadow": shadow, "renderer": renderer})
