"""The room and the vehicles drawn over a room camera's image with OpenCV, in perspective.

Every marker is a world point (m, world frame, z up) projected with the camera's own view and
projection matrices (:meth:`testbed.camera.Camera.project`), so it lands where PyBullet would
draw it. Rendering the room with PyBullet's TinyRenderer costs 0.15-0.5 s a frame at 1280 x 720;
drawing costs a few milliseconds, so the video shows every frame at flight speed.

- :meth:`Overlay.background`: the static room over one rendered image of it: a metre grid on the
  floor with its numbers, the bins outlined and shaded by the desired share ``pi`` (labelled with
  their index and share), the room's edges, each bar's clearance circle, the x/y/z axes;
- :meth:`Overlay.draw_vehicles`: each vehicle from its true pose: floor shadow, a line down to
  the floor (for altitude), four arms and propeller discs in its colour, its name; the farthest
  drawn first;
- :meth:`Overlay.draw_targets`, :meth:`Overlay.draw_trails`, :func:`caption`.

Images are (H, W, 3) uint8 RGB, drawn in place. What moves (trails, vehicles, captions) returns the
pixel rectangles it touched (:data:`Rect`: column and row ranges, end excluded, clipped to the
image), so a video can restore and re-encode only those (:mod:`testbed.pictures`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from testbed.camera import Camera

__all__ = ["SceneMarkers", "Overlay", "caption", "VEHICLE_COLOURS", "Rect"]

Rect = tuple[int, int, int, int]  # x0, y0, x1, y1 pixels: columns x0..x1-1, rows y0..y1-1

# Vehicle colours (RGB): distinct, none red, brown, grey or teal (the room's markings use those).
VEHICLE_COLOURS = np.array([
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189), (227, 119, 194),
    (23, 190, 207), (188, 189, 34), (255, 187, 120), (0, 0, 128), (174, 199, 232),
], dtype=np.uint8)
_BIN = np.array([0, 120, 120], float)  # teal: bin outlines and shading
_GRID = (150, 150, 150)
_EDGE = (60, 60, 60)
_WALL = (120, 120, 120)
_CLEARANCE = (180, 90, 30)
_SHIFT = 2  # sub-pixel bits for OpenCV drawing
_ONE = 1 << _SHIFT


@dataclass(frozen=True)
class SceneMarkers:
    """What the pictures mark in the room: its box ``room_lo``..``room_hi`` (m), the bins as
    floor rectangles ``bins`` (B, 4: x0, y0, x1, y1, m) with the desired share ``pi`` (B,), the
    bars ``bars`` (M, 3: x, y, clearance radius, m)."""

    room_lo: tuple[float, float, float]
    room_hi: tuple[float, float, float]
    bins: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    pi: np.ndarray = field(default_factory=lambda: np.zeros(0))
    bars: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))


def _pt(px: np.ndarray) -> np.ndarray:
    return np.round(px * _ONE).astype(np.int32)


def _boxes(px: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row of pixels (K, P, 2), the lowest and highest (K, 2) of those where ``ok`` (K, P)
    (infinite where none is)."""
    return (np.where(ok[..., None], px, np.inf).min(axis=1),
            np.where(ok[..., None], px, -np.inf).max(axis=1))


def _rects(lo: np.ndarray, hi: np.ndarray, margin: float, shape: tuple[int, ...]) -> list[Rect]:
    """The pixel rectangles within ``margin`` of boxes ``lo``..``hi`` (K, 2), clipped to an image
    of ``shape``; empty boxes (infinite) or wholly outside left out."""
    good = np.all(np.isfinite(lo) & np.isfinite(hi), axis=1)
    a = np.floor(np.where(good[:, None], lo, 0) - margin)
    b = np.ceil(np.where(good[:, None], hi, 0) + margin) + 1
    x0, y0 = np.maximum(a, 0).astype(int).T
    x1, y1 = np.minimum(b[:, 0], shape[1]).astype(int), np.minimum(b[:, 1], shape[0]).astype(int)
    return [(int(x0[k]), int(y0[k]), int(x1[k]), int(y1[k])) for k in range(len(lo))
            if good[k] and x1[k] > x0[k] and y1[k] > y0[k]]


def caption(image: np.ndarray, lines: Sequence[str], corner: str = "top-left") -> Rect:
    """White text on a dark box in a corner of ``image``, one entry of ``lines`` per line; the
    box's rectangle."""
    h, w = image.shape[:2]
    scale = max(0.45, h / 1100.0)
    thick = 1 if scale < 0.8 else 2
    sizes = [cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, scale, thick) for t in lines]
    line_h = max(s[0][1] + s[1] for s in sizes) + 8 if sizes else 0
    box_w = max((s[0][0] for s in sizes), default=0) + 16
    box_h = line_h * len(lines) + 8
    x0 = 8 if corner.endswith("left") else w - box_w - 8
    y0 = 8 if corner.startswith("top") else h - box_h - 8
    x0, y0 = max(0, x0), max(0, y0)
    roi = image[y0:y0 + box_h, x0:x0 + box_w]
    roi[:] = cv2.convertScaleAbs(roi, alpha=0.35)
    for k, text in enumerate(lines):
        y = y0 + 4 + line_h * (k + 1) - 6
        cv2.putText(image, text, (x0 + 8, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255),
                    thick, cv2.LINE_AA)
    return x0, y0, min(w, x0 + box_w), min(h, y0 + box_h)


class Overlay:
    """Draws :class:`SceneMarkers` and the vehicles over ``camera``'s images (module docstring).

    ``arm_length_m``, ``prop_radius_m``: the vehicle's geometry (x configuration);
    ``colours`` (N, 3) RGB, default :data:`VEHICLE_COLOURS` in turn."""

    def __init__(self, camera: Camera, scene: SceneMarkers, names: Sequence[str],
                 arm_length_m: float = 0.125, prop_radius_m: float = 0.0635,
                 colours: np.ndarray | None = None) -> None:
        self.camera = camera
        self.scene = scene
        self.names = tuple(names)
        n = len(self.names)
        self.colours = (np.asarray(colours, np.uint8) if colours is not None
                        else VEHICLE_COLOURS[np.arange(n) % len(VEHICLE_COLOURS)])
        self.arm = float(arm_length_m)
        self.prop = float(prop_radius_m)
        h = camera.config.height
        self.thick = max(1, round(h / 480))
        self.font = max(0.4, h / 1600.0)
        self._shape: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._colours: list[tuple[int, int, int]] | None = None
        self._labels: dict[str, tuple[int, int, int]] = {}  # name -> text width, height, baseline

    # ----------------------------------------------------------------- projection helpers
    def _project(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (..., 2) [column, row] of world points (..., 3) m, and (...) True where a point
        is in front of the camera's near plane (the same matrices as Camera.project)."""
        pts = np.asarray(pts, float)
        flat = pts.reshape(-1, 3)
        cam = flat @ self.camera.view[:3, :3].T + self.camera.view[:3, 3]
        front = cam[:, 2] < -self.camera.config.near_m
        proj = self.camera.projection
        w = -cam[:, 2]
        w = np.where(np.abs(w) > 1e-12, w, 1e-12)
        c = self.camera.config
        col = ((cam[:, 0] * proj[0, 0] + cam[:, 2] * proj[0, 2]) / w + 1.0) * 0.5 * c.width
        row = (1.0 - (cam[:, 1] * proj[1, 1] + cam[:, 2] * proj[1, 2]) / w) * 0.5 * c.height
        return (np.stack([col, row], axis=1).reshape(pts.shape[:-1] + (2,)),
                front.reshape(pts.shape[:-1]))

    def _segments(self, img: np.ndarray, a: np.ndarray, b: np.ndarray, colour, thick: int) -> None:
        """World segments ``a[i]``-``b[i]`` (K, 3), those in front of the camera."""
        pa, fa = self._project(a)
        pb, fb = self._project(b)
        for p0, p1 in zip(_pt(pa[fa & fb]), _pt(pb[fa & fb])):
            cv2.line(img, tuple(p0), tuple(p1), colour, thick, cv2.LINE_AA, _SHIFT)

    def _floor_polygon(self, xy: np.ndarray, z: float = 0.0) -> tuple[np.ndarray, bool]:
        pts = np.column_stack([xy, np.full(len(xy), z)])
        px, front = self._project(pts)
        return _pt(px), bool(front.all())

    def _circle(self, centre: np.ndarray, radius: float, k: int = 28) -> np.ndarray:
        a = np.linspace(0, 2 * np.pi, k, endpoint=False)
        return np.asarray(centre[:2]) + radius * np.column_stack([np.cos(a), np.sin(a)])

    # ----------------------------------------------------------------- the static room
    def background(self, base: np.ndarray, pi: np.ndarray | None = None) -> np.ndarray:
        """A copy of ``base`` (the rendered room, no vehicles) with the room's markers; ``pi``
        overrides the scene's desired shares (after a formation change)."""
        img = np.array(base, dtype=np.uint8, copy=True)
        s = self.scene
        lo, hi = np.asarray(s.room_lo, float), np.asarray(s.room_hi, float)
        self._draw_bins(img, s.bins, s.pi if pi is None else np.asarray(pi, float))
        self._draw_grid(img, lo, hi)
        for x, y, r in np.asarray(s.bars, float).reshape(-1, 3):
            poly, ok = self._floor_polygon(self._circle(np.array([x, y]), r, 40), 0.002)
            if ok:
                cv2.polylines(img, [poly], True, _CLEARANCE, self.thick, cv2.LINE_AA, _SHIFT)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])
        edges = [(i, j) for i in range(8) for j in range(i + 1, 8)
                 if np.sum(corners[i] != corners[j]) == 1]
        floor = [(i, j) for i, j in edges if corners[i][2] == corners[j][2] == lo[2]]
        upper = [e for e in edges if e not in floor]  # walls and ceiling: lighter, thinner
        for group, colour, thick in ((upper, _WALL, 1), (floor, _EDGE, self.thick + 1)):
            self._segments(img, corners[[i for i, _ in group]], corners[[j for _, j in group]],
                           colour, thick)
        self._draw_axes(img, lo)
        return img

    def _draw_bins(self, img: np.ndarray, bins: np.ndarray, pi: np.ndarray) -> None:
        bins = np.asarray(bins, float).reshape(-1, 4)
        if not len(bins):
            return
        top = float(pi.max()) if len(pi) and pi.max() > 0 else 1.0
        shade = np.zeros(img.shape[:2], np.uint8)
        levels = np.zeros(len(bins))
        polys = []
        for k, (x0, y0, x1, y1) in enumerate(bins):
            poly, ok = self._floor_polygon(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]),
                                           0.001)
            polys.append(poly if ok else None)
            share = float(pi[k]) if k < len(pi) else 0.0
            if ok and share > 0:
                levels[k] = 0.15 + 0.45 * share / top
                cv2.fillPoly(shade, [poly], k + 1, cv2.LINE_AA, _SHIFT)
        if levels.any():  # one blend for every bin: alpha per pixel from the bin it shows
            x, y, w, h = cv2.boundingRect(shade)  # only where a bin is: the floor's part of the image
            roi = img[y:y + h, x:x + w]
            alpha = np.concatenate([[0.0], levels])[shade[y:y + h, x:x + w]][..., None]
            roi[:] = (roi * (1 - alpha) + _BIN * alpha).round().astype(np.uint8)
        for k, poly in enumerate(polys):
            if poly is None:
                continue
            cv2.polylines(img, [poly], True, tuple(int(c) for c in _BIN), self.thick + 1,
                          cv2.LINE_AA, _SHIFT)
            x0, y0, x1, y1 = bins[k]
            share = float(pi[k]) if k < len(pi) else 0.0
            if len(bins) <= 64:
                px, front = self._project(np.array([[(x0 + x1) / 2, (y0 + y1) / 2, 0.0]]))
                c = px[0]
                if front[0]:
                    text = f"bin {k}: {100 * share:.0f} %"
                    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, self.font, 1)
                    cv2.putText(img, text, (int(c[0] - tw / 2), int(c[1] + th / 2)),
                                cv2.FONT_HERSHEY_SIMPLEX, self.font, (20, 20, 20), 1, cv2.LINE_AA)

    def _draw_grid(self, img: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        xs = np.arange(np.ceil(lo[0]), np.floor(hi[0]) + 1e-9)
        ys = np.arange(np.ceil(lo[1]), np.floor(hi[1]) + 1e-9)
        z = lo[2] + 0.0005
        a = np.concatenate([np.column_stack([xs, np.full_like(xs, lo[1]), np.full_like(xs, z)]),
                            np.column_stack([np.full_like(ys, lo[0]), ys, np.full_like(ys, z)])])
        b = np.concatenate([np.column_stack([xs, np.full_like(xs, hi[1]), np.full_like(xs, z)]),
                            np.column_stack([np.full_like(ys, hi[0]), ys, np.full_like(ys, z)])])
        self._segments(img, a, b, _GRID, 1)
        labels = ([(f"x {x:g} m" if x == xs[-1] else f"{x:g}", (x, lo[1] - 0.15, z)) for x in xs]
                  + [(f"y {y:g} m" if y == ys[-1] else f"{y:g}", (lo[0] - 0.25, y, z)) for y in ys])
        for text, where in labels:
            px, front = self._project(np.array([where]))
            c = px[0]
            if front[0]:
                cv2.putText(img, text, (int(c[0]) - 8, int(c[1]) + 4), cv2.FONT_HERSHEY_SIMPLEX,
                            self.font, (70, 70, 70), 1, cv2.LINE_AA)

    def _draw_axes(self, img: np.ndarray, lo: np.ndarray) -> None:
        o = lo + np.array([0.0, 0.0, 0.002])
        for axis, colour in ((0, (200, 30, 30)), (1, (30, 160, 30)), (2, (30, 60, 220))):
            tip = o.copy()
            tip[axis] += 0.5
            self._segments(img, o[None], tip[None], colour, self.thick + 1)

    # ----------------------------------------------------------------- what moves
    def draw_targets(self, img: np.ndarray, targets: np.ndarray) -> None:
        """Each vehicle's target (N, 3) m: a ring on the floor below it in the vehicle's colour,
        a line up to the target's height and a cross there (NaN rows: no target)."""
        for i, tgt in enumerate(np.asarray(targets, float).reshape(-1, 3)):
            if not np.all(np.isfinite(tgt)):
                continue
            col = tuple(int(c) for c in self.colours[i % len(self.colours)])
            ring, ok = self._floor_polygon(self._circle(tgt, 0.25), 0.003)
            if ok:
                cv2.polylines(img, [ring], True, col, self.thick + 1, cv2.LINE_AA, _SHIFT)
            ground = np.array([tgt[0], tgt[1], 0.003])
            self._segments(img, ground[None], tgt[None], col, 1)
            d = 0.08
            self._segments(img, tgt + np.array([[-d, 0, 0], [0, -d, 0]]),
                           tgt + np.array([[d, 0, 0], [0, d, 0]]), col, self.thick + 1)

    def pixels(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (..., 3) m as the fixed-point pixels (..., 2) int32 the drawing takes, and
        (...) True where in front of the camera (for :meth:`draw_tracks`)."""
        px, front = self._project(points)
        return _pt(px), front

    def draw_trails(self, img: np.ndarray, trails: np.ndarray,
                    thick: int | None = None) -> list[Rect]:
        """The vehicles' paths ``trails`` (K, N, 3) m (K instants of N vehicles), each as a line
        in its vehicle's colour; the rectangles drawn in."""
        return self.draw_tracks(img, *self.pixels(np.asarray(trails, float)), thick=thick)

    def draw_tracks(self, img: np.ndarray, px: np.ndarray, front: np.ndarray,
                    thick: int | None = None) -> list[Rect]:
        """:meth:`draw_trails` from :meth:`pixels` already projected: ``px`` (K, N, 2), ``front``
        (K, N) (a trail's old points projected once, when sampled)."""
        thick = thick or self.thick
        tracks = np.ascontiguousarray(np.swapaxes(px, 0, 1))  # (N, K, 2): one line per vehicle
        seen = np.swapaxes(front, 0, 1)
        lines = seen.sum(axis=1) >= 2
        for i in np.flatnonzero(lines):
            pts = tracks[i] if seen[i].all() else tracks[i][seen[i]]
            cv2.polylines(img, [pts], False, self._colour(i), thick, cv2.LINE_AA, _SHIFT)
        lo, hi = _boxes(tracks[lines] / _ONE, seen[lines])
        return _rects(lo, hi, thick + 2, img.shape)

    def _colour(self, i: int) -> tuple[int, int, int]:
        """Vehicle ``i``'s colour as OpenCV takes it."""
        if self._colours is None:
            self._colours = [tuple(int(c) for c in col) for col in self.colours]
        return self._colours[i % len(self._colours)]

    def _body_shape(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A vehicle in its body frame (m): the rotor hubs (4, 3), a propeller disc about its hub
        (16, 3), and its floor shadow's rim about the centre (20, 2); computed once."""
        if self._shape is None:
            a = np.radians(45.0 + 90.0 * np.arange(4))
            rotors = self.arm * np.column_stack([np.cos(a), np.sin(a), np.zeros(4)])
            ring = np.linspace(0, 2 * np.pi, 16, endpoint=False)
            disc = self.prop * np.column_stack([np.cos(ring), np.sin(ring), np.zeros(16)])
            self._shape = (rotors, disc, self._circle(np.zeros(2), self.arm + self.prop, 20))
        return self._shape

    def draw_vehicles(self, img: np.ndarray, positions: np.ndarray, quaternions: np.ndarray,
                      labels: bool = True, only: np.ndarray | None = None) -> list[Rect]:
        """The vehicles at ``positions`` (N, 3) m with attitudes ``quaternions`` (N, 4) xyzw,
        body to world; ``only`` (N,) bool limits it to some of them. The rectangles drawn in."""
        pos = np.asarray(positions, float).reshape(-1, 3)
        quat = np.asarray(quaternions, float).reshape(-1, 4)
        keep = np.all(np.isfinite(pos), axis=1) & (only if only is not None else True)
        eye = self.camera.config.eye
        order = [i for i in np.argsort(-np.linalg.norm(pos - eye, axis=1)) if keep[i]]
        if not order:
            return []
        rot = _rotations(quat[order])  # (K, 3, 3)
        rotors, disc, rim = self._body_shape()
        centres = pos[order]
        hubs = centres[:, None] + np.einsum("kij,rj->kri", rot, rotors)  # (K, 4, 3)
        discs = hubs[:, :, None] + np.einsum("kij,pj->kpi", rot, disc)[:, None]  # (K, 4, 16, 3)
        shadow = np.concatenate([centres[:, None, :2] + rim[None], np.full((len(order), 20, 1), 0.002)], axis=2)
        ground = centres * np.array([1, 1, 0]) + np.array([0, 0, 0.002])
        k = len(order)
        parts = (centres, ground, hubs, discs, shadow)
        px, front = self._project(np.concatenate([a.reshape(k, -1, 3) for a in parts], axis=1))
        cuts = np.cumsum([0] + [a[0].size // 3 for a in parts])
        (px_c, px_g, px_h, px_d, px_s), (f_c, f_g, f_h, f_d, f_s) = (
            [v[:, a:b].reshape(part.shape[:-1] + (v.shape[2:])) for part, a, b in
             zip(parts, cuts[:-1], cuts[1:])] for v in (px, front))
        # integer pixels and visibility once for all vehicles; the loop only draws
        c_px, g_px, h_px, d_px, s_px = (_pt(a) for a in (px_c, px_g, px_h, px_d, px_s))
        arms_ok = f_c[:, None] & f_h
        arm_px = np.stack([np.broadcast_to(c_px[:, None], h_px.shape), h_px], axis=2)  # (K, 4, 2, 2)
        discs_ok, shadow_ok = f_d.all(axis=2), f_s.all(axis=1)
        drop_ok = f_c & f_g
        drop_px = np.stack([g_px, c_px], axis=1)  # (K, 2, 2): the line down to the floor
        dark = (35, 35, 40)
        lo, hi = _boxes(px, front)  # each vehicle's box, its label added below
        labelled = labels and len(self.names) <= 12
        for k, i in enumerate(order):
            col = self._colour(i)
            if shadow_ok[k]:
                cv2.fillPoly(img, [s_px[k]], (95, 95, 95), cv2.LINE_8, _SHIFT)
            if drop_ok[k]:
                cv2.polylines(img, [drop_px[k]], False, (110, 110, 110), 1, cv2.LINE_8, _SHIFT)
            if not f_c[k]:
                continue
            arms = [arm_px[k, r] for r in range(4) if arms_ok[k, r]]
            cv2.polylines(img, arms, False, dark, self.thick + 1, cv2.LINE_AA, _SHIFT)
            polys = [d_px[k, r] for r in range(4) if discs_ok[k, r]]
            cv2.fillPoly(img, polys, col, cv2.LINE_AA, _SHIFT)
            cv2.polylines(img, polys, True, dark, 1, cv2.LINE_AA, _SHIFT)
            c = (int(px_c[k, 0]), int(px_c[k, 1]))
            cv2.circle(img, c, self.thick + 2, dark, -1, cv2.LINE_AA)
            if labelled:
                org = (c[0] + 10, c[1] - 12)
                cv2.putText(img, self.names[i], org, cv2.FONT_HERSHEY_SIMPLEX,
                            self.font * 1.2, col, self.thick, cv2.LINE_AA)
                tw, th, base = self._label_size(self.names[i])
                lo[k] = np.minimum(lo[k], (org[0], org[1] - th))
                hi[k] = np.maximum(hi[k], (org[0] + tw, org[1] + base))
        return _rects(lo, hi, self.thick + 4, img.shape)

    def _label_size(self, name: str) -> tuple[int, int, int]:
        if name not in self._labels:
            (tw, th), base = cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, self.font * 1.2,
                                             self.thick)
            self._labels[name] = (tw, th, base)
        return self._labels[name]


def _rotations(q: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotation matrices of unit quaternions (K, 4) xyzw (NaN rows: identity)."""
    q = np.where(np.all(np.isfinite(q), axis=1, keepdims=True), q, [0.0, 0.0, 0.0, 1.0])
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    r = np.empty((len(q), 3, 3))
    r[:, 0, 0], r[:, 0, 1], r[:, 0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)
    r[:, 1, 0], r[:, 1, 1], r[:, 1, 2] = 2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)
    r[:, 2, 0], r[:, 2, 1], r[:, 2, 2] = 2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)
    return r
