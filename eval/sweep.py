"""Cells x seeds of the training pipeline as Ray tasks, and the seed table of the results.

    python -m eval.sweep --cells 1-awd,2-fwd,3-rwd,4-awd --seeds 0,1,2          # local Ray, every core
    python -m eval.sweep --cells all --seeds 0-9 --address ray://head:10001       # an existing Ray cluster
    python -m eval.sweep --report-only                                           # rewrite the tables from runs

Each (cell, seed) is one Ray task of one CPU running exactly ``python train.py --tyre T --layout L --seed S``
(in-process, ``agents.cli.main``) into ``<runs>/tyre<T>_<layout>[_seed<S>]`` (``--train-args`` appends options,
e.g. a smaller budget for a quick look). A finished (cell, seed) is not redone, one finished with a smaller budget
than the command's (an earlier default) goes on to it, and an interrupted one resumes from its checkpoints, so
re-running the same command completes a sweep; a row's robustness set is measured again when its driver changed.
Every node of a cluster needs the package installed (``pip install ".[train,sweep]"``) and the runs folder on a
shared path.

Per finished run: the nominal gap to the optimum, whether the nominal run finished, the finish rate on the
robustness set (:func:`uturn_env.robustness.robustness_set`), CPU and wall seconds, the run's settings. Writes
``<out>/seeds.json`` (one row per run), ``<out>/seeds_candidates.json`` (the single runs inside them) and
``<out>/seeds.md``: per cell the median, min/max and a 95 % bootstrap CI of the median gap, and across cells the
interquartile mean (IQM) of the gaps with its 95 % stratified bootstrap CI (rliable).

The two json files are the table's store: the rows already there are kept unless a finished run folder under
``--runs`` (or a driver folder given with ``--drivers``) has a row of the same cell, seed, command and budget, which
replaces it (:func:`carry`; ``--no-carry``: the runs folder only). So a run made on another machine, or one whose
folder is gone, keeps its row, and a seed table grows over sweeps on machines that do not share a runs folder. The
table's main part holds the rows at today's recipe of their cell (:func:`at_todays_recipe`: the run needs no flag
today, ``agents.pipeline.config_flags``); the others go to its "Other recipes" part, with the ES budget they were
made with.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from agents.pipeline import DRIVER, STATE, es_budget, kept_folder, nominal_gap, run_name
from eval.envelope_draw import weights_digest
from eval.leaderboard import RESULTS, parse_cells
from uturn_env.files import write_atomic

RUNS = Path("runs")
SINGLES = f"*/seed*/{STATE}"  # the candidates of the runs (agents.pipeline.Selection), each a single run
ROW_FIELDS = ("tyre", "layout", "seed", "gap_pct", "finished", "robust_finish_rate", "cpu_seconds", "wall_seconds",
              "es_iterations", "adapt", "command", "run", "candidates", "settings")
TABLES = ("seeds.json", "seeds_candidates.json")  # the runs' rows and their single candidates' rows (the store)


def parse_seeds(text: str) -> list[int]:
    """``"0,1,2"`` or ``"0-9"`` (or a mix) -> sorted distinct seeds >= 0."""
    seeds: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                if hi < lo:
                    raise ValueError
                seeds.update(range(lo, hi + 1))
            else:
                seeds.add(int(part))
        except ValueError:
            raise ValueError(f"bad --seeds item {part!r}: use integers >= 0, e.g. 0,1,2 or 0-9") from None
    if not seeds or min(seeds) < 0:
        raise ValueError(f"--seeds must name integers >= 0, got {text!r}")
    return sorted(seeds)


def run_one(tyre: int, layout: str, seed: int, runs: str, train_args: Sequence[str] = ()) -> dict[str, Any]:
    """One (cell, seed): the pipeline (resumed if a run folder exists), then its row. Runs inside a Ray worker."""
    from agents.cli import main

    run_dir = Path(runs) / run_name(tyre, layout, seed)
    # always through the pipeline: a finished run says so at once, and one finished with a smaller budget than the
    # command's today (e.g. the ES iterations of an earlier default) goes on to it (agents.pipeline)
    argv = ["--tyre", str(tyre), "--layout", layout, "--seed", str(seed), "--out", str(run_dir), "--no-progress",
            *train_args]
    if run_dir.exists() and any(run_dir.iterdir()):
        argv.append("--resume")
    code = main(argv)
    if code:
        raise RuntimeError(f"train.py {' '.join(argv)} exited with status {code}")
    return row_of(run_dir)


def row_of(run_dir: Path) -> dict[str, Any]:
    """The seed-table row of a finished run folder (robustness set evaluated once, then cached)."""
    state = json.loads((run_dir / STATE).read_text())
    # a run of candidates drives its kept candidate's weights: one cache for both rows (run and single)
    cached = kept_folder(run_dir, state) / "robustness.json"
    weights = weights_digest(run_dir / DRIVER)  # a run resumed to a larger budget can keep another actor
    robust = json.loads(cached.read_text()) if cached.exists() else {}
    if robust.get("weights") != weights:
        robust = {**_robustness(run_dir / DRIVER, int(state["tyre"]), str(state["layout"])), "weights": weights}
        write_atomic(cached, json.dumps(robust))
    return _row(state["driver"], int(state["tyre"]), str(state["layout"]), int(state["seed"]), robust, run_dir,
                candidate_rows(run_dir, state))


def row_of_driver(folder: Path) -> dict[str, Any]:
    """The seed-table row of a driver folder a pipeline run wrote (``<run>/driver``, or a shipped copy of it,
    ``agents/models/sac-es/<cell>``): its ``meta.json`` holds the run's result, settings, CPU time and candidates;
    the robustness set is driven here. ValueError for a folder no from-scratch pipeline run wrote."""
    meta_file = Path(folder) / "meta.json"
    meta = json.loads(meta_file.read_text()) if meta_file.exists() else {}
    sac = (meta.get("settings") or {}).get("sac")
    if not meta.get("from_scratch") or not meta.get("command") or not sac or "seed" not in meta:
        raise ValueError(f"{folder}: not the driver of a from-scratch pipeline run (its meta.json records no "
                         "command, run seed and settings)")
    tyre, layout = int(sac["tyre"]), str(sac["layout"])
    candidates = [{"seed": c["seed"], "screen_time": c["time"], "kept": name == meta.get("kept"),
                   "gap_pct": nominal_gap(meta) if name == meta.get("kept") else None,
                   "ran_to_end": name == meta.get("kept")} for name, c in (meta.get("candidates") or {}).items()]
    return _row(meta, tyre, layout, int(meta["seed"]), _robustness(Path(folder), tyre, layout), Path(folder),
                candidates)


def _robustness(driver_folder: Path, tyre: int, layout: str) -> dict[str, int]:
    """Runs finished of the robustness set (:func:`uturn_env.robustness.robustness_set`) by the driver of a folder."""
    from agents import load_folder
    from eval.leaderboard import robustness_runs
    from uturn_env.robustness import robustness_set

    episodes = robustness_runs(load_folder(driver_folder), tyre, layout, robustness_set())
    return {"finished": sum(e.finished for e in episodes), "runs": len(episodes)}


def _row(meta: dict[str, Any], tyre: int, layout: str, seed: int, robust: dict[str, Any], where: Path,
         candidates: list[dict[str, Any]]) -> dict[str, Any]:
    gap = nominal_gap(meta)
    finished = meta["result"].get("termination") == "finished"
    return {"tyre": tyre, "layout": layout, "seed": seed,
            "gap_pct": math.nan if gap is None else gap, "finished": finished,
            "robust_finish_rate": robust["finished"] / robust["runs"], "cpu_seconds": meta["cpu_seconds"],
            "wall_seconds": meta["wall_seconds"], "es_iterations": es_budget(meta),
            "adapt": "adapt" in meta.get("stages", {}), "command": meta["command"], "run": str(where),
            "candidates": candidates, "settings": meta.get("settings")}


def _budgets(rows: Sequence[dict[str, Any]]) -> str:
    """The distinct ES budgets of ``rows``, e.g. ``4000`` or ``2500, 4000`` (``-`` where a run records none; ``+
    adapt`` after the budget of a run whose adapt stage followed)."""
    budgets = sorted({(r.get("es_iterations"), bool(r.get("adapt"))) for r in rows},
                     key=lambda b: (b[0] is None, b[0] or 0, b[1]))
    return ", ".join(("-" if b is None else str(b)) + (" + adapt" if adapt else "") for b, adapt in budgets)


def candidate_rows(run_dir: Path, state: dict[str, Any]) -> list[dict[str, Any]]:
    """A run's candidates (``agents.pipeline.Selection``): seed, screen time (None: DNF), whether kept, and the gap
    of its own driver where it ran to the end (the kept one; others only if run to the end elsewhere first)."""
    rows = []
    for name, screened in (state.get("candidates") or {}).items():
        inner = Path(run_dir) / name / STATE
        driver = (json.loads(inner.read_text()).get("driver") or {}) if inner.exists() else {}
        rows.append({"seed": screened["seed"], "screen_time": screened["time"], "kept": name == state.get("kept"),
                     "gap_pct": nominal_gap(driver), "ran_to_end": bool(driver.get("result"))})
    return rows


def run_order(cells: Sequence[tuple[int, str]], seeds: Sequence[int], runs: Path) -> list[tuple[int, str, int]]:
    """The order the (cell, seed) tasks are submitted in: runs already started (a folder under ``runs``) first, so
    that an interrupted sweep finishes what it began; then seed by seed, every cell's first seed before any cell's
    second, so that a sweep stopped early still covers every cell."""
    tasks = [(t, lay, s) for s in seeds for t, lay in cells]
    return sorted(tasks, key=lambda task: not (Path(runs) / run_name(*task)).exists())


def sweep(cells: Sequence[tuple[int, str]], seeds: Sequence[int], runs: Path, address: str | None = None,
          train_args: Sequence[str] = (), log: Any = print) -> list[dict[str, Any]]:
    """Run every (cell, seed) as a Ray task (one CPU each); returns their rows as they are."""
    import ray

    # no address: a Ray instance of its own ("local"), not one that happens to run on this machine already
    ray.init(address=address or "local", ignore_reinit_error=True, log_to_driver=False,
             runtime_env={"env_vars": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}})
    task = ray.remote(num_cpus=1, max_retries=1)(run_one)
    order = run_order(cells, seeds, runs)
    pending = {task.remote(t, lay, s, str(runs), list(train_args)): (t, lay, s) for t, lay, s in order}
    log(f"{len(pending)} runs on Ray ({ray.cluster_resources().get('CPU', 0):g} CPUs)")
    rows = []
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        tyre, layout, seed = pending.pop(done[0])
        try:
            row = ray.get(done[0])
        except Exception as err:  # noqa: BLE001 - one failed run must not lose the others
            log(f"tyre {tyre} {layout} seed {seed}: failed: {err}")
            continue
        rows.append(row)
        log(f"tyre {tyre} {layout} seed {seed}: gap {row['gap_pct']:+.2f} %, robustness set "
            f"{100 * row['robust_finish_rate']:.0f} %, {row['cpu_seconds'] / 60:.1f} CPU-min")
    return rows


def collect(runs: Path, cells: Sequence[tuple[int, str]] | None = None,
            pattern: str = f"*/{STATE}") -> list[dict[str, Any]]:
    """The rows of every finished pipeline run under ``runs`` (optionally only some cells), sorted; with
    ``pattern=SINGLES`` those of the candidates inside them that ran to the end (single runs of one seed)."""
    rows = []
    for state_file in sorted(Path(runs).glob(pattern)):
        state = json.loads(state_file.read_text())
        if "driver" not in state or state.get("command") is None:
            continue  # unfinished, or not a from-scratch pipeline run
        if cells is not None and (int(state["tyre"]), str(state["layout"])) not in cells:
            continue
        rows.append(row_of(state_file.parent))
    return sorted(rows, key=lambda r: (r["tyre"], r["layout"], r["seed"]))


def stored(out: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The rows and the single-candidate rows that ``out`` already holds (:data:`TABLES`; none where absent)."""
    found = []
    for name in TABLES:
        path = Path(out) / name
        found.append(json.loads(path.read_text()) if path.exists() else [])
    return found[0], found[1]


def carry(rows: Sequence[dict[str, Any]], kept: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """``rows`` (from run or driver folders) and every row of ``kept`` (a stored table) that none of ``rows`` replaces,
    sorted by cell and seed: a row replaces the stored one of the same cell, seed, command and budget (ES iterations,
    adapt stage), the same run made again or measured again; a stored row of another budget stays (a run of an
    earlier recipe)."""
    def key(r: dict[str, Any]) -> tuple[Any, ...]:
        return (int(r["tyre"]), str(r["layout"]), int(r["seed"]), r.get("command"), r.get("es_iterations"),
                bool(r.get("adapt")))

    have = {key(r) for r in rows}
    return sorted([*rows, *(r for r in kept if key(r) not in have)],
                  key=lambda r: (int(r["tyre"]), str(r["layout"]), int(r["seed"])))


def at_todays_recipe(row: dict[str, Any]) -> bool:
    """Whether ``row``'s run is what its cell's command trains today: its recorded settings need no flag against
    today's recipe (``agents.pipeline.config_flags``; options added since take the values that reproduce earlier
    runs, ``LATER_OPTIONS``). A row stored before runs recorded their settings is matched on what it records, the
    ES budget and whether the adapt stage followed."""
    from agents.pipeline import config_flags, recipe, recorded_configs

    settings = row.get("settings")
    if not settings:
        _, es, _, adapts = recipe(int(row["tyre"]), str(row["layout"]), int(row["seed"]))
        return row.get("es_iterations") == es.iterations and bool(row.get("adapt")) == adapts
    try:
        flags = config_flags(*recorded_configs(settings))
    except (TypeError, KeyError, ValueError):  # a setting today's code no longer has, or one it rejects
        return False
    return flags == ""


def bootstrap_ci(values: Sequence[float], statistic: Any = np.median, reps: int = 10000,
                 seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap 95 % CI of ``statistic`` over ``values``."""
    data = np.asarray(values, dtype=float)
    rng = np.random.default_rng(seed)
    stats = statistic(data[rng.integers(0, len(data), (reps, len(data)))], axis=1)
    if np.isinf(stats).any():  # no interpolation towards a DNF's infinite gap
        return float(np.percentile(stats, 2.5, method="nearest")), float(np.percentile(stats, 97.5, method="nearest"))
    return float(np.percentile(stats, 2.5)), float(np.percentile(stats, 97.5))


def ranked_gap(row: dict[str, Any]) -> float:
    """The gap a run is ranked by: its gap, or +inf for a run that did not finish (worse than every finished run;
    dropping it would flatter the recipe)."""
    return float(row["gap_pct"]) if math.isfinite(row["gap_pct"]) else math.inf


def equal_seeds(rows: Sequence[dict[str, Any]]) -> dict[tuple[int, str], list[dict[str, Any]]]:
    """The rows by cell, each cell cut to the smallest number of seeds of any cell (its first rows): what the IQM
    across cells is over."""
    by_cell: dict[tuple[int, str], list[dict[str, Any]]] = {}
    for r in rows:
        by_cell.setdefault((r["tyre"], r["layout"]), []).append(r)
    n = min((len(v) for v in by_cell.values()), default=0)
    return {cell: v[:n] for cell, v in by_cell.items()}


def iqm_with_ci(rows: Sequence[dict[str, Any]], reps: int = 2000,
                seed: int = 0) -> tuple[float, float, float] | None:
    """IQM of the gaps across cells and seeds and its 95 % stratified bootstrap CI (rliable); a run that did not
    finish counts as an infinite gap (:func:`ranked_gap`: it lands in the trimmed top quarter, or makes the IQM
    infinite). Needs the same number of seeds in every cell (the smallest count is used). The bootstrap is seeded
    by ``seed``, so the same rows give the same interval: rliable's stratified bootstrap draws its resamples from
    NumPy's global generator (its ``random_state`` argument is ignored by the arch versions it runs on), so that
    generator is seeded for the call and restored after it."""
    from rliable import library as rly
    from rliable import metrics

    by_cell = equal_seeds(rows)
    if not by_cell:
        return None
    scores = np.array([[ranked_gap(r) for r in v] for v in by_cell.values()]).T  # (runs, tasks)
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        with np.errstate(invalid="ignore"):  # replicates with an infinite IQM: percentiles interpolate inf - inf
            point, interval = rly.get_interval_estimates({"gap": scores},
                                                         lambda x: np.array([metrics.aggregate_iqm(x)]), reps=reps)
    finally:
        np.random.set_state(saved)
    bounds = [float(b) for b in interval["gap"][:, 0]]
    low, high = (math.inf if math.isnan(b) else b for b in bounds)  # nan only from inf - inf: the bound is infinite
    return float(point["gap"][0]), low, high


def to_markdown(rows: Sequence[dict[str, Any]], singles: Sequence[dict[str, Any]] = (),
                today_s: Any = None) -> str:
    """The seed table; ``today_s(row)`` tells the rows of today's recipes from the others (default
    :func:`at_todays_recipe`)."""
    today_s = today_s or at_todays_recipe
    (today, other), (today_singles, other_singles) = _split(rows, today_s), _split(singles, today_s)
    lines = ["# Seeds: the training pipeline over seeds", "",
             "Written by `python -m eval.sweep` from every finished pipeline run of the cells and seeds asked for "
             "and the rows it had stored before (`seeds.json`: a stored row stays unless a run of the same cell, "
             "seed, command and budget replaces it). Each run was made by exactly `python train.py --tyre T --layout "
             "L [--seed S]`, one CPU, as a Ray task of the sweep or run directly. Gap = nominal manoeuvre time "
             "against the cell's OCP optimum; "
             "robustness = finish rate on the 50-run robustness set (`uturn_env.robustness`). CI: 95 % percentile "
             "bootstrap of the median (10 000 resamples). A run that did not finish counts as an infinite gap (DNF): "
             "worse than every finished run, never dropped. ES iterations: the ES budget the runs were made with "
             "(their drivers' `meta.json`), + adapt where the adapt stage followed. This part holds the runs of "
             "today's recipe of their cell (`agents/recipes.toml`: the runs need no flag today); the others are "
             "under Other recipes.", "",
             *_part(today, today_singles, iqm=True)]
    if other or other_singles:
        lines += ["", "## Other recipes", "",
                  "Runs whose settings are not today's recipe of their cell: made before the recipe or a default "
                  "changed, or with options of their own (`--train-args`). The ES-iterations column and the settings "
                  "in `seeds.json`, where the run recorded them, say which; no IQM across cells: their recipes "
                  "differ.", "", *_part(other, other_singles, iqm=False)]
    return "\n".join(lines) + "\n"


def _split(rows: Sequence[dict[str, Any]], today_s: Any) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """``rows`` as (those ``today_s`` takes, the others), each in order; ``today_s`` called once per row."""
    marks = [bool(today_s(r)) for r in rows]
    return [r for r, m in zip(rows, marks) if m], [r for r, m in zip(rows, marks) if not m]


def _part(rows: Sequence[dict[str, Any]], singles: Sequence[dict[str, Any]], iqm: bool) -> list[str]:
    """The summary and run tables of ``rows`` and the summary of the single candidates ``singles``."""
    lines = [*_summary(rows, iqm), *_run_table(rows)]
    if singles:
        lines += ["", "### Single candidates over seeds", "",
                  "The candidates inside those runs that ran to the end (the kept ones, and others run to the end on "
                  "their own before the screen was the default), each a single run: `python train.py --tyre T "
                  "--layout L --seed k --candidates 1`. The spread the screen picks from.", "",
                  *_summary(singles, iqm)]
    return lines


def _summary(rows: Sequence[dict[str, Any]], iqm: bool = True) -> list[str]:
    lines = ["| cell | seeds | ES iterations | median gap [%] | min / max [%] | 95 % CI [%] | robustness set "
             "| CPU-min (median) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    cells = sorted({(r["tyre"], r["layout"]) for r in rows})
    for tyre, layout in cells:
        mine = [r for r in rows if (r["tyre"], r["layout"]) == (tyre, layout)]
        gaps = [ranked_gap(r) for r in mine]
        seeds = ", ".join(str(r["seed"]) for r in mine)
        robust = f"{100 * np.mean([r['robust_finish_rate'] for r in mine]):.0f} %"
        cpu = f"{np.median([r['cpu_seconds'] for r in mine]) / 60:.1f}"
        lo, hi = bootstrap_ci(gaps)
        lines.append(f"| {tyre}-{layout} | {seeds} | {_budgets(mine)} | {_gap(float(np.median(gaps)))} | "
                     f"{_gap(min(gaps))} / {_gap(max(gaps))} | [{_gap(lo)}, {_gap(hi)}] | {robust} | {cpu} |")
    if not iqm:
        return lines
    counts = {cell: sum((r["tyre"], r["layout"]) == cell for r in rows) for cell in cells}
    lines += _iqm_line("Across cells", rows)
    most = max(counts.values(), default=0)
    if most > min(counts.values(), default=0):  # the IQM above uses only the first seeds of the cells with more
        lines += _iqm_line(f"Across the cells with {most} seeds",
                           [r for r in rows if counts[(r["tyre"], r["layout"])] == most])
    return lines


def _iqm_line(label: str, rows: Sequence[dict[str, Any]]) -> list[str]:
    """A blank line and one sentence: the IQM of ``rows`` with its CI and the runs it is over
    (:func:`equal_seeds`); nothing without rows."""
    iqm = iqm_with_ci(rows)
    if iqm is None:
        return []
    by_cell = equal_seeds(rows)
    n = len(next(iter(by_cell.values())))
    used = [r for v in by_cell.values() for r in v]
    dnf = sum(not math.isfinite(r["gap_pct"]) for r in used)
    cut = ": the first ones of cells with more" if len(used) < len(rows) else ""
    # a stratified bootstrap resamples the runs within each cell: with one run per cell it has nothing to resample
    ci = (f"95 % stratified bootstrap CI [{_gap(iqm[1])}, {_gap(iqm[2])}] %" if n > 1
          else "no bootstrap CI: one run per cell")
    return ["", f"{label}: IQM of the gap {_gap(iqm[0])} % ({ci}, rliable), {len(used)} runs in {len(by_cell)} cells "
                f"({n} seed{'s' if n > 1 else ''} each{cut})"
                + (f", {dnf} of them not finished (counted as an infinite gap)." if dnf else ".")]


def _run_table(rows: Sequence[dict[str, Any]]) -> list[str]:
    lines = ["", "Candidates: each candidate's seed and screen time (median nominal time of its evaluations before "
                  "the screen, `agents.pipeline.Selection`), the kept one in bold, and in brackets the gap of a "
                  "candidate's own driver where it ran to the end (the kept one; another only where it had been run "
                  "to the end on its own before).", "",
              "| cell | seed | ES iterations | gap [%] | robustness set | CPU-min | wall-min | candidates: screen [s] "
              "(gap [%]) | run |",
              "|---|---:|---:|---:|---:|---:|---:|---|---|"]
    for r in rows:
        gap = f"{r['gap_pct']:+.2f}" if math.isfinite(r["gap_pct"]) else "DNF"
        lines.append(f"| {r['tyre']}-{r['layout']} | {r['seed']} | {_budgets([r])} | {gap} | "
                     f"{100 * r['robust_finish_rate']:.0f} % | "
                     f"{r['cpu_seconds'] / 60:.1f} | {r['wall_seconds'] / 60:.1f} | "
                     f"{_candidates_text(r.get('candidates') or [])} | {r['run']} |")
    return lines


def _candidates_text(candidates: Sequence[dict[str, Any]]) -> str:
    if not candidates:
        return "-"
    parts = []
    for c in candidates:
        screen = "DNF" if c["screen_time"] is None else f"{c['screen_time']:.3f}"
        end = f" ({_gap(c['gap_pct'])})" if c["gap_pct"] is not None else " (DNF)" if c["ran_to_end"] else ""
        text = f"seed {c['seed']}: {screen}{end}"
        parts.append(f"**{text}**" if c["kept"] else text)
    return ", ".join(parts)


def _gap(value: float) -> str:
    return f"{value:+.2f}" if math.isfinite(value) else "DNF"


def write_tables(rows: Sequence[dict[str, Any]], out: Path, singles: Sequence[dict[str, Any]] = ()) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for name, table in zip(TABLES, (rows, singles)):
        write_atomic(out / name, json.dumps([{k: r.get(k) for k in ROW_FIELDS} for r in table], indent=2,
                                            default=float))
    write_atomic(out / "seeds.md", to_markdown(rows, singles))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.sweep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cells", default="1-awd,2-fwd,3-rwd,4-awd", help="cells, e.g. 4-awd,1-fwd or all")
    p.add_argument("--seeds", default="0,1,2", help="seeds, e.g. 0,1,2 or 0-9 (default 0,1,2)")
    p.add_argument("--address", help="address of an existing Ray cluster (default: start Ray locally)")
    p.add_argument("--runs", type=Path, default=RUNS, help="folder of the run folders (default runs/)")
    p.add_argument("--out", type=Path, default=RESULTS, help="where seeds.{md,json} go (default results/)")
    p.add_argument("--train-args", default="", help="extra train.py options for every run, quoted")
    p.add_argument("--report-only", action="store_true", help="no training: tables from the finished runs")
    p.add_argument("--drivers", nargs="+", type=Path, default=[], metavar="FOLDER",
                   help="driver folders of pipeline runs made elsewhere (e.g. agents/models/sac-es/*): their rows "
                        "(from meta.json; robustness set driven here) join the table like a run folder's")
    p.add_argument("--no-carry", action="store_true",
                   help="the tables from the runs folder only, not also the rows stored in --out before")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cells = parse_cells(args.cells)
        seeds = parse_seeds(args.seeds)
    except ValueError as err:
        parser.error(str(err))
    if not args.report_only:
        sweep(cells, seeds, args.runs, args.address, shlex.split(args.train_args))
    try:
        given = [row_of_driver(folder) for folder in args.drivers]
    except ValueError as err:
        parser.error(str(err))
    # a run folder here is newer than a copy of its driver: it wins over a driver folder of the same cell and seed
    rows = carry([r for r in collect(args.runs, cells) if r["seed"] in seeds], given)
    singles = collect(args.runs, cells, SINGLES)
    if not args.no_carry:
        kept_rows, kept_singles = stored(args.out)
        rows, singles = carry(rows, kept_rows), carry(singles, kept_singles)
    write_tables(rows, args.out, singles)
    print(to_markdown(rows, singles))
    return 0


if __name__ == "__main__":
    sys.exit(main())
