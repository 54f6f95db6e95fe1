"""Flight modes of the onboard software (:mod:`drones.onboard`) and their configuration.

Modes (``MODE_NAMES``), as a PX4 pilot knows them:

- ``disarmed``: motors off. ``arm`` -> ``idle`` (motors at idle speed on the ground); refused
  without a fresh motion-capture pose (the estimator is degraded), as PX4 refuses to arm
  without a position estimate.
- ``takeoff``: climbs to the requested altitude above the take-off point on a reference that
  accelerates at ``takeoff_acceleration_m_s2`` to ``takeoff_speed_m_s`` and brakes at the same
  rate onto the target (:mod:`drones.takeoff`), its velocity and acceleration fed forward, the
  position integrator held while it moves, the mass learned by the hover-thrust estimator
  (:mod:`drones.hover_thrust`): PX4's smooth take-off; then ``hold`` there. Refused unless
  ``idle`` and healthy.
- ``hold``: holds a point. Setpoints that arrive switch a ``hold`` vehicle to ``offboard`` unless
  the hold was commanded (``hold`` latches until :meth:`drones.onboard.Onboard.offboard`).
- ``offboard``: tracks the latest setpoint (position, velocity, acceleration, yaw). With no
  setpoint for ``setpoint_timeout_s`` it falls back to ``hold`` (PX4's offboard-loss failsafe).
- ``land``: descends at ``land_speed_m_s`` holding x, y; when the land detector sees the vehicle
  still (estimated speed below ``land_detect_speed_m_s`` for ``land_detect_time_s``) it disarms.
- ``failsafe_hold``: the estimator is degraded (motion capture lost): hold the dead-reckoned
  position, level; back to the previous mode when poses return. After ``failsafe_land_after_s``
  degraded it becomes ``failsafe_land`` (a descent like ``land``, which continues even if poses
  return; the operator can then command ``hold``).
- ``killed``: motors off at once (emergency stop); ``arm`` again only at rest.

Failure detector (PX4's ``FD_FAIL_R``/``FD_FAIL_P`` with flight termination): a flying vehicle
whose estimated tilt exceeds ``failure_tilt_rad`` (a dead motor, a collision) has its motors
stopped (``killed``) and reports a ``vehicle_lost`` event. Vehicles listed in
:attr:`drones.onboard.Onboard.arm_refusals` (index -> reason) refuse to arm (a failed pre-arm check).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drones.config import spec

__all__ = ["OnboardConfig", "MODE_NAMES", "Mode", "FLYING_MODES", "FLYING", "CAN_LOSE", "LANDING"]


class Mode:
    """Integer codes of the flight modes (index into ``MODE_NAMES``)."""

    DISARMED = 0
    IDLE = 1
    TAKEOFF = 2
    HOLD = 3
    OFFBOARD = 4
    LAND = 5
    FAILSAFE_HOLD = 6
    FAILSAFE_LAND = 7
    KILLED = 8


MODE_NAMES = ("disarmed", "idle", "takeoff", "hold", "offboard", "land", "failsafe_hold",
              "failsafe_land", "killed")

FLYING_MODES = (2, 3, 4, 5, 6, 7)  # take-off to failsafe landing
# (9,) bool by mode: in the air; can lose motion capture (not while landing); landing
FLYING = np.array([False, False, True, True, True, True, True, True, False])
CAN_LOSE = np.array([False, False, True, True, True, False, False, False, False])
LANDING = np.array([False, False, False, False, False, True, False, True, False])


@dataclass(frozen=True)
class OnboardConfig:
    """Mode logic of the onboard software (PX4-like defaults)."""

    control_every: int = field(default=1, metadata=spec(ge=1, le=100, doc="physics steps per control step"))
    takeoff_speed_m_s: float = field(default=0.5, metadata=spec(gt=0.0, le=5.0, unit="m/s"))
    takeoff_acceleration_m_s2: float = field(default=1.0, metadata=spec(
        gt=0.0, le=10.0, unit="m/s^2", doc="take-off reference's acceleration and braking"))
    land_speed_m_s: float = field(default=0.4, metadata=spec(gt=0.0, le=3.0, unit="m/s"))
    setpoint_timeout_s: float = field(default=1.0, metadata=spec(gt=0.0, le=60.0, unit="s"))
    failsafe_land_after_s: float = field(default=2.0, metadata=spec(ge=0.0, le=600.0, unit="s"))
    land_detect_speed_m_s: float = field(default=0.1, metadata=spec(gt=0.0, le=1.0, unit="m/s"))
    land_detect_time_s: float = field(default=0.5, metadata=spec(gt=0.0, le=10.0, unit="s"))
    idle_speed_fraction: float = field(
        default=0.1, metadata=spec(ge=0.0, lt=1.0, doc="armed idle rotor speed / max"))
    max_takeoff_altitude_m: float = field(default=10.0, metadata=spec(gt=0.0, le=100.0, unit="m"))
    mocap_gate_m: float = field(default=0.3, metadata=spec(
        gt=0.0, le=100.0, unit="m", doc="innovation gate: a pose this far from the estimate is "
        "rejected (unless the estimator is degraded)"))
    hover_thrust_time_constant_s: float = field(default=0.5, metadata=spec(
        ge=0.0, le=60.0, unit="s", doc="hover-thrust (mass) estimator time constant; 0 = off"))
    failure_tilt_rad: float = field(default=1.05, metadata=spec(
        gt=0.3, le=3.2, unit="rad", doc="tilt beyond which a flying vehicle is terminated"))
