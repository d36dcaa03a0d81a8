"""The training recipe of one cell: :class:`TrainConfig`'s defaults (SAC), the cell's overrides in
``agents/recipes.toml``, then the command line's.

The defaults live only in the dataclasses (:class:`TrainConfig` here, ``agents.finetune.ESConfig``,
``agents.adaptive.AdaptConfig``; ``python train.py --help`` shows them); ``agents/recipes.toml`` holds nothing but
``[cell.<tyre>-<layout>]`` blocks of the values a cell changes: SAC fields in the block itself, ES fields in its
``.es`` sub-table, and an ``.adapt`` sub-table (AdaptConfig fields, possibly none) where the cell's pipeline appends
the adapt stage (:func:`read_recipes`; ``agents.pipeline.recipe`` builds the three configurations)."""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef,import-not-found]

from uturn_env.env import RANDOM_START
from uturn_env.files import write_atomic  # noqa: F401 - re-exported (its home is uturn_env.files)
from uturn_env.paper import CELLS
from uturn_env.params import get_layout, get_tyre

HYPERPARAMS = Path(__file__).with_name("recipes.toml")
STAGE_TABLES = ("es", "adapt")  # the sub-tables of a cell block (ESConfig, AdaptConfig fields)


@dataclass
class TrainConfig:
    """Everything a training run depends on; saved as ``config.json`` in the run folder. The field defaults are
    the SAC drivers' hyperparameters (the only place they are set; ``agents/recipes.toml`` overrides some per cell)."""

    tyre: int = 4
    layout: str = "awd"
    seed: int = 0
    timesteps: int = 80000  # environment steps (summed over n_envs)
    # the pipeline's SAC stage trains on past ``timesteps``, ``extend_steps`` at a time, while its kept actor does not
    # finish every evaluation run, up to ``max_timesteps`` (None: twice ``timesteps``; agents.pipeline)
    max_timesteps: int | None = None
    extend_steps: int = 20000
    n_envs: int = 4  # parallel cars of the batched env feeding one replay buffer
    learning_rate: float = 7e-4
    buffer_size: int = 300000
    batch_size: int = 256
    gamma: float = 0.99
    n_steps: int = 1  # n-step returns in the critic targets (SB3's NStepReplayBuffer when > 1)
    tau: float = 0.01
    learning_starts: int = 2000
    train_freq: int = 1  # one batched step (n_envs transitions) ...
    gradient_steps: int = 2  # ... then this many gradient steps: 0.5 updates per transition
    net_arch: list[int] = field(default_factory=lambda: [128, 128])
    ent_coef: str | float = "auto_0.1"  # automatic temperature, initial value 0.1
    target_entropy: float = -2.0
    noise_std: float = 0.0  # extra correlated exploration noise on the actions (agents.training.CorrelatedNoise)
    noise_time: float = 0.3  # [s] its correlation time
    # environment side (UTurnEnv's defaults)
    control_period: float = 0.05  # [s]
    progress_weight: float = 1.0
    reference_speed: float = 20.0  # [m/s]
    crash_penalty: float = 10.0  # [s]
    random_starts: bool = True  # train on uturn_env.RANDOM_START (small start perturbations)
    start_speed_noise: float = 1.0  # [m/s] half-width of the training start-speed noise (RANDOM_START's is 1)
    start_distance_noise: float = 0.0  # [m] spread of the training starts down the road (reset option)
    # bookkeeping
    eval_freq: int = 5000  # env steps between deterministic evaluations
    eval_starts: int = 5  # randomised starts per evaluation, besides the nominal one
    checkpoint_freq: int = 10000  # env steps between checkpoints (model + replay buffer)
    threads: int = 1  # torch threads
    device: str = "cpu"
    init_from: str | None = None  # a checkpoint (model.zip) of another run whose weights start this one
    # OCP-assisted variant (agents.demos): 0 = pure RL, the default drivers
    demo_episodes: int = 0  # replays of the cell's optimum put into the replay buffer before the first update
    demo_action_noise: float = 0.1  # std of the action noise of the replays after the first (noise-free) one
    bc_steps: int = 2000  # behaviour-cloning steps of the actor on the demonstrations (only with demo_episodes)

    @property
    def variant(self) -> str:
        """"sac" (pure RL) or "sac-demo" (started from OCP demonstrations, see agents.demos)."""
        return "sac-demo" if self.demo_episodes else "sac"

    @property
    def timestep_cap(self) -> int:
        """The most env steps the pipeline's SAC stage runs: ``max_timesteps``, by default twice ``timesteps``."""
        return int(self.max_timesteps) if self.max_timesteps is not None else 2 * int(self.timesteps)

    @property
    def cell(self) -> str:
        return f"{self.tyre}-{self.layout}"

    def env_kwargs(self) -> dict[str, Any]:
        return {"tyre": self.tyre, "layout": self.layout, "control_period": self.control_period,
                "progress_weight": self.progress_weight, "reference_speed": self.reference_speed,
                "crash_penalty": self.crash_penalty}

    def start_options(self) -> dict[str, float] | None:
        """Reset options of the training env: RANDOM_START with this run's speed noise and distance spread."""
        if not self.random_starts:
            return None
        options = {**RANDOM_START, "speed_noise": float(self.start_speed_noise)}
        if self.start_distance_noise:
            options["distance_noise"] = float(self.start_distance_noise)
        return options

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)


def resolve(tyre: int, layout: str, overrides: dict[str, Any] | None = None,
            path: Path | None = None) -> TrainConfig:
    """:class:`TrainConfig`'s defaults, then the cell's block of the hyperparameter file, then ``overrides`` (None
    values skipped; ``path`` default: :data:`HYPERPARAMS`)."""
    get_tyre(tyre)
    path = Path(path or HYPERPARAMS)
    layout = get_layout(layout).name
    merged: dict[str, Any] = dict(cell_recipe(tyre, layout, path)["sac"])
    merged.update({k: v for k, v in (overrides or {}).items() if v is not None})
    merged.update(tyre=int(tyre), layout=layout)
    known = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(merged) - known)
    if unknown:
        raise ValueError(f"unknown hyperparameter(s) {unknown} in {path} or the command line; known: {sorted(known)}")
    config = TrainConfig(**merged)
    for name in ("timesteps", "n_envs", "batch_size", "buffer_size", "eval_freq", "checkpoint_freq", "threads",
                 "n_steps", "extend_steps"):
        if int(getattr(config, name)) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(config, name)!r}")
    if config.max_timesteps is not None and int(config.max_timesteps) < int(config.timesteps):
        raise ValueError(f"max_timesteps must be >= timesteps ({config.timesteps}), got {config.max_timesteps!r}")
    if int(config.demo_episodes) < 0 or int(config.bc_steps) < 0:
        raise ValueError(f"demo_episodes and bc_steps must be >= 0, got {config.demo_episodes!r}, "
                         f"{config.bc_steps!r}")
    if not (isinstance(config.gamma, (int, float)) and 0.0 < config.gamma <= 1.0):
        raise ValueError(f"gamma must be in (0, 1], got {config.gamma!r}")
    if not (isinstance(config.noise_time, (int, float)) and config.noise_time > 0):
        raise ValueError(f"noise_time must be a number > 0 [s], got {config.noise_time!r}")
    for name in ("start_speed_noise", "start_distance_noise", "demo_action_noise", "crash_penalty", "noise_std"):
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
            raise ValueError(f"{name} must be a number >= 0, got {value!r}")
    return config


def read_recipes(path: Path | None = None) -> dict[str, dict[str, Any]]:
    """The ``[cell.<tyre>-<layout>]`` blocks of the recipe file, each split into ``{"sac": {...}, "es": {...},
    "adapt": {...} or None}`` (None: no ``.adapt`` sub-table, the cell's pipeline has no adapt stage); ValueError
    on anything else in it (a ``[default]`` block would be a second home of the defaults, which are the
    dataclasses'). The field names of the ES and adapt tables are checked where those configurations are built
    (``agents.pipeline.recipe``). ``path`` default: :data:`HYPERPARAMS`, read at the call."""
    path = Path(path or HYPERPARAMS)
    try:
        table = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise ValueError(f"cannot read the recipe file {path}: {err}") from err
    extra = sorted(set(table) - {"cell"})
    if extra:
        raise ValueError(f"{path}: unexpected top-level key(s) {extra}; the file holds only [cell.<tyre>-<layout>] "
                         "blocks (per-cell overrides; the defaults are the dataclasses')")
    cells = table.get("cell", {})
    known = [f"{t}-{lay}" for t, lay in CELLS]
    unknown = sorted(set(cells) - set(known))
    if unknown:
        raise ValueError(f"{path}: unknown cell block(s) {unknown}; allowed are {', '.join(known)}")
    recipes = {}
    for cell, block in cells.items():
        tables = {k: v for k, v in block.items() if isinstance(v, dict)}
        odd = sorted(set(tables) - set(STAGE_TABLES))
        if odd:
            raise ValueError(f"{path}: [cell.{cell}] has unknown sub-table(s) {odd}; allowed are "
                             f"{', '.join(STAGE_TABLES)}")
        recipes[cell] = {"sac": {k: v for k, v in block.items() if k not in tables},
                         "es": dict(tables.get("es", {})), "adapt": tables.get("adapt")}
    return recipes


def cell_recipe(tyre: int, layout: str, path: Path | None = None) -> dict[str, Any]:
    """One cell's overrides (:func:`read_recipes`; a cell without a block: none, and no adapt stage)."""
    return read_recipes(path).get(f"{tyre}-{get_layout(layout).name}", {"sac": {}, "es": {}, "adapt": None})


def load_config(path: Path) -> TrainConfig:
    try:
        data = json.loads(Path(path).read_text())
        return TrainConfig(**data)
    except (OSError, json.JSONDecodeError, TypeError) as err:
        raise ValueError(f"{path} is not a valid training config: {err}") from err


def cpu_time() -> float:
    """CPU seconds of this process and of its finished child processes (the C compiler of new models)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def repo_relative(path: Path) -> Path:
    """``path`` relative to the repository when inside it (recorded commands then work on any clone)."""
    try:
        return Path(path).resolve().relative_to(Path(__file__).resolve().parents[1])
    except ValueError:
        return Path(path)
