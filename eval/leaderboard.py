"""The leaderboard: every driver in every cell, against the OCP optimum and the paper's Table 4.

    python -m eval.leaderboard                                  # all drivers, all 12 cells
    python -m eval.leaderboard --cells 4-awd,1-fwd --drivers ocp,reference
    python -m eval.leaderboard --driver my_model.zip --algo TD3 --driver mine=my_pkg.drivers:make
    python -m eval.leaderboard --out /tmp/board --no-figures

Drivers: see :mod:`eval.drivers` (the built-ins of ``--drivers``; the plug-ins ``--driver path.zip`` and
``--driver package.module:function``).

Per driver and cell, the same fixed, seeded test for everyone (re-running reproduces every number):

* the nominal start (Table 3, 55 km/h on the centre line): manoeuvre time [s], % gap to the shipped OCP optimum and
  to Table 4, exit speed [km/h], max |beta| [deg], whether it counter-steers (``uturn_env.evaluation.rollout``);
* ``RANDOM_STARTS`` = 20 randomised starts (``uturn_env.RANDOM_START``, seeds 0-19): finish rate and mean manoeuvre
  time of the finished ones;
* robustness: the 50 runs of the robustness set (:func:`uturn_env.robustness.robustness_set`: the randomised starts
  above, starts from twice their box, mass / yaw inertia +-10 % and tyre friction D +-5 % with 1 % sensor noise):
  finish rate and mean time of the finished ones. The driver is not told which case it drives.

Every driver drives the env's control period (0.05 s, ``UTurnEnv``'s default); one that declares another
(``control_period`` on it or on its ``config``) is refused with an error, not scored at its own period.

Writes ``<out>/leaderboard.md`` (also printed), ``<out>/leaderboard.csv``, ``<out>/leaderboard.json`` and one figure
per cell ``<out>/leaderboard/cell_tyre{T}_{layout}.png`` (paths on the road, V, delta, beta against ss, each driver
over the optimum), all written atomically. ``<out>`` is ``results/`` by default.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eval import project_path
from eval.drivers import BUILTIN_NAMES, RUNS, DriverSource, DriverSpecError, check_control_period, resolve_sources
from uturn_env import RANDOM_START, TYRES, U_TURN, UTurnEnv
from uturn_env.dynamics import BETA, SN, V
from uturn_env.evaluation import Episode, rollout
from uturn_env.files import write_atomic
from uturn_env.paper import CELLS, LAYOUT_NAMES, TABLE4, TYRE_NUMBERS, cell_name
from uturn_env.robustness import ROBUSTNESS_CASES, Case, robustness_set

RESULTS = project_path("results")  # the checkout's results/ when run from one; installed, ./results
RANDOM_STARTS = tuple(range(20))  # seeds of the randomised starts, the same for every driver



#: CSV/JSON columns, in order.
COLUMNS = ("tyre", "layout", "driver", "termination", "time_s", "gap_ocp_pct", "gap_paper_pct", "exit_speed_kmh",
           "max_drift_deg", "counter_steer", "random_finish_rate", "random_mean_time_s", "robust_finish_rate",
           "robust_mean_time_s", "ocp_time_s", "paper_time_s")


@dataclass
class Row:
    """One driver in one cell. Times in s, speeds in km/h, angles in deg; NaN where not defined."""

    tyre: int
    layout: str
    driver: str
    termination: str  # of the nominal run
    time_s: float  # nominal manoeuvre time (NaN unless finished)
    gap_ocp_pct: float  # 100 (time / OCP time - 1)
    gap_paper_pct: float  # 100 (time / Table 4 time - 1)
    exit_speed_kmh: float
    max_drift_deg: float
    counter_steer: bool
    random_finish_rate: float  # share of RANDOM_STARTS finished
    random_mean_time_s: float  # mean time over the finished random starts
    robust_finish_rate: float  # share of the robustness set finished
    robust_mean_time_s: float
    ocp_time_s: float
    paper_time_s: float

    def record(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in COLUMNS}


@dataclass
class CellResult:
    tyre: int
    layout: str
    optimum: Any | None  # uturn_env.ocp.OCPResult, None if not shipped
    rows: list[Row]
    episodes: dict[str, Episode]  # driver name -> nominal run


# ------------------------------------------------------------------------------------------------------- evaluation
def cells_argument(parser: argparse.ArgumentParser, text: str | None) -> list[tuple[int, str]]:
    """:func:`parse_cells` of a command's ``--cells``; a bad value ends the command with the parser's usage error."""
    try:
        return parse_cells(text)
    except ValueError as err:
        parser.error(str(err))


def parse_cells(text: str | None) -> list[tuple[int, str]]:
    """``"4-awd,1-fwd"`` (also ``4awd``, ``tyre4_awd``, ``all``) -> [(4, "awd"), (1, "fwd")], in CELLS order."""
    if text is None or text.strip().lower() in ("", "all"):
        return list(CELLS)
    cells = []
    for item in text.split(","):
        key = item.strip().lower().removeprefix("tyre").replace("-", "").replace("_", "")
        cell = (int(key[0]), key[1:]) if key[:1].isdigit() else None
        if cell not in CELLS:
            raise ValueError(f"unknown cell {item.strip()!r} in --cells: use TYRE-LAYOUT with tyre in "
                             f"{', '.join(map(str, TYRE_NUMBERS))} and layout in {', '.join(LAYOUT_NAMES)}, "
                             "e.g. 4-awd,1-fwd")
        if cell not in cells:
            cells.append(cell)
    return sorted(cells, key=CELLS.index)


def load_optimum(tyre: int, layout: str) -> Any | None:
    """The shipped optimum of a cell, or None where none is shipped or its solve failed (gap columns then NaN)."""
    from uturn_env.ocp import load_optimum as load

    try:
        result = load(tyre, layout)
    except FileNotFoundError:
        return None
    return result if result.success else None  # a failed solve is no optimum


def _seed_globals(seed: int) -> None:
    """Seed the global RNGs a plug-in driver might draw from, so that stochastic drivers reproduce too."""
    np.random.seed(seed)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.manual_seed(seed)


def _run(env: Any, driver: Any, seed: int, options: dict[str, Any] | None) -> Episode:
    _seed_globals(seed)
    return rollout(env, driver, seed=seed, options=options)


def _mean_finished(episodes: Sequence[Episode]) -> tuple[float, float]:
    times = [ep.time for ep in episodes if ep.finished]
    return len(times) / len(episodes), (float(np.mean(times)) if times else math.nan)


def _gap(time: float, reference: float) -> float:
    return 100.0 * (time / reference - 1.0) if math.isfinite(time) and math.isfinite(reference) else math.nan


def evaluate_driver(name: str, driver: Any, tyre: int, layout: str, optimum: Any | None = None) -> tuple[Row, Episode]:
    """All the leaderboard's metrics for one driver in one cell, and its nominal run; every driver at the env's
    control period (DriverSpecError for a driver that declares another)."""
    env = UTurnEnv(tyre, layout)
    period = env.control_period
    check_control_period(name, driver, period)
    try:
        nominal = _run(env, driver, 0, None)
        randoms = [_run(env, driver, seed, dict(RANDOM_START)) for seed in RANDOM_STARTS]
        robust = robustness_runs(driver, tyre, layout, robustness_set(), period)
    except DriverSpecError:
        raise
    except Exception as err:
        raise RuntimeError(f"driver {name!r} failed in cell tyre {tyre} {layout}: {type(err).__name__}: {err}") \
            from err
    time = nominal.time if nominal.finished else math.nan
    ocp_time = float(optimum.manoeuvre_time) if optimum is not None else math.nan
    paper_time = TABLE4[(tyre, layout)][0]
    random_rate, random_time = _mean_finished(randoms)
    robust_rate, robust_time = _mean_finished(robust)
    row = Row(tyre=tyre, layout=layout, driver=name, termination=nominal.termination, time_s=time,
              gap_ocp_pct=_gap(time, ocp_time), gap_paper_pct=_gap(time, paper_time),
              exit_speed_kmh=nominal.exit_speed * 3.6, max_drift_deg=math.degrees(nominal.max_drift),
              counter_steer=nominal.counter_steer, random_finish_rate=random_rate, random_mean_time_s=random_time,
              robust_finish_rate=robust_rate, robust_mean_time_s=robust_time, ocp_time_s=ocp_time,
              paper_time_s=paper_time)
    return row, nominal


def robustness_runs(driver: Any, tyre: int, layout: str, cases: Sequence[Case],
                    control_period: float | None = None) -> list[Episode]:
    """Drive every case of a robustness set (the driver is not told which), at the env's control period unless
    ``control_period`` [s] is given."""
    kwargs: dict[str, Any] = {} if control_period is None else {"control_period": control_period}
    return [_run(case.env(tyre, layout, **kwargs), driver, case.seed, case.options) for case in cases]


def _rank_key(row: Row) -> tuple[float, float, float, str]:
    """Finished nominal runs by time; then the rest by random-start finish rate; ties by name."""
    if math.isfinite(row.time_s):
        return (0.0, row.time_s, 0.0, row.driver)
    return (1.0, -row.random_finish_rate, -row.robust_finish_rate, row.driver)


def evaluate_cell(tyre: int, layout: str, sources: Sequence[DriverSource], log: Any = None) -> CellResult:
    optimum = load_optimum(tyre, layout)
    rows, episodes = [], {}
    for source in sources:
        driver = source.make(tyre, layout)
        if driver is None:
            continue
        row, nominal = evaluate_driver(source.name, driver, tyre, layout, optimum)
        rows.append(row)
        episodes[source.name] = nominal
        if log is not None:
            print(f"  tyre {tyre} {layout:3s}  {source.name:24s} {row.termination:9s} "
                  f"{_fmt(row.time_s, 3)} s", file=log, flush=True)
    rows.sort(key=_rank_key)
    return CellResult(tyre, layout, optimum, rows, episodes)


def evaluate(cells: Sequence[tuple[int, str]], sources: Sequence[DriverSource], log: Any = None) -> list[CellResult]:
    return [evaluate_cell(tyre, layout, sources, log) for tyre, layout in cells]


# ------------------------------------------------------------------------------------------------------- outputs
def _fmt(value: float, digits: int, sign: bool = False) -> str:
    if not math.isfinite(value):
        return "-"
    return f"{value:+.{digits}f}" if sign else f"{value:.{digits}f}"


def _rate_time(rate: float, count: int, time: float) -> str:
    finished = round(rate * count)
    return f"{finished}/{count}" + (f", {time:.2f} s" if math.isfinite(time) else "")


def to_markdown(results: Sequence[CellResult]) -> str:
    """One table per cell, drivers ranked by nominal time (non-finishers last)."""
    lines = ["# Leaderboard", "",
             f"Nominal start (Table 3); gaps in % of the OCP optimum and of the paper's Table 4; random starts: "
             f"finished / {len(RANDOM_STARTS)} seeded randomised starts and their mean time; robustness set: "
             f"finished / {ROBUSTNESS_CASES} runs of `uturn_env.robustness.robustness_set` (randomised and doubled "
             "starts, mass and yaw inertia +-10 %, tyre friction D +-5 %, 1 % sensor noise) and their mean time. "
             "DNF: the nominal run did not finish (reason in brackets).", ""]
    lines += summary_markdown(results)
    for cell in results:
        paper_time, paper_exit = TABLE4[(cell.tyre, cell.layout)]
        head = f"## Tyre {cell.tyre} ({TYRES[cell.tyre].name}), {cell.layout.upper()}"
        if cell.optimum is not None:
            opt = (f"optimum {cell.optimum.manoeuvre_time:.3f} s / {cell.optimum.exit_speed * 3.6:.0f} km/h, "
                   f"paper {paper_time:.3f} s / {paper_exit:.0f} km/h")
        else:
            opt = f"no shipped optimum, paper {paper_time:.3f} s / {paper_exit:.0f} km/h"
        lines += [head, "", opt, ""]
        if not cell.rows:
            lines += ["(no driver for this cell)", ""]
            continue
        lines += ["| driver | time [s] | gap OCP [%] | gap paper [%] | exit [km/h] | max \\|β\\| [°] | counter-steer "
                  "| random starts | robustness set |",
                  "|---|---:|---:|---:|---:|---:|:---:|---:|---:|"]
        for r in cell.rows:
            time = _fmt(r.time_s, 3) if math.isfinite(r.time_s) else f"DNF ({r.termination})"
            lines.append(f"| {r.driver} | {time} | {_fmt(r.gap_ocp_pct, 1, True)} | {_fmt(r.gap_paper_pct, 1, True)} "
                         f"| {_fmt(r.exit_speed_kmh, 1)} | {_fmt(r.max_drift_deg, 1)} "
                         f"| {'yes' if r.counter_steer else 'no'} "
                         f"| {_rate_time(r.random_finish_rate, len(RANDOM_STARTS), r.random_mean_time_s)} "
                         f"| {_rate_time(r.robust_finish_rate, ROBUSTNESS_CASES, r.robust_mean_time_s)} |")
        lines.append("")
    return "\n".join(lines)


SUMMARY_DRIVERS = ("sac-es", "sac", "ocp-tracker", "env-optimum", "reference", "ocp")


def summary_markdown(results: Sequence[CellResult]) -> list[str]:
    """One line per cell: optimum, paper, and time / gap / random-start finish rate of the shipped ES-fine-tuned and
    SAC drivers, the optimal-control tracker, the env optimum and the reference driver replayed, and the open-loop OCP
    replay (the rows of the same names below)."""
    lines = ["## Summary", "",
             "Nominal time [s] (gap to the optimum [%]; finished randomised starts; finished runs of the "
             "robustness set) per cell.", "",
             "| cell | optimum [s] | paper [s] | " + " | ".join(SUMMARY_DRIVERS) + " |",
             "|---|---:|---:|" + "---:|" * len(SUMMARY_DRIVERS)]
    for cell in results:
        by_name = {r.driver: r for r in cell.rows}
        entries = []
        for name in SUMMARY_DRIVERS:
            r = by_name.get(name)
            if r is None:
                entries.append("-")
            else:
                rates = (f"{round(r.random_finish_rate * len(RANDOM_STARTS))}/{len(RANDOM_STARTS)}; "
                         f"{round(r.robust_finish_rate * ROBUSTNESS_CASES)}/{ROBUSTNESS_CASES}")
                entries.append(f"DNF ({r.termination}); {rates}" if not math.isfinite(r.time_s)
                               else f"{r.time_s:.3f} ({_fmt(r.gap_ocp_pct, 1, True)}; {rates})")
        optimum = f"{cell.optimum.manoeuvre_time:.3f}" if cell.optimum is not None else "-"
        lines.append(f"| {cell.tyre}-{cell.layout} | {optimum} | {TABLE4[(cell.tyre, cell.layout)][0]:.3f} | "
                     + " | ".join(entries) + " |")
    return lines + [""]


def _rows(results: Sequence[CellResult]) -> list[Row]:
    return [row for cell in results for row in cell.rows]


def to_csv(results: Sequence[CellResult]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in _rows(results):
        writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.record().items()})
    return buffer.getvalue()


def _json_value(value: Any) -> Any:
    return None if isinstance(value, float) and not math.isfinite(value) else value


def to_json(results: Sequence[CellResult]) -> str:
    """Rows (NaN as null) plus the test protocol; no time stamps, so an unchanged re-run writes identical files."""
    data = {
        "protocol": {"random_start": dict(RANDOM_START), "random_seeds": list(RANDOM_STARTS),
                     "robustness_set": [{**dataclasses.asdict(c), "model": dataclasses.asdict(c.model)}
                                        for c in robustness_set()], "nominal_seed": 0},
        "rows": [{k: _json_value(v) for k, v in row.record().items()} for row in _rows(results)],
    }
    return json.dumps(data, indent=1) + "\n"


def plot_cell(cell: CellResult, path: Path) -> Path:
    """Paths on the road and V, delta, beta against ss: each driver's nominal run over the optimum."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(13, 7), constrained_layout=True)
    grid = fig.add_gridspec(3, 2, width_ratios=(1.0, 1.25))
    ax_road = fig.add_subplot(grid[:, 0])
    axes = [fig.add_subplot(grid[i, 1]) for i in range(3)]
    for ax in axes[1:]:
        ax.sharex(axes[0])
    ss_road = np.linspace(0.0, U_TURN.length, 600)
    edges = (-U_TURN.right_width, U_TURN.left_width)  # sn of the right and left road edges
    for edge in edges:
        ax_road.plot(*U_TURN.to_global(ss_road, np.full_like(ss_road, edge)), color="0.3", lw=1.2)
    ax_road.plot(*U_TURN.to_global(ss_road, np.zeros_like(ss_road)), color="0.7", lw=0.8, ls=(0, (6, 6)))
    for ss_line in (0.0, U_TURN.length):  # start and finish lines
        ax_road.plot(*U_TURN.to_global(np.full(2, ss_line), np.array(edges)), color="0.3", lw=1.2)

    def draw(ss: np.ndarray, sn: np.ndarray, speed: np.ndarray, steer: np.ndarray, beta: np.ndarray,
             label: str, **style: Any) -> None:
        ax_road.plot(*U_TURN.to_global(ss, sn), label=label, **style)
        for ax, values in zip(axes, (speed * 3.6, np.degrees(steer), np.degrees(beta))):
            ax.plot(ss, values, **style)

    opt = cell.optimum
    if opt is not None:
        draw(opt.ss, opt.states[:, SN], opt.states[:, V], opt.steer, opt.states[:, BETA],
             f"optimum {opt.manoeuvre_time:.2f} s", color="k", lw=2.6, alpha=0.35)
    colours = plt.get_cmap("tab10")
    by_name = {row.driver: row for row in cell.rows}
    for i, (name, ep) in enumerate(sorted(cell.episodes.items(), key=lambda item: _rank_key(by_name[item[0]]))):
        row = by_name[name]
        label = f"{name} {row.time_s:.2f} s" if math.isfinite(row.time_s) else f"{name} DNF ({row.termination})"
        keep = ep.ss <= U_TURN.length + 1.0  # the last step overshoots the finish line
        draw(ep.ss[keep], ep.states[keep, SN], ep.states[keep, V], ep.steer[keep], ep.states[keep, BETA], label,
             color=colours(i % 10), lw=1.3)
    ax_road.set_aspect("equal")
    ax_road.set_xlabel("x [m]")
    ax_road.set_ylabel("y [m]")
    ax_road.legend(loc="upper left", bbox_to_anchor=(0.0, -0.12), fontsize=8, ncol=1, frameon=False)
    ax_road.set_title(f"tyre {cell.tyre} ({TYRES[cell.tyre].name}), {cell.layout.upper()}: paper "
                      f"{TABLE4[(cell.tyre, cell.layout)][0]:.3f} s")
    for ax, ylabel in zip(axes, ("V [km/h]", "δ [deg]", "β [deg]")):
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        for mark in U_TURN.breakpoints:
            ax.axvline(mark, color="0.6", lw=0.8, ls=":")
    for ax in axes[:2]:
        ax.tick_params(labelbottom=False)
    axes[-1].set_xlabel("ss [m]")
    axes[0].set_xlim(0.0, U_TURN.length)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    write_atomic(path, buffer.getvalue())
    return path


def kept_cells(out: Path, evaluated: Sequence[tuple[int, str]]) -> list[CellResult]:
    """The cells of an existing ``<out>/leaderboard.json`` other than ``evaluated``, as results (rows only; their
    figures stay as they are): what ``--update`` keeps."""
    path = Path(out) / "leaderboard.json"
    if not path.exists():
        return []
    saved: list[dict[str, Any]] = json.loads(path.read_text())["rows"]
    rows = [Row(**{k: (math.nan if v is None else v) for k, v in r.items()})  # type: ignore[arg-type]
            for r in saved]  # the fields of Row, as saved (None for NaN)
    cells = sorted({(r.tyre, r.layout) for r in rows} - set(evaluated), key=CELLS.index)
    return [CellResult(t, lay, load_optimum(t, lay), [r for r in rows if (r.tyre, r.layout) == (t, lay)], {})
            for t, lay in cells]


def write_outputs(results: Sequence[CellResult], out: Path, figures: bool = True) -> dict[str, Path]:
    """Write leaderboard.md/.csv/.json (and the figures of the cells with runs) under ``out``, each atomically;
    returns the paths."""
    out = Path(out)
    paths = {"md": out / "leaderboard.md", "csv": out / "leaderboard.csv", "json": out / "leaderboard.json"}
    write_atomic(paths["md"], to_markdown(results))
    write_atomic(paths["csv"], to_csv(results))
    write_atomic(paths["json"], to_json(results))
    if figures:
        for cell in results:
            if cell.episodes or (not cell.rows and cell.optimum is not None):
                key = f"cell_{cell_name(cell.tyre, cell.layout)}"
                paths[key] = plot_cell(cell, out / "leaderboard" / f"{key}.png")
    return paths


# ------------------------------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m eval.leaderboard", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cells", default="all", help="comma-separated cells TYRE-LAYOUT, e.g. 4-awd,1-fwd "
                        "(default: all 12)")
    parser.add_argument("--drivers", default=None, help="comma-separated built-in drivers: "
                        f"{', '.join(BUILTIN_NAMES)}, run:<name> (default: all; 'none' for plug-ins only)")
    parser.add_argument("--driver", action="append", default=[], metavar="[LABEL=]SPEC",
                        help="plug-in driver, repeatable: path/to/model.zip (stable-baselines3) or "
                        "package.module:function (a driver obs -> action, or a factory (tyre, layout) -> driver)")
    parser.add_argument("--algo", default=None, help="algorithm of the .zip plug-ins: SAC, TD3, PPO, DDPG, A2C "
                        "(default: read from the file, else tried in turn)")
    parser.add_argument("--runs-dir", type=Path, default=RUNS, help=f"where training runs live (default: {RUNS})")
    parser.add_argument("--out", type=Path, default=RESULTS, help="output folder (default: results/)")
    parser.add_argument("--no-figures", action="store_true", help="skip the per-cell figures")
    parser.add_argument("--quiet", action="store_true", help="no progress lines, only the table")
    parser.add_argument("--update", action="store_true", help="evaluate only --cells and keep the other cells of "
                        "the existing <out>/leaderboard.json")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    try:
        cells = parse_cells(args.cells)
        names = None if args.drivers is None else [n for n in args.drivers.split(",") if n.strip() != "none"]
        sources = resolve_sources(names, args.driver, args.algo, args.runs_dir)
    except ValueError as err:  # DriverSpecError included
        parser.error(str(err))
    if not sources:
        parser.error("no drivers: give --drivers and/or --driver")
    try:
        results = evaluate(cells, sources, log=None if args.quiet else sys.stderr)
    except DriverSpecError as err:  # a plug-in factory that returned something that is not a driver
        parser.error(str(err))
    if args.update:
        results = sorted([*results, *kept_cells(args.out, cells)], key=lambda c: CELLS.index((c.tyre, c.layout)))
    paths = write_outputs(results, args.out, figures=not args.no_figures)
    print(to_markdown(results))
    if not args.quiet:
        print(f"wrote {', '.join(str(p) for p in paths.values())}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
