"""The vehicles: physical models and onboard software (motors, controller, estimator).

- :mod:`drones.model`: :class:`~drones.model.QuadrotorModel`, ``load_vehicle(name)`` from
  ``data/vehicles/<name>.toml``;
- :mod:`drones.motors`: first-order rotor lag and saturation, the mixer;
- :mod:`drones.control`: the geometric SE(3) controller;
- :mod:`drones.imu`: gyroscope and accelerometer readings;
- :mod:`drones.estimator`: IMU dead reckoning corrected by late motion-capture poses;
- :mod:`drones.onboard`: flight modes tying them together, vectorised over N vehicles;
- :mod:`drones.rotations`: vectorised rotation helpers (quaternions x, y, z, w);
- :mod:`drones.config`: the project's configuration loader.
"""
