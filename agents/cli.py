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
Every field of the SAC configuration (``agents.config.TrainConfig``, whose defaults ``agents/sac.toml`` overrides
for some cells), of the ES configuration (``agents.finetune.ESConfig``, prefixed ``--es-``) and of the adapt stage
(``agents.adaptive.AdaptConfig``, prefixed ``--adapt-``) is a flag, generated from the dataclasses.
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
    """TrainConfig field -> ``"<cell> <value>"`` for each cell whose block in agents/sac.toml sets it."""
    from .config import read_cell_overrides

    out: dict[str, list[str]] = {}
    for cell, values in read_cell_overrides().items():
        for name, value in values.items():
            out.setdefault(name, []).append(f"{cell} {value!r}")
    return out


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
    p.add_argument("--adapt", action="store_true",
                   help="append the adapt stage (agents.adaptive) to the whole pipeline; measured with "
                        "--es-iterations 1200 (the ES stage's plain phase), see agents/pipeline.py")
    p.add_argument("--from", dest="source", help="with --stage es or adapt: the driver folder to start from")
    p.add_argument("--out", type=Path, help="run folder (default runs/tyre<T>_<layout>[_seed<S>])")
    p.add_argument("--resume", action="store_true", help="continue the run in --out after an interruption")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (for logs)")
    pick = p.add_argument_group("candidates (agents.pipeline.Selection)")
    for f in fields(Selection):
        pick.add_argument(f"--{f.name.replace('_', '-')}", dest=f"pick_{f.name}", default=None,
                          help=f"(default {_default(f)!r})", **_flag_type(_default(f)))
    overridden = _overridden_fields()
    sac = p.add_argument_group("SAC stage (agents.config.TrainConfig; per-cell overrides: agents/sac.toml)")
    for f in fields(TrainConfig):
        if f.name not in FIXED:
            cells = overridden.get(f.name)
            where = f"; agents/sac.toml: {', '.join(cells)}" if cells else ""
            sac.add_argument(f"--{f.name.replace('_', '-')}", dest=f"sac_{f.name}", default=None,
                             help=f"(default {_default(f)!r}{where})", **_flag_type(_default(f), f.type))
    es = p.add_argument_group("ES stage (agents.finetune.ESConfig)")
    for f in fields(ESConfig):
        if f.name not in ES_SKIP:
            es.add_argument(f"--es-{f.name.replace('_', '-')}", dest=f"es_{f.name}", default=None,
                            help=f"(default {_default(f)!r}{', the run seed' if f.name == 'seed' else ''})",
                            **_flag_type(_default(f)))
    adapt = p.add_argument_group("adapt stage (agents.adaptive.AdaptConfig)")
    for f in fields(AdaptConfig):
        adapt.add_argument(f"--adapt-{f.name.replace('_', '-')}", dest=f"adapt_{f.name}", default=None,
                           help=f"(default {_default(f)!r}{', the run seed' if f.name == 'seed' else ''})",
                           **_flag_type(_default(f)))
    return p


def parse(argv: list[str] | None = None) -> tuple[argparse.Namespace, Any, Any, Any, Any]:
    """Command line -> (arguments, SAC TrainConfig, ESConfig, Selection, AdaptConfig); exits with status 2 and a
    clear message on bad values."""
    from .adaptive import AdaptConfig
    from .config import resolve
    from .finetune import ESConfig
    from .pipeline import Selection

    parser = build_parser()
    args = parser.parse_args(argv)
    values = vars(args)
    try:
        sac = resolve(args.tyre, args.layout, {k[4:]: v for k, v in values.items() if k.startswith("sac_")})
        es_values = {k[3:]: v for k, v in values.items() if k.startswith("es_") and v is not None}
        es = ESConfig(**{"seed": sac.seed, **es_values})
        es.check()
        adapt = AdaptConfig(**{"seed": sac.seed, **{k[6:]: v for k, v in values.items()
                                                   if k.startswith("adapt_") and v is not None}})
        adapt.check()
        selection = Selection(**{k[5:]: v for k, v in values.items() if k.startswith("pick_") and v is not None})
        whole = args.stage == "all" and args.source is None
        if args.adapt and not whole:
            raise ValueError("--adapt appends the adapt stage to the whole pipeline (no --stage, no --from); "
                             "the adapt stage alone is --stage adapt --from DRIVER")
        selection.check(es if whole else None)
        if not whole and selection.candidates != 1 and args.pick_candidates is not None:
            raise ValueError(f"--candidates {selection.candidates} needs the whole pipeline (no --stage, no --from); "
                             "a stage run is one candidate")
    except (ValueError, TypeError) as err:
        parser.error(str(err))  # exit status 2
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
