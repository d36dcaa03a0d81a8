"""``python train.py``: train a driver for one cell of the U-turn benchmark, from scratch (SAC, then robust ES).

    python train.py --tyre 4 --layout awd                 # the whole pipeline -> runs/tyre4_awd/driver
    python train.py --tyre 4 --layout awd --candidates 1  # one candidate run instead of screening two
    python train.py --tyre 4 --layout awd --resume        # continue after a kill, at whatever stage it reached
    python train.py --tyre 4 --layout awd --seed 3        # another seed -> runs/tyre4_awd_seed3
    python train.py --tyre 4 --layout awd --stage sac     # the SAC stage only
    python train.py --tyre 4 --layout awd --stage es --from agents/models/tyre4_awd   # ES on a given driver
    python train.py --tyre 4 --layout awd --es-iterations 1200 --adapt    # plain ES, then the adapt stage
    python train.py --tyre 4 --layout awd --stage adapt --from runs/x/es/last          # the adapt stage alone
    python -m agents.export runs/tyre4_awd                # ship it into agents/models/

``train.py`` at the top of the repository calls :func:`main`. Stages and folders: see ``agents/pipeline.py``.
Every field of the SAC configuration (``agents.config.TrainConfig``), of the ES configuration
(``agents.finetune.ESConfig``, prefixed ``--es-``) and of the adapt stage (``agents.adaptive.AdaptConfig``, prefixed
``--adapt-``) is a flag, generated from the dataclasses; ``agents/recipes.toml`` changes some defaults per cell, and
says which cells append the adapt stage (``--adapt`` / ``--no-adapt`` decide otherwise).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import MISSING, fields
from pathlib import Path
from typing import Any

FIXED = {"tyre", "layout"}  # own flags with help text
ES_SKIP = {"envelope"}  # not a command-line value


def _flag_type(default: Any, annotation: Any = None) -> dict[str, Any]:
    if default is None and str(annotation).startswith("int"):  # an optional integer (e.g. max_timesteps)
        return {"type": int}
    if isinstance(default, bool):
        return {"action": argparse.BooleanOptionalAction}
    if isinstance(default, int):
        return {"type": int}
    if isinstance(default, float):
        return {"type": float}
    if isinstance(default, list):
        return {"type": int, "nargs": "+"}
    return {"type": str}


def _default(f: Any) -> Any:
    return f.default_factory() if f.default is MISSING else f.default


def _overridden_fields() -> dict[str, list[str]]:
    """``<table>_<field>`` (table sac, es or adapt) -> ``"<cell> <value>"`` for each cell whose block in
    agents/recipes.toml sets it; ``adapt`` -> the cells whose pipeline appends the adapt stage."""
    from .config import read_recipes

    out: dict[str, list[str]] = {}
    for cell, tables in read_recipes().items():
        for table, values in tables.items():
            for name, value in (values or {}).items():
                out.setdefault(f"{table}_{name}", []).append(f"{cell} {value!r}")
        if tables["adapt"] is not None:
            out.setdefault("adapt", []).append(cell)
    return out


def _help(default: Any, cells: list[str] | None, extra: str = "") -> str:
    where = f"; agents/recipes.toml: {', '.join(cells)}" if cells else ""
    return f"(default {default!r}{extra}{where})"


def build_parser() -> argparse.ArgumentParser:
    from .adaptive import AdaptConfig
    from .config import TrainConfig
    from .finetune import ESConfig
    from .pipeline import STAGES, Selection

    p = argparse.ArgumentParser(prog="python train.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tyre", type=int, default=4, help="road surface: 1 dry, 2 wet, 3 dirt, 4 gravel (default 4)")
    p.add_argument("--layout", default="awd", help="drivetrain: fwd, rwd or awd (default awd)")
    p.add_argument("--stage", default="all", choices=("all", *STAGES), help="which stage(s) to run (default all)")
    overridden = _overridden_fields()
    cells_adapting = overridden.get("adapt")
    p.add_argument("--adapt", action=argparse.BooleanOptionalAction, default=None,
                   help="append the adapt stage (agents.adaptive) to the whole pipeline, or not (--no-adapt); "
                        "default: the cell's recipe (agents/recipes.toml: "
                        f"{', '.join(cells_adapting) if cells_adapting else 'no cell'} appends it)")
    p.add_argument("--from", dest="source", help="with --stage es or adapt: the driver folder to start from")
    p.add_argument("--out", type=Path, help="run folder (default runs/tyre<T>_<layout>[_seed<S>])")
    p.add_argument("--resume", action="store_true", help="continue the run in --out after an interruption")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (for logs)")
    pick = p.add_argument_group("candidates (agents.pipeline.Selection)")
    for f in fields(Selection):
        pick.add_argument(f"--{f.name.replace('_', '-')}", dest=f"pick_{f.name}", default=None,
                          help=f"(default {_default(f)!r})", **_flag_type(_default(f)))
    sac = p.add_argument_group("SAC stage (agents.config.TrainConfig; per-cell overrides: agents/recipes.toml)")
    for f in fields(TrainConfig):
        if f.name not in FIXED:
            sac.add_argument(f"--{f.name.replace('_', '-')}", dest=f"sac_{f.name}", default=None,
                             help=_help(_default(f), overridden.get(f"sac_{f.name}")),
                             **_flag_type(_default(f), f.type))
    for title, prefix, kind in (("ES stage (agents.finetune.ESConfig)", "es", ESConfig),
                                ("adapt stage (agents.adaptive.AdaptConfig)", "adapt", AdaptConfig)):
        group = p.add_argument_group(title)
        for f in fields(kind):
            if f.name not in ES_SKIP:
                group.add_argument(f"--{prefix}-{f.name.replace('_', '-')}", dest=f"{prefix}_{f.name}", default=None,
                                   help=_help(_default(f), overridden.get(f"{prefix}_{f.name}"),
                                              ", the run seed" if f.name == "seed" else ""),
                                   **_flag_type(_default(f)))
    return p


def parse(argv: list[str] | None = None) -> tuple[argparse.Namespace, Any, Any, Any, Any]:
    """Command line -> (arguments, SAC TrainConfig, ESConfig, Selection, AdaptConfig) of the cell's recipe
    (:func:`agents.pipeline.recipe`; ``arguments.adapt``: whether the whole pipeline appends the adapt stage);
    exits with status 2 and a clear message on bad values."""
    from .pipeline import Selection, recipe

    parser = build_parser()
    args = parser.parse_args(argv)
    values = vars(args)

    def given(prefix: str) -> dict[str, Any]:
        return {k[len(prefix):]: v for k, v in values.items() if k.startswith(prefix) and v is not None}

    try:
        sac_values = given("sac_")
        seed = sac_values.pop("seed", 0)
        sac, es, adapt, adapting = recipe(args.tyre, args.layout, seed, sac_values, given("es_"), given("adapt_"),
                                          with_adapt=args.adapt)
        selection = Selection(**{k[5:]: v for k, v in values.items() if k.startswith("pick_") and v is not None})
        whole = args.stage == "all" and args.source is None
        if args.adapt is not None and not whole:
            raise ValueError("--adapt / --no-adapt choose the stages of the whole pipeline (no --stage, no --from); "
                             "the adapt stage alone is --stage adapt --from DRIVER")
        selection.check(es if whole else None)
        if not whole and selection.candidates != 1 and args.pick_candidates is not None:
            raise ValueError(f"--candidates {selection.candidates} needs the whole pipeline (no --stage, no --from); "
                             "a stage run is one candidate")
    except (ValueError, TypeError) as err:
        parser.error(str(err))  # exit status 2
    args.adapt = adapting
    return args, sac, es, selection, adapt


def main(argv: list[str] | None = None) -> int:
    from .pipeline import DEFAULT_STAGES, STAGES, driver_failed, run, run_name

    args, sac, es, selection, adapt = parse(argv)
    stages = (STAGES if args.adapt else DEFAULT_STAGES) if args.stage == "all" else (args.stage,)
    out = args.out or Path("runs") / run_name(sac.tyre, sac.layout, sac.seed)
    try:
        state = run(sac, es, out, stages=stages, source=args.source, resume=args.resume,
                    progress=not args.no_progress, selection=selection, adapt=adapt)
    except (FileExistsError, FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    driver = state.get("driver")
    if driver and driver_failed(driver):
        print(f"done, but this run failed: its driver in {out / 'driver'} does not finish the nominal run "
              f"({driver_failed(driver)}) after {driver['cpu_seconds'] / 60:.1f} CPU-min; try another --seed")
    elif driver:
        print(f"done: driver in {out / 'driver'} ({driver['cpu_seconds'] / 60:.1f} CPU-min); "
              f"ship it with: python -m agents.export {out}")
    else:
        print(f"done: {', '.join(stages)} in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
