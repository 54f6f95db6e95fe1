"""Benchmark of hil.record.bag: messages per second written and read, and the recording's cost in a run.

Workload: 4 bodies at 100 Hz motion capture plus setpoints to the 4 vehicles at 50 Hz, for 60 s
of flight (24,000 vicon_bridge TransformStamped, 6,000 /tf TFMessage and 12,000
MultiDOFJointTrajectory setpoints). Baselines, measured in the same run on the same messages: the
plain rosbags path a user would write (new typestore message objects per message,
``serialize_cdr``, ``Writer.write``; reading with ``AnyReader`` and ``deserialize_cdr`` per message).

Recording cost: the ideal backend (``hil.backends.ideal.IdealFleet``, 10 ms lockstep, 100 Hz
mocap) flown by a closed loop at 50 Hz for 60 s, with and without a :class:`BagRecorder` (mocap,
setpoints, truth, statuses every 0.5 s). That loop does no planning, so the fraction is an upper
bound for a real run, whose guidance (MPC-SCP) costs far more per tick. With ``--run
EXPERIMENT``, the same on a real run of the project's run loop (``--backend sim``: PyBullet, the
default; or ``ideal``), the recorder made and used as ``hil.run.execute`` does. The share is the
CPU time spent in the recorder's calls and its flusher thread over the run's CPU time (the
machine is shared: wall times are also printed, CPU times are the robust figure).

    python bench/bag.py [--repeats 3] [--run c_psg_mpc_quadrants [--backend sim|ideal]]

Prints medians over ``--repeats``.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.record.bag import BagRecorder, read_bag  # noqa: E402
from hil.backends.ideal import IdealConfig, IdealFleet  # noqa: E402
from hil.interface import PoseSnapshot, SetpointBatch  # noqa: E402

NAMES = ("cf1", "cf2", "cf3", "cf4")
SECONDS = 60.0


def workload(seconds: float = SECONDS):
    """Per 10 ms tick: a snapshot of 4 new samples; every other tick, a setpoint batch."""
    rng = np.random.default_rng(0)
    n = len(NAMES)
    ticks = int(round(seconds * 100))
    pos = np.cumsum(rng.normal(scale=0.01, size=(ticks, n, 3)), axis=0)
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    out = []
    for k in range(ticks):
        t = k * 0.01
        snap = PoseSnapshot(pos[k], quat, np.full(n, t), np.full(n, t + 0.004), np.ones(n, bool))
        batch = SetpointBatch.hold(pos[k] + 0.1) if k % 2 == 0 else None
        out.append((t, snap, batch))
    return out


def write_ours(path: Path, work) -> int:
    with BagRecorder(path, NAMES, seed=1, backend="bench", handle_signals=False,
                     project_version="bench") as rec:
        for t, snap, batch in work:
            rec.record_mocap(snap)
            if batch is not None:
                rec.record_setpoints(t, NAMES, batch)
        return rec.message_count


def write_baseline(path: Path, work) -> int:
    """Plain rosbags: new message objects per message, serialize_cdr, Writer.write."""
    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin

    from hil.record.bag import make_typestore

    store = make_typestore()
    ty = store.types
    T, TF, S = "geometry_msgs/msg/TransformStamped", "tf2_msgs/msg/TFMessage", "trajectory_msgs/msg/MultiDOFJointTrajectory"
    count = 0
    w = Writer(path, version=8, storage_plugin=StoragePlugin.MCAP)
    w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)

    def header(ns: int):
        return ty["std_msgs/msg/Header"](
            stamp=ty["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9), frame_id="world")

    def vec(v, kind="Vector3"):
        return ty[f"geometry_msgs/msg/{kind}"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def transform(p, q):
        return ty["geometry_msgs/msg/Transform"](translation=vec(p), rotation=ty["geometry_msgs/msg/Quaternion"](
            x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))

    with w:
        vicon = {n: w.add_connection(f"/vicon/{n}/{n}", T, typestore=store) for n in NAMES}
        tf = w.add_connection("/tf", TF, typestore=store)
        sp = {n: w.add_connection(f"/{n}/setpoint", S, typestore=store) for n in NAMES}
        for t, snap, batch in work:
            tfs = []
            for i, n in enumerate(NAMES):
                ns = int(round(snap.capture_times[i] * 1e9))
                p, q = snap.positions[i], snap.quaternions[i]
                msg = ty[T](header=header(ns), child_frame_id=f"vicon/{n}/{n}", transform=transform(p, q))
                w.write(vicon[n], int(round(snap.arrival_times[i] * 1e9)), store.serialize_cdr(msg, T))
                tfs.append(ty[T](header=header(ns), child_frame_id=n, transform=transform(p, q)))
            w.write(tf, int(round(t * 1e9)), store.serialize_cdr(ty[TF](transforms=tfs), TF))
            count += len(NAMES) + 1
            if batch is not None:
                ns = int(round(t * 1e9))
                for i, n in enumerate(NAMES):
                    yaw = float(batch.yaws[i])
                    zero = (0.0, 0.0, 0.0)
                    point = ty["trajectory_msgs/msg/MultiDOFJointTrajectoryPoint"](
                        transforms=[transform(batch.positions[i], (0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)))],
                        velocities=[ty["geometry_msgs/msg/Twist"](linear=vec(batch.velocities[i]), angular=vec(zero))],
                        accelerations=[ty["geometry_msgs/msg/Twist"](linear=vec(batch.accelerations[i]),
                                                                     angular=vec(zero))],
                        time_from_start=ty["builtin_interfaces/msg/Duration"](sec=0, nanosec=0))
                    msg = ty[S](header=header(ns), joint_names=[n], points=[point])
                    w.write(sp[n], ns, store.serialize_cdr(msg, S))
                    count += 1
    return count


def read_ours(path: Path) -> int:
    bag = read_bag(path)
    return bag.message_count


def read_baseline(path: Path) -> int:
    """rosbags AnyReader, deserialize_cdr per message, values gathered into numpy."""
    from rosbags.highlevel import AnyReader

    count = 0
    rows: dict[str, list] = {}
    with AnyReader([path]) as reader:
        for conn, ts, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.msgtype.endswith("TransformStamped"):
                tr = msg.transform
                rows.setdefault(conn.topic, []).append((tr.translation.x, tr.translation.y, tr.translation.z))
            count += 1
    _ = {k: np.array(v) for k, v in rows.items()}
    return count


def fly(path: Path | None, seconds: float = SECONDS) -> tuple[float, float]:
    """The representative loop; returns (CPU s of the main thread, CPU s inside the recorder)."""
    start = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=float)
    goals = start + np.array([0.5, 0.5, 1.0])
    fleet = IdealFleet(NAMES, start, IdealConfig(dt=0.01, mocap_rate_hz=100.0, mocap_latency_s=0.01))
    clock = fleet.clock
    rec = (BagRecorder(path, NAMES, seed=1, backend="ideal", simulated=True, clock=clock,
                       clock_step_s=0.01, handle_signals=False, project_version="bench")
           if path is not None else None)
    inside = 0.0
    wall = time.thread_time()
    clock.sleep(0.05)
    fleet.arm()
    fleet.takeoff(1.0)
    k = 0
    while clock.now() < seconds:
        t = clock.now()
        snap = fleet.poses()
        if rec is not None:
            w0 = time.thread_time()
            rec.record_mocap(snap)
            inside += time.thread_time() - w0
        if k % 2 == 0:
            step = goals - snap.positions
            step *= np.minimum(1.0, 0.3 / np.maximum(np.linalg.norm(step, axis=1, keepdims=True), 1e-9))
            batch = SetpointBatch(snap.positions + step, step, np.zeros_like(step), np.zeros(4))
            fleet.send_setpoints(batch)
            if rec is not None:
                w0 = time.thread_time()
                rec.record_setpoints(t, NAMES, batch)
                rec.record_truth(t, NAMES, fleet._model.p, fleet._model.quaternions())
                if k % 50 == 0:
                    rec.record_status(t, fleet.status())
                inside += time.thread_time() - w0
        k += 1
        clock.sleep_until(0.05 + k * 0.01)
    if rec is not None:
        w0 = time.thread_time()
        rec.close()
        inside += time.thread_time() - w0
    return time.thread_time() - wall, inside


@dataclass
class RunCost:
    """One real run with and without the bag: wall and CPU seconds, and the recorder's CPU."""

    wall_plain: float
    wall_bag: float
    cpu_plain: float
    cpu_bag: float
    cpu_inside: float  # in the recorder's calls (main thread) and its flusher thread
    wall_inside: float
    messages: int
    size: int  # bytes of the bag


def run_experiment_cost(name: str, backend: str, tmp: Path) -> RunCost:
    """A real run of the run loop on ``backend`` without and with the bag, the recorder made
    and used as ``hil.run.execute`` does."""
    from hil.backends import make_backend
    from hil.record.scene import scene_of
    from hil.run.config import load_experiment
    from hil.run.loop import run_experiment

    exp = load_experiment(name)
    results = []
    for with_bag in (False, True):
        be = make_backend(exp, backend)
        try:
            rec = None
            fleet = be.fleet
            if with_bag:
                rec = _TimedRecorder(BagRecorder(tmp / f"run-{time.monotonic_ns()}", be.fleet.names,
                                                 experiment_name=exp.name, experiment_text=exp.text,
                                                 seed=exp.seed, backend=backend, simulated=True,
                                                 clock=be.fleet.clock, clock_step_s=be.fleet.clock.dt,
                                                 handle_signals=False, scene=scene_of(exp)))
                fleet = rec.watch(be.fleet, arrivals=be.mocap_arrivals)
            w0, c0 = time.perf_counter(), time.process_time()
            run_experiment(exp, fleet, truth=be.truth, recorder=rec)
            flusher = 0.0
            if rec is not None:
                flusher = _flusher_cpu(rec)  # before close() ends the thread
                rec.close()
            results.append((time.perf_counter() - w0, time.process_time() - c0,
                            (rec.cpu + flusher) if rec is not None else 0.0,
                            rec.inside if rec is not None else 0.0, rec.message_count if rec is not None else 0,
                            sum(f.stat().st_size for f in rec.path.iterdir()) if rec is not None else 0))
        finally:
            be.fleet.close()
            be.close()
    (wp, cp, _, _, _, _), (wb, cb, ci, wi, n, size) = results
    return RunCost(wp, wb, cp, cb, ci, wi, n, size)


def _flusher_cpu(rec) -> float:
    """CPU seconds of the recorder's flusher thread so far (its flushes when no record came for
    an interval, and its fsyncs); the flushes made inside record calls are in those calls' time."""
    for th in threading.enumerate():
        if th.name == f"bag flusher {rec.path.name}" and th.ident is not None:
            return time.clock_gettime(time.pthread_getcpuclockid(th.ident))
    return 0.0


class _TimedRecorder:
    """A BagRecorder whose record_* methods and close() add up the wall and CPU (thread) time
    spent in them, whoever calls them (the run loop, or the fleet wrapper of ``watch``)."""

    def __init__(self, rec: BagRecorder) -> None:
        self._rec = rec
        self.inside = 0.0
        self.cpu = 0.0
        for name in [n for n in dir(rec) if n.startswith("record_")] + ["note_read", "close"]:
            setattr(rec, name, self._timed(getattr(rec, name)))

    def _timed(self, method):
        def timed(*args, **kwargs):
            w0, c0 = time.perf_counter(), time.thread_time()
            try:
                return method(*args, **kwargs)
            finally:
                self.inside += time.perf_counter() - w0
                self.cpu += time.thread_time() - c0

        return timed

    def __getattr__(self, name: str):
        return getattr(self._rec, name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--run", help="also measure on a real run of this experiment")
    ap.add_argument("--backend", default="sim", choices=("sim", "ideal"), help="backend of --run")
    ap.add_argument("--run-only", action="store_true", help="with --run: only the real run's cost")
    args = ap.parse_args()
    work = workload()
    tmp = Path(tempfile.mkdtemp(prefix="bench-bag-"))
    try:
        res: dict[str, list[float]] = {k: [] for k in ("w_ours", "w_base", "r_ours", "r_base", "t_ours", "t_base",
                                                       "loop_plain", "loop_bag", "inside", "size")}
        counts = {}
        for r in range(0 if args.run and args.run_only else args.repeats):
            for key, fn in (("w_ours", write_ours), ("w_base", write_baseline)):
                p = tmp / f"{key}{r}"
                w0 = time.process_time()
                counts[key] = fn(p, work)
                dt = time.process_time() - w0
                res[key].append(counts[key] / dt)
                res["t" + key[1:]].append(dt)
                if key == "w_ours":
                    res["size"].append(sum(f.stat().st_size for f in p.iterdir()))
            for key, fn in (("r_ours", read_ours), ("r_base", read_baseline)):
                w0 = time.process_time()
                n = fn(tmp / f"w_ours{r}")
                res[key].append(n / (time.process_time() - w0))
            plain, _ = fly(None)
            with_bag, inside = fly(tmp / f"loop{r}")
            res["loop_plain"].append(plain)
            res["loop_bag"].append(with_bag)
            res["inside"].append(inside)
        med = {k: statistics.median(v) for k, v in res.items() if v}
        if med:
            print(f"workload: 4 bodies x 100 Hz mocap + setpoints to 4 vehicles at 50 Hz, {SECONDS:.0f} s: "
                  f"{counts['w_ours']} messages here (one /setpoints per tick), {counts['w_base']} in the baseline "
                  f"(a setpoint topic per vehicle)")
            print(f"write  the workload in {med['t_ours']:.2f} s CPU, baseline (plain rosbags) {med['t_base']:.2f} s: "
                  f"{med['t_base'] / med['t_ours']:.2f}x faster (CPU of the process, flusher thread included)")
            print(f"write  hil.record.bag  {med['w_ours']:10.0f} msg/s   baseline (plain rosbags) {med['w_base']:10.0f} msg/s"
                  f"   ratio {med['w_ours'] / med['w_base']:.2f}x")
            print(f"read   hil.record.bag  {med['r_ours']:10.0f} msg/s   baseline (AnyReader)     {med['r_base']:10.0f} msg/s"
                  f"   ratio {med['r_ours'] / med['r_base']:.2f}x")
            print(f"bag size {med['size'] / 1e6:.2f} MB ({med['size'] / counts['w_ours']:.1f} B/msg, zstd chunks)")
            frac_diff = (med["loop_bag"] - med["loop_plain"]) / med["loop_bag"]
            frac_in = med["inside"] / med["loop_bag"]
            print(f"representative loop (ideal backend, 60 s, no planning): {med['loop_plain']:.2f} s CPU without bag, "
                  f"{med['loop_bag']:.2f} s with; recording = {100 * frac_in:.1f} % of the run's CPU "
                  f"(inside recorder calls; {100 * frac_diff:.1f} % by difference), "
                  f"sim speed {SECONDS / med['loop_bag']:.0f}x real time")
        if args.run:
            runs = [run_experiment_cost(args.run, args.backend, tmp) for _ in range(args.repeats)]

            def m(key):
                return statistics.median(getattr(r, key) for r in runs)

            shares = [100 * r.cpu_inside / r.cpu_bag for r in runs]
            print(f"real run {args.run} ({args.backend} backend, {runs[0].messages} messages, bag "
                  f"{runs[0].size / 1e6:.2f} MB), per repeat: "
                  f"recording {', '.join(f'{x:.2f} %' for x in shares)} of the run's CPU")
            print(f"real run: CPU {m('cpu_plain'):.2f} s without bag, {m('cpu_bag'):.2f} s with; in the recorder "
                  f"{m('cpu_inside'):.3f} s CPU; recording = {statistics.median(shares):.2f} % of the run's CPU "
                  f"(median; {100 * (m('cpu_bag') - m('cpu_plain')) / m('cpu_bag'):.1f} % by difference); "
                  f"{runs[0].messages / m('cpu_inside'):.0f} msg per CPU s")
            print(f"real run: wall {m('wall_plain'):.2f} s without bag, {m('wall_bag'):.2f} s with; "
                  f"{100 * m('wall_inside') / m('wall_bag'):.2f} % of the wall time inside recorder calls")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
