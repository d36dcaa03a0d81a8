"""eval.training_report: the shipped-drivers table takes each number from its source file."""

import json

import agents
from eval.envelope_draw import weights_digest
from eval.training_report import shipped


def test_shipped_table_reads_the_leaderboard_the_grip_and_the_meta(tmp_path):
    row = {"tyre": 3, "layout": "fwd", "driver": agents.DEFAULT_VARIANT, "termination": "finished",
           "gap_ocp_pct": 1.234, "random_finish_rate": 0.95, "robust_finish_rate": 0.9}
    other = {**row, "driver": "sac", "gap_ocp_pct": 9.0}  # another driver's row must not be used
    (tmp_path / "leaderboard.json").write_text(json.dumps({"rows": [row, other]}))
    (tmp_path / "grip.json").write_text(json.dumps([{"tyre": 3, "layout": "fwd", "time": 7.0,
                                                     "scaled": {"0.95": {"time": 7.1, "gap_pct": 1.43}},
                                                     "driver": {"runs": {
                                                         "0.95": {"termination": "finished", "gap_pct": 2.5},
                                                         "1.05": {"termination": "off_road", "gap_pct": None}}}}]))
    (tmp_path / "envelope_draw.json").write_text(json.dumps([
        {"tyre": 3, "layout": "fwd", "driver": agents.DEFAULT_VARIANT, "cases": 200, "finished": 197,
         "weights": weights_digest(agents.model_folder(3, "fwd"))},
        {"tyre": 3, "layout": "fwd", "driver": "sac", "cases": 200, "finished": 12,
         "weights": weights_digest(agents.model_folder(3, "fwd", "sac"))},  # not the default's
        {"tyre": 1, "layout": "awd", "driver": agents.DEFAULT_VARIANT, "cases": 200, "finished": 200,
         "weights": weights_digest(agents.model_folder(1, "fwd"))}]))  # measured on other weights
    text = shipped(tmp_path, tmp_path)
    line = next(x for x in text.splitlines() if x.startswith("| 3-fwd |"))
    meta = json.loads((agents.model_folder(3, "fwd") / "meta.json").read_text())
    made = f"`{meta['command']}`" if meta.get("from_scratch") else "hand-made chain (legacy)"
    if "selection" not in meta:  # made by the one command before it screened candidates: said so
        made += " (one candidate, before the screen)"
    assert line.startswith(f"| 3-fwd | {made} | {meta['stages']['es']['iterations']} | +1.23 |"), line
    assert line.endswith("| 19/20 | 45/50 | 197/200 | +1.43 | +2.50 / DNF (off_road) |"), line
    assert "| 1-awd |" in text and (tmp_path / "shipped.md").read_text() == text
    # a cell without leaderboard or grip results says so instead of inventing a number, and a draw measured on
    # other weights than the shipped ones is not shown as theirs
    assert next(x for x in text.splitlines() if x.startswith("| 1-awd |")).endswith(
        "| - | - | stale (other weights) | - | - |")


def test_a_run_of_candidates_is_drawn_from_its_kept_one_after_the_others_screen(tmp_path):
    from eval.training_report import curve

    run = tmp_path / "tyre2_fwd"
    (run / "seed1" / "sac").mkdir(parents=True)
    (run / "seed1" / "es").mkdir()
    (run / "pipeline.json").write_text(json.dumps({"kept": "seed1", "stages": {"screen": {"cpu_seconds": 600.0}}}))
    (run / "seed1" / "sac" / "eval.csv").write_text("time,gap_percent,finish_rate,cpu_s\n8.0,5.0,1.0,300\n")
    (run / "seed1" / "es" / "es.csv").write_text("time,gap_percent,finish_rate,cpu_s\n7.8,3.0,1.0,120\n")
    points = curve(run)
    # 10 min of the other candidate first, then the kept one's SAC (5 min) and ES (2 min more)
    assert [p["cpu_min"] for p in points] == [15.0, 17.0] and [p["kept_gap"] for p in points] == [5.0, 3.0]


def test_the_adapt_stage_continues_the_curve_and_its_student_is_what_is_kept(tmp_path):
    import numpy as np

    from eval.training_report import curve

    run = tmp_path / "tyre4_awd"
    for folder in ("sac", "es", "adapt"):
        (run / folder).mkdir(parents=True)
    (run / "pipeline.json").write_text(json.dumps({"stages": {}}))
    (run / "sac" / "eval.csv").write_text("time,gap_percent,finish_rate,cpu_s\n9.0,15.0,1.0,300\n")
    (run / "es" / "es.csv").write_text("time,gap_percent,finish_rate,cpu_s\n8.2,4.0,1.0,60\n8.0,3.0,1.0,120\n")
    line = '{{"time": {}, "gap_percent": {}, "validation_finished": {}, "validation_cases": 68, "kept": {}{}}}'
    (run / "adapt" / "privileged.jsonl").write_text("\n".join([
        line.format(8.0, 3.0, 60, "false", ""), line.format(7.9, 1.0, 68, "true", ', "cpu_s": 60')]) + "\n")
    np.savez(run / "adapt" / "estimator0.npz", cpu=120.0)
    (run / "adapt" / "student.jsonl").write_text("\n".join([
        line.format(7.95, 2.5, 67, "true", ""), line.format(7.9, 2.2, "null", "false", ', "cpu_s": 30'),
        line.format(7.92, 1.8, 68, "true", ', "cpu_s": 60')]) + "\n")
    points = curve(run)
    # SAC 5 min, ES 2 min more, privileged 1 more, the estimator's 2 min, then the student's own CPU seconds
    assert [p["cpu_min"] for p in points] == [5.0, 6.0, 7.0, 7.0, 8.0, 10.0, 10.5, 11.0]
    assert [p["stage"] for p in points] == ["sac", "es", "es", "privileged", "privileged", "student", "student",
                                            "student"]
    # the privileged actor is told the car: no driver, it keeps nothing; the student's start replaces the ES actor
    # (here one validation case short), then its next kept evaluation
    assert [p["kept_gap"] for p in points] == [15.0, 4.0, 3.0, 3.0, 3.0, 2.5, 2.5, 1.8]
    assert [p["kept_finish"] for p in points][-3:] == [0.0, 0.0, 1.0]


def test_the_stage_table_gives_each_shipped_run_s_cpu_minutes_per_stage(tmp_path):
    """Each stage's CPU minutes as the driver's meta.json records them, the adapt stage's parts beside it, and '-'
    for a stage the run did not have (the ES-only recipes have no adapt stage)."""
    from uturn_env.paper import CELLS

    text = shipped(tmp_path, tmp_path).split("## Where the CPU time goes")[1]
    adaptive = 0
    for tyre, layout in CELLS:
        meta = json.loads((agents.model_folder(tyre, layout) / "meta.json").read_text())
        line = next(x for x in text.splitlines() if x.startswith(f"| {tyre}-{layout} |"))
        cells = [c.strip() for c in line.strip("|").split("|")]
        stages = meta["stages"]
        assert [float(c) for c in cells[1:4]] == [round(stages[k]["cpu_seconds"] / 60, 1)
                                                  for k in ("screen", "sac", "es")], line
        assert float(cells[5]) == round(meta["cpu_seconds"] / 60, 1), line
        if "adapt" in stages:
            adaptive += 1
            parts = stages["adapt"]["parts"]
            expected = [round(parts[k]["cpu_seconds"] / 60, 1) for k in ("privileged", "estimator", "student")]
            assert cells[4] == (f"{stages['adapt']['cpu_seconds'] / 60:.1f} ("
                                + " / ".join(f"{x:.1f}" for x in expected) + ")"), line
        else:
            assert cells[4] == "-", line
    assert adaptive >= 1  # the shipped defaults hold adaptive drivers (agents/recipes.toml)


def test_a_driver_folder_gives_its_run_s_curve_from_what_it_holds(tmp_path):
    """The same run as in the adapt-stage test above, seen through its driver folder only (the SAC stage by its
    kept actor, meta.json's CPU times): the same points from the ES stage on, the same kept driver."""
    import numpy as np

    from eval.training_report import curve, driver_curve

    run = tmp_path / "run"
    for folder in ("sac", "es", "adapt"):
        (run / folder).mkdir(parents=True)
    (run / "pipeline.json").write_text(json.dumps({"stages": {"screen": {"cpu_seconds": 60.0}}}))
    (run / "sac" / "eval.csv").write_text("time,gap_percent,finish_rate,cpu_s\n9.5,20.0,1.0,200\n"
                                          "9.0,15.0,1.0,300\n")
    es = "time,gap_percent,finish_rate,cpu_s\n8.2,4.0,1.0,60\n8.0,3.0,1.0,120\n"
    (run / "es" / "es.csv").write_text(es)
    line = '{{"time": {}, "gap_percent": {}, "validation_finished": {}, "validation_cases": 68, "kept": {}{}}}'
    privileged = "\n".join([line.format(8.0, 3.0, 60, "false", ""), line.format(7.9, 1.0, 68, "true", ', "cpu_s": 60')])
    student = "\n".join([line.format(7.95, 2.5, 67, "true", ""), line.format(7.92, 1.8, 68, "true", ', "cpu_s": 60')])
    (run / "adapt" / "privileged.jsonl").write_text(privileged + "\n")
    (run / "adapt" / "student.jsonl").write_text(student + "\n")
    np.savez(run / "adapt" / "estimator0.npz", cpu=120.0)
    driver = tmp_path / "driver"
    driver.mkdir()
    (driver / "es.csv").write_text(es)
    (driver / "privileged.jsonl").write_text(privileged + "\n")
    (driver / "student.jsonl").write_text(student + "\n")
    (driver / "meta.json").write_text(json.dumps({
        "command": "python train.py --tyre 4 --layout awd", "sac_result": {"time": 9.0, "gap_percent": 15.0,
                                                                           "finish_rate": 1.0},
        "stages": {"screen": {"cpu_seconds": 60.0}, "sac": {"cpu_seconds": 300.0}, "es": {"cpu_seconds": 120.0},
                   "adapt": {"cpu_seconds": 240.0, "parts": {"estimator": {"cpu_seconds": 120.0}}}}}))
    from_run, from_driver = curve(run), driver_curve(driver)
    assert [p["cpu_min"] for p in from_run] == [13 / 3, 6.0, 7.0, 8.0, 8.0, 9.0, 11.0, 12.0]
    keys = ("cpu_min", "stage", "gap", "kept_gap", "kept_finish")
    assert [[p[k] for k in keys] for p in from_driver] == [[p[k] for k in keys] for p in from_run[1:]]


def test_the_report_of_a_runs_folder_has_a_row_per_run_and_one_per_candidate(tmp_path):
    """report() on run folders: a finished run of two candidates (the kept one's curve after the screen), an
    unfinished single run (flagged), each candidate again on its own; the kept gap at each CPU mark and at the end
    from the runs' own records."""
    from eval.training_report import report

    runs = tmp_path / "runs"
    done = runs / "tyre3_fwd"
    for cand in ("seed0", "seed1"):
        (done / cand / "sac").mkdir(parents=True)
        (done / cand / "es").mkdir()
        (done / cand / "pipeline.json").write_text(json.dumps({"stages": {}, "stages_requested": ["sac", "es"]}))
    (done / "pipeline.json").write_text(json.dumps({
        "kept": "seed1", "driver": "driver", "command": "python train.py --tyre 3 --layout fwd",
        "stages": {"screen": {"cpu_seconds": 300.0}, "sac": {"cpu_seconds": 600.0}, "es": {"cpu_seconds": 1800.0}}}))
    header = "time,gap_percent,finish_rate,cpu_s\n"
    (done / "seed0" / "sac" / "eval.csv").write_text(header + "9.0,20.0,1.0,600\n")
    (done / "seed0" / "es" / "es.csv").write_text(header + "8.5,9.0,1.0,300\n")
    (done / "seed1" / "sac" / "eval.csv").write_text(header + "9.9,30.0,0.5,300\n9.5,25.0,1.0,600\n")
    # SAC from 5 min (the screen): +30 (half finished) at 10 min; ES from 15 min: kept +6 at 20 min (the 21-min row
    # is slower: not kept), +2.5 at its end at 45 min; no 60-min mark (the run ended before it)
    (done / "seed1" / "es" / "es.csv").write_text(header + "8.4,6.0,1.0,300\n8.6,8.0,1.0,360\n8.2,2.5,1.0,1800\n")
    open_run = runs / "tyre1_awd"
    (open_run / "sac").mkdir(parents=True)
    (open_run / "pipeline.json").write_text(json.dumps({"stages": {}, "stages_requested": ["sac", "es"]}))
    (open_run / "sac" / "eval.csv").write_text(header + "7.5,24.0,0.75,540\n")
    text = report(runs, tmp_path / "out")
    lines = text.splitlines()
    finished = next(x for x in lines if x.startswith("| tyre3_fwd |"))
    assert finished == ("| tyre3_fwd | python train.py --tyre 3 --layout fwd | 5.0 | 10.0 | 30.0 | - | +25.0 "
                        "| +30.0 (50 %) | +6.0 | +6.0 | +2.5 | - | +2.5 | 100 % |"), finished
    unfinished = next(x for x in lines if x.startswith("| tyre1_awd |"))
    assert unfinished.startswith(
        "| tyre1_awd | stages sac,es | - | - | - | - (unfinished) | +24.0 (75 %) |"), unfinished
    candidates = text.split("## The candidates, each on its own")[1].splitlines()
    assert [x.split(" | ")[0] for x in candidates if x.startswith("| tyre")] == ["| tyre3_fwd/seed0",
                                                                                "| tyre3_fwd/seed1"]
    assert (tmp_path / "out" / "training.md").read_text() == text
    assert (tmp_path / "out" / "training_curves.png").exists()
