"""Which motion-capture samples a bag still needs, and the numbers a bag holds exactly.

A recorder queues what it is given as :class:`MocapBlock` s (a snapshot the run read, a
backend's arrivals, explicit samples), each copied and nothing more; :class:`MocapSelection`
remembers, per vehicle, the newest sample on its ``/vicon/`` topic and on ``/tf``, and picks
from a whole batch of blocks at once, with numpy, the samples still to write: the same ones as
picking block by block, in order (a sample is new when it was captured after every earlier one
of its vehicle). :func:`on_ns_grid` rounds fleet-clock times to the ns, the floats a bag gives
back exactly.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from hil.record.contents import BagError

log = logging.getLogger(__name__)

__all__ = ["MocapBlock", "MocapSelection", "Picked", "block_of", "on_ns_grid", "record_highs", "to_ns"]


def on_ns_grid(t: Any) -> np.ndarray:
    """Times ``t`` (s) rounded to the ns: the floats a bag gives back exactly (NaN stays NaN)."""
    return np.round(np.asarray(t, dtype=float) * 1e9) / 1e9


def to_ns(t: np.ndarray, origin: int) -> np.ndarray:
    """Finite times ``t`` (s, fleet clock) as int64 bag ns: ``origin + round(t * 1e9)``."""
    return np.rint(t * 1e9).astype(np.int64) + origin


class MocapBlock(NamedTuple):  # a tuple: made at every read
    """Motion-capture samples as a recorder was given them (its own copies): ``vehicle`` (K,)
    the bag's vehicle rows, ``capture_times`` and ``arrival_times`` (K,) s on the fleet clock,
    ``valid`` (K,) which to consider, ``positions`` (K, 3) m, ``quaternions`` (K, 4) xyzw.
    ``tf_ns``: the bag ns the run saw them at (their ``/tf``), None for ``/vicon/`` only;
    ``force``: written as they are, new or not; ``vicon``: on ``/vicon/`` (else on ``/tf`` only)."""

    vehicle: np.ndarray
    capture_times: np.ndarray
    arrival_times: np.ndarray
    valid: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray
    tf_ns: int | None = None
    force: bool = False
    vicon: bool = True


def block_of(idx: np.ndarray, data: Any, caps: np.ndarray, rows: Any, force: bool, vicon: bool,
             where: str) -> MocapBlock:
    """The block of a snapshot or MocapSamples ``data`` (rows of vehicles ``idx``, its capture
    times ``caps`` copied already), in arrays of its own; ``rows`` limits a snapshot to those
    rows; ``force``: MocapSamples, written as they are (their times must be finite)."""
    m = len(idx)
    try:
        caps = caps.reshape(m)
        arrs = np.array(data.arrival_times, dtype=float).reshape(m)
        valid = np.ones(m, dtype=bool) if force else np.array(data.valid, dtype=bool).reshape(m)
        pos = np.array(data.positions, dtype=float).reshape(m, 3)
        quat = np.array(data.quaternions, dtype=float).reshape(m, 4)
    except ValueError as err:
        raise BagError(f"{where}: motion capture of {m} vehicles: {err}") from err
    if force and not (np.isfinite(caps).all() and np.isfinite(arrs).all()):
        raise BagError(f"{where}: motion-capture times must be finite, got {caps}, {arrs}")
    if rows is not None and not force:
        picked = np.zeros(m, dtype=bool)
        picked[np.asarray(rows, dtype=np.int64).reshape(-1)] = True
        valid &= picked
    return MocapBlock(idx, caps, arrs, valid, pos, quat, None, force, vicon)


@dataclass(frozen=True, eq=False)
class Picked:
    """The samples of a batch of blocks to write. ``/vicon/``: ``vehicle``, ``capture_ns``,
    ``arrival_ns``, ``seq`` (K,), ``positions`` (K, 3), ``quaternions`` (K, 4). ``/tf``: one
    message per entry of ``tf``: (seq, log ns, rows (k,) into ``tf_rows``), where ``tf_rows``
    holds (vehicle, capture_ns, positions, quaternions) of every sample going on ``/tf``."""

    vehicle: np.ndarray
    capture_ns: np.ndarray
    arrival_ns: np.ndarray
    seq: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray
    tf: list[tuple[int, int, np.ndarray]]
    tf_rows: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def record_highs(vehicle: np.ndarray, ns: np.ndarray, last: np.ndarray) -> np.ndarray:
    """Which samples are newer than every earlier sample of their vehicle, in order, and than
    ``last[vehicle]``: the samples a latest-pose view keeps (bool (K,))."""
    if len(vehicle) < 2:
        return ns > last[vehicle]
    order = np.argsort(vehicle, kind="stable")
    v, t = vehicle[order], ns[order]
    start = np.empty(len(v), dtype=bool)
    start[0] = True
    np.not_equal(v[1:], v[:-1], out=start[1:])
    base, span = int(t.min()), int(t.max()) - int(t.min()) + 1
    segment = np.cumsum(start) - 1
    if span * (int(segment[-1]) + 1) >= 2**62:  # times too far apart to key in one int64: in order
        keep = np.zeros(len(v), dtype=bool)
        high = dict.fromkeys(v.tolist(), None)
        for i, (vi, ti) in enumerate(zip(v.tolist(), t.tolist())):
            lim = high[vi] if high[vi] is not None else int(last[vi])
            keep[i] = ti > lim
            high[vi] = max(lim, ti)
    else:
        run = np.maximum.accumulate(segment * span + (t - base))  # running max within each vehicle
        before = np.empty(len(v), dtype=np.int64)
        before[1:] = run[:-1] - segment[1:] * span + base
        prior = np.maximum(last[v], np.where(start, np.iinfo(np.int64).min, before))
        keep = t > prior
    out = np.empty(len(v), dtype=bool)
    out[order] = keep
    return out


class MocapSelection:
    """The samples of ``n`` vehicles already written, bag time origin ``origin`` ns."""

    def __init__(self, n: int, origin: int, where: str) -> None:
        self.origin = origin
        self.where = where  # names the bag in errors
        self.vicon_ns = np.full(n, -1, dtype=np.int64)  # per vehicle: the newest sample on /vicon/
        self.tf_ns = np.full(n, -1, dtype=np.int64)  # and on /tf

    def pick(self, blocks: list[tuple[int, MocapBlock]]) -> Picked:
        """The samples to write of ``blocks`` ((first sequence number, block), in the order they
        were recorded; a block's samples take the numbers from there on, its ``/tf`` the next),
        marked written. Samples whose times are not finite are left out (a warning says so);
        raises BagError for one to write before the bag's time origin."""
        cat = np.concatenate
        veh = cat([b.vehicle for _, b in blocks])
        caps = cat([b.capture_times for _, b in blocks])
        arrs = cat([b.arrival_times for _, b in blocks])
        valid = cat([b.valid for _, b in blocks])
        ok = valid & np.isfinite(caps)
        sizes = [len(b.vehicle) for _, b in blocks]
        force = np.repeat([b.force for _, b in blocks], sizes)
        has_tf = np.repeat([b.tf_ns is not None for _, b in blocks], sizes)
        vicon = ok & np.repeat([b.vicon for _, b in blocks], sizes)
        bad = vicon & ~np.isfinite(arrs)
        if (valid & ~np.isfinite(caps)).any() or bad.any():
            log.warning("%s: %d motion-capture samples with times not finite left out", self.where,
                        int((valid & ~np.isfinite(caps)).sum() + bad.sum()))
        seq = cat([np.arange(s, s + len(b.vehicle)) for s, b in blocks])
        ns = to_ns(np.where(ok, caps, 0.0), self.origin)
        new = self._newest(vicon & ~bad, force, veh, ns, self.vicon_ns)
        arrs = arrs[new]
        arr_ns = to_ns(arrs, self.origin)
        tf = self._newest(ok & has_tf, force, veh, ns, self.tf_ns)
        if (ns[new | tf] < 0).any() or (arr_ns < 0).any():
            raise BagError(f"{self.where}: motion-capture times {caps[new | tf]} s, arrivals {arrs} s: "
                           "before the bag's time origin")
        pos = cat([b.positions for _, b in blocks])
        quat = cat([b.quaternions for _, b in blocks])
        at = np.flatnonzero(tf)
        tf_rows = (veh[at], ns[at], pos[at], quat[at])
        messages = []
        lo = 0
        counts = np.add.reduceat(tf.astype(np.int64), np.cumsum([0] + sizes[:-1])).tolist()
        for (s, b), k in zip(blocks, counts):
            if b.tf_ns is not None and k:
                messages.append((s + len(b.vehicle), b.tf_ns, np.arange(lo, lo + k)))
            lo += k
        return Picked(veh[new], ns[new], arr_ns, seq[new], pos[new], quat[new], messages, tf_rows)

    @staticmethod
    def _newest(cand: np.ndarray, force: np.ndarray, veh: np.ndarray, ns: np.ndarray, marks: np.ndarray) -> np.ndarray:
        """Of the candidates, the forced ones and those newer than all before (``marks`` updated)."""
        keep = np.zeros(len(cand), dtype=bool)
        at = np.flatnonzero(cand)
        if len(at):
            keep[at] = force[at] | record_highs(veh[at], ns[at], marks)
            np.maximum.at(marks, veh[at], ns[at])
        return keep
