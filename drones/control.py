"""The onboard flight controller: geometric tracking on SE(3), vectorised over N vehicles.

:class:`Controller` tracks position, velocity, acceleration and yaw setpoints (world frame, z up)
with the geometric controller of Lee, Leok and McClamroch ("Geometric tracking control of a
quadrotor UAV on SE(3)", CDC 2010): a PID on position gives the desired force vector (acceleration
feedforward included), whose direction and the yaw setpoint give the desired attitude; an attitude
PD on SO(3) gives the body torques; :func:`drones.motors.mix` turns thrust and torques into rotor
thrusts. Gains are written as natural frequencies and damping ratios and scaled by the model's
mass and inertia, so one tuning suits vehicles of different size (each vehicle file may override
it in its ``[controller]`` table, see :func:`load_controller`).

Safety limits a real autopilot applies are here too: position and velocity errors are clipped
(a far setpoint gives a bounded acceleration, not a flip), tilt is limited, the collective thrust
stays between a floor (to keep attitude authority) and the rotors' maximum, and the integrator is
clamped and only runs where the caller says (in the air) and near the setpoint (``integral_zone_m``).

The rate at which :meth:`Controller.update` runs is the caller's choice (``dt`` is passed in);
see :mod:`drones.onboard` for the relation to the physics rate.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from drones.config import data_path, from_table, load_toml, spec
from drones.model import GRAVITY, QuadrotorModel
from drones.motors import mix

__all__ = ["ControllerConfig", "Controller", "load_controller"]


@dataclass(frozen=True)
class ControllerConfig:
    """Tuning of the onboard controller (gains as natural frequency rad/s and damping ratio)."""

    position_wn_rad_s: float = field(default=2.5, metadata=spec(gt=0.0, le=20.0, unit="rad/s"))
    position_zeta: float = field(default=1.0, metadata=spec(gt=0.0, le=5.0))
    altitude_wn_rad_s: float = field(default=3.0, metadata=spec(gt=0.0, le=20.0, unit="rad/s"))
    altitude_zeta: float = field(default=1.0, metadata=spec(gt=0.0, le=5.0))
    integral_gain: float = field(
        default=0.5, metadata=spec(ge=0.0, le=50.0, unit="1/s^3", doc="acceleration per m s of error"))
    integral_zone_m: float = field(
        default=0.1, metadata=spec(gt=0.0, le=10.0, unit="m", doc="integrate only within this error"))
    integral_limit_m_s2: float = field(default=1.5, metadata=spec(ge=0.0, le=20.0, unit="m/s^2"))
    attitude_wn_rad_s: float = field(default=18.0, metadata=spec(gt=0.0, le=200.0, unit="rad/s"))
    attitude_zeta: float = field(default=0.8, metadata=spec(gt=0.0, le=5.0))
    yaw_wn_rad_s: float = field(default=6.0, metadata=spec(gt=0.0, le=100.0, unit="rad/s"))
    yaw_zeta: float = field(default=1.0, metadata=spec(gt=0.0, le=5.0))
    max_tilt_deg: float = field(default=35.0, metadata=spec(gt=0.0, lt=90.0, unit="deg"))
    max_position_error_m: float = field(default=1.0, metadata=spec(gt=0.0, le=100.0, unit="m"))
    max_velocity_error_m_s: float = field(default=2.0, metadata=spec(gt=0.0, le=100.0, unit="m/s"))
    min_thrust_fraction: float = field(
        default=0.15, metadata=spec(ge=0.0, lt=1.0, doc="collective floor, fraction of weight"))


def load_controller(vehicle: str, overrides: dict | None = None) -> ControllerConfig:
    """The controller tuning of ``data/vehicles/<vehicle>.toml`` (its ``[controller]`` table over
    the defaults), with ``overrides`` (a table, e.g. from an experiment file) on top."""
    path = data_path("vehicles", f"{vehicle}.toml")
    table = dict(load_toml(path).get("controller", {}))
    cfg = from_table(ControllerConfig, table, str(path), "controller")
    if overrides:
        merged = {f.name: getattr(cfg, f.name) for f in fields(cfg)}
        merged.update(overrides)
        cfg = from_table(ControllerConfig, merged, "controller overrides")
    return cfg


class Controller:
    """Geometric SE(3) tracking controller for N vehicles of one model.

    State: the position-error integrator (N, 3). :meth:`update` is pure apart from it.
    """

    def __init__(self, model: QuadrotorModel, n: int, config: ControllerConfig | None = None) -> None:
        self.model = model
        self.n = int(n)
        self.config = config or ControllerConfig()
        c = self.config
        wn = np.array([c.position_wn_rad_s, c.position_wn_rad_s, c.altitude_wn_rad_s])
        zeta = np.array([c.position_zeta, c.position_zeta, c.altitude_zeta])
        self.kp = wn**2  # 1/s^2 (acceleration per metre)
        self.kd = 2.0 * zeta * wn  # 1/s
        awn = np.array([c.attitude_wn_rad_s, c.attitude_wn_rad_s, c.yaw_wn_rad_s])
        azeta = np.array([c.attitude_zeta, c.attitude_zeta, c.yaw_zeta])
        J = model.inertia
        self.kR = J * awn**2  # N m / rad
        self.kW = J * 2.0 * azeta * awn  # N m / (rad/s)
        self.J = J
        self.tan_tilt = float(np.tan(np.radians(c.max_tilt_deg)))
        self.f_min = c.min_thrust_fraction * model.weight_n
        self.f_max = 4.0 * model.max_rotor_thrust_n
        self.integral = np.zeros((self.n, 3))
        self.last_collective = np.zeros(self.n)

    def reset_integral(self, mask: np.ndarray | None = None) -> None:
        """Zero the integrator of the vehicles in ``mask`` (all if None)."""
        if mask is None:
            self.integral[:] = 0.0
        else:
            self.integral[mask] = 0.0

    def update(
        self,
        position: np.ndarray,
        velocity: np.ndarray,
        rotation: np.ndarray,
        rates: np.ndarray,
        sp_position: np.ndarray,
        sp_velocity: np.ndarray,
        sp_acceleration: np.ndarray,
        sp_yaw: np.ndarray,
        dt: float,
        integrate: np.ndarray,
        position_weight: np.ndarray | None = None,
    ) -> np.ndarray:
        """Rotor thrusts (N, 4), N, for the estimated state and the setpoints.

        ``position``/``velocity`` (N, 3) world m, m/s; ``rotation`` (N, 3, 3) body to world;
        ``rates`` (N, 3) body rad/s; setpoints (N, 3) world and ``sp_yaw`` (N,) rad;
        ``integrate`` (N,) bool: which integrators run this step (``dt`` s);
        ``position_weight`` (N, 3) in [0, 1] scales the position gain per axis (0 = the axis
        tracks velocity only, as in a descent without position).
        """
        m = self.model.mass_kg
        e_p = np.clip(sp_position - position, -self.config.max_position_error_m,
                      self.config.max_position_error_m)
        if position_weight is not None:
            e_p = e_p * position_weight
        e_v = np.clip(sp_velocity - velocity, -self.config.max_velocity_error_m_s,
                      self.config.max_velocity_error_m_s)
        if self.config.integral_gain > 0.0:
            # Conditional integration (anti-windup): only near the setpoint, so a large step does
            # not wind the integrator up into a slow overshoot.
            near = integrate[:, None] & (np.abs(e_p) < self.config.integral_zone_m)
            grow = np.where(near, e_p * dt, 0.0)
            self.integral += grow * self.config.integral_gain
            lim = self.config.integral_limit_m_s2
            self.integral = np.clip(self.integral, -lim, lim)
        acc = sp_acceleration + self.kp * e_p + self.kd * e_v + self.integral
        force = m * acc
        force[:, 2] += m * GRAVITY
        # Collective bounds, then tilt limit on the horizontal part.
        force[:, 2] = np.clip(force[:, 2], self.f_min, self.f_max)
        horiz = np.linalg.norm(force[:, :2], axis=1)
        limit = force[:, 2] * self.tan_tilt
        scale = np.where(horiz > limit, limit / np.maximum(horiz, 1e-12), 1.0)
        force[:, :2] *= scale[:, None]
        b3 = rotation[:, :, 2]
        collective = np.clip(np.einsum("ij,ij->i", force, b3), self.f_min, self.f_max)
        # Desired attitude from the force direction and the yaw setpoint.
        b3d = force / np.linalg.norm(force, axis=1, keepdims=True)
        b1c = np.column_stack([np.cos(sp_yaw), np.sin(sp_yaw), np.zeros(self.n)])
        b2d = np.cross(b3d, b1c)
        b2d /= np.maximum(np.linalg.norm(b2d, axis=1, keepdims=True), 1e-9)
        b1d = np.cross(b2d, b3d)
        Rd = np.stack([b1d, b2d, b3d], axis=2)
        # e_R = 1/2 vee(Rd^T R - R^T Rd)
        E = np.einsum("nji,njk->nik", Rd, rotation)
        E = E - np.transpose(E, (0, 2, 1))
        e_R = 0.5 * np.column_stack([E[:, 2, 1], E[:, 0, 2], E[:, 1, 0]])
        torque = -self.kR * e_R - self.kW * rates + np.cross(rates, rates * self.J)
        self.last_collective = collective
        return mix(self.model, collective, torque)

