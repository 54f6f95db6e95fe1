"""The ideal backend of an experiment: point masses on perfect motion capture (``hil.ideal``)."""

from __future__ import annotations

import numpy as np

from hil.experiment_config import Experiment
from hil.ideal import IdealConfig, IdealFleet
from hil.safety import GeofenceConfig

__all__ = ["IdealTruth", "make_ideal"]


class IdealTruth:
    """The point masses' own state: the truth of an ideal run (for its report only)."""

    def __init__(self, fleet: IdealFleet) -> None:
        self._model = fleet._model  # the backend's simulated state, read-only here

    def positions(self) -> np.ndarray:
        return self._model.p.copy()

    def quaternions(self) -> np.ndarray:
        return self._model.quaternions()

    def contacts(self) -> list[dict]:
        return []  # point masses have no bodies to touch


def make_ideal(exp: Experiment):
    from hil.runner import Backend

    cfg = IdealConfig(
        dt=0.01,
        mocap_rate_hz=exp.vicon.rate_hz,
        geofence=GeofenceConfig(lo=exp.room.lo_m, hi=exp.room.hi_m),
    )
    fleet = IdealFleet(exp.names, exp.start_positions(), cfg, yaws=exp.start_yaws())
    return Backend(fleet=fleet, truth=IdealTruth(fleet), pictures=None, close=lambda: None)
