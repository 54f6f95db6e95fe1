"""Frames composed into time-lapse images (as the paper's Fig. 11) and browser-playable video.

Time-lapse: the vehicles at several instants (*exposures*) pasted over a clean background, with
their trails. The segmentation mask of each frame says which pixels show a vehicle, so:

- the **clean background** of a pixel is its colour in the latest frame where no vehicle covers
  it (pixels covered in every frame keep the first frame's colour);
- **trails** are drawn on the background under the vehicles, one colour per vehicle: either pixel
  tracks the caller gives (e.g. :meth:`testbed.camera.Camera.project` of the true positions at
  every physics step, see :func:`project_tracks`) or the centroids of each vehicle's mask in every
  frame seen (:class:`Timelapse` gathers them from all frames, cheaply, and keeps whole frames
  only for the exposures);
- **exposures** are pasted oldest first, newest on top, hiding the trail behind them; older ones
  blend into the clean background (``fade``: opacity of the oldest, rising linearly to 1 for the
  newest).

Video: :class:`VideoWriter` streams RGB frames to an H.264 MP4 (``libx264``, ``yuv420p``,
``+faststart``, even dimensions by edge padding) through the ffmpeg binary bundled in the
``imageio-ffmpeg`` wheel; nothing is downloaded. OpenCV's headless wheel has no H.264 encoder.
Images are written with OpenCV (:func:`write_png`).

API::

    lapse = Timelapse(body_ids, colors=None)
    lapse.add(frame, exposure=True|False)          # every frame adds to the trails
    image = lapse.compose(fade=0.35, trails=None)   # (H,W,3) uint8 RGB
    compose_timelapse(exposures, body_ids, trails=None, colors=None, fade=0.35) -> image
    clean_background(frames, body_ids) -> (H,W,3) uint8
    project_tracks(camera, positions (T,N,3)) -> (T,N,2) pixels, NaN where out of view
    write_png(path, rgb) -> Path
    with VideoWriter(path, fps=10.0) as video: video.append(frame_or_rgb, time=None)
    video.append_i420(yuv)                          # a frame already in I420, (3H/2, W) uint8
    write_video(path, frames, fps) -> Path          # frames: Frames or (H,W,3) uint8 arrays

A whole run's pictures, drawn rather than rendered frame by frame: :mod:`testbed.pictures`.
"""

from __future__ import annotations

import logging
import queue as _queue
import threading
import time as _time
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import imageio_ffmpeg
import numpy as np

from testbed.camera import Camera, Frame

__all__ = [
    "PALETTE", "Timelapse", "clean_background", "compose_timelapse", "mask_centroids",
    "project_tracks", "write_png", "VideoWriter", "write_video",
]

log = logging.getLogger(__name__)

# distinct trail colours, RGB (tab10)
PALETTE = np.array([
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
], dtype=np.uint8)


def _ids(body_ids: Iterable[int]) -> np.ndarray:
    ids = np.asarray(list(body_ids), dtype=np.int64)
    if ids.ndim != 1 or len(ids) == 0:
        raise ValueError("body_ids must be a non-empty sequence of body unique ids")
    return ids


def _check_same_shape(frames: Sequence[Frame]) -> tuple[int, int]:
    if not frames:
        raise ValueError("no frames")
    shape = frames[0].shape
    for f in frames:
        if f.shape != shape:
            raise ValueError(f"frames of different sizes: {shape} and {f.shape}")
    return shape


def clean_background(frames: Sequence[Frame], body_ids: Iterable[int]) -> np.ndarray:
    """(H,W,3) uint8: each pixel from the latest frame where none of ``body_ids`` covers it."""
    _check_same_shape(frames)
    ids = _ids(body_ids)
    out = frames[0].rgb.copy()
    for f in frames:
        free = ~np.isin(f.segmentation, ids)
        out[free] = f.rgb[free]
    return out


def mask_centroids(frame: Frame, body_ids: Iterable[int]) -> np.ndarray:
    """(N,2) [column, row] pixel centroid of each body's mask in ``frame`` (NaN if unseen)."""
    ids = _ids(body_ids)
    seg = frame.segmentation
    h, w = seg.shape
    flat = seg.ravel()
    pix = np.flatnonzero(np.isin(flat, ids))
    order = np.argsort(ids)
    slot = order[np.searchsorted(ids[order], flat[pix])]
    count = np.bincount(slot, minlength=len(ids)).astype(float)
    cols = np.bincount(slot, weights=(pix % w) + 0.5, minlength=len(ids))
    rows = np.bincount(slot, weights=(pix // w) + 0.5, minlength=len(ids))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.stack((cols / count, rows / count), axis=1)


def project_tracks(camera: Camera, positions: np.ndarray) -> np.ndarray:
    """(T,N,2) pixel tracks of world positions (T,N,3) m seen by ``camera`` (NaN out of view)."""
    pos = np.asarray(positions, dtype=float)
    if pos.ndim != 3 or pos.shape[2] != 3:
        raise ValueError(f"positions must be (T, N, 3), got {pos.shape}")
    pix, ok = camera.project(pos.reshape(-1, 3))
    pix[~ok] = np.nan
    return pix.reshape(pos.shape[0], pos.shape[1], 2)


def _colors(n: int, colors: np.ndarray | None) -> np.ndarray:
    if colors is None:
        return PALETTE[np.arange(n) % len(PALETTE)]
    c = np.asarray(colors, dtype=np.uint8)
    if c.shape != (n, 3):
        raise ValueError(f"colors must be ({n}, 3) RGB, got {c.shape}")
    return c


def _draw_trails(image: np.ndarray, tracks: np.ndarray, colors: np.ndarray,
                 thickness: int) -> None:
    """Polylines of pixel tracks (T,N,2), broken where a track is NaN, drawn in place."""
    shift = 4  # sub-pixel precision for anti-aliased lines
    for i in range(tracks.shape[1]):
        track = tracks[:, i, :]
        good = np.all(np.isfinite(track), axis=1)
        # split into runs of finite points
        edges = np.flatnonzero(np.diff(np.concatenate(([0], good.astype(int), [0]))))
        for start, end in zip(edges[::2], edges[1::2]):
            pts = np.round(track[start:end] * (1 << shift)).astype(np.int32)
            if len(pts) >= 2:
                cv2.polylines(image, [pts.reshape(-1, 1, 2)], False,
                              tuple(int(v) for v in colors[i]), thickness, cv2.LINE_AA, shift)


def compose_timelapse(exposures: Sequence[Frame], body_ids: Iterable[int],
                      trails: np.ndarray | None = None, colors: np.ndarray | None = None,
                      fade: float = 0.35, background: np.ndarray | None = None,
                      trail_thickness: int = 2, caption: bool = True) -> np.ndarray:
    """The time-lapse image (H,W,3) uint8 RGB of ``exposures`` (oldest first).

    ``trails`` (T,N,2) pixel tracks, one column per body of ``body_ids`` (default: the mask
    centroids of the exposures); ``colors`` (N,3) RGB per body; ``fade`` in [0, 1] the opacity of
    the oldest exposure; ``background`` (H,W,3) (default :func:`clean_background` of the
    exposures); ``caption`` writes the exposure times in the lower left corner.
    """
    if not 0.0 <= fade <= 1.0:
        raise ValueError(f"fade must be in [0, 1], got {fade}")
    h, w = _check_same_shape(exposures)
    ids = _ids(body_ids)
    cols = _colors(len(ids), colors)
    image = (clean_background(exposures, ids) if background is None
             else np.array(background, dtype=np.uint8, copy=True))
    if image.shape != (h, w, 3):
        raise ValueError(f"background must be ({h}, {w}, 3), got {image.shape}")
    if trails is None:
        trails = np.stack([mask_centroids(f, ids) for f in exposures])
    trails = np.asarray(trails, dtype=float)
    if trails.ndim != 3 or trails.shape[1:] != (len(ids), 2):
        raise ValueError(f"trails must be (T, {len(ids)}, 2), got {trails.shape}")
    clean = image.copy()
    _draw_trails(image, trails, cols, trail_thickness)
    k = len(exposures)
    for j, f in enumerate(exposures):
        alpha = 1.0 if k == 1 else fade + (1.0 - fade) * j / (k - 1)
        m = np.isin(f.segmentation, ids)
        if alpha >= 1.0:
            image[m] = f.rgb[m]
        else:  # faded into the room, and still hiding the trail behind it
            image[m] = (alpha * f.rgb[m] + (1.0 - alpha) * clean[m]).round().astype(np.uint8)
    if caption:
        times = ", ".join(f"{f.time:.1f}" for f in exposures)
        _put_text(image, f"t = {times} s", (8, h - 10))
    return image


def _put_text(image: np.ndarray, text: str, origin: tuple[int, int]) -> None:
    """White text on a dark box, lower-left corner of the text at ``origin`` (column, row)."""
    scale = max(0.4, image.shape[0] / 1200.0)
    thick = 1 if scale < 0.8 else 2
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    x, y = origin
    x0, y0 = max(x - 4, 0), max(y - th - 4, 0)
    x1, y1 = min(x + tw + 4, image.shape[1]), min(y + base + 2, image.shape[0])
    image[y0:y1, x0:x1] = (image[y0:y1, x0:x1] * 0.35).astype(np.uint8)
    cv2.putText(image, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thick,
                cv2.LINE_AA)


class Timelapse:
    """Gathers a run's frames: every frame adds to the trails, exposures are kept whole."""

    def __init__(self, body_ids: Iterable[int], colors: np.ndarray | None = None) -> None:
        self.body_ids = _ids(body_ids)
        self.colors = _colors(len(self.body_ids), colors)
        self.exposures: list[Frame] = []
        self._centroids: list[np.ndarray] = []
        self.times: list[float] = []

    def add(self, frame: Frame, exposure: bool = False) -> None:
        """Add ``frame`` to the trails, and keep it as an exposure when ``exposure``."""
        if self.exposures and frame.shape != self.exposures[0].shape:
            raise ValueError(f"frame of size {frame.shape}, expected {self.exposures[0].shape}")
        self._centroids.append(mask_centroids(frame, self.body_ids))
        self.times.append(frame.time)
        if exposure:
            self.exposures.append(frame)

    @property
    def tracks(self) -> np.ndarray:
        """(T,N,2) mask centroids of every frame added, pixels (NaN where unseen)."""
        if not self._centroids:
            return np.zeros((0, len(self.body_ids), 2))
        return np.stack(self._centroids)

    def compose(self, fade: float = 0.35, trails: np.ndarray | None = None,
                **kwargs) -> np.ndarray:
        """The time-lapse image of the exposures with the trails of every frame (or ``trails``)."""
        if not self.exposures:
            raise ValueError("no exposure added to the time-lapse")
        return compose_timelapse(self.exposures, self.body_ids,
                                 trails=self.tracks if trails is None else trails,
                                 colors=self.colors, fade=fade, **kwargs)


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB (H,W,3) uint8 image as PNG with OpenCV; raises OSError on failure."""
    path = Path(path)
    img = np.asarray(rgb)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {img.shape} {img.dtype}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write PNG {path}")
    return path


class VideoWriter:
    """Streams RGB frames into an H.264 MP4 a browser plays (see the module docstring).

    The size is fixed by the first frame; odd dimensions are padded by one edge pixel. With
    ``annotate`` a :class:`Frame`'s simulated time is written in the corner. Frames go to ffmpeg
    as YUV 4:2:0 (converted here, half the bytes of RGB) from a thread of their own, so the
    encoder runs while the caller goes on; at most ``queue`` frames wait for it. A caller that
    keeps its frame in I420 already (updating only what changed) gives it to
    :meth:`append_i420`. ``threads``: x264's threads (None: its default, 1.5 per core; 1 costs
    about 15 % less CPU for small frames, where the frame threads' hand-overs dominate).
    :attr:`feed_cpu_s`: CPU seconds of the thread converting and sending frames to ffmpeg.
    """

    def __init__(self, path: str | Path, fps: float = 10.0, crf: int = 23,
                 annotate: bool = True, queue: int = 8, preset: str = "veryfast",
                 qp: int | None = None, threads: int | None = None) -> None:
        if not fps > 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        if not 0 <= crf <= 51:
            raise ValueError(f"crf must be in 0..51, got {crf}")
        if qp is not None and not 0 <= qp <= 51:
            raise ValueError(f"qp must be in 0..51, got {qp}")
        self.qp = qp  # a constant quantizer instead of crf: x264 skips its rate-control analysis
        self.path = Path(path)
        self.fps = float(fps)
        self.crf = int(crf)
        self.annotate = annotate
        self.preset = preset  # x264's speed/size trade-off: "ultrafast" ... "veryslow"
        self.threads = threads
        self.frames_written = 0
        self.feed_cpu_s = 0.0
        self._size: tuple[int, int] | None = None  # (height, width) of the input frames
        self._queue: _queue.Queue = _queue.Queue(maxsize=max(1, queue))
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def _open(self, h: int, w: int) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._size = (h, w)
        gen = imageio_ffmpeg.write_frames(
            str(self.path), (w + w % 2, h + h % 2), pix_fmt_in="yuv420p", pix_fmt_out="yuv420p",
            fps=self.fps, codec="libx264", quality=None, macro_block_size=1,
            ffmpeg_log_level="error",
            output_params=(["-qp", str(self.qp)] if self.qp is not None else ["-crf", str(self.crf)])
            + ["-preset", self.preset, "-movflags", "+faststart"]
            + (["-threads", str(self.threads)] if self.threads else []),
        )
        gen.send(None)
        self._thread = threading.Thread(target=self._encode, args=(gen,), daemon=True,
                                        name=f"video {self.path.name}")
        self._thread.start()

    def _encode(self, gen) -> None:
        start = _time.thread_time()
        try:
            while (frame := self._queue.get()) is not None:
                if self._error is None:  # converted here: OpenCV and the pipe release the GIL
                    gen.send(frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_RGB2YUV_I420))
                self.feed_cpu_s = _time.thread_time() - start
            gen.close()
        except BaseException as exc:  # handed to the caller at the next append or close
            self._error = exc
            while self._queue.get() is not None:  # drain, so that the caller never blocks
                pass

    def _raise(self) -> None:
        if self._error is not None:
            raise OSError(f"video {self.path}: encoder failed: {self._error}") from self._error

    def append(self, frame: Frame | np.ndarray, time: float | None = None) -> None:
        """Add one frame (a :class:`Frame` or an (H,W,3) uint8 RGB array)."""
        self._raise()
        if isinstance(frame, Frame):
            rgb, time = frame.rgb, frame.time if time is None else time
        else:
            rgb = np.asarray(frame)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"expected an (H, W, 3) uint8 RGB frame, got {rgb.shape} {rgb.dtype}")
        h, w = rgb.shape[:2]
        if self._thread is None:
            self._open(h, w)
        elif (h, w) != self._size:
            raise ValueError(f"frame of size {(h, w)}, the video is {self._size}")
        if h % 2 or w % 2:
            rgb = np.pad(rgb, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
        if self.annotate and time is not None:
            rgb = rgb.copy()
            _put_text(rgb, f"t = {time:6.2f} s", (8, 24))
        self._queue.put(np.array(rgb, order="C", copy=True))  # the caller may reuse its array
        self.frames_written += 1

    def append_i420(self, yuv: np.ndarray) -> None:
        """Add one frame already in I420: (3H/2, W) uint8 (Y, then U and V of H/2 x W/2 each, as
        ``cv2.COLOR_RGB2YUV_I420`` gives), H and W even; copied, the caller may reuse it."""
        self._raise()
        yuv = np.asarray(yuv)
        if yuv.dtype != np.uint8 or yuv.ndim != 2 or yuv.shape[0] % 3 or yuv.shape[1] % 2:
            raise ValueError(f"expected a (3H/2, W) uint8 I420 frame, H and W even, got "
                             f"{yuv.shape} {yuv.dtype}")
        h, w = yuv.shape[0] * 2 // 3, yuv.shape[1]
        if self._thread is None:
            self._open(h, w)
        elif (h, w) != self._size:
            raise ValueError(f"frame of size {(h, w)}, the video is {self._size}")
        self._queue.put(yuv.copy())
        self.frames_written += 1

    def close(self) -> Path:
        """Finish the file (safe to call twice); raises ValueError if no frame was written."""
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None
            self._raise()
        elif self.frames_written == 0:
            raise ValueError(f"no frames written to {self.path}")
        return self.path

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._thread is not None or exc_type is None:
            self.close()


def write_video(path: str | Path, frames: Iterable[Frame | np.ndarray], fps: float = 10.0,
                **kwargs) -> Path:
    """Write ``frames`` to an H.264 MP4 at ``fps``; returns the path."""
    with VideoWriter(path, fps=fps, **kwargs) as video:
        for f in frames:
            video.append(f)
    return video.path
