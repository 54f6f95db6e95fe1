"""The simulation backend of an experiment: the PyBullet lab (``hil.sim``) built from its file.

The lab gets the experiment's room, bars, vehicles, VICON, radio and scheduled faults
(``[faults]``, :mod:`testbed.faults`; the planner's QP back end is wrapped for the run when
the faults list solver failures); the ground side streams at
the experiment's setpoint rate and geofences to its room. The room camera (``[outputs.camera]``)
renders the time-lapse and the video, on the lab's own physics client.
"""

from __future__ import annotations

import numpy as np

from hil.experiment_config import Experiment
from hil.safety import GeofenceConfig
from hil.sim import SimConfig, SimFleet
from testbed.camera import Camera
from testbed.faults import SolverFaults
from testbed.lab import Lab, LabConfig
from testbed.timelapse import RunPictures
from testbed.truth import Truth
from testbed.world import VehicleStart, WorldConfig

__all__ = ["SimTruth", "lab_config", "make_sim"]


class SimTruth:
    """The lab's ground truth, as the run report reads it (never given to the guidance)."""

    def __init__(self, truth: Truth) -> None:
        self._truth = truth

    def positions(self) -> np.ndarray:
        return np.asarray(self._truth.state().positions, dtype=float)

    def quaternions(self) -> np.ndarray:
        return np.asarray(self._truth.state().quaternions, dtype=float)

    def contacts(self) -> list[dict]:
        return [{"time": round(c.start_time, 4), "bodies": [c.body_a, c.body_b], "kind": c.kind,
                 "impact_speed_m_s": round(c.impact_speed_m_s, 4)}
                for c in self._truth.collisions()]

    def min_separation(self) -> float:
        """Smallest distance between two airborne vehicles at any physics step, m."""
        return float(self._truth.min_separation_m)


def lab_config(exp: Experiment) -> LabConfig:
    """The lab of ``exp``: room, bars, vehicles on the floor, VICON and radio."""
    starts = tuple(
        VehicleStart(name, tuple(float(x) for x in p), float(yaw))
        for name, p, yaw in zip(exp.names, exp.start_positions(), exp.start_yaws())
    )
    world = WorldConfig(vehicle=exp.vehicles.model, room=exp.room, bars=exp.bars, vehicles=starts,
                        history_every=0)
    return LabConfig(world=world, vicon=exp.vicon, radio=exp.radio, faults=exp.faults)


def make_sim(exp: Experiment, gui: bool = False):
    from hil.runner import Backend

    client_id = None
    if gui:  # pragma: no cover - needs a display, never in tests
        import pybullet

        client_id = pybullet.connect(pybullet.GUI)
    lab = Lab(lab_config(exp), seed=exp.seed, client_id=client_id)
    lab.keep_vicon_samples = False
    fleet = SimFleet(lab, SimConfig(
        setpoint_rate_hz=min(500.0, max(2.0, exp.setpoint_rate_hz)),
        geofence=GeofenceConfig(lo=exp.room.lo_m, hi=exp.room.hi_m),
    ), owns_lab=True)
    out = exp.outputs
    pictures = None
    if out.timelapse or out.video:
        camera = Camera(lab.world.client_id, out.camera, name="room")
        pictures = RunPictures(camera, list(lab.body_ids.values()),
                               exposures=out.timelapse_exposures, video_speedup=out.video_speedup,
                               timelapse=out.timelapse, video=out.video)
    solver_faults = SolverFaults(exp.faults.solver, exp.planner.solver, clock=lambda: lab.time,
                                 rng=np.random.default_rng([exp.seed, 0x5F417])).install()
    return Backend(fleet=fleet, truth=SimTruth(lab.truth), pictures=pictures,
                   close=solver_faults.uninstall)
