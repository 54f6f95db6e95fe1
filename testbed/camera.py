"""Off-screen frames from fixed room cameras, with segmentation masks and the simulated time.

A :class:`Camera` looks at any PyBullet physics client (the world passes its client id) from a
fixed pose, like the lab's own room camera, and renders headless:

- ``renderer = "tiny"`` (default): PyBullet's CPU TinyRenderer (``ER_TINY_RENDERER``), always
  available, deterministic. About 55-100 ms for 640x480 on this machine.
- ``renderer = "egl"``: the EGL plugin (``eglRenderer``, Mesa's software GL here), faster above
  720p. It only sees bodies created *after* the plugin was loaded, so call :func:`load_egl` on the
  client right after connecting, before building the world. It also crashes the process (a
  segfault, not an exception) on a ``GEOM_PLANE`` shape: use a thin box for the floor. The camera
  therefore falls back to TinyRenderer, with one warning, when EGL was not loaded on the client
  first or when a plane shape is present. :attr:`Camera.renderer_used` says which one rendered.

``shadow`` is passed explicitly on every call (PyBullet keeps the last value otherwise).
The segmentation mask holds each pixel's body unique id (``-1`` for background).

A camera given no position and target is aimed at the room by :meth:`CameraConfig.fitted`
(the whole room in view, as close as fits).

API::

    cam = Camera(client_id, CameraConfig(position=(-4, -4, 3), target=(0, 0, 1)), name="room")
    cam = Camera(client_id, CameraConfig().fitted(room_lo, room_hi))
    frame = cam.capture(t)          # Frame: time s, rgb (H,W,3) uint8, segmentation (H,W) int32
    cam.capture(t, window=(x0, y0, x1, y1), scale=1.0)  # those pixels of it only, or fewer
    frame = cam.capture_if_due(t)   # a Frame at config.rate_hz of simulated time, else None
    cam.take_due(t)                 # True when a frame is due (the schedule moves on), no render
    frame.mask(body_ids)            # (H,W) bool: pixels of those bodies
    frame.depth_m()                 # (H,W) float distance along the view axis, m
    cam.project(points (N,3)) -> (pixels (N,2) float [column, row], in_view (N,) bool)
"""

from __future__ import annotations

import dataclasses
import importlib.util
import logging
import math
from dataclasses import dataclass, field
from typing import Iterable, Literal, Sequence

import numpy as np
import pybullet as p

from drones.config import spec

__all__ = ["CameraConfig", "Camera", "Frame", "load_egl", "egl_loaded"]

log = logging.getLogger(__name__)

_EGL_PLUGINS: dict[int, int] = {}  # physics client id -> EGL plugin id


def load_egl(client_id: int) -> bool:
    """Load the EGL renderer plugin on ``client_id``; True if it loaded.

    Call it right after ``p.connect``: bodies created before it are invisible to EGL. Loading it
    twice on one client is a no-op.
    """
    if client_id in _EGL_PLUGINS:
        return True
    spec_ = importlib.util.find_spec("eglRenderer")
    if spec_ is None or spec_.origin is None:
        log.warning("EGL renderer plugin not installed; TinyRenderer only")
        return False
    try:
        plugin = p.loadPlugin(spec_.origin, "_eglRendererPlugin", physicsClientId=client_id)
    except p.error as exc:  # pragma: no cover - depends on the machine's GL
        log.warning("EGL renderer plugin failed to load: %s", exc)
        return False
    if plugin < 0:
        log.warning("EGL renderer plugin failed to load on client %d", client_id)
        return False
    _EGL_PLUGINS[client_id] = plugin
    return True


def egl_loaded(client_id: int) -> bool:
    """True when :func:`load_egl` loaded the plugin on ``client_id`` (and it is connected)."""
    if client_id in _EGL_PLUGINS and not p.isConnected(physicsClientId=client_id):
        del _EGL_PLUGINS[client_id]  # a client id can be reused after a disconnect
    return client_id in _EGL_PLUGINS


Vec3 = tuple[float, float, float]
_UNFITTED = ((-4.5, -4.5, 3.5), (0.0, 0.0, 1.0))  # pose of a camera neither given nor fitted


@dataclass(frozen=True)
class CameraConfig:
    """A fixed room camera: pose, optics, resolution, renderer and frame rate."""

    position: Vec3 | None = field(default=None, metadata=spec(
        unit="m", doc="camera centre, world frame (none: fitted to the room, see fitted())"))
    target: Vec3 | None = field(default=None, metadata=spec(
        unit="m", doc="point looked at, world frame (none: fitted to the room)"))
    up: Vec3 = field(default=(0.0, 0.0, 1.0), metadata=spec(doc="world direction shown up"))
    fov_deg: float = field(default=60.0, metadata=spec(gt=1.0, lt=179.0, unit="deg",
                           doc="vertical field of view"))
    width: int = field(default=1280, metadata=spec(ge=16, le=4096, unit="px"))
    height: int = field(default=720, metadata=spec(ge=16, le=4096, unit="px"))
    near_m: float = field(default=0.05, metadata=spec(gt=0.0, unit="m"))
    far_m: float = field(default=50.0, metadata=spec(gt=0.0, unit="m"))
    shadow: bool = field(default=False, metadata=spec(doc="cast shadows (about 3x slower)"))
    light_direction: Vec3 = field(default=(0.4, 0.6, 1.0), metadata=spec(
        doc="direction towards the light, world frame"))
    renderer: Literal["tiny", "egl"] = "tiny"
    # 5 Hz: a run's video plays at flight speed at 5 frames a second (x264 costs ~2 ms a 1280 x 720
    # frame even when it repeats the last, so the frame rate sets the pictures' share of a run)
    rate_hz: float = field(default=5.0, metadata=spec(ge=0.0, le=1000.0, unit="Hz",
                           doc="frames per simulated second for capture_if_due (0: never)"))

    def __post_init__(self) -> None:
        if (self.position is None) != (self.target is None):
            raise ValueError("give both camera position and target, or neither (fitted to the room)")
        forward = np.subtract(self.eye, self.look_at)
        if np.linalg.norm(forward) < 1e-6:
            raise ValueError("camera target must differ from its position")
        if np.linalg.norm(self.up) < 1e-9:
            raise ValueError("camera up must be a non-zero vector")
        cross = np.cross(forward / np.linalg.norm(forward), np.asarray(self.up) /
                         np.linalg.norm(self.up))
        if np.linalg.norm(cross) < 1e-6:
            raise ValueError("camera up must not be parallel to the viewing direction")
        if not self.far_m > self.near_m:
            raise ValueError(f"far_m ({self.far_m}) must exceed near_m ({self.near_m})")

    @property
    def eye(self) -> np.ndarray:
        """The camera centre, m (the unfitted default when ``position`` is none)."""
        return np.asarray(self.position if self.position is not None else _UNFITTED[0], float)

    @property
    def look_at(self) -> np.ndarray:
        """The point looked at, m (the unfitted default when ``target`` is none)."""
        return np.asarray(self.target if self.target is not None else _UNFITTED[1], float)

    def fitted(self, lo: Sequence[float], hi: Sequence[float], margin: float = 0.04,
               azimuth_deg: float = -70.0, elevation_deg: float = 42.0) -> "CameraConfig":
        """This camera aimed at the room box ``lo``..``hi`` (m, world frame) when its position
        and target are none: from the side at ``azimuth_deg`` (from +x, counter-clockwise, so
        -90 looks along +y) and ``elevation_deg`` above the horizon, as close as the whole floor
        and its walls fit in the image with ``margin`` of its size to spare.
        A camera given a position and target is returned unchanged."""
        if self.position is not None:
            return self
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])
        target = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2] + 0.3 * (hi[2] - lo[2])])
        az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
        back = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        tan_v = math.tan(math.radians(self.fov_deg) / 2) * (1 - 2 * margin)
        tan_h = tan_v * self.width / self.height
        near, far = 0.1, 1e4
        for _ in range(60):  # bisection on the distance: the nearest one that shows every corner
            d = 0.5 * (near + far)
            eye = target + d * back
            view = _look_at(eye, target, np.asarray(self.up, float))
            cam = corners @ view[:3, :3].T + view[:3, 3]
            depth = -cam[:, 2]
            fits = bool(np.all(depth > 0) and np.all(np.abs(cam[:, 0]) <= tan_h * depth)
                        and np.all(np.abs(cam[:, 1]) <= tan_v * depth))
            near, far = (near, d) if fits else (d, far)
        eye = target + far * back
        return dataclasses.replace(self, position=tuple(float(v) for v in eye),
                                   target=tuple(float(v) for v in target))


@dataclass(frozen=True)
class Frame:
    """One rendered frame: simulated ``time`` s, ``rgb`` (H,W,3) uint8, ``segmentation`` (H,W)
    int32 body unique ids (-1 background), the raw OpenGL depth buffer (H,W) float32 in [0, 1],
    and the camera's name, near and far planes."""

    time: float
    rgb: np.ndarray
    segmentation: np.ndarray
    depth_buffer: np.ndarray
    camera: str
    near_m: float
    far_m: float

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) in pixels."""
        return self.rgb.shape[:2]

    def mask(self, body_ids: int | Iterable[int]) -> np.ndarray:
        """(H,W) bool: the pixels showing any of ``body_ids``."""
        if isinstance(body_ids, (int, np.integer)):
            return self.segmentation == body_ids
        return np.isin(self.segmentation, np.asarray(list(body_ids), dtype=np.int64))

    def depth_m(self) -> np.ndarray:
        """(H,W) distance along the viewing axis, m (``far_m`` for background)."""
        n, f = self.near_m, self.far_m
        return (f * n / (f - (f - n) * self.depth_buffer.astype(float)))


def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    f = target - eye
    f = f / np.linalg.norm(f)
    s = np.cross(f, up)
    s = s / np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def _perspective(fov_deg: float, aspect: float, near: float, far: float) -> np.ndarray:
    f = 1.0 / math.tan(math.radians(fov_deg) / 2.0)
    m = np.zeros((4, 4))
    m[0, 0] = f / aspect
    m[1, 1] = f
    m[2, 2] = (far + near) / (near - far)
    m[2, 3] = 2.0 * far * near / (near - far)
    m[3, 2] = -1.0
    return m


class Camera:
    """A fixed off-screen camera on PyBullet client ``client_id`` (see the module docstring)."""

    def __init__(self, client_id: int, config: CameraConfig | None = None,
                 name: str = "room") -> None:
        if not p.isConnected(physicsClientId=client_id):
            raise ValueError(f"PyBullet client {client_id} is not connected")
        self.client_id = client_id
        self.config = config or CameraConfig()
        self.name = name
        c = self.config
        self.view = _look_at(c.eye, c.look_at, np.asarray(c.up, float))
        self.projection = _perspective(c.fov_deg, c.width / c.height, c.near_m, c.far_m)
        # PyBullet takes OpenGL matrices flattened column-major
        self._view_gl = self.view.T.ravel().tolist()
        self._proj_gl = self.projection.T.ravel().tolist()
        self._next_frame = 0  # index of the next frame of capture_if_due, at k / rate_hz
        self._checked_bodies = -1
        self._egl_ok = False
        self.renderer_used = "tiny"
        self.frames = 0

    def _renderer(self) -> int:
        if self.config.renderer != "egl":
            return p.ER_TINY_RENDERER
        n = p.getNumBodies(physicsClientId=self.client_id)
        if n != self._checked_bodies:
            self._checked_bodies = n
            ok = egl_loaded(self.client_id)
            if not ok:
                log.warning("camera %s: EGL not loaded on client %d before the world was built; "
                            "using TinyRenderer", self.name, self.client_id)
            elif self._has_plane():
                ok = False
                log.warning("camera %s: a GEOM_PLANE shape crashes the EGL renderer; "
                            "using TinyRenderer", self.name)
            self._egl_ok = ok
        return p.ER_BULLET_HARDWARE_OPENGL if self._egl_ok else p.ER_TINY_RENDERER

    def _has_plane(self) -> bool:
        cid = self.client_id
        for i in range(p.getNumBodies(physicsClientId=cid)):
            body = p.getBodyUniqueId(i, physicsClientId=cid)
            for shape in p.getVisualShapeData(body, physicsClientId=cid):
                if shape[2] == p.GEOM_PLANE:
                    return True
            for link in range(-1, p.getNumJoints(body, physicsClientId=cid)):
                for shape in p.getCollisionShapeData(body, link, physicsClientId=cid):
                    if shape[2] == p.GEOM_PLANE:
                        return True
        return False

    def capture(self, t: float, window: tuple[int, int, int, int] | None = None,
                scale: float = 1.0) -> Frame:
        """Render a frame now, stamped with simulated time ``t`` s: the whole image, or only its
        pixels ``window`` = (x0, y0, x1, y1) (columns x0..x1-1, rows y0..y1-1: the pixels the whole
        image has there), at ``scale`` times the resolution (0.5: half the width and height, a
        quarter of TinyRenderer's cost, which is per pixel)."""
        c = self.config
        x0, y0, x1, y1 = window if window is not None else (0, 0, c.width, c.height)
        if not (0 <= x0 < x1 <= c.width and 0 <= y0 < y1 <= c.height):
            raise ValueError(f"window {window} is not inside the {c.width} x {c.height} image")
        if not 0 < scale <= 1:
            raise ValueError(f"scale must be in (0, 1], got {scale}")
        w, h = max(1, round((x1 - x0) * scale)), max(1, round((y1 - y0) * scale))
        proj = self._proj_gl
        if window is not None:  # an off-axis frustum through the window's part of the image
            lo, hi = 2 * x0 / c.width - 1, 2 * x1 / c.width - 1
            top, bottom = 1 - 2 * y0 / c.height, 1 - 2 * y1 / c.height
            crop = np.array([[2 / (hi - lo), 0, 0, -(hi + lo) / (hi - lo)],
                             [0, 2 / (top - bottom), 0, -(top + bottom) / (top - bottom)],
                             [0, 0, 1, 0], [0, 0, 0, 1]])
            proj = (crop @ self.projection).T.ravel().tolist()
        renderer = self._renderer()
        self.renderer_used = "egl" if renderer == p.ER_BULLET_HARDWARE_OPENGL else "tiny"
        _, _, rgba, depth, seg = p.getCameraImage(
            w, h, viewMatrix=self._view_gl, projectionMatrix=proj,
            shadow=int(c.shadow), lightDirection=list(c.light_direction), renderer=renderer,
            physicsClientId=self.client_id,
        )
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)
        self.frames += 1
        return Frame(
            time=float(t),
            rgb=np.ascontiguousarray(rgba[:, :, :3]),
            segmentation=np.asarray(seg, dtype=np.int32).reshape(h, w),
            depth_buffer=np.asarray(depth, dtype=np.float32).reshape(h, w),
            camera=self.name, near_m=c.near_m, far_m=c.far_m,
        )

    def due(self, t: float) -> bool:
        """True when :meth:`capture_if_due` at ``t`` would render."""
        rate = self.config.rate_hz
        return rate > 0.0 and t + 1e-9 >= self._next_frame / rate

    def take_due(self, t: float) -> bool:
        """True, and the schedule moved on, when a frame is due at ``t`` (for frames drawn
        without rendering, see :mod:`testbed.pictures`)."""
        if not self.due(t):
            return False
        self._next_frame = int(math.floor((t + 1e-9) * self.config.rate_hz)) + 1
        return True

    def capture_if_due(self, t: float) -> Frame | None:
        """A frame when one is due at ``config.rate_hz`` of simulated time, else None."""
        return self.capture(t) if self.take_due(t) else None

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates of world points (N,3) m: ``(N,2)`` [column, row] (row 0 at the
        top, pixel ``(c, r)`` covers ``[c, c+1) x [r, r+1)``) and ``(N,)`` True where the point
        is in front of the camera and inside the image."""
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        homo = np.concatenate((pts, np.ones((len(pts), 1))), axis=1)
        clip = homo @ (self.projection @ self.view).T
        w = clip[:, 3]
        safe = np.where(np.abs(w) > 1e-12, w, 1e-12)
        ndc = clip[:, :3] / safe[:, None]
        col = (ndc[:, 0] + 1.0) * 0.5 * self.config.width
        row = (1.0 - ndc[:, 1]) * 0.5 * self.config.height
        in_view = ((w > 0) & (ndc[:, 2] >= -1) & (ndc[:, 2] <= 1) & (col >= 0)
                   & (col < self.config.width) & (row >= 0) & (row < self.config.height))
        return np.stack((col, row), axis=1), in_view
