"""A run's video and time-lapse images, drawn from the vehicles' true poses over the room.

The room is rendered once by the camera (PyBullet), the vehicles painted out of that image
(``cv2.inpaint`` over their segmentation mask); the room's markers (:class:`Overlay.background`)
go on top. Every frame after that is drawn, not rendered (see :mod:`testbed.overlay`): trails,
targets, the vehicles from their true poses read from PyBullet, a caption with the time, the PSG
iteration and the video's speed. The video's frame is kept from one frame to the next
(:class:`_Canvas`): only the rectangles the moving things were drawn in, this frame and the last,
are restored from the room and converted to the encoder's I420 again, so a frame costs 1.5-2.5
ms to draw and convert at 1280 x 720 with four vehicles (the room is rendered once, at half
resolution with its small bodies at full, :meth:`RunPictures._render_room`); the encoder (x264,
one thread, a process of its own) about 2-3 ms more, the same for a frame identical to the last,
so the frame rate sets the pictures' share of a run (``bench/experiments.py`` measures it: :attr:`RunPictures.busy_cpu_s`,
``VideoWriter.feed_cpu_s`` and the encoder's process).

- **video**: a frame each ``1 / camera.config.rate_hz`` simulated seconds (5 Hz by default: the
  experiment's ``[outputs.camera] rate_hz``), played at ``rate_hz * video_speed`` frames per
  second: at ``video_speed = 1`` it lasts as long as the flight;
- **time-lapse**: one image per *segment* (a marked frame ends one: for PSG, an iteration; what
  follows the last mark, the landing, is in the video only), or of the whole run when nothing
  was marked: the segment's paths under ``exposures`` instants of it (the newest opaque, older
  ones fading), with the targets.

API::

    pics = RunPictures(camera, body_ids, overlay, exposures=8, video_speed=1.0)
    pics.frame(t, mark=False, iteration=None, iterations=None, targets=None, pi=None)
    pics.finish(out_dir) -> {"timelapse": [png names], "video": "video.mp4", "video_speed": 1.0, ...}
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import time
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np
import pybullet as p

from testbed.camera import Camera
from testbed.overlay import Overlay, Rect, caption
from testbed.timelapse import VideoWriter, write_png

__all__ = ["RunPictures"]

log = logging.getLogger(__name__)

# x264 at a constant quantizer: 20 % less encoder CPU than crf 26 at 1280 x 720 (no rate-control
# analysis), and a PSNR of 45 dB or more on every frame of C's room (crf 26: 43.6 dB at worst)
_VIDEO_QP = 22
_VIDEO_THREADS = 1  # one x264 thread: 10-13 % less encoder CPU than its default (3 on two cores) on C


class _Canvas:
    """The video's frame kept from one frame to the next, in RGB and in I420 (what the encoder
    takes), over ``background``: only the rectangles drawn in are restored and converted again
    (the room is most of every frame and never changes). Even sizes only (I420's 2 x 2 chroma)."""

    def __init__(self, background: np.ndarray) -> None:
        self.background = background
        self.rgb = background.copy()
        self.yuv = cv2.cvtColor(self.rgb, cv2.COLOR_RGB2YUV_I420)  # (3H/2, W)
        h, w = background.shape[:2]
        flat = self.yuv.reshape(-1)
        n = h * w
        self._planes = (flat[:n].reshape(h, w), flat[n:n + n // 4].reshape(h // 2, w // 2),
                        flat[n + n // 4:].reshape(h // 2, w // 2))
        self._dirty: list[Rect] = []

    def _many(self, rects: list[Rect]) -> bool:
        """Whole-image copies are cheaper than many small ones (a swarm's vehicles)."""
        h, w = self.background.shape[:2]
        return len(rects) > 64 or sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in rects) > h * w / 3

    def restore(self) -> None:
        """The room back wherever the last frame drew."""
        if self._many(self._dirty):
            np.copyto(self.rgb, self.background)
            return
        for x0, y0, x1, y1 in self._dirty:
            self.rgb[y0:y1, x0:x1] = self.background[y0:y1, x0:x1]

    def commit(self, rects: list[Rect]) -> np.ndarray:
        """The I420 frame after drawing in ``rects``: those and the last frame's converted."""
        both = self._dirty + rects
        self._dirty = rects
        if self._many(both):
            cv2.cvtColor(self.rgb, cv2.COLOR_RGB2YUV_I420, dst=self.yuv)
            return self.yuv
        h, w = self.rgb.shape[:2]
        y_plane, u_plane, v_plane = self._planes
        for x0, y0, x1, y1 in both:  # widened to even pixels: each 2 x 2 block converts alone
            x0, y0, x1, y1 = x0 & ~1, y0 & ~1, min(w, x1 + (x1 & 1)), min(h, y1 + (y1 & 1))
            part = cv2.cvtColor(self.rgb[y0:y1, x0:x1], cv2.COLOR_RGB2YUV_I420).reshape(-1)
            n, rh, rw = (y1 - y0) * (x1 - x0), (y1 - y0) // 2, (x1 - x0) // 2
            y_plane[y0:y1, x0:x1] = part[:n].reshape(y1 - y0, x1 - x0)
            u_plane[y0 // 2:y1 // 2, x0 // 2:x1 // 2] = part[n:n + n // 4].reshape(rh, rw)
            v_plane[y0 // 2:y1 // 2, x0 // 2:x1 // 2] = part[n + n // 4:].reshape(rh, rw)
        return self.yuv


class _Segment:
    """The poses of one time-lapse segment, at most ``2 * cap`` samples (halved when full)."""

    def __init__(self, cap: int = 2000) -> None:
        self.cap = cap
        self.times: list[float] = []
        self.pos: list[np.ndarray] = []
        self.quat: list[np.ndarray] = []
        self.stride = 1
        self._count = 0

    def add(self, t: float, pos: np.ndarray, quat: np.ndarray) -> None:
        if self._count % self.stride == 0:
            self.times.append(t)
            self.pos.append(pos)
            self.quat.append(quat)
            if len(self.times) > 2 * self.cap:
                self.times, self.pos, self.quat = self.times[::2], self.pos[::2], self.quat[::2]
                self.stride *= 2
        self._count += 1

    def last(self) -> tuple[float, np.ndarray, np.ndarray]:
        return self.times[-1], self.pos[-1], self.quat[-1]


class RunPictures:
    """The video and time-lapse of one run (module docstring). ``body_ids`` in fleet order."""

    def __init__(self, camera: Camera, body_ids: Iterable[int], overlay: Overlay,
                 exposures: int = 8, video_speed: float = 1.0, timelapse: bool = True,
                 video: bool = True, trail_s: float = 3.0, fade: float = 0.3,
                 targets: np.ndarray | None = None) -> None:
        if camera.config.rate_hz <= 0 and video:
            raise ValueError("a video needs a camera with rate_hz > 0")
        if not video_speed > 0:
            raise ValueError(f"video_speed must be > 0, got {video_speed}")
        if exposures < 2:
            raise ValueError(f"exposures must be >= 2, got {exposures}")
        self.camera = camera
        self.body_ids = [int(b) for b in body_ids]
        self.overlay = overlay
        self.exposures = int(exposures)
        self.video_speed = float(video_speed)
        self.do_timelapse = timelapse
        self.do_video = video
        self.trail_s = float(trail_s)
        # poses sampled for the trails and the time-lapse paths: 10 Hz (chords of 10 cm at most at
        # 1 m/s), or every frame of a faster video
        self._trail_step = min(0.1, 1.0 / camera.config.rate_hz) if camera.config.rate_hz > 0 else 0.1
        self.fade = float(fade)
        self.targets = None if targets is None else np.asarray(targets, float).reshape(-1, 3)
        self.iteration: int | None = None
        self.iterations: int | None = None
        self.busy_s = 0.0  # wall time spent on pictures in the calling thread (drawing, rendering)
        self.busy_cpu_s = 0.0  # and its CPU time (the encoder's thread and process not included)
        self._feed_cpu_s = 0.0  # CPU of the thread feeding the encoder (VideoWriter.feed_cpu_s)
        self.frames_drawn = 0
        self.failed = False
        self._marked = False  # a segment was marked: images of marked segments only
        self._base: np.ndarray | None = None  # the rendered room, vehicles painted out
        self._markers: np.ndarray | None = None  # the room's markers over it (for the shares pi)
        self._background: np.ndarray | None = None  # and the targets
        self._canvas: _Canvas | None = None
        self._pi: np.ndarray | None = None
        # (t, the positions' pixels and in-front flags: Overlay.pixels) within trail_s
        self._recent: list[tuple[float, np.ndarray, np.ndarray]] = []
        self._segment = _Segment()
        self._images: list[np.ndarray] = []
        self._places: list[list[int]] = []
        self._video: VideoWriter | None = None
        self._tmp: Path | None = None
        self._result: dict | None = None

    # ------------------------------------------------------------------ the run's calls
    def frame(self, t: float, mark: bool = False, *, iteration: int | None = None,
              iterations: int | None = None, targets: np.ndarray | None = None,
              pi: np.ndarray | None = None) -> None:
        """Called every control tick at ``t`` s; ``mark`` ends a time-lapse segment. The keyword
        arguments update what the captions and markers show from now on: the PSG ``iteration``
        (of ``iterations``), each vehicle's ``targets`` (N, 3) m, the desired shares ``pi``."""
        if self.failed:
            return
        start, cpu = time.perf_counter(), time.thread_time()
        try:
            self._frame(t, mark, iteration, iterations, targets, pi)
        except Exception:  # pictures must never cost the flight
            log.exception("pictures failed at t = %.2f s; no more frames this run", t)
            self.failed = True
        finally:
            self.busy_s += time.perf_counter() - start
            self.busy_cpu_s += time.thread_time() - cpu

    def _frame(self, t, mark, iteration, iterations, targets, pi) -> None:
        if iteration is not None:
            self.iteration = int(iteration)
        if iterations is not None:
            self.iterations = int(iterations)
        if targets is not None:
            self.targets = np.asarray(targets, float).reshape(-1, 3)
            self._background = None
        if pi is not None and (self._pi is None or not np.array_equal(pi, self._pi)):
            self._pi = np.asarray(pi, float)
            self._markers = self._background = None
        sample = not self._recent or t - self._recent[-1][0] >= self._trail_step - 1e-9
        video = self.do_video and self.camera.take_due(t)
        if not (sample or video or mark):
            return  # most control ticks: the poses are not read
        pos, quat = self._poses()
        if sample:  # projected once, drawn in every frame of the next trail_s
            self._recent.append((t, *self.overlay.pixels(pos)))
        while self._recent and self._recent[0][0] < t - self.trail_s:
            self._recent.pop(0)
        if self.do_timelapse and (sample or mark):  # a segment ends where it was marked
            self._segment.add(t, pos, quat)
        if video:
            self._write_video_frame(t, pos, quat)
        if mark and self.do_timelapse:
            self._marked = True
            self._close_segment()
            last = self._segment.last()
            self._segment = _Segment()
            self._segment.add(*last)  # a segment starts where the last one ended

    def _poses(self) -> tuple[np.ndarray, np.ndarray]:
        cid = self.camera.client_id
        poses = [p.getBasePositionAndOrientation(b, physicsClientId=cid) for b in self.body_ids]
        return (np.array([q[0] for q in poses], float).reshape(-1, 3),
                np.array([q[1] for q in poses], float).reshape(-1, 4))

    # ------------------------------------------------------------------ drawing
    def background(self) -> np.ndarray:
        """The room with its markers and the targets (rendered once, vehicles painted out; the
        markers redrawn when the targets or the desired shares change)."""
        if self._base is None:
            rgb, seg = self._render_room()
            mask = cv2.dilate(np.isin(seg, self.body_ids).astype(np.uint8), np.ones((5, 5), np.uint8))
            self._base = cv2.inpaint(rgb, mask, 5, cv2.INPAINT_TELEA) if mask.any() else rgb
        if self._markers is None:
            self._markers = self.overlay.background(self._base, self._pi)
        if self._background is None:
            self._background = self._markers.copy()
            if self.targets is not None:
                self.overlay.draw_targets(self._background, self.targets)
        return self._background

    def _render_room(self) -> tuple[np.ndarray, np.ndarray]:
        """The room's image and segmentation at the camera's resolution, for a quarter of the cost
        of rendering it: rendered at half the resolution, then every body small in the picture
        (a bar; not the floor or a wall, of one colour, nor a vehicle) again at full resolution
        over its box (:meth:`Camera.capture` of a window: the same pixels a whole image has)."""
        cam, c = self.camera, self.camera.config
        half = cam.capture(0.0, scale=0.5)
        rgb = cv2.resize(half.rgb, (c.width, c.height), interpolation=cv2.INTER_LINEAR)
        seg = cv2.resize(half.segmentation, (c.width, c.height), interpolation=cv2.INTER_NEAREST)
        for x0, y0, x1, y1 in self._small_bodies():
            f = cam.capture(0.0, window=(x0, y0, x1, y1))
            rgb[y0:y1, x0:x1], seg[y0:y1, x0:x1] = f.rgb, f.segmentation
        return rgb, seg

    def _small_bodies(self, margin: int = 3, large: float = 0.25) -> list[Rect]:
        """The image boxes of the bodies other than the vehicles whose box (the projection of
        their bounding box in the world: a body without a collision shape has none and stays at
        half resolution) covers less than ``large`` of the image and is wholly in front."""
        cam, cid = self.camera, self.camera.client_id
        w, h = cam.config.width, cam.config.height
        boxes = []
        for k in range(p.getNumBodies(physicsClientId=cid)):
            body = p.getBodyUniqueId(k, physicsClientId=cid)
            if body in self.body_ids:
                continue
            for link in range(-1, p.getNumJoints(body, physicsClientId=cid)):
                lo, hi = p.getAABB(body, link, physicsClientId=cid)
                corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                    for z in (lo[2], hi[2])])
                depth = corners @ cam.view[2, :3] + cam.view[2, 3]  # negative in front
                if not (np.all(np.isfinite(corners)) and np.all(depth < -cam.config.near_m)):
                    continue  # partly behind the camera: large, at half resolution
                px = cam.project(corners)[0]
                x0, y0 = np.maximum(np.floor(px.min(axis=0)) - margin, 0).astype(int)
                x1, y1 = np.minimum(np.ceil(px.max(axis=0)) + margin + 1, (w, h)).astype(int)
                if x1 > x0 and y1 > y0 and (x1 - x0) * (y1 - y0) < large * w * h:
                    boxes.append((int(x0), int(y0), int(x1), int(y1)))
        return boxes

    def _caption(self, t: float) -> list[str]:
        text = f"t = {t:6.2f} s"
        if self.iteration is not None:
            of = f"/{self.iterations}" if self.iterations else ""
            text += f"   PSG iteration {self.iteration}{of}"
        speed = f"{self.video_speed:g}x" if self.video_speed != 1 else "flight speed"
        return [text, f"video: {speed}"]

    def draw(self, t: float, pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
        """One video frame at ``t`` s with the vehicles at ``pos`` (N, 3), ``quat`` (N, 4)."""
        img = self.background().copy()
        self._paint(img, t, pos, quat)
        return img

    def _paint(self, img: np.ndarray, t: float, pos: np.ndarray, quat: np.ndarray) -> list[Rect]:
        """What moves, drawn over the room in ``img``: trails, vehicles, caption; where."""
        now_px, now_front = self.overlay.pixels(pos)
        px = np.stack([q[1] for q in self._recent] + [now_px])
        front = np.stack([q[2] for q in self._recent] + [now_front])
        rects = self.overlay.draw_tracks(img, px, front)
        rects += self.overlay.draw_vehicles(img, pos, quat)
        rects.append(caption(img, self._caption(t)))
        return rects

    def _write_video_frame(self, t: float, pos: np.ndarray, quat: np.ndarray) -> None:
        if self._video is None:
            self._tmp = Path(tempfile.mkdtemp(prefix="testbed-video-"))
            self._video = VideoWriter(self._tmp / "video.mp4",
                                      fps=self.camera.config.rate_hz * self.video_speed,
                                      annotate=False, qp=_VIDEO_QP, preset="ultrafast",
                                      threads=_VIDEO_THREADS)
        background = self.background()
        h, w = background.shape[:2]
        if h % 2 or w % 2:  # the writer pads odd sizes: whole frames
            self._video.append(self.draw(t, pos, quat))
        else:  # only what moved is restored, drawn and converted (_Canvas)
            if self._canvas is None or self._canvas.background is not background:
                self._canvas = _Canvas(background)
            self._canvas.restore()
            rects = self._paint(self._canvas.rgb, t, pos, quat)
            self._video.append_i420(self._canvas.commit(rects))
        self.frames_drawn += 1

    def _close_segment(self) -> None:
        seg = self._segment
        if len(seg.times) < 2:
            return
        img = self.background().copy()
        self.overlay.draw_trails(img, np.stack(seg.pos))
        picks = np.unique(np.round(np.linspace(0, len(seg.times) - 1, self.exposures)).astype(int))
        clean = img.copy()
        for j, k in enumerate(picks):  # oldest first: each one blended into the room, newer on top
            alpha = self.fade + (1.0 - self.fade) * j / max(1, len(picks) - 1)
            layer = img.copy()
            rects = self.overlay.draw_vehicles(layer, seg.pos[k], seg.quat[k],
                                               labels=(k == picks[-1]))
            if not rects:
                continue
            x0, y0 = min(r[0] for r in rects), min(r[1] for r in rects)  # where they were drawn
            x1, y1 = max(r[2] for r in rects), max(r[3] for r in rects)
            roi, drawn = img[y0:y1, x0:x1], layer[y0:y1, x0:x1]
            changed = cv2.threshold(cv2.cvtColor(cv2.absdiff(drawn, roi), cv2.COLOR_RGB2GRAY),
                                    0, 255, cv2.THRESH_BINARY)[1]
            cv2.copyTo(cv2.addWeighted(drawn, alpha, clean[y0:y1, x0:x1], 1.0 - alpha, 0.0),
                       changed, roi)
        times = [seg.times[k] for k in picks]
        head = f"t = {times[0]:.1f} ... {times[-1]:.1f} s, {len(picks)} instants"
        if self.iteration is not None:
            head = f"PSG iteration {self.iteration}: " + head
        caption(img, [head, "older instants fainter, paths in each vehicle's colour"])
        self._images.append(img)
        self._places.append(self._distinct_places([seg.pos[k] for k in picks]))

    def _distinct_places(self, poses: list[np.ndarray], min_pixels: float = 4.0) -> list[int]:
        """Per vehicle, at how many places at least ``min_pixels`` apart the image shows it."""
        px = np.stack([self.camera.project(q)[0] for q in poses])  # (E, N, 2)
        counts = []
        for i in range(px.shape[1]):
            seen: list[np.ndarray] = []
            for c in px[:, i]:
                if np.all(np.isfinite(c)) and all(np.linalg.norm(c - s) >= min_pixels for s in seen):
                    seen.append(c)
            counts.append(len(seen))
        return counts

    # ------------------------------------------------------------------ the files
    def finish(self, out: str | Path) -> dict:
        """Write ``timelapse_<k>.png`` and ``video.mp4`` into ``out``; what was written, for the
        report (names relative to ``out``, the video's speed, frames and duration)."""
        if self._result is not None:
            return dict(self._result)
        start, cpu = time.perf_counter(), time.thread_time()
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        result: dict = {}
        if self.do_timelapse:
            if not self._marked:  # no segments marked (e.g. SCP): one image of the whole flight
                self._close_segment()
            result["timelapse"] = [write_png(out / f"timelapse_{k}.png", img).name
                                   for k, img in enumerate(self._images, start=1)]
            result["timelapse_places"] = self._places
        if self._video is not None:
            self._video.close()
            target = out / "video.mp4"
            shutil.move(str(self._video.path), target)
            shutil.rmtree(self._tmp, ignore_errors=True)
            fps = self._video.fps
            self._feed_cpu_s = self._video.feed_cpu_s
            result.update(video=target.name, video_frames=self._video.frames_written,
                          video_bytes=target.stat().st_size,
                          video_fps=round(fps, 6), video_speed=self.video_speed,
                          video_duration_s=round(self._video.frames_written / fps, 3),
                          video_size=[self.camera.config.width, self.camera.config.height])
            self._video = None
        self.busy_s += time.perf_counter() - start
        self.busy_cpu_s += time.thread_time() - cpu
        result["pictures_wall_s"] = round(self.busy_s, 3)
        result["pictures_cpu_s"] = round(self.busy_cpu_s, 3)
        result["pictures_feed_cpu_s"] = round(self._feed_cpu_s, 3)
        self._result = result
        return dict(result)
