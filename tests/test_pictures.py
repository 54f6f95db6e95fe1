"""A run's video and time-lapse (testbed.pictures, testbed.overlay): drawn where the camera sees
the room, at flight speed, with the room's markers; a camera fitted to the room sees all of it."""

from __future__ import annotations

import cv2
import imageio_ffmpeg
import numpy as np
import pybullet as p
import pytest

from testbed.camera import Camera, CameraConfig
from testbed.overlay import Overlay, SceneMarkers, VEHICLE_COLOURS
from testbed.pictures import RunPictures

LO, HI = (-3.0, -3.0, 0.0), (3.0, 3.0, 3.0)
CFG = CameraConfig(width=640, height=360, rate_hz=10.0).fitted(LO, HI)
BINS = np.array([[-2.0, -2.0, 0.0, 0.0], [0.0, -2.0, 2.0, 0.0], [-2.0, 0.0, 0.0, 2.0],
                 [0.0, 0.0, 2.0, 2.0]])
PI = np.array([0.0, 0.5, 0.5, 0.0])


def path_of(i: int, t: float) -> np.ndarray:
    """Vehicle ``i`` at ``t`` s: crossing the room at 0.5 m/s, 1 m up."""
    return np.array([-2.0 + 0.5 * t, -1.0 + 2.0 * i, 1.0])


@pytest.fixture()
def room():
    cid = p.connect(p.DIRECT)
    floor = p.createVisualShape(p.GEOM_BOX, halfExtents=[6, 6, 0.01], rgbaColor=[0.8, 0.8, 0.78, 1],
                                physicsClientId=cid)
    p.createMultiBody(0, -1, floor, [0, 0, -0.01], physicsClientId=cid)
    vehicles = []
    for i in range(2):
        vis = p.createVisualShape(p.GEOM_SPHERE, radius=0.1, rgbaColor=[0.2, 0.2, 0.2, 1],
                                  physicsClientId=cid)
        vehicles.append(p.createMultiBody(0, -1, vis, path_of(i, 0.0).tolist(), physicsClientId=cid))
    cam = Camera(cid, CFG)
    overlay = Overlay(cam, SceneMarkers(LO, HI, BINS, PI, np.zeros((0, 3))), ("cf1", "cf2"))
    yield cid, vehicles, cam, overlay
    p.disconnect(cid)


def test_fitted_camera_sees_the_whole_room_and_no_more_than_it_needs():
    corners = np.array([[x, y, z] for x in (LO[0], HI[0]) for y in (LO[1], HI[1])
                        for z in (LO[2], HI[2])])
    cid = p.connect(p.DIRECT)
    try:
        for size in ((1280, 720), (640, 480)):
            cfg = CameraConfig(width=size[0], height=size[1]).fitted(LO, HI)
            px, ok = Camera(cid, cfg).project(corners)
            assert ok.all()
            assert np.ptp(px, axis=0).max() / max(size) > 0.5  # the room fills the picture
            # and no farther than needed: 5 % closer, a corner leaves the (margin-less) image
            eye, target = np.array(cfg.position), np.array(cfg.target)
            closer = CameraConfig(width=size[0], height=size[1],
                                  position=tuple(target + 0.9 * (eye - target)),
                                  target=tuple(target))
            assert not Camera(cid, closer).project(corners)[1].all()
    finally:
        p.disconnect(cid)
    given = CameraConfig(position=(1.0, -5.0, 3.0), target=(0.0, 0.0, 1.0))
    assert given.fitted(LO, HI) is given


def test_video_plays_at_flight_speed_and_shows_the_vehicles_where_they_are(room, tmp_path):
    cid, vehicles, cam, overlay = room
    pics = RunPictures(cam, vehicles, overlay, exposures=4, video_speed=1.0)
    marks = {96, 192, 288}  # three segments of 2 s at 48 Hz ticks
    for k in range(289):
        t = k / 48.0
        for i, b in enumerate(vehicles):
            p.resetBasePositionAndOrientation(b, path_of(i, t).tolist(), [0, 0, 0, 1],
                                              physicsClientId=cid)
        pics.frame(t, k in marks, iteration=1 + sum(k > m for m in marks), iterations=3)
    for k in range(289, 300):  # landing: in the video, not in a time-lapse
        pics.frame(k / 48.0)
    files = pics.finish(tmp_path)
    assert files["timelapse"] == ["timelapse_1.png", "timelapse_2.png", "timelapse_3.png"]
    assert files["video_frames"] == 63 and files["video_fps"] == 10.0  # 0..6.2 s at 10 Hz
    assert files["video_duration_s"] == pytest.approx(6.2, abs=0.11)  # as long as the flight
    assert pics.finish(tmp_path) == files
    x264 = (tmp_path / "video.mp4").read_bytes()  # x264 states its settings in the stream
    assert b"rc=cqp" in x264 and b" qp=22 " in x264  # a constant quantizer: no rate-control analysis
    reader = imageio_ffmpeg.read_frames(str(tmp_path / "video.mp4"))
    meta = next(reader)
    assert meta["size"] == (640, 360) and meta["fps"] == pytest.approx(10.0)
    frames = [np.frombuffer(f, np.uint8).reshape(360, 640, 3) for f in reader]
    assert len(frames) == 63
    bg = pics.background().astype(int)
    for k in (0, 30, 60):  # frame k at t = k / 10: each vehicle's dark hub at its true position
        for i in range(2):
            (c, r), = cam.project(path_of(i, k / 10.0)[None])[0]
            hub, room_px = frames[k][int(r), int(c)].astype(int), bg[int(r), int(c)]
            assert np.all(hub < 90) and room_px.sum() - hub.sum() > 150, (k, i)
    # drawn: the propeller discs in the vehicle's colour around the hub
    pos = np.array([path_of(i, 3.0) for i in range(2)])
    drawn = pics.draw(3.0, pos, np.tile([0.0, 0.0, 0.0, 1.0], (2, 1))).astype(int)
    for i in range(2):
        (c, r), = cam.project(pos[i][None])[0]
        patch = drawn[int(r) - 8:int(r) + 9, int(c) - 8:int(c) + 9]
        assert np.min(np.linalg.norm(patch - VEHICLE_COLOURS[i].astype(int), axis=2)) < 10, i
    cam4 = Camera(cid, CFG)  # a camera keeps its own frame schedule
    faster = RunPictures(cam4, vehicles, Overlay(cam4, overlay.scene, overlay.names),
                         video_speed=4.0, timelapse=False)
    for k in range(49):
        faster.frame(k / 48.0)
    f4 = faster.finish(tmp_path / "x4")
    assert f4["video_fps"] == 40.0 and f4["video_duration_s"] == pytest.approx(11 / 40)


def test_timelapse_shows_each_segment_at_several_places_newest_opaque(room, tmp_path):
    cid, vehicles, cam, overlay = room
    pics = RunPictures(cam, vehicles, overlay, exposures=5, video=False)
    for k in range(193):
        t = k / 48.0
        for i, b in enumerate(vehicles):
            p.resetBasePositionAndOrientation(b, path_of(i, t).tolist(), [0, 0, 0, 1],
                                              physicsClientId=cid)
        pics.frame(t, k in (96, 192))
    files = pics.finish(tmp_path)
    assert files["timelapse"] == ["timelapse_1.png", "timelapse_2.png"]  # not the tail after
    assert files["timelapse_places"] == [[5, 5], [5, 5]]
    whole = RunPictures(cam, vehicles, overlay, exposures=3, video=False)  # nothing marked (SCP)
    for k in range(49):
        whole.frame(k / 48.0)
    assert whole.finish(tmp_path / "scp")["timelapse"] == ["timelapse_1.png"]
    img = cv2.imread(str(tmp_path / "timelapse_2.png"))[:, :, ::-1].astype(int)
    bg = pics.background().astype(int)
    for i in range(2):
        (c, r), = cam.project(path_of(i, 4.0)[None])[0]  # the newest exposure, opaque
        patch = img[int(r) - 8:int(r) + 9, int(c) - 8:int(c) + 9]
        assert np.min(np.linalg.norm(patch - VEHICLE_COLOURS[i].astype(int), axis=2)) < 25
        assert np.all(img[int(r), int(c)] < 80) and bg[int(r), int(c)].sum() > 300
        (c0, r0), = cam.project(path_of(i, 2.0)[None])[0]  # the oldest: faded into the room
        assert img[int(r0), int(c0)].sum() > img[int(r), int(c)].sum() + 60  # lighter than the newest


def test_bins_are_shaded_by_pi_and_outlined(room):
    cid, vehicles, cam, overlay = room
    base = np.full((CFG.height, CFG.width, 3), 200, np.uint8)
    img = overlay.background(base).astype(int)
    # a point in each bin away from its label (centre), the grid (whole metres) and the edges
    centres = np.column_stack([0.3 * BINS[:, 0] + 0.7 * BINS[:, 2],
                               0.8 * BINS[:, 1] + 0.2 * BINS[:, 3], np.zeros(4)])
    px, ok = cam.project(centres)
    assert ok.all()
    tint = [200 - img[int(r), int(c), 0] for c, r in px]  # teal takes red away
    assert tint[0] == tint[3] == 0 and tint[1] > 30 and tint[2] > 30
    flat = overlay.background(base, pi=np.array([0.25, 0.25, 0.25, 0.25])).astype(int)
    assert all(200 - flat[int(r), int(c), 0] > 20 for c, r in px)
    # each bin's outline passes through the middle of its edge
    edge = np.array([[0.0, -1.0, 0.0]])  # between bins 0 and 1
    (c, r), = cam.project(edge)[0]
    assert np.abs(img[int(r) - 1:int(r) + 2, int(c) - 1:int(c) + 2] - 200).max() > 60


def test_video_frames_redraw_only_what_moved_and_equal_a_whole_redraw(room, tmp_path):
    """The video's frame is kept between frames: only the rectangles drawn in (trails, vehicles,
    caption) are restored and converted to I420 again; every frame equals the whole frame drawn
    afresh, as the encoder takes it, through turns, climbs, a new target and a new iteration."""
    cid, vehicles, cam, overlay = room
    pics = RunPictures(cam, vehicles, overlay, exposures=3, timelapse=False)
    sent = []
    pics._write_video_frame = (lambda t, pos, quat, write=pics._write_video_frame:
                               (write(t, pos, quat), sent.append((pics.draw(t, pos, quat),
                                                                  pics._canvas.yuv.copy()))))
    for k in range(300):  # 6.2 s: trails grow, then lose their tails; vehicle 1 jumps at 2 s
        t = k / 48.0
        for i, b in enumerate(vehicles):
            q = p.getQuaternionFromEuler([0.3 * np.sin(t), 0.2, t + i])
            jump = [0.0, -1.5 if i == 1 and k >= 96 else 0.0, 0.6 * np.sin(t)]
            p.resetBasePositionAndOrientation(b, (path_of(i, t) + jump).tolist(), q,
                                              physicsClientId=cid)
        pics.frame(t, iteration=1 + (k > 70), iterations=2,
                   targets=np.array([path_of(i, 6.0) for i in range(2)]) if k == 40 else None)
    pics.finish(tmp_path)
    assert len(sent) == 63
    for k, (whole, yuv) in enumerate(sent):
        assert np.array_equal(cv2.cvtColor(whole, cv2.COLOR_RGB2YUV_I420), yuv), k
    moved = np.any(sent[10][0] != sent[11][0], axis=2)
    assert 0 < moved.sum() < 0.05 * moved.size  # a frame differs from the last in a few places


def test_room_rendered_at_half_resolution_with_small_bodies_at_full(tmp_path):
    """The room's image costs a quarter of a render: half resolution, then every small body (a
    bar) rendered again at full resolution over its box; its pixels are those of a whole render,
    the floor's within a grey level."""
    cid = p.connect(p.DIRECT)
    try:
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[6, 6, 0.05], physicsClientId=cid)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[6, 6, 0.05],
                                  rgbaColor=[0.78, 0.78, 0.75, 1], physicsClientId=cid)
        p.createMultiBody(0, col, vis, [0, 0, -0.05], physicsClientId=cid)
        bars = []
        for x, y in ((-1.0, 0.5), (1.2, -0.8)):  # thin: 2 to 4 pixels wide in this picture
            col = p.createCollisionShape(p.GEOM_CYLINDER, radius=0.03, height=2.0,
                                         physicsClientId=cid)
            vis = p.createVisualShape(p.GEOM_CYLINDER, radius=0.03, length=2.0,
                                      rgbaColor=[0.62, 0.45, 0.25, 1], physicsClientId=cid)
            bars.append(p.createMultiBody(0, col, vis, [x, y, 1.0], physicsClientId=cid))
        cam = Camera(cid, CFG)
        pics = RunPictures(cam, [], Overlay(cam, SceneMarkers(LO, HI), ()), video=False)
        rgb, seg = pics._render_room()
        whole = cam.capture(0.0)
        on_bars = whole.mask(bars)
        assert on_bars.sum() > 200
        assert np.array_equal(rgb[on_bars], whole.rgb[on_bars])
        assert np.array_equal(seg == bars[0], whole.mask(bars[0]))
        assert np.abs(rgb.astype(int) - whole.rgb).mean() < 1.0
        with pytest.raises(ValueError, match="window"):
            cam.capture(0.0, window=(10, 0, 10, 20))
    finally:
        p.disconnect(cid)
