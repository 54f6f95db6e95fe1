"""The onboard software of N vehicles: flight modes, estimator, controller and mixer, vectorised.

:class:`Onboard` is what runs on each vehicle's autopilot, for N vehicles of one model at once.
It is multi-rate, as PX4's modules are (each runs on its input topic's updates):

- every physics step (:meth:`Onboard.step`) the IMU sample is summed into the estimator's delta
  angle and delta velocity (PX4's ``ImuDownSampler`` in ``src/modules/ekf2/EKF``);
- every ``round(physics_hz / EstimatorConfig.filter_rate_hz)``-th step (120 Hz on the 240 Hz
  physics; EKF2 predicts every ``EKF2_PREDICT_US`` = 10 ms) the estimator predicts on the sums
  and fuses the motion-capture poses that arrived, the mode logic runs, and the position
  controller (``mc_pos_control``, run on each ``vehicle_local_position``) updates the attitude
  setpoint it then holds (a command between updates refreshes it at once);
- every ``control_every``-th step the attitude and rate control and the mixer
  (``mc_att_control``, ``mc_rate_control``) turn the held setpoint by the delta angle turned since
  the filter's update (EKF2's output predictor at the IMU rate) and give rotor-speed commands,
  held until the next control step.

With the default 240 Hz physics and ``control_every = 1`` the attitude control runs at 240 Hz,
one decision per physics step: a faster controller cannot act within a physics step, because
the rotor forces are held constant over it. For 480 Hz control, run the physics at 480 Hz
(``physics_hz`` of the world).

Modes: :mod:`drones.modes`.
"""

from __future__ import annotations

import math

import numpy as np

from drones.control import Controller, ControllerConfig
from drones.estimator import Estimator, EstimatorConfig
from drones.hover_thrust import HoverThrustEstimator
from drones.model import QuadrotorModel
from drones.modes import CAN_LOSE as _CAN_LOSE
from drones.modes import FLYING as _FLYING
from drones.modes import FLYING_MODES as _FLYING_MODES
from drones.modes import LANDING as _LANDING
from drones.modes import MODE_NAMES, Mode, OnboardConfig
from drones.rotations import yaw_of
from drones.takeoff import takeoff_reference

__all__ = ["OnboardConfig", "Onboard", "MODE_NAMES", "Mode"]


class Onboard:
    """Autopilot software of N vehicles of ``model``; physics step ``dt`` s."""

    def __init__(
        self,
        model: QuadrotorModel,
        n: int,
        dt: float,
        controller: ControllerConfig | None = None,
        estimator: EstimatorConfig | None = None,
        config: OnboardConfig | None = None,
    ) -> None:
        self.model = model
        self.n = int(n)
        self.dt = float(dt)
        self.config = config or OnboardConfig()
        self.estimator = Estimator(n, dt, estimator)
        self.controller = Controller(model, n, controller)
        n = self.n
        self.mode = np.zeros(n, dtype=int)
        self.prev_mode = np.zeros(n, dtype=int)
        self.hold_latched = np.zeros(n, dtype=bool)
        self.hold_point = np.zeros((n, 3))
        self.hold_yaw = np.zeros(n)
        self.takeoff_target = np.zeros((n, 3))
        self.takeoff_ref_z = np.zeros(n)
        self.takeoff_ref_v = np.zeros(n)
        self.takeoff_ref_a = np.zeros(n)
        self.degraded_since = np.full(n, np.inf)
        self.still_time = np.zeros(n)
        self.sp_position = np.zeros((n, 3))
        self.sp_velocity = np.zeros((n, 3))
        self.sp_acceleration = np.zeros((n, 3))
        self.sp_yaw = np.zeros(n)
        self.sp_time = np.full(n, -np.inf)
        self.sp_stamp = np.full(n, -np.inf)  # sender's time of the newest setpoint applied
        self.sp_dropped = np.zeros(n, dtype=np.int64)  # setpoints dropped as out of order
        self._out_of_order_reported = np.full(n, -np.inf)
        self.rotor_commands = np.zeros((n, 4))
        self.time = 0.0
        self._steps = 0
        self._idle = self.config.idle_speed_fraction * model.rotor_speed_max_rad_s
        self._pending: list[tuple[np.ndarray, ...]] = []  # (vehicles, capture, p, q, arrival)
        self.events: list[tuple[float, int, str, str]] = []  # (time, vehicle, kind, detail)
        self.arm_refusals: dict[int, str] = {}  # vehicle index -> why it refuses to arm
        self._rejecting = np.zeros(n, dtype=bool)  # the last pose of each vehicle was rejected
        self._cos_fail = float(np.cos(self.config.failure_tilt_rad))
        tau = self.config.hover_thrust_time_constant_s
        fdt = self.estimator.filter_dt
        self._hte_every = max(1, int(round(1.0 / (60.0 * fdt))))  # filter updates; ~60 Hz, as PX4's
        self.hover_thrust = HoverThrustEstimator(model, n, fdt * self._hte_every, tau) if tau > 0.0 else None
        self._updates = 0
        # Held between position-control updates: which vehicles fly, the commands of the others.
        self._flying = np.zeros(n, dtype=bool)
        self._all_flying = self._any_flying = False
        self._ground_commands = np.zeros((n, 4))
        self._dirty = True  # a command changed modes or targets: position control at the next step
        self._all = np.arange(n)
        self._zeros = np.zeros((n, 3))  # a setpoint of no velocity or acceleration (read only)

    # --- status ---
    @property
    def armed(self) -> np.ndarray:
        """(N,) bool: motors powered."""
        return (self.mode != Mode.DISARMED) & (self.mode != Mode.KILLED)

    @property
    def in_air(self) -> np.ndarray:
        """(N,) bool: in a flying mode (take-off to touch-down)."""
        return _FLYING[self.mode]

    def degraded(self) -> np.ndarray:
        """(N,) bool: the estimator has no usable motion capture."""
        return self.estimator.degraded(self.time)

    def mode_names(self) -> tuple[str, ...]:
        """Mode name of each vehicle."""
        return tuple(MODE_NAMES[m] for m in self.mode)

    # --- commands (index arrays or boolean masks select vehicles); return {index: reason} ---
    def _sel(self, which) -> np.ndarray:
        m = np.zeros(self.n, dtype=bool)
        if which is None:
            m[:] = True
        else:
            w = np.asarray(which)
            if w.dtype == bool:
                m[:] = w
            else:
                m[w.astype(int)] = True
        return m

    def _event(self, i: int, kind: str, detail: str = "") -> None:
        self.events.append((self.time, int(i), kind, detail))

    def arm(self, which=None) -> dict[int, str]:
        """Arm the selected vehicles (motors to idle on the ground)."""
        self._dirty = True
        sel = self._sel(which)
        refused: dict[int, str] = {}
        degraded = self.degraded()
        speed = np.linalg.norm(self.estimator.velocity, axis=1)
        for i in np.flatnonzero(sel):
            if self.mode[i] in (Mode.DISARMED, Mode.KILLED):
                if int(i) in self.arm_refusals:
                    refused[int(i)] = self.arm_refusals[int(i)]
                elif degraded[i]:
                    refused[int(i)] = "no fresh motion-capture pose"
                elif self.mode[i] == Mode.KILLED and speed[i] > 0.2:
                    refused[int(i)] = "killed and still moving"
                else:
                    self.mode[i] = Mode.IDLE
                    self.controller.reset_integral(np.arange(self.n) == i)
                    self.controller.mass[i] = self.model.mass_kg
                    if self.hover_thrust is not None:
                        self.hover_thrust.ground_z[i] = self.estimator.position[i, 2]
        return refused

    def takeoff(self, altitude_m: float, which=None) -> dict[int, str]:
        """Climb to ``altitude_m`` above the present position of each selected vehicle."""
        self._dirty = True
        sel = self._sel(which)
        refused: dict[int, str] = {}
        if not (0.0 < altitude_m <= self.config.max_takeoff_altitude_m):
            return {int(i): f"altitude {altitude_m} m outside (0, {self.config.max_takeoff_altitude_m}]"
                    for i in np.flatnonzero(sel)}
        degraded = self.degraded()
        for i in np.flatnonzero(sel):
            if self.mode[i] != Mode.IDLE:
                refused[int(i)] = ("not armed" if not self.armed[i] else "already in the air")
            elif degraded[i]:
                refused[int(i)] = "no fresh motion-capture pose"
            else:
                p = self.estimator.position[i]
                self.takeoff_target[i] = p + np.array([0.0, 0.0, altitude_m])
                self.takeoff_ref_z[i] = p[2]
                self.takeoff_ref_v[i] = self.takeoff_ref_a[i] = 0.0
                self.hold_yaw[i] = yaw_of(self.estimator.rotation[i:i + 1])[0]
                self.hold_latched[i] = False
                self.mode[i] = Mode.TAKEOFF
        return refused

    def _hold_here(self, mask: np.ndarray) -> None:
        if mask.any():
            self.hold_point[mask] = self.estimator.position[mask]
            self.hold_yaw[mask] = yaw_of(self.estimator.rotation[mask])

    def hold(self, which=None) -> dict[int, str]:
        """Hold the present (estimated) position; latched until :meth:`offboard`."""
        self._dirty = True
        sel = self._sel(which) & self.in_air
        refused = {int(i): "not in the air" for i in np.flatnonzero(self._sel(which) & ~self.in_air)}
        sel &= self.mode != Mode.FAILSAFE_HOLD
        self._hold_here(sel)
        self.mode[sel] = Mode.HOLD
        self.hold_latched[sel] = True
        return refused

    def offboard(self, which=None) -> dict[int, str]:
        """Release a commanded hold: the selected vehicles follow setpoints again."""
        self._dirty = True
        sel = self._sel(which)
        self.hold_latched[sel] = False
        refused = {int(i): "not in the air" for i in np.flatnonzero(sel & ~self.in_air)}
        return refused

    def land(self, which=None) -> dict[int, str]:
        """Descend and disarm on touch-down."""
        self._dirty = True
        sel = self._sel(which)
        refused = {int(i): "not in the air" for i in np.flatnonzero(sel & ~self.in_air)}
        go = sel & self.in_air & ~_LANDING[self.mode]
        self._hold_here(go)
        self.mode[go] = Mode.LAND
        self.still_time[go] = 0.0
        # Armed on the ground: landing means disarming.
        ground = sel & (self.mode == Mode.IDLE)
        self.mode[ground] = Mode.DISARMED
        return refused

    def kill(self, which=None) -> None:
        """Motors off at once."""
        self._dirty = True
        sel = self._sel(which)
        self.mode[sel] = Mode.KILLED

    def set_setpoints(self, vehicles, positions, velocities, accelerations, yaws,
                      stamps=None, arrival_times=None) -> None:
        """Setpoints that arrived now (world frame; vehicle indices (M,), arrays (M, 3), (M,)).

        ``stamps`` (M,) s, optional: the sender's time of each (MAVLink ``time_boot_ms``). A
        setpoint older than the newest one applied to its vehicle came late, out of order: it is
        dropped (counted in ``sp_dropped``) and reported (``setpoints_out_of_order``, at most
        once a second per vehicle). ``arrival_times`` (M,) s, optional: when each arrived
        (between two steps; default now), the start of its timeout.
        """
        v = np.asarray(vehicles, dtype=int)
        arrived = np.full(len(v), self.time) if arrival_times is None else np.asarray(arrival_times, float)
        if stamps is not None:
            stamps = np.asarray(stamps, dtype=float)
            keep = np.ones(len(v), dtype=bool)
            for k, i in enumerate(v.tolist()):
                if stamps[k] < self.sp_stamp[i]:
                    keep[k] = False
                    self.sp_dropped[i] += 1
                    if self.time - self._out_of_order_reported[i] >= 1.0:
                        self._out_of_order_reported[i] = self.time
                        self._event(i, "setpoints_out_of_order",
                                    f"setpoint sent {self.sp_stamp[i] - stamps[k]:.3f} s before the "
                                    "newest applied: dropped")
                else:
                    self.sp_stamp[i] = stamps[k]
            if not keep.all():
                v = v[keep]
                positions, velocities = np.asarray(positions)[keep], np.asarray(velocities)[keep]
                accelerations, yaws = np.asarray(accelerations)[keep], np.asarray(yaws)[keep]
                arrived = arrived[keep]
        # every vehicle, in order (a fleet's stream): slices, no indexing
        sel = slice(None) if len(v) == self.n and (self.n == 1 or (v == self._all).all()) else v
        self.sp_position[sel] = positions
        self.sp_velocity[sel] = velocities
        self.sp_acceleration[sel] = accelerations
        self.sp_yaw[sel] = yaws
        self.sp_time[sel] = arrived

    def receive_mocap(self, vehicles, capture_times, positions, quaternions,
                      arrival_times=None) -> None:
        """Motion-capture poses that arrived (fused at the next filter update of :meth:`step`);
        ``arrival_times`` (M,) s, when each arrived (between two steps; default now), for the
        latency statistics.

        At fusion a pose that is not finite, or (vehicle not degraded) farther than
        ``mocap_gate_m`` from the estimate at its capture time, is rejected, as PX4's EKF2 gates
        vision innovations; the first rejection of a run of them is reported
        (``mocap_rejected``). Rejected long enough, the estimator degrades, and the next pose
        resets it.
        """
        if not len(vehicles):
            return
        v = np.asarray(vehicles, dtype=int)
        ta = (np.full(len(v), self.time) if arrival_times is None
              else np.asarray(arrival_times, float))
        self._pending.append((v, np.asarray(capture_times, float), np.asarray(positions, float),
                              np.asarray(quaternions, float), ta))

    def _fuse_pending(self, now: float) -> None:
        """Fuse the poses that arrived since the last filter update; report rejections."""
        pend, self._pending = self._pending, []
        est = self.estimator
        joined = pend[0] if len(pend) == 1 else [np.concatenate([p[j] for p in pend]) for j in range(5)]
        rejected = est.fuse(now, *joined, gate_m=self.config.mocap_gate_m)
        was = None if rejected is None else self._rejecting[rejected.vehicles]
        self._rejecting[joined[0]] = False
        if rejected is not None:
            seen = set()
            for i, d, before in zip(rejected.vehicles.tolist(), rejected.distances_m.tolist(), was):
                if not before and i not in seen:
                    self._event(i, "mocap_rejected", "pose not finite" if math.isnan(d) else
                                f"pose {d:.2f} m from the estimate")
                seen.add(i)
            self._rejecting[rejected.vehicles] = True

    # --- the loop ---
    def step(self, now: float, gyro: np.ndarray, accel: np.ndarray) -> np.ndarray:
        """One physics step at time ``now``: IMU in, rotor-speed commands (N, 4) rad/s out.

        Multi-rate, as PX4's modules: the IMU sample goes into the estimator's delta angle and
        velocity every step; on a filter update (``EstimatorConfig.filter_rate_hz``: EKF2's
        prediction) the motion-capture poses that arrived are fused, the mode logic and the
        position controller run (PX4's ``mc_pos_control`` runs on each
        ``vehicle_local_position``); every ``control_every``-th step the attitude and rate
        control and the mixer run (``mc_att_control``, ``mc_rate_control``) on the held
        attitude setpoint, turned to the present attitude by the delta angle (EKF2's output
        predictor).
        """
        self.time = now
        est = self.estimator
        if est.predict(now, gyro, accel):
            self._updates += 1
            if self.hover_thrust is not None and self._updates % self._hte_every == 0:
                self.hover_thrust.update(self.controller.mass, self.controller.last_collective,
                                         est.rotation, est.accel_mean, est.position[:, 2],
                                         est.velocity[:, 2], self._flying)
            if self._pending:
                self._fuse_pending(now)
            self._modes(now, est.filter_dt)
            self._position_control(est.filter_dt)
        elif self._dirty:  # a command since the last update: new targets now, no integration
            self._position_control(0.0)
        if self._steps % self.config.control_every == 0:
            self.rotor_commands = self._rotors()
        self._steps += 1
        return self.rotor_commands

    def _rotors(self) -> np.ndarray:
        """Rotor-speed commands (N, 4): attitude control and mixer for the flying vehicles."""
        if not self._any_flying:
            return self._ground_commands.copy()
        est = self.estimator
        speeds = self.controller.attitude_speeds(est.rates, est.delta_angle if est.samples else None)
        if self._all_flying:
            return speeds
        return np.where(self._flying[:, None], speeds, self._ground_commands)

    def _modes(self, now: float, dt: float) -> None:
        c = self.config
        mode = self.mode
        est = self.estimator
        degraded = est.degraded(now)
        # Modes present (absent ones cost no numpy call), refreshed after a block changes modes.
        count = np.bincount(mode, minlength=len(MODE_NAMES)).tolist()
        # Failure detector: tilted beyond the limit while flying -> flight termination.
        r22 = est.rotation[:, 2, 2]  # cosine of the tilt
        if any(count[m] for m in _FLYING_MODES) and r22.min() < self._cos_fail:
            fallen = _FLYING[mode] & (r22 < self._cos_fail)
            for i in np.flatnonzero(fallen):
                mode[i] = Mode.KILLED
                tilt = float(np.degrees(np.arccos(np.clip(r22[i], -1.0, 1.0))))
                self._event(i, "vehicle_lost", f"failure detector: tilt {tilt:.0f} deg beyond "
                            f"{np.degrees(c.failure_tilt_rad):.0f} deg, motors stopped")
                count = np.bincount(mode, minlength=len(MODE_NAMES)).tolist()
        # Motion capture lost while flying (not while landing): hold dead-reckoned position.
        lose = degraded & _CAN_LOSE[mode] if degraded.any() else None
        if lose is not None and lose.any():
            self.prev_mode[lose] = mode[lose]
            self._hold_here(lose)
            mode[lose] = Mode.FAILSAFE_HOLD
            self.degraded_since[lose] = now
            for i in np.flatnonzero(lose):
                self._event(i, "mocap_lost", "estimator degraded: holding dead-reckoned position")
            count = np.bincount(mode, minlength=len(MODE_NAMES)).tolist()
        if count[Mode.FAILSAFE_HOLD]:
            fs = mode == Mode.FAILSAFE_HOLD
            back = fs & ~degraded
            if back.any():
                mode[back] = self.prev_mode[back]
                self.degraded_since[back] = np.inf
                for i in np.flatnonzero(back):
                    self._event(i, "mocap_recovered", f"resuming {MODE_NAMES[mode[i]]}")
            descend = fs & degraded & (now - self.degraded_since >= c.failsafe_land_after_s)
            if descend.any():
                mode[descend] = Mode.FAILSAFE_LAND
                self.still_time[descend] = 0.0
                for i in np.flatnonzero(descend):
                    self._event(i, "failsafe_land", "motion capture lost too long: descending")
            count = np.bincount(mode, minlength=len(MODE_NAMES)).tolist()
        # Take-off reference climbs; reached -> hold at the target.
        if count[Mode.TAKEOFF]:
            tk = mode == Mode.TAKEOFF
            z, v, a = takeoff_reference(self.takeoff_ref_z[tk], self.takeoff_ref_v[tk],
                                        self.takeoff_target[tk, 2], dt,
                                        c.takeoff_acceleration_m_s2, c.takeoff_speed_m_s)
            self.takeoff_ref_z[tk], self.takeoff_ref_v[tk], self.takeoff_ref_a[tk] = z, v, a
            done = tk & (self.takeoff_ref_z >= self.takeoff_target[:, 2] - 0.001) & (
                np.abs(est.position[:, 2] - self.takeoff_target[:, 2]) < 0.03)
            self.hold_point[done] = self.takeoff_target[done]
            mode[done] = Mode.HOLD
            count = np.bincount(mode, minlength=len(MODE_NAMES)).tolist()
        # Setpoints: fresh ones take an unlatched hold to offboard; stale ones end offboard.
        if count[Mode.HOLD] or count[Mode.OFFBOARD]:
            fresh = self.sp_time >= now - c.setpoint_timeout_s
            if count[Mode.HOLD]:
                go = (mode == Mode.HOLD) & ~self.hold_latched & fresh
                mode[go] = Mode.OFFBOARD
            stale = None
            if count[Mode.OFFBOARD] != self.n:
                stale = (mode == Mode.OFFBOARD) & ~fresh
            elif not fresh.all():
                stale = ~fresh
            if stale is not None and stale.any():
                self._hold_here(stale)
                mode[stale] = Mode.HOLD
                for i in np.flatnonzero(stale):
                    self._event(i, "setpoints_lost", "no setpoint within the timeout: holding")
        # Land detector.
        if count[Mode.LAND] or count[Mode.FAILSAFE_LAND]:
            landing = _LANDING[mode]
            still = np.abs(est.velocity[:, 2]) < c.land_detect_speed_m_s
            self.still_time = np.where(landing & still, self.still_time + dt, 0.0)
            touched = landing & (self.still_time >= c.land_detect_time_s)
            mode[touched] = Mode.DISARMED
            for i in np.flatnonzero(touched):
                self._event(i, "landed", "touch-down detected: disarmed")

    def _position_control(self, dt: float) -> None:
        """Position control of the flying vehicles over ``dt`` s (0: targets only, no integration);
        the commands of the others (idle speed when armed on the ground, else 0)."""
        self._dirty = False
        mode = self.mode
        count = np.bincount(mode, minlength=len(MODE_NAMES)).tolist()
        flying_count = sum(count[m] for m in _FLYING_MODES)
        self._all_flying = flying_count == self.n
        self._any_flying = flying_count > 0
        flying = self._flying = _FLYING[mode]
        if not self._all_flying:
            self._ground_commands = np.zeros((self.n, 4))
            self._ground_commands[mode == Mode.IDLE] = self._idle
            if not self._any_flying:
                self.controller.reset_integral()
                return
        self._thrusts(mode, count, flying, dt)

    def _thrusts(self, mode: np.ndarray, count: list[int], flying: np.ndarray, dt: float) -> None:
        est = self.estimator
        weight = None
        if count[Mode.OFFBOARD] == self.n:  # a formation flight's steady state: all on setpoints
            p_d, v_d, a_d, yaw_d = self.sp_position, self.sp_velocity, self.sp_acceleration, self.sp_yaw
            integrate = None  # all of them
        elif count[Mode.HOLD] + count[Mode.FAILSAFE_HOLD] == self.n:  # all holding a point
            p_d, v_d, a_d, yaw_d = self.hold_point, self._zeros, self._zeros, self.hold_yaw
            integrate = None
        else:
            p_d = self.hold_point.copy()
            v_d = np.zeros((self.n, 3))
            a_d = np.zeros((self.n, 3))
            yaw_d = self.hold_yaw.copy()
            if count[Mode.OFFBOARD]:
                off = mode == Mode.OFFBOARD
                p_d[off] = self.sp_position[off]
                v_d[off] = self.sp_velocity[off]
                a_d[off] = self.sp_acceleration[off]
                yaw_d[off] = self.sp_yaw[off]
            integrate = flying
            if count[Mode.TAKEOFF]:
                tk = mode == Mode.TAKEOFF
                p_d[tk, :2] = self.takeoff_target[tk, :2]
                p_d[tk, 2] = self.takeoff_ref_z[tk]
                v_d[tk, 2] = self.takeoff_ref_v[tk]
                a_d[tk, 2] = self.takeoff_ref_a[tk]
                # Integrators hold while the take-off reference moves (as PX4's during its ramp)
                # and run once it sits on the target: a heavy vehicle still reaches its altitude.
                integrate = integrate & ~(tk & (self.takeoff_ref_z < self.takeoff_target[:, 2]))
            if count[Mode.LAND] or count[Mode.FAILSAFE_LAND]:
                landing = _LANDING[mode]
                v_d[landing, 2] = -self.config.land_speed_m_s
                weight = np.ones((self.n, 3))
                weight[landing, 2] = 0.0
                integrate = integrate & ~landing
            self.controller.reset_integral(~flying)
        self.controller.position_control(est.position, est.velocity, est.rotation, p_d, v_d, a_d,
                                         yaw_d, dt, integrate, weight)
