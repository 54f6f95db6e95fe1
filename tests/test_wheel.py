"""The package installs like one: a wheel built from the source tree, installed into a fresh venv,
runs ``testbed list`` and flies a shipped experiment from a folder that is not the checkout.

Offline and quick: the wheel is built without build isolation (``pip wheel --no-deps
--no-build-isolation``) from a copy of the tree, installed with ``--no-deps`` into a venv made
without pip, whose dependencies come from this test venv's site-packages (a ``.pth`` line; the
project's own editable install there is not active, since ``.pth`` files of a directory added
that way are not run). Everything the installed package reads must then come from the wheel.
"""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CODE = ("drones", "guidance", "testbed", "hil")


def test_every_package_of_the_source_tree_is_in_the_wheel_list():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for top in CODE for p in (ROOT / top).rglob("__init__.py")}
    assert found - listed == set(), "add these packages to [tool.setuptools] packages in pyproject.toml"
    assert "fft_data" in listed


def _copy_tree(dest: Path) -> None:
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "bags", "*.egg-info")
    for name in (*CODE, "data"):
        shutil.copytree(ROOT / name, dest / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, dest / name)


def _run(cmd: list, cwd: Path, env: dict, timeout: float = 120) -> str:
    out = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True,
                         timeout=timeout, check=False)
    assert out.returncode == 0, f"{cmd} failed ({out.returncode}):\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    return out.stdout


@pytest.mark.slow
def test_a_built_wheel_flies_a_shipped_experiment_from_any_folder(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    src = tmp_path / "src"
    _copy_tree(src)
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
          "-q", "-w", tmp_path / "dist", src], tmp_path, env)
    wheels = sorted((tmp_path / "dist").glob("fft_replica-*.whl"))
    assert len(wheels) == 1

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], tmp_path, env)
    py = venv / "bin" / "python"
    purelib = Path(_run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                        tmp_path, env).strip())
    deps = [p for p in {*site.getsitepackages(), sysconfig.get_paths()["purelib"],
                        sysconfig.get_paths()["platlib"]} if Path(p).is_dir()]
    (purelib / "test_venv_dependencies.pth").write_text("\n".join(sorted(deps)) + "\n")
    _run([sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", "--no-index", "-q",
          wheels[0]], tmp_path, env)

    work = tmp_path / "elsewhere"
    work.mkdir()
    where = _run([py, "-c", "import hil, drones.config as c; print(hil.__file__); print(c.data_dir())"],
                 work, env).split()
    assert all(Path(w).is_relative_to(venv) for w in where), where  # nothing from the checkout

    testbed = venv / "bin" / "testbed"
    listing = _run([testbed, "list"], work, env)
    for name in ("a_scp_four_bars", "b_mpc_scp_one_bar", "c_psg_mpc_quadrants", "d_swarm_200_i",
                 "quadrants_2x2", "i_5x5"):
        assert name in listing
    assert "pybullet build time" not in listing

    out = _run([testbed, "run", "a_scp_four_bars", "--backend", "ideal", "--out", "run"], work, env,
               timeout=300)
    assert "pybullet build time" not in out
    report = json.loads((work / "run" / "report.json").read_text())
    assert report["ended_by"] == "completed"
    assert report["min_bar_clearance_m"] > 0.5  # the paper's 500 mm from each bar's axis, flown
    assert report["max_tracking_error_m"] < 0.05
    mcap = list((work / "run" / "bag").glob("*.mcap"))
    assert len(mcap) == 1 and mcap[0].stat().st_size > 10_000
