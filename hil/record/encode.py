"""The ROS 2 messages of a run, serialized: templates built once, refilled for every record.

:class:`Encoder` keeps one message object per vehicle and topic (the typestore's generated
classes: a ``TransformStamped`` per ``/vicon/`` topic, an ``Odometry`` per truth topic, ...),
made when the bag opens. The messages written every tick (motion capture, ``/tf``, setpoints,
truth) wait in :attr:`Encoder.ticks` (:class:`hil.record.batches.TickQueue`) as the arrays they
were recorded in; :meth:`Encoder.emit` turns them into rows, serializes the rows of each layout
at once with numpy (:mod:`hil.record.layout`: the vehicle, or the set of frames or vehicles a
message holds) and writes every message (rosbags' ``Writer.write``). The other messages are
serialized when the queue is written (``Typestore.serialize_cdr``). Every message has a sequence
number, the order it was recorded in (a record's messages from :meth:`Encoder.reserve` on), the
tie-break of the log-time order they are written in. Topics and types:
:mod:`hil.record.messages`. Every time is absolute bag ns (the origin included).
"""

from __future__ import annotations

import math
import operator
from typing import Any, Callable, Sequence

import numpy as np

from rosbags.typesys.store import Typestore

from hil.record import messages as M
from hil.record.contents import NORMAL_EVENT_KINDS
from hil.record.batches import NS, SUB, TickQueue
from hil.record.layout import Layout, Plain, layout_of
from hil.record.samples import MocapSelection

__all__ = ["Encoder"]

Write = Callable[[Any, int, Any], None]
MAX_LAYOUTS = 256  # layouts of sets of frames or vehicles kept (each seen twice at least)


def _tf_paths(at: str = "") -> list[tuple[str, str]]:
    """The numeric fields of a TransformStamped (under ``at``): stamp, translation, rotation."""
    return ([(f"{at}header.stamp.sec", "i4"), (f"{at}header.stamp.nanosec", "u4")]
            + [(f"{at}transform.translation.{c}", "f8") for c in "xyz"]
            + [(f"{at}transform.rotation.{c}", "f8") for c in "xyzw"])


_ODOM_PATHS = ([("header.stamp.sec", "i4"), ("header.stamp.nanosec", "u4")]
               + [(f"pose.pose.position.{c}", "f8") for c in "xyz"]
               + [(f"pose.pose.orientation.{c}", "f8") for c in "xyzw"]
               + [(f"twist.twist.{part}.{c}", "f8") for part in ("linear", "angular") for c in "xyz"])


def _joint_paths(j: int) -> list[tuple[str, str]]:
    """Joint ``j`` of a MultiDOFJointTrajectory's first point: position, yaw (z, w), velocity, acceleration."""
    at = "points.0."
    return ([(f"{at}transforms.{j}.translation.{c}", "f8") for c in "xyz"]
            + [(f"{at}transforms.{j}.rotation.{c}", "f8") for c in "zw"]
            + [(f"{at}{part}.{j}.linear.{c}", "f8") for part in ("velocities", "accelerations") for c in "xyz"])


class Encoder:
    """Fills, serializes and writes the messages of a bag of vehicles ``names`` (see the module
    docstring): ``conns`` maps each topic to its connection, ``write(connection, log ns, data)``
    is the open ``Writer``'s. ``count`` messages recorded so far (written by :meth:`emit`), the
    latest at ``last_ns``."""

    def __init__(self, store: Typestore, names: Sequence[str], conns: dict[str, Any], write: Write,
                 selection: MocapSelection | None = None) -> None:
        self.store = store
        self.ty = ty = store.types
        self._ser = store.serialize_cdr
        self._write = write
        self.conns = conns
        self.count = 0
        self.last_ns = 0
        self.names = tuple(names)
        self._time, self._header = ty["builtin_interfaces/msg/Time"], ty["std_msgs/msg/Header"]
        self._vec, self._point = ty["geometry_msgs/msg/Vector3"], ty["geometry_msgs/msg/Point"]
        self._quat = ty["geometry_msgs/msg/Quaternion"]
        self._pose = ty["geometry_msgs/msg/Pose"]
        self._zero36 = np.zeros(36)
        self.vicon_msgs = [self._stamped(f"vicon/{n}/{n}") for n in names]
        self.vicon_conns = [conns[f"/vicon/{n}/{n}"] for n in names]
        self.tf_frames = list(names) + [M.TRUTH_PREFIX + n for n in names]  # /tf child frames: mocap, truth
        self.setpoints_conn = conns[M.TOPIC_SETPOINTS]
        self.odom = [self._odometry(n) for n in names]
        self.odom_conns = [conns.get(f"/truth/{n}/odom") for n in names]
        self.tf_conn = conns[M.TOPIC_TF]
        self.plan_points: list[list] = [[] for _ in names]  # per vehicle: (pose, point) pairs, grown as needed
        self.selection = selection or MocapSelection(len(names), 0, "bag")  # what motion capture is new
        self.ticks = TickQueue(self.vicon_conns, self.odom_conns, self.tf_conn, self.setpoints_conn, len(names),
                               self.selection)  # the tick messages, queued as arrays
        self._records = 0  # records so far: a record's messages have sequence numbers from record * SUB on
        self._seq = self.reserve()  # the sequence number of the next message put: the order of the bag
        self._plain: list[tuple[int, Any, int, Any]] = []  # (seq, connection, ns, CDR bytes)
        self._layouts: dict[tuple, Layout | Plain] = {}  # kept
        self._seen: dict[tuple, int] = {}  # messages of sets (of frames, of vehicles) seen so far

    def put(self, topic: str, ns: int, msg: Any, msgtype: str) -> None:
        """Serialize ``msg`` now and queue it on ``topic`` at log time ``ns``."""
        self._plain.append((self._seq, self.conns[topic], ns, self._ser(msg, msgtype)))
        self._seq += 1

    def emit(self) -> None:
        """Serialize every queued tick message (a layout at a time) and write every queued
        message, in log-time order (messages of the same time in the order recorded): the
        order a player reads them in, and the one zstd compresses best (measured: 2.73 MB for
        C against 3.06 MB in recorded order)."""
        parts = self.ticks.parts() if self.ticks else []
        if not parts and not self._plain:
            return
        seqs, conns, times, datas = [], [], [], []
        for part in parts:
            k = len(part.seq)
            seqs.append(part.seq)
            conns += [part.conn] * k
            times += part.ns.tolist()
            datas += self._layout(part.key, k).pack(part.rows)
        if self._plain:
            s, c, t, d = zip(*self._plain)
            seqs.append(np.array(s, dtype=np.int64))
            conns += c
            times += t
            datas += d
            self._plain = []
        order = np.lexsort((np.concatenate(seqs), np.array(times))).tolist()  # in log time, ties as recorded
        write = self._write
        if len(order) == 1:
            write(conns[0], times[0], datas[0])
        else:
            pick = operator.itemgetter(*order)
            for conn, ns, data in zip(pick(conns), pick(times), pick(datas)):
                write(conn, ns, data)
        self.count += len(order)
        self.last_ns = max(self.last_ns, max(times))

    def _layout(self, key: tuple, k: int) -> Layout | Plain:
        """The layout of ``key`` for ``k`` messages: kept for a vehicle's topic, and for a set of
        frames or vehicles seen twice (while fewer than MAX_LAYOUTS are kept); else used once."""
        lay = self._layouts.get(key)
        if lay is not None:
            return lay
        kind, what = key
        if kind == "vicon":
            msgtype, template, paths = M.T_TF, self.vicon_msgs[what], _tf_paths()
        elif kind == "odom":
            msgtype, template, paths = M.T_ODOM, self.odom[what], _ODOM_PATHS
        elif kind == "tf":
            msgtype, template = M.T_TFMSG, self.ty[M.T_TFMSG]([self._stamped(self.tf_frames[i]) for i in what])
            paths = [f for j in range(len(what)) for f in _tf_paths(f"transforms.{j}.")]
        else:  # "sp": the setpoints of vehicles ``what``
            msgtype = M.T_TRAJ
            template = self.ty[M.T_TRAJ](self.header(0), [self.names[i] for i in what], [self._traj_point(len(what))])
            paths = [("header.stamp.sec", "i4"), ("header.stamp.nanosec", "u4")]
            paths += [f for j in range(len(what)) for f in _joint_paths(j)]
        if kind in ("vicon", "odom"):
            keep = True
        else:
            if len(self._seen) > 16 * MAX_LAYOUTS:
                self._seen.clear()
            seen = self._seen[key] = self._seen.get(key, 0) + k
            keep = seen >= 2 and len(self._layouts) < MAX_LAYOUTS + 2 * len(self.names)
        if not keep:
            return Plain(self.store, msgtype, template, paths)
        lay = self._layouts[key] = layout_of(self.store, msgtype, template, paths)
        return lay

    def reserve(self) -> int:
        """The first sequence number of a new record (its messages follow it in the bag)."""
        self._records += 1
        return self._records * SUB

    def resume(self, seq: int) -> None:
        """The messages put from now on are those of the record of sequence number ``seq``."""
        self._seq = seq

    # --- templates ----------------------------------------------------------------------------
    def header(self, ns: int, frame: str = M.WORLD) -> Any:
        sec, nsec = divmod(int(ns), NS)
        return self._header(self._time(sec, nsec), frame)

    def _xyz(self, kind: Any) -> Any:
        return kind(0.0, 0.0, 0.0)

    def _stamped(self, child: str) -> Any:
        transform = self.ty["geometry_msgs/msg/Transform"](self._xyz(self._vec), self._quat(0.0, 0.0, 0.0, 1.0))
        return self.ty[M.T_TF](self.header(0), child, transform)

    def _traj_point(self, joints: int = 1) -> Any:
        twist, transform = self.ty["geometry_msgs/msg/Twist"], self.ty["geometry_msgs/msg/Transform"]
        r = range(joints)
        return self.ty["trajectory_msgs/msg/MultiDOFJointTrajectoryPoint"](
            [transform(self._xyz(self._vec), self._quat(0.0, 0.0, 0.0, 1.0)) for _ in r],
            [twist(self._xyz(self._vec), self._xyz(self._vec)) for _ in r],
            [twist(self._xyz(self._vec), self._xyz(self._vec)) for _ in r],
            self.ty["builtin_interfaces/msg/Duration"](0, 0))

    def _odometry(self, name: str) -> Any:
        ty = self.ty
        pose = ty["geometry_msgs/msg/PoseWithCovariance"](
            self._pose(self._xyz(self._point), self._quat(0.0, 0.0, 0.0, 1.0)), self._zero36)
        twist = ty["geometry_msgs/msg/TwistWithCovariance"](
            ty["geometry_msgs/msg/Twist"](self._xyz(self._vec), self._xyz(self._vec)), self._zero36)
        return ty[M.T_ODOM](self.header(0), M.TRUTH_PREFIX + name, pose, twist)

    @staticmethod
    def _stamp(header: Any, ns: int) -> None:
        header.stamp.sec, header.stamp.nanosec = divmod(ns, NS)

    @staticmethod
    def _set3(v: Any, p: Sequence[float]) -> None:
        v.x, v.y, v.z = p

    @staticmethod
    def _fill(tr: Any, vel: Any, acc: Any, p: Sequence[float], yaw: float, v: Sequence[float],
              a: Sequence[float]) -> None:
        """One joint of a MultiDOFJointTrajectoryPoint: transform, velocity and acceleration twists."""
        t = tr.translation
        t.x, t.y, t.z = p
        r = tr.rotation
        r.z, r.w = math.sin(yaw / 2), math.cos(yaw / 2)
        lin = vel.linear
        lin.x, lin.y, lin.z = v
        lin = acc.linear
        lin.x, lin.y, lin.z = a

    # --- what a run records (the tick messages: ``ticks``) ------------------------------------
    def plan(self, ns: int, i: int, times_ns: Sequence[int], p: Sequence[Sequence[float]],
             v: Sequence[Sequence[float]], a: Sequence[Sequence[float]]) -> None:
        """A plan of vehicle ``i`` made at ``ns``: ``/<name>/plan`` (``nav_msgs/Path``, poses
        stamped with their times) and ``/<name>/plan/trajectory`` (with velocities and
        accelerations, times from ``ns``)."""
        name, k = self.names[i], len(times_ns)
        cache = self.plan_points[i]
        while len(cache) < k:
            cache.append((self.ty[M.T_POSE](self.header(0), self._pose(self._xyz(self._point),
                                                                      self._quat(0.0, 0.0, 0.0, 1.0))),
                          self._traj_point()))
        for (pose, pt), t, pk, vk, ak in zip(cache, times_ns, p, v, a):
            self._stamp(pose.header, t)
            self._set3(pose.pose.position, pk)
            self._fill(pt.transforms[0], pt.velocities[0], pt.accelerations[0], pk, 0.0, vk, ak)
            pt.time_from_start.sec, pt.time_from_start.nanosec = divmod(t - ns, NS)
        head = self.header(ns)
        self.put(f"/{name}/plan", ns, self.ty[M.T_PATH](head, [c[0] for c in cache[:k]]), M.T_PATH)
        self.put(f"/{name}/plan/trajectory", ns, self.ty[M.T_TRAJ](head, [name], [c[1] for c in cache[:k]]),
                 M.T_TRAJ)

    def contact(self, ns: int, body_a: str, body_b: str, position: Sequence[float], force: float) -> None:
        msg = self.ty[M.T_CONTACT](self.header(ns), body_a, body_b, self._point(*map(float, position)), float(force))
        self.put(M.TOPIC_CONTACTS, ns, msg, M.T_CONTACT)

    def psg(self, ns: int, iteration: int, xi: float, vehicles: Sequence[str], cur: np.ndarray,
            tgt: np.ndarray, x: np.ndarray) -> None:
        msg = self.ty[M.T_PSG](header=self.header(ns), iteration=int(iteration), hellinger_distance=float(xi),
                               vehicles=list(vehicles), current_bins=cur, target_bins=tgt, xi=x)
        self.put(M.TOPIC_PSG, ns, msg, M.T_PSG)

    def safety(self, ns: int, vehicle: str, kind: str, detail: str, data_json: str, source: str) -> None:
        msg = self.ty[M.T_SAFETY](header=self.header(ns), vehicle=vehicle, kind=kind, detail=detail,
                                  data_json=data_json, source=source)
        self.put(M.TOPIC_SAFETY, ns, msg, M.T_SAFETY)
        self.log(ns, source or "run", vehicle, kind, detail)

    def infeasible(self, ns: int, vehicle: str, stage: str, reason: str, detail: str, iteration: int) -> None:
        msg = self.ty[M.T_INFEASIBLE](header=self.header(ns), vehicle=vehicle, stage=stage, reason=reason,
                                      detail=detail, iteration=int(iteration))
        self.put(M.TOPIC_INFEASIBLE, ns, msg, M.T_INFEASIBLE)
        self.log(ns, f"planner/{stage}", vehicle, f"infeasible:{reason}", detail)

    def log(self, ns: int, source: str, vehicle: str, kind: str, detail: str) -> None:
        """An event as ``/rosout`` shows it: INFO for a normal one, WARN otherwise."""
        level = 20 if kind in NORMAL_EVENT_KINDS else 30
        msg = self.ty[M.T_LOG](stamp=self._time(*divmod(int(ns), NS)), level=level, name=f"fft/{source}",
                               msg=f"{vehicle or '*'} {kind}: {detail}".rstrip(": "), file="", function=kind, line=0)
        self.put(M.TOPIC_LOG, ns, msg, M.T_LOG)

    def status(self, ns: int, rows: Sequence[tuple]) -> None:
        """``rows``: (name, link, armed, in_air, mode, mocap_age_s, healthy) per vehicle. Level
        OK, WARN (not healthy) or ERROR (link lost); the values as strings (floats with repr)."""
        kv, st = self.ty["diagnostic_msgs/msg/KeyValue"], self.ty["diagnostic_msgs/msg/DiagnosticStatus"]
        statuses = []
        for name, link, armed, in_air, mode, age, healthy in rows:
            level = 2 if link != "connected" else (0 if healthy else 1)
            text = f"{mode}, {'armed' if armed else 'disarmed'}, {'in air' if in_air else 'on ground'}, link {link}"
            values = [kv("link", link), kv("armed", str(bool(armed)).lower()),
                      kv("in_air", str(bool(in_air)).lower()), kv("mode", mode),
                      kv("mocap_age_s", repr(float(age))), kv("healthy", str(bool(healthy)).lower())]
            statuses.append(st(level=level, name=name, message=text, hardware_id=name, values=values))
        self.put(M.TOPIC_DIAG, ns, self.ty[M.T_DIAG](self.header(ns), statuses), M.T_DIAG)

    def run_info(self, ns: int, info: dict) -> None:
        self.put(M.TOPIC_INFO, ns, self.ty[M.T_RUN_INFO](header=self.header(ns), **info), M.T_RUN_INFO)

    def run_end(self, ns: int, outcome: str, detail: str) -> None:
        self.put(M.TOPIC_END, ns, self.ty[M.T_RUN_END](header=self.header(ns), outcome=outcome, detail=detail),
                 M.T_RUN_END)
