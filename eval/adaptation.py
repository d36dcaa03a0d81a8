"""Does adaptation buy both? The adaptive drivers (``agents.adaptive``) against the shipped defaults they start from.

    python -m eval.adaptation --cells 4-rwd,2-fwd --jobs 2    # runs in runs/adaptive/<cell> -> results/adaptation.*

From each cell's shipped default driver (``agents.load``), the three stages of :mod:`agents.adaptive` with its
defaults (privileged ES, the estimator, ES with the estimate in the loop). Each of three drivers drives the Table 3
start, the 50 runs of the robustness set (:func:`uturn_env.robustness.robustness_set`) and the first ``--draw``
runs of the envelope draw (:func:`uturn_env.robustness.envelope_draw`), none of them seen in training: the shipped
default, the privileged actor told each car's true model errors (an upper bound: what knowing the car is worth
at this actor), and the adaptive driver (the student), which sees only the observations. CPU seconds per stage
from the run's meta.

A finished cell's rows are kept in its run folder (``adaptation.json``) and not redone; a killed run resumes.
The adaptive drivers of the run folders also go on the leaderboard as a plug-in (the cells without a run are
left out): ``python -m eval.leaderboard --driver adaptive=eval.adaptation:driver --cells 4-rwd --out /tmp/board``.
"""

from __future__ import annotations

import argparse
import json
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

from agents.config import write_atomic  # noqa: E402
from eval.leaderboard import RESULTS, cells_argument  # noqa: E402

RUNS = Path("runs") / "adaptive"
DRAW = 200
GOAL_PCT = 2.0  # the training goal: a nominal gap within 2 % of the optimum (README, training section)


def driver(tyre: int, layout: str) -> Any:
    """The adaptive driver of ``runs/adaptive/<cell>/driver`` (a leaderboard plug-in factory), or None."""
    from agents.adaptive import DRIVER_FILE, AdaptiveDriver
    from uturn_env.paper import cell_name

    folder = RUNS / cell_name(tyre, layout) / "driver"
    return AdaptiveDriver.load(folder) if (folder / DRIVER_FILE).exists() else None


def cell_rows(tyre: int, layout: str, runs: Path = RUNS, draw: int = DRAW, log: Any = print,
              config: Any = None) -> dict[str, Any]:
    """The adaptive run of one cell (resumed if killed, skipped if measured) and its three drivers' rows;
    ``config``: an ``agents.adaptive.AdaptConfig`` other than the defaults (tests)."""
    from dataclasses import asdict

    import numpy as np
    import torch

    import agents
    from agents.adaptive import AdaptConfig, AdaptiveDriver, actor_layers_of, adapt, extended_actor, model_features
    from eval.leaderboard import robustness_runs
    from uturn_env import UTurnEnv
    from uturn_env.evaluation import rollout
    from uturn_env.ocp import load_optimum
    from uturn_env.paper import cell_name
    from uturn_env.robustness import envelope_draw, robustness_set

    torch.set_num_threads(1)
    out = runs / cell_name(tyre, layout)
    done = out / "adaptation.json"
    config = config or AdaptConfig()
    settings = {"draw": draw, **asdict(config)}
    if done.exists():
        saved = json.loads(done.read_text())
        if saved.get("settings") == settings:
            return saved
    source = agents.actor_default(tyre, layout)
    adapt(source, out, config, resume=(out / "adaptive.json").exists(), log=lambda *_: None,
          command=f"python -m eval.adaptation --cells {tyre}-{layout}")
    student = AdaptiveDriver.load(out / "driver")
    shipped = agents.load(tyre, layout)
    vector, _ = extended_actor(shipped.policy.actor.state_dict())
    told = AdaptiveDriver(actor_layers_of(vector, np.load(out / "privileged_best.npy")), None, student.history_steps)
    optimum = load_optimum(tyre, layout).manoeuvre_time
    test_sets = {"robustness": robustness_set(), "draw": envelope_draw(draw)}

    def measure(name: str, driver: Any, privileged: bool) -> dict[str, Any]:
        if privileged:
            driver.features = np.zeros_like(driver.features)
        nominal = rollout(UTurnEnv(tyre, layout), driver, seed=0)
        row: dict[str, Any] = {"driver": name, "gap_pct": 100 * (nominal.time / optimum - 1) if nominal.finished
                               else None, "termination": nominal.termination}
        for key, cases in test_sets.items():
            finished = 0
            for case in cases:
                if privileged:
                    driver.features = model_features(case.model)
                finished += robustness_runs(driver, tyre, layout, [case])[0].finished
            row[f"{key}_finished"], row[f"{key}_runs"] = finished, len(cases)
        log(f"{cell_name(tyre, layout)} {name}: "
            + (f"{row['gap_pct']:+.2f} %" if row["gap_pct"] is not None else f"DNF ({row['termination']})")
            + f", robustness set {row['robustness_finished']}/50, draw {row['draw_finished']}/{draw}")
        return row

    meta = student.meta
    rows = [measure("shipped default", shipped, False), measure("privileged (told the car)", told, True),
            measure("adaptive (student)", student, False)]
    result = {"tyre": tyre, "layout": layout, "settings": settings, "rows": rows,
              "cpu_seconds": {k: round(v["cpu_seconds"], 1) for k, v in meta["stages"].items()},
              "source_cpu_seconds": shipped.meta.get("cpu_seconds")}
    write_atomic(done, json.dumps(result, indent=1))
    return result


def _entry(row: dict[str, Any]) -> str:
    gap = f"{row['gap_pct']:+.2f} %" if row["gap_pct"] is not None else f"DNF ({row['termination']})"
    return f"{gap}, {row['robustness_finished']}/{row['robustness_runs']}, {row['draw_finished']}/{row['draw_runs']}"


def to_markdown(cells: list[dict[str, Any]]) -> str:
    names = [r["driver"] for r in cells[0]["rows"]]
    lines = ["# Adaptive drivers against the shipped defaults", "",
             "Written by `python -m eval.adaptation` (see its docstring). Each entry: the nominal gap to the "
             "optimum from the Table 3 start, the runs finished of the 50-run robustness set and of the envelope "
             "draw. The privileged actor is told each car's true mass, inertia and friction errors (a bound, not "
             "a driver); the adaptive driver sees only its observations. CPU: the three stages of "
             "`agents.adaptive` on top of the shipped driver's own.", "",
             "| cell | " + " | ".join(names) + " | CPU privileged / estimator / student [min] | shipped driver CPU "
             "[min] |", "|---|" + "---:|" * (len(names) + 2)]
    for c in cells:
        cpu = c["cpu_seconds"]
        source = c.get("source_cpu_seconds")
        lines.append(f"| {c['tyre']}-{c['layout']} | " + " | ".join(_entry(r) for r in c["rows"])
                     + f" | {cpu['privileged'] / 60:.1f} / {cpu['estimator'] / 60:.1f} / {cpu['student'] / 60:.1f}"
                     + (f" | {source / 60:.1f} |" if source else " | - |"))

    def both(row: dict[str, Any]) -> bool:
        return (row["gap_pct"] is not None and row["gap_pct"] <= GOAL_PCT
                and row["robustness_finished"] == row["robustness_runs"])

    counts = {name: sum(both(c["rows"][k]) for c in cells) for k, name in enumerate(names)}
    lines += ["", f"Cells within {GOAL_PCT:g} % that also finish the whole robustness set, of {len(cells)}: "
              + ", ".join(f"{name} {n}" for name, n in counts.items()) + "."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m eval.adaptation", description=__doc__.split("\n\n")[0])
    p.add_argument("--cells", default="all", help="cells, e.g. 4-awd,1-fwd or all (default)")
    p.add_argument("--draw", type=int, default=DRAW, help=f"runs of the envelope draw (default {DRAW})")
    p.add_argument("--jobs", type=int, default=1, help="cells run side by side, one process and thread each")
    p.add_argument("--runs", type=Path, default=RUNS, help=f"run folders (default {RUNS})")
    p.add_argument("--out", type=Path, default=RESULTS, help="where adaptation.{md,json} go (default results/)")
    args = p.parse_args(argv)
    cells = cells_argument(p, args.cells)
    for name in ("draw", "jobs"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    import agents

    for t, lay in cells:
        try:
            agents.actor_default(t, lay)
        except ValueError as err:
            p.error(str(err))
    if args.jobs == 1:
        rows = [cell_rows(t, lay, args.runs, args.draw) for t, lay in cells]
    else:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            futures = [pool.submit(cell_rows, t, lay, args.runs, args.draw) for t, lay in cells]
            rows = [f.result() for f in futures]
    args.out.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out / "adaptation.json", json.dumps(rows, indent=1))
    write_atomic(args.out / "adaptation.md", to_markdown(rows))
    print(to_markdown(rows))


if __name__ == "__main__":
    main()
