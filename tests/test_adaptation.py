"""eval.adaptation: the adaptive drivers beside the shipped default they start from."""

import json
from pathlib import Path

import numpy as np
import pytest

import agents
import eval.adaptation
from agents import model_folder
from agents.adaptive import AdaptConfig, AdaptiveDriver, extended_actor
from eval.adaptation import cell_rows, to_markdown
from uturn_env import UTurnEnv
from uturn_env.evaluation import rollout
from uturn_env.ocp import load_optimum
from uturn_env.paper import CELLS, cell_name

ROOT = Path(__file__).resolve().parents[1]
#: A cell whose shipped default is an SAC actor (made without --adapt), what eval.adaptation starts from
CELL = next(((t, lay) for t, lay in [(4, "awd"), *CELLS] if (model_folder(t, lay) / "policy.pt").exists()), None)
NAME = cell_name(*CELL) if CELL else ""
SMALL = AdaptConfig(privileged_iterations=10, student_iterations=10, rounds=1, collect_models=2, collect_starts=2,
                    epochs=1, validation=2, population=4, starts=2, model_pool=2)


@pytest.mark.skipif(CELL is None, reason="every shipped default is an adaptive driver")
def test_rows_are_the_drivers_as_they_drive_and_are_not_redone(tmp_path, monkeypatch):
    """The shipped row is the leaderboard's record of that driver (results/leaderboard.json, another command);
    the adaptive row is the saved driver driven again; a measured cell is read back."""
    board = json.loads((ROOT / "results" / "leaderboard.json").read_text())
    record = next(r for r in board["rows"] if (r["tyre"], r["layout"], r["driver"]) == (*CELL, "sac-es"))
    result = cell_rows(*CELL, tmp_path, draw=2, log=lambda *_: None, config=SMALL)
    shipped, told, student = result["rows"]
    assert shipped["gap_pct"] == pytest.approx(record["gap_ocp_pct"], abs=1e-9)
    assert shipped["robustness_finished"] / shipped["robustness_runs"] == pytest.approx(record["robust_finish_rate"])
    driver = AdaptiveDriver.load(tmp_path / NAME / "driver")
    run = rollout(UTurnEnv(*CELL), driver, seed=0)
    assert student["gap_pct"] == pytest.approx(100 * (run.time / load_optimum(*CELL).manoeuvre_time - 1), abs=1e-9)
    assert driver.estimator is not None
    # the privileged ES moves the weights of the feature inputs (the mean weights; the kept ones may be the start)
    vector, _ = extended_actor(agents.SACDriver(model_folder(*CELL)).policy.actor.state_dict())
    with np.load(tmp_path / NAME / "privileged.npz") as data:
        weights = vector.state_dict(data["theta"])["latent_pi.0.weight"]
    assert np.abs(weights[:, -3:].numpy()).max() > 0
    stamp = (tmp_path / NAME / "adaptation.json").stat().st_mtime_ns
    assert cell_rows(*CELL, tmp_path, draw=2, log=lambda *_: None, config=SMALL) == result
    assert (tmp_path / NAME / "adaptation.json").stat().st_mtime_ns == stamp  # read back, not redone
    text = to_markdown([result])
    assert f"| {CELL[0]}-{CELL[1]} |" in text and f"{shipped['robustness_finished']}/50" in text
    # the leaderboard plug-in factory: the run's driver in its cell, None elsewhere
    monkeypatch.setattr(eval.adaptation, "RUNS", tmp_path)
    plugin = eval.adaptation.driver(*CELL)
    assert rollout(UTurnEnv(*CELL), plugin, seed=0).time == run.time
    other = next(c for c in CELLS if c != CELL)
    assert eval.adaptation.driver(*other) is None
