"""A bag's messages into the run's streams (:class:`hil.record.contents.Bag`), fleet-clock seconds.

Every message is decoded by the typestore made from the bag (``deserialize_cdr``); times are
integer ns minus the bag's time origin, divided once, so a time the recorder put on the ns grid
comes back as the very same float.
"""

from __future__ import annotations

import json
import logging
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.typesys.store import Typestore

from drones.rotations import quat_to_matrix
from hil.interface import LinkState, SafetyEvent, VehicleStatus
from hil.record import messages as M
from hil.record.contents import (Bag, BagError, Contact, InfeasibleEvent, MocapStream, PlannedTrajectory,
                                 PsgDecision, RunEnd, RunInfo, SetpointStream, TruthStream)

__all__ = ["decode"]

log = logging.getLogger(__name__)

_VICON_RE = re.compile(r"^/vicon/([^/]+)/([^/]+)$")
_PER_VEHICLE = re.compile(r"^/([A-Za-z][A-Za-z0-9_]*)/(setpoint|plan|plan/trajectory)$")
_TRUTH = re.compile(r"^/truth/([A-Za-z][A-Za-z0-9_]*)/odom$")
_VIEWER_ONLY = {M.TOPIC_SCENE, M.TOPIC_LOG}  # for viewers: their content is read from other topics


def _ns(stamp: Any) -> int:
    return int(stamp.sec) * M.NS + int(stamp.nanosec)


def _xyz(v: Any) -> list[float]:
    return [v.x, v.y, v.z]


def _xyzw(q: Any) -> list[float]:
    return [q.x, q.y, q.z, q.w]


def _yaw(q: Any) -> float:
    return 2.0 * math.atan2(q.z, q.w)


class _Decoder:
    def __init__(self, root: Path, conns: dict, store: Typestore, skip_unknown: bool, skipped: dict) -> None:
        self.root, self.conns, self.store = root, conns, store
        self.skip_unknown, self.skipped = skip_unknown, skipped
        self.origin = 0

    def msgs(self, c: Any) -> list:
        return [self.store.deserialize_cdr(r, c.msgtype) for r in c.raws]

    def need(self, c: Any, *types: str) -> bool:
        if c.topic in self.skipped:
            return False
        if c.msgtype not in types:
            reason = f"type {c.msgtype}, expected {' or '.join(types)}"
            if not self.skip_unknown:
                raise BagError(f"{self.root}: topic {c.topic} has {reason}")
            self.skipped[c.topic] = reason
            return False
        return True

    def sec(self, ns: Any) -> Any:
        return (np.asarray(ns, dtype=np.int64) - self.origin) / 1e9

    def s(self, ns: int) -> float:
        return (int(ns) - self.origin) / 1e9

    # --- topics -------------------------------------------------------------------------------
    def info(self) -> RunInfo | None:
        c = self.conns.get(M.TOPIC_INFO)
        if c is None or not self.need(c, M.T_RUN_INFO) or not c.raws:
            starts = [c.stamps[0] for c in self.conns.values() if c.stamps]
            self.origin = int(min(starts)) if starts else 0
            return None
        m = self.msgs(c)[0]
        self.origin = int(m.time_origin_ns)
        return RunInfo(m.experiment_name, m.experiment_file, int(m.seed), m.project_version, m.backend,
                       bool(m.simulated), tuple(m.vehicles), float(m.clock_step_s), self.origin,
                       self.s(_ns(m.header.stamp)))

    def tf(self) -> tuple[dict[str, dict[int, int]], dict[str, list]]:
        """From ``/tf``: per vehicle, capture ns -> the log ns of the first ``/tf`` that held the
        sample; and per vehicle, its truth poses ``(stamp ns, p, q)`` (``truth/<name>`` frames)."""
        seen: dict[str, dict[int, int]] = {}
        truth: dict[str, list] = {}
        c = self.conns.get(M.TOPIC_TF)
        if c is None or not self.need(c, M.T_TFMSG):
            return seen, truth
        cut = len(M.TRUTH_PREFIX)
        for log_ns, m in zip(c.stamps, self.msgs(c)):
            for tf in m.transforms:
                child = tf.child_frame_id
                if child.startswith(M.TRUTH_PREFIX):
                    tr = tf.transform
                    truth.setdefault(child[cut:], []).append(
                        (_ns(tf.header.stamp), _xyz(tr.translation), _xyzw(tr.rotation)))
                else:
                    seen.setdefault(child, {}).setdefault(_ns(tf.header.stamp), int(log_ns))
        return seen, truth

    def mocap(self, c: Any, name: str, seen: dict[int, int]) -> MocapStream:
        ms = self.msgs(c)
        if c.msgtype == M.T_TF:
            vals = np.array([_xyz(m.transform.translation) + _xyzw(m.transform.rotation) for m in ms], float)
        else:
            vals = np.array([_xyz(m.pose.position) + _xyzw(m.pose.orientation) for m in ms], float)
        vals = vals.reshape(-1, 7)
        cap = np.array([_ns(m.header.stamp) for m in ms], dtype=np.int64)
        arr = np.asarray(c.stamps, dtype=np.int64)
        frame = ms[0].header.frame_id if ms else ""
        if frame and frame != M.WORLD:
            log.warning("%s: %s is in frame %r, not %r; poses are used as they are", self.root, c.topic, frame, M.WORLD)
        seen_ns = np.array([seen.get(int(k), int(a)) for k, a in zip(cap, arr)], dtype=np.int64)
        return MocapStream(name, c.topic, frame, getattr(ms[0], "child_frame_id", "") if ms else "",
                           self.sec(cap), self.sec(arr), vals[:, 0:3], vals[:, 3:7], self.sec(seen_ns))

    def setpoints(self, c: Any, name: str) -> SetpointStream:
        """``/<name>/setpoint`` (bags of an earlier version of this project)."""
        ms = self.msgs(c)
        rows = []
        for m in ms:
            p = m.points[0]
            rows.append(_xyz(p.transforms[0].translation) + _xyz(p.velocities[0].linear)
                        + _xyz(p.accelerations[0].linear) + [_yaw(p.transforms[0].rotation)])
        v = np.array(rows, dtype=float).reshape(-1, 10)
        t = self.sec([_ns(m.header.stamp) for m in ms])
        return SetpointStream(name, t, v[:, 0:3], v[:, 3:6], v[:, 6:9], v[:, 9])

    def merged_setpoints(self, c: Any) -> dict[str, SetpointStream]:
        """``/setpoints``: one joint per vehicle sent at each tick."""
        rows: dict[str, list] = {}
        for m in self.msgs(c):
            t = self.s(_ns(m.header.stamp))
            p = m.points[0]
            for name, tr, vel, acc in zip(m.joint_names, p.transforms, p.velocities, p.accelerations):
                rows.setdefault(name, []).append([t] + _xyz(tr.translation) + _xyz(vel.linear) + _xyz(acc.linear)
                                                 + [_yaw(tr.rotation)])
        out = {}
        for name, r in rows.items():
            v = np.array(r, dtype=float).reshape(-1, 11)
            out[name] = SetpointStream(name, v[:, 0], v[:, 1:4], v[:, 4:7], v[:, 7:10], v[:, 10])
        return out

    def plans(self, c: Any, name: str) -> list[PlannedTrajectory]:
        out = []
        for m in self.msgs(c):
            t0 = _ns(m.header.stamp)
            pts = m.points
            times = self.sec([t0 + _ns(p.time_from_start) for p in pts])
            p = np.array([_xyz(q.transforms[0].translation) for q in pts], float).reshape(-1, 3)
            v = np.array([_xyz(q.velocities[0].linear) for q in pts], float).reshape(-1, 3)
            a = np.array([_xyz(q.accelerations[0].linear) for q in pts], float).reshape(-1, 3)
            out.append(PlannedTrajectory(self.s(t0), name, times, p, v, a))
        return out

    def truth(self, name: str, c: Any | None, poses: list) -> TruthStream:
        """One vehicle's truth: its Odometry on ``c`` (velocities) and its ``/tf`` ``poses``
        (stamp ns, p, q; no velocities) at the times no Odometry has, in time order."""
        ms = self.msgs(c) if c is not None else []
        stamps = [_ns(m.header.stamp) for m in ms]
        have = set(stamps)
        extra = [e for e in poses if e[0] not in have]
        stamps += [e[0] for e in extra]
        p = np.array([_xyz(m.pose.pose.position) for m in ms] + [e[1] for e in extra], float).reshape(-1, 3)
        q = np.array([_xyzw(m.pose.pose.orientation) for m in ms] + [e[2] for e in extra], float).reshape(-1, 4)
        nan3 = [[math.nan] * 3] * len(extra)
        vb = np.array([_xyz(m.twist.twist.linear) for m in ms] + nan3, float).reshape(-1, 3)
        wb = np.array([_xyz(m.twist.twist.angular) for m in ms] + nan3, float).reshape(-1, 3)
        order = np.argsort(np.asarray(stamps, dtype=np.int64), kind="stable")
        p, q, vb, wb = p[order], q[order], vb[order], wb[order]
        ok = np.all(np.isfinite(q), axis=1) & (np.linalg.norm(np.nan_to_num(q), axis=1) > 0)
        r = np.full((len(stamps), 3, 3), np.nan)
        if ok.any():
            r[ok] = quat_to_matrix(q[ok])
        v = np.einsum("nij,nj->ni", r, vb)  # the twist is in the body frame: back to the world
        w = np.einsum("nij,nj->ni", r, wb)
        return TruthStream(name, self.sec(np.asarray(stamps, dtype=np.int64)[order]), p, q, v, w)

    def statuses(self, c: Any) -> dict[str, list]:
        out: dict[str, list] = {}
        for m in self.msgs(c):
            t = self.s(_ns(m.header.stamp))
            for st in m.status:
                kv = {k.key: k.value for k in st.values}
                out.setdefault(st.name, []).append((t, VehicleStatus(
                    st.name, LinkState(kv["link"]), kv["armed"] == "true", kv["in_air"] == "true", kv["mode"],
                    float(kv["mocap_age_s"]), kv["healthy"] == "true")))
        return out


def decode(root: Path, conns: dict, store: Typestore, custom: dict[str, str], complete: bool,
           skip_unknown: bool, skipped: dict[str, str]) -> Bag:
    """The :class:`Bag` of topics ``conns`` (topic -> ``hil.record.reader.Conn``)."""
    d = _Decoder(root, conns, store, skip_unknown, skipped)
    info = d.info()
    end = None
    mocap: dict[str, MocapStream] = {}
    setpoints: dict[str, SetpointStream] = {}
    statuses: dict[str, list] = {}
    psg: list[PsgDecision] = []
    plans: list[PlannedTrajectory] = []
    safety: list[tuple[SafetyEvent, str]] = []
    infeasible: list[InfeasibleEvent] = []
    truth: dict[str, TruthStream] = {}
    contacts: list[Contact] = []
    vicon: dict[str, list] = {}
    seen, truth_tf = d.tf()
    odom: dict[str, Any] = {}
    for t, c in conns.items():
        if t in skipped or t in (M.TOPIC_INFO, M.TOPIC_TF) or t in _VIEWER_ONLY:
            continue
        vm, pv, tm = _VICON_RE.match(t), _PER_VEHICLE.match(t), _TRUTH.match(t)
        if vm:
            if d.need(c, M.T_TF, M.T_POSE):
                vicon.setdefault(vm.group(1), []).append((vm.group(2), c))
        elif pv and pv.group(2) == "plan":
            d.need(c, M.T_PATH)  # for viewers: the plan is read from /<name>/plan/trajectory
        elif pv and d.need(c, M.T_TRAJ):
            if pv.group(2) == "setpoint":
                setpoints[pv.group(1)] = d.setpoints(c, pv.group(1))
            else:
                plans += d.plans(c, pv.group(1))
        elif t == M.TOPIC_SETPOINTS and d.need(c, M.T_TRAJ):
            setpoints.update(d.merged_setpoints(c))
        elif tm and d.need(c, M.T_ODOM):
            odom[tm.group(1)] = c
        elif t == M.TOPIC_END and d.need(c, M.T_RUN_END):
            if c.raws:
                m = d.msgs(c)[-1]
                end = RunEnd(d.s(_ns(m.header.stamp)), m.outcome, m.detail)
        elif t == M.TOPIC_DIAG and d.need(c, M.T_DIAG):
            statuses = d.statuses(c)
        elif t == M.TOPIC_PSG and d.need(c, M.T_PSG):
            psg += [PsgDecision(d.s(_ns(m.header.stamp)), int(m.iteration), float(m.hellinger_distance),
                                tuple(m.vehicles), np.asarray(m.current_bins, dtype=np.int64),
                                np.asarray(m.target_bins, dtype=np.int64), np.asarray(m.xi, dtype=float))
                    for m in d.msgs(c)]
        elif t == M.TOPIC_SAFETY and d.need(c, M.T_SAFETY):
            for m in d.msgs(c):
                try:
                    data = json.loads(m.data_json) if m.data_json else {}
                except json.JSONDecodeError:
                    data = {"raw": m.data_json}
                safety.append((SafetyEvent(d.s(_ns(m.header.stamp)), m.vehicle, m.kind, m.detail, data), m.source))
        elif t == M.TOPIC_INFEASIBLE and d.need(c, M.T_INFEASIBLE):
            infeasible += [InfeasibleEvent(d.s(_ns(m.header.stamp)), m.vehicle, m.stage, m.reason, m.detail,
                                           int(m.iteration)) for m in d.msgs(c)]
        elif t == M.TOPIC_CONTACTS and d.need(c, M.T_CONTACT):
            contacts += [Contact(d.s(_ns(m.header.stamp)), m.body_a, m.body_b, tuple(_xyz(m.position)),
                                 float(m.normal_force)) for m in d.msgs(c)]
        else:
            skipped.setdefault(t, f"not a topic this project reads (type {c.msgtype})")
    for subject, segs in vicon.items():
        for segment, c in segs:
            name = subject if len(segs) == 1 else f"{subject}_{segment}"
            mocap[name] = d.mocap(c, name, seen.get(name, {}))
    for name in list(odom) + [n for n in truth_tf if n not in odom]:
        truth[name] = d.truth(name, odom.get(name), truth_tf.get(name, []))
    psg.sort(key=lambda x: (x.time, x.iteration))
    plans.sort(key=lambda p: p.time)
    safety.sort(key=lambda es: es[0].time)
    infeasible.sort(key=lambda e: e.time)
    if info is not None:  # the run's vehicle order
        order = {n: i for i, n in enumerate(info.vehicles)}
        mocap = dict(sorted(mocap.items(), key=lambda kv: order.get(kv[0], len(order))))
    return Bag(root, info, end, mocap, setpoints, statuses, psg, plans, [e for e, _ in safety], infeasible,
               truth, contacts, custom, {c.topic: c.msgtype for c in conns.values()},
               {c.topic: len(c.raws) for c in conns.values()}, skipped, d.origin, complete, [s for _, s in safety])
