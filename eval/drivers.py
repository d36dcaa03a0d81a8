"""Drivers for the leaderboard: the built-in ones, the training runs, and user plug-ins.

Every driver is a callable ``obs -> action`` (``np.ndarray`` of shape (2,) in [-1, 1]); if it has ``reset()`` that is
called at each episode start (:func:`uturn_env.evaluation.rollout`). Every driver drives the env's own control
period (0.05 s, ``UTurnEnv``'s default): a driver that declares another one (a ``control_period`` attribute on it
or on its ``config``, e.g. a SAC run trained at another period) is refused (:func:`check_control_period`).

The leaderboard works on :class:`DriverSource` objects: a name and ``make(tyre, layout)`` that returns the driver
for one cell, or ``None`` where the source has no driver for that cell (no shipped optimum, no trained model, a run
trained on another cell), so the cell is skipped for that source instead of failing.

Built-in sources (``--drivers``):

=================  ======================================================================================
``ocp``            the shipped OCP optimum (``uturn_env/data/optima/``) replayed open loop
                   (:class:`uturn_env.ocp.ReplayDriver`)
``env-optimum``    the shipped env optimum (``uturn_env/data/env_optima/``): env actions optimised through the env's
                   own step, replayed open loop (:class:`uturn_env.ocp.ActionReplayDriver`)
``ocp-tracker``    a nonlinear MPC around the env optimum: at every step the env's own step is linearised along
                   the driver's predicted run, the deviations from the optimum taken at the predicted places on
                   the road, the road edges and the action bounds as constraints (:mod:`uturn_env.ocp.nmpc`; its
                   linear predecessors: :mod:`uturn_env.ocp.mpc`, :mod:`uturn_env.ocp.tracker`)
``reference``      :class:`uturn_env.drivers.PathFollower`, the non-learned path follower
``sac``            the shipped SAC driver of the cell (``agents/models/tyre{T}_{layout}/``, :func:`agents.load`)
``sac-es``         the shipped SAC driver fine-tuned by evolution strategies (``agents/models/sac-es/``,
                   :mod:`agents.finetune`; pure RL too)
``run:<name>``     a training run's driver, ``runs/<name>/driver/`` (``python train.py``) or ``best/`` (one
                   stage), in the cell it was trained on
``runs``           every run under ``runs/`` that holds a driver
=================  ======================================================================================

Plug-ins (``--driver SPEC``, repeatable; ``LABEL=SPEC`` names the rows ``LABEL``):

* ``path/to/model.zip``: a stable-baselines3 model file. The algorithm is ``--algo`` if given, else read from the
  policy class stored in the file, else SAC, TD3, PPO, DDPG, A2C are tried in turn. It drives deterministically
  (``model.predict(obs, deterministic=True)``) in every cell; observation normalisation wrappers (VecNormalize) are
  not applied, so the model must take the raw UTurn-v0 observation.
* ``package.module:attribute``: an importable callable, resolved by its signature:

  - a *factory*, called once per cell, returns the driver of that cell or ``None`` to skip the cell: a callable
    with parameters named ``tyre`` and ``layout`` (called ``attribute(tyre=T, layout=L)``, T an int 1-4, L ``"awd"``,
    ``"fwd"`` or ``"rwd"``), or with two required positional parameters (``attribute(T, L)``), or a class taking
    ``tyre`` only (``attribute(tyre=T)``, e.g. ``uturn_env.drivers:PathFollower``) or nothing (``attribute()``);
  - otherwise a function or callable object with one required positional parameter *is* the driver
    (``obs -> action``), used in every cell.
"""

from __future__ import annotations

import importlib
import inspect
import json
import math
import re
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from eval import project_path

RUNS = project_path("runs")  # the checkout's runs/ when run from one; installed, ./runs
BUILTIN_NAMES = ("ocp", "env-optimum", "ocp-tracker", "reference", "sac", "sac-es", "runs")
SB3_ALGOS = ("SAC", "TD3", "PPO", "DDPG", "A2C")

Driver = Callable[[np.ndarray], Any]
Factory = Callable[[int, str], "Driver | None"]


class DriverSpecError(ValueError):
    """A ``--driver`` / ``--drivers`` value that cannot be turned into a driver; the message names the value."""


@dataclass
class DriverSource:
    """A named source of drivers: ``make(tyre, layout)`` gives the driver of a cell, or None (cell skipped)."""

    name: str
    factory: Factory
    cells: tuple[tuple[int, str], ...] | None = None  # the only cells it drives in (None: any)
    kind: str = "plugin"  # "ocp", "reference", "sac", "run", "plugin"
    _cache: dict[tuple[int, str], Driver | None] = field(default_factory=dict, repr=False)

    def make(self, tyre: int, layout: str) -> Driver | None:
        key = (int(tyre), layout)
        if self.cells is not None and key not in self.cells:
            return None
        if key not in self._cache:
            self._cache[key] = self.factory(*key)
        return self._cache[key]


def check_control_period(name: str, driver: Any, period: float) -> None:
    """DriverSpecError unless the control period ``driver`` declares (``driver.control_period`` or
    ``driver.config.control_period``; none declared: any) is ``period``, the env's."""
    for holder in (driver, getattr(driver, "config", None)):
        declared = getattr(holder, "control_period", None)
        if declared is None:
            continue
        if isinstance(declared, bool) or not isinstance(declared, (int, float)) \
                or not math.isclose(float(declared), period, rel_tol=1e-9):
            raise DriverSpecError(f"driver {name!r} declares control_period {declared!r} s; the leaderboard drives "
                                  f"every driver at the env's control period, {period!r} s (allowed: {period!r} or "
                                  "no control_period)")


# ------------------------------------------------------------------------------------------------------- built-ins
def _ocp_driver(tyre: int, layout: str) -> Driver | None:
    from uturn_env.ocp import ReplayDriver, load_optimum

    try:
        result = load_optimum(tyre, layout)
    except FileNotFoundError:
        return None
    return ReplayDriver(result) if result.success else None


def _env_optimum_driver(tyre: int, layout: str) -> Driver | None:
    from uturn_env.ocp import ActionReplayDriver, load_env_optimum

    try:
        result = load_env_optimum(tyre, layout)
    except FileNotFoundError:
        return None
    return ActionReplayDriver(result.actions) if result.success else None


def _tracker_driver(tyre: int, layout: str) -> Driver | None:
    from uturn_env.ocp.nmpc import make_nmpc

    try:
        return make_nmpc(tyre, layout)
    except FileNotFoundError:
        return None


def _reference_driver(tyre: int, layout: str) -> Driver:
    from uturn_env.drivers import PathFollower

    return PathFollower(tyre=tyre)


def _shipped_driver(variant: str) -> Factory:
    def make(tyre: int, layout: str) -> Driver | None:
        import agents

        try:
            return agents.load(tyre, layout, variant=variant)
        except FileNotFoundError:
            return None

    return make


def run_cell(folder: Path) -> tuple[int, str]:
    """The (tyre, layout) a training run checkpoint was trained on, from its ``config.json``."""
    from agents.config import load_config

    config = load_config(folder / "config.json")
    return int(config.tyre), str(config.layout)


def run_drivers() -> tuple[str, ...]:
    """Where a run folder keeps its driver, in order: a pipeline run's (``python train.py``,
    ``agents.pipeline.DRIVER``), else ``best/`` (a single stage's kept checkpoint, e.g. ``agents.training.train``)."""
    from agents.pipeline import DRIVER

    return DRIVER, "best"


def run_driver_folder(run: Path) -> Path | None:
    """The driver folder of a run folder (:func:`run_drivers`, the first that holds a driver), or None."""
    from agents import WEIGHT_FILES

    return next((run / name for name in run_drivers()
                 if any((run / name / w).is_file() for w in WEIGHT_FILES) and (run / name / "config.json").is_file()),
                None)


def run_source(name: str, runs_dir: Path = RUNS) -> DriverSource:
    """``run:<name>``: the driver of ``runs/<name>/`` (:func:`run_driver_folder`), in its own cell only."""
    folder = run_driver_folder(Path(runs_dir) / name)
    if folder is None:
        raise DriverSpecError(f"run:{name}: no driver in {Path(runs_dir) / name}/ (expected "
                              f"{' or '.join(f'{n}/' for n in run_drivers())} with a weights file and config.json)")
    cell = run_cell(folder)

    def make(tyre: int, layout: str) -> Driver:
        from agents import load_folder

        return load_folder(folder)

    return DriverSource(f"run:{name}", make, cells=(cell,), kind="run")


def discover_runs(runs_dir: Path = RUNS) -> list[DriverSource]:
    """The driver of every run folder under ``runs_dir`` that holds one (:func:`run_driver_folder`), by name."""
    runs_dir = Path(runs_dir)
    if not runs_dir.is_dir():
        return []
    return [run_source(run.name, runs_dir) for run in sorted(runs_dir.iterdir())
            if run.is_dir() and run_driver_folder(run) is not None]


def builtin_sources(names: Sequence[str] | None = None, runs_dir: Path = RUNS) -> list[DriverSource]:
    """The built-in sources by name (see the module docstring); None: all of them (ocp, env-optimum, ocp-tracker,
    reference, sac, sac-es, runs)."""
    names = list(BUILTIN_NAMES) if names is None else [n.strip() for n in names if n.strip()]
    sources: list[DriverSource] = []
    for name in names:
        if name == "ocp":
            sources.append(DriverSource("ocp", _ocp_driver, kind="ocp"))
        elif name == "env-optimum":
            sources.append(DriverSource("env-optimum", _env_optimum_driver, kind="ocp"))
        elif name == "ocp-tracker":
            sources.append(DriverSource("ocp-tracker", _tracker_driver, kind="ocp"))
        elif name == "reference":
            sources.append(DriverSource("reference", _reference_driver, kind="reference"))
        elif name in ("sac", "sac-es"):
            sources.append(DriverSource(name, _shipped_driver(name), kind="sac"))
        elif name == "runs":
            sources.extend(discover_runs(runs_dir))
        elif name.startswith("run:"):
            sources.append(run_source(name[4:], runs_dir))
        else:
            raise DriverSpecError(f"unknown driver {name!r} in --drivers: allowed are {', '.join(BUILTIN_NAMES)}, "
                                  "run:<name> (use --driver for a model file or a module:function)")
    return sources


# ------------------------------------------------------------------------------------------------------- SB3 models
class SB3Driver:
    """A stable-baselines3 model as a deterministic driver (:class:`agents.training.PolicyDriver` on it)."""

    def __init__(self, model: Any) -> None:
        from agents.training import PolicyDriver

        self.model = model
        self._drive = PolicyDriver(model)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self._drive(obs)


def _stored_algo(path: Path) -> str | None:
    """The algorithm named by the policy class stored in an SB3 zip (``stable_baselines3.<algo>.policies``)."""
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None
    module = str(data.get("policy_class", {}).get("__module__", ""))
    match = re.match(r"stable_baselines3\.(\w+)\.policies", module)
    if match and match.group(1).upper() in SB3_ALGOS:
        return match.group(1).upper()
    return None


def load_sb3(path: str | Path, algo: str | None = None) -> SB3Driver:
    """Load an SB3 model file with ``algo`` (SAC, TD3, PPO, DDPG, A2C), or the stored one, or each in turn."""
    import stable_baselines3

    from uturn_env.episode import OBSERVATION_SIZE

    path = Path(path)
    if not path.is_file():
        raise DriverSpecError(f"--driver {str(path)!r}: no such model file")
    if algo is not None and algo.upper() not in SB3_ALGOS:
        raise DriverSpecError(f"--algo {algo!r}: allowed are {', '.join(SB3_ALGOS)}")
    if algo is not None:
        order = [algo.upper()]
    else:
        stored = _stored_algo(path)
        order = ([stored] if stored else []) + [a for a in SB3_ALGOS if a != stored]
    errors = []
    for name in order:
        try:
            model = getattr(stable_baselines3, name).load(path, device="cpu")
            break
        except Exception as err:  # noqa: BLE001 - a wrong algorithm fails in many ways; try the next one
            errors.append(f"{name}: {type(err).__name__}: {err}")
    else:
        raise DriverSpecError(f"--driver {str(path)!r}: not loadable as a stable-baselines3 model "
                              f"({'; '.join(errors)})")
    obs_shape, act_shape = model.observation_space.shape, model.action_space.shape
    if obs_shape != (OBSERVATION_SIZE,) or act_shape != (2,):
        raise DriverSpecError(f"--driver {str(path)!r}: the model takes observations {obs_shape} and gives actions "
                              f"{act_shape}; UTurn-v0 needs ({OBSERVATION_SIZE},) and (2,)")
    return SB3Driver(model)


# ------------------------------------------------------------------------------------------------------- callables
def _as_factory(obj: Any, spec: str) -> Factory | None:
    """``obj`` as a (tyre, layout) factory, or None if it is itself a driver ``obs -> action`` (module docstring)."""
    try:
        params = list(inspect.signature(obj).parameters.values())
    except (TypeError, ValueError):
        return None  # builtins without a signature: treat as a driver
    positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    required = [p for p in params if p.default is p.empty and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]
    by_name = {p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    required_names = {p.name for p in required}
    if {"tyre", "layout"} <= by_name and required_names <= {"tyre", "layout"}:
        return lambda tyre, layout: obj(tyre=tyre, layout=layout)
    if "tyre" in by_name and required_names <= {"tyre"} and (inspect.isclass(obj) or required_names):
        return lambda tyre, layout: obj(tyre=tyre)
    if len(required) == 2 and all(p in positional for p in required):
        return lambda tyre, layout: obj(tyre, layout)
    if inspect.isclass(obj) and not required:
        cls: Any = obj  # a class with a constructor of no arguments: an instance per cell
        return lambda tyre, layout: cls()
    if not inspect.isclass(obj) and len(positional) >= 1 and len(required) <= 1:
        return None
    raise DriverSpecError(f"--driver {spec!r}: {obj!r} must take one argument (obs -> action) or (tyre, layout) "
                          f"and return a driver; its signature is {inspect.signature(obj)}")


def load_callable(spec: str) -> tuple[Factory, bool]:
    """Import ``package.module:attribute``; returns (factory(tyre, layout), whether the attribute is a factory)."""
    module_name, _, attr_path = spec.partition(":")
    if not module_name or not attr_path:
        raise DriverSpecError(f"--driver {spec!r}: expected package.module:function")
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as err:
        raise DriverSpecError(f"--driver {spec!r}: cannot import module {module_name!r}: {err}") from err
    for part in attr_path.split("."):
        if not hasattr(obj, part):
            raise DriverSpecError(f"--driver {spec!r}: module {module_name!r} has no attribute {attr_path!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise DriverSpecError(f"--driver {spec!r}: {attr_path!r} is not callable")
    factory = _as_factory(obj, spec)
    if factory is not None:
        return factory, True
    driver = obj
    return (lambda tyre, layout: driver), False


# ------------------------------------------------------------------------------------------------------- plug-ins
def plugin_source(spec: str, algo: str | None = None) -> DriverSource:
    """One ``--driver`` value: ``[LABEL=]path/to/model.zip`` or ``[LABEL=]package.module:attribute``."""
    text = spec.strip()
    label = None
    head, sep, tail = text.partition("=")
    if sep and head and re.fullmatch(r"[\w.:+-]+", head) and tail:
        label, text = head, tail
    if text.endswith(".zip") or Path(text).is_file():
        path = Path(text)
        if not path.is_file():
            raise DriverSpecError(f"--driver {spec!r}: no such model file {str(path)!r}")
        loaded: list[SB3Driver] = []

        def make(tyre: int, layout: str) -> Driver:
            if not loaded:
                loaded.append(load_sb3(path, algo))
            return loaded[0]

        make(0, "")  # load now, so that a bad file fails before any evaluation starts
        return DriverSource(label or path.stem, make)
    if re.fullmatch(r"[A-Za-z_][\w.]*:[A-Za-z_][\w.]*", text):
        factory, _ = load_callable(text)

        def make_checked(tyre: int, layout: str) -> Driver | None:
            driver = factory(tyre, layout)
            if driver is not None and not callable(driver):
                raise DriverSpecError(f"--driver {spec!r}: the factory returned {driver!r} for tyre {tyre} "
                                      f"{layout}, which is not a driver (obs -> action) nor None")
            return driver

        return DriverSource(label or text, make_checked)
    raise DriverSpecError(f"--driver {spec!r}: not a model file (.zip) nor package.module:function")


def resolve_sources(drivers: Sequence[str] | None = None, plugins: Sequence[str] = (), algo: str | None = None,
                    runs_dir: Path = RUNS) -> list[DriverSource]:
    """The leaderboard's sources: built-ins by name (None: all), then the plug-ins; names must be unique."""
    sources = builtin_sources(drivers, runs_dir) + [plugin_source(spec, algo) for spec in plugins]
    seen: set[str] = set()
    for source in sources:
        if source.name in seen:
            raise DriverSpecError(f"driver name {source.name!r} appears twice: label one with LABEL=SPEC")
        seen.add(source.name)
    return sources


__all__ = ["BUILTIN_NAMES", "DriverSource", "DriverSpecError", "SB3Driver", "builtin_sources", "check_control_period",
           "discover_runs", "load_callable", "load_sb3", "plugin_source", "resolve_sources", "run_cell",
           "run_driver_folder", "run_source"]
