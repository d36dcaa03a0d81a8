"""``python -m eval.envelope_draw``: the exact finish-rate interval against its closed forms and scipy's binomial
test, and the command on a tiny draw (its rows against the runs themselves, and a run on one cell keeping the
others)."""

import json

import numpy as np
import pytest
from scipy import stats

from eval.envelope_draw import finish_interval, main, weights_digest
from eval.leaderboard import robustness_runs
from uturn_env.robustness import envelope_draw


def test_finish_interval_closed_forms_and_scipy():
    for n in (1, 7, 50, 200):
        # all finished: the lower end solves p^n = 0.025; none: the upper end solves (1 - p)^n = 0.025
        assert finish_interval(n, n) == pytest.approx((0.025 ** (1 / n), 1.0))
        assert finish_interval(0, n) == pytest.approx((0.0, 1 - 0.025 ** (1 / n)))
        for k in range(0, n + 1, max(1, n // 5)):
            ci = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
            assert finish_interval(k, n) == pytest.approx((ci.low, ci.high), abs=1e-9)
    for finished, cases in ((3, 2), (-1, 5), (1, 0), (1.0, 2)):
        with pytest.raises(ValueError, match="need 0 <= finished <= cases"):
            finish_interval(finished, cases)  # type: ignore[arg-type]


class _Hold:
    """Full throttle, wheel straight: leaves the road at the arc (or stalls), never finishes."""

    def __call__(self, obs):
        return np.array([0.0, 1.0], dtype=np.float32)


def test_the_command_counts_the_runs_and_keeps_the_other_cells(tmp_path, monkeypatch):
    import agents

    cases = 3
    shipped = agents.model_folder(4, "awd")
    main(["--cells", "4-awd", "--cases", str(cases), "--folder", str(shipped), "--out", str(tmp_path)])
    monkeypatch.setattr(agents, "SACDriver", lambda folder: _Hold())
    main(["--cells", "1-fwd", "--cases", str(cases), "--out", str(tmp_path)])
    rows = json.loads((tmp_path / "envelope_draw.json").read_text())
    assert [(r["tyre"], r["layout"]) for r in rows] == [(1, "fwd"), (4, "awd")]  # cell order, both kept
    held, default = rows
    monkeypatch.undo()
    episodes = robustness_runs(agents.SACDriver(shipped), 4, "awd", envelope_draw(cases))
    assert default["finished"] == sum(e.finished for e in episodes) and default["cases"] == cases
    assert [f["seed"] for f in default["failures"]] == [c.seed for c, e in zip(envelope_draw(cases), episodes)
                                                        if not e.finished]
    assert default["weights"] == weights_digest(shipped)  # which weights the row was measured on
    assert held["weights"] == weights_digest(agents.model_folder(1, "fwd"))
    assert held["finished"] == 0 and len(held["failures"]) == cases
    assert held["ci95"] == pytest.approx([0.0, 1 - 0.025 ** (1 / cases)])
    text = (tmp_path / "envelope_draw.md").read_text()
    assert "| 1-fwd | sac-es | 0/3 |" in text and "| 4-awd |" in text
    (tmp_path / "envelope_draw.md").unlink()
    main(["--report-only", "--out", str(tmp_path)])  # the same table again, from the json alone
    assert (tmp_path / "envelope_draw.md").read_text() == text
    failed = len(held["failures"]) + len(default["failures"])
    assert f"| failed | {failed} |" in text and f"| finished | {2 * cases - failed} |" in text
    main(["--cells", "1-fwd", "--cases", "1", "--variant", "sac", "--out", str(tmp_path)])  # another driver's row
    rows = json.loads((tmp_path / "envelope_draw.json").read_text())
    assert [(r["tyre"], r["layout"], r["driver"]) for r in rows] == [
        (1, "fwd", "sac"), (1, "fwd", "sac-es"), (4, "awd", str(shipped))]  # its own row, the others kept
    with pytest.raises(SystemExit):
        main(["--cells", "4-awd,1-fwd", "--folder", str(shipped), "--out", str(tmp_path)])


def test_start_conditions_are_the_resets_of_the_doubled_box():
    from eval.envelope_draw import start_conditions

    starts = start_conditions(2, "fwd", envelope_draw(60))
    half = np.array([2.0, 1.0, 0.1])  # twice RANDOM_START: speed +-2 m/s, offset +-1 m, heading +-0.1 rad
    assert np.all(np.abs(starts) <= half) and np.all(starts.max(axis=0) > 0.8 * half)
    assert np.all(starts.min(axis=0) < -0.8 * half)
    # each one the start of the case's own env (its model, the compiled step, its sensor noise) after its reset
    from uturn_env.dynamics import ALPHA, SN, V
    from uturn_env.env import START_SPEED

    for k in (0, 17, 59):
        case = envelope_draw(60)[k]
        env = case.env(2, "fwd")
        env.reset(seed=case.seed, options=case.options)
        state = env.unwrapped.state
        assert np.array_equal(starts[k], [state[V] - START_SPEED, state[SN], state[ALPHA]])


@pytest.mark.parametrize("module", ["eval.envelope_draw", "eval.grip", "eval.time_loss", "eval.tracker"])
def test_a_bad_cell_is_a_usage_error_naming_it(module, capsys):
    import importlib

    with pytest.raises(SystemExit) as exit_info:
        importlib.import_module(module).main(["--cells", "9-xyz"])
    assert exit_info.value.code == 2 and "'9-xyz'" in capsys.readouterr().err
