"""The shipped drivers on a large fresh draw from the robustness envelope, beyond the 50 fixed runs.

    python -m eval.envelope_draw                          # the 12 default drivers, 200 runs each -> results/
    python -m eval.envelope_draw --cells 4-awd --cases 500
    python -m eval.envelope_draw --cells 4-awd --folder runs/tyre4_awd/driver --out /tmp/check   # a new driver
    python -m eval.envelope_draw --report-only            # envelope_draw.md again from envelope_draw.json

The leaderboard's robustness set (:func:`uturn_env.robustness.robustness_set`) is 50 fixed runs; a driver that
finishes all 50 can still leave the road elsewhere in the envelope, and the kept actor of a training run is chosen
among many on cases of the same kind. This is the check on runs nobody trained or chose on:
:func:`uturn_env.robustness.envelope_draw` (``--cases`` runs of the hardest kind, a model uniform in the box of
mass and yaw inertia +-10 % and tyre D +-5 %, a start from twice the ``RANDOM_START`` box, 1 % sensor noise; seeds
disjoint from every other range). Per cell: runs finished, the finish rate with its exact (Clopper-Pearson) 95 %
interval, every run that did not finish (its model and how it ended), what those runs have in common (the mean
model errors and start conditions of the failed and of the finished runs, pooled over the cells), and the digest
of the driver's weights (``eval.training_report`` shows a row measured on other weights than the shipped ones as
stale).

Writes ``<out>/envelope_draw.json`` (one row per cell and driver; a run on some ``--cells`` replaces those rows
of its driver and keeps the others) and ``<out>/envelope_draw.md``, atomically.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any, cast

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from eval.leaderboard import RESULTS, cells_argument, robustness_runs  # noqa: E402
from uturn_env.dynamics import ALPHA, SN, V  # noqa: E402
from uturn_env.env import START_SPEED, UTurnEnv  # noqa: E402
from uturn_env.files import write_atomic  # noqa: E402
from uturn_env.paper import CELLS  # noqa: E402
from uturn_env.robustness import ENVELOPE, Case, envelope_draw  # noqa: E402

CASES = 200  # runs per cell by default
JSON, MARKDOWN = "envelope_draw.json", "envelope_draw.md"


def finish_interval(finished: int, cases: int, level: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) ``level`` interval of a finish rate from ``finished`` of ``cases`` runs."""
    if not (isinstance(cases, int) and cases >= 1 and isinstance(finished, int) and 0 <= finished <= cases):
        raise ValueError(f"need 0 <= finished <= cases, cases >= 1 (integers), got {finished!r} of {cases!r}")
    tail = (1.0 - level) / 2.0
    low = 0.0 if finished == 0 else _solve(lambda p: _at_least(finished, cases, p) - tail)
    high = 1.0 if finished == cases else _solve(lambda p: _at_least(finished + 1, cases, p) - (1.0 - tail))
    return low, high


def _at_least(k: int, n: int, p: float) -> float:
    """P(X >= k) for X ~ Binomial(n, p), summed exactly."""
    return sum(math.comb(n, j) * p**j * (1.0 - p) ** (n - j) for j in range(k, n + 1))


def _solve(f: Any) -> float:
    """The root in (0, 1) of ``f``, increasing in p, by bisection to double precision."""
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) < 0 else (lo, mid)
    return 0.5 * (lo + hi)


def weights_digest(folder: Path) -> str:
    """sha256 of a driver folder's weights (``policy.pt``): which driver a row was measured on."""
    from agents import weights_file

    return hashlib.sha256(weights_file(folder).read_bytes()).hexdigest()


def draw_row(tyre: int, layout: str, driver: Any, cases: int, name: str, folder: Path | None = None) -> dict[str, Any]:
    """``driver`` on the first ``cases`` runs of the envelope draw of one cell (``folder``: where its weights are,
    recorded by digest)."""
    draw = envelope_draw(cases)
    episodes = robustness_runs(driver, tyre, layout, draw)
    finished = sum(ep.finished for ep in episodes)
    low, high = finish_interval(finished, cases)
    failures = [{"seed": case.seed, "model": case.model.name, "mass_scale": case.model.mass_scale,
                 "inertia_scale": case.model.inertia_scale, "friction_scale": case.model.friction_scale,
                 "termination": ep.termination} for case, ep in zip(draw, episodes) if not ep.finished]
    return {"tyre": tyre, "layout": layout, "driver": name,
            "weights": weights_digest(folder) if folder is not None else None, "cases": cases, "finished": finished,
            "finish_rate": finished / cases, "ci95": [low, high], "failures": failures}


def start_conditions(tyre: int, layout: str, cases: list[Case]) -> np.ndarray:
    """(speed - the Table 3 speed [m/s], lateral offset sn [m], heading alpha [rad]) of each case's start (its
    reset, without driving)."""
    out = []
    for case in cases:
        # the reset alone: the numpy step, so that no case's model is compiled (2400 of them for the report)
        car = case.env(tyre, layout, backend="numpy")
        car.reset(seed=case.seed, options=case.options)
        state = cast(UTurnEnv, car.unwrapped).state
        out.append((state[V] - START_SPEED, state[SN], state[ALPHA]))
    return np.array(out)


def conditions(rows: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """Model errors [%] and start conditions of every run of ``rows``, pooled, split into ``finished`` and
    ``failed`` (columns: mass, inertia, D [%], start speed [m/s], offset [m], heading [rad])."""
    out: dict[str, list[np.ndarray]] = {"finished": [], "failed": []}
    for r in rows:
        draw = envelope_draw(r["cases"])
        failed = {f["seed"] for f in r["failures"]}
        starts = start_conditions(r["tyre"], r["layout"], draw)
        for case, start in zip(draw, starts):
            m = case.model
            values = np.array([100 * (m.mass_scale - 1), 100 * (m.inertia_scale - 1), 100 * (m.friction_scale - 1),
                               *start])
            out["failed" if case.seed in failed else "finished"].append(values)
    return {k: np.array(v).reshape(-1, 6) for k, v in out.items()}


def to_markdown(rows: list[dict[str, Any]]) -> str:
    lines = ["# The drivers on a fresh draw from the robustness envelope", "",
             "Written by `python -m eval.envelope_draw` (see its docstring). Each run: a model uniform in the box "
             f"(mass and yaw inertia +-{ENVELOPE.mass:.0%}, tyre D +-{ENVELOPE.friction:.0%}), a start from "
             f"{ENVELOPE.start_scale:g} x the `RANDOM_START` box, sensor noise {ENVELOPE.obs_noise:g}; none of these "
             "runs is in the robustness set, the training or the choice of the kept actor. Interval: exact 95 % "
             "(Clopper-Pearson).", "",
             "| cell | driver | finished | finish rate [%] (95 % interval) | runs not finished: mass / inertia / D "
             "[%] (how) |", "|---|---|---:|---|---|"]
    for r in rows:
        fails = "; ".join(f"{100 * (f['mass_scale'] - 1):+.0f} / {100 * (f['inertia_scale'] - 1):+.0f} / "
                          f"{100 * (f['friction_scale'] - 1):+.1f} ({f['termination']})" for f in r["failures"])
        lines.append(f"| {r['tyre']}-{r['layout']} | {r['driver']} | {r['finished']}/{r['cases']} | "
                     f"{100 * r['finish_rate']:.1f} ({100 * r['ci95'][0]:.1f}-{100 * r['ci95'][1]:.1f}) | "
                     f"{fails or '-'} |")
    pooled = conditions(rows)
    lines += ["", "## What the runs that did not finish have in common", "",
              "Mean over all cells above of the model errors and the start (speed against the Table 3 start's, "
              "lateral offset sn, heading alpha), of the runs that finished and of those that did not.", "",
              "| runs | count | mass [%] | yaw inertia [%] | tyre D [%] | start speed [m/s] | offset [m] | "
              "heading [rad] |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for key, values in pooled.items():
        means = " | ".join("-" if not len(values) else f"{x:+.{d}f}"
                           for x, d in zip(values.mean(axis=0) if len(values) else [0] * 6, (1, 1, 1, 2, 2, 3)))
        lines.append(f"| {key} | {len(values)} | {means} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    import agents

    p = argparse.ArgumentParser(prog="python -m eval.envelope_draw", description=__doc__.split("\n\n")[0])
    p.add_argument("--cells", default="all", help="cells, e.g. 4-awd,1-fwd or all (default)")
    p.add_argument("--cases", type=int, default=CASES, help=f"runs per cell (default {CASES})")
    p.add_argument("--variant", default=agents.DEFAULT_VARIANT, choices=agents.VARIANTS,
                   help=f"which shipped driver (default {agents.DEFAULT_VARIANT})")
    p.add_argument("--folder", type=Path, help="a driver folder to check instead of the shipped one (one cell)")
    p.add_argument("--out", type=Path, default=RESULTS, help="where envelope_draw.{md,json} go (default results/)")
    p.add_argument("--report-only", action="store_true", help="rewrite envelope_draw.md from envelope_draw.json")
    args = p.parse_args(argv)
    cells = cells_argument(p, args.cells)
    if args.cases < 1:
        p.error(f"--cases must be an integer >= 1, got {args.cases}")
    if args.folder is not None and len(cells) != 1:
        p.error(f"--folder checks one driver: give one cell in --cells, got {len(cells)}")
    path = args.out / JSON
    kept = {(r["tyre"], r["layout"], r["driver"]): r for r in json.loads(path.read_text())} if path.exists() else {}
    if args.report_only:
        cells = []
    for tyre, layout in cells:
        if args.folder is not None:
            folder, name = args.folder, str(args.folder)
        else:
            folder, name = agents.model_folder(tyre, layout, args.variant), args.variant
        row = draw_row(tyre, layout, agents.load_folder(folder), args.cases, name, folder)
        kept[tyre, layout, name] = row
        print(f"tyre {tyre} {layout}: {name} finished {row['finished']}/{row['cases']}", flush=True)
    rows = sorted(kept.values(), key=lambda r: (CELLS.index((r["tyre"], r["layout"])), r["driver"]))
    write_atomic(path, json.dumps(rows, indent=2))
    write_atomic(args.out / MARKDOWN, to_markdown(rows))
    print(f"wrote {args.out / MARKDOWN}")


if __name__ == "__main__":
    main()
