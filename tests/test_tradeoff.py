"""eval.tradeoff: the measured path from a shipped driver towards a faster one."""

import json
from pathlib import Path

import pytest

from agents import model_folder
from eval.tradeoff import cell_rows, main, to_markdown
from uturn_env.paper import CELLS, cell_name

ROOT = Path(__file__).resolve().parents[1]
#: A cell whose shipped default is an SAC actor (made without --adapt): what eval.tradeoff's gradient starts from
CELL = next(((t, lay) for t, lay in [(4, "awd"), *CELLS] if (model_folder(t, lay) / "policy.pt").exists()), None)
NAME = cell_name(*CELL) if CELL else ""


@pytest.mark.skipif(CELL is None, reason="every shipped default is an adaptive driver")
def test_the_path_starts_at_the_shipped_driver_and_is_not_redone(tmp_path):
    """Iteration 0 is the shipped default driver: its nominal time and robustness-set finishes are the leaderboard's
    record of that driver (results/leaderboard.json, written by another command)."""
    board = json.loads((ROOT / "results" / "leaderboard.json").read_text())
    row = next(r for r in board["rows"] if (r["tyre"], r["layout"], r["driver"]) == (*CELL, "sac-es"))
    result = cell_rows(*CELL, tmp_path, iterations=10, every=10, log=lambda *_: None)
    start = result["points"][0]
    assert (start["iteration"], start["kind"]) == (0, "iterate")
    assert start["gap_pct"] == pytest.approx(row["gap_ocp_pct"], abs=1e-9)
    assert start["robust_finished"] / start["robust_runs"] == pytest.approx(row["robust_finish_rate"])
    assert [p["iteration"] for p in result["points"]] == [0, 10, result["points"][-1]["iteration"]]
    assert result["points"][1]["gap_pct"] != start["gap_pct"]  # the gradient moved the driver
    stamp = (tmp_path / NAME / "tradeoff.json").stat().st_mtime_ns
    assert cell_rows(*CELL, tmp_path, iterations=10, every=10, log=lambda *_: None) == result
    assert (tmp_path / NAME / "tradeoff.json").stat().st_mtime_ns == stamp  # read back, not redone
    text = to_markdown([result])
    assert f"| {CELL[0]}-{CELL[1]} |" in text and f"{start['robust_finished']}/50" in text
    # --cells re-measures those cells only: the rows of the other cells of an existing tradeoff.json are kept, in
    # the cell order (the cell's own row is replaced, here by its cached run)
    shipped = json.loads((ROOT / "results" / "tradeoff.json").read_text())
    other = next(r for r in shipped if (r["tyre"], r["layout"]) != CELL)
    out = tmp_path / "out"
    out.mkdir()
    (out / "tradeoff.json").write_text(json.dumps([other, {**other, "tyre": CELL[0], "layout": CELL[1]}]))
    main(["--cells", NAME, "--iterations", "10", "--every", "10", "--runs", str(tmp_path), "--out", str(out)])
    rows = json.loads((out / "tradeoff.json").read_text())
    assert rows == sorted([other, json.loads(json.dumps(result))], key=lambda r: CELLS.index((r["tyre"], r["layout"])))


def test_an_adaptive_default_is_its_shipped_driver_alone(tmp_path, monkeypatch):
    """A cell whose default is an adaptive driver has no SAC actor for the gradient: its row is that driver at
    iteration 0 (measured, marked adaptive), no gradient run. The driver here: the gravel-AWD SAC-stage actor with
    zero weights on the model-error inputs and no estimator, which drives exactly as that actor; so its point is the
    leaderboard's record of the shipped `sac` variant (results/leaderboard.json, written by another command)."""
    import numpy as np

    import agents
    from agents.adaptive import AdaptiveDriver, actor_layers_of, extended_actor

    actor = agents.SACDriver(model_folder(4, "awd", "sac"))
    vector, theta = extended_actor(actor.policy.actor.state_dict())
    models = tmp_path / "models"
    AdaptiveDriver(actor_layers_of(vector, theta), None, 20).save(models / "sac-es" / "tyre4_awd", actor.config,
                                                                  {"command": "test"})
    monkeypatch.setattr(agents, "MODELS", models)
    result = cell_rows(4, "awd", tmp_path / "runs", iterations=10, every=10, log=lambda *_: None)
    assert not (tmp_path / "runs").exists()  # no gradient run
    assert result["driver"] == "adaptive" and [(p["iteration"], p["kind"]) for p in result["points"]] == [
        (0, "iterate"), (0, "kept")]
    board = json.loads((ROOT / "results" / "leaderboard.json").read_text())
    row = next(r for r in board["rows"] if (r["tyre"], r["layout"], r["driver"]) == (4, "awd", "sac"))
    start = result["points"][0]
    # the adaptive driver's actor runs in float64 (agents.adaptive), the SAC actor in torch float32
    assert start["gap_pct"] == pytest.approx(row["gap_ocp_pct"], abs=1e-4)
    assert start["robust_finished"] / start["robust_runs"] == pytest.approx(row["robust_finish_rate"])
    text = to_markdown([result])
    assert "| 4-awd (adaptive) |" in text and "iteration 0 only (4-awd)" in text
    assert np.isfinite(start["gap_pct"])
