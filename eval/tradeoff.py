"""The measured trade-off between a driver's nominal gap and its finish rate on the robustness set.

    python -m eval.tradeoff                                  # the 12 cells -> results/tradeoff.{md,json}
    python -m eval.tradeoff --cells 4-awd,2-rwd --jobs 2     # runs in runs/tradeoff/<cell>, resumable

From each cell's shipped default driver (``agents.load``) the analytic nominal-time gradient
(:mod:`agents.gradient`, its ``GradConfig`` defaults: the Table 3 start and randomised starts of the cell's own car,
``--iterations``) pulls the time down on the nominal car only (where the default is an adaptive driver,
``agents.adaptive``, there is no SAC actor to move: its row is the shipped driver alone, iteration 0, marked
adaptive). The iterates at iteration 0 (the shipped driver) and every ``--every`` iterations, and the one the
gradient run keeps (the ES stage's rule on the nominal start and 20 randomised starts: finish every run first, then
the nominal time), each drive the Table 3 start and the 50 runs of the robustness set
(:func:`uturn_env.robustness.robustness_set`, the leaderboard's). So each row is a measured path from the robust
default towards a faster driver trained without the envelope: how far from the optimum the cell's driver gets, and
how many robustness runs it gives up on the way. A cell whose path reaches the 2 % goal only by leaving the road in
the set is one that, at this driver, cannot have both (README, training section).

A finished cell's rows are kept in its run folder (``tradeoff.json``) and not redone; a killed gradient run resumes
from its checkpoint.
"""

from __future__ import annotations

import argparse
import json
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

from agents.config import repo_relative, write_atomic  # noqa: E402
from eval.leaderboard import RESULTS, cells_argument  # noqa: E402
from uturn_env.paper import CELLS  # noqa: E402

RUNS = Path("runs") / "tradeoff"
ITERATIONS = 300
EVERY = 100
GOAL_PCT = 2.0  # the training goal: a nominal gap within 2 % of the optimum (README, training section)


def cell_rows(tyre: int, layout: str, runs: Path = RUNS, iterations: int = ITERATIONS, every: int = EVERY,
              log: Any = print) -> dict[str, Any]:
    """The gradient run of one cell (resumed if killed, skipped if done) and its measured points."""
    import torch

    import agents
    from agents.gradient import CHECKPOINT, SNAPSHOTS, GradConfig, finetune_gradient, load_snapshot
    from eval.leaderboard import robustness_runs
    from uturn_env import UTurnEnv
    from uturn_env.evaluation import rollout
    from uturn_env.ocp import load_optimum
    from uturn_env.paper import cell_name
    from uturn_env.robustness import robustness_set

    torch.set_num_threads(1)
    optimum = load_optimum(tyre, layout).manoeuvre_time
    cases = robustness_set()

    def point(driver: Any, iteration: int, kind: str) -> dict[str, Any]:
        nominal = rollout(UTurnEnv(tyre, layout), driver, seed=0)
        finished = [e.finished for e in robustness_runs(driver, tyre, layout, cases)]
        gap = 100 * (nominal.time / optimum - 1) if nominal.finished else None
        row = {"iteration": iteration, "kind": kind, "gap_pct": gap, "termination": nominal.termination,
               "robust_finished": int(sum(finished)), "robust_runs": len(finished)}
        log(f"{cell_name(tyre, layout)} {kind} iteration {iteration}: "
            + (f"{gap:+.2f} %" if gap is not None else f"DNF ({nominal.termination})")
            + f", robustness set {row['robust_finished']}/{row['robust_runs']}")
        return row

    default = agents.model_folder(tyre, layout)
    if agents.weights_file(default).name != "policy.pt":  # an adaptive default: no actor for the gradient to move
        start = point(agents.load(tyre, layout), 0, "iterate")
        return {"tyre": tyre, "layout": layout, "settings": None, "source": str(repo_relative(default)),
                "driver": "adaptive", "points": [start, {**start, "kind": "kept"}]}
    out = runs / cell_name(tyre, layout)
    done = out / "tradeoff.json"
    settings = {"iterations": iterations, "every": every}
    if done.exists():
        saved = json.loads(done.read_text())
        if saved.get("settings") == settings:
            return saved
    source = agents.actor_default(tyre, layout)
    config = GradConfig(iterations=iterations)
    finetune_gradient(source, out, config, resume=(out / CHECKPOINT).exists(), log=lambda *_: None,
                      snapshot_every=every)
    kept_iteration = json.loads((out / "best" / "result.json").read_text())["iteration"]
    points = [point(load_snapshot(source, out / SNAPSHOTS / f"{k}.npy"), k, "iterate")
              for k in range(0, iterations + 1, every)]
    points.append(point(agents.SACDriver(out / "best"), int(kept_iteration), "kept"))
    result = {"tyre": tyre, "layout": layout, "settings": settings, "source": str(repo_relative(Path(source))),
              "driver": "sac", "points": points}
    write_atomic(done, json.dumps(result, indent=1))
    return result


def _entry(p: dict[str, Any]) -> str:
    gap = f"{p['gap_pct']:+.2f} %" if p["gap_pct"] is not None else f"DNF ({p['termination']})"
    return f"{gap}, {p['robust_finished']}/{p['robust_runs']}"


def to_markdown(rows: list[dict[str, Any]]) -> str:
    iterations = sorted({p["iteration"] for r in rows for p in r["points"] if p["kind"] == "iterate"})
    lines = ["# Nominal gap against the robustness set: the measured trade-off", "",
             "Written by `python -m eval.tradeoff` (see its docstring). From each cell's shipped default driver "
             "(iteration 0), the analytic gradient of the nominal time (`agents.gradient`, trained on the cell's own "
             "car only); each entry: the iterate's gap to the optimum from the Table 3 start, and the runs of the "
             "50-run robustness set it finishes. Kept: the iterate the gradient run keeps (finish every evaluation "
             "run, then the nominal time).", "",
             "| cell | " + " | ".join(f"iteration {k}" for k in iterations) + " | kept (iteration) |",
             "|---|" + "---:|" * (len(iterations) + 1)]
    for r in rows:
        by_iteration = {p["iteration"]: p for p in r["points"] if p["kind"] == "iterate"}
        kept = next(p for p in r["points"] if p["kind"] == "kept")
        lines.append(f"| {r['tyre']}-{r['layout']}{' (adaptive)' if r.get('driver') == 'adaptive' else ''} | "
                     + " | ".join(_entry(by_iteration[k]) if k in by_iteration else "-" for k in iterations)
                     + f" | {_entry(kept)} ({kept['iteration']}) |")
    def fast(p: dict[str, Any]) -> bool:
        return p["gap_pct"] is not None and p["gap_pct"] <= GOAL_PCT

    within = [r for r in rows if any(fast(p) for p in r["points"])]
    both = [r for r in within if any(fast(p) and p["robust_finished"] == p["robust_runs"] for p in r["points"])]
    def robust_gain(r: dict[str, Any]) -> bool:
        start = next(p for p in r["points"] if p["iteration"] == 0)
        return any(p["gap_pct"] is not None and start["gap_pct"] is not None and p["gap_pct"] < start["gap_pct"]
                   and p["robust_finished"] == p["robust_runs"] for p in r["points"] if p["iteration"] > 0)

    gained = [f"{r['tyre']}-{r['layout']}" for r in rows if robust_gain(r)]
    lines += ["", f"Cells with a measured point within {GOAL_PCT:g} % of the optimum: {len(within)} of {len(rows)}; "
              f"of those, with such a point that also finishes the whole robustness set: {len(both)}. Cells with a "
              f"later point nearer the optimum than iteration 0 that still finishes the whole set: {len(gained)}"
              + (f" ({', '.join(gained)})." if gained else ".")]
    adaptive = [f"{r['tyre']}-{r['layout']}" for r in rows if r.get("driver") == "adaptive"]
    if adaptive:
        lines += ["", f"(adaptive): the cell's default is an adaptive driver (its actor also reads the estimated model "
                  f"errors, `agents.adaptive`), which the nominal-time gradient does not move: iteration 0 only "
                  f"({', '.join(adaptive)})."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m eval.tradeoff", description=__doc__.split("\n\n")[0])
    p.add_argument("--cells", default="all", help="cells, e.g. 4-awd,1-fwd or all (default)")
    p.add_argument("--iterations", type=int, default=ITERATIONS, help=f"gradient iterations (default {ITERATIONS})")
    p.add_argument("--every", type=int, default=EVERY, help=f"measure every this many iterations (default {EVERY})")
    p.add_argument("--jobs", type=int, default=1, help="cells run side by side, one process and thread each")
    p.add_argument("--runs", type=Path, default=RUNS, help=f"run folders (default {RUNS})")
    p.add_argument("--out", type=Path, default=RESULTS, help="where tradeoff.{md,json} go (default results/)")
    args = p.parse_args(argv)
    cells = cells_argument(p, args.cells)
    for name in ("iterations", "every", "jobs"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    from agents.gradient import GradConfig

    period = GradConfig().eval_every
    if args.iterations % args.every or args.every % period:
        p.error(f"--every must be a multiple of {period} (the evaluation period) and divide --iterations, got "
                f"--every {args.every} --iterations {args.iterations}")
    if args.jobs == 1:
        rows = [cell_rows(t, lay, args.runs, args.iterations, args.every) for t, lay in cells]
    else:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            futures = [pool.submit(cell_rows, t, lay, args.runs, args.iterations, args.every) for t, lay in cells]
            rows = [f.result() for f in futures]
    saved = args.out / "tradeoff.json"
    if saved.exists():  # rows of other cells are kept: --cells re-measures those cells only
        fresh = {(r["tyre"], r["layout"]) for r in rows}
        rows += [r for r in json.loads(saved.read_text()) if (r["tyre"], r["layout"]) not in fresh]
    rows.sort(key=lambda r: CELLS.index((r["tyre"], r["layout"])))
    args.out.mkdir(parents=True, exist_ok=True)
    write_atomic(saved, json.dumps(rows, indent=1))
    write_atomic(args.out / "tradeoff.md", to_markdown(rows))
    print(to_markdown(rows))


if __name__ == "__main__":
    main()
