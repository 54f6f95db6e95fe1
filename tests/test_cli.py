"""The `testbed` command: listing, and runs stopped from outside still land and leave their outputs."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.bag import read_bag


def _testbed(*args: str) -> list[str]:
    exe = Path(sys.executable).with_name("testbed")
    return ([str(exe)] if exe.exists() else [sys.executable, "-m", "hil.cli"]) + list(args)


def test_list_names_the_shipped_experiments_and_formations():
    proc = subprocess.run(_testbed("list"), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    for name in ("a_scp_four_bars", "b_mpc_scp_one_bar", "c_psg_mpc_quadrants", "d_swarm_200_i",
                 "i_5x5", "quadrants_2x2"):
        assert name in proc.stdout


def test_unknown_experiment_is_a_usage_error():
    proc = subprocess.run(_testbed("run", "no_such_experiment"), capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2
    assert "no_such_experiment" in proc.stderr and "a_scp_four_bars" in proc.stderr


def _wait_for_bag_flight(out: Path, timeout: float) -> None:
    """Wait until the run has been flying for a while (its bag has grown past the take-off)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        mcaps = list((out / "bag").glob("*.mcap"))
        if mcaps and mcaps[0].stat().st_size > 60_000:
            return
        time.sleep(0.2)
    raise AssertionError("the run never got airborne")


@pytest.mark.parametrize("sig,status,ended", [(signal.SIGINT, 130, "interrupted"),
                                              (signal.SIGTERM, 130, "interrupted")])
def test_a_stopped_run_lands_and_writes_everything(tmp_path, sig, status, ended):
    out = tmp_path / "run"
    proc = subprocess.Popen(_testbed("run", "a_scp_four_bars", "--backend", "ideal", "--realtime",
                                     "--out", str(out)),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_bag_flight(out, 120)
        t_kill = time.monotonic()
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == status, stderr[-2000:]
    report = json.loads((out / "report.json").read_text())
    assert report["ended_by"] == ended
    # It stopped early: the plan lasts 10 s plus settling, the run was cut well before.
    assert report["duration_s"] < 12.0
    bag = read_bag(out / "bag")
    assert bag.complete and bag.end is not None
    assert set(bag.mocap) == {"cf1", "cf2", "cf3", "cf4"}
    last = max(float(s.arrival_times[-1]) for s in bag.mocap.values())
    # The bag holds the flight up to the end of the run, landing included.
    assert last >= report["duration_s"] - 0.5
    assert all(len(s.positions) > 100 for s in bag.setpoints.values())
