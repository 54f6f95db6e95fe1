"""testbed campaign on Ray (issue 16): experiment C over a few seeds on the ideal backend, two
local Ray workers (one cluster for the module: Ray takes seconds to start). Runs complete, their
folders agree with campaign.json, a sweep is flown per value, a seed equals its solo run, a run
that raises is recorded as failed, Ctrl-C keeps a partial campaign and --resume finishes it."""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from drones.config import ConfigError
from hil.campaign.runner import run_campaign
from hil.campaign.spec import CampaignSpec, dump_toml, parse_sets
from hil.run.config import load_experiment
from hil.run.execute import execute

C = "c_psg_mpc_quadrants"
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cluster():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


def _report(out: Path, entry: dict) -> dict:
    return json.loads((out / entry["run_dir"] / "report.json").read_text())


def test_sweep_campaign_runs_agree_with_their_folders(cluster, tmp_path):
    spec = CampaignSpec(C, seeds=(1, 2), backend="ideal", sweep=parse_sets(
        ["psg.estimate.variant=paper,feedback", "psg.iterations=3"]))
    result = run_campaign(spec, tmp_path, workers=2)
    camp = json.loads((tmp_path / "campaign.json").read_text())
    assert result.status == camp["status"] == "completed" and result.flown == 4
    assert camp["engine"]["name"] == "ray" and camp["engine"]["workers"] == 2
    assert camp["experiment"] == C and camp["sweep"] == {
        "psg.estimate.variant": ["paper", "feedback"], "psg.iterations": [3]}
    assert [(r["seed"], r["values"]["psg.estimate.variant"]) for r in camp["runs"]] == [
        (s, v) for v in ("paper", "feedback") for s in (1, 2)]
    for entry in camp["runs"]:
        report = _report(tmp_path, entry)
        assert entry["ended_by"] == report["ended_by"] == "completed"
        assert entry["min_separation_m"] == report["min_separation_m"] >= 0.35
        assert entry["final_hellinger"] == report["hellinger"][-1]
        assert entry["iterations_to_converge"] == (
            len(report["hellinger"]) if report["hellinger"][-1] == 0.0 else None)
        kinds = [e["kind"] for e in report["safety_events"]]
        assert entry["events"] == {k: kinds.count(k) for k in kinds}
        assert entry["wall_time_s"] > 0 and entry["psg_iterations"] <= 3
        flown = load_experiment(tmp_path / entry["run_dir"] / "experiment.toml")
        assert flown.psg.estimate.variant == entry["values"]["psg.estimate.variant"]
        assert not (tmp_path / entry["run_dir"] / "bag").exists()          # off in campaigns
    # the feedback chain reaches the formation on each of these seeds
    assert all(r["iterations_to_converge"] for r in camp["runs"][2:])
    md = (tmp_path / "campaign.md").read_text()
    assert "psg.estimate.variant=feedback" in md and "completed" in md
    assert {"figures/min_separation_m.png", "figures/iterations_to_converge.png"} <= set(
        camp["figures"])
    assert (tmp_path / "figures" / "final_hellinger.png").read_bytes()[:4] == b"\x89PNG"


def test_ctrl_c_keeps_finished_runs_then_resume_finishes_and_a_failed_run_is_recorded(
        cluster, tmp_path):
    spec = CampaignSpec(C, seeds=(3, 4, 5, 6), backend="ideal")
    # seed 6 cannot write its run folder (a file is in the way): that run raises
    (tmp_path / "runs").mkdir(parents=True)
    (tmp_path / "runs" / "seed6").write_text("in the way")

    def ctrl_c(entry, done, total):
        signal.raise_signal(signal.SIGINT)       # the Ctrl-C of a terminal, after the first run

    # a terminal's handler: a process started in the background inherits SIGINT ignored
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        first = run_campaign(spec, tmp_path, workers=2, progress=ctrl_c)
    finally:
        signal.signal(signal.SIGINT, old)
    partial = json.loads((tmp_path / "campaign.json").read_text())
    assert first.status == partial["status"] == "interrupted"
    assert 1 <= len(partial["runs"]) < 4 and first.flown == len(partial["runs"])
    assert first.cancelled == 1            # at most 2 runs in flight: the other one
    kept = {r["run_dir"]: (tmp_path / r["run_dir"] / "report.json").stat().st_mtime_ns
            for r in partial["runs"] if r["ended_by"] == "completed"}
    assert (tmp_path / "campaign.md").exists()

    second = run_campaign(spec, tmp_path, workers=2, resume=True)
    camp = second.campaign
    assert second.status == "completed" and len(camp["runs"]) == 4
    assert second.flown == 4 - len(kept)                  # finished runs are not flown again
    for run_dir, mtime in kept.items():
        assert (tmp_path / run_dir / "report.json").stat().st_mtime_ns == mtime
    failed = [r for r in camp["runs"] if r.get("error")]
    assert [r["seed"] for r in failed] == [6] and failed[0]["ended_by"] == "error"
    assert "FileExistsError" in failed[0]["error"] or "NotADirectoryError" in failed[0]["error"]
    assert all(r["ended_by"] == "completed" for r in camp["runs"] if r["seed"] != 6)
    assert "seed 6" in (tmp_path / "campaign.md").read_text()
    # a seed in the campaign is the same run as alone (testbed run C --seed 4 --backend ideal)
    exp = load_experiment(C, seed=4)
    exp = dataclasses.replace(exp, outputs=dataclasses.replace(exp.outputs, bag=False))
    solo = execute(exp, "ideal", tmp_path / "solo")
    flown = _report(tmp_path, next(r for r in camp["runs"] if r["seed"] == 4))
    for key in ("hellinger", "transitions", "bin_counts", "final_positions_m",
                "min_separation_m", "max_tracking_error_m", "verdict"):
        assert flown[key] == solo[key], key


def test_command_line_joins_a_cluster_and_validates_before_flying(cluster, tmp_path):
    out = tmp_path / "camp"
    done = subprocess.run(
        [sys.executable, "-m", "hil.cli", "campaign", C, "--seeds", "1", "--first-seed", "7",
         "--set", "psg.iterations=2", "--address", cluster, "--workers", "1", "--out", str(out)],
        capture_output=True, text=True, cwd=ROOT, timeout=240)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["status"] == "completed" and summary["runs"] == 1
    camp = json.loads((out / "campaign.json").read_text())
    assert camp["runs"][0]["seed"] == 7 and camp["runs"][0]["psg_iterations"] <= 2
    bad = subprocess.run(
        [sys.executable, "-m", "hil.cli", "campaign", C, "--seeds", "2",
         "--set", "vicon.dropout_probability=0,7", "--address", cluster, "--out",
         str(tmp_path / "bad")], capture_output=True, text=True, cwd=ROOT, timeout=240)
    assert bad.returncode == 2 and "vicon.dropout_probability" in bad.stderr
    assert not (tmp_path / "bad" / "runs").exists()              # nothing flew


def test_sweep_values_and_toml_round_trip():
    assert parse_sets(["a.b=0,0.02,0.05", "m=paper,feedback", "p=[1,2],[3,4]"]) == {
        "a.b": [0, 0.02, 0.05], "m": ["paper", "feedback"], "p": [[1, 2], [3, 4]]}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_sets(["novalue"])
    import tomllib

    table = tomllib.loads((ROOT / "data" / "experiments" / "a_scp_four_bars.toml").read_text())
    assert tomllib.loads(dump_toml(table)) == table
    with pytest.raises(ConfigError, match="psg.nonsense"):
        CampaignSpec(C, seeds=(0,), sweep={"psg.nonsense": [1]}).validate()


def test_a_swept_copy_still_finds_a_mask_named_relative_to_its_experiment(tmp_path):
    from hil.campaign.spec import load_run_experiment

    lab = tmp_path / "lab"
    lab.mkdir()
    (lab / "corners.txt").write_text("X.\n.X\n")
    text = (ROOT / "data" / "experiments" / f"{C}.toml").read_text()
    (lab / "c.toml").write_text(text.replace('formation = "uniform"', 'formation = "corners.txt"'))
    run = tmp_path / "campaign" / "runs" / "sweep00-seed1" / "experiment.toml"
    exp = load_run_experiment(str(lab / "c.toml"), 1, {"psg.iterations": 3}, {"bag": False},
                              write_to=run)
    assert exp.psg.iterations == 3 and exp.seed == 1 and not exp.outputs.bag
    assert sorted(exp.formation_pi(exp.psg.formation)) == [0.0, 0.0, 0.5, 0.5]


def test_without_ray_the_command_says_how_to_install_it(tmp_path):
    """Ray is an optional extra: with its import failing, the command exits 2 with the pip line."""
    code = ("import sys; sys.modules['ray'] = None; from hil.cli.main import main; "
            f"sys.exit(main(['campaign', '{C}', '--seeds', '1', '--out', r'{tmp_path}']))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                          timeout=120)
    assert done.returncode == 2 and "pip install -e '.[campaign]'" in done.stderr, done.stderr
