"""Time-lapse images (Fig. 11) and H.264 video: vehicles at several places, trails, files."""

from __future__ import annotations

import cv2
import imageio_ffmpeg
import numpy as np
import pybullet as p
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from testbed.camera import Camera, CameraConfig, Frame
from testbed.timelapse import (
    PALETTE, Timelapse, VideoWriter, clean_background, compose_timelapse, mask_centroids,
    project_tracks, write_png, write_video,
)

CFG = CameraConfig(position=(0.0, -6.0, 4.0), target=(0.0, 0.0, 0.8), width=320, height=240,
                   rate_hz=10.0)
RADIUS = 0.15


def path_of(i: int, t: float) -> np.ndarray:
    """Vehicle ``i``'s position at ``t`` s: straight crossings of the room at 0.5 m/s."""
    if i == 0:
        return np.array([-2.0 + 0.5 * t, 0.0, 1.0])
    return np.array([1.5, -1.5 + 0.4 * t, 1.3])


@pytest.fixture()
def room():
    cid = p.connect(p.DIRECT)
    floor_vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[6, 6, 0.01],
                                    rgbaColor=[0.85, 0.85, 0.8, 1], physicsClientId=cid)
    p.createMultiBody(0, -1, floor_vis, [0, 0, -0.01], physicsClientId=cid)
    bar_vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.03, 0.03, 1.0],
                                  rgbaColor=[0.6, 0.4, 0.2, 1], physicsClientId=cid)
    p.createMultiBody(0, -1, bar_vis, [0.0, 1.0, 1.0], physicsClientId=cid)
    vehicles = []
    for i, color in enumerate(([0.1, 0.1, 0.1, 1], [0.9, 0.1, 0.1, 1])):
        vis = p.createVisualShape(p.GEOM_SPHERE, radius=RADIUS, rgbaColor=color,
                                  physicsClientId=cid)
        vehicles.append(p.createMultiBody(0, -1, vis, path_of(i, 0.0).tolist(),
                                          physicsClientId=cid))
    yield cid, vehicles, Camera(cid, CFG)
    p.disconnect(cid)


def fly(cid, vehicles, camera, duration=8.0, physics_hz=48.0):
    """Move the vehicles along their paths; return camera frames and true positions."""
    frames, truth = [], []
    for k in range(int(duration * physics_hz) + 1):
        t = k / physics_hz
        pos = [path_of(i, t) for i in range(len(vehicles))]
        for b, x in zip(vehicles, pos):
            p.resetBasePositionAndOrientation(b, x.tolist(), [0, 0, 0, 1], physicsClientId=cid)
        truth.append(pos)
        if (f := camera.capture_if_due(t)) is not None:
            frames.append(f)
    return frames, np.array(truth)


def test_timelapse_holds_each_vehicle_at_several_distinct_places(room, tmp_path):
    cid, vehicles, cam = room
    frames, truth = fly(cid, vehicles, cam)
    lapse = Timelapse(vehicles)
    chosen = {0, 20, 40, 60, 80}
    for k, f in enumerate(frames):
        lapse.add(f, exposure=k in chosen)
    image = lapse.compose(fade=0.4)
    assert image.shape == (240, 320, 3) and len(lapse.exposures) == 5
    assert lapse.tracks.shape == (len(frames), 2, 2)
    background = clean_background(lapse.exposures, vehicles)
    # an empty room rendered for real: the clean background has no vehicle left in it
    for b in vehicles:
        p.resetBasePositionAndOrientation(b, [0, 0, -50], [0, 0, 0, 1], physicsClientId=cid)
    empty = cam.capture(99.0).rgb
    assert np.mean(np.all(background == empty, axis=2)) > 0.995
    for i, b in enumerate(vehicles):
        places = []
        for f in lapse.exposures:
            m = f.mask(b)
            assert m.sum() > 20
            # the composite shows something other than the empty room where the vehicle was
            changed = np.any(np.abs(image[m].astype(int) - empty[m].astype(int)) > 25, axis=1)
            assert changed.mean() > 0.9, (i, f.time)
            places.append(mask_centroids(f, [b])[0])
        places = np.array(places)
        gaps = np.linalg.norm(np.diff(places, axis=0), axis=1)
        assert np.all(gaps > 8.0), gaps  # distinct places, pixels apart
        # the newest exposure is pasted at full opacity
        m = lapse.exposures[-1].mask(b)
        np.testing.assert_array_equal(image[m], lapse.exposures[-1].rgb[m])
    out = write_png(tmp_path / "lapse.png", image)
    back = cv2.imread(str(out), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(back[:, :, ::-1], image)


def test_trails_follow_the_vehicles_in_their_colours(room):
    cid, vehicles, cam = room
    frames, truth = fly(cid, vehicles, cam)
    exposures = [frames[0], frames[-1]]
    tracks = project_tracks(cam, truth)
    assert tracks.shape == (len(truth), 2, 2) and np.isfinite(tracks).all()
    image = compose_timelapse(exposures, vehicles, trails=tracks, fade=1.0, caption=False,
                              trail_thickness=3)
    empty = clean_background(exposures, vehicles)
    covered = np.zeros(image.shape[:2], dtype=bool)
    for f in exposures:
        covered |= np.isin(f.segmentation, vehicles)
    for i in range(2):
        # mid-way along the path, where no exposure covers it: the trail's own colour
        mid = tracks[len(tracks) // 2, i]
        c, r = int(mid[0]), int(mid[1])
        assert not covered[r, c]
        np.testing.assert_allclose(image[r, c], PALETTE[i], atol=40)
        assert np.abs(image[r, c].astype(int) - empty[r, c].astype(int)).max() > 40
    # the trail from the true positions passes through the mask centroids of the exposures
    for f in exposures:
        k = int(round(f.time * 48.0))
        np.testing.assert_allclose(mask_centroids(f, vehicles), tracks[k], atol=2.5)


def test_compose_rejects_bad_input(room):
    cid, vehicles, cam = room
    f = cam.capture(0.0)
    small = Camera(cid, CameraConfig(width=64, height=48)).capture(0.0)
    with pytest.raises(ValueError, match="different sizes"):
        compose_timelapse([f, small], vehicles)
    with pytest.raises(ValueError, match="fade"):
        compose_timelapse([f], vehicles, fade=1.5)
    with pytest.raises(ValueError, match="trails must be"):
        compose_timelapse([f], vehicles, trails=np.zeros((3, 5, 2)))
    with pytest.raises(ValueError, match="no exposure"):
        Timelapse(vehicles).compose()
    with pytest.raises(ValueError, match="uint8"):
        write_png("/tmp/x.png", np.zeros((4, 4, 3)))


def test_mp4_is_h264_yuv420p_with_every_frame(room, tmp_path):
    cid, vehicles, _ = room
    # odd size on purpose: the writer pads to even dimensions
    cam = Camera(cid, CameraConfig(**{**CFG.__dict__, "width": 161, "height": 121}))
    frames, _ = fly(cid, vehicles, cam, duration=2.35)
    assert len(frames) == 24
    path = write_video(tmp_path / "run.mp4", frames, fps=12.0)
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = reader.__next__()
    decoded = [np.frombuffer(b, dtype=np.uint8).reshape(122, 162, 3) for b in reader]
    assert meta["codec"].startswith("h264")
    assert "yuv420p" in meta["pix_fmt"]
    assert meta["size"] == (162, 122) and meta["fps"] == pytest.approx(12.0)
    assert len(decoded) == 24
    # the content survives the lossy round trip (away from the time stamp in the corner)
    err = np.abs(decoded[10][40:121, :161].astype(int) - frames[10].rgb[40:].astype(int))
    assert err.mean() < 4.0
    with open(path, "rb") as fh:
        head = fh.read(64)
    assert b"ftyp" in head  # an MP4 container
    # faststart: the moov index is before the media data, as browsers stream it
    data = path.read_bytes()
    assert data.find(b"moov") < data.find(b"mdat")


def test_video_writer_refuses_mixed_sizes_and_empty_videos(tmp_path):
    video = VideoWriter(tmp_path / "v.mp4", fps=5.0)
    video.append(np.zeros((40, 60, 3), dtype=np.uint8), time=0.0)
    with pytest.raises(ValueError, match="size"):
        video.append(np.zeros((42, 60, 3), dtype=np.uint8))
    video.close()
    video.close()
    assert video.frames_written == 1
    with pytest.raises(ValueError, match="no frames"):
        VideoWriter(tmp_path / "empty.mp4").close()
    with pytest.raises(ValueError, match="fps"):
        VideoWriter(tmp_path / "bad.mp4", fps=0.0)


def fake_frame(t: float) -> Frame:
    return Frame(t, np.zeros((4, 4, 3), np.uint8), np.full((4, 4), -1, np.int32),
                 np.ones((4, 4), np.float32), "room", 0.05, 50.0)



@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(1, 6), fade=st.floats(0.0, 1.0))
def test_property_compose_pastes_exposures_over_the_clean_room(seed, k, fade):
    from testbed.camera import Frame
    rng = np.random.default_rng(seed)
    h, w, ids = 24, 32, [3, 7]
    room = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    frames = []
    for j in range(k):
        seg = rng.choice([-1, 0, 3, 7], size=(h, w), p=[0.6, 0.2, 0.1, 0.1]).astype(np.int32)
        rgb = room.copy()
        veh = np.isin(seg, ids)
        rgb[veh] = rng.integers(0, 256, (int(veh.sum()), 3), dtype=np.uint8)
        frames.append(Frame(float(j), rgb, seg, np.zeros((h, w), np.float32), "c", 0.05, 50.0))
    covered_all = np.all([np.isin(f.segmentation, ids) for f in frames], axis=0)
    bg = clean_background(frames, ids)
    np.testing.assert_array_equal(bg[~covered_all], room[~covered_all])
    no_trails = np.full((1, 2, 2), np.nan)
    image = compose_timelapse(frames, ids, trails=no_trails, fade=fade, caption=False)
    anywhere = np.any([np.isin(f.segmentation, ids) for f in frames], axis=0)
    np.testing.assert_array_equal(image[~anywhere], room[~anywhere])
    newest = np.isin(frames[-1].segmentation, ids)
    np.testing.assert_array_equal(image[newest], frames[-1].rgb[newest])
    if k > 1:  # the oldest exposure, where no later one covers it, at opacity fade
        only_first = np.isin(frames[0].segmentation, ids) & ~np.any(
            [np.isin(f.segmentation, ids) for f in frames[1:]], axis=0) & ~covered_all
        want = fade * frames[0].rgb[only_first] + (1 - fade) * room[only_first]
        np.testing.assert_allclose(image[only_first], want, atol=0.51)
