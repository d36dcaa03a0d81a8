"""What the pipeline runs did, against CPU time: ``python -m eval.training_report [--runs runs] [--out results]``.

For every finished or running pipeline run under ``runs/`` (``pipeline.json``, :mod:`agents.pipeline`): the SAC
stage's evaluations (``sac/eval.csv``), the ES stage's (``es/es.csv``) and the adapt stage's (``adapt/
privileged.jsonl``, the estimator rounds, ``adapt/student.jsonl``) on one CPU-time axis (each stage's CPU seconds
start where the one before ends). At every evaluation the *kept* driver is what the run would ship if stopped
there: in the SAC and ES stages the best so far under the shipping rule (finish every evaluation run first, then
the nominal time; :func:`agents.training.score`); the privileged actor is told the car, so it is no driver and
keeps nothing; from the student stage on, the student stage's kept actor (:func:`agents.adaptive.kept`: every
validation case finished, then the nominal time), which is what the pipeline ships.

Writes ``<out>/training.md``: per run the CPU minutes of each stage, the kept gap after the SAC stage and at 10, 20,
30, 45 and 60 CPU-minutes, the final gap and its evaluation finish rate; and ``<out>/training_curves.png`` (kept
gap against CPU-minutes, one line per run).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path
from typing import Any

from agents.pipeline import ADAPT, STATE, es_budget, kept_folder
from eval.envelope_draw import weights_digest
from uturn_env.files import write_atomic

MARKS = (10, 20, 30, 45, 60)  # [CPU-min]
STAGES_HEADING = "## Where the CPU time goes"  # shipped.md's per-stage table
ADAPT_PARTS = ("privileged", "estimator", "student")  # the adapt stage's parts in a driver's meta.json


def _float(text: str | None) -> float:
    try:
        return float(text) if text not in (None, "") else math.nan
    except ValueError:
        return math.nan


def curve(run: Path) -> list[dict[str, float]]:
    """(cpu_min, stage, gap, finish_rate, kept_gap, kept_finish) per evaluation of a run, in order. A run of several
    candidates shows its kept candidate's evaluations after the others' CPU time up to the screen (as if they had
    run first; no driver is kept before the screen)."""
    state = json.loads((run / STATE).read_text()) if (run / STATE).exists() else {}
    offset = float(((state.get("stages") or {}).get("screen") or {}).get("cpu_seconds") or 0.0)
    run = kept_folder(run, state)
    points: list[dict[str, Any]] = []
    sac_cpu = offset
    sac_file = run / "sac" / "eval.csv"
    if sac_file.exists():
        for r in csv.DictReader(sac_file.open()):
            sac_cpu = offset + _float(r.get("cpu_s"))
            points.append({"cpu": sac_cpu, "stage": "sac", "time": _float(r["time"]),
                           "gap": _float(r["gap_percent"]), "finish": _float(r["finish_rate"])})
    es_cpu = _es_points(run / "es" / "es.csv", sac_cpu, points)
    points += _adapt_points(run / ADAPT, es_cpu)
    return _with_kept(points)


def driver_curve(folder: Path) -> list[dict[str, Any]]:
    """:func:`curve` of the run that wrote the driver folder ``folder`` (``<run>/driver``, or its shipped copy
    ``agents/models/sac-es/<cell>``), from what the folder holds: the SAC stage as its kept actor alone (``meta.json``
    ``sac_result``, after the screen's and the SAC stage's CPU time; its evaluations are not in the folder), then
    ``es.csv``, ``privileged.jsonl`` and ``student.jsonl`` (after the estimator's CPU time, ``meta.json``)."""
    meta = json.loads((Path(folder) / "meta.json").read_text())
    stages = meta.get("stages") or {}
    sac_cpu = sum(float((stages.get(k) or {}).get("cpu_seconds") or 0.0) for k in ("screen", "sac"))
    sac = meta.get("sac_result") or {}
    points: list[dict[str, Any]] = []
    if sac:
        points.append({"cpu": sac_cpu, "stage": "sac", "time": _float(sac.get("time")),
                       "gap": _float(sac.get("gap_percent")), "finish": _float(sac.get("finish_rate"))})
    es_cpu = _es_points(Path(folder) / "es.csv", sac_cpu, points)
    estimator = (((stages.get("adapt") or {}).get("parts") or {}).get("estimator") or {}).get("cpu_seconds")
    points += _adapt_points(Path(folder), es_cpu, float(estimator or 0.0))
    return _with_kept(points)


def _with_kept(points: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``points`` with the kept driver at each (module docstring) and the CPU minutes."""
    best, kept = -math.inf, (math.nan, math.nan)
    for p in points:
        if p["stage"] == "student":
            if p["kept"]:  # the student stage's own rule; its first evaluation replaces the ES stage's kept actor
                kept = (p["gap"], 1.0 if p["validated"] else 0.0)
        elif p["stage"] != "privileged":
            value = (p["finish"] if math.isfinite(p["finish"]) else 0.0) * 100.0 - (
                p["time"] if math.isfinite(p["time"]) else 100.0)
            if value > best:
                best, kept = value, (p["gap"], p["finish"])
        p["kept_gap"], p["kept_finish"] = kept
        p["cpu_min"] = p["cpu"] / 60.0
    return points


def _es_points(es_file: Path, start_cpu: float, points: list[dict[str, Any]]) -> float:
    """Appends the ES stage's evaluations (``es.csv``, where it exists) to ``points``, their CPU time counted from
    ``start_cpu``; returns the CPU time at the stage's end."""
    es_cpu = start_cpu
    if es_file.exists():
        for r in csv.DictReader(es_file.open()):
            cpu = _float(r.get("cpu_s"))
            es_cpu = start_cpu + (0.0 if math.isnan(cpu) else cpu)
            points.append({"cpu": es_cpu, "stage": "es", "time": _float(r["time"]), "gap": _float(r["gap_percent"]),
                           "finish": _float(r["finish_rate"])})
    return es_cpu


def _adapt_points(folder: Path, start_cpu: float, estimator_cpu: float | None = None) -> list[dict[str, Any]]:
    """The adapt stage's evaluations (privileged, then student after the estimator rounds' CPU time: ``estimator_cpu``
    where given, else the rounds' own records, ``estimator<r>.npz``)."""
    import numpy as np

    points: list[dict[str, Any]] = []
    cpu = start_cpu
    for stage in ("privileged", "student"):
        path = folder / f"{stage}.jsonl"
        if not path.exists():
            break
        begin = cpu
        for line in path.read_text().splitlines():
            r = json.loads(line)
            cpu = begin + float(r.get("cpu_s") or 0.0)
            finished, cases = r.get("validation_finished"), r["validation_cases"]
            points.append({"cpu": cpu, "stage": stage, "time": _float(r["time"]), "gap": _float(r["gap_percent"]),
                           "finish": math.nan if finished is None else finished / cases, "kept": bool(r["kept"]),
                           "validated": finished == cases})
        if stage == "privileged" and estimator_cpu is not None:
            cpu += estimator_cpu
        elif stage == "privileged":
            for round_file in sorted(folder.glob("estimator*.npz")):
                with np.load(round_file) as data:
                    cpu += float(data["cpu"])
    return points


def kept_at(points: list[dict[str, Any]], minutes: float) -> dict[str, Any] | None:
    before = [p for p in points if p["cpu_min"] <= minutes]
    return before[-1] if before and points[-1]["cpu_min"] >= minutes else None


def _gap_text(point: dict[str, Any] | None) -> str:
    if point is None:
        return "-"
    if not math.isfinite(point["kept_gap"]):
        return "DNF"
    rate = "" if point["kept_finish"] == 1.0 else f" ({100 * point['kept_finish']:.0f} %)"
    return f"{point['kept_gap']:+.1f}{rate}"


def _minutes(stage: dict[str, Any] | None) -> str:
    seconds = (stage or {}).get("cpu_seconds")
    return "-" if seconds is None else f"{seconds / 60.0:.1f}"


def _scaled_gap(run: dict[str, Any] | None) -> str:
    if not run:
        return "-"
    return f"{run['gap_pct']:+.2f}" if run["termination"] == "finished" else f"DNF ({run['termination']})"


def shipped(out: Path, results: Path | None = None) -> str:
    """``<out>/shipped.md``: the default driver of every cell -- who made it (the one command, or the earlier
    hand-made chain), its nominal gap and CPU time from its ``meta.json``, its finish rates from the leaderboard
    (``<results>/leaderboard.json``) and the price of not knowing the grip (``<results>/grip.json``, the optimum
    with D x 0.95), and its runs finished on the envelope draw (``<results>/envelope_draw.json``): the trade-off
    between the nominal gap and robustness, per cell."""
    import agents
    from uturn_env.paper import CELLS

    results = out if results is None else results

    def load(name: str) -> Any:
        path = results / name
        return json.loads(path.read_text()) if path.exists() else None

    board = load("leaderboard.json") or {"rows": []}
    rows = {(r["tyre"], r["layout"]): r for r in board["rows"] if r["driver"] == agents.DEFAULT_VARIANT}
    grip = {(g["tyre"], g["layout"]): g for g in load("grip.json") or []}
    draw = {(d["tyre"], d["layout"]): d for d in load("envelope_draw.json") or []
            if d["driver"] == agents.DEFAULT_VARIANT}
    lines = ["# The shipped default drivers", "",
             "Generated by `python -m eval.training_report` from each default driver's `meta.json` "
             "(`agents/models/sac-es/`: who made it, CPU time), `results/leaderboard.json` "
             "(`python -m eval.leaderboard`: nominal gap, finish rates) and "
             "`results/grip.json` (`python -m eval.grip`). Gap: nominal start, against the cell's optimum. Grip "
             "price: the optimum with the tyre friction D x 0.95 against the cell's, what a robust driver that does "
             "not adapt to the grip would give up on the nominal model. Gap on D x 0.95 / 1.05: the same driver from "
             "the nominal start on the cars with 5 % less / more grip, against that car's own optimum (a driver "
             "that follows the grip keeps about its nominal gap there). Envelope draw: runs finished of a fresh "
             "draw from the whole robustness envelope, none of them in the robustness set or the training "
             "(`results/envelope_draw.json`, `python -m eval.envelope_draw`). ES iterations: the run's ES budget "
             "(today's: the cell's recipe, `agents/recipes.toml`, by default `agents.finetune.ESConfig.iterations`), "
             "+ adapt where the adapt stage followed (`agents.adaptive`: the driver is an adaptive one).", "",
             "| cell | made by | ES iterations | nominal gap [%] | CPU-min | random starts | robustness set | "
             "envelope draw | grip price [%] | gap on D x 0.95 / 1.05 [%] |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    metas = {cell: json.loads((agents.model_folder(*cell) / "meta.json").read_text()) for cell in CELLS}
    for tyre, layout in CELLS:
        meta = metas[(tyre, layout)]
        made = (f"`{meta['command']}`" + ("" if "selection" in meta else " (one candidate, before the screen)")
                if meta.get("from_scratch") else "hand-made chain (legacy)")
        cpu = f"{meta['cpu_seconds'] / 60:.1f}" if meta.get("from_scratch") else "-"
        iterations = f"{es_budget(meta) or '-'}" + (" + adapt" if "adapt" in meta.get("stages", {}) else "")
        row = rows.get((tyre, layout))
        gap = row["gap_ocp_pct"] if row and row["termination"] == "finished" else None
        random = f"{round(20 * row['random_finish_rate'])}/20" if row else "-"
        robust = f"{round(50 * row['robust_finish_rate'])}/50" if row else "-"
        fresh = draw.get((tyre, layout))
        drawn = "-" if not fresh else (f"{fresh['finished']}/{fresh['cases']}"
                                       if fresh.get("weights") == weights_digest(agents.model_folder(tyre, layout))
                                       else "stale (other weights)")
        price = grip.get((tyre, layout), {}).get("scaled", {}).get("0.95", {}).get("gap_pct")
        runs = (grip.get((tyre, layout), {}).get("driver") or {}).get("runs", {})
        scaled = " / ".join(_scaled_gap(runs.get(k)) for k in ("0.95", "1.05")) if runs else "-"
        lines.append(f"| {tyre}-{layout} | {made} | {iterations} | {'-' if gap is None else f'{gap:+.2f}'} | {cpu} | "
                     f"{random} | {robust} | {drawn} | {'-' if price is None else f'{price:+.2f}'} | {scaled} |")
    lines += ["", STAGES_HEADING, "",
              "From each default driver's `meta.json` (`stages`, `cpu_seconds`): CPU minutes per stage of the run "
              "that made it, one thread. Screen: the other candidates up to the screen (`agents.pipeline.Selection`); "
              "SAC, ES and adapt: the kept candidate's stages; adapt split into its privileged ES, estimator and "
              "student parts (`agents.adaptive`). Episodes: all stages, the screen included (the env steps are not "
              "given: the ES stages of runs made before they were counted per step record fewer).", "",
              "| cell | screen | SAC | ES | adapt (privileged / estimator / student) | total CPU-min | wall-min | "
              "episodes [k] |",
              "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for (tyre, layout), meta in metas.items():
        if not meta.get("from_scratch"):
            continue
        stages = meta.get("stages", {})
        adapt = stages.get("adapt")
        parts = (adapt or {}).get("parts", {})
        split = "-" if not adapt else (f"{_minutes(adapt)} ({' / '.join(_minutes(parts.get(k)) for k in ADAPT_PARTS)})")
        episodes = sum(int(v.get("episodes") or 0) for v in stages.values())
        lines.append(f"| {tyre}-{layout} | {_minutes(stages.get('screen'))} | {_minutes(stages.get('sac'))} | "
                     f"{_minutes(stages.get('es'))} | {split} | {meta['cpu_seconds'] / 60:.1f} | "
                     f"{meta['wall_seconds'] / 60:.1f} | {episodes / 1e3:.0f} |")
    text = "\n".join(lines) + "\n"
    write_atomic(out / "shipped.md", text)
    return text


def report(runs_dir: Path, out: Path, drivers: list[Path] | None = None) -> str:
    """``<out>/training.md``: a table of the runs (the run folders under ``runs_dir``, then the runs that wrote the
    driver folders ``drivers``, :func:`driver_curve`), then one of the candidates inside runs of several
    (:class:`agents.pipeline.Selection`, ``<run>/seed<k>/``), each on its own; the figure draws the runs."""
    runs = sorted(p.parent for p in Path(runs_dir).glob(f"*/{STATE}"))
    candidates = sorted(p.parent for p in Path(runs_dir).glob(f"*/seed*/{STATE}"))
    head = ["| run | command | screen [CPU-min] | SAC [CPU-min] | ES [CPU-min] | adapt [CPU-min] | after SAC | "
            + " | ".join(f"{m} min" for m in MARKS) + " | final | final finish |",
            "|---|---|---:|---:|---:|---:|---:|" + "---:|" * len(MARKS) + "---:|---:|"]
    curves: dict[str, list[dict[str, Any]]] = {}
    lines = ["# Training runs against CPU time", "",
             "Generated by `python -m eval.training_report` from each pipeline run's `sac/eval.csv`, `es/es.csv` and "
             "`adapt/*.jsonl`. Gap of the kept driver (what the run would ship if stopped there: best so far, every "
             "evaluation run finished first, then the nominal time; in the adapt stage the student's kept actor, "
             "the privileged actor is told the car and keeps nothing) to the cell's optimum, in %; in brackets the "
             "finish rate of its evaluation runs where below 100 %. "
             "CPU minutes of the run's own process (one thread) and its compiler calls. Screen: the CPU minutes of "
             "a run's other candidates up to the screen (`agents.pipeline.Selection`); its SAC and ES columns are "
             "the kept candidate's, whose curve starts after them."
             + (" A driver folder's row (its path in the run column) is the run that wrote it, from the folder: its "
                "SAC stage by its kept actor alone (`meta.json`), then `es.csv` and the adapt stage's records; the "
                "screen's and the estimator's CPU time from `meta.json`." if drivers else ""), "", *head,
             *_rows(runs, Path(runs_dir), curves), *_driver_rows(drivers or [], curves)]
    if candidates:
        lines += ["", "## The candidates, each on its own", "",
                  "The candidate runs inside the runs above (`<run>/seed<k>/`): the kept one ran to the end, the "
                  "others stopped at the screen (those that ran to the end had been run on their own before).", "",
                  *head, *_rows(candidates, Path(runs_dir), None)]
    text = "\n".join(lines) + "\n"
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "training.md", text)
    if curves:
        _plot(curves, out / "training_curves.png")
    return text


def _rows(runs: list[Path], runs_dir: Path, curves: dict[str, list[dict[str, Any]]] | None) -> list[str]:
    lines = []
    for run in runs:
        state = json.loads((run / STATE).read_text())
        points = curve(run)
        if not points:
            continue
        name = str(run.relative_to(runs_dir))
        if curves is not None:
            curves[name] = points
        command = state.get("command") or "stages " + ",".join(state.get("stages_requested", []))
        lines.append(_row_line(name, command, state.get("stages", {}), points, "driver" in state))
    return lines


def _driver_rows(folders: list[Path], curves: dict[str, list[dict[str, Any]]]) -> list[str]:
    lines = []
    for folder in folders:
        meta = json.loads((Path(folder) / "meta.json").read_text())
        points = driver_curve(Path(folder))
        if not points:
            continue
        curves[Path(folder).name] = points
        lines.append(_row_line(str(folder), str(meta.get("command")), meta.get("stages", {}), points, True))
    return lines


def _row_line(name: str, command: str, stages: dict[str, Any], points: list[dict[str, Any]], done: bool) -> str:
    """One run's row of training.md: its stages' CPU minutes, the kept gap after SAC, at the marks and at the end."""
    after_sac = [p for p in points if p["stage"] == "sac"]
    marks = [_gap_text(kept_at(points, m)) for m in MARKS]
    last = points[-1]
    return (f"| {name} | {command} | {_minutes(stages.get('screen'))} | {_minutes(stages.get('sac'))} | "
            f"{_minutes(stages.get('es'))} | {_minutes(stages.get('adapt'))}{'' if done else ' (unfinished)'} | "
            f"{_gap_text(after_sac[-1] if after_sac else None)} | " + " | ".join(marks)
            + f" | {_gap_text(last)} | {100 * last['kept_finish']:.0f} % |")


def _plot(curves: dict[str, list[dict[str, Any]]], path: Path) -> None:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for name, points in curves.items():
        xs = [p["cpu_min"] for p in points if math.isfinite(p["kept_gap"])]
        ys = [p["kept_gap"] for p in points if math.isfinite(p["kept_gap"])]
        ax.plot(xs, ys, label=name, lw=1.2)
    ax.axhline(2.0, color="k", ls=":", lw=0.8)
    ax.axvline(60.0, color="k", ls=":", lw=0.8)
    ax.set_yscale("log")
    ax.set_xlabel("CPU minutes (SAC, ES, adapt)")
    ax.set_ylabel("kept driver's gap to the optimum [%]")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    write_atomic(path, buffer.getvalue())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m eval.training_report", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=Path, default=Path("runs"), help="folder of the run folders (default runs/)")
    parser.add_argument("--out", type=Path, default=Path("results"), help="output folder (default results/)")
    parser.add_argument("--shipped-only", action="store_true",
                        help="only <out>/shipped.md (from the shipped drivers' meta.json and the results files), "
                             "leaving training.md as it is: for a checkout without the runs")
    parser.add_argument("--drivers", nargs="+", type=Path, default=[], metavar="FOLDER",
                        help="driver folders of pipeline runs (e.g. agents/models/sac-es/*): their runs' rows, from "
                             "what the folders hold, for a checkout without the run folders")
    args = parser.parse_args(argv)
    if not args.shipped_only:
        print(report(args.runs, args.out, args.drivers))
    print(shipped(args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
