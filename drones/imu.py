"""The vehicles' inertial sensors: gyroscope and accelerometer readings from the true motion.

:class:`Imu` turns true body rotation, angular velocity and acceleration (world frame) into what a
MEMS IMU reports in the body frame: rates plus a constant bias plus white noise, and specific
force ``R^T (a - g)`` plus white noise. Default noise densities are those of the Bosch BMI088
(datasheet BST-BMI088-DS001: gyro 0.014 deg/s/sqrt(Hz), accelerometer 175 ug/sqrt(Hz)), the IMU of
Pixhawk 4/6-class autopilots and of the Crazyflie 2.1. Discrete noise per sample is the density
times ``sqrt(rate)``. The gyro bias is drawn once per vehicle (turn-on residual after the
autopilot's calibration); the accelerometer bias is drawn once (``accel_bias_std``) and then
walks (``accel_bias_random_walk``, a Wiener process: its change over ``T`` s has standard
deviation ``random_walk * sqrt(T)``). Both are estimated by :mod:`drones.estimator`.

Accelerometer bias defaults: the BMI088's zero-g offset is +/- 20 mg (datasheet, typical); after
PX4's six-position calibration a residual of 5 mg (0.05 m/s^2) per axis remains, and the bias
wanders with temperature by about 0.2 mg/K (datasheet: TCO): a few kelvin over a flight is
0.01 m/s^2 in minutes, a random walk of 5e-4 m/s^2/sqrt(s) (0.0085 m/s^2 after 5 min). Dead
reckoning on an unestimated 0.05 m/s^2 drifts 0.23 m in a 3 s blackout (0.1 m/s^2: 0.45 m).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drones.config import spec
from drones.model import GRAVITY

__all__ = ["ImuConfig", "Imu"]

_DEG = np.pi / 180.0


@dataclass(frozen=True)
class ImuConfig:
    """Noise and biases of the simulated IMU (BMI088-class defaults, see the module)."""

    gyro_noise_density: float = field(
        default=0.014 * _DEG, metadata=spec(ge=0.0, le=0.1, unit="rad/s/sqrt(Hz)"))
    accel_noise_density: float = field(
        default=175e-6 * GRAVITY, metadata=spec(ge=0.0, le=1.0, unit="m/s^2/sqrt(Hz)"))
    gyro_bias_std: float = field(
        default=0.1 * _DEG, metadata=spec(ge=0.0, le=0.5, unit="rad/s", doc="per-vehicle constant"))
    accel_bias_std: float = field(default=0.05, metadata=spec(
        ge=0.0, le=2.0, unit="m/s^2", doc="per-vehicle turn-on bias, per axis"))
    accel_bias_random_walk: float = field(default=5e-4, metadata=spec(
        ge=0.0, le=1.0, unit="m/s^2/sqrt(s)", doc="bias drift (Wiener process)"))


class Imu:
    """IMU of N vehicles sampled every ``dt`` s, with noise from ``rng``."""

    def __init__(self, n: int, dt: float, config: ImuConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rng = rng
        self.n = int(n)
        # Drawn in a fixed order whatever the settings, so one seed gives one sequence. Both
        # biases in one (N, 2, 3) array (gyro, accelerometer), added in one operation.
        self._bias = np.empty((self.n, 2, 3))
        self._bias[:, 0] = rng.normal(0.0, 1.0, (self.n, 3)) * config.gyro_bias_std
        self._bias[:, 1] = rng.normal(0.0, 1.0, (self.n, 3)) * config.accel_bias_std
        self.gyro_bias = self._bias[:, 0]  # (N, 3) rad/s, a view
        self.accel_bias = self._bias[:, 1]  # (N, 3) m/s^2, a view
        rate = 1.0 / dt
        # one standard-normal draw (N, 3, 3) per sample: gyro noise, accel noise, bias step
        self._std = np.repeat([config.gyro_noise_density * np.sqrt(rate),
                               config.accel_noise_density * np.sqrt(rate),
                               config.accel_bias_random_walk * np.sqrt(dt)], 3).reshape(3, 3)
        self._noisy = bool(self._std.any())
        self._g = np.array([0.0, 0.0, -GRAVITY])
        self._world = np.zeros((self.n, 2, 3))  # angular velocity, specific force (world)

    def measure(
        self, rotation: np.ndarray, omega_world: np.ndarray, accel_world: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Gyro (N, 3) rad/s and accelerometer (N, 3) m/s^2, body frame, from the true
        rotation (N, 3, 3) body to world, angular velocity and acceleration in the world frame."""
        world = self._world
        world[:, 0] = omega_world
        np.subtract(accel_world, self._g, out=world[:, 1])
        body = np.matmul(world, rotation)  # rows v^T R = (R^T v)^T
        body += self._bias
        if self._noisy:
            d = self.rng.standard_normal((self.n, 3, 3))
            d *= self._std
            body += d[:, :2]
            self.accel_bias += d[:, 2]
        return body[:, 0], body[:, 1]
