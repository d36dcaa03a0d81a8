"""Does a run of the one command reproduce the shipped driver of its cell?

    python train.py --tyre 4 --layout awd              # e.g. on a fresh clone: writes runs/tyre4_awd
    python -m eval.reproduce runs/tyre4_awd            # against agents/models/sac-es/tyre4_awd, results/seeds.json

Compares a finished run's driver (``<run>/driver``: its ``meta.json`` and weights) with the shipped default driver
of the same cell: the command, the weights (sha256 of ``policy.pt``: the same bytes are the same driver), the
nominal gap to the optimum (as the pipeline's own evaluation recorded it, the leaderboard's nominal run), the CPU
time and the package versions. Training is deterministic for one set of package versions (README), so a run with
the shipped versions and seed should give the shipped weights; with other versions it is another draw from the
seed spread. The verdict, also the exit status:

- 0 ``identical``: the same weights as the shipped driver;
- 0 ``within the seed spread``: other weights, and the nominal gap lies inside [min, max] of the cell's finished
  seeds in the seed table (``results/seeds.json``, the rows of the run's ES budget);
- 1 ``outside the seed spread``: other weights and a gap outside it, or a nominal run that did not finish;
- 2 ``no seed spread``: other weights, and the seed table has no finished row of the cell at that budget.

A run of a command that the seed table already holds (e.g. ``--seed 2``, whose driver is not the shipped one)
is also set against that row: ``seed_run_gap_pct`` is the gap the table recorded for the same cell, command and ES
budget (None where it has no such row), so a re-run shows whether it made that run again.

``--out results`` also records the comparison (``results/reproduction.{json,md}``, one row per cell and command).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import agents
from agents.pipeline import DRIVER, es_budget, nominal_gap
from eval.envelope_draw import weights_digest
from eval.leaderboard import RESULTS
from uturn_env.files import write_atomic

VERDICTS = {"identical": 0, "within the seed spread": 0, "outside the seed spread": 1, "no seed spread": 2}


def _meta(folder: Path) -> dict[str, Any]:
    path = Path(folder) / "meta.json"
    if not path.is_file():
        raise FileNotFoundError(f"no driver meta.json at {path}: is {Path(folder).parent} a finished run of "
                                "`python train.py`?")
    return json.loads(path.read_text())


def _cell(meta: dict[str, Any], folder: Path) -> tuple[int, str]:
    """The (tyre, layout) a driver was trained for, from the settings its ``meta.json`` records."""
    sac = (meta.get("settings") or {}).get("sac")
    if not sac:
        raise ValueError(f"{folder}/meta.json records no run settings (a driver made before they were recorded): "
                         "its cell cannot be read from it")
    return int(sac["tyre"]), str(sac["layout"])


def compare(run_driver: Path, shipped: Path, seed_rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The comparison of the driver folder ``run_driver`` with the shipped driver folder ``shipped``; ``seed_rows``
    are seed-table rows (``eval.sweep``), of which those of the run's cell and ES budget give the spread."""
    run, ship = _meta(run_driver), _meta(shipped)
    tyre, layout = _cell(run, run_driver)
    budget = es_budget(run)
    cell_rows = [r for r in seed_rows
                 if (int(r["tyre"]), str(r["layout"])) == (tyre, layout) and r.get("es_iterations") == budget]
    spread = sorted(float(r["gap_pct"]) for r in cell_rows if r.get("finished"))
    # the seed table's run of the same command: its gap, None where it did not finish (DNF)
    same_command = [float(r["gap_pct"]) if r.get("finished") and math.isfinite(float(r["gap_pct"])) else None
                    for r in cell_rows if r.get("command") == run.get("command")]
    gap = nominal_gap(run)
    same = weights_digest(run_driver) == weights_digest(shipped)
    if same:
        verdict = "identical"
    elif not spread:
        verdict = "no seed spread"
    elif gap is not None and spread[0] <= gap <= spread[-1]:
        verdict = "within the seed spread"
    else:
        verdict = "outside the seed spread"
    shipped_packages = ship.get("packages")  # None: a driver made before meta.json recorded them
    packages = {name: (version, (shipped_packages or {}).get(name))
                for name, version in (run.get("packages") or {}).items()}
    return {"tyre": tyre, "layout": layout, "verdict": verdict, "same_weights": same, "gap_pct": gap,
            "shipped_gap_pct": nominal_gap(ship), "spread": [spread[0], spread[-1]] if spread else None,
            "spread_runs": len(spread), "seed_run_gap_pct": same_command[0] if same_command else None,
            "seed_run_recorded": bool(same_command),
            "es_iterations": budget, "shipped_es_iterations": es_budget(ship),
            "command": run.get("command"), "shipped_command": ship.get("command"),
            "cpu_seconds": run.get("cpu_seconds"), "shipped_cpu_seconds": ship.get("cpu_seconds"),
            "git_commit": run.get("git_commit"), "shipped_git_commit": ship.get("git_commit"),
            "shipped_packages_recorded": shipped_packages is not None,
            "other_packages": {k: v for k, v in packages.items() if v[0] != v[1]} if shipped_packages else {}}


def _number(value: float | None) -> str:
    return "DNF" if value is None else f"{value:+.2f}"


def _pct(value: float | None) -> str:
    return "DNF" if value is None else f"{_number(value)} %"


def _minutes(seconds: float | None) -> str:
    return "-" if seconds is None else f"{seconds / 60:.1f} CPU-min"


def report(c: dict[str, Any]) -> str:
    """The comparison as a few lines of text."""
    lines = [f"cell {c['tyre']}-{c['layout']}: {c['verdict']}",
             f"  run:     {c['command']}  (commit {str(c['git_commit'])[:7]}, {c['es_iterations']} ES iterations, "
             f"{_minutes(c['cpu_seconds'])}), gap {_pct(c['gap_pct'])}",
             f"  shipped: {c['shipped_command']}  (commit {str(c['shipped_git_commit'])[:7]}, "
             f"{c['shipped_es_iterations']} ES iterations, {_minutes(c['shipped_cpu_seconds'])}), gap "
             f"{_pct(c['shipped_gap_pct'])}",
             f"  weights: {'the same' if c['same_weights'] else 'different'}"]
    if c["spread"] is not None:
        lines.append(f"  seed spread of the cell at {c['es_iterations']} ES iterations: {_pct(c['spread'][0])} .. "
                     f"{_pct(c['spread'][1])} ({c['spread_runs']} runs of the seed table)")
    if c.get("seed_run_recorded", c.get("seed_run_gap_pct") is not None):
        lines.append(f"  the seed table's run of the same command: gap {_pct(c['seed_run_gap_pct'])} "
                     f"({'the same' if c['seed_run_gap_pct'] == c['gap_pct'] else 'another'})")
    if not c["shipped_packages_recorded"]:
        lines.append("  packages: the shipped driver's meta.json records none")
    for name, (mine, theirs) in c["other_packages"].items():
        lines.append(f"  package {name}: {mine or 'not installed'} here, {theirs or 'not installed'} for the shipped "
                     "driver")
    return "\n".join(lines)


TABLE = "reproduction"  # <out>/reproduction.{json,md}: the latest comparison of each cell and command


def write_tables(result: dict[str, Any], out: Path) -> None:
    """Add ``result`` to ``<out>/reproduction.json`` (replacing an earlier row of the same cell and command) and
    rewrite the table."""
    path = Path(out) / f"{TABLE}.json"
    key = ("tyre", "layout", "command")
    rows = [r for r in (json.loads(path.read_text()) if path.is_file() else [])
            if [r[k] for k in key] != [result[k] for k in key]]
    rows = sorted([*rows, result], key=lambda r: (r["tyre"], r["layout"], r["command"]))
    write_atomic(path, json.dumps(rows, indent=1) + "\n")
    lines = ["# Reproduction of the shipped drivers", "",
             "Written by `python -m eval.reproduce RUN --out results`: a run of the one command (RUN, e.g. made on a "
             "fresh clone in a fresh venv) against the shipped default driver of its cell. Same weights: sha256 of "
             "`policy.pt`. Seed spread: min .. max gap of the cell's finished runs in the seed table "
             "(`results/seeds.json`) at the run's ES budget; seed-table run: the gap that table recorded for the same "
             "command (a run of another seed than the shipped one is set against its own row). Gaps as the "
             "pipeline's nominal evaluation recorded them (`meta.json`).", "",
             "| cell | command | commit (run / shipped) | packages (run / shipped) | ES iterations | CPU-min (run / "
             "shipped) | weights | gap run [%] | gap shipped [%] | seed-table run [%] | seed spread [%] | verdict |",
             "|---|---|---|---|---:|---|---|---:|---:|---:|---|---|"]
    for r in rows:
        seed_run = r.get("seed_run_gap_pct")  # None: no such row (or a row written before it was recorded), or DNF
        seed_run_text = _number(seed_run) if r.get("seed_run_recorded", seed_run is not None) else "-"
        spread = "-" if r["spread"] is None else f"{_number(r['spread'][0])} .. {_number(r['spread'][1])}"
        minutes = " / ".join("-" if v is None else f"{v / 60:.1f}"
                             for v in (r["cpu_seconds"], r["shipped_cpu_seconds"]))
        packages = ("not recorded for the shipped driver" if not r["shipped_packages_recorded"] else
                    "; ".join(f"{k} {a or 'not installed'} / {b or 'not installed'}"
                              for k, (a, b) in r["other_packages"].items()) or "the same")
        lines.append(f"| {r['tyre']}-{r['layout']} | `{r['command']}` | {str(r['git_commit'])[:7]} / "
                     f"{str(r['shipped_git_commit'])[:7]} | {packages} | {r['es_iterations']} | {minutes} | "
                     f"{'same' if r['same_weights'] else 'different'} | {_number(r['gap_pct'])} | "
                     f"{_number(r['shipped_gap_pct'])} | {seed_run_text} | {spread} | {r['verdict']} |")
    write_atomic(Path(out) / f"{TABLE}.md", "\n".join(lines) + "\n")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m eval.reproduce", description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a finished run folder of `python train.py` (e.g. runs/tyre4_awd)")
    parser.add_argument("--seeds", type=Path, default=RESULTS / "seeds.json",
                        help="the seed table's rows (default: %(default)s)")
    parser.add_argument("--out", type=Path, default=None,
                        help=f"also record the comparison in OUT/{TABLE}.{{json,md}} (e.g. results)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    run_driver = args.run / DRIVER
    tyre, layout = _cell(_meta(run_driver), run_driver)
    rows = json.loads(args.seeds.read_text()) if args.seeds.is_file() else []
    result = compare(run_driver, agents.model_folder(tyre, layout), rows)
    print(report(result))
    if args.out is not None:
        write_tables(result, args.out)
    return VERDICTS[result["verdict"]]


if __name__ == "__main__":
    sys.exit(main())
