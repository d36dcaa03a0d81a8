"""eval.reproduce: a run's driver against the shipped one and the seed spread of its cell."""

import json
import shutil

import pytest

import agents
from eval import reproduce


def _rows(*gaps, tyre=4, layout="awd", budget=4000):
    return [{"tyre": tyre, "layout": layout, "seed": i, "gap_pct": g, "finished": True, "es_iterations": budget}
            for i, g in enumerate(gaps)]


@pytest.fixture
def run(tmp_path):
    """A run folder whose driver is a copy of the shipped gravel-AWD driver."""
    folder = tmp_path / "tyre4_awd"
    shutil.copytree(agents.model_folder(4, "awd"), folder / "driver")
    return folder


def _set_gap(run, gap, termination="finished"):
    path = run / "driver" / "meta.json"
    meta = json.loads(path.read_text())
    meta["result"].update(gap_percent=gap, termination=termination)
    path.write_text(json.dumps(meta))


def _other_weights(run):
    with open(run / "driver" / "policy.pt", "ab") as f:
        f.write(b"\0")


def _main(run, tmp_path, rows):
    seeds = tmp_path / "seeds.json"
    seeds.write_text(json.dumps(rows))
    return reproduce.main([str(run), "--seeds", str(seeds)])


def test_the_shipped_weights_are_identical_whatever_the_spread(run, tmp_path, capsys):
    assert _main(run, tmp_path, _rows(10.0, 11.0)) == 0
    assert "identical" in capsys.readouterr().out


def test_other_weights_are_judged_by_the_seed_spread_of_the_cell_and_budget(run, tmp_path):
    _other_weights(run)
    shipped = json.loads((agents.model_folder(4, "awd") / "meta.json").read_text())["result"]["gap_percent"]
    assert _main(run, tmp_path, _rows(shipped - 1.0, shipped + 1.0)) == 0  # inside [min, max]
    assert _main(run, tmp_path, _rows(shipped + 0.5, shipped + 1.0)) == 1  # below the spread
    assert _main(run, tmp_path, _rows(shipped - 1.0, shipped - 0.5)) == 1  # above it
    # rows of another cell or another ES budget are no spread of this run
    assert _main(run, tmp_path, _rows(0.0, 99.0, layout="fwd") + _rows(0.0, 99.0, budget=2500)) == 2
    _set_gap(run, None, termination="off_road")
    assert _main(run, tmp_path, _rows(0.0, 99.0)) == 1  # a nominal run that did not finish


def test_a_folder_that_is_not_a_finished_run_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="no driver meta.json"):
        reproduce.main([str(tmp_path)])


def test_the_table_keeps_the_latest_comparison_of_each_cell_and_command(run, tmp_path):
    rows = _rows(0.0, 99.0)
    out = tmp_path / "results"
    for _ in range(2):
        _main(run, tmp_path, rows)
        reproduce.main([str(run), "--seeds", str(tmp_path / "seeds.json"), "--out", str(out)])
    table = json.loads((out / "reproduction.json").read_text())
    assert [(r["command"], r["verdict"]) for r in table] == [("python train.py --tyre 4 --layout awd", "identical")]
    path = run / "driver" / "meta.json"
    meta = json.loads(path.read_text())
    meta["command"] += " --seed 1"
    path.write_text(json.dumps(meta))
    _other_weights(run)
    reproduce.main([str(run), "--seeds", str(tmp_path / "seeds.json"), "--out", str(out)])
    table = json.loads((out / "reproduction.json").read_text())
    assert [r["verdict"] for r in table] == ["identical", "within the seed spread"]
    markdown = (out / "reproduction.md").read_text()
    assert "| 4-awd | `python train.py --tyre 4 --layout awd --seed 1` |" in markdown and "| same |" in markdown


def test_a_driver_without_its_run_settings_is_named(run):
    path = run / "driver" / "meta.json"
    meta = json.loads(path.read_text())
    del meta["settings"]
    path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="records no run settings"):
        reproduce.main([str(run)])


def test_a_run_of_a_seed_table_command_is_set_against_that_row(run, tmp_path):
    path = run / "driver" / "meta.json"
    meta = json.loads(path.read_text())
    meta["command"] += " --seed 2"
    path.write_text(json.dumps(meta))
    _other_weights(run)
    _set_gap(run, 2.5)
    rows = _rows(1.0, 2.5, 4.0)
    for r in rows:
        r["command"] = "python train.py --tyre 4 --layout awd" + (f" --seed {r['seed']}" if r["seed"] else "")
    rows[1]["gap_pct"] = 2.25  # the seed-1 row: another command
    out = tmp_path / "results"
    seeds = tmp_path / "seeds.json"
    seeds.write_text(json.dumps(rows))
    reproduce.main([str(run), "--seeds", str(seeds), "--out", str(out)])
    (row,) = json.loads((out / "reproduction.json").read_text())
    assert row["seed_run_gap_pct"] == 4.0  # the seed-2 row, not the seed-0 or seed-1 one
    assert "| +4.00 |" in (out / "reproduction.md").read_text()
    rows[2].update(gap_pct=float("nan"), finished=False)  # that run did not finish: DNF, not "+nan"
    seeds.write_text(json.dumps(rows))
    reproduce.main([str(run), "--seeds", str(seeds), "--out", str(out)])
    (row,) = json.loads((out / "reproduction.json").read_text())
    assert row["seed_run_gap_pct"] is None and row["seed_run_recorded"]
    table = (out / "reproduction.md").read_text()
    assert "nan" not in table.lower() and "| DNF |" in table
    assert "the seed table's run of the same command: gap DNF" in reproduce.report(row)
    rows[2].update(gap_pct=4.0, finished=True, es_iterations=2500)  # the same command at another ES budget: another
    seeds.write_text(json.dumps(rows))
    reproduce.main([str(run), "--seeds", str(seeds), "--out", str(out)])
    (row,) = json.loads((out / "reproduction.json").read_text())
    assert row["seed_run_gap_pct"] is None and not row["seed_run_recorded"]
