"""hil.record.layout and the encoder's batched messages: every message the encoder writes from
rows packed by numpy is byte for byte what rosbags' ``Typestore.serialize_cdr`` makes of the same
message built from scratch (typestore classes, keyword arguments), for random values (NaN and
infinities with their payloads and signs, negative zeros, stamps up to 2^31 s), for every type
written that way: ``/vicon/`` TransformStamped, ``/tf`` TFMessage (mocap and truth frames, any
set of them), truth Odometry and ``/setpoints`` MultiDOFJointTrajectory (any set of vehicles)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from hil.record import messages as M  # noqa: E402
from hil.record.batches import to_body  # noqa: E402
from hil.record.encode import Encoder  # noqa: E402
from hil.record.layout import Layout, Plain, layout_of  # noqa: E402
from hil.record.samples import MocapBlock  # noqa: E402

NAMES = ("cf1", "cf2", "vehicle_long_name")  # names of different lengths: layouts differ
STORE = M.make_typestore()
TY = STORE.types
NS = 10**9

floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
stamps = st.integers(0, 2**31 * NS - 1)
seconds = st.floats(0.0, 2.0**31 - 1.0)  # fleet-clock times
vec3 = st.lists(floats, min_size=3, max_size=3)
vec4 = st.lists(floats, min_size=4, max_size=4)


def _encoder() -> tuple[Encoder, list]:
    out: list = []
    conns = {t: t for t, _ in M.topics_of(NAMES, True)}  # the topic stands for its connection
    enc = Encoder(STORE, NAMES, conns, lambda conn, ns, data: out.append((conn, ns, bytes(data))))
    return enc, out


def _header(ns: int, frame: str = "world"):
    return TY["std_msgs/msg/Header"](stamp=TY["builtin_interfaces/msg/Time"](sec=ns // NS, nanosec=ns % NS),
                                     frame_id=frame)


def _vec(v, kind="Vector3"):
    return TY[f"geometry_msgs/msg/{kind}"](x=v[0], y=v[1], z=v[2])


def _quat(q):
    return TY["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])


def _tf(ns, child, p, q):
    return TY[M.T_TF](header=_header(ns), child_frame_id=child,
                      transform=TY["geometry_msgs/msg/Transform"](translation=_vec(p), rotation=_quat(q)))


def _zw(yaw: float) -> list[float]:
    """A yaw's quaternion z, w (NaN for a yaw that is not finite: no rotation to tell)."""
    return [math.sin(yaw / 2), math.cos(yaw / 2)] if math.isfinite(yaw) else [math.nan, math.nan]


def _ser(msg, msgtype) -> bytes:
    return bytes(STORE.serialize_cdr(msg, msgtype))


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2), seconds, seconds, vec3, vec4), min_size=1, max_size=12),
       st.integers(1, 3))
def test_mocap_messages_equal_serialize_cdr(samples, rounds):
    """``/vicon/`` and ``/tf``: the same samples recorded ``rounds`` times as given (the first
    time a set of frames goes through Plain, then through its Layout); every message equal."""
    enc, out = _encoder()
    want = []
    for _ in range(rounds):
        cols = list(zip(*samples))
        k = len(samples)
        seen = max(round(c * 1e9) for c in cols[1])
        enc.ticks.mocap(enc.reserve(), MocapBlock(np.array(cols[0]), np.array(cols[1]), np.array(cols[2]), np.ones(k, dtype=bool),
                                                       np.array(cols[3]), np.array(cols[4]), tf_ns=seen, force=True))
        want += [(f"/vicon/{NAMES[i]}/{NAMES[i]}", round(a * 1e9),
                  _ser(_tf(round(c * 1e9), f"vicon/{NAMES[i]}/{NAMES[i]}", p, q), M.T_TF)) for i, c, a, p, q in samples]
        want.append(("/tf", seen, _ser(TY[M.T_TFMSG](transforms=[_tf(round(c * 1e9), NAMES[i], p, q)
                                                                 for i, c, _, p, q in samples]), M.T_TFMSG)))
    enc.emit()
    assert out == sorted(want, key=lambda m: m[1])  # in log time, ties in the order recorded
    assert enc.count == len(want)


@settings(max_examples=25, deadline=None)
@given(stamps, st.lists(st.tuples(vec3, vec4, vec3, vec3), min_size=3, max_size=3), st.integers(1, 3))
def test_truth_messages_equal_serialize_cdr(ns, rows, rounds):
    """Truth: an Odometry per vehicle and a ``/tf`` of the finite poses under ``truth/``."""
    enc, out = _encoder()
    p = np.array([r[0] for r in rows])
    q = np.array([r[1] for r in rows])
    world = np.array([r[2] + r[3] for r in rows])  # velocity, angular velocity in the world frame
    body = to_body(q, world.reshape(3, 2, 3).transpose(0, 2, 1))  # the Odometry's twist: body frame
    v, w = body[:, :, 0], body[:, :, 1]
    want = []
    for _ in range(rounds):
        enc.ticks.truth(enc.reserve(), ns, (0, 1, 2), p, q, world[:, 0:3], world[:, 3:6])
        for i, n in enumerate(NAMES):
            cov = np.zeros(36)
            pose = TY["geometry_msgs/msg/PoseWithCovariance"](
                pose=TY["geometry_msgs/msg/Pose"](position=_vec(p[i], "Point"), orientation=_quat(q[i])), covariance=cov)
            twist = TY["geometry_msgs/msg/TwistWithCovariance"](
                twist=TY["geometry_msgs/msg/Twist"](linear=_vec(v[i]), angular=_vec(w[i])), covariance=cov)
            odom = TY[M.T_ODOM](header=_header(ns), child_frame_id=f"truth/{n}", pose=pose, twist=twist)
            want.append((f"/truth/{n}/odom", ns, _ser(odom, M.T_ODOM)))
        ok = [i for i in range(3) if np.isfinite(p[i]).all() and np.isfinite(q[i]).all()]
        if ok:
            msg = TY[M.T_TFMSG](transforms=[_tf(ns, f"truth/{NAMES[i]}", p[i], q[i]) for i in ok])
            want.append(("/tf", ns, _ser(msg, M.T_TFMSG)))
    enc.emit()
    assert out == sorted(want, key=lambda m: m[1])  # in log time, ties in the order recorded


@settings(max_examples=25, deadline=None)
@given(stamps, st.lists(st.lists(floats, min_size=10, max_size=10), min_size=3, max_size=3),
       st.lists(st.booleans(), min_size=3, max_size=3), st.integers(1, 3))
def test_setpoint_messages_equal_serialize_cdr(ns, vals, sent, rounds):
    """``/setpoints``: one joint per vehicle sent, the yaw as a quaternion about z (an infinite
    yaw is recorded as NaN, not a failure that closes the bag)."""
    enc, out = _encoder()
    arr = np.array(vals)
    want = []
    for _ in range(rounds):
        enc.ticks.setpoints(enc.reserve(), ns, (0, 1, 2), arr, np.array(sent))
        idx = [i for i in range(3) if sent[i]]
        zero = [0.0, 0.0, 0.0]
        point = TY["trajectory_msgs/msg/MultiDOFJointTrajectoryPoint"](
            transforms=[TY["geometry_msgs/msg/Transform"](
                translation=_vec(vals[i][0:3]),
                rotation=_quat([0.0, 0.0, *_zw(vals[i][9])])) for i in idx],
            velocities=[TY["geometry_msgs/msg/Twist"](linear=_vec(vals[i][3:6]), angular=_vec(zero)) for i in idx],
            accelerations=[TY["geometry_msgs/msg/Twist"](linear=_vec(vals[i][6:9]), angular=_vec(zero)) for i in idx],
            time_from_start=TY["builtin_interfaces/msg/Duration"](sec=0, nanosec=0))
        msg = TY[M.T_TRAJ](header=_header(ns), joint_names=[NAMES[i] for i in idx], points=[point])
        want.append(("/setpoints", ns, _ser(msg, M.T_TRAJ)))
    enc.emit()
    assert out == sorted(want, key=lambda m: m[1])  # in log time, ties in the order recorded


def test_every_batched_type_has_a_layout_and_a_field_found_twice_falls_back():
    """The fast path is the one taken for every batched type (offsets found, self-check passed);
    a template whose sentinel cannot be found (a field given twice: the first one is overwritten)
    is serialized message by message instead, with the same bytes."""
    enc, _ = _encoder()
    stamp = [("header.stamp.sec", "i4"), ("header.stamp.nanosec", "u4")]
    tf = stamp + [(f"transform.translation.{c}", "f8") for c in "xyz"] + [(f"transform.rotation.{c}", "f8") for c in "xyzw"]
    for msgtype, template, paths in (
            (M.T_TF, enc.vicon_msgs[2], tf),
            (M.T_ODOM, enc.odom[0], stamp + [(f"pose.pose.position.{c}", "f8") for c in "xyz"]),
            (M.T_TFMSG, TY[M.T_TFMSG](transforms=[enc.vicon_msgs[0], enc.vicon_msgs[1]]),
             [(f"transforms.{j}.{p}", k) for j in range(2) for p, k in tf])):
        lay = layout_of(STORE, msgtype, template, paths)
        assert isinstance(lay, Layout), msgtype
        rows = np.random.default_rng(0).uniform(-1e3, 1e3, size=(5, len(paths))).tolist()
        rows = [[int(abs(v)) if k != "f8" else v for v, (_, k) in zip(r, paths)] for r in rows]
        assert [bytes(b) for b in lay.pack(rows)] == Plain(STORE, msgtype, template, paths).pack(rows)
    twice = tf + [("transform.translation.x", "f8")]
    assert isinstance(layout_of(STORE, M.T_TF, enc.vicon_msgs[0], twice), Plain)


def test_truth_with_velocities_on_odometry_and_poses_alone_on_tf(tmp_path):
    """Truth given with velocities goes on ``/truth/<name>/odom`` (twist in the body frame) and
    comes back in the world frame; truth poses alone go on ``/tf`` only (no Odometry of NaNs);
    read_bag merges both into one stream in time order, and the mcap reader finds them there."""
    from mcap.reader import make_reader

    from hil.record.bag import BagRecorder, read_bag

    names = ("cf1", "cf2")
    yaw = np.pi / 2  # body x is world y
    q = np.tile([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)], (2, 1))
    v = np.array([[1.0, 0.0, 0.0], [0.0, 0.5, 0.25]])
    w = np.array([[0.0, 0.0, 0.3], [0.1, 0.0, 0.0]])
    with BagRecorder(tmp_path / "b", names, simulated=True, handle_signals=False, project_version="test") as rec:
        for k in range(6):
            p = np.array([[0.1 * k, 0.0, 1.0], [0.0, 0.2 * k, 1.0]])
            if k % 2:
                rec.record_truth(0.02 * k, names, p, q, velocities=v, angular_velocities=w)
            else:
                rec.record_truth(0.02 * k, names, p, q)
    bag = read_bag(tmp_path / "b")
    assert bag.counts["/truth/cf1/odom"] == 3 and bag.counts["/tf"] == 6
    tr = bag.truth["cf1"]
    np.testing.assert_allclose(tr.times, 0.02 * np.arange(6), atol=5e-10)
    np.testing.assert_array_equal(tr.positions[:, 0], 0.1 * np.arange(6))
    assert np.isnan(tr.velocities[0::2]).all()
    np.testing.assert_allclose(tr.velocities[1::2], np.tile(v[0], (3, 1)), atol=1e-15)
    np.testing.assert_allclose(bag.truth["cf2"].angular_velocities[1::2], np.tile(w[1], (3, 1)), atol=1e-15)
    with open(tmp_path / "b" / "b.mcap", "rb") as f:
        topics = [c.topic for _, c, _ in make_reader(f).iter_messages()]
    assert topics.count("/truth/cf2/odom") == 3


def test_truth_twists_do_not_depend_on_the_batch_they_are_written_in():
    """A truth row's body-frame twist is the same bytes whether it is rotated alone or with a
    thousand others (a matrix product's rounding depends on how many rows it is given: the bag
    would then depend on when the queue was written)."""
    rng = np.random.default_rng(7)
    q = rng.normal(size=(4000, 4))
    v = rng.normal(size=(4000, 3, 2)) * 10.0 ** rng.integers(-3, 4, size=(4000, 1, 1))
    whole = to_body(q, v)
    for n in (1, 3, 4, 7, 200):  # batches of n rows
        parts = np.concatenate([to_body(q[s:s + n], v[s:s + n]) for s in range(0, 4000, n)])
        assert whole.tobytes() == parts.tobytes(), n
    np.testing.assert_allclose(np.linalg.norm(whole, axis=1), np.linalg.norm(v, axis=1), rtol=1e-12)  # a rotation


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3), st.integers(0, 50)), min_size=0, max_size=40),
       st.lists(st.integers(-1, 30), min_size=4, max_size=4), st.booleans())
def test_new_samples_are_those_newer_than_all_before_of_their_vehicle(samples, last, far):
    """hil.record.samples.record_highs, vectorised, keeps what a ground station's latest-pose
    view keeps taking samples one by one: each newer than every earlier one of its vehicle (and
    than the newest already written); ``far`` spreads the times over 2^62 ns (the fallback)."""
    from hil.record.samples import record_highs

    veh = np.array([s[0] for s in samples], dtype=np.int64)
    ns = np.array([s[1] for s in samples], dtype=np.int64) * (2**56 if far else 1)
    marks = np.array(last, dtype=np.int64) * (2**56 if far else 1)
    want, high = [], marks.copy()
    for v, t in zip(veh.tolist(), ns.tolist()):
        want.append(t > high[v])
        high[v] = max(high[v], t)
    np.testing.assert_array_equal(record_highs(veh, ns, marks), np.array(want, dtype=bool))
