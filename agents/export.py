"""Ship a trained run as a pre-trained driver: ``python -m agents.export runs/tyre4_awd [--which best]``.

Copies what inference needs into ``models/tyre<T>_<layout>/``: the policy weights (policy.pt), the resolved config
(config.json), the deterministic evaluation the policy was kept for (result.json), the learning curve (eval.csv)
and meta.json with the exact command, budget and provenance.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
from pathlib import Path

from . import MODELS
from .config import load_config, repo_relative, write_atomic


def run_variant(run_dir: Path, which: str = "best") -> str:
    """The driver family a run belongs to: "sac-es" for an ES fine-tuning (agents.finetune), else its config's."""
    if (Path(run_dir) / "finetune.json").exists():
        return "sac-es"
    return load_config(Path(run_dir) / which / "config.json").variant


def export_finetuned(run_dir: Path, models: Path = MODELS) -> Path:
    """Ship an ES fine-tuning run (agents.finetune) to models/sac-es/tyre<T>_<layout>/."""
    from .finetune import wall_seconds

    settings = json.loads((run_dir / "finetune.json").read_text())
    source = run_dir / "best"
    config = load_config(source / "config.json")
    result = json.loads((source / "result.json").read_text())
    target = models / "sac-es" / f"tyre{config.tyre}_{config.layout}"
    target.mkdir(parents=True, exist_ok=True)
    for name in ("policy.pt", "config.json", "result.json"):
        shutil.copyfile(source / name, target / name)
    shutil.copyfile(run_dir / "es.csv", target / "es.csv")
    source_meta_file = Path(settings["source"]) / "meta.json"
    source_meta = json.loads(source_meta_file.read_text()) if source_meta_file.exists() else {}
    started_from = repo_relative(Path(settings["source"]))
    command = (f"python -m agents.finetune --tyre {config.tyre} --layout {config.layout} --from {started_from} "
               f"--iterations {settings['iterations']} --population {settings['population']} "
               f"--starts {settings['starts']} --sigma {settings['sigma']:g} --lr {settings['lr']:g} "
               f"--eval-every {settings['eval_every']} --seed {settings['seed']}")
    if settings.get("model_spread"):
        command += f" --model-spread {settings['model_spread']:g}"
    history = list(csv.DictReader((run_dir / "es.csv").open()))
    meta = {
        "command": command,
        "budget_iterations": settings["iterations"],
        "kept_at_iteration": result.get("iteration"),
        "episodes_per_iteration": settings["population"] * settings["starts"],
        "wall_seconds": wall_seconds(history),
        "variant": "sac-es",
        "uses_ocp_data": False,
        "started_from": str(started_from),
        "started_from_command": source_meta.get("command"),
        "machine": "2-core CPU, two fine-tunings in parallel",
    }
    write_atomic(target / "meta.json", json.dumps(meta, indent=2))
    return target


def export(run_dir: Path, which: str = "best", models: Path = MODELS) -> Path:
    run_dir = Path(run_dir)
    if (run_dir / "finetune.json").exists():
        return export_finetuned(run_dir, models)
    source = run_dir / which
    if not (source / "policy.pt").exists():
        raise FileNotFoundError(f"no {which}/policy.pt in {run_dir}")
    config = load_config(source / "config.json")
    history = list(csv.DictReader((run_dir / "eval.csv").open())) if (run_dir / "eval.csv").exists() else []
    state = json.loads((run_dir / "checkpoints" / "state.json").read_text())
    base = models if config.variant == "sac" else models / config.variant
    target = base / f"tyre{config.tyre}_{config.layout}"
    target.mkdir(parents=True, exist_ok=True)
    for name in ("policy.pt", "config.json", "result.json"):
        shutil.copyfile(source / name, target / name)
    if history:
        shutil.copyfile(run_dir / "eval.csv", target / "eval.csv")
    command = (f"python train.py --tyre {config.tyre} --layout {config.layout} --seed {config.seed} "
               f"--timesteps {config.timesteps} --n-envs {config.n_envs} --gradient-steps {config.gradient_steps} "
               f"--target-entropy {config.target_entropy:g}")
    if config.learning_rate != 7e-4:
        command += f" --learning-rate {config.learning_rate:g}"
    if config.learning_starts != 2000:
        command += f" --learning-starts {config.learning_starts}"
    if config.eval_freq != 5000:
        command += f" --eval-freq {config.eval_freq}"
    if config.start_distance_noise:
        command += f" --start-spread {config.start_distance_noise:g} --start-speed-noise {config.start_speed_noise:g}"
    if config.demo_episodes:
        command += (f" --demo-episodes {config.demo_episodes} --demo-noise {config.demo_action_noise:g}"
                    f" --bc-steps {config.bc_steps}")
    if config.init_from:
        command += f" --init-from {config.init_from}"
    meta = {
        "command": command,
        "trained_timesteps": state["timesteps"],
        "budget_timesteps": config.timesteps,
        "kept": which,
        "kept_at_timesteps": json.loads((source / "result.json").read_text()).get("timesteps"),
        "wall_seconds": float(history[-1]["wall_s"]) if history else None,
        "init_from": config.init_from,
        "variant": config.variant,
        "uses_ocp_data": bool(config.demo_episodes),
        "machine": "2-core CPU, torch threads 1, two trainings in parallel",
    }
    write_atomic(target / "meta.json", json.dumps(meta, indent=2))
    return target


def pick_per_cell(runs: list[Path], which: str = "best") -> list[Path]:
    """Of several runs per cell and variant, the one whose kept policy evaluated best (finish rate first, then
    time)."""
    from .training import score

    best: dict[tuple[str, int, str], tuple[float, Path]] = {}
    for run in runs:
        result_file = Path(run) / which / "result.json"
        if not result_file.exists():
            continue
        config = load_config(Path(run) / which / "config.json")
        value = score(json.loads(result_file.read_text()))
        key = (run_variant(Path(run), which), config.tyre, config.layout)
        if key not in best or value > best[key][0]:
            best[key] = (value, Path(run))
    return [run for _, run in sorted(best.values(), key=lambda item: str(item[1]))]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="run folders (runs/<name>)")
    parser.add_argument("--which", default="best", choices=("best", "final"), help="which policy to ship")
    parser.add_argument("--pick", action="store_true", help="ship only the best run of each cell among the given ones")
    args = parser.parse_args(argv)
    runs = pick_per_cell(args.runs, args.which) if args.pick else args.runs
    for run in runs:
        try:
            print(f"{run} -> {export(run, args.which)}")
        except (FileNotFoundError, ValueError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
