"""The paper's experiments end to end, headless: run loop, backends, report, figures, pictures, bag.

A, B and C fly the PyBullet lab (simulation backend) with VICON noise, latency and dropouts and
a lossy radio; every number asserted is measured on the simulator's truth or its physics contacts.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import imageio_ffmpeg
import numpy as np
import pytest

from hil.run.config import load_experiment
from hil.run.execute import execute

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    cache: dict[str, tuple[dict, Path]] = {}

    def run(name: str, backend: str = "sim", **changes) -> tuple[dict, Path]:
        key = f"{name}-{backend}-{sorted(changes.items())}"
        if key not in cache:
            exp = load_experiment(name)
            if changes:
                exp = _replace(exp, changes)
            out = tmp_path_factory.mktemp(name)
            cache[key] = (execute(exp, backend, out), out)
        return cache[key]

    return run


def _replace(exp, changes: dict):
    text, source = exp.text, exp.source
    for dotted, value in changes.items():
        section, _, key = dotted.rpartition(".")
        if section:
            exp = dataclasses.replace(exp, **{section: dataclasses.replace(getattr(exp, section), **{key: value})})
        else:
            exp = dataclasses.replace(exp, **{key: value})
    object.__setattr__(exp, "source", source)
    object.__setattr__(exp, "text", text)
    return exp


def _assert_safe_flight(r: dict) -> None:
    assert r["ended_by"] == "completed", r["reason"]
    assert r["verdict"] == "passed", r["verdict_reasons"]
    assert r["measured_from"] == "truth"
    assert r["contacts"] == [], r["contacts"]
    assert r["min_separation_m"] >= 0.35
    assert r["max_tracking_error_m"] < 0.200
    assert r["rms_tracking_error_m"] < 0.050


def test_a_scp_four_bars_on_the_simulated_lab(runs):
    r, out = runs("a_scp_four_bars")
    _assert_safe_flight(r)
    assert r["min_bar_clearance_m"] >= 0.500
    assert max(r["goal_errors_m"]) < 0.10
    assert r["infeasible_events"] == []


def test_b_mpc_scp_one_bar_on_the_simulated_lab(runs):
    r, out = runs("b_mpc_scp_one_bar")
    _assert_safe_flight(r)
    assert r["min_bar_clearance_m"] >= 0.500
    assert max(r["goal_errors_m"]) < 0.10
    assert r["replans"] >= 10
    # The bar is not sensed at first: the first plan goes through its 500 mm disc; the flown,
    # re-planned trajectory never does (Fig. 8).
    assert r["first_plan_bar_clearance_m"] < 0.5
    assert (out / "replans.png").read_bytes().startswith(PNG_MAGIC)


def test_c_psg_mpc_reaches_one_vehicle_per_quadrant(runs):
    r, out = runs("c_psg_mpc_quadrants")
    _assert_safe_flight(r)
    assert r["bin_counts"][-1] == [1, 1, 1, 1]
    assert r["hellinger"][-1] == pytest.approx(0.0, abs=1e-9)
    assert len(r["hellinger"]) == len(r["transitions"]) == len(r["near_misses"])
    # Outputs: report, figures, one time-lapse per PSG iteration, video, bag.
    report = json.loads((out / "report.json").read_text())
    assert report["experiment"] == "c_psg_mpc_quadrants" and report["backend"] == "sim"
    for name in ("trajectories.png", "convergence.png", "bin_counts.png", "near_misses.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.std() > 10, name
    assert len(r["timelapse"]) == len(r["hellinger"])
    for k, places in enumerate(r["timelapse_places"]):
        img = cv2.imread(str(out / r["timelapse"][k]))
        assert img is not None and img.shape[:2] == (720, 1280)
    # The time-lapse of every iteration in which vehicles changed quadrant shows one at several
    # distinct places (C's feedback chain leaves a vehicle already at its share where it is).
    assert sum(r["transitions"]) >= 1
    for moved, places in zip(r["transitions"], r["timelapse_places"]):
        assert moved == 0 or max(places) >= 2, (r["transitions"], r["timelapse_places"])
    assert (out / "video.mp4").stat().st_size > 10_000
    # at flight speed: 1280 x 720 at 5 frames a second, as long as the flight (within 10 %)
    meta = next(imageio_ffmpeg.read_frames(str(out / "video.mp4")))
    assert meta["size"] == (1280, 720) and meta["fps"] == pytest.approx(5.0)
    assert abs(meta["duration"] - r["duration_s"]) <= 0.1 * r["duration_s"]
    assert (out / "bag" / "metadata.yaml").exists()


def test_same_seed_same_run_on_the_lockstep_lab(runs):
    r1, _ = runs("c_psg_mpc_quadrants")
    exp = load_experiment("c_psg_mpc_quadrants")
    exp = _replace(exp, {"outputs.timelapse": False, "outputs.video": False, "outputs.bag": False})
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        r2 = execute(exp, "sim", Path(d))
    assert r2["final_positions_m"] == r1["final_positions_m"]
    assert r2["hellinger"] == r1["hellinger"]


@pytest.mark.slow
def test_d_swarm_200_on_the_ideal_backend_with_20_percent_lost_at_iteration_20(tmp_path):
    """The paper's simulation at its scale (200 agents, 5 x 5 bins of 2.5 m, the I, 35 PSG
    iterations, MPC-SCP with 20 steps of 0.5 s, Rcol 250 mm), with issue 8's damage on top: 20 %
    of the agents, drawn at random, lost at iteration 20. The swarm repairs itself."""
    from guidance.psg import Damage

    exp = load_experiment("d_swarm_200_i")
    lost = tuple(int(i) for i in np.random.default_rng(20).choice(200, 40, replace=False))
    exp = _replace(exp, {"psg.damage": (Damage(iteration=20, agents=lost),),
                         "outputs.bag": False})
    r = execute(exp, "ideal", tmp_path)
    assert r["ended_by"] == "completed", r["reason"]
    assert len(r["hellinger"]) == 35
    assert r["hellinger"][0] > 0.3
    assert r["hellinger"][-1] < 0.2
    assert np.mean(r["transitions"][-5:]) < 0.25 * r["transitions"][0]
    # No pair closer than Rcol after the first iteration (the paper's Fig. 3, blue curve).
    assert [nm[0] for nm in r["near_misses"][1:]] == [0] * 34, r["near_misses"]
    lost_events = [e for e in r["safety_events"] if e["kind"] == "damage"]
    assert len(lost_events) == 1 and lost_events[0]["detail"].startswith("remove 40")
    for name in ("convergence.png", "bin_counts.png", "near_misses.png"):
        assert (tmp_path / name).read_bytes().startswith(PNG_MAGIC)


def test_testbed_run_without_arguments(tmp_path):
    """`testbed run` as the README says: experiment C, headless, simulation backend."""
    env = dict(os.environ)
    exe = Path(sys.executable).with_name("testbed")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "hil.cli"]
    proc = subprocess.run(cmd + ["run"], capture_output=True,
                          text=True, timeout=900, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["experiment"] == "c_psg_mpc_quadrants" and summary["backend"] == "sim"
    assert summary["contacts"] == 0
    assert (tmp_path / "runs" / "c_psg_mpc_quadrants-sim-seed3" / "report.json").exists()


def test_a_stopped_mid_crossing_spreads_out_before_landing():
    """A stopped at 8.1 s, mid-crossing: every vehicle brakes to rest on a certified brake and
    lands on a certified descent. (Since the downwash ellipsoid, issue 14, A crosses in one
    layer: no vehicle is above another, so no spread-out is needed; the stacked case, spread
    out first, is tests/test_landing.py.)"""
    from hil.run.loop import run_experiment
    from hil.backends import make_backend

    exp = _replace(load_experiment("a_scp_four_bars"),
                   {"outputs.timelapse": False, "outputs.video": False})
    be = make_backend(exp, "sim")
    try:
        result = run_experiment(exp, be.fleet, truth=be.truth,
                                stop=lambda: be.fleet.clock.now() > 8.1)
        landed = not any(s.in_air for s in be.fleet.status())
        truth_positions = be.truth.positions()
    finally:
        be.fleet.close()
    assert result.ended_by == "interrupted"
    kinds = [e["kind"] for e in result.log.safety_events]
    assert kinds.count("spread_before_landing") == 0 and "landing_uncertified" not in kinds
    assert result.contacts == []
    assert landed and np.all(truth_positions[:, 2] < 0.2)
    xy = truth_positions[:, :2]
    gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + 9 * np.eye(len(xy))
    assert gaps.min() >= 0.35


@pytest.mark.slow
def test_soak_c_for_ten_simulated_minutes_keeps_memory_flat(tmp_path):
    """C flown for 10 simulated minutes in one run, bag on (bench/soak.py flies the full 30):
    the process's memory stays flat and nothing happens beyond the configured VICON occlusions
    and the landings."""
    import collections
    import os

    def rss_mb() -> float:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6

    exp = load_experiment("c_psg_mpc_quadrants")
    exp = _replace(exp, {"psg.iterations": 67, "psg.stop_below": -1.0, "time_limit_s": 1200.0,
                         "outputs.timelapse": False, "outputs.video": False})
    samples: list[tuple[float, float]] = []

    def progress(t: float, label: str) -> None:
        if not samples or t - samples[-1][0] >= 60.0:
            samples.append((t, rss_mb()))

    r = execute(exp, "sim", tmp_path, progress=progress)
    assert r["ended_by"] == "completed" and r["duration_s"] > 600.0
    assert r["contacts"] == [] and r["min_separation_m"] >= 0.35
    after_warm_up = samples[2][1]
    assert samples[-1][1] < 1.10 * after_warm_up, samples
    kinds = collections.Counter(e["kind"] for e in r["safety_events"])
    assert set(kinds) <= {"mocap_lost", "mocap_recovered", "landed"}, kinds
    assert kinds["landed"] == 4 and r["infeasible_events"] == []


def test_c_with_the_distributed_estimate_on_the_ideal_backend(tmp_path):
    """PSG with each agent's own estimate of the swarm distribution (consensus with the agents
    within the communication radius) instead of the exact one: the estimate errors are reported
    per iteration and the formation is still reached."""
    from guidance.psg import PsgSettings

    exp = _replace(load_experiment("c_psg_mpc_quadrants"),
                   {"psg.estimate": PsgSettings(estimate="consensus", comm_radius=6.0, rounds=30),
                    "outputs.bag": False})
    r = execute(exp, "ideal", tmp_path)
    assert r["ended_by"] == "completed", r["reason"]
    assert len(r["consensus_errors"]) == len(r["hellinger"]) >= 1
    assert max(r["consensus_errors"]) < 0.05  # 4 agents all in range: agreement within 5 %
    assert r["bin_counts"][-1] == [1, 1, 1, 1]
    exact = execute(_replace(load_experiment("c_psg_mpc_quadrants"), {"outputs.bag": False}),
                    "ideal", tmp_path / "exact")
    assert exact["consensus_errors"] == []


def test_c_scatter_damage_disturbs_a_reached_formation(tmp_path):
    """Damage by scattering in the run loop: C reaches its formation at iteration 4, after which
    PSG stops moving anyone (M = I at xi = 0); at iteration 5 two vehicles are sent to random bins
    instead, so the formation is disturbed and the chain starts moving again (the repair itself is
    shown at the paper's scale by D's damage test and in tests/test_psg.py)."""
    from guidance.psg import Damage

    base = {"psg.iterations": 6, "psg.stop_below": -1.0, "outputs.bag": False}
    calm = execute(_replace(load_experiment("c_psg_mpc_quadrants"), base), "ideal", tmp_path / "a")
    assert calm["hellinger"][3] == 0.0 and calm["transitions"][4:] == [0, 0]
    hit = _replace(load_experiment("c_psg_mpc_quadrants"),
                   {**base, "psg.damage": (Damage(iteration=5, agents=(0, 1), mode="scatter"),)})
    r = execute(hit, "ideal", tmp_path / "b")
    assert [e["kind"] for e in r["safety_events"]].count("damage") == 1
    assert r["hellinger"][:4] == calm["hellinger"][:4]
    assert r["transitions"][4] >= 1 and r["hellinger"][4] > 0.0
