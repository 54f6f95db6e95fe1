"""Runs as ROS 2 bags: :class:`BagRecorder` records one as the run goes, in the run's process.

The bag is a rosbag2 directory (``metadata.yaml`` + one ``.mcap`` file), bag format version 8,
MCAP storage with zstd chunks; topics and types in :mod:`hil.record.messages`. The recorder
checks and copies what it is given and queues it; the bag writer (:mod:`hil.record.writer`,
rosbags' ``Writer``) writes the queue in batches: which motion-capture samples are new
(:mod:`hil.record.samples`), the rows of the messages written every tick
(:mod:`hil.record.batches`) and their bytes (:mod:`hil.record.encode`, :mod:`hil.record.layout`)
are worked out for a whole batch at once. What the bag says about its run:
:mod:`hil.record.metadata`.

Time: every stamp is ``time_origin_ns`` plus the fleet clock in integer ns, and every time the
run loop is handed through :meth:`BagRecorder.watch` is on that ns grid, so the bag holds
exactly the numbers the run saw and a replay reproduces it bit for bit.

Crash safety: SIGINT/SIGTERM/SIGHUP become exceptions (:mod:`hil.record.signals`, deferred
while a record is being queued or written) so the ``with`` block, or the ``atexit`` hook, closes
the bag, queue included; if the process dies anyway (SIGKILL, a power cut), every chunk the
flusher thread closed (each ``flush_interval_s`` of wall time) is read by
``read_bag(path, recover=True)``.
"""

from __future__ import annotations

import atexit
import json
import logging
import math
import os
import re
import threading
import time
import weakref
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from hil.interface import Clock, Fleet, MocapArrivals, PoseSnapshot, SafetyEvent, SetpointBatch, VehicleStatus
from hil.record.contents import BagError, Contact, InfeasibleEvent, MocapSamples, SignalExit, as_contact, json_default
from hil.record import metadata
from hil.record.messages import load_msg_definitions
from hil.record.scene import Scene
from hil.record.samples import block_of, on_ns_grid
from hil.record.signals import SignalGuard
from hil.record.writer import BagWriter, WriterConfig

__all__ = ["BagRecorder", "on_ns_grid"]

log = logging.getLogger(__name__)

_NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
_WALL_POLL_S = 0.005  # motion capture polled on a wall clock (s)
_OPEN: "set[BagRecorder]" = set()  # kept alive until closed, so the exit hook closes them


def _close_open_recorders() -> None:
    for rec in list(_OPEN):
        try:
            rec.close(outcome="exit", detail="closed by the interpreter's exit hook")
        except Exception:  # at exit, nothing to raise to
            log.exception("closing bag %s at exit failed", rec.path)


atexit.register(_close_open_recorders)


class BagRecorder:
    """Writes a run's ROS 2 bag as the run goes (see the module docstring).

    ``path`` is the bag directory to create (it must not exist); ``names`` the vehicles in the
    order of every array the run loop passes; ``experiment_text`` the experiment file's text,
    ``seed`` the run's seed; ``scene`` (:func:`hil.record.scene.scene_of`) the room a viewer
    draws. ``time_origin_ns`` is the bag time of fleet-clock t = 0: by default 0 for simulated
    runs (ROS sim time) and the wall-clock epoch time of fleet t = 0 otherwise. ``clock``
    stamps ``/run/info``, ``/run/end`` and when the run saw each motion-capture sample;
    ``clock_step_s`` is the lockstep clock's step (0 for a wall clock), which a replay needs.

    Use it as a context manager (or call :meth:`close`); the exception that ends a ``with``
    block is recorded in ``/run/end``. With ``handle_signals`` (main thread only), SIGINT
    raises KeyboardInterrupt and SIGTERM/SIGHUP raise :class:`SignalExit`.
    """

    def __init__(self, path: str | os.PathLike, names: Sequence[str], *, experiment_name: str = "",
                 experiment_text: str = "", seed: int = 0, backend: str = "", simulated: bool = False,
                 time_origin_ns: int | None = None, clock: Clock | None = None, clock_step_s: float = 0.0,
                 start_time: float | None = None, project_version: str | None = None,
                 flush_interval_s: float = 1.0, handle_signals: bool = True, scene: Scene | None = None) -> None:
        self._path = Path(path)
        self._names = tuple(names)
        bad = [n for n in self._names if not _NAME_RE.match(n)]
        if bad or not self._names or len(set(self._names)) != len(self._names):
            raise BagError(f"{self._path}: vehicle names must be unique ROS names ([A-Za-z][A-Za-z0-9_]*), "
                           f"got {list(self._names)}" + (f" (invalid: {bad})" if bad else ""))
        if not (isinstance(seed, (int, np.integer)) and 0 <= int(seed) < 2**64):
            raise BagError(f"{self._path}: seed must be an integer in [0, 2^64), got {seed!r}")
        if time_origin_ns is None:
            time_origin_ns = 0 if simulated else time.time_ns() - (round(clock.now() * 1e9) if clock else 0)
        if int(time_origin_ns) < 0:
            raise BagError(f"{self._path}: time_origin_ns must be >= 0, got {time_origin_ns}")
        if not (flush_interval_s > 0):
            raise BagError(f"{self._path}: flush_interval_s must be > 0 s, got {flush_interval_s}")
        if self._path.exists():
            raise BagError(f"cannot create bag {self._path}: it exists already")
        if not self._path.parent.is_dir():
            raise BagError(f"cannot create bag {self._path}: no folder {self._path.parent}")
        self._index = {n: i for i, n in enumerate(self._names)}
        self._label_idx: dict[tuple[str, ...], tuple[int, ...]] = {}
        self._all = np.arange(len(self._names), dtype=np.int64)
        self._origin = int(time_origin_ns)
        self._clock = clock
        self._simulated = bool(simulated)
        self._lock = threading.RLock()
        self._guard = SignalGuard(f"bag {self._path}")
        self._closed = False
        self._watched: "weakref.WeakSet[Fleet]" = weakref.WeakSet()  # the fleets watch() made
        self._fleet_events: dict[int, SafetyEvent] = {}
        version = metadata.project_version() if project_version is None else project_version
        t0 = float(start_time) if start_time is not None else (clock.now() if clock is not None else 0.0)
        info, custom = metadata.run_metadata(self._names, experiment_name, experiment_text, int(seed), version,
                                             backend, self._simulated, clock_step_s, self._origin)
        cfg = WriterConfig(self._path, self._names, self._simulated, load_msg_definitions(), custom, info,
                           self._ns(t0), float(flush_interval_s), scene, self._origin)
        try:
            self._bag = BagWriter(cfg, self._lock)
        except BagError:
            raise
        except Exception as err:
            raise BagError(f"cannot create bag {self._path}: {type(err).__name__}: {err}") from err
        self._enc = self._bag.enc
        self._ticks = self._enc.ticks
        self._final_count = 0
        _OPEN.add(self)
        if handle_signals:
            self._guard.install()

    # --- properties ---------------------------------------------------------------------------
    @property
    def path(self) -> Path:
        """The bag directory."""
        return self._path

    @property
    def names(self) -> tuple[str, ...]:
        return self._names

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def message_count(self) -> int:
        """Messages recorded so far."""
        with self._lock:
            return self._bag.count if not self._closed else self._final_count

    # --- the recording API --------------------------------------------------------------------
    def record_mocap(self, data: PoseSnapshot | MocapSamples | Sequence[str], snapshot: PoseSnapshot | None = None,
                     rows: np.ndarray | None = None, *, seen: bool = True) -> None:
        """Record motion-capture samples. Three forms:

        - ``record_mocap(snapshot)``: rows in the recorder's ``names`` order; a vehicle's sample
          is recorded when valid and captured after every one of it recorded before (an occluded
          vehicle repeats its last sample; vicon_bridge publishes nothing then);
        - ``record_mocap(names, snapshot, rows=None)``: the same with rows labelled by ``names``;
          ``rows`` (indices) limits it to those rows;
        - ``record_mocap(MocapSamples(...))``: every row as given.

        Each sample goes to its ``/vicon/`` topic at its arrival time (with the arrivals tap of
        :meth:`watch`, from the tap instead) and, the first time the run sees it, to ``/tf`` at
        the clock's time now (``seen=False``: a background poll, not seen yet). Which samples
        are new is worked out when the queue is written (:mod:`hil.record.samples`)."""
        force = isinstance(data, MocapSamples)
        if force:
            labels = tuple(data.names)
        elif isinstance(data, PoseSnapshot):
            labels = self._names
        elif snapshot is not None:
            data, labels = snapshot, tuple(data)
        else:
            raise TypeError("record_mocap takes a PoseSnapshot, MocapSamples, or (names, snapshot, rows)")
        idx = self._all if labels == self._names else np.array(self._labels(labels, "mocap"), dtype=np.int64)
        m = len(idx)
        caps = np.array(data.capture_times, dtype=float)  # copies: written later
        block = block_of(idx, data, caps, rows, force, vicon=force or self._bag.tap is None, where=str(self._path))
        if seen or force:
            if self._clock is not None:
                tf_ns = self._ns(self._clock.now())
            else:  # no clock: when the newest of them was captured
                tf_ns = self._ns(float(np.max(caps[block.valid & np.isfinite(caps)], initial=0.0)))
            block = block._replace(tf_ns=tf_ns)
        if m:
            self._tick(self._ticks.mocap, block)

    def record_setpoints(self, time_s: float, names: Sequence[str], batch: SetpointBatch) -> None:
        """Record the setpoints sent at ``time_s`` (fleet clock, s); ``names`` label the batch's
        rows; rows outside ``batch.mask`` were not sent and are skipped."""
        labels = tuple(names)
        idx = self._labels(labels, "setpoints")
        n = len(labels)
        vals = np.empty((n, 10))  # one copy: written later
        try:
            vals[:, 0:3] = np.reshape(batch.positions, (n, 3))
            vals[:, 3:6] = np.reshape(batch.velocities, (n, 3))
            vals[:, 6:9] = np.reshape(batch.accelerations, (n, 3))
            vals[:, 9] = np.reshape(batch.yaws, n)
            sent = None if batch.mask is None else np.array(batch.mask, dtype=bool).reshape(n)
        except ValueError as err:
            raise BagError(f"{self._path}: setpoints for {n} vehicles: {err}") from err
        self._tick(self._ticks.setpoints, self._ns(time_s), idx, vals, sent)

    def record_psg(self, time_s: float, iteration: int, hellinger_distance: float, current_bins: np.ndarray,
                   target_bins: np.ndarray, xi: np.ndarray | None = None, agents: Sequence[str] | None = None) -> None:
        """Record one PSG iteration. Bins (N,) int, -1 = outside the grid; ``agents`` labels the
        rows (default: the vehicles when N matches, else "0".."N-1"). The scene's targets follow."""
        cur = np.array(current_bins, dtype=np.int32).reshape(-1)  # copies: written later
        tgt = np.array(target_bins, dtype=np.int32).reshape(-1)
        if cur.shape != tgt.shape:
            raise BagError(f"{self._path}: current_bins {cur.shape} and target_bins {tgt.shape} differ")
        if agents is None:
            agents = self._names if len(cur) == len(self._names) else [str(i) for i in range(len(cur))]
        if len(agents) != len(cur):
            raise BagError(f"{self._path}: {len(agents)} agent names for {len(cur)} bins")
        x = np.zeros(0) if xi is None else np.array(xi, dtype=np.float64).reshape(-1)
        if x.size not in (0, cur.size):
            raise BagError(f"{self._path}: xi has {x.size} entries for {cur.size} agents")
        ns = self._ns(time_s)
        names = [str(s) for s in agents]

        def write() -> None:
            self._enc.psg(ns, int(iteration), float(hellinger_distance), names, cur, tgt, x)
            self._bag.new_targets(ns, tgt)

        self._do(write)

    def record_plan(self, time_s: float, vehicle: str, trajectory: Any) -> None:
        """Record a plan for ``vehicle`` made at ``time_s``: ``trajectory`` has ``times`` (K,) s
        and ``positions``/``velocities``/``accelerations`` (K, 3) (a ``guidance.trajectory.Trajectory``)."""
        self._check_vehicle(vehicle)
        times = np.asarray(trajectory.times, dtype=np.float64).reshape(-1)
        k = len(times)
        arrays = []
        for nm in ("positions", "velocities", "accelerations"):
            arr = np.asarray(getattr(trajectory, nm), dtype=np.float64)
            if arr.shape != (k, 3):
                raise BagError(f"{self._path}: plan {nm} of {vehicle} is {arr.shape}, expected ({k}, 3)")
            arrays.append(arr.tolist())
        if not np.all(np.isfinite(times)):
            raise BagError(f"{self._path}: plan time must be finite, got {times}")
        times_ns = np.rint(times * 1e9).astype(np.int64) + self._origin
        if k and times_ns.min() < 0:
            raise BagError(f"{self._path}: plan time {times.min()} s is before the bag's time origin")
        self._do(self._enc.plan, self._ns(time_s), self._index[vehicle], times_ns.tolist(), *arrays)

    def record_event(self, event: SafetyEvent | InfeasibleEvent) -> None:
        """Record a safety event (``hil.interface.SafetyEvent``) or an :class:`InfeasibleEvent`
        (a SafetyEvent of kind ``"infeasible:<reason>"`` is recorded as an InfeasibleEvent)."""
        ns = self._ns(event.time)
        if isinstance(event, SafetyEvent) and event.kind.startswith("infeasible:"):
            event = InfeasibleEvent(event.time, event.vehicle, str(event.data.get("stage", "planner")),
                                    event.kind.split(":", 1)[1], event.detail, int(event.data.get("iteration", 0)))
        if isinstance(event, SafetyEvent):
            data = json.dumps(event.data or {}, default=json_default, sort_keys=True)
            self._do(self._enc.safety, ns, event.vehicle, event.kind, event.detail, data, self._event_source(event))
        elif isinstance(event, InfeasibleEvent):
            self._do(self._enc.infeasible, ns, event.vehicle, event.stage, event.reason, event.detail,
                     int(event.iteration))
        else:
            raise TypeError(f"record_event takes a SafetyEvent or InfeasibleEvent, not {type(event).__name__}")

    def record_status(self, time_s: float, statuses: Iterable[VehicleStatus]) -> None:
        """Record the vehicles' link and health as ``Fleet.status()`` returned them at ``time_s``."""
        rows = []
        for st in statuses:
            self._check_vehicle(st.name)
            rows.append((st.name, st.link.value, bool(st.armed), bool(st.in_air), str(st.mode),
                         float(st.mocap_age_s), bool(st.healthy)))
        self._do(self._enc.status, self._ns(time_s), rows)

    def record_truth(self, time_s: float, names: Sequence[str], positions: np.ndarray,
                     quaternions: np.ndarray | None = None, velocities: np.ndarray | None = None,
                     angular_velocities: np.ndarray | None = None, contacts: Iterable[Contact | dict] = ()) -> None:
        """Record the simulator's ground truth at ``time_s`` for the vehicles ``names`` (rows):
        ``positions`` (N, 3) m, ``quaternions`` (N, 4) xyzw, ``velocities`` and
        ``angular_velocities`` (N, 3) m/s and rad/s, world frame. Poses go on ``/tf``
        (``truth/<name>``), with the velocities on ``/truth/<name>/odom`` when any is given (what
        is not given is logged as NaN: not known). Only for a recorder made with ``simulated=True``."""
        if not self._simulated:
            raise BagError(f"{self._path}: ground truth recorded in a bag of a non-simulated run")
        idx = self._labels(tuple(names), "truth")
        n = len(idx)
        p, q, v, w = (None if a is None else self._copy(a, n, k, "truth") for a, k in
                      ((positions, 3), (quaternions, 4), (velocities, 3), (angular_velocities, 3)))
        self._tick(self._ticks.truth, self._ns(time_s), idx, p, q, v, w)
        if contacts:
            self._do(self._write_contacts, self._contacts(contacts))

    def _write_contacts(self, cs: Sequence[tuple]) -> None:
        for c in cs:
            self._enc.contact(*c)

    def record_contacts(self, contacts: Iterable[Contact | dict]) -> None:
        """Record physics contacts (simulated runs only): :class:`Contact` objects or dicts with
        ``time`` s and ``bodies`` (two names), optionally ``position`` (3,) m and ``normal_force`` N."""
        if not self._simulated:
            raise BagError(f"{self._path}: contacts recorded in a bag of a non-simulated run")
        self._do(self._write_contacts, self._contacts(contacts))

    def watch(self, fleet: Fleet, mocap_poll_s: float | None = None,
              arrivals: Callable[[], MocapArrivals | None] | None = None) -> Fleet:
        """``fleet`` with what it reports recorded (:class:`hil.record.watch.WatchedFleet`): its
        ``status()`` answers, the origin of its events, every motion-capture sample it makes
        available, and its poses' times on the bag's ns grid. Motion capture: with the
        backend's ``arrivals`` tap (:attr:`hil.backends.Backend.mocap_arrivals`), every sample it
        hands out, taken each time the queue is written, in the recording thread (the tap's
        samples wait in the backend until then); without one, ``poses()`` polled every
        ``mocap_poll_s`` (default the lockstep clock's step, or 5 ms on a wall clock: half a
        frame at 100 Hz)."""
        from hil.record.watch import WatchedFleet

        if mocap_poll_s is None:
            mocap_poll_s = float(getattr(fleet.clock, "dt", 0.0) or 0.0) or _WALL_POLL_S
        if not (mocap_poll_s >= 0 and math.isfinite(mocap_poll_s)):
            raise BagError(f"{self._path}: mocap_poll_s must be >= 0 s, got {mocap_poll_s}")
        if arrivals is not None:
            with self._lock:
                if self._bag.tap is not None:
                    raise BagError(f"{self._path}: a second arrivals tap: the bag has one")
                arrivals()  # the tap starts here: what arrived before is not this bag's
                self._bag.tap = arrivals
        watched = WatchedFleet(fleet, self, 0.0 if arrivals is not None else mocap_poll_s)
        self._watched.add(watched)
        return watched

    def note_read(self, snapshot: PoseSnapshot) -> None:
        """The run read ``snapshot`` (rows in ``names`` order, arrays the recorder may keep) from
        a fleet :meth:`watch` made: recorded as ``record_mocap(snapshot)`` does, at the clock's
        time now, when the queue is next written (call it from the recording thread only: it
        takes no lock; nothing once the bag is closed)."""
        if not self._closed:  # its place in the bag's order taken now
            self._bag.reads.append((self._enc.reserve(), self._clock.now() if self._clock is not None else None,
                                    snapshot))

    def watches(self, fleet: Fleet) -> bool:
        """Whether ``fleet`` is one :meth:`watch` made: it records the poses read from it."""
        return fleet in self._watched

    def note_fleet_events(self, events: Sequence[SafetyEvent]) -> None:
        """The events the watched fleet's ``events()`` just returned (recorded with source "fleet")."""
        self._fleet_events = {id(e): e for e in events}

    def flush(self) -> None:
        """Have everything recorded so far written and handed to the disk (the chunk closed)."""
        with self._lock:
            if self._closed:
                raise BagError(f"bag {self._path} is closed")
            self._guard.busy += 1
            try:
                self._bag.flush()
            except Exception as err:
                self._fail(err)
            finally:
                self._guard.busy -= 1
        self._guard.raise_pending()

    def close(self, outcome: str | None = None, detail: str = "") -> None:
        """Write ``/run/end`` and close the bag (summary, footer, ``metadata.yaml``); returns when
        it is on disk. Safe to call twice. ``outcome`` defaults to "completed" (or the signal)."""
        import signal

        with self._lock:
            if self._closed:
                return
            self._guard.busy += 1
            try:
                if outcome is None:
                    outcome = signal.Signals(self._guard.seen).name if self._guard.seen else "completed"
                t_end = self._clock.now() if self._clock is not None else None
                ns = self._ns(t_end) if t_end is not None else None
                try:
                    self._bag.close(outcome, detail, ns)
                    self._final_count = self._bag.enc.count
                except Exception as err:
                    raise BagError(f"closing bag {self._path} failed: {type(err).__name__}: {err}") from err
                finally:
                    self._closed = True
                    _OPEN.discard(self)
                    self._guard.restore()
                log.info("bag %s closed: %d messages, outcome %s", self._path, self._final_count, outcome)
            finally:
                self._guard.busy -= 1
        self._guard.raise_pending()

    def __enter__(self) -> "BagRecorder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        import signal

        if exc_type is None:
            self.close()
        elif issubclass(exc_type, KeyboardInterrupt):
            self.close("SIGINT", "KeyboardInterrupt")
        elif issubclass(exc_type, SignalExit):
            self.close(signal.Signals(exc.signum).name, f"exit status {exc.code}")
        else:
            self.close("exception", f"{exc_type.__name__}: {exc}")

    # --- internals ----------------------------------------------------------------------------
    def _do(self, write: Callable[..., Any], *args: Any) -> None:
        """Queue ``write(*args)``, made when the queue is written (:meth:`BagWriter.add
        <hil.record.writer.BagWriter.add>`)."""
        self._hand(self._bag.add, write, args)

    def _tick(self, queue: Callable[..., Any], *args: Any) -> None:
        """``queue(seq, *args)`` now: a :class:`hil.record.batches.TickQueue` method, that keeps
        the arrays ``args`` (:meth:`BagWriter.tick <hil.record.writer.BagWriter.tick>`)."""
        self._hand(self._bag.tick, queue, args)

    def _hand(self, how: Callable[[Callable[..., Any], tuple], None], write: Callable[..., Any], args: tuple) -> None:
        """Hand a record to the open bag (``how(write, args)``; the arguments must not change
        afterwards); signals wait until it is done. A failure (a full disk, ...) closes the bag
        with outcome "exception" and raises :class:`BagError`."""
        guard = self._guard
        with self._lock:
            if self._closed:
                raise BagError(f"bag {self._path} is closed")
            if self._bag.error is not None:
                self._fail(self._bag.error)
            guard.busy += 1
            try:
                how(write, args)
            except Exception as err:
                self._fail(err)
            finally:
                guard.busy -= 1
        if guard.busy == 0:
            guard.raise_pending()

    def _fail(self, err: Exception) -> None:
        log.error("bag %s: writing failed (%s: %s); closing it", self._path, type(err).__name__, err)
        self._closed = True
        _OPEN.discard(self)
        self._guard.restore()
        try:
            self._bag.close("exception", f"bag writer: {type(err).__name__}: {err}", None)
        except Exception:
            self._bag.abort()
        self._final_count = self._bag.enc.count
        raise BagError(f"writing bag {self._path} failed: {type(err).__name__}: {err}") from err

    def _event_source(self, event: SafetyEvent) -> str:
        if id(event) in self._fleet_events:
            return "fleet"
        return "run" if self._watched else ""  # a watched fleet's run

    def _contacts(self, contacts: Iterable[Contact | dict]) -> list[tuple]:
        return [(self._ns(c.time), c.body_a, c.body_b, tuple(map(float, c.position)), float(c.normal_force))
                for c in map(as_contact, contacts)]

    def _check_vehicle(self, name: str) -> None:
        if name not in self._index:
            raise BagError(f"{self._path}: unknown vehicle {name!r}; the bag records {list(self._names)}")

    def _labels(self, labels: tuple[str, ...], what: str) -> tuple[int, ...]:
        """The vehicle indices of ``labels`` (cached per labels)."""
        idx = self._label_idx.get(labels)
        if idx is None:
            unknown = sorted(set(labels) - set(self._index))
            if unknown:
                raise BagError(f"{self._path}: {what} of unknown vehicles {unknown}; "
                               f"the bag records {list(self._names)}")
            idx = self._label_idx[labels] = tuple(self._index[n] for n in labels)
        return idx

    def _copy(self, a: Any, n: int, k: int, what: str) -> np.ndarray:
        """A float copy of ``a`` as (n, k)."""
        try:
            return np.array(a, dtype=float).reshape(n, k)
        except ValueError as err:
            raise BagError(f"{self._path}: {what} of {n} vehicles: expected {n} x {k} values, "
                           f"got shape {np.shape(a)}") from err

    def _ns(self, t: float, what: str = "time") -> int:
        try:
            ns = self._origin + round(float(t) * 1e9)
        except (ValueError, OverflowError):
            raise BagError(f"{self._path}: {what} must be finite, got {t}") from None
        if ns < 0:
            raise BagError(f"{self._path}: {what} {t} s is before the bag's time origin")
        return ns
