"""Ship a finished pipeline run as the pre-trained drivers of its cell: ``python -m agents.export runs/tyre4_awd``.

Copies what inference needs (the weights: policy.pt or adaptive.npz; config.json, result.json) and the provenance
(meta.json with the command, CPU and wall seconds per stage, env steps, episodes, git commit, thread settings,
package versions; the learning curves: ``es.csv`` and, from the adapt stage, ``privileged.jsonl``,
``student.jsonl``) of

* the final driver (``<run>/driver``: the ES stage's kept actor, or with ``--adapt`` the adapt stage's
  student) to ``agents/models/sac-es/tyre<T>_<layout>/``: the
  default driver of ``agents.load``;
* the SAC stage's kept actor of the same run (``<run>/sac/best``; of a run of several candidates, the kept one's
  ``<run>/seed<k>/sac/best``) to ``agents/models/tyre<T>_<layout>/`` (variant ``sac``).

Only runs made by the one command (``python train.py --tyre T --layout L [--seed S]``, all stages, from scratch)
are shipped; a stage-only run or one started from a given driver is refused.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path
from typing import Any

from uturn_env.files import write_atomic

from . import model_folder, weights_file
from .pipeline import ADAPT, DRIVER, STATE, driver_failed, kept_folder


def export(run_dir: Path, models: Path | None = None) -> list[Path]:
    """Ship one run (see the module docstring); returns the two folders written."""
    run_dir = Path(run_dir)
    state_file = run_dir / STATE
    if not state_file.exists():
        raise FileNotFoundError(f"{run_dir} is not a pipeline run (no {STATE}); train it with python train.py")
    state: dict[str, Any] = json.loads(state_file.read_text())
    meta = state.get("driver")
    if meta is None:
        raise ValueError(f"{run_dir} has not finished (no {DRIVER}/); continue it with python train.py ... --resume")
    if not meta.get("from_scratch") or not meta.get("command"):
        raise ValueError(f"{run_dir} was not made by the one command from scratch (stages "
                         f"{state.get('stages_requested')}); only such runs are shipped")
    failure = driver_failed(meta)
    if failure:
        raise ValueError(f"{run_dir}: its driver does not finish the nominal run ({failure}); a run that failed is "
                         "not shipped")
    tyre, layout = int(state["tyre"]), str(state["layout"])
    made_in = kept_folder(run_dir, state)  # the kept candidate's stages
    written = []
    for variant, source, histories, extra in (
            ("sac-es", run_dir / DRIVER, [made_in / "es" / "es.csv", made_in / ADAPT / "privileged.jsonl",
                                          made_in / ADAPT / "student.jsonl"], {}),
            ("sac", made_in / "sac" / "best", [made_in / "sac" / "eval.csv"],
             {"variant": "sac", "stage": "sac", "result": meta.get("sac_result"),
              "note": "the SAC-stage actor of the same run; the sac-es driver is this actor after the ES stage"})):
        target = model_folder(tyre, layout, variant, models)
        if target.exists():
            shutil.rmtree(target)
        target.mkdir(parents=True)
        for name in (weights_file(source).name, "config.json", "result.json"):
            shutil.copyfile(source / name, target / name)
        for history in histories:
            if history.exists():
                shutil.copyfile(history, target / history.name)
        write_atomic(target / "meta.json", json.dumps({**meta, **extra}, indent=2, default=float))
        written.append(target)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agents.export", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="finished pipeline run folders (runs/tyre<T>_<layout>)")
    parser.add_argument("--models", type=Path, help="models folder to write into (default: agents/models/)")
    args = parser.parse_args(argv)
    for run in args.runs:
        try:
            for target in export(run, args.models):
                print(f"{run} -> {target}")
        except (FileNotFoundError, ValueError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
