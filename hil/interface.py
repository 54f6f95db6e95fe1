"""The one surface the guidance stack flies through: :class:`Fleet` and its :class:`Clock`.

Every backend (simulation, ideal double integrators, MAVSDK to PX4 vehicles, bag replay)
implements exactly these methods and no others, so an experiment written against ``Fleet``
runs unchanged on any of them. ``tests/test_interface_parity.py`` enforces it.

Conventions, for every array here:

- world frame ENU-like, z up, metres, seconds, radians (as VICON reports);
- quaternions in ``(x, y, z, w)`` order, body to world;
- arrays are indexed like :attr:`Fleet.names` (row ``i`` is vehicle ``names[i]``);
- every time comes from the fleet's :class:`Clock` (simulated seconds in simulation,
  monotonic wall seconds since the fleet started on hardware).
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "Clock",
    "Fleet",
    "FleetError",
    "FleetProxy",
    "LinkState",
    "MocapArrivals",
    "PollingClock",
    "PoseSnapshot",
    "SafetyEvent",
    "SetpointBatch",
    "VehicleStatus",
]


class FleetError(RuntimeError):
    """A fleet command was refused or failed (the message says which vehicle and why)."""


@runtime_checkable
class Clock(Protocol):
    """Time as the ground station sees it.

    In simulation :meth:`sleep` *is* the simulation loop: it advances the physics in lockstep,
    deterministically. On hardware it is the monotonic wall clock.
    """

    def now(self) -> float:
        """Current time, s."""
        ...

    def sleep(self, dt: float) -> None:
        """Let ``dt`` seconds pass (``dt >= 0``)."""
        ...

    def sleep_until(self, t: float) -> None:
        """Let time pass until ``now() >= t`` (returns at once if already past)."""
        ...


class LinkState(enum.Enum):
    """The ground station's view of a vehicle's link."""

    CONNECTED = "connected"
    LOST = "lost"  # no heartbeat (or no radio) for longer than the backend's limit


@dataclass(frozen=True)
class PoseSnapshot:
    """The latest motion-capture sample of every vehicle.

    ``positions`` (N, 3) m and ``quaternions`` (N, 4) xyzw in the world frame;
    ``capture_times`` and ``arrival_times`` (N,) s on the fleet clock; ``valid`` (N,) is False
    for a vehicle never seen (its other entries are NaN). A sample is not refreshed while the
    vehicle is occluded: its age is ``now - capture_time``.
    """

    positions: np.ndarray
    quaternions: np.ndarray
    capture_times: np.ndarray
    arrival_times: np.ndarray
    valid: np.ndarray

    def age(self, now: float) -> np.ndarray:
        """Age of each vehicle's sample at ``now``, s (``inf`` for a vehicle never seen)."""
        return np.where(self.valid, now - self.capture_times, np.inf)


@dataclass(frozen=True)
class MocapArrivals:
    """Motion-capture samples in the order they reached the ground station: ``vehicle`` (M,)
    rows of :attr:`Fleet.names`, ``positions`` (M, 3) m and ``quaternions`` (M, 4) xyzw in the
    world frame, ``capture_times`` and ``arrival_times`` (M,) s on the fleet clock. Not part of
    :class:`Fleet`: what a backend's tap (``hil.backends.Backend.mocap_arrivals``) hands the
    bag recorder, every sample since its previous call."""

    vehicle: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray
    capture_times: np.ndarray
    arrival_times: np.ndarray


@dataclass(frozen=True)
class SetpointBatch:
    """Setpoints for the vehicles in ``names`` order, world frame.

    ``positions`` m, ``velocities`` m/s, ``accelerations`` m/s^2, all (N, 3); ``yaws`` (N,) rad
    about z from the x axis. ``mask`` (N,) says which rows to send (default: all).
    """

    positions: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray
    yaws: np.ndarray
    mask: np.ndarray | None = None

    @classmethod
    def hold(cls, positions: np.ndarray, yaws: np.ndarray | None = None) -> "SetpointBatch":
        """Setpoints that hold ``positions`` at rest."""
        p = np.asarray(positions, dtype=float)
        zeros = np.zeros_like(p)
        y = np.zeros(len(p)) if yaws is None else np.asarray(yaws, dtype=float)
        return cls(p, zeros, zeros.copy(), y)


@dataclass(frozen=True)
class VehicleStatus:
    """One vehicle's link and health as the ground station knows it."""

    name: str
    link: LinkState
    armed: bool
    in_air: bool
    mode: str  # backend's flight mode name, e.g. "offboard", "hold", "land", "manual"
    mocap_age_s: float  # age of the latest motion-capture sample (inf if never seen)
    healthy: bool  # the vehicle's own pre-flight/health checks pass


@dataclass(frozen=True)
class SafetyEvent:
    """Something the operator must know about: time (fleet clock, s), vehicle, kind, detail."""

    time: float
    vehicle: str
    kind: str  # e.g. "link_lost", "geofence_clip", "stale_mocap", "takeoff_refused"
    detail: str = ""
    data: dict = field(default_factory=dict)


@runtime_checkable
class Fleet(Protocol):
    """The vehicles, as the ground station flies them. Same methods on every backend."""

    @property
    def names(self) -> tuple[str, ...]:
        """The vehicles' names, in the order of every array of this interface."""
        ...

    @property
    def clock(self) -> Clock:
        """The clock every timestamp of this fleet comes from."""
        ...

    def poses(self) -> PoseSnapshot:
        """The latest motion-capture sample of each vehicle."""
        ...

    def status(self) -> tuple[VehicleStatus, ...]:
        """Link and health of each vehicle, in ``names`` order."""
        ...

    def arm(self) -> None:
        """Arm every vehicle; raises :class:`FleetError` naming any that refused."""
        ...

    def takeoff(self, altitude_m: float) -> None:
        """Take off to ``altitude_m`` above the start position (world z up). Refused with
        :class:`FleetError` while any vehicle has no fresh motion-capture pose."""
        ...

    def send_setpoints(self, setpoints: SetpointBatch) -> None:
        """Stream setpoints (rate-limited and geofenced by the backend)."""
        ...

    def hold(self, names: tuple[str, ...] | None = None) -> None:
        """Hold position (all vehicles, or those named)."""
        ...

    def resume(self, names: tuple[str, ...] | None = None) -> None:
        """Follow streamed setpoints again after a commanded :meth:`hold` (all vehicles, or
        those named; a vehicle that is landing, lost or on the ground is not resumed)."""
        ...

    def land(self, names: tuple[str, ...] | None = None) -> None:
        """Land (all vehicles, or those named)."""
        ...

    def emergency_stop(self) -> None:
        """Stop every vehicle's motors at once."""
        ...

    def events(self) -> list[SafetyEvent]:
        """Safety events since the last call (and forget them)."""
        ...

    def close(self) -> None:
        """Release links and threads; safe to call twice."""
        ...


class FleetProxy:
    """A :class:`Fleet` that passes every call to ``inner``; wrappers (pacing, recording)
    subclass it and override only what they change, so they keep the whole interface."""

    def __init__(self, inner: Fleet) -> None:
        self._inner = inner

    @property
    def names(self) -> tuple[str, ...]:
        return self._inner.names

    @property
    def clock(self) -> Clock:
        return self._inner.clock

    def poses(self) -> PoseSnapshot:
        return self._inner.poses()

    def status(self) -> tuple[VehicleStatus, ...]:
        return self._inner.status()

    def arm(self) -> None:
        self._inner.arm()

    def takeoff(self, altitude_m: float) -> None:
        self._inner.takeoff(altitude_m)

    def send_setpoints(self, setpoints: SetpointBatch) -> None:
        self._inner.send_setpoints(setpoints)

    def hold(self, names: tuple[str, ...] | None = None) -> None:
        self._inner.hold(names)

    def resume(self, names: tuple[str, ...] | None = None) -> None:
        self._inner.resume(names)

    def land(self, names: tuple[str, ...] | None = None) -> None:
        self._inner.land(names)

    def emergency_stop(self) -> None:
        self._inner.emergency_stop()

    def events(self) -> list[SafetyEvent]:
        return self._inner.events()

    def close(self) -> None:
        self._inner.close()


class WallClock:
    """Monotonic wall time in seconds since the fleet started."""

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    @property
    def dt(self) -> float:
        """0: wall time is continuous (the lockstep clocks give their step here)."""
        return 0.0

    def now(self) -> float:
        return time.monotonic() - self._t0

    def sleep(self, dt: float) -> None:
        if dt < 0 or not math.isfinite(dt):
            raise ValueError(f"sleep needs a finite dt >= 0 s, got {dt}")
        time.sleep(dt)

    def sleep_until(self, t: float) -> None:
        while True:
            left = t - self.now()
            if left <= 0:
                return
            time.sleep(left)


class PollingClock:
    """A fleet's clock whose sleeps call ``poll`` every ``period`` s of the way; it ends every
    sleep where the fleet's clock alone would."""

    def __init__(self, clock: Clock, period: float, poll: Callable[[], None]) -> None:
        self._clock = clock
        self._period = period
        self._poll = poll

    @property
    def dt(self) -> float:
        return float(getattr(self._clock, "dt", 0.0) or 0.0)

    def now(self) -> float:
        return self._clock.now()

    def sleep(self, dt: float) -> None:
        if dt < 0 or not math.isfinite(dt):
            raise ValueError(f"sleep needs a finite dt >= 0 s, got {dt}")
        self.sleep_until(self._clock.now() + dt)

    def sleep_until(self, t: float) -> None:
        start = self._clock.now()
        i = 1
        while True:  # the targets step from the start, so the loop ends whatever the clock rounds to
            target = min(t, start + i * self._period)
            self._clock.sleep_until(target)
            self._poll()
            if target >= t:
                return
            i += 1
