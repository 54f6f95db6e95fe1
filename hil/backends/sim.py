"""The simulation backend: the PyBullet lab (``testbed.lab.Lab``) in lockstep behind ``Fleet``.

The ground side sees only what a real ground computer sees: poses from the simulated VICON as
they arrive, and setpoints that cross the simulated radio (late, sometimes lost). The truth of
the simulation never appears in the ``Fleet`` interface: :func:`make_sim_fleet` returns it as a
separate object (``testbed.truth.Truth``) for tests and reports.

:meth:`SimFleet.clock` is the simulation loop: ``sleep`` steps the physics (one
``Lab.step`` per physics step), deterministically. Setpoints are rate-limited in simulated time
(``setpoint_rate_hz``, the newest kept and sent at the next slot) exactly as the MAVSDK backend
limits them in wall time.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from drones.config import spec
from hil.backends.safety import (
    EventLog,
    Geofence,
    GeofenceConfig,
    names_mask,
    takeoff_refusal,
)
from hil.interface import (
    FleetError,
    LinkState,
    MocapArrivals,
    PoseSnapshot,
    SafetyEvent,
    SetpointBatch,
    VehicleStatus,
)
from hil.run.config import Experiment
from testbed.camera import Camera
from testbed.faults import SolverFaults
from testbed.lab import Lab, LabConfig
from testbed.pictures import RunPictures
from testbed.truth import Truth
from testbed.world import VehicleStart, WorldConfig

__all__ = ["SimTruth", "lab_config", "make_sim", "SimClock", "SimConfig", "SimFleet", "make_sim_fleet"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimConfig:
    """Ground-side settings of the simulation backend (the lab has its own ``LabConfig``)."""

    setpoint_rate_hz: float = field(default=30.0, metadata=spec(ge=2.0, le=500.0, unit="Hz"))
    mocap_max_age_s: float = field(default=0.5, metadata=spec(gt=0.0, le=10.0, unit="s"))
    link_timeout_s: float = field(default=1.0, metadata=spec(gt=0.0, le=30.0, unit="s",
                                  doc="radio down this long: the vehicle is reported lost"))
    geofence: GeofenceConfig = GeofenceConfig()


class SimClock:
    """Simulated time of a lab; :meth:`sleep` advances the physics in whole steps."""

    def __init__(self, lab: Lab, step) -> None:
        self._lab = lab
        self._step = step

    @property
    def dt(self) -> float:
        """The physics step, s (recorded in bags so that a replay reproduces the same times)."""
        return self._lab.dt

    def now(self) -> float:
        return self._lab.time

    def sleep(self, dt: float) -> None:
        if dt < 0 or not math.isfinite(dt):
            raise ValueError(f"sleep needs a finite dt >= 0 s, got {dt}")
        self.sleep_until(self.now() + dt)

    def sleep_until(self, t: float) -> None:
        tol = 1e-6 * self._lab.dt
        while self._lab.time < t - tol:
            self._step()


class SimFleet:
    """A ``Fleet`` over a :class:`testbed.lab.Lab` (see the module docstring).

    Commands are acknowledged at once (the lab's vehicles answer immediately); refusals raise
    :class:`FleetError` naming each vehicle and its reason. Setpoints apply to vehicles that
    have finished their take-off; :meth:`hold` and :meth:`land` of a vehicle last until its
    next :meth:`takeoff`.
    """

    def __init__(self, lab: Lab, config: SimConfig = SimConfig(), *, owns_lab: bool = False) -> None:
        self._lab = lab
        self._cfg = config
        self._names = tuple(lab.names)
        self._clock = SimClock(lab, self._step)
        self._log = EventLog()
        self._fence = Geofence(config.geofence, self._names)
        n = len(self._names)
        self._latched = np.zeros(n, dtype=bool)
        self._pending: SetpointBatch | None = None
        self._pending_mask = np.zeros(n, dtype=bool)
        self._last_sent = np.full(n, -math.inf)
        self._period = 1.0 / config.setpoint_rate_hz
        self._owns_lab = owns_lab
        self._closed = False
        self._down_since = np.full(n, math.inf)
        self._lost = np.zeros(n, dtype=bool)
        self._next_check = 0.0

    # --- Fleet ---------------------------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        return self._names

    @property
    def clock(self) -> SimClock:
        return self._clock

    def poses(self) -> PoseSnapshot:
        g = self._lab.poses()
        return PoseSnapshot(g.positions, g.quaternions, g.capture_times, g.arrival_times, g.valid)

    def status(self) -> tuple[VehicleStatus, ...]:
        age = self.poses().age(self._clock.now())
        return tuple(
            VehicleStatus(s.name, LinkState.LOST if self._lost[i] else LinkState.CONNECTED, s.armed, s.in_air,
                          s.mode, float(age[i]), not s.degraded and not self._lost[i])
            for i, s in enumerate(self._lab.status())
        )

    def arm(self) -> None:
        self._check_open()
        self._raise("arm", self._lab.arm())

    def takeoff(self, altitude_m: float) -> None:
        self._check_open()
        if not (0.0 < altitude_m < 100.0):
            raise ValueError(f"take-off altitude must be in (0, 100) m, got {altitude_m}")
        msg = takeoff_refusal(self._names, self.poses(), self._clock.now(), self._cfg.mocap_max_age_s, self._log)
        if msg:
            raise FleetError(msg)
        self._raise("take-off", self._lab.takeoff(altitude_m))
        self._lab.offboard()  # release commanded holds: setpoints apply again after the climb
        self._latched[:] = False
        self._pending_mask[:] = False

    def send_setpoints(self, setpoints: SetpointBatch) -> None:
        self._check_open()
        sp = self._fence.apply(setpoints, self._clock.now(), self._log)
        n = len(self._names)
        mask = np.ones(n, dtype=bool) if sp.mask is None else np.asarray(sp.mask, dtype=bool)
        mask &= ~self._latched & ~self._lost
        self._pending = sp if self._pending is None else _merge(self._pending, sp, mask)
        self._pending_mask |= mask
        self._flush()

    def hold(self, names: tuple[str, ...] | None = None) -> None:
        self._check_open()
        mask = self._mask(names)
        self._latched |= mask
        self._pending_mask &= ~mask
        self._lab.hold(self._sel(mask))  # a vehicle on the ground has nothing to hold

    def resume(self, names: tuple[str, ...] | None = None) -> None:
        self._check_open()
        in_air = np.array([s.in_air and s.mode != "land" for s in self._lab.status()])
        mask = self._mask(names) & in_air & ~self._lost
        self._latched &= ~mask
        self._lab.offboard(self._sel(mask))

    def land(self, names: tuple[str, ...] | None = None) -> None:
        self._check_open()
        mask = self._mask(names)
        self._latched |= mask
        self._pending_mask &= ~mask
        self._lab.land(self._sel(mask))

    def emergency_stop(self) -> None:
        self._lab.kill()
        self._latched[:] = True
        self._pending_mask[:] = False
        for name in self._names:
            self._log.add(SafetyEvent(self._clock.now(), name, "emergency_stop", "motors stopped"))

    def events(self) -> list[SafetyEvent]:
        for t, name, kind, detail in self._lab.events():
            self._log.add(SafetyEvent(t, name, kind, detail))
        return self._log.drain()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._owns_lab:
            self._lab.close()

    # --- internals -----------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise FleetError("fleet is closed")

    def _mask(self, names: tuple[str, ...] | None) -> np.ndarray:
        return names_mask(self._names, names)

    def _sel(self, mask: np.ndarray) -> list[str]:
        return [self._names[i] for i in np.flatnonzero(mask)]

    def _raise(self, what: str, refused: dict[str, str]) -> None:
        if refused:
            now = self._clock.now()
            for name, why in refused.items():
                self._log.add(SafetyEvent(now, name, "command_failed", f"{what}: {why}", {"command": what}))
            raise FleetError(f"{what} refused: " + ", ".join(f"{k} ({v})" for k, v in refused.items()))

    def _flush(self) -> None:
        if self._pending is None:
            return
        now = self._clock.now()
        due = self._pending_mask & (now - self._last_sent >= self._period - 1e-9)
        if not due.any():
            return
        sp = self._pending
        idx = np.flatnonzero(due)
        self._lab.send_setpoints(np.asarray(sp.positions)[idx], np.asarray(sp.velocities)[idx],
                                 np.asarray(sp.accelerations)[idx], np.asarray(sp.yaws)[idx],
                                 names=[self._names[i] for i in idx])
        self._last_sent[idx] = now
        self._pending_mask[idx] = False

    def _step(self) -> None:
        self._lab.step()
        if self._pending_mask.any():
            self._flush()
        if self._lab.time >= self._next_check:
            self._next_check = self._lab.time + 0.05
            self._monitor_links()

    def _monitor_links(self) -> None:
        """The radio as the ground sees it: down for ``link_timeout_s`` -> lost, others hold."""
        t = self._lab.time
        radio = self._lab.radio
        down = np.array([radio.link_down(t, i) for i in range(len(self._names))])
        self._down_since = np.where(down, np.minimum(self._down_since, t), math.inf)
        lost_now = down & (t - self._down_since >= self._cfg.link_timeout_s) & ~self._lost
        restored = self._lost & ~down
        for i in np.flatnonzero(restored):
            self._log.add(SafetyEvent(t, self._names[i], "link_restored", "radio back; vehicle stays latched"))
        self._lost &= down
        if not lost_now.any():
            return
        self._lost |= lost_now
        gone = self._sel(lost_now)
        for i in np.flatnonzero(lost_now):
            self._log.add(SafetyEvent(t, self._names[i], "link_lost",
                                      f"radio down for {t - self._down_since[i]:.2f} s",
                                      {"silent_s": float(t - self._down_since[i])}))
        in_air = np.array([s.in_air for s in self._lab.status()])
        others = ~self._lost & ~self._latched & in_air
        if others.any():
            self._latched |= others
            self._pending_mask &= ~others
            self._lab.hold(self._sel(others))
            for i in np.flatnonzero(others):
                self._log.add(SafetyEvent(t, self._names[i], "hold", f"holding: link to {gone} lost"))


def _merge(old: SetpointBatch, new: SetpointBatch, mask: np.ndarray) -> SetpointBatch:
    """Rows of ``new`` where ``mask``, else rows of ``old``."""
    m3 = mask[:, None]
    return SetpointBatch(
        np.where(m3, new.positions, old.positions),
        np.where(m3, new.velocities, old.velocities),
        np.where(m3, new.accelerations, old.accelerations),
        np.where(mask, new.yaws, old.yaws),
    )


def make_sim_fleet(
    lab_config: LabConfig | None = None,
    config: SimConfig = SimConfig(),
    *,
    seed: int | None = None,
    rng: np.random.Generator | None = None,
    starts: Sequence[VehicleStart] | None = None,
) -> tuple[SimFleet, Truth]:
    """A lab built from ``lab_config`` (and ``starts``), wrapped as a fleet; and its truth.

    The fleet owns the lab (``close`` releases it). The truth object is for tests and reports
    only: true states, contacts and room exits, never for the guidance stack.
    """
    lab = Lab(lab_config, seed=seed, rng=rng, starts=starts)
    return SimFleet(lab, config, owns_lab=True), lab.truth

class SimTruth:
    """The lab's ground truth, as the run report reads it (never given to the guidance)."""

    def __init__(self, truth: Truth) -> None:
        self._truth = truth

    def positions(self) -> np.ndarray:
        return np.asarray(self._truth.state().positions, dtype=float)

    def quaternions(self) -> np.ndarray:
        return np.asarray(self._truth.state().quaternions, dtype=float)

    def velocities(self) -> np.ndarray:
        """True velocities (N, 3), m/s, world frame."""
        return np.asarray(self._truth.state().velocities, dtype=float)

    def angular_velocities(self) -> np.ndarray:
        """True angular velocities (N, 3), rad/s, world frame."""
        return np.asarray(self._truth.state().angular_velocities, dtype=float)

    def contacts(self) -> list[dict]:
        return [{"time": round(c.start_time, 4), "bodies": [c.body_a, c.body_b], "kind": c.kind,
                 "impact_speed_m_s": round(c.impact_speed_m_s, 4)}
                for c in self._truth.collisions()]

    def min_separation(self) -> float:
        """Smallest distance between two airborne vehicles at any physics step, m."""
        return float(self._truth.min_separation_m)


def lab_config(exp: Experiment) -> LabConfig:
    """The lab of ``exp``: room, bars, vehicles on the floor, VICON and radio."""
    starts = tuple(
        VehicleStart(name, tuple(float(x) for x in p), float(yaw))
        for name, p, yaw in zip(exp.names, exp.start_positions(), exp.start_yaws())
    )
    world = WorldConfig(vehicle=exp.vehicles.model, room=exp.room, bars=exp.bars, vehicles=starts,
                        history_every=0)
    return LabConfig(world=world, vicon=exp.vicon, radio=exp.radio, faults=exp.faults)


def make_pictures(exp: Experiment, client_id: int, body_ids: Sequence[int]) -> RunPictures:
    """The run's video and time-lapse from a room camera fitted to the room (unless the
    experiment places it), with the bins, bars and targets of ``exp`` marked."""
    from drones.model import load_vehicle
    from testbed.overlay import Overlay, SceneMarkers

    out = exp.outputs
    camera = Camera(client_id, out.camera.fitted(exp.room.lo_m, exp.room.hi_m), name="room")
    bins, pi = np.zeros((0, 4)), np.zeros(0)
    if exp.psg is not None:
        lo, hi = exp.psg.grid.boxes()
        bins = np.column_stack([lo[:, :2], hi[:, :2]])
        pi = exp.formation_pi(exp.psg.formation)
    bars = np.column_stack([exp.bars_xy, np.full(len(exp.bars_xy), exp.planner.obstacle_radius)])
    scene = SceneMarkers(exp.room.lo_m, exp.room.hi_m, bins, pi, bars)
    model = load_vehicle(exp.vehicles.model)
    overlay = Overlay(camera, scene, exp.names, model.arm_length_m, model.prop_radius_m)
    goals = np.array(exp.vehicles.goals_m, float).reshape(-1, 3) if exp.mode != "psg_mpc" else None
    return RunPictures(camera, body_ids, overlay, exposures=out.timelapse_exposures,
                       video_speed=out.video_speed, timelapse=out.timelapse, video=out.video,
                       targets=goals if goals is not None and len(goals) else None)


def make_sim(exp: Experiment, gui: bool = False):
    from hil.backends import Backend

    client_id = None
    if gui:  # pragma: no cover - needs a display, never in tests
        import pybullet

        client_id = pybullet.connect(pybullet.GUI)
    lab = Lab(lab_config(exp), seed=exp.seed, client_id=client_id)
    lab.keep_vicon_samples = False
    fleet = SimFleet(lab, SimConfig(
        setpoint_rate_hz=min(500.0, max(2.0, exp.setpoint_rate_hz)),
        geofence=GeofenceConfig(lo=exp.room.lo_m, hi=exp.room.hi_m),
    ), owns_lab=True)
    out = exp.outputs
    pictures = None
    if out.timelapse or out.video:
        pictures = make_pictures(exp, lab.world.client_id, [lab.body_ids[n] for n in exp.names])
    solver_faults = SolverFaults(exp.faults.solver, exp.planner.solver, clock=lambda: lab.time,
                                 rng=np.random.default_rng([exp.seed, 0x5F417])).install()
    return Backend(fleet=fleet, truth=SimTruth(lab.truth), pictures=pictures,
                   close=solver_faults.uninstall, mocap_arrivals=_arrivals_tap(lab))


def _arrivals_tap(lab: Lab) -> Callable[[], MocapArrivals | None]:
    """The lab's ground-station arrivals, for the bag: every VICON sample delivered since the
    previous call (the lab keeps them from the first call on), or None."""
    def arrivals() -> MocapArrivals | None:
        if not lab.keep_vicon_samples:
            lab.keep_vicon_samples = True
        s = lab.vicon_samples()
        if not len(s):
            return None
        return MocapArrivals(s.vehicle, s.positions, s.quaternions, s.capture_times, s.arrival_times)

    return arrivals
