"""The whole training pipeline of one cell, from scratch to a robust driver: what ``python train.py`` runs.

Stages, each in its own sub-folder of the run folder (``runs/tyre<T>_<layout>`` by default):

1. ``sac/``: SAC (stable-baselines3) from random weights on the batched env (:func:`agents.training.train`,
   hyperparameters: :class:`TrainConfig` and the cell's block of ``agents/recipes.toml``). It learns to drive
   the U-turn at all; its actors settle tens of per cent above the optimum (``results/training.md``, "after
   SAC"). Its best evaluated actor is the SAC-stage
   driver (variant ``sac``). ES cannot start from an actor that never finishes (every candidate crashes, the
   fitness barely ranks them), so while the kept actor does not finish every evaluation run at the end of the
   budget (``timesteps``), SAC trains on, ``extend_steps`` at a time, up to ``max_timesteps`` (twice ``timesteps``
   by default). Measured: dirt RWD seed 2 had not finished once after
   80k steps, and its ES then stayed at 0 % finished.
2. ``es/``: evolution strategies on that actor's weights (:func:`agents.finetune.finetune`, :class:`ESConfig`),
   fitness = manoeuvre time over randomised starts that include model errors, wide starts and sensor noise drawn
   from :data:`agents.finetune.TRAINING_ENVELOPE` after its plain phase (``ESConfig.perturbed_weight`` weighs them
   against the nominal start). Its kept actor is the default driver (variant ``sac-es``); its last weights are
   ``es/last/``.
3. ``adapt/``, where the cell's recipe appends it (an ``.adapt`` table in ``agents/recipes.toml``, :func:`recipe`)
   or with ``--adapt`` (``stages`` :data:`STAGES`): the adaptive stages of :mod:`agents.adaptive`
   (:class:`AdaptConfig`) from the ES stage's last weights: the robust ES with the car's model errors as extra
   actor inputs (privileged), an estimator of those errors from the observations, and the robust ES again with
   the estimate in the loop (student); its student is then the driver (an :class:`agents.adaptive.AdaptiveDriver`,
   ``adaptive.npz``). Meant after the ES stage's plain phase alone (``--es-iterations 1200 --adapt``: the adapt
   stage's ES is robust). Not the default: measured on three cells from scratch it came nearer the optimum than
   the default recipe in one (gravel AWD), not in the other two, and two of the three runs took more CPU time than
   the 60-minute budget (README, training section).

``driver/`` then holds the final driver with ``meta.json`` (command, budget, CPU and wall seconds per stage, env
steps and episodes, git commit, thread settings, package versions). ``pipeline.json`` records each finished stage.
A killed run continues with ``--resume`` at the stage and checkpoint it reached; a finished one says so.

**Candidates** (:class:`Selection`): the same recipe lands far apart from seed to seed (``results/seeds.md``: a gap
spread of several points in a cell; in an earlier recipe a seed whose SAC actor never finished), and how a seed will
end shows early. So by default the command trains ``candidates`` runs of the two stages above, each in its own
sub-folder ``seed<k>/`` of the run folder with seeds ``k = candidates * seed + i``, pauses each after
``screen_iterations`` ES iterations, keeps the one whose nominal time was lowest over its last evaluations before
that point (the screen, :func:`screen`), and finishes only that one's ES stage. The driver, ``meta.json`` and the
shipped SAC actor are the kept candidate's; the CPU time of the others up to the screen is the ``screen`` stage of
the budget. ``--candidates 1`` runs one candidate with the run seed itself, in the run folder (the layout above).
"""

from __future__ import annotations

import json
import math
import os
import platform
import shutil
import statistics
import subprocess
import time
from dataclasses import asdict, dataclass, fields, replace
from functools import cache
from pathlib import Path
from typing import Any

from uturn_env.files import write_atomic

from .adaptive import LATER_OPTIONS as ADAPT_LATER
from .adaptive import AdaptConfig
from .config import TrainConfig, repo_relative
from .finetune import CHECKPOINT, LAST, ESConfig
from .finetune import LATER_OPTIONS as ES_LATER

STAGES = ("sac", "es", "adapt")  # every stage, in order
DEFAULT_STAGES = ("sac", "es")  # what python train.py runs where the cell's recipe has no adapt stage (--adapt: STAGES)
DRIVER = "driver"
STATE = "pipeline.json"


def recipe(tyre: int, layout: str, seed: int = 0, sac: dict[str, Any] | None = None, es: dict[str, Any] | None = None,
           adapt: dict[str, Any] | None = None, with_adapt: bool | None = None,
           path: Path | None = None) -> tuple[TrainConfig, ESConfig, AdaptConfig, bool]:
    """What ``python train.py --tyre T --layout L --seed S`` trains with: the SAC, ES and adapt configurations (the
    dataclasses' defaults, then the cell's block of ``agents/recipes.toml``, then ``sac`` / ``es`` / ``adapt``, the
    command line's values, None skipped; every seed the run seed) and whether the pipeline appends the adapt stage
    (the cell's ``.adapt`` table, unless ``with_adapt`` says otherwise). ValueError on a bad value, naming it."""
    from .config import HYPERPARAMS, cell_recipe, resolve

    path = path or HYPERPARAMS
    cell = cell_recipe(tyre, layout, path)
    train = resolve(tyre, layout, {**(sac or {}), "seed": seed}, path=path)

    def build(kind: type, table: dict[str, Any], given: dict[str, Any] | None) -> Any:
        known = {f.name for f in fields(kind)}
        unknown = sorted(set(table) - known)
        if unknown:
            raise ValueError(f"{path}: unknown {kind.__name__} field(s) {unknown} in the {train.cell} block; "
                             f"known: {sorted(known - {'seed'})}")
        config = kind(**{"seed": seed, **table, **{k: v for k, v in (given or {}).items() if v is not None}})
        config.check()
        return config

    return (train, build(ESConfig, cell["es"], es), build(AdaptConfig, cell["adapt"] or {}, adapt),
            cell["adapt"] is not None if with_adapt is None else bool(with_adapt))


def run_name(tyre: int, layout: str, seed: int = 0) -> str:
    """The default run folder name of a cell (and seed)."""
    from uturn_env.paper import cell_name

    return cell_name(tyre, layout) + (f"_seed{seed}" if seed else "")


@dataclass(frozen=True)
class Selection:
    """How many candidate runs the pipeline trains, and when and how it keeps one (module docstring; one home for
    these defaults). The screen compares the median nominal time of each candidate's evaluations in its ES
    iterations ``(screen_iterations - screen_window, screen_iterations]``; an evaluation that did not finish counts
    as infinitely slow."""

    candidates: int = 2
    screen_iterations: int = 300
    screen_window: int = 100

    def check(self, es: ESConfig | None = None) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{f.name} must be an integer >= 1, got {value!r}")
        if self.screen_window > self.screen_iterations:
            raise ValueError(f"screen_window ({self.screen_window}) must be <= screen_iterations "
                             f"({self.screen_iterations})")
        if es is not None and self.candidates > 1:
            if self.screen_iterations >= es.iterations:
                raise ValueError(f"screen_iterations ({self.screen_iterations}) must be below the ES iterations "
                                 f"({es.iterations}) when there are {self.candidates} candidates")
            if self.screen_iterations % es.eval_every or self.screen_window < es.eval_every:
                raise ValueError(f"screen_iterations ({self.screen_iterations}) must be a multiple of the ES "
                                 f"eval_every ({es.eval_every}) and screen_window ({self.screen_window}) at least "
                                 "that: the screen reads the evaluations")

    def seeds(self, seed: int) -> list[int]:
        """The candidates' seeds of a run seed (one candidate: the run seed itself)."""
        return [self.candidates * seed + k for k in range(self.candidates)]

    def flags(self) -> str:
        """The command-line flags of the values that differ from the defaults."""
        default = Selection()
        return "".join(_flag(f.name.replace("_", "-"), getattr(self, f.name)) for f in fields(self)
                       if getattr(self, f.name) != getattr(default, f.name))


def _flag(name: str, value: Any) -> str:
    """One ``train.py`` flag as agents.cli spells it (booleans ``--x`` / ``--no-x``, lists space-separated)."""
    if isinstance(value, bool):
        return f" --{'' if value else 'no-'}{name}"
    if isinstance(value, (list, tuple)):
        return f" --{name} " + " ".join(str(v) for v in value)
    return f" --{name} {value}"


def config_flags(sac: TrainConfig, es: ESConfig | None = None, adapt: AdaptConfig | None = None) -> str:
    """The flags of the SAC, ES and adapt settings that differ from what ``python train.py --tyre T --layout L``
    uses without them (the cell's :func:`recipe`; ``adapt`` given: the run has the adapt stage, ``--adapt`` where
    the recipe has none; not given: ``--no-adapt`` where it has one); the seeds are the run seed's, not flags."""
    default, plain, default_adapt, recipe_adapts = recipe(sac.tyre, sac.layout, sac.seed)

    def differing(prefix: str, config: Any, reference: Any) -> str:
        return "".join(_flag(prefix + f.name.replace("_", "-"), getattr(config, f.name)) for f in fields(config)
                       if f.name != "seed" and getattr(config, f.name) != getattr(reference, f.name))

    out = differing("", sac, default)
    if es is not None:
        out += differing("es-", es, replace(plain, seed=es.seed))
    if adapt is not None:
        out += ("" if recipe_adapts else " --adapt") + differing("adapt-", adapt, replace(default_adapt,
                                                                                           seed=adapt.seed))
    elif recipe_adapts:
        out += " --no-adapt"
    return out


def recorded_configs(settings: dict[str, Any]) -> tuple[TrainConfig, ESConfig, AdaptConfig | None]:
    """The SAC, ES and adapt configurations a driver's ``meta.json`` records (``settings``, as :func:`_write_driver`
    writes them; adapt None for a run without the stage), options added since taking the values that reproduce
    earlier runs (``LATER_OPTIONS``). TypeError for a setting today's code no longer has."""
    adapt = AdaptConfig(**{**ADAPT_LATER, **settings["adapt"]}) if settings.get("adapt") else None
    return TrainConfig(**settings["sac"]), ESConfig(**{**ES_LATER, **settings["es"]}), adapt


def command_line(tyre: int, layout: str, seed: int = 0, selection: Selection | None = None,
                 sac: TrainConfig | None = None, es: ESConfig | None = None, adapt: AdaptConfig | None = None) -> str:
    """The one command that makes a shipped driver, with the flags of whatever ``selection``, ``sac``, ``es`` and
    ``adapt`` set away from the cell's recipe (:func:`config_flags`; no ``sac``: those flags are not written)."""
    return (f"python train.py --tyre {tyre} --layout {layout}" + (f" --seed {seed}" if seed else "")
            + (selection.flags() if selection else "") + (config_flags(sac, es, adapt) if sac is not None else ""))


@cache
def git_commit() -> str | None:
    """The commit of the checkout (``-dirty`` with uncommitted changes to tracked files), read once per process:
    :func:`run` reads it when it starts, so a driver records the code its process loaded even where the checkout
    moved on while it trained (a later commit would otherwise be named for a run of the earlier one)."""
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
    """The threads and the machine a run used. ``cpu_model``: a CPU-second is not the same work on every machine
    (measured: the ES population rollouts took 0.25 s of CPU on one 2-core x86_64 machine and 0.77 s on another,
    ``python -m eval.bench_env --trig``), so a run's CPU time says which CPU it was counted on."""
    return {"torch_threads": torch_threads, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
            "MKL_NUM_THREADS": os.environ.get("MKL_NUM_THREADS"), "cpu_count": os.cpu_count(),
            "machine": platform.machine(), "cpu_model": cpu_model(), "python": platform.python_version()}


def cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str | None:
    """The CPU's model name as the kernel reports it (``model name`` in ``/proc/cpuinfo``, with its clock where
    given), else ``platform.processor()``; None where neither says."""
    try:
        lines = cpuinfo.read_text().splitlines()
    except OSError:
        lines = []
    found: dict[str, str] = {}
    for line in lines:  # the first CPU's lines
        key, _, value = line.partition(":")
        if key.strip() in ("model name", "cpu MHz"):
            found.setdefault(key.strip(), value.strip())
    name = found.get("model name")
    if name:
        return f"{name} ({float(found['cpu MHz']):.0f} MHz)" if found.get("cpu MHz") else name
    return platform.processor() or None


#: The packages whose versions a driver's meta.json records: the same command, seed and commit give the same driver
#: bit for bit only on the same versions (another set of versions moved a nominal rollout of a shipped actor, and ES
#: can amplify that).
RECORDED_PACKAGES = ("numpy", "scipy", "casadi", "torch", "gymnasium", "stable-baselines3")


def package_versions() -> dict[str, str | None]:
    """The installed versions of :data:`RECORDED_PACKAGES` (None where one is missing)."""
    from importlib.metadata import PackageNotFoundError, version

    found: dict[str, str | None] = {}
    for name in RECORDED_PACKAGES:
        try:
            found[name] = version(name)
        except PackageNotFoundError:
            found[name] = None
    return found


def _read_state(run_dir: Path) -> dict[str, Any]:
    path = run_dir / STATE
    return json.loads(path.read_text()) if path.exists() else {"stages": {}}


def run(sac: TrainConfig, es: ESConfig, run_dir: Path, *, stages: tuple[str, ...] = DEFAULT_STAGES,
        source: str | None = None, resume: bool = False, progress: bool = True, log: Any = print,
        selection: Selection | None = None, adapt: AdaptConfig | None = None) -> dict[str, Any]:
    """Run (or resume) the pipeline in ``run_dir``; returns ``pipeline.json``'s content. ``stages`` picks stages
    (``("es",)`` or ``("adapt",)`` with ``source`` starts from a given driver folder; a stage run is one candidate
    with the run seed). ``selection`` (default :class:`Selection`) sets the candidates of a whole run, ``adapt``
    (default :class:`AdaptConfig` with the run seed) the adapt stage. See the module docstring."""
    selection = selection or Selection()
    adapt = adapt or AdaptConfig(seed=sac.seed)
    adapt.check()
    whole = stages in (DEFAULT_STAGES, STAGES) and source is None
    selection.check(es if whole else None)
    _check_folder(run_dir, stages, source, resume)
    git_commit()  # the code this process runs, before the checkout can move on
    if not whole:
        return _run_one(sac, es, Path(run_dir), adapt, stages=stages, source=source, resume=resume,
                        progress=progress, log=log, command=None)
    adapted = adapt if "adapt" in stages else None
    if selection.candidates == 1:
        return _run_one(sac, es, Path(run_dir), adapt, stages=stages, resume=resume, progress=progress, log=log,
                        command=command_line(sac.tyre, sac.layout, sac.seed, selection, sac, es, adapted))
    return _run_candidates(sac, es, Path(run_dir), selection, adapt, stages, resume=resume, progress=progress,
                           log=log)


def _check_folder(run_dir: Path, stages: tuple[str, ...], source: str | None, resume: bool) -> None:
    run_dir = Path(run_dir)
    unknown = [s for s in stages if s not in STAGES]
    if unknown or not stages:
        raise ValueError(f"unknown stage(s) {unknown or stages!r}: allowed are {', '.join(STAGES)}")
    first = STAGES.index(stages[0])
    if tuple(stages) != STAGES[first:first + len(stages)]:
        raise ValueError(f"stages {', '.join(stages)}: give consecutive stages in the order {', '.join(STAGES)}")
    if stages[0] != "sac" and source is None:
        raise ValueError(f"the {stages[0]} stage without the ones before it needs a driver to start from "
                         "(--from a driver folder)")
    if not resume and run_dir.exists() and any(run_dir.iterdir()):
        raise FileExistsError(f"{run_dir} already holds a run; pass --resume to continue it or another --out")
    if resume and not run_dir.exists():
        raise FileNotFoundError(f"--resume: {run_dir} does not exist; start without --resume")


def _run_candidates(sac: TrainConfig, es: ESConfig, run_dir: Path, selection: Selection, adapt: AdaptConfig,
                    stages: tuple[str, ...], *, resume: bool, progress: bool, log: Any) -> dict[str, Any]:
    """The candidates of one run (module docstring): each to the screen, then the kept one to the end."""
    run_dir.mkdir(parents=True, exist_ok=True)
    state = _read_state(run_dir)
    adapted = adapt if "adapt" in stages else None
    state.update(tyre=sac.tyre, layout=sac.layout, seed=sac.seed, stages_requested=list(stages),
                 command=command_line(sac.tyre, sac.layout, sac.seed, selection, sac, es, adapted),
                 selection=asdict(selection))
    write_atomic(run_dir / STATE, json.dumps(state, indent=2))
    seeds = selection.seeds(sac.seed)
    earlier = state.get("candidates") or {}
    screened = {}
    for seed in seeds:
        folder = run_dir / candidate_name(seed)
        log(f"candidate {folder.name} ({seeds.index(seed) + 1} of {len(seeds)}): to the screen at "
            f"{selection.screen_iterations} ES iterations")
        _run_one(replace(sac, seed=seed), replace(es, seed=seed), folder, replace(adapt, seed=seed), stages=stages,
                 resume=folder.exists() and any(folder.iterdir()), progress=progress, log=log,
                 command=_candidate_command(sac, es, adapted, seed), stop_es_at=selection.screen_iterations)
        screened[folder.name] = _with_earlier_counts(screen(folder, selection), earlier.get(folder.name))
    kept = min(screened, key=lambda name: _screen_key(screened[name]))
    state["candidates"], state["kept"] = screened, kept
    write_atomic(run_dir / STATE, json.dumps(state, indent=2, default=float))
    log("screen: " + ", ".join(f"{name} {_time_text(s['time'])}" for name, s in screened.items())
        + f" -> {kept} goes on")
    seed = screened[kept]["seed"]
    inner = _run_one(replace(sac, seed=seed), replace(es, seed=seed), run_dir / kept, replace(adapt, seed=seed),
                     stages=stages, resume=True, progress=progress, log=log,
                     command=_candidate_command(sac, es, adapted, seed))
    others = [s for name, s in screened.items() if name != kept]
    state["stages"] = {
        "screen": {"candidates": [s["seed"] for s in others],
                   **{key: round(sum(s[key] for s in others), 1) for key in ("cpu_seconds", "wall_seconds")},
                   **{key: (None if any(s[key] is None for s in others) else sum(s[key] for s in others))
                      for key in ("env_steps", "episodes")}},
        **{name: inner["stages"][name] for name in stages}}
    _write_driver(run_dir, state, replace(sac, seed=seed), run_dir / kept)
    return state


def _with_earlier_counts(screened: dict[str, Any], before: dict[str, Any] | None) -> dict[str, Any]:
    """A candidate's screen, keeping the env steps and episodes to the screen recorded when it was paused there: a
    run resumed after its kept candidate ran past the screen can no longer count them (:func:`screen`)."""
    if before and before.get("seed") == screened["seed"]:
        for key in ("env_steps", "episodes"):
            if screened[key] is None and before.get(key) is not None:
                screened[key] = before[key]
    return screened


def candidate_name(seed: int) -> str:
    """The sub-folder of a candidate of a run with several."""
    return f"seed{seed}"


def _candidate_command(sac: TrainConfig, es: ESConfig, adapt: AdaptConfig | None, seed: int) -> str:
    return command_line(sac.tyre, sac.layout, seed, Selection(candidates=1), replace(sac, seed=seed),
                        replace(es, seed=seed), None if adapt is None else replace(adapt, seed=seed))


def _time_text(value: float | None) -> str:
    return "DNF" if value is None else f"{value:.3f} s"


def _screen_key(screened: dict[str, Any]) -> tuple[float, float, int]:
    """Lowest first: the screen time (DNF last), then the population cost, then the seed."""
    cost = screened["es_cost"]
    return (math.inf if screened["time"] is None else screened["time"], math.inf if cost is None else cost,
            screened["seed"])


def es_budget(meta: dict[str, Any]) -> int | None:
    """The ES iterations a run was made with (its driver's ``meta.json``; None if it records none), so that a
    table of runs made before and after a change of the default says which is which."""
    budget = (meta.get("stages", {}).get("es") or {}).get("iterations")
    return None if budget is None else int(budget)


def nominal_gap(meta: dict[str, Any]) -> float | None:
    """The gap [%] to the optimum of a driver's nominal run as its ``meta.json`` records it (None: it did not
    finish)."""
    result = meta.get("result") or {}
    gap = result.get("gap_percent")
    return float(gap) if result.get("termination") == "finished" and gap is not None else None


def kept_folder(run_dir: Path, state: dict[str, Any]) -> Path:
    """The folder whose ``sac/`` and ``es/`` made the run's driver: the kept candidate's, or the run's own."""
    return Path(run_dir) / state["kept"] if state.get("kept") else Path(run_dir)


def screen(folder: Path, selection: Selection) -> dict[str, Any]:
    """A candidate at the screen: the median nominal time of its evaluations in the screen window (None, a DNF,
    when half or more did not finish), the median population cost there (the tie-break), and what it cost to get
    there."""
    import csv

    state = _read_state(folder)
    with (folder / "es" / "es.csv").open() as history:
        rows = [r for r in csv.DictReader(history)
                if selection.screen_iterations - selection.screen_window < int(r["iteration"])
                <= selection.screen_iterations]
    at = [r for r in rows if int(r["iteration"]) == selection.screen_iterations]
    if not at:
        raise ValueError(f"{folder}: no ES evaluation at iteration {selection.screen_iterations} in es/es.csv")
    times = [float(r["time"]) if r["termination"] == "finished" else math.inf for r in rows]
    costs = [float(r["es_cost"]) for r in rows if r["es_cost"] not in ("", "nan")]
    sac_stage = state["stages"]["sac"]
    es_stage = state["stages"]["es"]
    exact = es_stage.get("iterations") == selection.screen_iterations  # paused at the screen (else ran past it)
    median = statistics.median(times)
    return {"seed": int(state["seed"]), "time": median if math.isfinite(median) else None,
            "es_cost": statistics.median(costs) if costs else None,
            "cpu_seconds": sac_stage["cpu_seconds"] + float(at[0]["cpu_s"]),
            "wall_seconds": sac_stage.get("wall_seconds", 0.0) + float(at[0]["wall_s"]),
            "env_steps": sac_stage["env_steps"] + es_stage["env_steps"] if exact else None,
            "episodes": sac_stage["episodes"] + es_stage["episodes"] if exact else None}


def _run_one(sac: TrainConfig, es: ESConfig, run_dir: Path, adapt: AdaptConfig, *,
             stages: tuple[str, ...] = DEFAULT_STAGES, source: str | None = None, resume: bool = False,
             progress: bool = True, log: Any = print, command: str | None,
             stop_es_at: int | None = None) -> dict[str, Any]:
    """One run of the stages in ``run_dir`` (the whole pipeline with one candidate, a candidate of several, or a
    stage run); ``stop_es_at`` pauses its ES stage there (no driver is written then)."""
    from .training import format_result, train

    _check_folder(run_dir, stages, source, resume)
    run_dir.mkdir(parents=True, exist_ok=True)
    state = _read_state(run_dir)
    state.update(tyre=sac.tyre, layout=sac.layout, seed=sac.seed, stages_requested=list(stages), command=command)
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
            _drop_adapt(run_dir, state)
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
        target = es.iterations if stop_es_at is None else min(stop_es_at, es.iterations)
        if done and done.get("iterations", 0) >= target:
            where = ("done" if target == es.iterations else
                     "at the screen" if done["iterations"] == target else "past the screen")
            log(f"stage es: already {where} ({done['iterations']} iterations, {format_result(done['best'])})")
        else:
            started = time.time()
            again = resume and (folder / CHECKPOINT).exists()
            if resume and not again and folder.exists():
                shutil.rmtree(folder)
            log(f"stage es: {'resuming' if again else 'fine-tuning'} {source} for {es.iterations} ES iterations "
                + (f"(to {target} now) " if target < es.iterations else "") + f"-> {folder}")
            bar = _EsBar(es.iterations) if progress else None
            _drop_adapt(run_dir, state)  # it would start from another ES stage's weights
            best = finetune(sac.tyre, sac.layout, folder, source=source, config=es, resume=again,
                            log=bar.write if bar else log, progress=bar, stop_at=stop_es_at)
            if bar:
                bar.close()
            stats = _es_stats(folder)
            state["stages"]["es"] = {**stats, "best": best, "source": source, "config": asdict(es),
                                     "wall_seconds": round(stats.get("wall_seconds") or time.time() - started, 1)}
            write_atomic(run_dir / STATE, json.dumps(state, indent=2, default=float))
            log(f"stage es: kept {format_result(best)} (iteration {best.get('iteration')})")
        if state["stages"]["es"]["iterations"] < es.iterations:
            return state  # paused at the screen
        source = str(folder / LAST)
        if "adapt" not in stages:
            _write_driver(run_dir, state, sac, run_dir)

    if "adapt" in stages:
        assert source is not None  # _check_folder: a stage run without the ones before it has --from
        _adapt_stage(run_dir, state, adapt, source, resume, log, command)
        _write_driver(run_dir, state, sac, run_dir)
    return state


ADAPT = "adapt"  # the adapt stage's folder (agents.adaptive's run folder)


def _drop_adapt(run_dir: Path, state: dict[str, Any]) -> None:
    """Forget an adapt stage that started from weights about to change (an ES stage redone or going on)."""
    if state["stages"].pop("adapt", None) is not None or (run_dir / ADAPT).exists():
        shutil.rmtree(run_dir / ADAPT, ignore_errors=True)


def _adapt_stage(run_dir: Path, state: dict[str, Any], adapt: AdaptConfig, source: str, resume: bool, log: Any,
                 command: str | None) -> None:
    """The adapt stage (:func:`agents.adaptive.adapt`) from the driver folder ``source`` into ``run_dir/adapt``,
    resumed where it was killed; recorded in ``state`` as one stage with its three parts."""
    from .adaptive import adapt as run_adapt
    from .training import format_result

    folder = run_dir / ADAPT
    done = state["stages"].get("adapt")
    if done:
        log(f"stage adapt: already done ({format_result(done['best'])})")
        return
    again = resume and (folder / "adaptive.json").exists()
    if folder.exists() and not again:
        shutil.rmtree(folder)  # killed before it saved its settings: nothing to keep
    log(f"stage adapt: {'resuming' if again else 'adapting'} {source} ({adapt.privileged_iterations} privileged, "
        f"{adapt.rounds} estimator rounds, {adapt.student_iterations} student iterations) -> {folder}")
    best = run_adapt(source, folder, adapt, resume=again, log=log, command=command)
    meta = json.loads((folder / DRIVER / "meta.json").read_text())
    parts = meta["stages"]
    walls = [v.get("wall_seconds") for v in parts.values()]
    state["stages"]["adapt"] = {
        "cpu_seconds": round(sum(v["cpu_seconds"] for v in parts.values()), 1),
        "wall_seconds": None if None in walls else round(sum(walls), 1),
        "env_steps": sum(int(v["env_steps"]) for v in parts.values()),
        "episodes": sum(int(v["episodes"]) for v in parts.values()),
        "iterations": adapt.privileged_iterations + adapt.student_iterations,
        "parts": parts, "best": best, "source": str(repo_relative(Path(source))), "config": asdict(adapt)}
    write_atomic(run_dir / STATE, json.dumps(state, indent=2, default=float))
    log(f"stage adapt: kept {format_result(best)}, validation {best['validation_finished']}/"
        f"{best['validation_cases']}")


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


def _write_driver(run_dir: Path, state: dict[str, Any], sac: TrainConfig, made_in: Path) -> None:
    """``driver/``: the final driver of the stages in ``made_in`` (the adapt stage's student, else the kept ES actor)
    with ``meta.json`` (what ``agents.export`` ships)."""
    from .adaptive import DRIVER_FILE

    stages = state["stages"]
    adapted = "adapt" in stages
    made = made_in / ADAPT / DRIVER if adapted else made_in / "es" / "best"
    target = run_dir / DRIVER
    if target.exists():
        shutil.rmtree(target)  # the driver of another kind or an earlier run of the stages
    target.mkdir(parents=True)
    for name in (DRIVER_FILE if adapted else "policy.pt", "config.json", "result.json"):
        shutil.copyfile(made / name, target / name)
    meta = {
        "command": state.get("command"),
        "from_scratch": "sac" in stages and state.get("command") is not None,
        "variant": "sac-es",
        "driver": "adaptive" if adapted else "actor",
        "uses_ocp_data": False,
        "seed": state.get("seed", sac.seed),
        **({"selection": state["selection"], "candidates": state["candidates"], "kept": state["kept"],
            "kept_seed": sac.seed} if state.get("kept") else {}),
        "cpu_seconds": round(sum(s.get("cpu_seconds", 0.0) for s in stages.values()), 1),
        "wall_seconds": round(sum(s.get("wall_seconds") or 0.0 for s in stages.values()), 1),
        "stages": {name: {k: stage.get(k) for k in ("env_steps", "episodes", "cpu_seconds", "wall_seconds",
                                                     "iterations", "parts") if k in stage or k != "parts"}
                   for name, stage in stages.items()},
        "settings": {"sac": (stages.get("sac") or {}).get("config"), "es": (stages.get("es") or {}).get("config"),
                     **({"adapt": stages["adapt"]["config"]} if adapted else {})},
        "result": stages["adapt" if adapted else "es"]["best"],
        "sac_result": (stages.get("sac") or {}).get("best"),
        "git_commit": git_commit(),
        "threads": thread_settings(sac.threads),
        "packages": package_versions(),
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
        from .training import format_finish, format_result

        if self.bar.n == 0 and iteration > 1:
            self.bar.n = iteration - 1
        self.bar.update(iteration - self.bar.n)
        if result is not None:
            self.bar.set_postfix_str(f"{format_result(result)} {format_finish(result)}")

    def write(self, text: str) -> None:
        self.bar.write(text)

    def close(self) -> None:
        self.bar.close()
