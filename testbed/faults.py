"""Fault injection for rehearsals on the simulated lab: what goes wrong, when, to whom.

An experiment file's ``[faults]`` section (:class:`FaultsConfig`) lists scheduled faults, each a
frozen dataclass with times in s of simulated time (from the lab's start) and vehicle names
(``"*"`` = every vehicle where the fault allows it). The simulation backend hands the section to
the lab (``testbed.lab.LabConfig.faults``), which wires the run-time parts below into its
sensors and vehicles; other backends ignore it (a real lab's faults are not scheduled).

- **VICON** (:class:`ViconFaults`, consulted by :class:`testbed.vicon.Vicon` at each frame):
  ``vicon_blackouts`` (no poses of one vehicle, or of all, for a window); ``vicon_latency``
  (extra latency for the frames captured in a window: they arrive late, and the frames behind
  them queue, as on one ordered stream); ``vicon_dropouts`` (each body of each frame in the
  window is missing with a probability); ``pose_jumps`` (one frame: two vehicles' poses
  exchanged, a marker swap, or one vehicle's position offset); ``pose_nans`` (one frame: a
  vehicle's pose is NaN, as a broken bridge publishes it).
- **Radio** (:class:`RadioFaults`, consulted by :class:`testbed.radio.RadioLink` per packet):
  ``radio_loss`` (packets to a vehicle, or all, lost with a probability during a window; with
  probability 1 the link counts as down, so a window longer than the ground's link timeout is
  a lost link); ``radio_reorder`` (setpoints sent in a window get an extra delay drawn uniformly
  in ``[0, extra_delay_s]`` and lose the in-order guarantee: late and out of order). Loss bursts
  hit both directions' traffic on the lab (setpoints and forwarded poses); reordering only the
  setpoint stream.
- **Vehicles** (applied by the lab): ``motor_failures`` (one rotor's thrust to zero from
  ``time_s`` on; the vehicle tumbles, its autopilot's failure detector stops the motors and
  reports ``vehicle_lost``); ``arm_refusals`` (the vehicle refuses to arm, with a reason).
- **Guidance** (:class:`SolverFaults`, installed by the simulation backend for the run):
  ``solver`` windows in which the planner's QP back end fails (``"fail"``: no solution) or
  returns a garbage point (``"garbage"``: the solver's answer with large random errors, reported
  as found) with a probability per solve. The planner must check the answer, not trust it
  (``guidance.scp`` certifies every solution and falls back safely).

In an experiment file (times in s of simulated time; A takes off until about 3.9 s)::

    [faults]
    vicon_blackouts = [{ vehicle = "cf2", start_s = 6.0, end_s = 6.4 },
                       { vehicle = "*", start_s = 8.0, end_s = 8.3 }]
    vicon_latency = [{ start_s = 9.0, end_s = 10.0, extra_latency_s = 0.3 }]
    vicon_dropouts = [{ start_s = 10.5, end_s = 12.0, probability = 0.9 }]
    pose_jumps = [{ vehicle = "cf1", time_s = 7.0, swap_with = "cf3" },
                  { vehicle = "cf2", time_s = 12.5, offset_m = [0.5, 0.0, 0.0] }]
    pose_nans = [{ vehicle = "cf4", time_s = 11.0 }]
    radio_loss = [{ start_s = 6.0, end_s = 6.6 },
                  { vehicle = "cf2", start_s = 9.0, end_s = 9.5, probability = 0.5 }]
    radio_reorder = [{ start_s = 6.0, end_s = 10.0, extra_delay_s = 0.15 }]
    motor_failures = [{ vehicle = "cf2", time_s = 8.0, rotor = 0 }]
    arm_refusals = [{ vehicle = "cf3", reason = "compass not calibrated" }]
    solver = [{ start_s = 5.0, end_s = 7.0, mode = "fail" }]

Randomness: one ``numpy.random.Generator`` per run-time part, spawned by the lab from its own,
and drawn only inside fault windows, so a run without faults is bit for bit the run it was.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, fields
from typing import Any, Callable, Literal, Sequence

import numpy as np

from drones.config import spec

__all__ = [
    "ALL",
    "ArmRefusal",
    "FaultsConfig",
    "MotorFailure",
    "PoseJump",
    "PoseNan",
    "RadioFaults",
    "RadioLossBurst",
    "RadioReorder",
    "SolverFault",
    "SolverFaults",
    "ViconBlackoutFault",
    "ViconDropoutBurst",
    "ViconFaults",
    "ViconLatencySpike",
]

log = logging.getLogger(__name__)

ALL = "*"  # every vehicle


def _check_window(what: str, start_s: float, end_s: float) -> None:
    if not end_s > start_s:
        raise ValueError(f"{what} end_s ({end_s}) must be after start_s ({start_s})")


def _check_name(what: str, name: str, allow_all: bool) -> None:
    if not name.strip():
        raise ValueError(f"{what} vehicle must be a vehicle name" + (" or '*'" if allow_all else ""))
    if name == ALL and not allow_all:
        raise ValueError(f"{what} needs one vehicle's name, not '*'")


@dataclass(frozen=True)
class ViconBlackoutFault:
    """No poses of ``vehicle`` (``"*"``: of every vehicle) for ``start_s <= t < end_s``."""

    vehicle: str
    start_s: float = field(metadata=spec(ge=0.0, unit="s"))
    end_s: float = field(metadata=spec(ge=0.0, unit="s"))

    def __post_init__(self) -> None:
        _check_name("blackout", self.vehicle, True)
        _check_window("blackout", self.start_s, self.end_s)


@dataclass(frozen=True)
class ViconLatencySpike:
    """Frames captured in ``[start_s, end_s)`` arrive ``extra_latency_s`` later than normal."""

    start_s: float = field(metadata=spec(ge=0.0, unit="s"))
    end_s: float = field(metadata=spec(ge=0.0, unit="s"))
    extra_latency_s: float = field(default=0.1, metadata=spec(gt=0.0, le=5.0, unit="s"))

    def __post_init__(self) -> None:
        _check_window("latency spike", self.start_s, self.end_s)


@dataclass(frozen=True)
class ViconDropoutBurst:
    """In ``[start_s, end_s)`` each body of ``vehicle`` (``"*"``: all) is missing from a frame
    with ``probability``."""

    start_s: float = field(metadata=spec(ge=0.0, unit="s"))
    end_s: float = field(metadata=spec(ge=0.0, unit="s"))
    probability: float = field(default=0.5, metadata=spec(gt=0.0, le=1.0))
    vehicle: str = ALL

    def __post_init__(self) -> None:
        _check_name("dropout burst", self.vehicle, True)
        _check_window("dropout burst", self.start_s, self.end_s)


@dataclass(frozen=True)
class PoseJump:
    """One frame, the first captured at or after ``time_s``: ``vehicle``'s pose is exchanged
    with ``swap_with``'s (a marker swap), or, without ``swap_with``, its position is moved by
    ``offset_m`` (world frame)."""

    vehicle: str
    time_s: float = field(metadata=spec(ge=0.0, unit="s"))
    swap_with: str = ""
    offset_m: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0),
                                                 metadata=spec(length=3, ge=-100.0, le=100.0, unit="m"))

    def __post_init__(self) -> None:
        _check_name("pose jump", self.vehicle, False)
        if self.swap_with:
            _check_name("pose jump swap_with", self.swap_with, False)
            if self.swap_with == self.vehicle:
                raise ValueError(f"pose jump swap_with must be another vehicle than {self.vehicle!r}")
            if any(self.offset_m):
                raise ValueError("pose jump: give swap_with or offset_m, not both")
        elif not any(self.offset_m):
            raise ValueError("pose jump needs swap_with (a marker swap) or a non-zero offset_m")


@dataclass(frozen=True)
class PoseNan:
    """One frame, the first captured at or after ``time_s``: ``vehicle``'s pose is NaN."""

    vehicle: str
    time_s: float = field(metadata=spec(ge=0.0, unit="s"))

    def __post_init__(self) -> None:
        _check_name("NaN pose", self.vehicle, False)


@dataclass(frozen=True)
class RadioLossBurst:
    """Packets to ``vehicle`` (``"*"``: all) sent in ``[start_s, end_s)`` are lost with
    ``probability`` (1: the link is down)."""

    start_s: float = field(metadata=spec(ge=0.0, unit="s"))
    end_s: float = field(metadata=spec(ge=0.0, unit="s"))
    probability: float = field(default=1.0, metadata=spec(gt=0.0, le=1.0))
    vehicle: str = ALL

    def __post_init__(self) -> None:
        _check_name("radio loss burst", self.vehicle, True)
        _check_window("radio loss burst", self.start_s, self.end_s)


@dataclass(frozen=True)
class RadioReorder:
    """Setpoints sent in ``[start_s, end_s)`` are delayed by up to ``extra_delay_s`` (uniform)
    and may overtake each other."""

    start_s: float = field(metadata=spec(ge=0.0, unit="s"))
    end_s: float = field(metadata=spec(ge=0.0, unit="s"))
    extra_delay_s: float = field(default=0.1, metadata=spec(gt=0.0, le=5.0, unit="s"))

    def __post_init__(self) -> None:
        _check_window("radio reorder", self.start_s, self.end_s)


@dataclass(frozen=True)
class MotorFailure:
    """From ``time_s`` on, rotor ``rotor`` (0-3, the model's order) of ``vehicle`` gives no thrust."""

    vehicle: str
    time_s: float = field(metadata=spec(ge=0.0, unit="s"))
    rotor: int = field(default=0, metadata=spec(ge=0, le=3))

    def __post_init__(self) -> None:
        _check_name("motor failure", self.vehicle, False)


@dataclass(frozen=True)
class ArmRefusal:
    """``vehicle`` never arms: its autopilot refuses with ``reason``."""

    vehicle: str
    reason: str = "pre-arm check failed (fault rehearsal)"

    def __post_init__(self) -> None:
        _check_name("arm refusal", self.vehicle, False)


@dataclass(frozen=True)
class SolverFault:
    """In ``[start_s, end_s)`` each QP solve of the planner fails (``"fail"``) or returns a
    garbage point (``"garbage"``) with ``probability``."""

    start_s: float = field(metadata=spec(ge=0.0, unit="s"))
    end_s: float = field(metadata=spec(ge=0.0, unit="s"))
    mode: Literal["fail", "garbage"] = "garbage"
    probability: float = field(default=1.0, metadata=spec(gt=0.0, le=1.0))

    def __post_init__(self) -> None:
        _check_window("solver fault", self.start_s, self.end_s)


@dataclass(frozen=True)
class FaultsConfig:
    """The faults of one rehearsal (see the module docstring); empty by default."""

    vicon_blackouts: tuple[ViconBlackoutFault, ...] = ()
    vicon_latency: tuple[ViconLatencySpike, ...] = ()
    vicon_dropouts: tuple[ViconDropoutBurst, ...] = ()
    pose_jumps: tuple[PoseJump, ...] = ()
    pose_nans: tuple[PoseNan, ...] = ()
    radio_loss: tuple[RadioLossBurst, ...] = ()
    radio_reorder: tuple[RadioReorder, ...] = ()
    motor_failures: tuple[MotorFailure, ...] = ()
    arm_refusals: tuple[ArmRefusal, ...] = ()
    solver: tuple[SolverFault, ...] = ()

    def __bool__(self) -> bool:
        return any(getattr(self, f.name) for f in fields(self))

    def vehicle_references(self) -> list[tuple[str, str, bool]]:
        """Every vehicle named: (dotted key, name, whether ``"*"`` is allowed there)."""
        out = []
        for f in fields(self):
            for i, item in enumerate(getattr(self, f.name)):
                for attr in ("vehicle", "swap_with"):
                    name = getattr(item, attr, "")
                    if name:
                        out.append((f"faults.{f.name}[{i}].{attr}", name, attr == "vehicle"
                                    and f.name in ("vicon_blackouts", "vicon_dropouts", "radio_loss")))
        return out

    def check_vehicles(self, names: Sequence[str]) -> None:
        """Raise ``ValueError`` (starting with the dotted key) for a vehicle not in ``names``."""
        for key, name, allow_all in self.vehicle_references():
            if name == ALL and allow_all:
                continue
            if name not in names:
                raise ValueError(f"{key}: {name!r} is not a vehicle; vehicles: {', '.join(names)}")
        motors = [(m.vehicle, m.rotor) for m in self.motor_failures]
        if len(set(motors)) != len(motors):
            raise ValueError("faults.motor_failures: the same rotor fails twice")


def _in(t: float, start: float, end: float) -> bool:
    return start <= t < end


def _mask(names: Sequence[str], vehicle: str) -> np.ndarray:
    if vehicle == ALL:
        return np.ones(len(names), dtype=bool)
    return np.asarray(names) == vehicle


class ViconFaults:
    """The VICON part of a :class:`FaultsConfig` at run time (see the module docstring).

    :meth:`hidden` and :meth:`extra_latency` are asked once per frame with non-decreasing
    times; :meth:`corrupt` edits the measured poses of a frame in place.
    """

    def __init__(self, config: FaultsConfig, names: Sequence[str], rng: np.random.Generator) -> None:
        config.check_vehicles(names)
        self.names = tuple(names)
        self._rng = rng
        self._blackouts = [(_mask(names, b.vehicle), b.start_s, b.end_s) for b in config.vicon_blackouts]
        self._dropouts = [(_mask(names, d.vehicle), d.start_s, d.end_s, d.probability)
                          for d in config.vicon_dropouts]
        self._latency = [(s.start_s, s.end_s, s.extra_latency_s) for s in config.vicon_latency]
        self._jumps = sorted(config.pose_jumps, key=lambda j: j.time_s)
        self._nans = sorted(config.pose_nans, key=lambda j: j.time_s)
        self.injected: list[tuple[float, str, str]] = []  # (capture time, vehicle, what)

    @property
    def active(self) -> bool:
        return bool(self._blackouts or self._dropouts or self._latency or self._jumps or self._nans)

    def hidden(self, t: float) -> np.ndarray:
        """(N,) bool: bodies missing from the frame captured at ``t`` (blackouts, dropout bursts)."""
        out = np.zeros(len(self.names), dtype=bool)
        for m, start, end in self._blackouts:
            if _in(t, start, end):
                out |= m
        for m, start, end, p in self._dropouts:
            if _in(t, start, end):
                out |= m & (self._rng.random(len(self.names)) < p)
        return out

    def extra_latency(self, t: float) -> float:
        """Extra latency of the frame captured at ``t``, s."""
        return sum(extra for start, end, extra in self._latency if _in(t, start, end))

    def corrupt(self, t: float, bodies: np.ndarray, positions: np.ndarray,
                quaternions: np.ndarray) -> None:
        """Apply the one-frame faults due at ``t`` to the frame's measured poses (rows = ``bodies``)."""
        row = {int(b): k for k, b in enumerate(bodies)}
        while self._jumps and self._jumps[0].time_s <= t:
            j = self._jumps.pop(0)
            a = row.get(self.names.index(j.vehicle))
            if j.swap_with:
                b = row.get(self.names.index(j.swap_with))
                if a is None or b is None:  # one of them is not in this frame: no swap possible
                    self._jumps.insert(0, j)  # try the next frame
                    break
                positions[[a, b]] = positions[[b, a]]
                quaternions[[a, b]] = quaternions[[b, a]]
                self.injected.append((t, j.vehicle, f"swapped with {j.swap_with}"))
            else:
                if a is None:
                    self._jumps.insert(0, j)
                    break
                positions[a] += np.asarray(j.offset_m, dtype=float)
                self.injected.append((t, j.vehicle, f"moved by {j.offset_m} m"))
        while self._nans and self._nans[0].time_s <= t:
            nan = self._nans[0]
            a = row.get(self.names.index(nan.vehicle))
            if a is None:
                break
            self._nans.pop(0)
            positions[a] = math.nan
            quaternions[a] = math.nan
            self.injected.append((t, nan.vehicle, "NaN pose"))


class RadioFaults:
    """The radio part of a :class:`FaultsConfig` at run time, for one :class:`RadioLink`.

    ``reorder`` False: this link ignores ``radio_reorder`` (the lab's pose-forwarding link).
    """

    def __init__(self, config: FaultsConfig, names: Sequence[str], rng: np.random.Generator,
                 reorder: bool = True) -> None:
        config.check_vehicles(names)
        self.names = tuple(names)
        self._rng = rng
        self._loss = [(_mask(names, b.vehicle), b.start_s, b.end_s, b.probability)
                      for b in config.radio_loss]
        self._reorder = ([(r.start_s, r.end_s, r.extra_delay_s) for r in config.radio_reorder]
                         if reorder else [])

    @property
    def active(self) -> bool:
        return bool(self._loss or self._reorder)

    def down(self, t: float, vehicle: int) -> bool:
        """True when a loss window of probability 1 covers ``vehicle`` at ``t``."""
        return any(m[vehicle] and p >= 1.0 and _in(t, s, e) for m, s, e, p in self._loss)

    def lose(self, t: float, vehicle: int) -> bool:
        """Whether the packet sent to ``vehicle`` at ``t`` is lost to a burst (draws only in one)."""
        for m, s, e, p in self._loss:
            if m[vehicle] and _in(t, s, e) and (p >= 1.0 or self._rng.random() < p):
                return True
        return False

    def extra_delay(self, t: float) -> float:
        """Extra delay of a packet sent at ``t``, s (0 outside reorder windows)."""
        extra = 0.0
        for s, e, d in self._reorder:
            if _in(t, s, e):
                extra += self._rng.uniform(0.0, d)
        return extra


class SolverFaults:
    """Makes the planner's QP back end ``solver`` fail or lie during the ``solver`` windows of a
    :class:`FaultsConfig`, on the time of ``clock`` (the lab's simulated time), for one run.

    :meth:`install` wraps the back end in ``qpsolvers``' table of solve functions (every call
    of ``qpsolvers.solve_problem(..., solver=solver)`` goes through it); :meth:`uninstall` puts
    the original back. Use as a context manager, or call both; ``calls`` and ``corrupted``
    count what happened.
    """

    def __init__(self, faults: Sequence[SolverFault], solver: str, clock: Callable[[], float],
                 rng: np.random.Generator) -> None:
        self.faults = tuple(faults)
        self.solver = solver
        self.clock = clock
        self._rng = rng
        self._original: Callable[..., Any] | None = None
        self.calls = 0
        self.corrupted = 0

    def install(self) -> "SolverFaults":
        if not self.faults or self._original is not None:
            return self
        from qpsolvers.solvers import solve_function

        if self.solver not in solve_function:
            raise ValueError(f"solver {self.solver!r} is not installed; cannot inject faults into it")
        self._original = solve_function[self.solver]
        original = self._original

        def faulty(problem, **kwargs):
            self.calls += 1
            t = self.clock()
            mode = None
            for f in self.faults:
                if _in(t, f.start_s, f.end_s) and self._rng.random() < f.probability:
                    mode = f.mode
                    break
            if mode is None:
                return original(problem, **kwargs)
            self.corrupted += 1
            if mode == "fail":
                from qpsolvers import Solution

                sol = Solution(problem)
                sol.found = False
                return sol
            sol = original(problem, **kwargs)
            n = problem.P.shape[0]
            x = sol.x if sol.x is not None else np.zeros(n)
            scale = 10.0 * (1.0 + float(np.max(np.abs(x)))) if len(x) else 10.0
            sol.x = np.asarray(x, dtype=float) + self._rng.normal(0.0, scale, n)
            sol.found = True
            return sol

        solve_function[self.solver] = faulty
        log.warning("fault rehearsal: QP solver %r wrapped (%d windows)", self.solver, len(self.faults))
        return self

    def uninstall(self) -> None:
        if self._original is None:
            return
        from qpsolvers.solvers import solve_function

        solve_function[self.solver] = self._original
        self._original = None
        log.info("QP solver %r restored after %d calls, %d corrupted", self.solver, self.calls,
                 self.corrupted)

    def __enter__(self) -> "SolverFaults":
        return self.install()

    def __exit__(self, *exc: Any) -> None:
        self.uninstall()
