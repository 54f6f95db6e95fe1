"""What a bag recorder takes and a bag reader gives: frozen dataclasses, SI units, fleet-clock seconds.

Quaternions are (x, y, z, w), positions and velocities in the world frame (ENU, z up) unless a
field says otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from hil.interface import SafetyEvent, VehicleStatus

__all__ = [
    "NORMAL_EVENT_KINDS",
    "Bag",
    "BagError",
    "Contact",
    "InfeasibleEvent",
    "MocapSamples",
    "MocapStream",
    "PlannedTrajectory",
    "PsgDecision",
    "RunEnd",
    "RunInfo",
    "SetpointStream",
    "SignalExit",
    "TruthStream",
    "as_contact",
    "json_default",
]

# Events of a normal flight: logged at INFO (and on /rosout); every other kind needs a look.
NORMAL_EVENT_KINDS = frozenset({"landed", "took_off", "link_restored", "mocap_recovered", "stale_recovered"})


class BagError(RuntimeError):
    """A bag cannot be written or read (the message names the file and what is wrong)."""


class SignalExit(SystemExit):
    """Raised in the main thread when a recording process gets SIGTERM or SIGHUP, so that
    ``with``/``finally`` blocks (landing the vehicles, closing the bag) run. Exit status 128 + signal."""

    def __init__(self, signum: int) -> None:
        super().__init__(128 + signum)
        self.signum = signum



@dataclass(frozen=True, eq=False)
class MocapSamples:
    """Motion-capture samples as they arrived, one row each (any vehicles, any order):
    ``names`` (M,) vehicle of each row, ``positions`` (M, 3) m, ``quaternions`` (M, 4) xyzw,
    world frame; ``capture_times`` and ``arrival_times`` (M,) s on the fleet clock."""

    names: Sequence[str]
    positions: np.ndarray
    quaternions: np.ndarray
    capture_times: np.ndarray
    arrival_times: np.ndarray


@dataclass(frozen=True)
class InfeasibleEvent:
    """The planner could not do what was asked: ``time`` s (fleet clock), ``vehicle`` ("" for
    all), ``stage`` ("scp", "mpc", "psg"), ``reason`` (short code), ``detail``, ``iteration``."""

    time: float
    vehicle: str
    stage: str
    reason: str
    detail: str = ""
    iteration: int = 0


@dataclass(frozen=True)
class Contact:
    """A physical contact from the simulator: ``time`` s, bodies, ``position`` (3,) m world,
    ``normal_force`` N."""

    time: float
    body_a: str
    body_b: str
    position: tuple[float, float, float]
    normal_force: float


def as_contact(c: Contact | dict) -> Contact:
    """A :class:`Contact`, or a dict with ``time`` s and ``bodies`` (two names; or ``body_a``,
    ``body_b``), optionally ``position`` (3,) m and ``normal_force`` N, as one."""
    if not isinstance(c, dict):
        return c
    bodies = list(c.get("bodies", (c.get("body_a", ""), c.get("body_b", ""))))
    return Contact(float(c["time"]), str(bodies[0]), str(bodies[1]) if len(bodies) > 1 else "",
                   tuple(c.get("position", (math.nan,) * 3)), float(c.get("normal_force", math.nan)))


def json_default(obj: Any) -> Any:
    """``json.dumps``' ``default`` for an event's data: numpy arrays and numbers, sets, tuples."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    return str(obj)


@dataclass(frozen=True)
class RunInfo:
    """The ``/run/info`` message: what was flown."""

    experiment_name: str
    experiment_file: str
    seed: int
    project_version: str
    backend: str
    simulated: bool
    vehicles: tuple[str, ...]
    clock_step_s: float
    time_origin_ns: int
    start_time: float  # s, fleet clock


@dataclass(frozen=True)
class RunEnd:
    """The ``/run/end`` message: ``outcome`` is the recorder's own ("completed", "exception",
    "SIGINT", "SIGTERM", "SIGHUP", or "exit": closed by the interpreter's exit hook) or what its
    owner closed it with (``testbed run``: the run's ``ended_by``, "completed", "safety",
    "interrupted", "emergency_stop" or "error"); ``time`` s (fleet clock) is the latest time
    recorded, or the clock when it closed if later."""

    time: float
    outcome: str
    detail: str = ""


@dataclass(frozen=True, eq=False)
class MocapStream:
    """One motion-capture subject as logged: ``capture_times`` (header stamps) and
    ``arrival_times`` (bag log times), (M,) s fleet clock; ``positions`` (M, 3) m and
    ``quaternions`` (M, 4) xyzw in ``frame_id``; ``seen_times`` (M,) when the run loop first saw
    each sample (the log times of ``/tf`` in bags of this project; the arrival times otherwise).
    Ordered by arrival."""

    name: str
    topic: str
    frame_id: str
    child_frame_id: str
    capture_times: np.ndarray
    arrival_times: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray
    seen_times: np.ndarray | None = None  # when the run loop first saw each (our bags; else arrival)


@dataclass(frozen=True, eq=False)
class SetpointStream:
    """The setpoints sent to one vehicle: ``times`` (M,) s, ``positions`` (M, 3) m,
    ``velocities`` m/s, ``accelerations`` m/s^2 (M, 3), ``yaws`` (M,) rad; world frame."""

    name: str
    times: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray
    yaws: np.ndarray


@dataclass(frozen=True, eq=False)
class PsgDecision:
    """One PSG iteration: bins (N,) int (-1 = outside the grid) indexed like ``vehicles``;
    ``xi`` (N,) each agent's Hellinger estimate (empty if not logged)."""

    time: float
    iteration: int
    hellinger_distance: float
    vehicles: tuple[str, ...]
    current_bins: np.ndarray
    target_bins: np.ndarray
    xi: np.ndarray


@dataclass(frozen=True, eq=False)
class PlannedTrajectory:
    """A plan for one vehicle made at ``time``: ``times`` (K,) s and (K, 3) ``positions`` m,
    ``velocities`` m/s, ``accelerations`` m/s^2 (constant on [t_k, t_k+1)), world frame."""

    time: float
    vehicle: str
    times: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray


@dataclass(frozen=True, eq=False)
class TruthStream:
    """Ground truth of one simulated vehicle: ``times`` (M,) s, ``positions`` (M, 3) m,
    ``quaternions`` (M, 4) xyzw, ``velocities`` and ``angular_velocities`` (M, 3) world frame."""

    name: str
    times: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray
    velocities: np.ndarray
    angular_velocities: np.ndarray


@dataclass(frozen=True, eq=False)
class Bag:
    """Everything :func:`read_bag` found in a bag. Times are fleet-clock seconds.

    ``complete`` is False for a bag read with ``recover=True`` that was never closed;
    ``skipped`` maps topics that were not read to the reason; ``topics`` maps every topic to
    its type and ``counts`` to its message count.
    """

    path: Path
    info: RunInfo | None
    end: RunEnd | None
    mocap: dict[str, MocapStream]
    setpoints: dict[str, SetpointStream]
    statuses: dict[str, list[tuple[float, VehicleStatus]]]
    psg: list[PsgDecision]
    plans: list[PlannedTrajectory]
    safety_events: list[SafetyEvent]
    infeasible_events: list[InfeasibleEvent]
    truth: dict[str, TruthStream]
    contacts: list[Contact]
    metadata: dict[str, str]
    topics: dict[str, str]
    counts: dict[str, int]
    skipped: dict[str, str]
    time_origin_ns: int
    complete: bool = True
    safety_sources: list[str] = field(default_factory=list)  # per safety event: "fleet", "run" or ""

    @property
    def names(self) -> tuple[str, ...]:
        """The vehicles: from ``/run/info`` if present, else the motion-capture subjects."""
        return self.info.vehicles if self.info is not None else tuple(self.mocap)

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())
