"""The ideal backend of an experiment: point masses on perfect motion capture (``hil.ideal``)."""

from __future__ import annotations

from hil.experiment_config import Experiment
from hil.ideal import IdealConfig, IdealTruth, make_ideal_fleet
from hil.safety import GeofenceConfig

__all__ = ["make_ideal"]


class _ReportTruth:
    """The point masses' truth, as the run report reads it (they have no bodies to touch)."""

    def __init__(self, truth: IdealTruth) -> None:
        self.positions = truth.positions
        self.quaternions = truth.quaternions

    def contacts(self) -> list[dict]:
        return []


def make_ideal(exp: Experiment):
    from hil.runner import Backend

    cfg = IdealConfig(
        dt=0.01,
        mocap_rate_hz=exp.vicon.rate_hz,
        geofence=GeofenceConfig(lo=exp.room.lo_m, hi=exp.room.hi_m),
    )
    fleet, truth = make_ideal_fleet(exp.names, exp.start_positions(), cfg, yaws=exp.start_yaws())
    return Backend(fleet=fleet, truth=_ReportTruth(truth), pictures=None, close=lambda: None)
