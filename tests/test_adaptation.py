"""eval.adaptation: the adaptive drivers beside the shipped default they start from."""

import json
from pathlib import Path

import numpy as np
import pytest

import eval.adaptation
from agents.adaptive import AdaptConfig, AdaptiveDriver
from eval.adaptation import cell_rows, to_markdown
from uturn_env import UTurnEnv
from uturn_env.evaluation import rollout
from uturn_env.ocp import load_optimum

ROOT = Path(__file__).resolve().parents[1]
SMALL = AdaptConfig(privileged_iterations=10, student_iterations=10, rounds=1, collect_models=2, collect_starts=2,
                    epochs=1, validation=2, population=4, starts=2, model_pool=2)


def test_rows_are_the_drivers_as_they_drive_and_are_not_redone(tmp_path, monkeypatch):
    """The shipped row is the leaderboard's record of that driver (results/leaderboard.json, another command);
    the adaptive row is the saved driver driven again; a measured cell is read back."""
    board = json.loads((ROOT / "results" / "leaderboard.json").read_text())
    record = next(r for r in board["rows"] if (r["tyre"], r["layout"], r["driver"]) == (4, "awd", "sac-es"))
    result = cell_rows(4, "awd", tmp_path, draw=2, log=lambda *_: None, config=SMALL)
    shipped, told, student = result["rows"]
    assert shipped["gap_pct"] == pytest.approx(record["gap_ocp_pct"], abs=1e-9)
    assert shipped["robustness_finished"] / shipped["robustness_runs"] == pytest.approx(record["robust_finish_rate"])
    driver = AdaptiveDriver.load(tmp_path / "tyre4_awd" / "driver")
    run = rollout(UTurnEnv(4, "awd"), driver, seed=0)
    assert student["gap_pct"] == pytest.approx(100 * (run.time / load_optimum(4, "awd").manoeuvre_time - 1), abs=1e-9)
    assert driver.estimator is not None and np.abs(driver.actor[0][0][:, -3:]).max() > 0  # the features are used
    stamp = (tmp_path / "tyre4_awd" / "adaptation.json").stat().st_mtime_ns
    assert cell_rows(4, "awd", tmp_path, draw=2, log=lambda *_: None, config=SMALL) == result
    assert (tmp_path / "tyre4_awd" / "adaptation.json").stat().st_mtime_ns == stamp  # read back, not redone
    text = to_markdown([result])
    assert "| 4-awd |" in text and f"{shipped['robustness_finished']}/50" in text
    # the leaderboard plug-in factory: the run's driver in its cell, None elsewhere
    monkeypatch.setattr(eval.adaptation, "RUNS", tmp_path)
    plugin = eval.adaptation.driver(4, "awd")
    assert rollout(UTurnEnv(4, "awd"), plugin, seed=0).time == run.time
    assert eval.adaptation.driver(1, "awd") is None
