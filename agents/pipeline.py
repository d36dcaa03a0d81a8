"""The whole training pipeline of one cell, from scratch to a robust driver: what ``python train.py`` runs.

Stages, each in its own sub-folder of the run folder (``runs/tyre<T>_<layout>`` by default):

1. ``sac/``: SAC (stable-baselines3) from random weights on the batched env (:func:`agents.training.train`,
   hyperparameters in ``agents/sac.toml``). It learns to drive the U-turn at all; its actors settle 10-50 % above
   the optimum. Its best evaluated actor is the SAC-stage driver (variant ``sac``). ES cannot start from an actor
   that never finishes (every candidate crashes, the fitness barely ranks them), so while the kept actor does not
   finish every evaluation run at the end of the budget (``timesteps``), SAC trains on, ``extend_steps`` at a time,
   up to ``max_timesteps`` (twice ``timesteps`` by default). Measured: dirt RWD seed 2 had not finished once after
   80k steps, and its ES then stayed at 0 % finished.
2. ``es/``: evolution strategies on that actor's weights (:func:`agents.finetune.finetune`, :class:`ESConfig`),
   fitness = manoeuvre time over randomised starts that include model errors, wide starts and sensor noise drawn
   from :data:`agents.finetune.TRAINING_ENVELOPE`. Its kept actor is the default driver (variant ``sac-es``).

``driver/`` then holds the final driver with ``meta.json`` (command, budget, CPU and wall seconds per stage, env
steps and episodes, git commit, thread settings). ``pipeline.json`` records each finished stage. A killed run
continues with ``--resume`` at the stage and checkpoint it reached; a finished one says so.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from uturn_env.files import write_atomic

from .config import TrainConfig
from .finetune import CHECKPOINT, ESConfig

STAGES = ("sac", "es")
DRIVER = "driver"
STATE = "pipeline.json"


def run_name(tyre: int, layout: str, seed: int = 0) -> str:
    """The default run folder name of a cell (and seed)."""
    from uturn_env.paper import cell_name

    return cell_name(tyre, layout) + (f"_seed{seed}" if seed else "")


def command_line(tyre: int, layout: str, seed: int = 0) -> str:
    """The one command that makes a shipped driver."""
    return f"python train.py --tyre {tyre} --layout {layout}" + (f" --seed {seed}" if seed else "")


def git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                             cwd=Path(__file__).resolve().parent)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, timeout=10, cwd=Path(__file__).resolve().parent)
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    return out.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def thread_settings(torch_threads: int) -> dict[str, Any]:
    return {"torch_threads": torch_threads, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
            "MKL_NUM_THREADS": os.environ.get("MKL_NUM_THREADS"), "cpu_count": os.cpu_count(),
            "machine": platform.machine(), "python": platform.python_version()}


def _read_state(run_dir: Path) -> dict[str, Any]:
    path = run_dir / STATE
    return json.loads(path.read_text()) if path.exists() else {"stages": {}}


def run(sac: TrainConfig, es: ESConfig, run_dir: Path, *, stages: tuple[str, ...] = STAGES,
        source: str | None = None, resume: bool = False, progress: bool = True, log: Any = print) -> dict[str, Any]:
    """Run (or resume) the pipeline in ``run_dir``; returns ``pipeline.json``'s content. ``stages`` picks stages
    (``("es",)`` with ``source`` fine-tunes a given driver folder). See the module docstring."""
    from .training import format_result, train

    run_dir = Path(run_dir)
    unknown = [s for s in stages if s not in STAGES]
    if unknown or not stages:
        raise ValueError(f"unknown stage(s) {unknown or stages!r}: allowed are {', '.join(STAGES)}")
    if "es" in stages and "sac" not in stages and source is None:
        raise ValueError("the ES stage alone needs a driver to start from (--from a driver folder)")
    if not resume and run_dir.exists() and any(run_dir.iterdir()):
        raise FileExistsError(f"{run_dir} already holds a run; pass --resume to continue it or another --out")
    if resume and not run_dir.exists():
        raise FileNotFoundError(f"--resume: {run_dir} does not exist; start without --resume")
    run_dir.mkdir(parents=True, exist_ok=True)
    state = _read_state(run_dir)
    state.update(tyre=sac.tyre, layout=sac.layout, seed=sac.seed, stages_requested=list(stages),
                 command=command_line(sac.tyre, sac.layout, sac.seed) if stages == STAGES and source is None
                 else None)
    write_atomic(run_dir / STATE, json.dumps(state, indent=2))

    if "sac" in stages:
        folder = run_dir / "sac"
        done = state["stages"].get("sac")
        if sac_stage_done(done, sac):
            log(f"stage sac: already done ({done['env_steps']} steps, {format_result(done['best'])})")
        else:
            again = resume and (folder / "checkpoints" / "model.zip").exists()
            if resume and not again and folder.exists():
                shutil.rmtree(folder)  # killed before its first checkpoint: nothing to keep
            previous_wall = (done or {}).get("wall_seconds", 0.0) if again else 0.0
            if state["stages"].pop("es", None) is not None or (run_dir / "es").exists():
                shutil.rmtree(run_dir / "es", ignore_errors=True)  # it fine-tuned an earlier SAC actor
                log("stage sac: the SAC stage goes on, so the ES stage that started from its earlier actor is redone")
            target = sac.timesteps
            while done and again and target < min(done.get("env_steps", 0), sac.timestep_cap):
                target = min(target + sac.extend_steps, sac.timestep_cap)  # a killed extension goes on
            while True:
                started = time.time()
                log(f"stage sac: {'resuming' if again else 'training'} SAC for {target} steps -> {folder}")
                summary = train(replace(sac, timesteps=target), folder, resume=again, progress_bar=progress)
                previous_wall += time.time() - started
                state["stages"]["sac"] = done = {**summary, "wall_seconds": round(previous_wall, 1),
                                                 "config": asdict(sac)}
                write_atomic(run_dir / STATE, json.dumps(state, indent=2, default=float))
                if sac_stage_done(done, sac):
                    break
                target, again = min(target + sac.extend_steps, sac.timestep_cap), True
                log(f"stage sac: the kept actor does not finish every evaluation run; training on to {target} steps")
            log(f"stage sac: kept {format_result(summary['best'] or summary['final'])}")
        source = str(folder / "best")

    if "es" in stages:
        from .finetune import finetune

        folder = run_dir / "es"
        done = state["stages"].get("es")
        if done and done.get("iterations", 0) >= es.iterations:
            log(f"stage es: already done ({done['iterations']} iterations, {format_result(done['best'])})")
        else:
            started = time.time()
            again = resume and (folder / CHECKPOINT).exists()
            if resume and not again and folder.exists():
                shutil.rmtree(folder)
            log(f"stage es: {'resuming' if again else 'fine-tuning'} {source} for {es.iterations} ES iterations "
                f"-> {folder}")
            bar = _EsBar(es.iterations) if progress else None
            best = finetune(sac.tyre, sac.layout, folder, source=source, config=es, resume=again,
                            log=bar.write if bar else log, progress=bar)
            if bar:
                bar.close()
            stats = _es_stats(folder)
            state["stages"]["es"] = {**stats, "best": best, "source": source, "config": asdict(es),
                                     "wall_seconds": round(stats.get("wall_seconds") or time.time() - started, 1)}
            write_atomic(run_dir / STATE, json.dumps(state, indent=2, default=float))
            log(f"stage es: kept {format_result(best)} (iteration {best.get('iteration')})")
        _write_driver(run_dir, state, sac)
    return state


def driver_failed(meta: dict[str, Any]) -> str | None:
    """How the driver of a finished run (its ``meta.json``) ends its nominal run when that is not a finish (the run
    failed: not shipped), else None."""
    termination = (meta.get("result") or {}).get("termination")
    return None if termination == "finished" else str(termination)


def sac_stage_done(done: dict[str, Any] | None, sac: TrainConfig) -> bool:
    """Whether the SAC stage is over: its budget reached and its kept actor finishing every evaluation run, or its
    extended budget (``TrainConfig.timestep_cap``) reached (an actor that never finishes goes on to ES regardless)."""
    if not done:
        return False
    steps = done.get("env_steps", 0)
    best = done.get("best") or {}
    return steps >= sac.timestep_cap or (steps >= sac.timesteps and best.get("finish_rate", 0.0) >= 1.0)


def _es_stats(folder: Path) -> dict[str, Any]:
    import numpy as np

    with np.load(folder / CHECKPOINT) as data:
        return {"iterations": int(data["iteration"]), "cpu_seconds": float(data["cpu"]),
                "wall_seconds": float(data["wall"]), "env_steps": int(data["env_steps"]),
                "episodes": int(data["episodes"])}


def _write_driver(run_dir: Path, state: dict[str, Any], sac: TrainConfig) -> None:
    """``driver/``: the kept ES actor with ``meta.json`` (what ``agents.export`` ships)."""
    es_best = run_dir / "es" / "best"
    target = run_dir / DRIVER
    target.mkdir(parents=True, exist_ok=True)
    for name in ("policy.pt", "config.json", "result.json"):
        shutil.copyfile(es_best / name, target / name)
    stages = state["stages"]
    meta = {
        "command": state.get("command"),
        "from_scratch": "sac" in stages and state.get("command") is not None,
        "variant": "sac-es",
        "uses_ocp_data": False,
        "seed": sac.seed,
        "cpu_seconds": round(sum(s.get("cpu_seconds", 0.0) for s in stages.values()), 1),
        "wall_seconds": round(sum(s.get("wall_seconds", 0.0) for s in stages.values()), 1),
        "stages": {name: {k: stage.get(k) for k in ("env_steps", "episodes", "cpu_seconds", "wall_seconds",
                                                     "iterations")}
                   for name, stage in stages.items()},
        "result": stages["es"]["best"],
        "sac_result": (stages.get("sac") or {}).get("best"),
        "git_commit": git_commit(),
        "threads": thread_settings(sac.threads),
    }
    write_atomic(target / "meta.json", json.dumps(meta, indent=2, default=float))
    state["driver"] = meta
    write_atomic(run_dir / STATE, json.dumps(state, indent=2, default=float))


class _EsBar:
    """A tqdm bar over the ES iterations with the last evaluation's gap (``DNF (...)`` when it did not finish)."""

    def __init__(self, total: int) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=total, desc="es", unit="it", dynamic_ncols=True)
        self.bar.set_postfix_str("no evaluation yet")

    def __call__(self, iteration: int, total: int, result: dict[str, Any] | None) -> None:
        from .training import format_result

        if self.bar.n == 0 and iteration > 1:
            self.bar.n = iteration - 1
        self.bar.update(iteration - self.bar.n)
        if result is not None:
            self.bar.set_postfix_str(f"{format_result(result)} finish {100 * result['finish_rate']:.0f} %")

    def write(self, text: str) -> None:
        self.bar.write(text)

    def close(self) -> None:
        self.bar.close()
