"""hil.record.bag: a flight of the ideal backend recorded, read back by read_bag and by the independent
``mcap`` + ``mcap_ros2`` reader; runs killed with SIGTERM, SIGINT and SIGKILL; broken files.

The flight: four point-mass vehicles (``hil.ideal.IdealFleet``, lockstep 10 ms, 100 Hz motion
capture with 20 ms latency) take off and fly a closed-loop law toward goals (one goal outside
the geofence, so the backend clips it and reports ``geofence_clip`` events); every tick's
motion capture, setpoints, truth, statuses, PSG-like decisions from a seeded Generator and
plans are recorded, and kept in memory to compare with what comes back.

Run as ``python tests/test_bag.py child BAG SECONDS`` it is the recording process the kill
tests signal: it flies paced to the wall clock and prints ``tick <k> <t>`` as it goes.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from hil.record.bag import (  # noqa: E402
    BAG_VERSION,
    BagError,
    BagRecorder,
    Contact,
    InfeasibleEvent,
    MocapSamples,
    make_typestore,
    on_ns_grid,
    read_bag,
)
from hil.backends.ideal import IdealConfig, IdealFleet  # noqa: E402
from hil.record.scene import scene_of  # noqa: E402
from hil.interface import PoseSnapshot, SafetyEvent, SetpointBatch  # noqa: E402
from hil.backends.safety import GeofenceConfig  # noqa: E402

NAMES = ("cf1", "cf2", "cf3", "cf4")
START = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]])
GOALS = np.array([[1.5, 1.5, 1.2], [-1.0, 0.5, 1.0], [0.5, -1.5, 1.4], [3.5, 1.0, 1.0]])  # cf4: outside
EXPERIMENT = '# a unit-test flight\nname = "unit"\nseed = 11\n[vehicles]\ncount = 4\n'
SEED = 11
DT = 0.01


@dataclass
class Flown:
    """Everything the flight handed to the recorder, to compare with what comes back."""

    mocap: dict = field(default_factory=lambda: {n: [] for n in NAMES})  # (tc, ta, p(3), q(4))
    setpoints: dict = field(default_factory=lambda: {n: [] for n in NAMES})  # (t, 10 values)
    truth: dict = field(default_factory=lambda: {n: [] for n in NAMES})  # (t, p, q)
    psg: list = field(default_factory=list)
    plans: list = field(default_factory=list)
    safety: list = field(default_factory=list)
    infeasible: list = field(default_factory=list)
    statuses: dict = field(default_factory=lambda: {n: [] for n in NAMES})
    contacts: list = field(default_factory=list)
    ticks: int = 0


def controller(snap: PoseSnapshot, t: float) -> SetpointBatch:
    """A closed-loop law on the measured poses: a step toward the goal, capped at 0.3 m."""
    p = np.where(snap.valid[:, None], snap.positions, START)
    step = GOALS - p
    norm = np.linalg.norm(step, axis=1, keepdims=True)
    step = step * np.minimum(1.0, 0.3 / np.maximum(norm, 1e-9))
    vel = step * 0.8
    yaw = 0.1 * np.sin(t + np.arange(len(NAMES)))
    return SetpointBatch(p + step, vel, np.zeros_like(vel), yaw)


def fly(path: Path, seconds: float, pace: float = 0.0, on_tick=None, **rec_kwargs) -> Flown:
    """Fly and record for ``seconds`` of simulated time (``pace`` s of wall time per tick)."""
    fleet = IdealFleet(NAMES, START, IdealConfig(dt=DT, mocap_rate_hz=100.0, mocap_latency_s=0.02,
                                                 geofence=GeofenceConfig(lo=(-3, -3, 0), hi=(3, 3, 3))))
    model = fleet._model  # the backend's true state (what hil.ideal_backend.IdealTruth reads)
    rng = np.random.default_rng(SEED)
    flown = Flown()
    clock = fleet.clock
    kwargs = dict(experiment_name="unit", experiment_text=EXPERIMENT, seed=SEED, backend="ideal",
                  simulated=True, clock=clock, clock_step_s=DT)
    kwargs.update(rec_kwargs)
    with BagRecorder(path, NAMES, **kwargs) as rec:
        def read() -> PoseSnapshot:
            raw = fleet.poses()  # its times on the bag's ns grid, as BagRecorder.watch hands them out
            snap = PoseSnapshot(raw.positions, raw.quaternions, on_ns_grid(raw.capture_times),
                                on_ns_grid(raw.arrival_times), raw.valid)
            for i, n in enumerate(NAMES):
                if snap.valid[i] and (not flown.mocap[n] or flown.mocap[n][-1][0] != snap.capture_times[i]):
                    flown.mocap[n].append((snap.capture_times[i], snap.arrival_times[i],
                                           snap.positions[i].copy(), snap.quaternions[i].copy()))
            rec.record_mocap(snap)
            for ev in fleet.events():
                flown.safety.append(ev)
                rec.record_event(ev)
            return snap

        read()
        clock.sleep(0.05)
        read()
        fleet.arm()
        fleet.takeoff(1.0)
        contact = Contact(clock.now(), "cf1", "floor", (0.0, 0.0, 0.0), 2.5)
        rec.record_contacts([contact])
        flown.contacts.append(contact)
        k = 0
        t0 = clock.now()
        while clock.now() < seconds - 1e-9:
            t = clock.now()
            snap = read()
            if k % 2 == 0:  # setpoints at 50 Hz
                batch = controller(snap, t)
                if k % 20 == 0:  # now and then cf3's row is masked out (not sent)
                    batch = SetpointBatch(batch.positions, batch.velocities, batch.accelerations,
                                          batch.yaws, np.array([True, True, False, True]))
                fleet.send_setpoints(batch)
                rec.record_setpoints(t, NAMES, batch)
                vals = np.hstack([batch.positions, batch.velocities, batch.accelerations, batch.yaws[:, None]])
                for i, n in enumerate(NAMES):
                    if batch.mask is None or batch.mask[i]:
                        flown.setpoints[n].append((t, vals[i].copy()))
                tp, tq = model.p.copy(), model.quaternions()
                rec.record_truth(t, NAMES, tp, tq)
                for i, n in enumerate(NAMES):
                    flown.truth[n].append((t, tp[i].copy(), tq[i].copy()))
            if k % 25 == 0:
                st = fleet.status()
                rec.record_status(t, st)
                for s in st:
                    flown.statuses[s.name].append((t, s))
            if k % 50 == 0:  # a PSG-like decision from the seeded Generator, and plans
                cur = np.floor(snap.positions[:, 0] / 0.5).astype(int) + 4 * np.floor(snap.positions[:, 1] / 0.5).astype(int)
                tgt = rng.integers(-1, 16, size=len(NAMES))
                xi = rng.random(len(NAMES))
                h = float(rng.random())
                rec.record_psg(t, k // 50, h, cur, tgt, xi=xi)
                flown.psg.append((t, k // 50, h, cur.copy(), tgt.copy(), xi.copy()))
                for i, n in enumerate(NAMES):
                    kk = 5 + i
                    tr = SimpleNamespace(times=t + 0.1 * np.arange(kk), positions=rng.normal(size=(kk, 3)),
                                         velocities=rng.normal(size=(kk, 3)), accelerations=rng.normal(size=(kk, 3)))
                    rec.record_plan(t, n, tr)
                    flown.plans.append((t, n, tr))
            if k % 100 == 50:
                ev = InfeasibleEvent(t, NAMES[k // 100 % 4], "scp", "qp_infeasible", f"tick {k}", k // 100)
                rec.record_event(ev)
                flown.infeasible.append(ev)
            k += 1
            flown.ticks = k
            if on_tick is not None:
                on_tick(k, t)
            if pace:
                time.sleep(pace)
            clock.sleep_until(t0 + k * DT)
    return flown


# --- helpers -------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "flight"
    flown = fly(path, 6.0)
    return path, flown


def _check_prefix(bag, flown: Flown, upto: float) -> int:
    """Every message of ``flown`` up to ``upto`` s is in ``bag``, equal; returns how many mocap."""
    total = 0
    for n in NAMES:
        want = [m for m in flown.mocap[n] if m[1] <= upto + 1e-9]
        got = bag.mocap[n]
        assert len(got.arrival_times) >= len(want)
        m = len(want)
        # exactly the floats the run saw (on the ns grid: the stamps give them back exactly)
        np.testing.assert_array_equal(got.capture_times[:m], [w[0] for w in want])
        np.testing.assert_array_equal(got.arrival_times[:m], [w[1] for w in want])
        np.testing.assert_array_equal(got.positions[:m], np.array([w[2] for w in want]))
        np.testing.assert_array_equal(got.quaternions[:m], np.array([w[3] for w in want]))
        total += m
    return total


# --- round trip ------------------------------------------------------------------------------------

def test_round_trip_every_message_equal(flight):
    path, flown = flight
    bag = read_bag(path)
    assert bag.complete and bag.end is not None and bag.end.outcome == "completed"
    info = bag.info
    assert info.experiment_file == EXPERIMENT and info.seed == SEED and info.vehicles == NAMES
    assert info.simulated and info.backend == "ideal" and info.clock_step_s == DT
    assert info.project_version.startswith("fft-replica ")
    assert info.time_origin_ns == 0 and info.start_time == 0.0
    # motion capture: every sample the fleet delivered, once, exactly (times to the ns)
    n_mocap = _check_prefix(bag, flown, np.inf)
    assert all(len(bag.mocap[n].arrival_times) == len(flown.mocap[n]) for n in NAMES)
    assert n_mocap > 4 * 100 * 5.5  # 100 Hz for ~6 s, four vehicles
    assert all(bag.mocap[n].frame_id == "world" and bag.mocap[n].child_frame_id == f"vicon/{n}/{n}"
               for n in NAMES)
    lat = bag.mocap["cf2"].arrival_times - bag.mocap["cf2"].capture_times
    np.testing.assert_allclose(lat, 0.02, atol=1e-9)  # capture stamp vs arrival log time
    for n in NAMES:
        sp = bag.setpoints[n]
        want = flown.setpoints[n]
        assert len(sp.times) == len(want)
        np.testing.assert_allclose(sp.times, [w[0] for w in want], rtol=0, atol=5e-10)
        vals = np.array([w[1] for w in want])
        np.testing.assert_array_equal(np.hstack([sp.positions, sp.velocities, sp.accelerations]), vals[:, :9])
        np.testing.assert_allclose(sp.yaws, vals[:, 9], rtol=0, atol=1e-15)  # through the quaternion
        tr = bag.truth[n]
        np.testing.assert_array_equal(tr.positions, np.array([w[1] for w in flown.truth[n]]))
        np.testing.assert_array_equal(tr.quaternions, np.array([w[2] for w in flown.truth[n]]))
        assert np.isnan(tr.velocities).all()  # not given: logged as not known
        assert [s for _, s in bag.statuses[n]] == [s for _, s in flown.statuses[n]]
    assert len(bag.setpoints["cf3"].times) < len(bag.setpoints["cf1"].times)  # masked rows not sent
    assert len(bag.psg) == len(flown.psg) > 5
    for d, (t, it, h, cur, tgt, xi) in zip(bag.psg, flown.psg):
        assert d.iteration == it and d.hellinger_distance == h and d.vehicles == NAMES
        assert abs(d.time - t) < 5e-10
        np.testing.assert_array_equal(d.current_bins, cur)
        np.testing.assert_array_equal(d.target_bins, tgt)
        np.testing.assert_array_equal(d.xi, xi)
    assert (np.concatenate([d.target_bins for d in bag.psg]) == -1).any()  # outside the grid kept
    assert len(bag.plans) == len(flown.plans)
    for p, (t, n, tr) in zip(sorted(bag.plans, key=lambda p: (p.time, p.vehicle)), flown.plans):
        assert p.vehicle == n
        np.testing.assert_allclose(p.times, tr.times, rtol=0, atol=5e-10)  # knots to the ns
        for a in ("positions", "velocities", "accelerations"):
            np.testing.assert_array_equal(getattr(p, a), getattr(tr, a))
    clips = [e for e in flown.safety if e.kind == "geofence_clip"]
    assert clips and clips[0].vehicle == "cf4"  # the backend's own events, as it reported them
    assert [(e.vehicle, e.kind, e.detail, e.data) for e in bag.safety_events] == \
        [(e.vehicle, e.kind, e.detail, e.data) for e in flown.safety]
    np.testing.assert_allclose([e.time for e in bag.safety_events], [e.time for e in flown.safety], atol=5e-10)
    ns = lambda evs: [dataclasses.replace(e, time=round(e.time, 9)) for e in evs]  # noqa: E731  (times to the ns)
    assert ns(bag.infeasible_events) == ns(flown.infeasible)
    assert ns(bag.contacts) == ns(flown.contacts)
    assert bag.skipped == {}
    # metadata.yaml: bag version 8, MCAP, and the run's metadata in custom_data
    from ruamel.yaml import YAML

    meta = YAML(typ="safe").load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == BAG_VERSION == 8 and meta["storage_identifier"] == "mcap"
    assert meta["custom_data"]["fft.experiment_file"] == EXPERIMENT
    assert meta["custom_data"]["fft.seed"] == str(SEED)
    assert meta["message_count"] == bag.message_count


def test_second_reader_mcap_ros2_decodes_every_message(flight):
    """The ``mcap`` package with its ROS 2 decoder, knowing nothing of this project, decodes
    every message of the bag (custom types from the definitions stored in it) to the same values."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path, flown = flight
    bag = read_bag(path)
    seen: dict[str, list] = {}
    with open(path / "flight.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        for schema in summary.schemas.values():
            assert schema.encoding == "ros2msg"
            if schema.name.startswith("fft_msgs/"):
                assert b"#" in schema.data  # our .msg text, with its comments
        compressions = {c.compression for c in summary.chunk_indexes}
        assert compressions == {"zstd"}
        for schema, channel, message, msg in reader.iter_decoded_messages(log_time_order=True):
            seen.setdefault(channel.topic, []).append((message.log_time, msg))
    assert {t: len(v) for t, v in seen.items()} == {t: c for t, c in bag.counts.items() if c}
    assert sum(len(v) for v in seen.values()) == bag.message_count
    for n in NAMES:
        msgs = seen[f"/vicon/{n}/{n}"]
        got = np.array([[m.transform.translation.x, m.transform.translation.y, m.transform.translation.z,
                         m.transform.rotation.x, m.transform.rotation.y, m.transform.rotation.z,
                         m.transform.rotation.w] for _, m in msgs])
        np.testing.assert_array_equal(got, np.array([np.r_[w[2], w[3]] for w in flown.mocap[n]]))
        stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in msgs])
        np.testing.assert_array_equal(stamps, np.rint(np.array([w[0] for w in flown.mocap[n]]) * 1e9))
        assert all(m.header.frame_id == "world" for _, m in msgs)
        # trajectory_msgs/MultiDOFJointTrajectory, one joint per vehicle sent
        sps = [(m.points[0], m.joint_names.index(n)) for _, m in seen["/setpoints"] if n in m.joint_names]
        got = np.array([[q.transforms[j].translation.x, q.transforms[j].translation.y, q.transforms[j].translation.z,
                         q.velocities[j].linear.x, q.velocities[j].linear.y, q.velocities[j].linear.z,
                         q.accelerations[j].linear.x, q.accelerations[j].linear.y, q.accelerations[j].linear.z]
                        for q, j in sps])
        np.testing.assert_array_equal(got, np.array([w[1][:9] for w in flown.setpoints[n]]))
        tru = [t for _, m in seen["/tf"] for t in m.transforms if t.child_frame_id == f"truth/{n}"]
        np.testing.assert_array_equal([[t.transform.translation.x, t.transform.translation.y,
                                        t.transform.translation.z] for t in tru], [w[1] for w in flown.truth[n]])
        assert f"/truth/{n}/odom" not in seen  # truth poses without velocities: on /tf only
        st = [s for _, m in seen["/diagnostics"] for s in m.status if s.name == n]
        assert [{kv.key: kv.value for kv in s.values}["mode"] for s in st] == [s.mode for _, s in flown.statuses[n]]
        assert [s.level for s in st] == [0 if s.healthy else 1 for _, s in flown.statuses[n]]
        tf = [t for _, m in seen["/tf"] for t in m.transforms if t.child_frame_id == n]  # tf2_msgs/TFMessage
        assert len(tf) == len(flown.mocap[n])
    psg = [m for _, m in seen["/guidance/psg"]]
    assert [(m.iteration, m.hellinger_distance, list(m.current_bins), list(m.target_bins), list(m.xi))
            for m in psg] == [(it, h, cur.tolist(), tgt.tolist(), xi.tolist()) for _, it, h, cur, tgt, xi in flown.psg]
    plans = [(n, m) for n in NAMES for _, m in seen[f"/{n}/plan"]]  # nav_msgs/Path
    assert sorted((n, m.header.stamp.sec, m.header.stamp.nanosec,
                   [[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in m.poses]) for n, m in plans) == \
        sorted((n, int(round(t * 1e9)) // 10**9, int(round(t * 1e9)) % 10**9, tr.positions.tolist())
               for t, n, tr in flown.plans)
    logs = [m for _, m in seen["/rosout"]]  # rcl_interfaces/Log: the events, readable
    assert len(logs) == len(flown.safety) + len(flown.infeasible)
    assert {m.level for m in logs if m.function == "geofence_clip"} == {30}
    inf = [m for _, m in seen["/events/infeasible"]]
    assert [(m.vehicle, m.stage, m.reason, m.detail, m.iteration) for m in inf] == \
        [(e.vehicle, e.stage, e.reason, e.detail, e.iteration) for e in flown.infeasible]
    saf = [m for _, m in seen["/events/safety"]]
    assert [(m.vehicle, m.kind) for m in saf] == [(e.vehicle, e.kind) for e in flown.safety]
    info = seen["/run/info"][0][1]
    assert info.experiment_file == EXPERIMENT and info.seed == SEED and list(info.vehicles) == list(NAMES)
    assert seen["/run/end"][0][1].outcome == "completed"
    c = seen["/truth/contacts"][0][1]
    assert (c.body_a, c.body_b, c.normal_force) == ("cf1", "floor", 2.5)


def test_written_as_the_run_goes(tmp_path):
    """While recording, the file on disk already holds every message up to the last flush,
    and the recorder keeps no more than one pending chunk in memory."""
    path = tmp_path / "live"
    seen = {}

    def on_tick(k, t):
        if k == 300:  # 3 s into the flight: flush and read the open bag from another reader
            rec = next(iter(_open_recorders()))
            rec.flush()
            bag = read_bag(path, recover=True)
            seen["complete"] = bag.complete
            seen["end"] = bag.end
            seen["last"] = min(bag.mocap[n].arrival_times[-1] for n in NAMES)
            seen["t"] = t

    flown = fly(path, 5.0, on_tick=on_tick)
    assert seen["complete"] is False and seen["end"] is None
    assert seen["last"] >= seen["t"] - 0.011  # everything up to the tick before
    bag = read_bag(path)
    assert _check_prefix(bag, flown, np.inf) == sum(len(v) for v in flown.mocap.values())


def test_memory_stays_flat_over_a_long_recording(tmp_path):
    """16,000 motion-capture messages (40 s of 4 bodies at 100 Hz, 1.6 MB of records): the
    memory the recorder holds after 10 s and at the end differ by less than 100 kB (the data
    is on disk, not gathered for the end). A full collection before each mark empties Python's
    free lists (tuples, floats, lists kept for reuse), which would count as held otherwise."""
    import gc
    import tracemalloc

    q = np.tile([0.0, 0.0, 0.0, 1.0], (4, 1))
    rng = np.random.default_rng(0)
    p = rng.normal(size=(4, 3))
    rec = BagRecorder(tmp_path / "long", NAMES, handle_signals=False, project_version="test",
                      flush_interval_s=0.2)
    tracemalloc.start()
    try:
        marks = []
        for k in range(4_000):
            t = k * 0.01
            rec.record_mocap(PoseSnapshot(p, q, np.full(4, t), np.full(4, t + 0.004), np.ones(4, bool)))
            if k in (999, 3_999):
                rec.flush()
                gc.collect()
                marks.append(tracemalloc.get_traced_memory()[0])
    finally:
        tracemalloc.stop()
        rec.close()
    assert marks[1] - marks[0] < 100_000, marks
    bag = read_bag(tmp_path / "long")
    assert all(len(bag.mocap[n].arrival_times) == 4_000 for n in NAMES)


def _open_recorders():
    from hil.record import recorder

    return list(recorder._OPEN)


# --- killed runs -----------------------------------------------------------------------------------

def _child(path: Path, seconds: float, flush_interval: float) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "child", str(path), str(seconds),
                             str(flush_interval)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=str(ROOT), env=env, start_new_session=True)


def _run_and_signal(path: Path, sig: int, seconds: float = 6.0, at: float = 3.0,
                    flush_interval: float = 1.0) -> tuple[float, int, str]:
    proc = _child(path, seconds, flush_interval)
    last = None
    try:
        for line in proc.stdout:
            if line.startswith("tick"):
                last = float(line.split()[2])
                if last >= at:
                    proc.send_signal(sig)
                    break
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = proc.stderr.read()
    assert last is not None and last >= at, f"child did not fly: {err[-2000:]}"
    return last, proc.returncode, err


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The same flight, uninterrupted, in this process (the flight is deterministic)."""
    return fly(tmp_path_factory.mktemp("ref") / "ref", 6.0)


def test_sigterm_halfway_leaves_a_closed_bag_with_the_first_half(tmp_path, reference):
    path = tmp_path / "term"
    last, code, err = _run_and_signal(path, signal.SIGTERM)
    assert code == 128 + signal.SIGTERM, err[-2000:]
    bag = read_bag(path)  # no recovery needed: the recorder closed it
    assert bag.complete and bag.end.outcome == "SIGTERM"
    n = _check_prefix(bag, reference, last)
    assert n > 4 * 100 * (last - 0.3)  # the first half, every sample of it
    end = max(bag.mocap[v].arrival_times[-1] for v in NAMES)
    assert last - 1e-3 <= end < 5.0  # and not the second half
    assert len(bag.psg) >= int(last / 0.5)
    for v in NAMES:  # and the mcap reader agrees on the count
        assert bag.counts[f"/vicon/{v}/{v}"] == len(bag.mocap[v].arrival_times)


def test_sigint_closes_the_bag_too(tmp_path, reference):
    path = tmp_path / "int"
    last, code, err = _run_and_signal(path, signal.SIGINT, at=1.0)
    bag = read_bag(path)
    assert bag.complete and bag.end.outcome == "SIGINT", err[-2000:]
    assert _check_prefix(bag, reference, last) > 4 * 100 * (last - 0.3)


def test_sigkill_loses_at_most_the_last_flush_interval(tmp_path, reference):
    """SIGKILL (or a power cut) cannot be caught: the bag has no footer, and recovery reads every
    chunk the flusher closed and handed to the disk, so at most the last flush interval is lost."""
    path = tmp_path / "kill"
    last, code, err = _run_and_signal(path, signal.SIGKILL, at=3.0, flush_interval=0.1)
    assert code == -signal.SIGKILL
    with pytest.raises(BagError, match="truncated or never closed"):
        read_bag(path)
    bag = read_bag(path, recover=True)
    assert not bag.complete and bag.end is None and bag.info.seed == SEED
    end = min(bag.mocap[v].arrival_times[-1] for v in NAMES)
    # the child flies 10 ms of sim per ~2 ms of wall: a 0.1 s flush interval is <= 0.6 s of sim
    assert end >= last - 1.0, err[-2000:]
    _check_prefix(bag, reference, end)


# --- a real run of experiment C ------------------------------------------------------------------

SHORT_C = ROOT / "data" / "bags" / "c_psg_mpc_short"


def _short_c_file(tmp_path: Path) -> Path:
    """Experiment C as the shipped sample bag flew it (2 PSG iterations), from the bag itself."""
    path = tmp_path / "c_psg_mpc_short.toml"
    path.write_text(read_bag(SHORT_C).info.experiment_file)
    return path


def _frozen(x):
    """A copy of ``x`` that the caller cannot change afterwards (arrays copied; immutable kept)."""
    if isinstance(x, np.ndarray):
        return x.copy()
    if dataclasses.is_dataclass(x) and not isinstance(x, type) and isinstance(x, (PoseSnapshot, SetpointBatch)):
        return dataclasses.replace(x, **{f.name: _frozen(getattr(x, f.name)) for f in dataclasses.fields(x)})
    return x


class _Tee:
    """Keeps a copy of every record_* call made to a BagRecorder, then makes it."""

    def __init__(self, rec: BagRecorder) -> None:
        self.rec = rec
        self.calls: list = []

    def __getattr__(self, name: str):
        attr = getattr(self.rec, name)
        if not name.startswith("record_"):
            return attr

        def call(*args, **kwargs):
            self.calls.append((name, tuple(_frozen(a) for a in args), kwargs))
            return attr(*args, **kwargs)

        return call


def test_round_trip_of_a_full_experiment_c_run(tmp_path):
    """Experiment C as shipped, flown by the project's run loop on the ideal backend: every
    message the loop recorded is read back equal."""
    from hil.run.loop import run_experiment
    from hil.run.config import load_experiment
    from hil.backends import make_backend

    exp = load_experiment("c_psg_mpc_quadrants")
    be = make_backend(exp, "ideal")
    rec = BagRecorder(tmp_path / "c", be.fleet.names, experiment_name=exp.name, experiment_text=exp.text,
                      seed=exp.seed, backend="ideal", simulated=True, clock=be.fleet.clock,
                      clock_step_s=be.fleet.clock.dt, handle_signals=False, scene=scene_of(exp))
    tee = _Tee(rec)
    watched = rec.watch(be.fleet)  # it records the poses the loop reads: the loop does not
    reads = []
    poses = watched.poses

    def read():
        reads.append(poses())
        return reads[-1]

    watched.poses = read
    with rec:
        result = run_experiment(exp, watched, truth=be.truth, recorder=tee)
    assert result.ended_by == "completed"
    bag = read_bag(tmp_path / "c")
    names = bag.names
    mocap = {n: [] for n in names}
    setpoints = {n: [] for n in names}
    truth = {n: [] for n in names}
    plans, psg, safety, infeasible = [], [], [], []
    for snap in reads:
        for i, n in enumerate(names):
            if snap.valid[i] and (not mocap[n] or mocap[n][-1][0] != snap.capture_times[i]):
                mocap[n].append((snap.capture_times[i], snap.arrival_times[i], snap.positions[i], snap.quaternions[i]))
    for name, args, kwargs in tee.calls:
        if name == "record_setpoints":
            t, rows, b = args
            for i, n in enumerate(rows):
                if b.mask is None or b.mask[i]:
                    setpoints[n].append(np.r_[t, b.positions[i], b.velocities[i], b.accelerations[i], b.yaws[i]])
        elif name == "record_truth":
            t, rows, p, q = args[:4]
            for i, n in enumerate(rows):
                truth[n].append(np.r_[t, p[i], q[i]])
        elif name == "record_plan":
            plans.append((args[0], args[1], args[2]))
        elif name == "record_psg":
            psg.append(args)
        elif name == "record_event":
            (safety if isinstance(args[0], SafetyEvent) else infeasible).append(args[0])
        else:
            raise AssertionError(f"unexpected call {name}")
    assert len(psg) >= 2 and len(plans) > 20 and sum(map(len, mocap.values())) > 2000
    for n in names:
        got = bag.mocap[n]
        # every sample the loop saw, exactly, among all the fleet made available (watch() reads
        # poses at every clock step: the ideal fleet's 100 Hz, without a gap)
        k = np.searchsorted(got.capture_times, [m[0] for m in mocap[n]])
        np.testing.assert_array_equal(got.capture_times[k], [m[0] for m in mocap[n]])
        np.testing.assert_array_equal(got.arrival_times[k], [m[1] for m in mocap[n]])
        np.testing.assert_array_equal(got.positions[k], [m[2] for m in mocap[n]])
        np.testing.assert_array_equal(got.quaternions[k], [m[3] for m in mocap[n]])
        np.testing.assert_allclose(np.diff(got.capture_times), 1.0 / exp.vicon.rate_hz, atol=1e-9)
        assert got.capture_times[-1] > bag.setpoints[n].times[-1]
        sp = bag.setpoints[n]
        want = np.array(setpoints[n])
        np.testing.assert_allclose(sp.times, want[:, 0], rtol=0, atol=5e-10)
        np.testing.assert_array_equal(np.hstack([sp.positions, sp.velocities, sp.accelerations]), want[:, 1:10])
        np.testing.assert_allclose(sp.yaws, want[:, 10], rtol=0, atol=1e-15)
        tr = np.array(truth[n])
        np.testing.assert_array_equal(np.hstack([bag.truth[n].positions, bag.truth[n].quaternions]), tr[:, 1:])
    got_plans = sorted(bag.plans, key=lambda p: (round(p.time, 9), p.vehicle))
    want_plans = sorted(plans, key=lambda p: (round(p[0], 9), p[1]))
    assert len(got_plans) == len(want_plans)
    for g, (t, n, tr) in zip(got_plans, want_plans):
        assert g.vehicle == n and abs(g.time - t) < 5e-10
        np.testing.assert_allclose(g.times, tr.times, rtol=0, atol=5e-10)
        for a in ("positions", "velocities", "accelerations"):
            np.testing.assert_array_equal(getattr(g, a), getattr(tr, a))
    for d, (t, it, h, cur, tgt) in zip(bag.psg, psg):
        assert (d.iteration, d.hellinger_distance) == (it, h)
        np.testing.assert_array_equal(d.current_bins, cur)
        np.testing.assert_array_equal(d.target_bins, tgt)
    assert [(e.vehicle, e.kind, e.detail) for e in bag.safety_events] == [(e.vehicle, e.kind, e.detail) for e in safety]
    assert [(e.vehicle, e.stage, e.reason) for e in bag.infeasible_events] == \
        [(e.vehicle, e.stage, e.reason) for e in infeasible]
    assert set(bag.safety_sources) <= {"fleet", "run"}
    assert all(len(bag.statuses[n]) > 10 for n in names)  # what the fleet answered, via watch()
    assert bag.info.experiment_file == exp.text and bag.info.seed == exp.seed
    assert bag.info.experiment_name == "c_psg_mpc_quadrants" and bag.end.outcome == "completed"

    _standard_types_for_viewers(tmp_path / "c" / "c.mcap", names, exp)

def _standard_types_for_viewers(file: Path, names, exp) -> None:
    """The independent reader (``mcap`` + ``mcap_ros2.decoder``) finds what Foxglove and RViz
    draw: /tf (TFMessage: world to each vehicle, truth under truth/), the /scene MarkerArray
    (room, bars, clearance, bins shaded by pi, targets moved to each PSG iteration's bins),
    a nav_msgs/Path per vehicle, /diagnostics, /rosout (nav_msgs/Odometry for truth given with
    velocities: tests/test_bag_layout.py)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    types, scenes, frames = {}, [], set()
    with open(file, "rb") as f:
        for schema, channel, message, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            types[channel.topic] = schema.name
            if channel.topic == "/scene":
                scenes.append(msg)
            elif channel.topic == "/tf":
                frames |= {(t.header.frame_id, t.child_frame_id) for t in msg.transforms}
    assert types["/tf"] == "tf2_msgs/msg/TFMessage" and types["/scene"] == "visualization_msgs/msg/MarkerArray"
    assert all(types[f"/{n}/plan"] == "nav_msgs/msg/Path" for n in names)
    # truth poses are on /tf (below); an Odometry only where the run gives velocities (C does not)
    assert all(types.get(f"/truth/{n}/odom", "nav_msgs/msg/Odometry") == "nav_msgs/msg/Odometry" for n in names)
    assert types["/diagnostics"] == "diagnostic_msgs/msg/DiagnosticArray"
    assert types.get("/rosout", "rcl_interfaces/msg/Log") == "rcl_interfaces/msg/Log"  # none: no event in this run
    assert {("world", n) for n in names} | {("world", f"truth/{n}") for n in names} <= frames
    assert len(scenes) == 1 + exp.psg.iterations or len(scenes) >= 3  # the start, then each iteration
    ns = {m.ns for m in scenes[0].markers}
    assert ns == {"room", "bins", "targets"} or ns == {"room", "bins"}  # C has no bars
    bins = [m for m in scenes[-1].markers if m.ns == "bins"]
    assert len(bins) == exp.psg.grid.n_bins
    assert len({round(m.color.a, 6) for m in bins}) == 1  # a uniform pi: every bin shaded alike
    targets = [m for m in scenes[-1].markers if m.ns == "targets" and m.action == 0]
    centres = {(round(m.pose.position.x, 6), round(m.pose.position.y, 6)) for m in bins}
    assert targets and all((round(m.pose.position.x, 6), round(m.pose.position.y, 6)) in centres for m in targets)

def test_a_real_run_process_killed_with_sigterm_halfway(tmp_path):
    """``testbed run`` (experiment C with one PSG iteration, ideal backend, paced to the wall
    clock) gets SIGTERM in its first half: it stops cleanly (the vehicles land), exits with
    status 130, and its bag opens and holds the first half."""
    shipped = read_bag(SHORT_C)
    exp_file = tmp_path / "c_one_iteration.toml"
    text = shipped.info.experiment_file
    assert text.count("iterations = 2") == 1
    exp_file.write_text(text.replace("iterations = 2", "iterations = 1"))
    # the whole run: up to the second iteration of the 2-iteration sample, then its landing
    full = shipped.psg[1].time + (shipped.end.time - shipped.setpoints["cf1"].times[-1])
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", str(exp_file), "--backend", "ideal",
                             "--realtime", "--out", str(out)], cwd=str(ROOT), env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # the bag on disk lags the run by up to a flush interval (1 s) and the reading of it: signal
    # at 40 % of the run, so that the signal comes before its second half whatever the load
    reached = 0.0
    deadline = time.monotonic() + 90
    try:
        while reached < 0.4 * full and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.5)
            try:
                live = read_bag(out / "bag", recover=True)
                reached = max((s.times[-1] for s in live.setpoints.values() if len(s.times)), default=0.0)
            except BagError:
                pass
        assert proc.poll() is None and reached >= 0.4 * full, proc.stderr.read() if proc.poll() is not None else ""
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = proc.stderr.read()
    assert code == 130, err[-3000:]  # interrupted: stopped cleanly
    bag = read_bag(out / "bag")
    assert bag.complete and bag.end.outcome == "interrupted", err[-3000:]
    sp = bag.setpoints["cf1"].times
    assert reached - 1e-6 <= sp[-1] < full - 3.0  # the first half, not the second
    gaps = np.diff(sp)
    # setpoints all the way, at 50 Hz: 90 % of the ticks at least (paced to the wall clock, on a
    # 10 ms lockstep: a loaded machine delays a tick now and then, to the next step or later)
    assert len(sp) >= 0.9 * (sp[-1] - sp[0]) / 0.02 and gaps.max() < 0.5
    assert len(bag.psg) >= 1
    for n in bag.names:  # motion capture all the way to the landing
        m = bag.mocap[n]
        assert m.arrival_times[-1] > sp[-1] and np.diff(m.arrival_times).max() < 0.5  # (paced: see above)
        assert m.positions[-1, 2] < 0.1  # landed
    report = json.loads((out / "report.json").read_text())
    assert report["ended_by"] == "interrupted"


# --- broken files and bad input ------------------------------------------------------------------

def _bag_with(tmp_path: Path, name: str, content: bytes) -> Path:
    d = tmp_path / name
    d.mkdir()
    (d / f"{name}.mcap").write_bytes(content)
    return d


def _middle_of_the_biggest_chunk(file: Path) -> int:
    """The byte offset of the middle of the file's biggest chunk's compressed data."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    best = (0, 0)
    with file.open("rb") as fh:
        for rec in StreamReader(fh, emit_chunks=True).records:
            if isinstance(rec, Chunk) and len(rec.data) > best[1]:
                best = (fh.tell() - len(rec.data) // 2, len(rec.data))
    return best[0]


def test_broken_files_give_bag_errors(tmp_path, flight):
    path, _ = flight
    data = (path / "flight.mcap").read_bytes()
    with pytest.raises(BagError, match="empty file"):
        read_bag(_bag_with(tmp_path, "empty", b""))
    with pytest.raises(BagError, match="truncated"):
        read_bag(_bag_with(tmp_path, "trunc", data[: len(data) // 2]))
    with pytest.raises(BagError, match="not an MCAP file"):
        read_bag(_bag_with(tmp_path, "text", b"rosbag2_bagfile_information: {}\n" * 20))
    mid = _middle_of_the_biggest_chunk(path / "flight.mcap")
    corrupt = data[:mid] + bytes(b ^ 0x5A for b in data[mid : mid + 64]) + data[mid + 64 :]
    with pytest.raises(BagError, match="corrupted"):
        read_bag(_bag_with(tmp_path, "corrupt", corrupt))
    with pytest.raises(BagError, match="no such bag"):
        read_bag(tmp_path / "nothing")
    (tmp_path / "nomcap").mkdir()
    with pytest.raises(BagError, match="no .mcap file"):
        read_bag(tmp_path / "nomcap")
    # recovery keeps what is whole: the complete chunks of a truncated copy (a bag flushed
    # often, so it has many chunks)
    often = tmp_path / "often"
    flown = fly(often, 2.0, flush_interval_s=1e-4)
    data = (often / "often.mcap").read_bytes()
    rec = read_bag(_bag_with(tmp_path, "trunc2", data[: len(data) // 2]), recover=True)
    assert not rec.complete and rec.info.seed == SEED and rec.end is None
    got = sum(len(m.arrival_times) for m in rec.mocap.values())
    assert 0.3 * sum(len(v) for v in flown.mocap.values()) < got < sum(len(v) for v in flown.mocap.values())
    last = min(rec.mocap[n].arrival_times[-1] for n in NAMES)
    assert _check_prefix(rec, flown, last) >= got - 4


def test_unknown_type_is_a_bag_error_unless_skipped(tmp_path):
    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.enums import StoragePlugin

    path = tmp_path / "unknown"
    store = make_typestore()
    with Writer(path, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/acme/thing", "acme_msgs/msg/Thing", msgdef="", rihs01="RIHS01_" + "0" * 64)
        w.write(c, 5, b"\x00\x01\x00\x00\x01\x02\x03\x04")
        tf = w.add_connection("/vicon/a/a", "geometry_msgs/msg/TransformStamped", typestore=store)
        ty = store.types
        msg = ty["geometry_msgs/msg/TransformStamped"](
            header=ty["std_msgs/msg/Header"](stamp=ty["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="world"),
            child_frame_id="a", transform=ty["geometry_msgs/msg/Transform"](
                translation=ty["geometry_msgs/msg/Vector3"](1.0, 2.0, 3.0),
                rotation=ty["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 1.0)))
        w.write(tf, 10**9, store.serialize_cdr(msg, "geometry_msgs/msg/TransformStamped"))
    with pytest.raises(BagError, match=r"/acme/thing.*acme_msgs/msg/Thing.*unknown"):
        read_bag(path)
    bag = read_bag(path, skip_unknown=True)
    assert "/acme/thing" in bag.skipped and "unknown" in bag.skipped["/acme/thing"]
    np.testing.assert_array_equal(bag.mocap["a"].positions, [[1.0, 2.0, 3.0]])


def test_recorder_refuses_bad_input(tmp_path):
    with pytest.raises(BagError, match="unique ROS names"):
        BagRecorder(tmp_path / "a", ("cf-1", "cf2"), handle_signals=False)
    with pytest.raises(BagError, match="unique ROS names"):
        BagRecorder(tmp_path / "b", ("cf1", "cf1"), handle_signals=False)
    (tmp_path / "exists").mkdir()
    with pytest.raises(BagError, match="cannot create bag"):
        BagRecorder(tmp_path / "exists", ("cf1",), handle_signals=False)
    rec = BagRecorder(tmp_path / "c", ("cf1", "cf2"), handle_signals=False, time_origin_ns=0)
    with pytest.raises(BagError, match="non-simulated"):
        rec.record_truth(0.0, ("cf1", "cf2"), np.zeros((2, 3)))
    with pytest.raises(BagError, match="unknown vehicles"):
        rec.record_setpoints(0.0, ("cf1", "zz"), SetpointBatch.hold(np.zeros((2, 3))))
    with pytest.raises(BagError, match="finite"):
        rec.record_setpoints(float("nan"), ("cf1", "cf2"), SetpointBatch.hold(np.zeros((2, 3))))
    with pytest.raises(BagError, match="before the bag's time origin"):
        rec.record_event(SafetyEvent(-1.0, "cf1", "x"))
    # a repeated snapshot (an occluded vehicle) writes nothing new; an invalid row never
    snap = PoseSnapshot(np.ones((2, 3)), np.tile([0, 0, 0, 1.0], (2, 1)), np.array([0.5, np.nan]),
                        np.array([0.51, np.nan]), np.array([True, False]))
    rec.record_mocap(snap)
    rec.record_mocap(snap)
    # rows labelled by names: row 0 is cf2's now (taken, as rows says), row 1 (cf1) is invalid
    rec.record_mocap(("cf2", "cf1"), snap, np.array([0, 1]))
    rec.record_mocap(MocapSamples(["cf2", "cf2"], np.zeros((2, 3)), np.tile([0, 0, 0, 1.0], (2, 1)),
                                  np.array([0.6, 0.7]), np.array([0.61, 0.71])))
    rec.record_event(SafetyEvent(0.8, "cf1", "infeasible:not_converged", "SCP gave up"))
    rec.close()
    rec.close()  # twice is fine
    with pytest.raises(BagError, match="closed"):
        rec.record_event(SafetyEvent(1.0, "cf1", "x"))
    bag = read_bag(tmp_path / "c")
    assert len(bag.mocap["cf1"].arrival_times) == 1 and len(bag.mocap["cf2"].arrival_times) == 3
    np.testing.assert_array_equal(bag.mocap["cf2"].capture_times, [0.5, 0.6, 0.7])
    assert bag.infeasible_events == [InfeasibleEvent(0.8, "cf1", "planner", "not_converged", "SCP gave up", 0)]
    assert bag.safety_events == []


def test_exception_in_the_with_block_is_recorded(tmp_path):
    path = tmp_path / "exc"
    with pytest.raises(ZeroDivisionError):
        with BagRecorder(path, ("cf1",), handle_signals=False, time_origin_ns=0) as rec:
            rec.record_event(SafetyEvent(1.5, "cf1", "link_lost", "no heartbeat"))
            1 / 0
    bag = read_bag(path)
    assert bag.end.outcome == "exception" and "ZeroDivisionError" in bag.end.detail
    assert bag.info.time_origin_ns == 0
    assert bag.end.time == 1.5 and bag.safety_events[0].kind == "link_lost"


def test_a_recorder_left_open_is_closed_at_exit(tmp_path):
    """A process that forgets close() (or dies by an unhandled exception) still leaves a
    closed bag: the interpreter's exit hook closes it."""
    code = ("import sys; from hil.record.bag import BagRecorder; from hil.interface import SafetyEvent\n"
            "rec = BagRecorder(sys.argv[1], ('cf1',), handle_signals=False, time_origin_ns=0)\n"
            "rec.record_event(SafetyEvent(1.0, 'cf1', 'link_lost'))\n"
            "del rec\n"
            "raise RuntimeError('the run loop crashed')\n")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "left")], cwd=str(ROOT),
                         env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "the run loop crashed" in out.stderr
    bag = read_bag(tmp_path / "left")
    assert bag.complete and bag.end.outcome == "exit" and bag.safety_events[0].kind == "link_lost"


def test_a_real_flights_stamps_are_wall_clock_time(tmp_path):
    """Not simulated: the stamps are epoch times (fleet t = 0 at the wall time the clock read
    0), and read_bag gives back fleet-clock seconds."""
    before = time.time_ns()
    with BagRecorder(tmp_path / "real", ("cf1",), handle_signals=False) as rec:
        rec.record_event(SafetyEvent(2.5, "cf1", "link_lost"))
    after = time.time_ns()
    bag = read_bag(tmp_path / "real")
    assert before <= bag.info.time_origin_ns <= after
    assert bag.safety_events[0].time == 2.5
    from mcap.reader import make_reader

    with open(tmp_path / "real" / "real.mcap", "rb") as f:
        stamps = [m.log_time for _, ch, m in make_reader(f).iter_messages() if ch.topic == "/events/safety"]
    assert stamps == [bag.info.time_origin_ns + 2_500_000_000]


def _child_main(argv: list[str]) -> None:
    path, seconds, flush = Path(argv[0]), float(argv[1]), float(argv[2])

    def on_tick(k, t):
        if k % 10 == 0:
            print(f"tick {k} {t:.3f}", flush=True)

    fly(path, seconds, pace=0.002, on_tick=on_tick, flush_interval_s=flush)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "child":
        _child_main(sys.argv[2:])
