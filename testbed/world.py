"""The physical lab in PyBullet: floor, room bounds, wooden bars and N quadrotors, stepped at a
fixed rate, with contact monitoring.

:class:`World` is built from a :class:`WorldConfig` (room, bars, physics rate, vehicle model,
vehicles' start poses; an experiment file embeds it as a table) and advanced one physics step at a
time with the rotor-speed commands of the vehicles (:meth:`World.step`). Per step it

1. advances each vehicle's rotors with their first-order lag and saturation
   (:class:`drones.motors.Motors`);
2. applies, for every vehicle, the thrust of each rotor at that rotor's hub (body +z), times the
   ground-effect and downwash factors of :mod:`testbed.aero` (``ground_effect``, ``downwash``),
   the rotors' drag torque about body z, and the linear body-frame drag ``-R D R^T v`` at the
   centre of mass. ``rotor_forces = "wrench"`` (the default) applies these forces as their
   resultant force and torque at the centre of mass (identical rigid-body motion, half the
   PyBullet calls); ``"per_rotor"`` applies each at its point. Both are given in body axes
   (``LINK_FRAME``: PyBullet rotates them to the world);
3. steps PyBullet once (no sub-steps), reads the true states (one pose and one velocity call
   per vehicle, into one array), and updates the contact monitor and the
   :class:`testbed.truth.Truth`.

No PyBullet default is left to bend the physics: linear and angular damping are 0 on every
vehicle; external forces are re-applied every step (PyBullet clears them after each step); gravity
is the model's standard gravity; the time step is fixed; ``deterministicOverlappingPairs`` is on.
Same configuration and the same commands give bit-identical states (PyBullet is deterministic).

Vehicle bodies come from a URDF generated from the :class:`~drones.model.QuadrotorModel` into a
temporary folder (deleted on :meth:`World.close`): a base link with the model's mass and inertia,
collision shapes for the central body and the four propeller discs, and visual arms and discs.
A vehicle's *start position* is where it stands: its lowest point at ``z`` (0 = on the floor), so
its centre of mass starts ``model.rest_height_m`` higher.

The floor is a thin box whose top is at ``z = 0`` (a box, not a ``GEOM_PLANE``, because PyBullet's
EGL renderer crashes on planes). Bars are static vertical cylinders or boxes from the floor up.
Room bounds are not walls: leaving them is recorded by the truth (:class:`~testbed.truth.RoomExit`).

Contacts: see :mod:`testbed.truth` for episodes and what counts as a collision.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Sequence

import numpy as np
import pybullet as p

from drones.config import spec
from drones.model import GRAVITY, QuadrotorModel, load_vehicle
from drones.motors import Motors
from drones.rotations import quat_from_yaw, quat_to_matrix
from testbed.aero import Aerodynamics
from testbed.truth import ContactEvent, Truth

__all__ = ["RoomConfig", "BarConfig", "VehicleStart", "WorldConfig", "World", "vehicle_urdf"]

log = logging.getLogger(__name__)

_FEW = 8  # up to this many vehicles, rotation matrices come from PyBullet, one call each
_ORIGIN = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class RoomConfig:
    """The flight volume, world frame (floor at z = 0)."""

    lo_m: tuple[float, float, float] = field(default=(-3.0, -3.0, 0.0), metadata=spec(unit="m"))
    hi_m: tuple[float, float, float] = field(default=(3.0, 3.0, 3.0), metadata=spec(unit="m"))

    def __post_init__(self) -> None:
        if not all(h > l for l, h in zip(self.lo_m, self.hi_m)):
            raise ValueError(f"room hi_m {self.hi_m} must exceed lo_m {self.lo_m} on every axis")
        if self.lo_m[2] > 0.0:
            raise ValueError(f"room lo_m z must be <= 0 (the floor is at z = 0), got {self.lo_m[2]}")


@dataclass(frozen=True)
class BarConfig:
    """A wooden bar: a static vertical cylinder (``radius_m``) or box (``size_m``) on the floor."""

    position_m: tuple[float, float] = field(metadata=spec(unit="m", doc="x, y of the axis"))
    shape: Literal["cylinder", "box"] = "cylinder"
    radius_m: float = field(default=0.025, metadata=spec(gt=0.0, le=2.0, unit="m"))
    size_m: tuple[float, float] = field(default=(0.05, 0.05), metadata=spec(gt=0.0, le=4.0, unit="m"))
    height_m: float = field(default=2.4, metadata=spec(gt=0.0, le=20.0, unit="m"))
    name: str = ""


@dataclass(frozen=True)
class VehicleStart:
    """A vehicle's name and where it stands at the start (lowest point at ``z``; yaw rad)."""

    name: str
    position_m: tuple[float, float, float] = field(metadata=spec(unit="m"))
    yaw_rad: float = field(default=0.0, metadata=spec(ge=-7.0, le=7.0, unit="rad"))


@dataclass(frozen=True)
class WorldConfig:
    """Everything physical about a run (see the module docstring)."""

    vehicle: str = "px4_250"
    physics_hz: float = field(default=240.0, metadata=spec(ge=60.0, le=5000.0, unit="Hz"))
    room: RoomConfig = field(default_factory=RoomConfig)
    bars: tuple[BarConfig, ...] = ()
    vehicles: tuple[VehicleStart, ...] = ()
    rotor_forces: Literal["per_rotor", "wrench"] = "wrench"
    ground_effect: bool = True  # Cheeseman-Bennett, testbed.aero
    downwash: bool = True  # other vehicles' wakes, testbed.aero
    floor_impact_speed_m_s: float = field(default=1.0, metadata=spec(ge=0.0, le=20.0, unit="m/s"))
    contact_release_s: float = field(default=0.05, metadata=spec(ge=0.0, le=5.0, unit="s"))
    solver_iterations: int = field(default=50, metadata=spec(ge=1, le=1000))
    friction: float = field(default=0.6, metadata=spec(ge=0.0, le=5.0))
    # Truth history every k physics steps (0 = off). A record is 104 bytes per vehicle: 200
    # vehicles at 240 Hz keep 5 MB per simulated second, so long big runs should use 0 or k > 1.
    history_every: int = field(default=1, metadata=spec(ge=0, le=10000,
                               doc="truth history every k physics steps (0 = off)"))

    def __post_init__(self) -> None:
        names = [v.name for v in self.vehicles]
        if len(set(names)) != len(names):
            raise ValueError(f"vehicle names must be unique, got {names}")

    @property
    def dt(self) -> float:
        """Physics time step, s."""
        return 1.0 / self.physics_hz


def vehicle_urdf(model: QuadrotorModel) -> str:
    """URDF text of ``model``: one rigid link, inertia at the centre of mass."""
    ixx, iyy, izz = model.inertia_kg_m2
    bx, by, bz = model.body_size_m
    r = model.rotor_positions
    disc = 0.008
    box = f'<geometry><box size="{bx} {by} {bz}"/></geometry>'
    disc_geom = f'<geometry><cylinder radius="{model.prop_radius_m}" length="{disc}"/></geometry>'
    parts_col = [f'<collision><origin xyz="0 0 0"/>{box}</collision>']
    parts_vis = [f'<visual><origin xyz="0 0 0"/>{box}'
                 '<material name="body"><color rgba="0.15 0.15 0.18 1"/></material></visual>']
    for j, (x, y, z) in enumerate(r):
        parts_col.append(f'<collision><origin xyz="{x} {y} {z}"/>{disc_geom}</collision>')
        colour = "0.85 0.2 0.15 0.9" if x > 0 else "0.2 0.6 0.9 0.9"  # front red, rear blue
        parts_vis.append(f'<visual><origin xyz="{x} {y} {z}"/>{disc_geom}'
                         f'<material name="prop{j}"><color rgba="{colour}"/></material></visual>')
        length = float(np.hypot(x, y))
        yaw = float(np.arctan2(y, x))
        parts_vis.append(f'<visual><origin xyz="{x / 2} {y / 2} {z / 2}" rpy="0 0 {yaw}"/><geometry>'
                         f'<box size="{length} {0.15 * bz + 0.004} {0.15 * bz + 0.004}"/></geometry>'
                         '<material name="arm"><color rgba="0.3 0.3 0.3 1"/></material></visual>')
    return (
        f'<?xml version="1.0"?>\n<robot name="{model.name}">\n<link name="base">\n'
        f'<inertial><origin xyz="0 0 0"/><mass value="{model.mass_kg}"/>'
        f'<inertia ixx="{ixx}" ixy="0" ixz="0" iyy="{iyy}" iyz="0" izz="{izz}"/></inertial>\n'
        + "\n".join(parts_vis) + "\n" + "\n".join(parts_col) + "\n</link>\n</robot>\n"
    )


class World:
    """The PyBullet lab (see the module docstring). ``starts`` overrides ``config.vehicles``."""

    def __init__(
        self,
        config: WorldConfig,
        model: QuadrotorModel | None = None,
        starts: Sequence[VehicleStart] | None = None,
        client_id: int | None = None,
    ) -> None:
        self.config = config
        self.model = model or load_vehicle(config.vehicle)
        starts = tuple(starts if starts is not None else config.vehicles)
        if not starts:
            raise ValueError("a world needs at least one vehicle (config.vehicles or starts)")
        names = [s.name for s in starts]
        if len(set(names)) != len(names):
            raise ValueError(f"vehicle names must be unique, got {names}")
        self.names = tuple(names)
        self.n = len(starts)
        self.dt = config.dt
        self.time = 0.0
        self.steps = 0
        self._own_client = client_id is None
        self.client_id = p.connect(p.DIRECT) if client_id is None else client_id
        self._tmp = Path(tempfile.mkdtemp(prefix="fft_world_"))
        cid = self.client_id
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0.0, 0.0, -GRAVITY, physicsClientId=cid)
        p.setPhysicsEngineParameter(fixedTimeStep=self.dt, numSubSteps=0,
                                    numSolverIterations=config.solver_iterations,
                                    deterministicOverlappingPairs=1, physicsClientId=cid)
        self.body_names: dict[int, str] = {}
        self.body_kinds: dict[int, str] = {}
        self.floor = self._make_floor()
        self.bars = [self._make_bar(i, b) for i, b in enumerate(config.bars)]
        self.bodies = self._make_vehicles(starts)
        self._body_index = {b: i for i, b in enumerate(self.bodies)}
        self.motors = Motors(self.model, self.n)
        self.thrusts = np.zeros((self.n, 4))  # N, each rotor's thrust over the last step
        self.aero = Aerodynamics(self.model, self.n, config.ground_effect, config.downwash)
        self._rotor_pos = [tuple(r) for r in self.model.rotor_positions.tolist()]
        self._drag = np.asarray(self.model.drag_coefficients_n_s_m, dtype=float)
        self._inv_dt = 1.0 / self.dt
        self._airborne_z = self.model.rest_height_m + 0.05
        # (11, 6) map of [rotor thrusts (4), squared rotor speeds (4), body velocity (3)] to the
        # body wrench [Fx, Fy, Fz, Mx, My, Mz]: thrusts give the collective force and the roll
        # and pitch moments, squared speeds the rotors' drag torque, velocity the linear drag
        alloc = self.model.allocation_matrix
        self._yaw_map = -self.model.torque_coefficient * np.asarray(self.model.rotor_spins, dtype=float)
        self._wrench_map = np.zeros((11, 6))
        self._wrench_map[0:4, 2] = alloc[0]
        self._wrench_map[0:4, 3:5] = alloc[1:3].T
        self._wrench_map[4:8, 5] = self._yaw_map
        self._wrench_map[8:11, 0:3] = np.diag(-self._drag)
        self.accelerations = np.zeros((self.n, 3))
        self._read_states()
        room = config.room
        self.truth = Truth(self.names, np.asarray(room.lo_m, float), np.asarray(room.hi_m, float),
                           history_every=config.history_every)
        self._active: dict[tuple[int, int], ContactEvent] = {}
        self._last_touch: dict[tuple[int, int], float] = {}
        self._release_steps = config.contact_release_s
        self._prev_velocities = self.velocities
        self.truth.record(self.time, self.positions.copy(), self.quaternions.copy(),
                          self.velocities.copy(), self.angular_velocities.copy())
        p.performCollisionDetection(physicsClientId=cid)
        self._contacts_update(initial=True)

    # --- construction ---
    def _make_floor(self) -> int:
        cid = self.client_id
        lo, hi = np.asarray(self.config.room.lo_m), np.asarray(self.config.room.hi_m)
        centre = 0.5 * (lo + hi)
        half = np.maximum(0.5 * (hi - lo) + 5.0, 1.0)
        ext = [float(half[0]), float(half[1]), 0.05]
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=ext, physicsClientId=cid)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=ext, rgbaColor=[0.78, 0.78, 0.75, 1.0],
                                  physicsClientId=cid)
        body = p.createMultiBody(0.0, col, vis, basePosition=[float(centre[0]), float(centre[1]), -0.05],
                                 physicsClientId=cid)
        p.changeDynamics(body, -1, lateralFriction=self.config.friction, restitution=0.0,
                         physicsClientId=cid)
        self.body_names[body] = "floor"
        self.body_kinds[body] = "floor"
        return body

    def _make_bar(self, i: int, bar: BarConfig) -> int:
        cid = self.client_id
        h = bar.height_m
        if bar.shape == "cylinder":
            col = p.createCollisionShape(p.GEOM_CYLINDER, radius=bar.radius_m, height=h, physicsClientId=cid)
            vis = p.createVisualShape(p.GEOM_CYLINDER, radius=bar.radius_m, length=h,
                                      rgbaColor=[0.62, 0.45, 0.25, 1.0], physicsClientId=cid)
        else:
            ext = [bar.size_m[0] / 2, bar.size_m[1] / 2, h / 2]
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=ext, physicsClientId=cid)
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=ext, rgbaColor=[0.62, 0.45, 0.25, 1.0],
                                      physicsClientId=cid)
        x, y = bar.position_m
        body = p.createMultiBody(0.0, col, vis, basePosition=[x, y, h / 2], physicsClientId=cid)
        name = bar.name or f"bar{i}"
        if name in self.body_names.values():
            raise ValueError(f"duplicate body name {name!r}")
        self.body_names[body] = name
        self.body_kinds[body] = "bar"
        return body

    def _make_vehicles(self, starts: Sequence[VehicleStart]) -> list[int]:
        cid = self.client_id
        path = self._tmp / f"{self.model.name}.urdf"
        path.write_text(vehicle_urdf(self.model))
        quats = quat_from_yaw(np.array([s.yaw_rad for s in starts]))
        bodies = []
        for s, q in zip(starts, quats):
            if s.name in self.body_names.values():
                raise ValueError(f"vehicle name {s.name!r} is already a body of the world")
            pos = [s.position_m[0], s.position_m[1], s.position_m[2] + self.model.rest_height_m]
            body = p.loadURDF(str(path), basePosition=pos, baseOrientation=q.tolist(),
                              flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
            p.changeDynamics(body, -1, linearDamping=0.0, angularDamping=0.0,
                             lateralFriction=self.config.friction, restitution=0.0,
                             physicsClientId=cid)
            self.body_names[body] = s.name
            self.body_kinds[body] = "vehicle"
            bodies.append(body)
        return bodies

    # --- stepping ---
    def _read_states(self) -> None:
        """Read every body's state with one pose and one velocity call each, into one packed
        (N, 13) array (position, quaternion, velocity, angular velocity) whose column blocks
        become :attr:`positions`, :attr:`quaternions`, ... (views, replaced every step, never
        written); for a few vehicles each row also carries PyBullet's rotation matrix."""
        cid = self.client_id
        get_pose = p.getBasePositionAndOrientation
        get_vel = p.getBaseVelocity
        flat: list[float] = []
        put = flat.extend
        if self.n > _FEW:
            for b in self.bodies:
                x, q = get_pose(b, cid)
                v, w = get_vel(b, cid)
                put(x), put(q), put(v), put(w)
            s = np.array(flat).reshape(self.n, 13)
        else:  # at a few vehicles, PyBullet's matrix read with the state beats numpy
            to_matrix = p.getMatrixFromQuaternion
            for b in self.bodies:
                x, q = get_pose(b, cid)
                v, w = get_vel(b, cid)
                put(x), put(q), put(v), put(w), put(to_matrix(q))
            s = np.array(flat).reshape(self.n, 22)
        self._packed = s
        self.positions = s[:, 0:3]
        self.quaternions = s[:, 3:7]
        self.velocities = s[:, 7:10]
        self.angular_velocities = s[:, 10:13]
        if self.n > _FEW:
            self.rotations = quat_to_matrix(self.quaternions, normalise=False)
        else:
            self.rotations = s[:, 13:22].reshape(self.n, 3, 3)

    def step(self, rotor_commands: np.ndarray, powered: np.ndarray | None = None) -> None:
        """Advance one physics step with rotor-speed commands (N, 4) rad/s held over the step.

        ``powered`` (N,) bool: unpowered vehicles' rotors spin down (disarmed, killed).
        """
        cid = self.client_id
        dt = self.dt
        speeds = self.motors.step(rotor_commands, dt, powered)
        sq = speeds * speeds
        thrusts = self.model.thrust_coefficient * sq  # (N, 4), free air
        R = self.rotations
        factors = self.aero.thrust_factors(self.positions, R, thrusts)
        if factors is not None:
            thrusts *= factors
        self.thrusts = thrusts
        v_body = np.matmul(self.velocities[:, None, :], R)[:, 0, :]  # R^T v
        apply_force = p.applyExternalForce
        apply_torque = p.applyExternalTorque
        lf = p.LINK_FRAME  # body axes at the centre of mass: PyBullet rotates in C
        if self.config.rotor_forces == "per_rotor":
            r0, r1, r2, r3 = self._rotor_pos
            drag = (-self._drag * v_body).tolist()
            yaw = (sq @ self._yaw_map).tolist()
            for b, ti, di, qi in zip(self.bodies, thrusts.tolist(), drag, yaw):
                apply_force(b, -1, (0.0, 0.0, ti[0]), r0, lf, cid)
                apply_force(b, -1, (0.0, 0.0, ti[1]), r1, lf, cid)
                apply_force(b, -1, (0.0, 0.0, ti[2]), r2, lf, cid)
                apply_force(b, -1, (0.0, 0.0, ti[3]), r3, lf, cid)
                apply_force(b, -1, di, _ORIGIN, lf, cid)
                apply_torque(b, -1, (0.0, 0.0, qi), lf, cid)
        else:
            # body wrench [F, M] = [thrusts, squared speeds, body velocity] @ (11, 6) map
            wrench = np.concatenate((thrusts, sq, v_body), axis=1) @ self._wrench_map
            for b, wi in zip(self.bodies, wrench.tolist()):
                apply_force(b, -1, wi[:3], _ORIGIN, lf, cid)
                apply_torque(b, -1, wi[3:], lf, cid)
        prev_v = self.velocities
        p.stepSimulation(physicsClientId=cid)
        self.steps += 1
        self.time = self.steps * dt
        self._prev_velocities = prev_v
        self._read_states()
        self.accelerations = (self.velocities - prev_v) * self._inv_dt
        airborne = self.positions[:, 2] > self._airborne_z
        self.truth.record(self.time, self.positions, self.quaternions, self.velocities,
                          self.angular_velocities, in_air=airborne, packed=self._packed)
        self._contacts_update()

    # --- contacts ---
    def _contacts_update(self, initial: bool = False) -> None:
        points = p.getContactPoints(physicsClientId=self.client_id)
        if not points and not self._active:
            return  # nothing touches and nothing is left to release (flight)
        touching: dict[tuple[int, int], tuple[float, tuple]] = {}
        for c in points:
            if c[8] > 1e-4:  # separation distance: a point of the manifold, not yet touching
                continue
            a, b = c[1], c[2]
            key = (a, b) if a < b else (b, a)
            force = c[9]
            prev = touching.get(key)
            if prev is None or force > prev[0]:
                touching[key] = (max(force, prev[0]) if prev else force, c[5])
        t = self.time
        for key, (force, point) in touching.items():
            self._last_touch[key] = t
            ev = self._active.get(key)
            if ev is None:
                ev = self._new_episode(key, point, initial)
                if ev is None:
                    continue
                self._active[key] = ev
                self.truth.contacts.append(ev)
                if ev.collision:
                    log.info("collision %s-%s at t=%.3f s, %.2f m/s", ev.body_a, ev.body_b, t,
                             ev.impact_speed_m_s)
            ev.max_normal_force_n = max(ev.max_normal_force_n, float(force))
        for key in [k for k in self._active if k not in touching]:
            if t - self._last_touch[key] >= self._release_steps:
                ev = self._active.pop(key)
                ev.end_time = self._last_touch[key]

    def _new_episode(self, key: tuple[int, int], point, initial: bool) -> ContactEvent | None:
        a, b = key
        ka, kb = self.body_kinds.get(a), self.body_kinds.get(b)
        if ka != "vehicle" and kb != "vehicle":
            return None  # bar standing on the floor
        if ka != "vehicle":
            a, b, ka, kb = b, a, kb, ka
        prev_v = self._prev_velocities
        va = prev_v[self._body_index[a]]
        vb = prev_v[self._body_index[b]] if kb == "vehicle" else np.zeros(3)
        speed = 0.0 if initial else float(np.linalg.norm(va - vb))
        kind = f"vehicle-{kb}"
        collision = kb != "floor" or speed > self.config.floor_impact_speed_m_s
        return ContactEvent(start_time=self.time, body_a=self.body_names[a], body_b=self.body_names[b],
                            kind=kind, impact_speed_m_s=speed, collision=collision,
                            position=tuple(float(x) for x in point))

    def close(self) -> None:
        """Disconnect the physics client (if the world made it) and delete the temporary URDF."""
        if self._own_client and self.client_id is not None and p.isConnected(physicsClientId=self.client_id):
            p.disconnect(physicsClientId=self.client_id)
        self.client_id = None if self._own_client else self.client_id
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> "World":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
