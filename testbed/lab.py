"""The whole simulated lab in lockstep: PyBullet world, vehicles with their onboard software,
simulated VICON, radio link, IMUs and room cameras.

Plain API (the simulation backend ``hil.backends.sim`` wraps it into the ``Fleet`` interface)::

    lab = Lab(LabConfig(world=WorldConfig(vehicles=(VehicleStart("cf1", (0, 0, 0)), ...))), seed=1)
    # optional: starts=... (overrides world.vehicles), rng=Generator, client_id=an open PyBullet
    # client (e.g. a GUI one); the Lab then leaves it connected on close
    lab.names                      # vehicle names, the order of every array below
    lab.time                       # simulated time, s (starts at 0)
    lab.step()                     # one physics step (1 / world.physics_hz s)
    lab.advance_to(t)              # step until lab.time >= t - dt/2
    lab.arm(names=None)            # -> {name: reason} of the vehicles that refused ({} = all armed)
    lab.takeoff(altitude_m, names=None), lab.land(names), lab.hold(names), lab.offboard(names)
    lab.kill(names=None)           # emergency stop: motors off at once
    lab.send_setpoints(positions, velocities, accelerations, yaws, names=None)   # via the radio
    lab.poses()                    # GroundPoses: latest VICON sample per vehicle on the ground side
    lab.vicon_samples()            # ViconSamples that arrived on the ground since the last call
    lab.status()                   # tuple of VehicleState (armed, in_air, mode, degraded, ...)
    lab.events()                   # [(time, name, kind, detail)] from the onboard software; forgets
    lab.frames()                   # camera Frames captured (at each camera's rate) since last call
    lab.capture(camera=0)          # a Frame now
    lab.truth                      # testbed.truth.Truth: true states and contacts (never for guidance)
    lab.close()

Data flow of one :meth:`Lab.step` at time ``t`` (the state after the previous step):

1. VICON captures a frame if one is due, at its nominal time (the true poses interpolated
   between this step and the previous one); the frames that have arrived at the ground by ``t``
   are kept for :meth:`poses` / :meth:`vicon_samples` and forwarded, each sent at its own arrival
   time, to each vehicle over its own radio link (``forward_mocap_by_radio``, the PX4
   motion-capture set-up: ground computer to vehicle over MAVLink), or straight to the vehicles.
2. Radio packets due by ``t`` are delivered: setpoints to the onboard setpoint registers, poses to
   the onboard estimator, each with its true delivery time (between two steps). Latencies are
   therefore exact, not rounded to the step: VICON's 6 ms plus the radio's 10 ms arrive on board
   16 ms after the capture (the estimator fuses a pose at the first IMU sample after it arrived,
   against its own state interpolated at the capture time).
3. Each vehicle's IMU is sampled from the true motion; the onboard software (estimator, modes,
   controller, mixer; :class:`drones.onboard.Onboard`) produces rotor-speed commands.
4. The world advances one physics step with them.

Cameras that are due render first, showing the state at ``t``, stamped ``t``.

Fault rehearsal (``LabConfig.faults``, :mod:`testbed.faults`): the VICON and both radio links
get their scheduled faults; a motor failure stops one rotor at its time (``lab.injected`` lists
what was applied); an arm refusal makes that vehicle's autopilot refuse to arm.

Commands (arm, take-off, land, hold, kill) are acknowledged MAVLink commands on a real vehicle,
retried until answered; here they act at once and return the vehicle's answer. Only the setpoint
stream and forwarded poses cross the lossy, late radio. Randomness: one ``numpy.random.Generator``
(from ``seed`` or given) spawns independent children for VICON, the two radio links and the IMUs;
the same seed and the same calls reproduce a run bit for bit.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from drones.config import spec
from drones.control import ControllerConfig, load_controller
from drones.estimator import EstimatorConfig
from drones.imu import Imu, ImuConfig
from drones.onboard import Onboard, OnboardConfig
from testbed.camera import Camera, CameraConfig, Frame
from testbed.faults import FaultsConfig, RadioFaults, ViconFaults
from testbed.radio import RadioConfig, RadioLink
from testbed.truth import Truth
from testbed.vicon import Vicon, ViconConfig, ViconSamples
from testbed.world import VehicleStart, World, WorldConfig

__all__ = ["LabConfig", "Lab", "GroundPoses", "VehicleState"]

log = logging.getLogger(__name__)

_EPS_T = 1e-9  # s, as testbed.vicon


@dataclass(frozen=True)
class LabConfig:
    """Configuration of the simulated lab (each part validated by its own dataclass)."""

    world: WorldConfig = field(default_factory=WorldConfig)
    vicon: ViconConfig = field(default_factory=ViconConfig)
    radio: RadioConfig = field(default_factory=RadioConfig)
    forward_mocap_by_radio: bool = True
    imu: ImuConfig = field(default_factory=ImuConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    onboard: OnboardConfig = field(default_factory=OnboardConfig)
    controller: ControllerConfig | None = None  # None: the vehicle file's [controller] tuning
    # The autopilot's idea of the vehicle's mass over the true one (a heavier battery, a camera
    # mount: real vehicles never match their parameter file). The integrator takes up the error.
    onboard_mass_scale: float = field(default=1.0, metadata=spec(ge=0.5, le=1.5))
    cameras: tuple[CameraConfig, ...] = ()
    faults: FaultsConfig = field(default_factory=FaultsConfig)  # scheduled fault rehearsal


@dataclass(frozen=True)
class GroundPoses:
    """Latest VICON sample of each vehicle on the ground side (like ``hil.interface.PoseSnapshot``).

    ``positions`` (N, 3) m, ``quaternions`` (N, 4) xyzw, ``capture_times`` / ``arrival_times``
    (N,) s; ``valid`` (N,) False for a vehicle never seen (its entries are NaN).
    """

    positions: np.ndarray
    quaternions: np.ndarray
    capture_times: np.ndarray
    arrival_times: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True)
class VehicleState:
    """One vehicle's status as its autopilot reports it."""

    name: str
    armed: bool
    in_air: bool
    mode: str  # drones.onboard.MODE_NAMES
    degraded: bool  # onboard estimator without usable motion capture
    mocap_age_s: float  # onboard: now - capture time of the last fused pose (inf if none)
    setpoint_age_s: float  # onboard: now - arrival of the last setpoint (inf if none)


class Lab:
    """The simulated lab (see the module docstring)."""

    def __init__(
        self,
        config: LabConfig | None = None,
        seed: int | None = None,
        rng: np.random.Generator | None = None,
        starts: Sequence[VehicleStart] | None = None,
        client_id: int | None = None,
    ) -> None:
        self.config = config or LabConfig()
        if rng is None:
            rng = np.random.default_rng(seed)
        self.rng = rng
        r_vicon, r_radio, r_mocap, r_imu = rng.spawn(4)
        c = self.config
        self.world = World(c.world, starts=starts, client_id=client_id)
        self.names = self.world.names
        self.n = self.world.n
        self.model = self.world.model
        dt = self.world.dt
        controller = c.controller or load_controller(self.model.name)
        believed = self.model
        if c.onboard_mass_scale != 1.0:
            believed = dataclasses.replace(self.model, mass_kg=self.model.mass_kg * c.onboard_mass_scale)
        self.onboard = Onboard(believed, self.n, dt, controller, c.estimator, c.onboard)
        self.imu = Imu(self.n, dt, c.imu, r_imu)
        vicon_faults = radio_faults = mocap_faults = None
        self._motor_failures: list[tuple[float, int, int]] = []
        if c.faults:  # own generators, spawned after the others: a fault-free run is unchanged
            r_fv, r_fr, r_fm = rng.spawn(3)
            vicon_faults = ViconFaults(c.faults, self.names, r_fv)
            radio_faults = RadioFaults(c.faults, self.names, r_fr)
            mocap_faults = RadioFaults(c.faults, self.names, r_fm, reorder=False)
            index = {name: i for i, name in enumerate(self.names)}
            self.onboard.arm_refusals = {index[a.vehicle]: a.reason for a in c.faults.arm_refusals}
            self._motor_failures = sorted((m.time_s, index[m.vehicle], m.rotor)
                                          for m in c.faults.motor_failures)
        self.vicon = Vicon(c.vicon, self.n, r_vicon, names=self.names, faults=vicon_faults)
        self.radio = RadioLink(c.radio, self.n, r_radio, names=self.names, faults=radio_faults)
        self.mocap_link = (RadioLink(c.radio, self.n, r_mocap, names=self.names, faults=mocap_faults)
                           if c.forward_mocap_by_radio else None)
        self.injected: list[tuple[float, str, str]] = []  # faults applied to the vehicles
        self.cameras = [Camera(self.world.client_id, cc, name=f"camera{i}") for i, cc in enumerate(c.cameras)]
        self._index = {name: i for i, name in enumerate(self.names)}
        n = self.n
        self._g_pos = np.full((n, 3), np.nan)
        self._g_quat = np.full((n, 4), np.nan)
        self._g_cap = np.full(n, -np.inf)  # -inf = never seen (NaN in poses())
        self._g_arr = np.full(n, np.nan)
        self._g_valid = np.zeros(n, dtype=bool)
        self._samples: list[ViconSamples] = []
        self._frames: list[Frame] = []
        self._event_cursor = 0
        self.keep_vicon_samples = True  # set False if nobody reads vicon_samples()
        self._previous: tuple[float, np.ndarray, np.ndarray] | None = None  # last step's poses

    # --- time ---
    @property
    def time(self) -> float:
        """Simulated time, s."""
        return self.world.time

    @property
    def dt(self) -> float:
        """Physics step, s."""
        return self.world.dt

    @property
    def truth(self) -> Truth:
        """Ground truth (true states, contacts, room exits); not for the guidance stack."""
        return self.world.truth

    def step(self) -> None:
        """One physics step (see the module docstring)."""
        world, onboard = self.world, self.onboard
        t = world.time
        for cam in self.cameras:  # the frame shows the state at t, stamped t
            frame = cam.capture_if_due(t)
            if frame is not None:
                self._frames.append(frame)
        vicon = self.vicon
        if vicon.due(t):
            vicon.update(t, world.positions, world.quaternions, self._previous)
        self._previous = (t, world.positions, world.quaternions)  # arrays replaced, never written
        if vicon.next_arrival_time <= t + _EPS_T:
            arrived = vicon.arrived(t)
            self._ground_update(arrived)
            if self.mocap_link is None:
                onboard.receive_mocap(arrived.vehicle, arrived.capture_times, arrived.positions,
                                      arrived.quaternions, arrival_times=arrived.arrival_times)
            else:  # the ground forwards each pose the moment it arrives
                at = arrived.arrival_times  # in arrival order: one time if first and last agree
                self.mocap_link.send_many(float(at[0]) if at[0] == at[-1] else at, arrived.vehicle,
                                          _pose_payloads(arrived))
        self._deliver(t)
        gyro, accel = self.imu.measure(world.rotations, world.angular_velocities, world.accelerations)
        commands = onboard.step(t, gyro, accel)
        while self._motor_failures and self._motor_failures[0][0] <= t:
            _, i, rotor = self._motor_failures.pop(0)
            world.motors.fail(i, rotor)
            self.injected.append((t, self.names[i], f"rotor {rotor} failed"))
            log.warning("fault rehearsal: rotor %d of %s failed at %.2f s", rotor, self.names[i], t)
        world.step(commands, onboard.armed)

    def advance_to(self, t: float) -> None:
        """Step until ``time >= t`` (within half a step)."""
        half = 0.5 * self.dt
        while self.world.time + half < t:
            self.step()

    def _ground_update(self, s: ViconSamples) -> None:
        if self.keep_vicon_samples:
            self._samples.append(s)
        # Samples are in arrival order: the last one of each vehicle is its newest.
        v = s.vehicle
        newer = s.capture_times >= self._g_cap[v]
        if np.count_nonzero(newer) == len(v):  # the usual case: one new frame
            p, q, cap, arr = s.positions, s.quaternions, s.capture_times, s.arrival_times
        else:
            v, rows = v[newer], np.flatnonzero(newer)
            p, q = s.positions[rows], s.quaternions[rows]
            cap, arr = s.capture_times[rows], s.arrival_times[rows]
        self._g_pos[v] = p
        self._g_quat[v] = q
        self._g_cap[v] = cap
        self._g_arr[v] = arr
        self._g_valid[v] = True

    def _deliver(self, t: float) -> None:
        onboard = self.onboard
        d = self.radio.deliver_arrays(t)
        if len(d):
            s = np.asarray(d.payloads)  # (K, 10) rows of [position, velocity, acceleration, yaw]
            onboard.set_setpoints(d.vehicle, s[:, 0:3], s[:, 3:6], s[:, 6:9], s[:, 9],
                                  stamps=d.sent_time, arrival_times=d.delivery_time)
        if self.mocap_link is not None:
            d = self.mocap_link.deliver_arrays(t)
            if len(d):
                s = np.asarray(d.payloads)  # (K, 8) rows of [capture time, position, quaternion]
                onboard.receive_mocap(d.vehicle, s[:, 0], s[:, 1:4], s[:, 4:8],
                                      arrival_times=d.delivery_time)

    # --- commands ---
    def _select(self, names: Sequence[str] | str | None) -> np.ndarray:
        if names is None:
            return np.arange(self.n)
        if isinstance(names, str):
            names = (names,)
        try:
            return np.array([self._index[nm] for nm in names], dtype=int)
        except KeyError as exc:
            raise KeyError(f"unknown vehicle {exc.args[0]!r}; vehicles: {', '.join(self.names)}") from None

    def _named(self, refused: dict[int, str]) -> dict[str, str]:
        return {self.names[i]: why for i, why in refused.items()}

    def arm(self, names: Sequence[str] | str | None = None) -> dict[str, str]:
        """Arm; returns ``{name: reason}`` of vehicles that refused (no fresh pose, moving)."""
        return self._named(self.onboard.arm(self._select(names)))

    def takeoff(self, altitude_m: float, names: Sequence[str] | str | None = None) -> dict[str, str]:
        """Take off to ``altitude_m`` above the present position; returns refusals."""
        return self._named(self.onboard.takeoff(altitude_m, self._select(names)))

    def land(self, names: Sequence[str] | str | None = None) -> dict[str, str]:
        """Land and disarm on touch-down; returns refusals (vehicles not in the air)."""
        return self._named(self.onboard.land(self._select(names)))

    def hold(self, names: Sequence[str] | str | None = None) -> dict[str, str]:
        """Hold the present position, ignoring setpoints until :meth:`offboard`."""
        return self._named(self.onboard.hold(self._select(names)))

    def offboard(self, names: Sequence[str] | str | None = None) -> dict[str, str]:
        """Follow setpoints again after a commanded :meth:`hold`."""
        return self._named(self.onboard.offboard(self._select(names)))

    def kill(self, names: Sequence[str] | str | None = None) -> None:
        """Emergency stop: motors off at once."""
        self.onboard.kill(self._select(names))

    def send_setpoints(
        self,
        positions: np.ndarray,
        velocities: np.ndarray | None = None,
        accelerations: np.ndarray | None = None,
        yaws: np.ndarray | None = None,
        names: Sequence[str] | str | None = None,
    ) -> np.ndarray:
        """Send setpoints (world frame; rows in ``names`` order, default all) over the radio.

        ``positions`` m, ``velocities`` m/s, ``accelerations`` m/s^2, (K, 3); ``yaws`` (K,) rad.
        Returns (K,) bool: which packets left (False: lost on the link, never delivered).
        """
        idx = self._select(names)
        k = len(idx)
        pos = np.asarray(positions, dtype=float).reshape(k, 3)
        vel = np.zeros((k, 3)) if velocities is None else np.asarray(velocities, float).reshape(k, 3)
        acc = np.zeros((k, 3)) if accelerations is None else np.asarray(accelerations, float).reshape(k, 3)
        yaw = np.zeros(k) if yaws is None else np.asarray(yaws, dtype=float).reshape(k)
        rows = np.column_stack((pos, vel, acc, yaw))  # the radio payloads, one row a vehicle
        if not np.isfinite(rows).all():
            raise ValueError("setpoints must be finite numbers")
        return self.radio.send_many(self.time, idx, rows)

    # --- what the ground sees ---
    def poses(self) -> GroundPoses:
        """Latest VICON sample of each vehicle that has arrived on the ground."""
        cap = np.where(self._g_valid, self._g_cap, np.nan)
        return GroundPoses(self._g_pos.copy(), self._g_quat.copy(), cap, self._g_arr.copy(),
                           self._g_valid.copy())

    def vicon_samples(self) -> ViconSamples:
        """Every VICON sample that arrived on the ground since the last call, in arrival order."""
        out, self._samples = self._samples, []
        if not out:
            return ViconSamples.empty()
        if len(out) == 1:
            return out[0]
        return ViconSamples(*(np.concatenate([getattr(s, f) for s in out]) for f in
                              ("vehicle", "positions", "quaternions", "capture_times", "arrival_times")))

    def status(self) -> tuple[VehicleState, ...]:
        """Each vehicle's autopilot status, in ``names`` order."""
        ob = self.onboard
        t = self.time
        armed, in_air, degraded = ob.armed, ob.in_air, ob.degraded()
        modes = ob.mode_names()
        mocap_age = t - ob.estimator.last_capture
        sp_age = t - ob.sp_time
        return tuple(VehicleState(nm, bool(armed[i]), bool(in_air[i]), modes[i], bool(degraded[i]),
                                  float(mocap_age[i]), float(sp_age[i]))
                     for i, nm in enumerate(self.names))

    def events(self) -> list[tuple[float, str, str, str]]:
        """Onboard events (time s, vehicle name, kind, detail) since the last call."""
        new = self.onboard.events[self._event_cursor:]
        self._event_cursor = len(self.onboard.events)
        return [(t, self.names[i], kind, detail) for t, i, kind, detail in new]

    def frames(self) -> list[Frame]:
        """Camera frames rendered at the cameras' rates since the last call."""
        out, self._frames = self._frames, []
        return out

    def capture(self, camera: int = 0) -> Frame:
        """Render a frame of camera ``camera`` now."""
        if not self.cameras:
            raise ValueError("this lab has no cameras (LabConfig.cameras is empty)")
        return self.cameras[camera].capture(self.time)

    @property
    def body_ids(self) -> dict[str, int]:
        """PyBullet body id of each vehicle (for camera segmentation masks)."""
        return dict(zip(self.names, self.world.bodies))

    def close(self) -> None:
        """Release the physics client; safe to call twice."""
        self.world.close()

    def __enter__(self) -> "Lab":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _pose_payloads(s: ViconSamples) -> np.ndarray:
    """The radio payloads forwarding the samples ``s``: (M, 8) rows of [capture time s,
    position m, quaternion xyzw]."""
    return np.column_stack((s.capture_times, s.positions, s.quaternions))
