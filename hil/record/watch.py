"""A fleet whose reports are recorded: what :meth:`hil.record.recorder.BagRecorder.watch` returns.

:class:`WatchedFleet` has the methods of every Fleet and nothing more. It records every
``status()`` answer, notes which events its ``events()`` returned (source "fleet"; the run
loop's own are "run"), records the poses the run reads (on ``/tf``; on ``/vicon/`` too unless
the recorder has the backend's arrivals tap, which has every sample the ground station got: a
simulated lab's) and, without a tap, every sample the ground station could see on ``/vicon/``,
by reading ``poses()`` every ``mocap_poll_s`` of its clock's sleeps; and it hands out poses whose capture and
arrival times are on the bag's ns grid (:func:`hil.record.recorder.on_ns_grid`): the numbers the run
loop computes with are the ones the bag holds, so a replay reproduces them exactly.
"""

from __future__ import annotations

import numpy as np

from hil.interface import (
    Clock,
    Fleet,
    FleetProxy,
    PollingClock,
    PoseSnapshot,
    SafetyEvent,
    VehicleStatus,
)
from hil.record.recorder import BagRecorder
from hil.record.samples import on_ns_grid

__all__ = ["WatchedFleet"]


class WatchedFleet(FleetProxy):
    """``fleet`` with its reports recorded by ``recorder`` (see the module docstring)."""

    def __init__(self, fleet: Fleet, recorder: BagRecorder, mocap_poll_s: float = 0.0) -> None:
        super().__init__(fleet)
        self._rec = recorder
        self._polled = b""  # the capture times of the last poll
        self._clock = PollingClock(fleet.clock, mocap_poll_s, self._poll) if mocap_poll_s > 0 else fleet.clock

    def _snapshot(self, s: PoseSnapshot) -> PoseSnapshot:
        """``s`` on the ns grid, in arrays of its own (the recorder keeps them)."""
        return PoseSnapshot(np.array(s.positions, dtype=float), np.array(s.quaternions, dtype=float),
                            on_ns_grid(s.capture_times), on_ns_grid(s.arrival_times), np.array(s.valid, dtype=bool))

    def _poll(self) -> None:
        s = self._inner.poses()
        key = np.asarray(s.capture_times).tobytes()
        if key != self._polled and not self._rec.closed:  # new samples since the last poll
            self._polled = key
            self._rec.record_mocap(self._inner.names, self._snapshot(s), seen=False)

    @property
    def clock(self) -> Clock:
        return self._clock

    def poses(self) -> PoseSnapshot:
        snap = self._snapshot(self._inner.poses())
        self._rec.note_read(snap)
        return snap

    def status(self) -> tuple[VehicleStatus, ...]:
        st = self._inner.status()
        if not self._rec.closed:
            self._rec.record_status(self._inner.clock.now(), st)
        return st

    def events(self) -> list[SafetyEvent]:
        evs = self._inner.events()
        self._rec.note_fleet_events(evs)  # the previous call's are handled by now
        return evs
