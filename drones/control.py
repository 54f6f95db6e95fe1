"""The onboard flight controller: geometric tracking on SE(3), vectorised over N vehicles.

:class:`Controller` tracks position, velocity, acceleration and yaw setpoints (world frame, z up)
with the geometric controller of Lee, Leok and McClamroch ("Geometric tracking control of a
quadrotor UAV on SE(3)", CDC 2010): a PID on position gives the desired force vector (acceleration
feedforward included), whose direction and the yaw setpoint give the desired attitude; an attitude
PD gives the body torques; :func:`drones.motors.mix` turns thrust and torques into rotor thrusts.

The attitude error is PX4's (``AttitudeControl.cpp``; Brescianini, Hehn and D'Andrea, "Nonlinear
quadrocopter attitude control", ETH report 2013): the shortest rotation that aligns the thrust
axis (tilt) comes first, the yaw about the aligned axis is scaled by the yaw weight (the ratio
of the yaw to the roll-pitch gain), and the error is ``2 sign(w) v`` of the error quaternion,
``2 sin(angle / 2)`` along the axis: unlike Lee's ``vee(Rd^T R - R^T Rd) / 2 = sin(angle)`` it
does not vanish at 180 degrees, so a yaw step of pi turns at full effort, and a large yaw error
never tilts the thrust axis away from where the position loop wants it.

Gains are written as natural frequencies and damping ratios and scaled by the model's mass and
inertia, so one tuning suits vehicles of different size (each vehicle file may override it in its
``[controller]`` table, see :func:`load_controller`). The mass is per vehicle and may be replaced
by an estimate (:attr:`Controller.mass`, :mod:`drones.hover_thrust`); the model's linear drag at
the setpoint velocity is fed forward.

Safety limits a real autopilot applies are here too: position and velocity errors are clipped
(a far setpoint gives a bounded acceleration, not a flip), tilt is limited, the collective thrust
stays between a floor (to keep attitude authority) and the rotors' maximum, and the integrator is
clamped and only runs where the caller says (in the air), near the setpoint (``integral_zone_m``) and
near steady flight (``integral_speed_m_s``): it trims a constant error (a wrong mass, drag) and
does not wind up during a manoeuvre.

The controller is split as PX4's cascade: :meth:`Controller.position_control` (``mc_pos_control``)
computes and holds an attitude setpoint (thrust, thrust axis and heading) at the estimator's
rate; :meth:`Controller.attitude_control` (``mc_att_control`` + ``mc_rate_control`` + mixer) runs
every control step on it, turned to the present attitude by the delta angle the gyro measured
since (first order: the held axes ``u`` become ``u - d x u``). :meth:`Controller.update` does
both at once. The rates are the caller's choice (``dt`` is passed in); see :mod:`drones.onboard`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from drones.config import data_path, from_table, load_toml, spec
from drones.model import GRAVITY, QuadrotorModel
from drones.motors import mixer

__all__ = ["ControllerConfig", "Controller", "load_controller"]

# The held attitude setpoint in the body frame is kept as (zx, zy, hx, hy, zz, hz, 0, 0) per
# vehicle (thrust axis z, heading h): viewed as complex numbers, zx + i zy, hx + i hy, zz + i hz.
_AXES_ORDER = np.array([0, 1, 3, 4, 2, 5])  # from (zx, zy, zz, hx, hy, hz)
# Columns of the axes and signs giving, in their order, the rows of the cross-product matrices
# (hat(a) b = a x b) of z and h.
_HAT_INDEX = np.array([[6, 4, 1], [4, 6, 0], [6, 5, 3], [5, 6, 2], [1, 0, 6], [3, 2, 6]])
_HAT_SIGN = np.array([[1.0, -1.0, 1.0], [1.0, 1.0, -1.0]] * 2 + [[-1.0, 1.0, 1.0]] * 2)
_YZX = np.array([1, 2, 0])
_ZXY = np.array([2, 0, 1])

@dataclass(frozen=True)
class ControllerConfig:
    """Tuning of the onboard controller (gains as natural frequency rad/s and damping ratio)."""

    position_wn_rad_s: float = field(default=2.5, metadata=spec(gt=0.0, le=20.0, unit="rad/s"))
    position_zeta: float = field(default=1.0, metadata=spec(gt=0.0, le=5.0))
    altitude_wn_rad_s: float = field(default=3.0, metadata=spec(gt=0.0, le=20.0, unit="rad/s"))
    altitude_zeta: float = field(default=1.0, metadata=spec(gt=0.0, le=5.0))
    integral_gain: float = field(
        default=3.0, metadata=spec(ge=0.0, le=50.0, unit="1/s^3", doc="acceleration per m s of error"))
    integral_zone_m: float = field(
        default=0.3, metadata=spec(gt=0.0, le=10.0, unit="m", doc="integrate only within this error"))
    integral_speed_m_s: float = field(
        default=0.2, metadata=spec(gt=0.0, le=10.0, unit="m/s",
                                   doc="integrate only while the velocity error is below this"))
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
        # PX4's yaw weight: the ratio of the yaw to the roll-pitch attitude gain (as rate per
        # rad of a cascaded P loop, wn / (2 zeta)); the yaw gain is divided by it, so that small
        # yaw errors keep the tuned gain.
        self._yaw_w = float(np.clip((c.yaw_wn_rad_s / c.yaw_zeta) / (c.attitude_wn_rad_s / c.attitude_zeta),
                                    1e-3, 1.0))
        self.kR[2] /= self._yaw_w
        self.kW = J * 2.0 * azeta * awn  # N m / (rad/s)
        self.J = J
        self._half_yaw_w = 0.5 * self._yaw_w
        self._kR_e = self.kR * np.array([1.0, 1.0, -1.0])  # the yaw error's sign (see below)
        # w x (J w) for a diagonal J: (Jz - Jy) wy wz, (Jx - Jz) wz wx, (Jy - Jx) wx wy
        self._j_gyro = J[[2, 0, 1]] - J[[1, 2, 0]]
        self.tan_tilt = float(np.tan(np.radians(c.max_tilt_deg)))
        self.f_min = c.min_thrust_fraction * model.weight_n
        self.f_max = 4.0 * model.max_rotor_thrust_n
        # The mass the controller uses, per vehicle (N, 1) kg: the model's, or the hover-thrust
        # estimate (drones.hover_thrust, PX4's MPC_USE_HTE) once it has one.
        self.mass = np.full((self.n, 1), model.mass_kg)
        # The model's linear drag at the setpoint velocity is fed forward (Faessler, Franchi and
        # Scaramuzza, "Differential flatness of quadrotor dynamics subject to rotor drag", RA-L
        # 2018), in the body frame's level-flight form: world axes, D_x = D_y assumed.
        self._drag = np.asarray(model.drag_coefficients_n_s_m, dtype=float)
        self._gravity = np.array([0.0, 0.0, GRAVITY])
        self.integral = np.zeros((self.n, 3))
        self._mixer = mixer(model)
        n = self.n
        # The attitude setpoint the position control holds between its updates (PX4's
        # vehicle_attitude_setpoint): thrust magnitude (N,) N, and thrust axis and heading in the
        # body frame of the attitude it was computed at (N, 8; _AXES_ORDER, columns 6-7 stay 0:
        # a zero for the cross products, a whole complex pair), with their cross-product
        # matrices (N, 6, 3) to carry them to the present.
        self._thrust = np.zeros(n)
        self._axes = np.zeros((n, 8))
        self._axes[:, 4] = self._axes[:, 2] = 1.0  # level, heading along body x
        self._axes_hat = self._axes.take(_HAT_INDEX, axis=1) * _HAT_SIGN
        self._world_axes = np.zeros((n, 2, 3))  # thrust axis and heading, world frame
        self._body_axes = np.zeros((n, 2, 3))
        self._errors = np.zeros((n, 6))
        self._error_limit = np.repeat([c.max_position_error_m, c.max_velocity_error_m_s], 3)
        self._integral_zone = np.repeat([c.integral_zone_m, c.integral_speed_m_s], 3)
        self._pd_gains = np.vstack((np.diag(self.kp), np.diag(self.kd)))  # (6, 3)
        self._yaw_axis = np.zeros((n, 3))
        self._u_now = np.zeros((n, 8))
        self._du = np.zeros((n, 6, 1))
        self._e = np.zeros((n, 3))
        self._wrench = np.zeros((n, 4))
        # last collective thrust (N,) N: a view, overwritten at every attitude step
        self.last_collective = self._wrench[:, 0]

    def _attitude_error(self, u: np.ndarray) -> np.ndarray:
        """Body-frame attitude error (N, 3), rad-like, yaw part negated (the sign is in the yaw
        gain): ``2 sign(w) v`` of the error quaternion from the present attitude to the desired
        one, ``u`` (N, 8) = the axes (see ``_AXES_ORDER``) of the thrust axis and the heading
        (normal to it, any length) in the present body frame, with the yaw part weighted down
        as PX4 does (see the module docstring). In complex numbers (z = zx + i zy, h = hx + i hy):
        one operation does the work of two real ones."""
        uc = u.view(np.complex128)
        z, h = uc[:, 0], uc[:, 1]
        zz, hz = u[:, 4], u[:, 5]
        c = np.maximum(zz, -1.0 + 1e-9)  # cosine of the tilt error
        opc = c + 1.0
        # The heading after the tilt (rotated by the inverse tilt, axis (zy, -zx, 0) x sin):
        # x + i y = c h - z (hz + i kh), kh = (zy hx - zx hy) / (1 + c) = -Im(conj(z) h) / (1 + c)
        k = (z.conj() * h).imag / opc * -1j
        k += hz
        heading = c * h
        heading -= z * k
        half = np.arctan2(heading.imag, heading.real)
        half *= -self._half_yaw_w
        # tilt quaternion (body frame): vector (z x zd) / (2 cos(a/2)) = (-zy, zx, 0) / (2 tw);
        # with the yaw half-angle a: (e0 + i e1) = i exp(-i a) z / tw, e2 = 2 tw sin(a)
        rot = np.exp(half * 1j)
        rot /= np.sqrt(opc * 0.5)  # exp(-i a) / tw
        ez = rot * z
        e = self._e
        np.negative(ez.imag, out=e[:, 0])
        np.copyto(e[:, 1], ez.real)
        np.multiply(rot.imag, opc, out=e[:, 2])  # -sin(a) / tw * 2 tw^2 = -2 tw sin(a)
        return e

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
        """Rotor thrusts (N, 4), N, for the estimated state and the setpoints: one
        :meth:`position_control` and one :meth:`attitude_control` at that attitude.

        ``rates`` (N, 3) body rad/s; for the rest see :meth:`position_control`.
        """
        self.position_control(position, velocity, rotation, sp_position, sp_velocity,
                              sp_acceleration, sp_yaw, dt, integrate, position_weight)
        return self._mixer.thrusts(self._attitude_wrench(rates, None))[0]

    def position_control(
        self,
        position: np.ndarray,
        velocity: np.ndarray,
        rotation: np.ndarray,
        sp_position: np.ndarray,
        sp_velocity: np.ndarray,
        sp_acceleration: np.ndarray,
        sp_yaw: np.ndarray,
        dt: float,
        integrate: np.ndarray | None,
        position_weight: np.ndarray | None = None,
    ) -> None:
        """Update the held attitude setpoint (thrust and desired attitude) from the estimate.

        ``position``/``velocity`` (N, 3) world m, m/s; ``rotation`` (N, 3, 3) body to world,
        the attitude the setpoint is expressed against (:meth:`attitude_control` carries it to
        the present with the delta angle turned since); setpoints (N, 3) world and ``sp_yaw``
        (N,) rad; ``integrate`` (N,) bool: which integrators run over ``dt`` s (None: all);
        ``position_weight`` (N, 3) in [0, 1] scales the position gain per axis (0 = the axis
        tracks velocity only, as in a descent without position).
        """
        c = self.config
        err = self._errors  # (N, 6): position and velocity errors, clamped
        e_p, e_v = err[:, :3], err[:, 3:]
        np.subtract(sp_position, position, out=e_p)
        np.subtract(sp_velocity, velocity, out=e_v)
        np.minimum(err, self._error_limit, out=err)
        np.maximum(err, -self._error_limit, out=err)
        if position_weight is not None:
            e_p *= position_weight
        if c.integral_gain > 0.0 and dt > 0.0:
            # Conditional integration (anti-windup): only near the setpoint and near steady
            # flight (a sag, not a manoeuvre), so a large step does not wind the integrator up
            # into a slow overshoot.
            near = np.abs(err) < self._integral_zone
            near = near[:, :3] & near[:, 3:]
            if integrate is not None:
                near &= integrate[:, None]
            np.add(self.integral, e_p * (c.integral_gain * dt), out=self.integral, where=near)
            lim = c.integral_limit_m_s2
            np.minimum(self.integral, lim, out=self.integral)
            np.maximum(self.integral, -lim, out=self.integral)
        force = err @ self._pd_gains  # kp e_p + kd e_v
        force += sp_acceleration
        force += self.integral
        force += self._gravity
        force *= self.mass
        force += self._drag * sp_velocity  # drag feed-forward (level-flight form)
        fz = force[:, 2]  # a view: clamping it clamps force
        np.minimum(fz, self.f_max, out=fz)
        np.maximum(fz, self.f_min, out=fz)
        # Tilt limit on the horizontal part (fz > 0).
        horiz = np.hypot(force[:, 0], force[:, 1])
        tilt = horiz / fz
        if (tilt.item() if self.n == 1 else tilt.max()) > self.tan_tilt:
            scale = np.minimum(1.0, self.tan_tilt / np.maximum(tilt, 1e-12))
            force[:, :2] *= scale[:, None]
            horiz *= scale
        # Desired attitude from the force direction and the yaw setpoint: b3d along the force,
        # the heading (cos yaw, sin yaw, 0) less its part along b3d (Lee's b1d, unnormalised).
        norm = np.hypot(horiz, fz, out=self._thrust)
        world = self._world_axes
        b3d = np.divide(force, norm[:, None], out=world[:, 0])
        yaw_axis = self._yaw_axis  # (cos yaw, sin yaw, 0)
        cy = np.cos(sp_yaw, out=yaw_axis[:, 0])
        sy = np.sin(sp_yaw, out=yaw_axis[:, 1])
        along = b3d[:, 0] * cy
        along += b3d[:, 1] * sy
        head = np.multiply(b3d, along[:, None], out=world[:, 1])
        np.subtract(yaw_axis, head, out=head)
        # in the body frame: rows (R^T b3d)^T = b3d^T R, and their cross-product matrices
        body = np.matmul(world, rotation, out=self._body_axes).reshape(self.n, 6)
        np.take(body, _AXES_ORDER, axis=1, out=self._axes[:, :6], mode="clip")
        np.multiply(self._axes.take(_HAT_INDEX, axis=1), _HAT_SIGN, out=self._axes_hat)

    def attitude_control(self, rates: np.ndarray, delta_angle: np.ndarray | None) -> np.ndarray:
        """Rotor thrusts (N, 4), N, for the held attitude setpoint, the body ``rates`` (N, 3)
        rad/s and ``delta_angle`` (N, 3) rad, the rotation turned since the attitude the
        setpoint was computed against (None: none); the collective thrust is the held
        thrust's part along the present body z."""
        return self._mixer.thrusts(self._attitude_wrench(rates, delta_angle))[0]

    def attitude_speeds(self, rates: np.ndarray, delta_angle: np.ndarray | None) -> np.ndarray:
        """Rotor-speed commands (N, 4), rad/s, of :meth:`attitude_control`."""
        return self._mixer.speeds(self._attitude_wrench(rates, delta_angle))

    def _attitude_wrench(self, rates: np.ndarray, delta_angle: np.ndarray | None) -> np.ndarray:
        if delta_angle is None:
            u = self._axes
        else:  # the setpoint axes in the present body frame: u - d x u = u + hat(u) d
            np.matmul(self._axes_hat, delta_angle[:, :, None], out=self._du)
            u = self._u_now
            np.add(self._axes[:, :6], self._du[:, :, 0], out=u[:, :6])
        wrench = self._wrench
        collective = np.multiply(self._thrust, u[:, 4], out=wrench[:, 0])
        np.minimum(collective, self.f_max, out=collective)
        np.maximum(collective, self.f_min, out=collective)
        torque = np.multiply(rates.take(_YZX, axis=1), rates.take(_ZXY, axis=1), out=wrench[:, 1:])
        torque *= self._j_gyro  # w x J w
        torque += self._kR_e * self._attitude_error(u)
        torque -= self.kW * rates
        return wrench
