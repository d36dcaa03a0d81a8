"""Where the shipped drivers lose their time to the optimum, and what a margin to the road edge costs.

    python -m eval.time_loss                      # the 12 cells -> results/time_loss.{md,json}
    python -m eval.time_loss --cells 4-awd,1-awd   # re-measure these cells, keep the others' rows
    python -m eval.time_loss --report-only        # rewrite time_loss.md from time_loss.json

Two measurements per cell, both from the nominal (Table 3) start:

1. **The gap split along the road.** The default driver (``agents.load``) and the env optimum replayed open loop
   (``uturn_env.ocp.load_env_optimum``, the best the env allows) each drive one run; the time each reaches the ends
   of the road's segments (first straight, arc, second straight: ``Road.breakpoints``) gives the driver's time
   deficit per segment. The deficits add up to the gap of the two runs (they telescope). Beside them: the smallest
   distance of either axle centre to a road edge (the env's off-road rule, ``uturn_env.episode.axle_offsets``) on
   the arc, for the driver and the optimum; the optimum rides the edge (the env optimum keeps 1 cm).
2. **The price of a margin.** The OCP optimum (``uturn_env.ocp.solve_warm``, warm from the shipped optimum) on the
   same centre line with the road narrowed by m on each side: the fastest run of a car that keeps both axles m
   from the edges. Its gap to the cell's optimum is what keeping that margin costs at best; a driver that keeps
   the margin of its arc column pays at least the interpolated price (``margin price at driver's edge``).

The split and the price together say how much of a driver's gap is the width of its line and how much is the
rest (braking point, speed through the arc, exit).
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from eval.leaderboard import RESULTS, cells_argument  # noqa: E402
from uturn_env.files import write_atomic  # noqa: E402
from uturn_env.paper import CELLS  # noqa: E402

MARGINS = (0.25, 0.5, 1.0, 1.5)  # [m] road-edge margins priced by default
SEGMENTS = ("first straight", "arc", "second straight")  # the U-turn's road segments, in order


def edge_distance(states: np.ndarray, model: Any, road: Any) -> np.ndarray:
    """Smallest distance [m] of the rear and front axle centres to the road edges, per row of ``states`` (n, 14):
    negative once an axle is past an edge (the env's off-road rule)."""
    from uturn_env.backend import NUMPY
    from uturn_env.episode import axle_offsets

    rear, front = axle_offsets(list(np.asarray(states, dtype=float).T), model, NUMPY)
    low, high = -road.right_width, road.left_width
    return np.minimum.reduce([rear - low, high - rear, front - low, high - front])


def times_at(ss: np.ndarray, t: np.ndarray, points: tuple[float, ...]) -> np.ndarray:
    """Time [s] a run first reaches each distance of ``points`` along the road (linear between control steps)."""
    ss = np.maximum.accumulate(np.asarray(ss, dtype=float))
    t = np.asarray(t, dtype=float)
    out = []
    for point in points:
        k = int(np.searchsorted(ss, point, side="left"))
        if k >= len(ss):
            raise ValueError(f"the run ends at ss = {ss[-1]:.2f} m, before {point:.2f} m")
        if k == 0:
            out.append(float(t[0]))
            continue
        w = (point - ss[k - 1]) / (ss[k] - ss[k - 1])
        out.append(float(t[k - 1] + w * (t[k] - t[k - 1])))
    return np.array(out)


def segment_deficits(driver: Any, optimum: Any, road: Any) -> list[float]:
    """The driver's time deficit [s] on each road segment against the optimum's run (both ``Episode``s that
    finished); the last segment ends at the finish, where each run's manoeuvre time counts."""
    ends = tuple(road.breakpoints)
    a = np.append(times_at(driver.ss, driver.t, ends), driver.time)
    b = np.append(times_at(optimum.ss, optimum.t, ends), optimum.time)
    return list(np.diff(np.concatenate([[0.0], a - b])))


def margin_price(tyre: int, layout: str, margins: tuple[float, ...] = MARGINS) -> dict[str, float]:
    """Gap [%] of the OCP optimum on the U-turn narrowed by each margin [m] on both sides to the cell's optimum
    (``nan`` where the solve failed); each solve warm from the previous margin's."""
    from uturn_env import ocp
    from uturn_env.road import U_TURN, u_turn

    base = ocp.load_optimum(tyre, layout)
    width = U_TURN.left_width + U_TURN.right_width
    out, guess = {}, base
    for margin in margins:
        if not (isinstance(margin, (int, float)) and math.isfinite(margin) and 0 <= margin < width / 2):
            raise ValueError(f"margin must be a number in [0, {width / 2}) m, got {margin!r}")
        result = ocp.solve_warm(tyre, layout, guess, road=u_turn(width=width - 2 * margin), coarse_mesh=None)
        if result.success:
            guess = result
        out[f"{margin:g}"] = 100.0 * (result.manoeuvre_time / base.manoeuvre_time - 1) if result.success else math.nan
    return out


def interpolate_price(prices: dict[str, float], margin: float) -> float:
    """The price [%] of ``margin`` [m], linear between the priced margins (0 m costs 0); nan beyond the largest."""
    points = sorted((float(k), v) for k, v in prices.items() if math.isfinite(v))
    xs, ys = [0.0] + [p for p, _ in points], [0.0] + [v for _, v in points]
    if margin > xs[-1]:
        return math.nan
    return float(np.interp(max(margin, 0.0), xs, ys))


def cell_row(tyre: int, layout: str, margins: tuple[float, ...] = MARGINS, driver: Any = None) -> dict[str, Any]:
    import gymnasium as gym

    import agents
    from uturn_env.evaluation import rollout
    from uturn_env.ocp import load_env_optimum
    from uturn_env.ocp.replay import ActionReplayDriver

    env = gym.make("uturn_env:UTurn-v0", tyre=tyre, layout=layout)
    base: Any = env.unwrapped
    road, model = base.road, base.model
    optimum = load_env_optimum(tyre, layout)
    best = rollout(env, ActionReplayDriver(optimum.actions), seed=None, options=None)
    run = rollout(env, driver if driver is not None else agents.load(tyre, layout), seed=None, options=None)
    row: dict[str, Any] = {"tyre": tyre, "layout": layout, "optimum_time": best.time,
                           "driver_time": run.time if run.finished else math.nan, "termination": run.termination,
                           "margin_price_pct": margin_price(tyre, layout, margins)}
    if not (run.finished and best.finished):
        return row
    ends = road.breakpoints
    on_arc = lambda ep: (ep.ss >= ends[0]) & (ep.ss < ends[1])  # noqa: E731
    row["deficit_s"] = dict(zip(SEGMENTS, segment_deficits(run, best, road)))
    row["gap_pct"] = 100.0 * (run.time / best.time - 1)
    row["arc_edge_m"] = float(edge_distance(run.states[on_arc(run)], model, road).min())
    row["optimum_arc_edge_m"] = float(edge_distance(best.states[on_arc(best)], model, road).min())
    row["price_at_edge_pct"] = interpolate_price(row["margin_price_pct"], row["arc_edge_m"])
    return row


def to_markdown(rows: list[dict[str, Any]], margins: tuple[float, ...], command: str) -> str:
    price_head = " | ".join(f"margin {m:g} m [%]" for m in margins)
    lines = [
        "# Where the shipped drivers lose their time",
        "",
        f"Written by `{command}` (see its docstring). Nominal start. Deficit: the default driver's time lost to the "
        "env optimum (replayed open loop) on each road segment, in s (they add up to the gap of the two runs); "
        "gap in % of the env optimum's time. Arc edge: the smallest distance of either axle centre to a road edge "
        "on the arc, driver / env optimum. Margin m: the OCP optimum on the road narrowed by m on each side, gap "
        "to the cell's OCP optimum (the least a car that keeps m from the edges loses); at driver's edge: that "
        "price interpolated at the driver's arc edge.",
        "",
        "| cell | gap to the env optimum [%] | deficit first straight [s] | deficit arc [s] | "
        f"deficit second straight [s] | arc edge driver / optimum [m] | {price_head} | price at driver's edge [%] |",
        "|---|---:|---:|---:|---:|---:|" + "---:|" * len(margins) + "---:|",
    ]
    for r in rows:
        prices = " | ".join(f"{r['margin_price_pct'][f'{m:g}']:+.2f}" for m in margins)
        if "deficit_s" not in r:
            lines.append(f"| {r['tyre']}-{r['layout']} | DNF ({r['termination']}) | | | | | {prices} | |")
            continue
        d = r["deficit_s"]
        lines.append(f"| {r['tyre']}-{r['layout']} | {r['gap_pct']:+.2f} | {d[SEGMENTS[0]]:+.3f} | "
                     f"{d[SEGMENTS[1]]:+.3f} | {d[SEGMENTS[2]]:+.3f} | {r['arc_edge_m']:.2f} / "
                     f"{r['optimum_arc_edge_m']:.2f} | {prices} | {r['price_at_edge_pct']:+.2f} |")
    done = [r for r in rows if "deficit_s" in r]
    if done:
        total = sum(sum(r["deficit_s"].values()) for r in done)
        shares = ", ".join(f"{name} {100 * sum(r['deficit_s'][name] for r in done) / total:.0f} %" for name in SEGMENTS)
        edge = [r for r in done if math.isfinite(r["price_at_edge_pct"])]
        explained = sum(r["price_at_edge_pct"] for r in edge) / sum(r["gap_pct"] for r in edge) if edge else math.nan
        lines += ["", f"Over the {len(done)} cells of the table: of the summed deficits, {shares}; the margin price "
                  f"at the drivers' arc edges is {100 * explained:.0f} % of their summed gaps."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m eval.time_loss", description=__doc__.split("\n\n")[0])
    p.add_argument("--cells", default="all", help="cells, e.g. 4-awd,1-fwd (default all)")
    p.add_argument("--out", default=str(RESULTS), help="results folder (default results/)")
    p.add_argument("--report-only", action="store_true", help="rewrite time_loss.md from time_loss.json, no runs")
    args = p.parse_args(argv)
    cells = cells_argument(p, args.cells)
    out = Path(args.out)
    if args.report_only:
        saved = json.loads((out / "time_loss.json").read_text())
        margins = tuple(float(k) for k in saved[0]["margin_price_pct"])
        command = "python -m eval.time_loss" + ("" if len(saved) == len(CELLS) else " --cells " + ",".join(
            f"{r['tyre']}-{r['layout']}" for r in saved))
        write_atomic(out / "time_loss.md", to_markdown(saved, margins, command))
        print(f"wrote {out / 'time_loss.md'}")
        return
    rows = []
    for tyre, layout in cells:
        rows.append(cell_row(tyre, layout, MARGINS))
        print(next(line for line in to_markdown(rows[-1:], MARGINS, "").splitlines()
                   if line.startswith(f"| {tyre}-{layout} ")), flush=True)
    saved = out / "time_loss.json"
    if saved.exists():  # rows of other cells are kept: --cells re-measures those cells only
        fresh = {(r["tyre"], r["layout"]) for r in rows}
        rows += [r for r in json.loads(saved.read_text()) if (r["tyre"], r["layout"]) not in fresh]
        rows.sort(key=lambda r: CELLS.index((r["tyre"], r["layout"])))
    command = "python -m eval.time_loss" + ("" if len(rows) == len(CELLS) else " --cells " + ",".join(
        f"{r['tyre']}-{r['layout']}" for r in rows))
    write_atomic(out / "time_loss.json", json.dumps(rows, indent=2))
    write_atomic(out / "time_loss.md", to_markdown(rows, MARGINS, command))
    print(f"wrote {out / 'time_loss.md'}")


if __name__ == "__main__":
    main()
