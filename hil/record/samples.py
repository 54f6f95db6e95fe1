"""Which motion-capture samples a bag still needs, and the numbers a bag holds exactly.

:class:`MocapSelection` remembers, per vehicle, the newest sample on its ``/vicon/`` topic and
on ``/tf``, and turns a snapshot (or explicit samples) into the rows still to write, with their
times in integer bag ns. :func:`on_ns_grid` rounds fleet-clock times to the ns, the floats a
bag gives back exactly.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from hil.interface import MocapArrivals, PoseSnapshot
from hil.record.contents import BagError, MocapSamples

__all__ = ["MocapSelection", "as_array", "as_rows", "on_ns_grid"]


def on_ns_grid(t: Any) -> np.ndarray:
    """Times ``t`` (s) rounded to the ns: the floats a bag gives back exactly (NaN stays NaN)."""
    return np.round(np.asarray(t, dtype=float) * 1e9) / 1e9


def as_rows(x: Any, n: int, k: int) -> list[list[float]]:
    """``x`` as ``n`` rows of ``k`` floats (lists: what the encoder reads fastest)."""
    try:
        return np.asarray(x, dtype=float).reshape(n, k).tolist()
    except ValueError as err:
        raise BagError(f"expected {n} x {k} values, got shape {np.shape(x)}") from err


def as_array(x: Any, n: int, k: int) -> np.ndarray:
    """A float copy of ``x`` as (n, k)."""
    try:
        return np.array(x, dtype=float).reshape(n, k)
    except ValueError as err:
        raise BagError(f"expected {n} x {k} values, got shape {np.shape(x)}") from err


class MocapSelection:
    """The samples of ``n`` vehicles already written, bag time origin ``origin`` ns."""

    def __init__(self, n: int, origin: int, where: str) -> None:
        self.origin = origin
        self.where = where  # names the bag in errors
        self.vicon_ns = [-1] * n  # per vehicle: the newest sample on /vicon/
        self.tf_ns = [-1] * n  # and on /tf
        self._last_key: dict[tuple, bytes] = {}

    def select(self, idx: Sequence[int], data: PoseSnapshot | MocapSamples, rows: Any, seen: bool
               ) -> tuple[list[tuple], list[tuple]] | None:
        """The rows of ``data`` (vehicles ``idx``) to write: ``(vehicle, capture ns, arrival ns,
        p, q)`` for ``/vicon/`` and ``(vehicle, capture ns, p, q)`` for ``/tf`` (only when
        ``seen``); None when nothing is new. MocapSamples are taken as they are."""
        m = len(idx)
        force = isinstance(data, MocapSamples)
        caps = np.asarray(data.capture_times, dtype=float)
        if force:
            valid, cand = [True] * m, range(m)
        else:
            key, slot = caps.tobytes(), (tuple(idx), seen, None if rows is None else tuple(np.ravel(rows).tolist()))
            if key == self._last_key.get(slot):
                return None  # the same samples as the last snapshot (the common case when polled often)
            valid = np.asarray(data.valid, dtype=bool).reshape(-1).tolist()
            self._last_key[slot] = key
            cand = range(m) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1).tolist()
        arrs = np.asarray(data.arrival_times, dtype=float).reshape(-1).tolist()
        caps = caps.reshape(-1).tolist()
        if not (len(valid) == len(caps) == len(arrs) == m):
            raise BagError(f"{self.where}: {m} names for motion capture of {len(caps)} rows")
        pos, quat = as_rows(data.positions, m, 3), as_rows(data.quaternions, m, 4)
        origin, isfinite, last, last_tf = self.origin, math.isfinite, self.vicon_ns, self.tf_ns
        new, tf = [], []
        for i in cand:
            c = caps[i]
            if not (valid[i] and isfinite(c)):
                if force:
                    raise BagError(f"{self.where}: capture times must be finite, got {c}")
                continue
            j, ns = idx[i], origin + round(c * 1e9)
            if force or ns > last[j]:
                a = arrs[i]
                if not isfinite(a):
                    raise BagError(f"{self.where}: arrival times must be finite, got {a}")
                arr = origin + round(a * 1e9)
                if ns < 0 or arr < 0:
                    raise BagError(f"{self.where}: mocap times {c}, {a} s are before the bag's time origin")
                new.append((j, ns, arr, pos[i], quat[i]))
            if force or (seen and ns > last_tf[j]):
                tf.append((j, ns, pos[i], quat[i]))
        return (new, tf) if (new or tf) else None

    def arrivals(self, a: MocapArrivals) -> list[tuple] | None:
        """The rows of ``a`` (vehicle rows of this bag's names) to write on ``/vicon/``, as
        :meth:`select` gives them: each sample captured after the newest one of its vehicle
        already written (one captured earlier but arriving later is what the ground station's
        latest-pose view drops too, so a replay sees the same); None when nothing is new."""
        caps = a.capture_times.tolist()
        arrs = a.arrival_times.tolist()
        pos, quat = a.positions.tolist(), a.quaternions.tolist()
        origin, isfinite, last = self.origin, math.isfinite, dict(enumerate(self.vicon_ns))
        new = []
        for i, j in enumerate(a.vehicle.tolist()):
            c, arr = caps[i], arrs[i]
            if not (isfinite(c) and isfinite(arr)):
                raise BagError(f"{self.where}: motion-capture times must be finite, got {c}, {arr}")
            ns = origin + round(c * 1e9)
            if ns > last[j]:
                last[j] = ns
                new.append((j, ns, origin + round(arr * 1e9), pos[i], quat[i]))
        return new or None

    def written(self, new: Sequence[tuple], tf: Sequence[tuple]) -> None:
        """Remember what :meth:`select` returned as written."""
        for marks, rs in ((self.vicon_ns, new), (self.tf_ns, tf)):
            for r in rs:
                if r[1] > marks[r[0]]:
                    marks[r[0]] = r[1]
