"""The MAVSDK backend of an experiment: real PX4 vehicles (or loopback ones) through MAVSDK.

Each vehicle's connection URL comes from ``vehicles.urls``; the lab's motion capture arrives as
JSON datagrams on ``hardware.vicon_udp_port`` (``hil.mavsdk.UdpPoseSource``; ``testbed
px4-vehicle`` publishes its simulated VICON there). There is no truth on this backend: the report
measures from motion capture.
"""

from __future__ import annotations

from drones.config import ConfigError
from hil.experiment_config import Experiment
from hil.mavsdk import MavsdkFleet, UdpPoseSource, VehicleLink
from hil.safety import GeofenceConfig

__all__ = ["make_mavsdk"]


def make_mavsdk(exp: Experiment):
    from dataclasses import replace

    from hil.runner import Backend

    if len(exp.vehicles.urls) != exp.vehicles.count:
        raise ConfigError(exp.source, "vehicles.urls",
                          f"the MAVSDK backend needs one connection URL per vehicle ({exp.vehicles.count})")
    hw = exp.hardware
    source = UdpPoseSource(exp.names, hw.vicon_udp_port)
    cfg = replace(hw.mavsdk, geofence=GeofenceConfig(lo=exp.room.lo_m, hi=exp.room.hi_m),
                  setpoint_rate_hz=min(100.0, exp.setpoint_rate_hz))
    try:
        fleet = MavsdkFleet([VehicleLink(n, u) for n, u in zip(exp.names, exp.vehicles.urls)],
                            source, cfg)
    except BaseException:
        source.close()
        raise
    return Backend(fleet=fleet, truth=None, pictures=None, close=source.close)
