"""Wall time of the paper's experiments, with real-time factors.

A, B and C on the simulation backend (PyBullet lab, VICON, radio, cameras, bag), D on the ideal
backend (the full 35 iterations of 200 agents) and, with ``--with-d-sim``, D on the simulation
backend (long). The baseline, measured in the same run, is the wall clock itself: the real-time
factor is simulated seconds per wall second (above 1: faster than real time). For C the run is
repeated without pictures and bag, and the ratio says what the outputs cost.

    python bench/experiments.py [--repeats N] [--with-d-sim] [--only a,b,c,d]
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import statistics
import tempfile
import time
from pathlib import Path

from hil.experiment_config import load_experiment
from hil.runner import execute


def timed(name: str, backend: str, **outputs) -> tuple[float, float, dict]:
    exp = load_experiment(name)
    if outputs:
        text, source = exp.text, exp.source
        exp = dataclasses.replace(exp, outputs=dataclasses.replace(exp.outputs, **outputs))
        object.__setattr__(exp, "text", text)
        object.__setattr__(exp, "source", source)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        report = execute(exp, backend, Path(d))
        wall = time.perf_counter() - t0
    return wall, report["duration_s"], report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--with-d-sim", action="store_true")
    ap.add_argument("--only", default="a,b,c,d")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    cases = {
        "a": ("a_scp_four_bars", "sim"),
        "b": ("b_mpc_scp_one_bar", "sim"),
        "c": ("c_psg_mpc_quadrants", "sim"),
        "d": ("d_swarm_200_i", "ideal"),
    }
    chosen = [c for c in args.only.split(",") if c in cases]
    if args.with_d_sim:
        cases["d-sim"] = ("d_swarm_200_i", "sim")
        chosen.append("d-sim")
    print(f"{'experiment':24s} {'backend':7s} {'wall s':>8s} {'sim s':>8s} {'RTF':>6s}  result")
    for key in chosen:
        name, backend = cases[key]
        walls, sims = [], []
        for _ in range(args.repeats):
            wall, sim, rep = timed(name, backend)
            walls.append(wall)
            sims.append(sim)
        w, s = statistics.median(walls), statistics.median(sims)
        extra = (f"hellinger {rep['hellinger'][-1]:.3f}" if rep["hellinger"]
                 else f"min sep {rep['min_separation_m']} m")
        print(f"{name:24s} {backend:7s} {w:8.1f} {s:8.1f} {s / w:6.2f}  {rep['ended_by']}, {extra}")
        if key == "c":
            bare = statistics.median(timed(name, backend, timelapse=False, video=False, bag=False,
                                           figures=False)[0] for _ in range(args.repeats))
            print(f"{'  C without outputs':24s} {backend:7s} {bare:8.1f} {s:8.1f} {s / bare:6.2f}  "
                  f"outputs cost x{w / bare:.2f} of the bare run")


if __name__ == "__main__":
    main()
