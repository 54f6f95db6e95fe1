"""The bag's message types and topics, and the typestore that knows them.

Standard ROS 2 Humble types wherever one fits, so Foxglove, RViz, PlotJuggler and ``ros2 bag``
show a run as it is; this project's ``fft_msgs`` (``data/msgs/fft_msgs/msg/*.msg``, stored in
the bag) only for what no standard type holds. Topics (``data/msgs/README.md`` has the table):

- ``/vicon/<name>/<name>`` ``geometry_msgs/TransformStamped`` (vicon_bridge): stamped with the
  capture time, logged at the arrival time;
- ``/tf`` ``tf2_msgs/TFMessage``: ``world`` to ``<name>`` from motion capture, logged when the
  run loop first saw the samples (a replay delivers them then), and ``world`` to
  ``truth/<name>`` from the simulator's ground truth;
- ``/setpoints`` ``trajectory_msgs/MultiDOFJointTrajectory``: the setpoints sent at one tick, one
  joint per vehicle sent (``joint_names``; position and yaw, velocity, acceleration);
- ``/<name>/plan`` ``nav_msgs/Path`` and ``/<name>/plan/trajectory`` (MultiDOFJointTrajectory, with
  velocities and accelerations);
- ``/diagnostics`` ``diagnostic_msgs/DiagnosticArray`` (each vehicle's link and health),
  ``/rosout`` ``rcl_interfaces/Log`` (events, readable), ``/scene``
  ``visualization_msgs/MarkerArray`` (:mod:`hil.record.scene`);
- ``/truth/<name>/odom`` ``nav_msgs/Odometry`` (twist in the child frame, as ROS has it), for
  truth given with velocities; a truth pose without them is on ``/tf`` only (``truth/<name>``);
- ``fft_msgs``: ``/run/info`` (``RunInfo``), ``/run/end`` (``RunEnd``), ``/guidance/psg``
  (``PsgDecision``), ``/events/safety`` (``SafetyEvent``: kind, data, source, for a replay),
  ``/events/infeasible`` (``InfeasibleEvent``), ``/truth/contacts`` (``Contact``).

Time: every stamp is the bag's ``time_origin_ns`` plus the fleet clock in integer ns.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from rosbags.typesys import Stores, get_typestore, get_types_from_msg
from rosbags.typesys.store import Typestore

from drones.config import data_path
from hil.record.contents import BagError

__all__ = ["BAG_VERSION", "DISTRO", "WORLD", "full_msgdef", "load_msg_definitions",
           "make_typestore", "topics_of"]

BAG_VERSION = 8  # the newest ROS 2 Humble's `ros2 bag` reads
DISTRO = Stores.ROS2_HUMBLE
PACKAGE = "fft_msgs"
WORLD = "world"
NS = 1_000_000_000

T_TF = "geometry_msgs/msg/TransformStamped"
T_POSE = "geometry_msgs/msg/PoseStamped"
T_TFMSG = "tf2_msgs/msg/TFMessage"
T_TRAJ = "trajectory_msgs/msg/MultiDOFJointTrajectory"
T_PATH = "nav_msgs/msg/Path"
T_ODOM = "nav_msgs/msg/Odometry"
T_DIAG = "diagnostic_msgs/msg/DiagnosticArray"
T_LOG = "rcl_interfaces/msg/Log"
T_MARKERS = "visualization_msgs/msg/MarkerArray"
T_RUN_INFO = f"{PACKAGE}/msg/RunInfo"
T_RUN_END = f"{PACKAGE}/msg/RunEnd"
T_PSG = f"{PACKAGE}/msg/PsgDecision"
T_SAFETY = f"{PACKAGE}/msg/SafetyEvent"
T_INFEASIBLE = f"{PACKAGE}/msg/InfeasibleEvent"
T_CONTACT = f"{PACKAGE}/msg/Contact"

TOPIC_INFO, TOPIC_END, TOPIC_PSG = "/run/info", "/run/end", "/guidance/psg"
TOPIC_SAFETY, TOPIC_INFEASIBLE, TOPIC_CONTACTS = "/events/safety", "/events/infeasible", "/truth/contacts"
TOPIC_TF, TOPIC_DIAG, TOPIC_LOG, TOPIC_SCENE = "/tf", "/diagnostics", "/rosout", "/scene"
TOPIC_SETPOINTS = "/setpoints"
TRUTH_PREFIX = "truth/"


def load_msg_definitions(root: Path | None = None) -> dict[str, str]:
    """The ``.msg`` texts under ``root/<package>/msg/`` (default: the shipped ``msgs/``),
    keyed by type name ``pkg/msg/Name``."""
    root = data_path("msgs") if root is None else Path(root)
    defs = {f"{p.parent.parent.name}/msg/{p.stem}": p.read_text(encoding="utf-8")
            for p in sorted(root.glob("*/msg/*.msg"))}
    if not defs:
        raise BagError(f"no message definitions found under {root} (expected */msg/*.msg)")
    return defs


def make_typestore(defs: dict[str, str] | None = None) -> Typestore:
    """The ROS 2 Humble typestore with this project's message types registered."""
    defs = load_msg_definitions() if defs is None else defs
    store = get_typestore(DISTRO)
    types: dict = {}
    for name, text in defs.items():
        try:
            types.update(get_types_from_msg(text, name))
        except Exception as err:  # the parser's own errors have no common base
            raise BagError(f"message definition {name} does not parse: {err}") from err
    store.register(types)
    return store


def full_msgdef(store: Typestore, msgtype: str, own_text: str | None) -> tuple[str, str]:
    """The concatenated ROS 2 definition of ``msgtype`` (with its dependencies), our own ``.msg``
    text (comments kept) as its first section, and its RIHS01 hash."""
    generated, _ = store.generate_msgdef(msgtype, ros_version=2)
    if own_text is not None:
        sep = "\n" + "=" * 80 + "\n"
        rest = generated.split(sep, 1)
        generated = own_text.rstrip("\n") + "\n" + (sep + rest[1] if len(rest) == 2 else "")
    return generated, store.hash_rihs01(msgtype)


def topics_of(names: Sequence[str], simulated: bool) -> list[tuple[str, str]]:
    """Every (topic, type) of a bag of vehicles ``names``, in the order they are declared: the
    ones written every tick first (rosbags' ``Writer.write`` looks a connection up in a list)."""
    out = [(f"/vicon/{n}/{n}", T_TF) for n in names] + [(TOPIC_TF, T_TFMSG)]
    out += [(TOPIC_SETPOINTS, T_TRAJ)]
    if simulated:
        out += [(f"/truth/{n}/odom", T_ODOM) for n in names]
    out += [(TOPIC_INFO, T_RUN_INFO), (TOPIC_SCENE, T_MARKERS)]
    for n in names:
        out += [(f"/{n}/plan", T_PATH), (f"/{n}/plan/trajectory", T_TRAJ)]
    out += [(TOPIC_DIAG, T_DIAG), (TOPIC_LOG, T_LOG), (TOPIC_PSG, T_PSG), (TOPIC_SAFETY, T_SAFETY),
            (TOPIC_INFEASIBLE, T_INFEASIBLE)]
    if simulated:
        out += [(TOPIC_CONTACTS, T_CONTACT)]
    return out + [(TOPIC_END, T_RUN_END)]
