"""What a driver pays for not knowing the grip: the optimum of each cell with the tyre friction D off by +-5 %.

    python -m eval.grip                  # the 12 cells -> results/grip.{md,json}
    python -m eval.grip --cells 4-awd --scales 0.94,0.95,1.05

The robustness set (:mod:`uturn_env.robustness`) asks every driver to finish with D off by up to 5 % either way.
A driver that does not tell the grip from what it observes, and keeps the margin the car with 5 % less grip
needs, drives at best that car's optimum on every car, so its nominal time is about the optimum of D x 0.95: the
gap of that optimum to the cell's own is the price of robustness without grip adaptation. It is an indicator of
the floor under a robust driver's nominal gap, not a bound: a feedback driver does react to the slips it sees.
Each scaled cell is solved by :func:`uturn_env.ocp.solve_warm`
(straight on the final mesh) from the cell's shipped optimum.

Whether that floor binds is measured too: the shipped default driver of each cell (``agents.load``) drives the
nominal start on the nominal car and on the cars with D scaled, and its time on each is compared with *that* car's
optimum. Its **grip response** is (T(D x 0.95) - T(D x 1.05)) / (T*(D x 0.95) - T*(D x 1.05)), T its time and T*
the optimum: 1 when its time follows the grip as the optimum's does (it drives each car as close to that car's
limit), 0 when it drives every car the same (what the floor above assumes). With ``--no-drivers`` only the optima.

Reference: for a car whose every force is friction-limited, the optimum scales as 1 / sqrt(D) (a point mass on a
friction circle: speeds x sqrt(k), times / sqrt(k)), +2.60 % at D x 0.95; power limits and the fixed start speed
make the car less sensitive than that.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from dataclasses import replace
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

from agents.config import write_atomic  # noqa: E402
from eval.leaderboard import RESULTS, cells_argument  # noqa: E402
from uturn_env import ocp  # noqa: E402
from uturn_env.params import TYRES  # noqa: E402

SCALES = (0.95, 1.05)  # the robustness envelope's friction error, both signs (uturn_env.robustness.ENVELOPE)


def scaled_optimum(tyre: int, layout: str, scale: float) -> ocp.OCPResult:
    """The OCP optimum of a cell with its tyre peak friction D multiplied by ``scale``."""
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
        raise ValueError(f"friction scale must be a number > 0, got {scale!r}")
    base = ocp.load_optimum(tyre, layout)
    return ocp.solve_warm(replace(TYRES[tyre], D=TYRES[tyre].D * scale), layout, base, coarse_mesh=None)


def grip_rows(cells: list[tuple[int, str]], scales: tuple[float, ...] = SCALES, log: object = print) -> list[dict]:
    rows = []
    for tyre, layout in cells:
        base = ocp.load_optimum(tyre, layout).manoeuvre_time
        row: dict = {"tyre": tyre, "layout": layout, "time": base, "scaled": {}}
        for scale in scales:
            r = scaled_optimum(tyre, layout, scale)
            if not r.success:
                raise RuntimeError(f"tyre {tyre} {layout}: the optimum with D x {scale} did not converge")
            row["scaled"][f"{scale:g}"] = {"time": r.manoeuvre_time, "gap_pct": 100 * (r.manoeuvre_time / base - 1)}
        rows.append(row)
        if callable(log):
            log(f"tyre {tyre} {layout}: " + ", ".join(f"D x {k}: {v['gap_pct']:+.2f} %"
                                                     for k, v in row["scaled"].items()))
    return rows


def grip_response(times: dict[str, float], optima: dict[str, float], low: str = "0.95", high: str = "1.05") -> float:
    """How much of the optimum's change with the grip a driver's time follows (module docstring); nan when the
    driver did not finish on one of the two cars."""
    spread = optima[low] - optima[high]
    return (times[low] - times[high]) / spread if spread else math.nan


def driver_row(tyre: int, layout: str, row: dict, driver: Any = None) -> dict:
    """The default driver (or ``driver``) from the nominal start on the nominal car and on each scaled car of
    ``row`` (a :func:`grip_rows` row): time, termination, gap to that car's optimum [%], and its grip response."""
    from uturn_env import UTurnEnv
    from uturn_env.evaluation import rollout
    from uturn_env.params import Perturbation

    if driver is None:
        import agents

        driver = agents.load(tyre, layout)
    optima = {"1": row["time"], **{k: v["time"] for k, v in row["scaled"].items()}}
    runs: dict[str, dict[str, Any]] = {}
    times: dict[str, float] = {}
    for key, optimum in optima.items():
        env = UTurnEnv(layout=layout, **Perturbation(f"D x {key}", friction_scale=float(key)).env_kwargs(tyre))
        episode = rollout(env, driver, seed=None)
        finished = episode.finished
        runs[key] = {"time": episode.time if finished else None, "termination": episode.termination,
                     "gap_pct": 100 * (episode.time / optimum - 1) if finished else None}
        times[key] = episode.time if finished else math.nan
    response = grip_response(times, optima) if {"0.95", "1.05"} <= set(runs) else math.nan
    return {"runs": runs, "response": None if math.isnan(response) else response}


def to_markdown(rows: list[dict], scales: tuple[float, ...]) -> str:
    head = ["# The price of not knowing the grip", "",
            "Written by `python -m eval.grip` (see its docstring). The optimum of each cell with the tyre friction D "
            "scaled, against the cell's own optimum: a robust driver that does not adapt to the grip drives at best "
            "the low-grip car's optimum on every car, so the D x 0.95 column indicates the floor under its nominal "
            "gap (not a bound: a feedback driver reacts to the slips it sees). "
            f"A purely friction-limited car would pay 1/sqrt(0.95) - 1 = {100 * (0.95 ** -0.5 - 1):+.2f} %.", "",
            "| cell | optimum [s] | " + " | ".join(f"D x {s:g} [s] | gap [%]" for s in scales) + " |",
            "|---|---:|" + "---:|---:|" * len(scales)]
    lines = []
    for r in rows:
        cells = " | ".join(f"{r['scaled'][f'{s:g}']['time']:.3f} | {r['scaled'][f'{s:g}']['gap_pct']:+.2f}"
                           for s in scales)
        lines.append(f"| {r['tyre']}-{r['layout']} | {r['time']:.3f} | {cells} |")
    drivers = [r for r in rows if r.get("driver")]
    if drivers:
        keys = ["1", *(f"{s:g}" for s in scales)]
        lines += ["", "## Does the shipped driver follow the grip?", "",
                  "The default driver (`agents.load`) from the nominal start on each car; gap to that car's own "
                  "optimum. Grip response: the change of its time between D x 0.95 and D x 1.05 over the optimum's "
                  "(1: it follows the grip as the optimum does; 0: it drives every car the same).", "",
                  "| cell | " + " | ".join(f"time D x {k} [s] (gap [%])" for k in keys) + " | grip response |",
                  "|---|" + "---:|" * (len(keys) + 1)]
        for r in drivers:
            runs = r["driver"]["runs"]
            parts = [f"{runs[k]['time']:.3f} ({runs[k]['gap_pct']:+.2f})" if runs[k]["termination"] == "finished"
                     else f"DNF ({runs[k]['termination']})" for k in keys]
            response = r["driver"]["response"]
            lines.append(f"| {r['tyre']}-{r['layout']} | " + " | ".join(parts)
                         + f" | {'-' if response is None else f'{response:.2f}'} |")
    return "\n".join(head + lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m eval.grip", description=__doc__.split("\n\n")[0])
    p.add_argument("--cells", default="all", help="cells, e.g. 4-awd,1-fwd or all (default)")
    p.add_argument("--scales", default=",".join(f"{s:g}" for s in SCALES), help="friction scales (default 0.95,1.05)")
    p.add_argument("--out", type=Path, default=RESULTS, help="where grip.{md,json} go (default results/)")
    p.add_argument("--no-drivers", action="store_true", help="only the optima, not the shipped drivers' runs")
    args = p.parse_args(argv)
    try:
        scales = tuple(float(s) for s in args.scales.split(","))
    except ValueError:
        p.error(f"--scales must be comma-separated numbers > 0, got {args.scales!r}")
    if not all(math.isfinite(s) and s > 0 for s in scales):
        p.error(f"--scales must be numbers > 0, got {args.scales!r}")
    rows = grip_rows(cells_argument(p, args.cells), scales)
    if not args.no_drivers:
        for row in rows:
            row["driver"] = driver_row(row["tyre"], row["layout"], row)
            print(f"tyre {row['tyre']} {row['layout']}: default driver grip response {row['driver']['response']}")
    write_atomic(args.out / "grip.json", json.dumps(rows, indent=2))
    write_atomic(args.out / "grip.md", to_markdown(rows, scales))
    print(f"wrote {args.out / 'grip.md'}")


if __name__ == "__main__":
    main()
