"""Rotors: first-order motor lag and saturation (:class:`Motors`), and the motor mixer.

Everything is vectorised over N vehicles of one :class:`~drones.model.QuadrotorModel`; arrays
are (N, 4) in the model's rotor order. Rotor thrust is ``kf w^2`` along body +z at the rotor hub;
rotor drag torque on the body is ``-spin km w^2`` about body z (see :mod:`drones.model`).

The mixer (:class:`Mixer`, :func:`mix`) turns a wrench demand (collective thrust and body torques) into rotor
thrusts within the rotor limits. When the demand cannot be met it gives up yaw first, then
shifts the collective thrust, and keeps roll and pitch (attitude matters more than yaw or
altitude for not falling out of the sky); only what is still out of range is clipped.
"""

from __future__ import annotations

import numpy as np

from drones.model import QuadrotorModel

__all__ = ["Motors", "Mixer", "mix", "mixer", "thrusts_to_speeds"]


class Motors:
    """The rotor speeds of N vehicles, each following its command with a first-order lag.

    ``speeds`` (N, 4) rad/s is the state. :meth:`step` advances it by ``dt`` with the exact
    discretisation of ``tau dw/dt = w_cmd - w`` (commands clipped to the speed limits). Rotors
    marked in ``failed`` (N, 4) bool spin down to 0 whatever the command (a dead motor).
    """

    def __init__(self, model: QuadrotorModel, n: int, speeds: np.ndarray | None = None) -> None:
        self.model = model
        self.n = int(n)
        self.speeds = np.zeros((self.n, 4)) if speeds is None else np.array(speeds, dtype=float)
        self._spins = np.asarray(model.rotor_spins, dtype=float)
        self._lo = model.rotor_speed_min_rad_s
        self._hi = model.rotor_speed_max_rad_s
        self._alpha_dt = None  # cached (dt, alpha)
        # (N, 4) bool: rotors that have failed (fault rehearsal): they spin down and give no thrust
        self.failed = np.zeros((self.n, 4), dtype=bool)
        self._any_failed = False

    def fail(self, vehicle: int, rotor: int) -> None:
        """Rotor ``rotor`` of vehicle ``vehicle`` stops for good (a dead motor or ESC)."""
        self.failed[vehicle, rotor] = True
        self._any_failed = True

    def step(self, commands: np.ndarray, dt: float, powered: np.ndarray | None = None) -> np.ndarray:
        """Advance the rotor speeds by ``dt`` s towards ``commands`` (N, 4) rad/s; returns speeds.

        ``powered`` (N,) bool: rotors of unpowered vehicles (disarmed, killed) spin down with
        the same time constant towards 0 whatever the command.
        """
        if self._alpha_dt is None or self._alpha_dt[0] != dt:
            self._alpha_dt = (dt, 1.0 - np.exp(-dt / self.model.motor_time_constant_s))
        target = np.minimum(np.maximum(commands, self._lo), self._hi)
        if powered is not None:
            target = np.where(powered[:, None], target, 0.0)
        if self._any_failed:
            target = np.where(self.failed, 0.0, target)
        self.speeds += self._alpha_dt[1] * (target - self.speeds)
        return self.speeds

    def thrusts(self) -> np.ndarray:
        """Rotor thrusts (N, 4), N, along body +z."""
        return self.model.thrust_coefficient * self.speeds**2

    def yaw_torques(self) -> np.ndarray:
        """Rotor drag torque on each body about body z (N,), N m."""
        return -(self.model.torque_coefficient * self.speeds**2) @ self._spins


def thrusts_to_speeds(model: QuadrotorModel, thrusts: np.ndarray) -> np.ndarray:
    """Rotor speeds (rad/s) that give ``thrusts`` (N), clipped to the speed limits."""
    w = np.sqrt(np.maximum(thrusts, 0.0) * (1.0 / model.thrust_coefficient))
    return np.minimum(np.maximum(w, model.rotor_speed_min_rad_s), model.rotor_speed_max_rad_s)


class Mixer:
    """The motor mixer of ``model``: wrench (collective thrust, body torques) to rotor thrusts
    and rotor speeds, with the saturation priority of :func:`mix`."""

    def __init__(self, model: QuadrotorModel) -> None:
        self.model = model
        inv = np.linalg.inv(model.allocation_matrix)  # (4 rotors, 4 wrench components)
        self._inv_t = np.ascontiguousarray(inv.T)
        self._inv_yaw = inv[:, 3]
        self.fmin = model.min_rotor_thrust_n
        self.fmax = model.max_rotor_thrust_n
        self._inv_t_kf = self._inv_t / model.thrust_coefficient
        self._w2min = model.rotor_speed_min_rad_s ** 2
        self._w2max = model.rotor_speed_max_rad_s ** 2

    def thrusts(self, wrench: np.ndarray) -> tuple[np.ndarray, bool]:
        """Rotor thrusts (N, 4), N, for ``wrench`` (N, 4): collective thrust N, body torques
        N m; and whether every rotor was inside its range (nothing given up or clipped)."""
        f = wrench @ self._inv_t
        if f.min() >= self.fmin and f.max() <= self.fmax:
            return f, True  # the common case: every rotor inside its range
        yaw = wrench[:, 3:4] * self._inv_yaw[None, :]  # (N, 4)
        base = f - yaw
        # 1. Scale yaw down until every rotor is inside its range (if the base alone is).
        with np.errstate(divide="ignore", invalid="ignore"):
            s_hi = np.where((f > self.fmax) & (yaw > 0), (self.fmax - base) / yaw, 1.0)
            s_lo = np.where((f < self.fmin) & (yaw < 0), (self.fmin - base) / yaw, 1.0)
        s = np.clip(np.minimum(s_hi, s_lo).min(axis=1, keepdims=True), 0.0, 1.0)
        f = base + s * yaw
        # 2. Shift the collective thrust to bring the extremes inside, as far as the range allows.
        over = f.max(axis=1) - self.fmax
        under = self.fmin - f.min(axis=1)
        shift = np.where(over > 0, -np.minimum(over, np.maximum(-under, 0.0)), 0.0)
        shift = np.where(under > 0, np.minimum(under, np.maximum(-over, 0.0)), shift)
        f = f + shift[:, None]
        # 3. What still does not fit is clipped.
        return np.clip(f, self.fmin, self.fmax), False

    def speeds(self, wrench: np.ndarray) -> np.ndarray:
        """Rotor-speed commands (N, 4), rad/s, for ``wrench`` (N, 4) (see :meth:`thrusts`)."""
        w2 = wrench @ self._inv_t_kf  # squared speeds of the unsaturated thrusts
        if w2.min() >= self._w2min and w2.max() <= self._w2max:  # the common case
            return np.sqrt(w2, out=w2)
        return thrusts_to_speeds(self.model, self.thrusts(wrench)[0])


_CACHE: dict[int, tuple[QuadrotorModel, Mixer]] = {}


def mixer(model: QuadrotorModel) -> Mixer:
    """The (cached) :class:`Mixer` of ``model``."""
    hit = _CACHE.get(id(model))
    if hit is None or hit[0] is not model:
        hit = (model, Mixer(model))
        _CACHE[id(model)] = hit
    return hit[1]


def mix(model: QuadrotorModel, collective: np.ndarray, torques: np.ndarray) -> np.ndarray:
    """Rotor thrusts (N, 4), N, for ``collective`` thrust (N,) N and body ``torques`` (N, 3) N m.

    Saturation priority: roll/pitch torque, then collective thrust, then yaw torque.
    """
    wrench = np.empty((len(collective), 4))
    wrench[:, 0] = collective
    wrench[:, 1:] = torques
    return mixer(model).thrusts(wrench)[0]
