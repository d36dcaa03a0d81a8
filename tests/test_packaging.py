"""The built wheel carries the three packages, the shipped optima and drivers, and the configuration files."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel_names(tmp_path_factory) -> set[str]:
    pytest.importorskip("setuptools", reason="building the wheel needs setuptools")
    # built from a copy of the sources, so that no build/ folder left in the checkout can add stale files
    source, out = tmp_path_factory.mktemp("source"), tmp_path_factory.mktemp("wheel")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, source / name)
    for name in ("uturn_env", "agents", "eval"):
        shutil.copytree(ROOT / name, source / name, ignore=shutil.ignore_patterns("__pycache__", "*.so"))
    done = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                           "-w", str(out), str(source)], capture_output=True, text=True, timeout=300)
    if done.returncode != 0 and "No module named pip" in done.stderr:
        pytest.skip("pip is not available to build the wheel")
    assert done.returncode == 0, done.stderr[-3000:]
    (wheel,) = out.glob("uturn_gym-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        return set(archive.namelist())


def shipped(folder: str, patterns: tuple[str, ...]) -> list[str]:
    return sorted(p.relative_to(ROOT).as_posix() for pattern in patterns for p in (ROOT / folder).glob(pattern)
                  if "__pycache__" not in p.parts)


def test_wheel_carries_packages_data_and_drivers(wheel_names):
    expected = (shipped("uturn_env", ("**/*.py", "data/optima/*.npz", "data/env_optima/*.npz", "ocp/references/*.npz"))
                + shipped("agents", ("**/*.py", "recipes.toml", "zoo/*.yml", "models/**/*.pt", "models/**/*.npz",
                                     "models/**/*.json", "models/**/*.csv", "models/**/*.jsonl"))
                + shipped("eval", ("*.py", "*.md")))
    weights = [name for name in expected if name.endswith(("policy.pt", "adaptive.npz"))]
    assert len(weights) >= 24  # 12 cells x (sac, sac-es): an SAC actor or an adaptive driver
    missing = [name for name in expected if name not in wheel_names]
    assert not missing, missing
    assert not [name for name in wheel_names if name.startswith(("tests/", "runs/", "results/"))]


def test_leaderboard_uses_the_checkouts_folders_from_a_checkout_else_the_working_directory(tmp_path):
    from eval import project_path
    from eval.drivers import RUNS
    from eval.leaderboard import RESULTS, build_parser

    assert RESULTS == ROOT / "results" and RUNS == ROOT / "runs"
    assert project_path("runs", root=tmp_path) == Path("runs")  # installed: no pyproject.toml beside the packages
    (tmp_path / "pyproject.toml").write_text("")
    assert project_path("runs", root=tmp_path) == tmp_path / "runs"
    helps = {a.dest: a.help for a in build_parser()._actions}
    assert "ocp, env-optimum, ocp-tracker, reference, sac, sac-es, runs, run:<name>" in helps["drivers"]
