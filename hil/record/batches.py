"""The messages a run writes every tick, queued as arrays and turned into rows a layout at a time.

Motion capture (``/vicon/`` and ``/tf``), ground truth (``/tf`` under ``truth/`` and
``/truth/<name>/odom``) and setpoints come many times a second. :class:`TickQueue` keeps what
was recorded as the arrays it came in, each message with its sequence number (the order it was
recorded in), and :meth:`TickQueue.parts` turns the whole queue into :class:`Part` s: for each
message layout (a vehicle's topic, or the set of frames or vehicles a message holds), the rows
of numbers of every message of that layout, in the field order of :mod:`hil.record.encode`,
built with numpy over all of them at once. Times are absolute bag ns (the origin included).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from drones.rotations import quat_from_yaw
from hil.record.samples import MocapBlock, MocapSelection

__all__ = ["NS", "SUB", "Part", "TickQueue", "to_body"]

NS = 10**9
SUB = 1 << 24  # sequence numbers per record: a record's messages are numbered from record * SUB on


def to_body(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """World vectors ``v`` (N, 3), or (N, 3, K) for K vectors per row, in the body frames of the
    quaternions ``q`` (N, 4) xyzw (normalised here): ``R(q)^T v``, NaN where ``q`` is zero or not
    finite. Element by element (no matrix product, whose rounding depends on how many rows it is
    given), so a row's numbers do not depend on the batch it is written in."""
    x, y, z, w = (q[:, i, None] if v.ndim == 3 else q[:, i] for i in range(4))
    v0, v1, v2 = v[:, 0], v[:, 1], v[:, 2]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        xx, yy, zz, ww = x * x, y * y, z * z, w * w
        xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
        s = xx + yy + zz + ww
        out = np.stack((((ww + xx - yy - zz) * v0 + 2 * (xy + wz) * v1 + 2 * (xz - wy) * v2) / s,
                        (2 * (xy - wz) * v0 + (ww - xx + yy - zz) * v1 + 2 * (yz + wx) * v2) / s,
                        (2 * (xz + wy) * v0 + 2 * (yz - wx) * v1 + (ww - xx - yy + zz) * v2) / s), axis=1)
    out[~(np.einsum("ij,ij->i", q, q) > 0)] = np.nan
    out[np.isnan(out)] = np.nan  # one NaN (its sign bit could depend on the vector loop taken)
    return out


def stamps(ns: np.ndarray) -> np.ndarray:
    """``builtin_interfaces/Time`` of bag ns ``ns`` (...,): (..., 2) sec and nanosec, as floats."""
    sec, nsec = np.divmod(ns, NS)
    return np.stack((sec, nsec), axis=-1).astype(np.float64)


@dataclass(frozen=True, eq=False)
class Part:
    """Messages of one layout (``key``: ``("vicon", vehicle)``, ``("odom", vehicle)``, ``("tf",
    frames)``, ``("sp", vehicles)``) on ``conn``: ``seq`` (K,) their sequence numbers, ``ns``
    (K,) their log times, ``rows`` (K, C) their numbers."""

    key: tuple
    conn: Any
    seq: np.ndarray
    ns: np.ndarray
    rows: np.ndarray


def _transforms(cap_ns: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Rows of B messages of k TransformStamped each: stamps (B, k), positions (B, k, 3) and
    quaternions (B, k, 4) as (B, 9 k): sec, nanosec, translation, rotation per transform."""
    return np.concatenate((stamps(cap_ns), p, q), axis=2).reshape(len(cap_ns), -1)


class TickQueue:
    """The queued tick messages of a bag's vehicles (see the module docstring): ``vicon`` and
    ``odom`` the connections per vehicle (None: no such topic), ``tf`` and ``setpoints`` the
    shared topics' connections; ``truth_frame0`` the ``/tf`` frame number of the first
    vehicle's truth (frames ``0..n-1`` are the mocap's)."""

    def __init__(self, vicon: Sequence[Any], odom: Sequence[Any], tf: Any, setpoints: Any, truth_frame0: int,
                 selection: MocapSelection) -> None:
        self._conns = {"vicon": list(vicon), "odom": list(odom)}
        self._sel = selection
        self._tf_conn, self._sp_conn = tf, setpoints
        self._truth0 = truth_frame0
        self._clear()

    def _clear(self) -> None:
        self._mocap: list[tuple[int, MocapBlock]] = []
        self._tf: dict[tuple, list[tuple]] = {}  # frames: [(seq (B,), ns (B,), capture ns (B, k), p, q)]
        self._truth: dict[tuple, list[tuple]] = {}  # (vehicles, q, v, w given): [(seq, ns, p, q, v, w)]
        self._sp: dict[tuple, list[tuple]] = {}  # vehicles: [(seq, ns, rows (m, 10))]

    def __bool__(self) -> bool:
        return bool(self._mocap or self._tf or self._truth or self._sp)

    # --- queueing (each takes sequence numbers from ``seq0`` on) ------------------------------
    def mocap(self, seq0: int, block: MocapBlock) -> None:
        """Motion-capture samples: those new go on their vicon_bridge topics (stamped with their
        capture time, logged at their arrival) and, with the block's ``tf_ns``, in one ``/tf``
        logged then (the sequence number after the samples')."""
        self._mocap.append((seq0, block))

    def truth(self, seq0: int, ns: int, idx: tuple[int, ...], p: np.ndarray, q: np.ndarray | None,
              v: np.ndarray | None, w: np.ndarray | None) -> None:
        """Ground truth of vehicles ``idx`` at ``ns``, world frame: positions ``p`` (n, 3) m,
        quaternions ``q`` (n, 4) xyzw, velocities ``v`` (n, 3) m/s, angular velocities ``w``
        (n, 3) rad/s (None: not known): an Odometry per vehicle (sequence numbers from ``seq0``
        on), then one ``/tf``. Poses with a finite position and quaternion go on ``/tf`` as
        ``truth/<name>``; a ``/truth/<name>/odom`` (its twist in the body frame, the Odometry's
        child frame as ROS has it) is written when a velocity was given (or the pose is not
        finite: nothing is lost), so a pose is not written twice."""
        self._truth.setdefault((idx, q is not None, v is not None, w is not None), []).append((seq0, ns, p, q, v, w))

    def setpoints(self, seq: int, ns: int, idx: tuple[int, ...], rows: np.ndarray, sent: np.ndarray | None) -> None:
        """The setpoints sent at ``ns`` to vehicles ``idx``: ``rows`` (n, 10) position, velocity,
        acceleration, yaw (rad); ``sent`` (n,) bool the rows sent (None: all). One
        ``/setpoints`` with one joint per vehicle sent."""
        if sent is not None and not sent.all():
            idx, rows = tuple(i for i, k in zip(idx, sent.tolist()) if k), rows[sent]
        self._sp.setdefault(idx, []).append((seq, ns, rows))

    # --- rows ---------------------------------------------------------------------------------
    def parts(self) -> list[Part]:
        """Everything queued as parts (one per layout), the queue emptied."""
        out: list[Part] = []
        self._truth_parts(out)  # before /tf's: truth adds to it
        if self._mocap:
            self._mocap_parts(out)
        for frames, blocks in self._tf.items():
            seq, ns, cap, p, q = (np.concatenate(x) for x in zip(*blocks))
            out.append(Part(("tf", frames), self._tf_conn, seq, ns, _transforms(cap, p, q)))
        for idx, blocks in self._sp.items():
            seq, ns = np.array([b[0] for b in blocks]), np.array([b[1] for b in blocks])
            v = np.stack([b[2] for b in blocks])  # (B, m, 10)
            yaw = v[:, :, 9].reshape(-1)
            with np.errstate(invalid="ignore"):
                zw = quat_from_yaw(yaw)[:, 2:4]
            zw[~np.isfinite(yaw)] = np.nan  # no rotation to tell (not the sign of NaN sin(inf) has)
            joints = np.concatenate((v[:, :, 0:3], zw.reshape(v.shape[0], v.shape[1], 2), v[:, :, 3:9]),
                                    axis=2).reshape(len(seq), -1)
            out.append(Part(("sp", idx), self._sp_conn, seq, ns, np.concatenate((stamps(ns), joints), axis=1)))
        self._clear()
        return out

    def _mocap_parts(self, out: list[Part]) -> None:
        self._mocap.sort(key=lambda sb: sb[0])  # in the order recorded (reads are queued when written)
        pk = self._sel.pick(self._mocap)
        if len(pk.vehicle):
            rows = _transforms(pk.capture_ns[:, None], pk.positions[:, None], pk.quaternions[:, None])
            self._per_vehicle(out, "vicon", pk.vehicle, pk.seq, pk.arrival_ns, rows)
        veh, cap, p, q = pk.tf_rows
        groups: dict[tuple, list[tuple]] = {}
        for m in pk.tf:
            groups.setdefault(tuple(veh[m[2]].tolist()), []).append(m)
        for frames, ms in groups.items():
            at = np.stack([m[2] for m in ms])  # (B, k)
            self._tf.setdefault(frames, []).append((np.array([m[0] for m in ms]), np.array([m[1] for m in ms]),
                                                    cap[at], p[at], q[at]))

    def _per_vehicle(self, out: list[Part], kind: str, veh: np.ndarray, seq: np.ndarray, ns: np.ndarray,
                     rows: np.ndarray) -> None:
        if not len(veh):
            return
        order = np.argsort(veh, kind="stable")
        veh = veh[order]
        cuts = np.flatnonzero(np.diff(veh)) + 1
        for lo, hi in zip(np.r_[0, cuts].tolist(), np.r_[cuts, len(veh)].tolist()):
            at, i = order[lo:hi], int(veh[lo])
            out.append(Part((kind, i), self._conns[kind][i], seq[at], ns[at], rows[at]))

    def _truth_parts(self, out: list[Part]) -> None:
        for (idx, *given), blocks in self._truth.items():
            n, b = len(idx), len(blocks)
            seq0 = np.array([x[0] for x in blocks])
            ns = np.array([x[1] for x in blocks])
            p = np.stack([x[2] for x in blocks])  # (B, n, 3)
            q, v, w = (np.stack([x[k] for x in blocks]) if has else np.full((b, n, 4 if k == 3 else 3), np.nan)
                       for k, has in zip((3, 4, 5), given))
            twists = given[1] or given[2]
            pose_ok = np.isfinite(p).all(axis=2) & np.isfinite(q).all(axis=2)
            if twists:
                vw = to_body(q.reshape(-1, 4), np.stack((v, w), axis=3).reshape(-1, 3, 2)).reshape(b, n, 3, 2)
                vel, ang = vw[:, :, :, 0], vw[:, :, :, 1]
            else:
                vel = ang = v
            odom = np.ones((b, n), dtype=bool) if twists else ~pose_ok
            st = np.broadcast_to(stamps(ns)[:, None, :], (b, n, 2))
            rows = np.concatenate((st, p, q, vel, ang), axis=2)  # (B, n, 15)
            k = np.broadcast_to(np.arange(n), (b, n))[odom]
            veh = np.asarray(idx, dtype=np.int64)[k]
            self._per_vehicle(out, "odom", veh, (seq0[:, None] + np.arange(n))[odom],
                              np.broadcast_to(ns[:, None], (b, n))[odom], rows[odom])
            cap = np.broadcast_to(ns[:, None], (b, n))
            for pattern in np.unique(pose_ok, axis=0) if not pose_ok.all() else pose_ok[:1]:
                if not pattern.any():
                    continue
                these = (pose_ok == pattern).all(axis=1)
                frames = tuple(self._truth0 + i for i, ok in zip(idx, pattern.tolist()) if ok)
                self._tf.setdefault(frames, []).append(
                    (seq0[these] + n, ns[these], cap[these][:, pattern], p[these][:, pattern], q[these][:, pattern]))
