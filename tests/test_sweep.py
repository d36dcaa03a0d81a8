"""eval.sweep: a tiny cells x seeds sweep through a local Ray, resumability, and the seed-table statistics."""

import json
import math
import shlex
import subprocess
import sys
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from agents.cli import parse
from agents.pipeline import kept_folder, run_name
from eval.envelope_draw import weights_digest
from eval.sweep import bootstrap_ci, iqm_with_ci, parse_seeds
from eval.sweep import to_markdown as to_table

ROOT = Path(__file__).resolve().parents[1]
SCREEN = "--screen-iterations 1 --screen-window 1"  # each run: two candidates, screened after one ES iteration
TINY = ("--timesteps 300 --max-timesteps 300 --learning-starts 100 --eval-freq 300 --checkpoint-freq 300 "
        "--eval-starts 1 --es-iterations 2 --es-eval-every 1 --es-eval-starts 1 --es-model-pool 1 --es-population 2 "
        f"--es-starts 2 --es-decay-iterations 0 --no-adapt {SCREEN}")  # no step decay: the test gives the runs a larger
# budget; --no-adapt: SAC, then ES, whatever the cell's recipe appends


def sweep(tmp_path, *extra, train_args=TINY):
    return subprocess.run([sys.executable, "-m", "eval.sweep", "--cells", "2-fwd", "--seeds", "0,1",
                           "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "results"),
                           "--train-args", train_args, *extra], cwd=ROOT, capture_output=True, text=True, timeout=900)


def test_tiny_sweep_runs_on_ray_and_resumes(tmp_path):
    pytest.importorskip("ray")
    pytest.importorskip("rliable")
    done = sweep(tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "2 runs on Ray" in done.stdout
    rows = json.loads((tmp_path / "results" / "seeds.json").read_text())
    assert [(r["tyre"], r["layout"], r["seed"]) for r in rows] == [(2, "fwd", 0), (2, "fwd", 1)]
    for r in rows:
        assert set(r) >= {"tyre", "layout", "seed", "gap_pct", "finished", "cpu_seconds", "robust_finish_rate"}
        assert r["cpu_seconds"] > 0 and 0.0 <= r["robust_finish_rate"] <= 1.0
        meta = json.loads((Path(r["run"]) / "driver" / "meta.json").read_text())
        expected = "python train.py --tyre 2 --layout fwd" + (f" --seed {r['seed']}" if r["seed"] else "")
        assert meta["command"].startswith(f"{expected} {SCREEN} ") and meta["seed"] == r["seed"]
        parsed = parse(shlex.split(meta["command"])[2:])[1:]  # the recorded command holds the sweep's flags too
        assert parsed == parse([*shlex.split(expected)[2:], *shlex.split(TINY)])[1:]
        assert meta["kept_seed"] in (2 * r["seed"], 2 * r["seed"] + 1)  # the candidates of run seed s: 2s, 2s+1
        assert [c["seed"] for c in r["candidates"]] == [2 * r["seed"], 2 * r["seed"] + 1]
        kept = [c for c in r["candidates"] if c["kept"]]
        assert [c["seed"] for c in kept] == [meta["kept_seed"]] and kept[0]["ran_to_end"]
    assert (tmp_path / "runs" / "tyre2_fwd").is_dir() and (tmp_path / "runs" / "tyre2_fwd_seed1").is_dir()
    # a run's driver folder alone (as shipped, without the run folder) gives the same row, robustness set driven again
    from eval.sweep import row_of_driver

    for r in rows:
        alone = row_of_driver(Path(r["run"]) / "driver")
        assert alone["run"] == str(Path(r["run"]) / "driver")
        same = [json.dumps({k: v for k, v in row.items() if k != "run"}, sort_keys=True) for row in (alone, r)]
        assert same[0] == same[1]  # as json: a gap of nan (DNF) equals itself
    # two seeds are two different runs
    a, b = (np.load(kept_folder(Path(r["run"]), json.loads((Path(r["run"]) / "pipeline.json").read_text()))
                    / "es" / "es_state.npz")["theta"] for r in rows)
    assert not np.array_equal(a, b)
    history = {r["run"]: (kept_folder(Path(r["run"]), json.loads((Path(r["run"]) / "pipeline.json").read_text()))
                          / "es" / "es.csv").read_bytes() for r in rows}
    again = sweep(tmp_path)
    assert again.returncode == 0, again.stderr[-3000:]
    for r in rows:  # not redone: the pipeline says so, no ES iteration added
        state = json.loads((Path(r["run"]) / "pipeline.json").read_text())
        assert (kept_folder(Path(r["run"]), state) / "es" / "es.csv").read_bytes() == history[r["run"]]
    assert json.loads((tmp_path / "results" / "seeds.json").read_text()) == rows
    table = (tmp_path / "results" / "seeds.md").read_text()
    kept = next(c for c in rows[0]["candidates"] if c["kept"])["seed"]
    assert "| 2-fwd | 0, 1 | 2 |" in table and f"**seed {kept}: " in table  # the kept candidate in bold
    assert [r["es_iterations"] for r in rows] == [2, 2]  # the ES budget the runs were made with (meta.json)
    # the single runs inside: here the kept candidates (the others stopped at the screen)
    from eval.sweep import SINGLES, collect

    singles = collect(tmp_path / "runs", None, SINGLES)
    assert sorted(r["seed"] for r in singles) == sorted(meta_seed(r) for r in rows)
    assert all(" --candidates 1 " in r["command"] for r in singles)
    seeds_text = ", ".join(str(s) for s in sorted(r["seed"] for r in singles))
    assert "### Single candidates over seeds" in table and f"| 2-fwd | {seeds_text} |" in table
    # a larger ES budget (as a changed default would give): the finished runs go on to it and their rows,
    # robustness set included, are measured on the driver they keep then
    larger = sweep(tmp_path, train_args=TINY.replace("--es-iterations 2", "--es-iterations 4"))
    assert larger.returncode == 0, larger.stderr[-3000:]
    table = json.loads((tmp_path / "results" / "seeds.json").read_text())
    larger_rows = [r for r in table if r["es_iterations"] == 4]
    assert [r["seed"] for r in larger_rows] == [0, 1]
    # the rows of the smaller budget stay, stored (another command: its runs were taken on)
    assert json.dumps([r for r in table if r["es_iterations"] == 2]) == json.dumps(rows)
    for r in larger_rows:
        state = json.loads((Path(r["run"]) / "pipeline.json").read_text())
        assert state["driver"]["stages"]["es"]["iterations"] == 4 and r["es_iterations"] == 4
        cache = json.loads((kept_folder(Path(r["run"]), state) / "robustness.json").read_text())
        assert cache["weights"] == weights_digest(Path(r["run"]) / "driver")


def meta_seed(row):
    """The kept candidate's seed of a sweep row."""
    return next(c["seed"] for c in row["candidates"] if c["kept"])


def test_seed_parsing():
    assert parse_seeds("0,1,2") == [0, 1, 2] and parse_seeds("3-5,0") == [0, 3, 4, 5]
    with pytest.raises(ValueError, match="bad --seeds item"):
        parse_seeds("a")
    with pytest.raises(ValueError, match="bad --seeds item"):
        parse_seeds("5-2")
    assert shlex.split(TINY)[0] == "--timesteps"


def test_bootstrap_and_iqm_against_closed_forms():
    to_markdown = partial(to_table, today_s=lambda row: True)  # the statistics of one recipe's rows
    assert bootstrap_ci([2.0, 2.0, 2.0]) == (2.0, 2.0)  # no spread, no interval
    lo, hi = bootstrap_ci([1.0, 2.0, 3.0, 4.0, 5.0])
    assert 1.0 <= lo <= 3.0 <= hi <= 5.0
    # IQM = mean of the middle half: of 1..8 over two cells x four seeds, the values 3, 4, 5, 6 -> 4.5
    rows = [{"tyre": 1 + k % 2, "layout": "awd", "seed": k // 2, "gap_pct": float(v), "finished": True,
             "robust_finish_rate": 1.0, "cpu_seconds": 60.0, "wall_seconds": 60.0, "run": "r"}
            for k, v in enumerate(range(1, 9))]
    point, low, high = iqm_with_ci(rows, reps=200)
    assert point == pytest.approx(4.5) and low <= point <= high
    # the interval is reproducible (the same rows give the same table) and the caller's global generator untouched
    np.random.seed(5)
    expected = np.random.random()
    np.random.seed(5)
    assert iqm_with_ci(rows, reps=200) == (point, low, high)
    assert np.random.random() == expected
    dnf = [{**rows[0], "gap_pct": math.nan, "finished": False}]  # a cell whose only run did not finish
    assert "| 1-awd | 0 | - | DNF |" in to_markdown(dnf)  # a row without a recorded ES budget: '-'
    # a run that did not finish is the worst run of its cell, not dropped: median of (1, 3, DNF) is 3, not 2
    cell = [{**rows[0], "seed": k, "gap_pct": v, "es_iterations": b}
            for k, (v, b) in enumerate(((1.0, 4000), (3.0, 2500), (math.nan, 4000)))]
    assert "| 1-awd | 0, 1, 2 | 2500, 4000 | +3.00 | +1.00 / DNF |" in to_markdown(cell)  # which budgets are mixed
    assert "| 1-awd | 1 | 2500 | +3.00 |" in to_markdown(cell)  # and each run's own
    # and it stays in the IQM: 1..8 with the 8 not finished has the same middle half -> 4.5 (dropping it: 3.5)
    failed = [{**r, "gap_pct": math.nan} if r["gap_pct"] == 8.0 else r for r in rows]
    assert iqm_with_ci(failed, reps=200)[0] == pytest.approx(4.5)
    # cells with unequal seed counts: across all cells the IQM uses each cell's first seed (gaps 1 and 5 -> 3.0),
    # and a second sentence gives the cells with the most seeds (1, 2, 3, 10 -> middle half 2, 3 -> 2.5)
    uneven = [{**rows[0], "seed": k, "gap_pct": v} for k, v in enumerate((1.0, 2.0, 3.0, 10.0))]
    uneven += [{**rows[1], "seed": 0, "gap_pct": 5.0}]
    text = to_markdown(uneven)
    assert "Across cells: IQM of the gap +3.00 %" in text and "2 runs in 2 cells (1 seed each: the first" in text
    assert "+3.00 % (no bootstrap CI: one run per cell" in text  # nothing to resample within a cell
    assert "Across the cells with 4 seeds: IQM of the gap +2.50 %" in text and "4 runs in 1 cells (4 seeds" in text
    assert "Across the cells with" not in to_markdown(rows)  # equal counts: one sentence


def test_run_order_started_runs_first_then_seed_by_seed(tmp_path):
    from eval.sweep import run_order

    (tmp_path / run_name(4, "awd", 0)).mkdir()
    order = run_order([(1, "awd"), (2, "fwd"), (4, "awd")], [0, 1], tmp_path)
    assert order == [(4, "awd", 0), (1, "awd", 0), (2, "fwd", 0), (1, "awd", 1), (2, "fwd", 1), (4, "awd", 1)]


def test_without_an_address_the_sweep_starts_a_ray_instance_of_its_own(monkeypatch, tmp_path):
    """No --address: a new local Ray instance ("local"), not whatever instance already runs on the machine (which
    ray.init() with no address would join, queueing the sweep behind that instance's work, on its code)."""
    import ray

    from eval.sweep import sweep

    seen = []

    class Stop(Exception):
        pass

    def fake_init(address=None, **kwargs):
        seen.append(address)
        raise Stop

    monkeypatch.setattr(ray, "init", fake_init)
    for given, expected in ((None, "local"), ("auto", "auto"), ("ray://head:10001", "ray://head:10001")):
        with pytest.raises(Stop):
            sweep([(4, "awd")], [0], tmp_path, address=given)
        assert seen[-1] == expected


def test_the_budget_column_says_where_the_adapt_stage_followed():
    from eval.sweep import _budgets

    rows = [{"es_iterations": 4000}, {"es_iterations": 3200, "adapt": True}, {"es_iterations": 4000, "adapt": False},
            {"es_iterations": None}]
    assert _budgets(rows) == "3200 + adapt, 4000, -"


def _stored_row(tyre, layout, seed, gap, **extra):
    return {"tyre": tyre, "layout": layout, "seed": seed, "gap_pct": gap, "finished": True, "robust_finish_rate": 1.0,
            "cpu_seconds": 60.0 * (40 + seed), "wall_seconds": 3000.0, "es_iterations": 4000, "adapt": False,
            "command": "python train.py", "run": f"runs/x{seed}", "candidates": [], **extra}


def test_stored_rows_are_carried_and_a_run_folder_replaces_its_cell_and_seed():
    from eval.sweep import carry

    stored = [_stored_row(4, "awd", 0, 1.0), _stored_row(4, "awd", 1, 2.0), _stored_row(3, "fwd", 0, 3.0)]
    fresh = [_stored_row(4, "awd", 1, 9.0), _stored_row(1, "rwd", 2, 4.0),
             _stored_row(4, "awd", 0, 5.0, es_iterations=3200, adapt=True)]  # another recipe's run of seed 0
    rows = carry(fresh, stored)
    assert sorted((r["tyre"], r["layout"], r["seed"], r["gap_pct"]) for r in rows) == [
        (1, "rwd", 2, 4.0), (3, "fwd", 0, 3.0), (4, "awd", 0, 1.0), (4, "awd", 0, 5.0), (4, "awd", 1, 9.0)]


def test_report_keeps_the_stored_rows_of_runs_not_here(tmp_path):
    """A fresh machine without the runs folder: --report-only rewrites the table from the stored rows, and
    --no-carry from the (empty) runs folder only."""
    pytest.importorskip("rliable")
    from eval.sweep import main

    out = tmp_path / "results"
    out.mkdir()
    rows = [_stored_row(4, "awd", s, g) for s, g in ((0, 1.5), (1, 2.5), (2, 3.5))]
    (out / "seeds.json").write_text(json.dumps(rows))
    assert main(["--report-only", "--runs", str(tmp_path / "none"), "--out", str(out)]) == 0
    assert [r["gap_pct"] for r in json.loads((out / "seeds.json").read_text())] == [1.5, 2.5, 3.5]
    assert "| 4-awd | 0, 1, 2 | 4000 | +2.50 | +1.50 / +3.50 |" in (out / "seeds.md").read_text()
    assert main(["--report-only", "--no-carry", "--runs", str(tmp_path / "none"), "--out", str(out)]) == 0
    assert json.loads((out / "seeds.json").read_text()) == []


def test_today_s_recipe_is_told_from_the_recorded_settings():
    """A shipped default's settings are today's recipe of its cell (the command it records is the cell's, no flag);
    one setting changed, or the recipe's adapt stage missing, is an earlier recipe; a row without settings is
    matched on its ES budget and adapt stage (gravel AWD's recipe: 4000 ES iterations, no adapt stage; wet RWD's:
    3200 + adapt, agents/recipes.toml)."""
    import copy

    from eval.sweep import at_todays_recipe

    models = ROOT / "agents" / "models" / "sac-es"
    for cell, tyre, layout in (("tyre4_awd", 4, "awd"), ("tyre2_rwd", 2, "rwd")):
        meta = json.loads((models / cell / "meta.json").read_text())
        assert meta["command"] == f"python train.py --tyre {tyre} --layout {layout}"
        row = _stored_row(tyre, layout, 0, 2.0, settings=meta["settings"])
        assert at_todays_recipe(row)
        changed = copy.deepcopy(row)
        changed["settings"]["es"]["sigma"] *= 2
        assert not at_todays_recipe(changed)
    no_adapt = copy.deepcopy(row)
    no_adapt["settings"]["adapt"] = None
    assert not at_todays_recipe(no_adapt)
    assert at_todays_recipe(_stored_row(4, "awd", 1, 2.0))
    assert not at_todays_recipe(_stored_row(2, "rwd", 1, 2.0))
    assert at_todays_recipe(_stored_row(2, "rwd", 1, 2.0, es_iterations=3200, adapt=True))


def test_a_folder_no_pipeline_run_wrote_is_refused_by_name(tmp_path):
    from eval.sweep import main, row_of_driver

    with pytest.raises(ValueError, match="not the driver of a from-scratch pipeline run"):
        row_of_driver(tmp_path)
    (tmp_path / "meta.json").write_text(json.dumps({"command": "python train.py", "from_scratch": False}))
    with pytest.raises(ValueError, match=str(tmp_path)):
        row_of_driver(tmp_path)
    with pytest.raises(SystemExit):
        main(["--report-only", "--drivers", str(tmp_path), "--out", str(tmp_path / "out")])
