"""One rehearsal (or flight) from an experiment file to its output folder.

:func:`execute` makes the backend's fleet, opens the bag, flies :func:`hil.experiment.run_experiment`,
renders the time-lapse and the video (simulation only: they need the room camera), writes the
report and the figures, and closes everything, whatever way the run ended. The first Ctrl-C
asks the run to stop cleanly (the vehicles land, the outputs are written); a second one stops
every vehicle's motors at once.
"""

from __future__ import annotations

import logging
import signal
import threading
from pathlib import Path
from typing import Any, Callable

import numpy as np

from hil.backends import make_backend
from hil.interface import Fleet
from hil.record.bag import BagRecorder, scene_of
from hil.report.mocap import MocapWatch
from hil.report.summary import write_report
from hil.run.config import Experiment
from hil.run.loop import RunResult, run_experiment
from hil.run.monitors import EmergencyStop
from hil.run.pacing import PacedFleet

__all__ = ["default_out_dir", "execute"]

log = logging.getLogger(__name__)

class _Interrupts:
    """SIGINT once: stop cleanly (land, write everything); twice: emergency stop of every
    vehicle. SIGTERM: stop cleanly."""

    def __init__(self, emergency: EmergencyStop) -> None:
        self.emergency = emergency
        self._old: dict[int, Any] = {}

    def __enter__(self) -> "_Interrupts":
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if signum == signal.SIGINT:
            if not self.emergency.press():
                log.warning("Ctrl-C: stopping the run cleanly (Ctrl-C again: emergency stop)")
        else:
            self.emergency.presses = max(1, self.emergency.presses)
            log.warning("signal %d: stopping the run cleanly", signum)

    def __exit__(self, *exc: Any) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def execute(exp: Experiment, backend: str, out: Path, realtime: bool = False, gui: bool = False,
            progress: Callable[[float, str], None] | None = None) -> dict[str, Any]:
    """Fly ``exp`` on ``backend``; write everything into ``out``; return the report."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    be = make_backend(exp, backend, gui=gui)
    paced = PacedFleet(be.fleet) if (realtime and backend != "mavsdk") else None
    mocap = MocapWatch(paced or be.fleet, exp.vicon.rate_hz)  # motion-capture health, for the report
    fleet: Fleet = mocap
    recorder = None
    result: RunResult | None = None
    extra: dict[str, Any] = {"realtime": bool(realtime or backend == "mavsdk")}
    emergency = EmergencyStop(on_trigger=lambda reason: be.fleet.emergency_stop())
    # Signals are ours until every output is written: a Ctrl-C while the report is being written
    # must not cost the report.
    with _Interrupts(emergency):
        try:
            if exp.outputs.bag:
                bag_path = out / "bag"
                if bag_path.exists():
                    import shutil

                    shutil.rmtree(bag_path)
                recorder = BagRecorder(
                    bag_path, fleet.names, experiment_name=exp.name, experiment_text=exp.text,
                    seed=exp.seed, backend=backend, simulated=be.truth is not None,
                    clock=fleet.clock, clock_step_s=getattr(be.fleet.clock, "dt", 0.0),
                    handle_signals=False, scene=scene_of(exp),
                )
            hook = be.pictures.frame if be.pictures is not None else None
            flown = (recorder.watch(fleet, arrivals=be.mocap_arrivals) if recorder is not None
                     else fleet)  # statuses and every motion-capture arrival into the bag
            result = run_experiment(exp, flown, truth=be.truth, recorder=recorder,
                                    frame_hook=hook, progress=progress,
                                    stop=lambda: emergency.stop_requested, emergency=emergency,
                                    realtime=extra["realtime"])
            if be.pictures is not None:
                try:
                    extra.update(be.pictures.finish(out))
                except Exception:
                    log.exception("time-lapse or video failed")
            extra["mocap"] = mocap.health.report()
            physics_separation = getattr(be.truth, "min_separation", None)
            if physics_separation is not None and np.isfinite(physics_separation()):
                extra["min_separation_physics_m"] = round(float(physics_separation()), 6)
            if paced is not None:
                extra["realtime_lag_s"] = round(paced.clock.lag_s, 4)
            report = write_report(exp, result, backend, out, truth=be.truth is not None,
                                  extra=extra, with_figures=exp.outputs.figures)
            if recorder is not None:
                report["bag"] = "bag"
            return report
        finally:
            if recorder is not None:
                outcome = result.ended_by if result is not None else "exception"
                recorder.close(outcome="completed" if outcome == "completed" else outcome)
            try:
                fleet.close()
            finally:
                be.close()


def default_out_dir(exp: Experiment, backend: str) -> Path:
    return Path("runs") / f"{exp.name}-{backend}-seed{exp.seed}"
