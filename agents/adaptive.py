"""Adaptive drivers: an actor told the car's model errors, then an estimator that reads them from what it sees.

    python -m agents.adaptive --from agents/models/sac-es/tyre4_awd --out runs/adaptive_tyre4_awd

Why: a driver that does not know the car it drives has to be safe on every car of the envelope at once, so it is
slow on the nominal one (results/tradeoff.md: every faster point of a default driver loses runs of the robustness
set, on more grip as often as on less). Three stages from a trained driver (a ``sac-es`` folder):

1. **privileged**: the actor's input is extended by :data:`FEATURES` (the mass, yaw-inertia and friction errors of
   the car, each scaled by the envelope's half-width, so 0 on the nominal car; :func:`model_features`), the new
   first-layer weights start at zero (iteration 0 is the source driver), and the robust ES of
   :mod:`agents.finetune` (pool models, envelope starts, sensor noise, hard cases, the nominal time the objective)
   runs with the true features of each car.
2. **estimator**: an MLP maps the last ``history`` control steps of (noisy observation, previous action) to the
   features; it is fitted by least squares to the true features on runs in the training envelope, first driven
   by the privileged actor, then (DAgger) by the actor with the estimator in the loop, the runs of all rounds
   pooled.
3. **student**: the same ES again with the features replaced by the estimator's output (estimator fixed), so the
   actor learns to drive with the estimate it will have.

The kept actor of each ES stage is the best evaluation of the driver as it drives (nominal Table-3 time, after
finishing every validation case: the 8 corners of the training envelope's model box and ``validation`` cases
drawn from the test envelope, :func:`agents.finetune.validation_cases`). The result (``driver/``) is an
:class:`AdaptiveDriver`: numpy in, numpy out, ``reset()`` between runs, told nothing but the observations.

Pure RL like the rest: the only training signals are the env's outcomes and, for the estimator, the model errors
the trainer set (never the optimum). Each stage checkpoints; ``--resume`` continues an ES stage from its last
evaluation and the estimator stage from its last finished round (its runs are driven again, seeded).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from uturn_env import RANDOM_START, UTurnEnv
from uturn_env.backend import NUMPY
from uturn_env.dynamics import SS
from uturn_env.episode import FINISHED, OBSERVATION_SIZE, RUNNING, edge_distance
from uturn_env.evaluation import rollout
from uturn_env.files import write_atomic
from uturn_env.params import Perturbation
from uturn_env.robustness import ENVELOPE, Case, Envelope
from uturn_env.simulate import DEFAULT_TRIG
from uturn_env.vector import UTurnVectorEnv

from .config import TrainConfig, cpu_time, load_config, repo_relative
from .finetune import (
    ActorVector,
    Adam,
    BatchedActor,
    ESConfig,
    candidate_costs,
    es_gradient,
    iteration_starts,
    mine_hard_cases,
    training_models,
    unfinished_cost,
    validation_cases,
    with_hard_cases,
)

#: The privileged inputs, in order: the Perturbation scales, each as (scale - 1) / the test envelope's half-width.
FEATURES = (("mass_scale", "mass"), ("inertia_scale", "yaw_inertia"), ("friction_scale", "friction"))
N_FEATURES = len(FEATURES)
Layers = list[tuple[np.ndarray, np.ndarray]]  # an MLP's (weight (out, in), bias (out,)) per layer
DRIVER_FILE = "adaptive.npz"


def model_features(model: Perturbation, envelope: Envelope = ENVELOPE) -> np.ndarray:
    """The privileged inputs of a car: 0 on the nominal car, +-1 at the test envelope's edges."""
    return np.array([(getattr(model, scale) - 1.0) / getattr(envelope, half) for scale, half in FEATURES])


@dataclass
class AdaptConfig:
    """Settings of one adaptive run (saved as ``adaptive.json``). The ES settings not named here are
    :class:`agents.finetune.ESConfig`'s defaults (pool, envelope, hard cases, ...), without its plain phase.

    The defaults are the pipeline's adapt stage (``python train.py --es-iterations 1200 --adapt``,
    :mod:`agents.pipeline`): 1600 privileged and 400 student iterations, as many robust iterations after the plain
    phase as the budget was meant to hold (measured: two of three cells over the 60 CPU-minutes; README training
    section). results/adaptation.md was made from the shipped drivers with 1500 and 500; its rows record their
    settings. ``rollout_trig`` is the population rollouts' sin, cos and atan, as ``ESConfig.rollout_trig`` (the
    privileged and student iterations and their hard-case mining; the estimator's runs and every evaluation use
    the default env). ``feature_noise`` > 0 makes the privileged stage's training runs (not its evaluations, the
    estimator's runs or the student stage) see the car's features with errors, as the estimator's are: each run's
    features off by a constant drawn from N(0, feature_noise) per feature and each step's by a further
    N(0, feature_noise) draw (in the features' units, where +-1 is the test envelope's edge), so that the actor
    does not lean on features more exact than an estimate (measured: in every envelope-draw run that the dirt- and
    gravel-RWD adaptive drivers left the road in, their actors told the true car finished)."""

    privileged_iterations: int = 1600
    student_iterations: int = 400
    history: int = 20
    rounds: int = 3
    collect_models: int = 120
    collect_starts: int = 8
    epochs: int = 30
    hidden: int = 128
    validation: int = 60
    population: int = 48
    starts: int = 6
    sigma: float = 0.01
    lr: float = 0.001
    perturbed_weight: float = 0.1
    model_pool: int = 16
    eval_every: int = 10
    seed: int = 0
    rollout_trig: str = DEFAULT_TRIG
    feature_noise: float = 0.0

    def check(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type == "str":
                continue  # rollout_trig: checked by ESConfig (self.es() below)
            if f.type == "int":
                low = 0 if f.name in ("privileged_iterations", "student_iterations", "seed") else 1
                if isinstance(value, bool) or not isinstance(value, int) or value < low:
                    raise ValueError(f"{f.name} must be an integer >= {low}, got {value!r}")
            elif isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value)
                                                 and (value >= 0 if f.name in ZERO_ALLOWED else value > 0)):
                raise ValueError(f"{f.name} must be a number {'>= 0' if f.name in ZERO_ALLOWED else '> 0'}, "
                                 f"got {value!r}")
        if self.population % 2:
            raise ValueError(f"population must be even (antithetic pairs), got {self.population}")
        self.es()

    def es(self) -> ESConfig:
        es = ESConfig(plain_iterations=0, population=self.population, starts=self.starts, sigma=self.sigma,
                      lr=self.lr, perturbed_weight=self.perturbed_weight, eval_every=self.eval_every,
                      model_pool=self.model_pool, seed=self.seed, rollout_trig=self.rollout_trig)
        es.check()
        return es


ZERO_ALLOWED = ("feature_noise",)  # the number settings that may be 0 (off); the others must be > 0


#: Options added to AdaptConfig after runs began to save their settings (``adaptive.json``, a driver's meta.json):
#: the value that reproduces a run saved before the option existed (as ``agents.finetune.LATER_OPTIONS``).
LATER_OPTIONS: dict[str, Any] = {"feature_noise": 0.0}


# ---------------------------------------------------------------------------------------------- networks (numpy)
def mlp(layers: list[tuple[np.ndarray, np.ndarray]], x: np.ndarray, squash: bool) -> np.ndarray:
    """ReLU MLP on rows of ``x``: layers [(weight (out, in), bias (out,))]; tanh on the output with ``squash``."""
    h = x
    for i, (w, b) in enumerate(layers):
        h = h @ w.T + b
        if i < len(layers) - 1:
            h = np.maximum(h, 0.0)
    return np.tanh(h) if squash else h


class History:
    """The last ``steps`` rows of (observation as seen, previous action) of ``cars`` cars, zeros before the start."""

    def __init__(self, cars: int, steps: int) -> None:
        self.rows = np.zeros((cars, steps, OBSERVATION_SIZE + 2))
        self.previous = np.zeros((cars, 2))

    def push(self, seen: np.ndarray) -> np.ndarray:
        self.rows[:, :-1] = self.rows[:, 1:]
        self.rows[:, -1, :OBSERVATION_SIZE] = seen
        self.rows[:, -1, OBSERVATION_SIZE:] = self.previous
        return self.rows.reshape(len(self.rows), -1)

    def acted(self, action: np.ndarray) -> None:
        self.previous = np.asarray(action, dtype=np.float64).reshape(self.previous.shape)


def extended_actor(state: dict[str, Any]) -> tuple[ActorVector, np.ndarray]:
    """The weight vector of an SB3 actor state dict with :data:`N_FEATURES` more inputs (zero weights)."""
    import torch

    state = {k: v.detach().clone() for k, v in state.items()}
    w = state["latent_pi.0.weight"]
    state["latent_pi.0.weight"] = torch.cat([w, torch.zeros(w.shape[0], N_FEATURES, dtype=w.dtype)], 1)
    vector = ActorVector(state)
    return vector, vector.flatten(state)


class AdaptiveDriver:
    """An actor on (observation, features) with the features from ``estimator`` (layers on the flattened
    :class:`History`), or, for training, given: ``features`` set per run (privileged mode, ``estimator`` None)."""

    def __init__(self, actor: Layers, estimator: Layers | None, history: int) -> None:
        self.actor, self.estimator, self.history_steps = actor, estimator, history
        self.config: TrainConfig | None = None  # set by load: its control period is the one the driver declares
        self.meta: dict[str, Any] = {}
        self.features = np.zeros(N_FEATURES)
        self.reset()

    def reset(self) -> None:
        self.history = History(1, self.history_steps)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        seen = np.asarray(obs, dtype=np.float64).reshape(1, -1)
        window = self.history.push(seen)
        features = mlp(self.estimator, window, False) if self.estimator is not None else self.features[None]
        action = mlp(self.actor, np.concatenate([seen, features], 1), True)
        self.history.acted(action)
        return action[0].astype(np.float32)

    def save(self, folder: Path, config: TrainConfig, meta: dict[str, Any]) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, Any] = {"history": self.history_steps}
        for name, layers in (("actor", self.actor), ("estimator", self.estimator or [])):
            for i, (w, b) in enumerate(layers):
                arrays[f"{name}{i}_w"], arrays[f"{name}{i}_b"] = w, b
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        write_atomic(folder / DRIVER_FILE, buffer.getvalue())
        write_atomic(folder / "config.json", config.to_json())
        write_atomic(folder / "meta.json", json.dumps(meta, indent=2, default=float))

    @classmethod
    def load(cls, folder: str | Path) -> AdaptiveDriver:
        folder = Path(folder)
        if not (folder / DRIVER_FILE).exists():
            raise FileNotFoundError(f"no adaptive driver in {folder} (expected {DRIVER_FILE} and config.json)")
        with np.load(folder / DRIVER_FILE) as data:
            def layers(name: str) -> Layers:
                count = sum(1 for k in data.files if k.startswith(name) and k.endswith("_w"))
                return [(data[f"{name}{i}_w"], data[f"{name}{i}_b"]) for i in range(count)]
            actor, estimator, history = layers("actor"), layers("estimator"), int(data["history"])
        driver = cls(actor, estimator or None, history)
        driver.config = load_config(folder / "config.json")
        driver.meta = json.loads((folder / "meta.json").read_text()) if (folder / "meta.json").exists() else {}
        return driver


def actor_layers_of(vector: ActorVector, theta: np.ndarray) -> Layers:
    return [(w[0], b[0]) for w, b in vector.split(theta)]


# ---------------------------------------------------------------------------------------------- batched rollouts
def population_costs(vec: UTurnVectorEnv, thetas_layers: BatchedActor, candidates: int, seeds: list[int],
                     options: dict[str, Any] | None, obs_noise: float, noise_seed: int, features: np.ndarray,
                     estimator: Layers | None,
                     history: int, nearest_out: np.ndarray | None = None,
                     record: Layers | None = None, feature_noise: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`agents.finetune.population_costs` (costs and finished, (P, K)) for actors on (observation,
    features): the car's true ``features`` or, with ``estimator``, its estimate from each car's own history.
    ``nearest_out`` (P, K), if given, receives each run's smallest axle distance to a road edge before its end;
    ``record``, if given, gets (history windows, true features) of the running cars at every step (float32).
    ``feature_noise`` (given features only): the actors see them off by a per-run and a per-step Gaussian error of
    that standard deviation each (:class:`AdaptConfig`), the same errors for every candidate on a start (as the
    starts are); ``record`` keeps the true ones."""
    p, k = candidates, len(seeds)
    n = p * k
    obs, _ = vec.reset(seed=[s for _ in range(p) for s in seeds], options=options)
    noise = np.random.default_rng([noise_seed, 11]) if obs_noise else None
    track = estimator is not None or record is not None  # the history is read only then
    past = History(n, history)
    cost, finished, active = np.zeros(n), np.zeros(n, dtype=bool), np.ones(n, dtype=bool)
    given = np.broadcast_to(features, (n, N_FEATURES))
    blur = np.random.default_rng([noise_seed, 13]) if feature_noise and estimator is None else None
    offset = np.tile(blur.normal(0.0, feature_noise, (k, N_FEATURES)), (p, 1)) if blur is not None else None
    nearest = np.full(n, np.inf)
    while active.any():
        seen = obs.astype(np.float64)
        if noise is not None:
            seen = seen + noise.normal(0.0, obs_noise, seen.shape)
        if track:
            window = past.push(seen)
            if record is not None:
                record.append((window[active].astype(np.float32), given[active].astype(np.float32)))
        f = mlp(estimator, window, False) if estimator is not None else given
        if blur is not None:
            f = f + offset + np.tile(blur.normal(0.0, feature_noise, (k, N_FEATURES)), (p, 1))
        act = thetas_layers(np.concatenate([seen, f], 1).reshape(p, k, -1)).reshape(n, -1)
        if track:
            past.acted(act)
        cars = np.flatnonzero(active)
        obs[cars], code, times, state, truncated = vec.step_cars(act[cars], cars)
        ended = (code != RUNNING) | truncated
        if nearest_out is not None:
            edge = edge_distance(list(state.T), vec.model, vec.road, NUMPY)
            nearest[cars] = np.where(ended, nearest[cars], np.minimum(nearest[cars], edge))
        ok = ended & (code == FINISHED)
        cost[cars[ok]] = times[ok]
        failed = ended & ~ok
        cost[cars[failed]] = unfinished_cost(state[failed, SS], vec.road.length)
        finished[cars[ok]] = True
        active[cars[ended]] = False
    if nearest_out is not None:
        nearest_out[...] = nearest.reshape(p, k)
    return cost.reshape(p, k), finished.reshape(p, k)


class Runner:
    """The cars of one cell's run: the pool of training models, batched envs per (model, cars), the validation
    cases, and the evaluation of a driver as it drives."""

    def __init__(self, config: TrainConfig, adapt: AdaptConfig) -> None:
        self.config, self.adapt, self.es = config, adapt, adapt.es()
        self.envelope = self.es.training_envelope()
        self.pool = training_models(self.envelope, self.es.model_pool, self.es.seed)
        self.cases = validation_cases(adapt.validation, corners=self.envelope)
        self._vecs: dict[tuple[int, int], UTurnVectorEnv] = {}
        self.env_steps = self.episodes = 0

    def vec(self, model: int, cars: int) -> UTurnVectorEnv:
        """The batched env of ``cars`` cars of pool model ``model`` (-1: the cell's own car), built once."""
        if (model, cars) not in self._vecs:
            kwargs = self.config.env_kwargs()
            if model >= 0:
                kwargs = {**kwargs, **self.pool[model].env_kwargs(self.config.tyre)}
            self._vecs[model, cars] = UTurnVectorEnv(cars, **{**kwargs, "trig": self.es.rollout_trig})
        return self._vecs[model, cars]

    def rollouts(self, vector: ActorVector, thetas: np.ndarray, starts: list[tuple[int, int]],
                 estimator: Layers | None,
                 nearest: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Every candidate on ``starts`` (model, seed) as in :mod:`agents.finetune`: model -1 the Table 3 start on
        the cell's car, j >= 0 the pool model j from an envelope start with sensor noise. ``nearest`` (P, K), if
        given, receives the runs' smallest edge distances."""
        batched = BatchedActor(vector.split(thetas))
        shape = (len(thetas), len(starts))
        costs, finished = np.zeros(shape), np.zeros(shape, dtype=bool)
        for model in sorted({m for m, _ in starts}):
            index = [k for k, (m, _) in enumerate(starts) if m == model]
            perturbed = model >= 0
            vec = self.vec(model, len(thetas) * len(index))
            edge = np.zeros((len(thetas), len(index)))
            costs[:, index], finished[:, index] = population_costs(
                vec, batched, len(thetas), [starts[k][1] for k in index],
                self.envelope.start_options() if perturbed else None,
                self.envelope.obs_noise if perturbed else 0.0, starts[index[0]][1],
                model_features(self.pool[model]) if perturbed else np.zeros(N_FEATURES), estimator,
                self.adapt.history, edge if nearest is not None else None,
                feature_noise=self.adapt.feature_noise if estimator is None else 0.0)
            if nearest is not None:
                nearest[:, index] = edge
            self.env_steps += int(vec.steps.sum())
            self.episodes += vec.num_envs
        return costs, finished

    def evaluate(self, driver: AdaptiveDriver, stop_on_fail: bool = True,
                 beat: float | None = None) -> dict[str, Any]:
        """Nominal Table 3 time and gap, then the validation cases (stops at the first run not finished). With
        ``beat`` [s] the validation cases are driven only when the nominal run finishes faster than that: a slower
        driver cannot become the kept one (:func:`kept`), so the same actor is kept; ``validation_finished`` is
        None then."""
        from .training import optimum_time

        nominal = rollout(UTurnEnv(**self.config.env_kwargs()), driver, seed=0)
        time_ = nominal.time if nominal.finished else math.nan
        best = optimum_time(self.config.tyre, self.config.layout)
        finished: int | None = None
        if beat is None or time_ < beat:
            finished = 0
            for case in self.cases:
                ok = drive_case(driver, case, self.config)
                finished += ok
                if not ok and stop_on_fail:
                    break
        return {"time": time_, "gap_percent": 100 * (time_ / best - 1) if best else math.nan,
                "validation_finished": finished, "validation_cases": len(self.cases),
                "termination": nominal.termination}


def drive_case(driver: AdaptiveDriver, case: Case, config: TrainConfig) -> bool:
    """One robustness case (its model, start and sensor noise); a privileged driver is told the case's model."""
    driver.features = model_features(case.model)
    return rollout(case.env(config.tyre, config.layout, config.control_period), driver, seed=case.seed,
                   options=case.options).finished


def kept(result: dict[str, Any]) -> float:
    """Higher is better: every validation case finished, then the nominal time (-inf otherwise, and where the cases
    were not driven)."""
    finished = result["validation_finished"]
    if finished is None or finished < result["validation_cases"] or not math.isfinite(result["time"]):
        return -math.inf
    return -result["time"]


# ----------------------------------------------------------------------------------------------------- ES stage
def es_stage(name: str, out: Path, runner: Runner, vector: ActorVector, theta: np.ndarray, iterations: int,
             estimator: Layers | None, resume: bool, log: Any) -> np.ndarray:
    """One ES stage (privileged with ``estimator`` None, else the student); returns the kept weights. Checkpoint
    ``<name>.npz`` at every evaluation; the kept weights in ``<name>_best.npy``, the evaluations in
    ``<name>.jsonl``."""
    es, adapt = runner.es, runner.adapt
    state_file, best_file, history_file = out / f"{name}.npz", out / f"{name}_best.npy", out / f"{name}.jsonl"
    adam = Adam(vector.size, es.lr)
    start, cpu_before, wall_before = 0, 0.0, 0.0
    hard: list[tuple[int, int]] = []

    def make_driver(weights: np.ndarray) -> AdaptiveDriver:
        return AdaptiveDriver(actor_layers_of(vector, weights), estimator, adapt.history)

    c0, w0 = cpu_time(), time.perf_counter()  # the first evaluation counts too
    if resume and state_file.exists():
        with np.load(state_file) as data:
            theta, adam.m, adam.v, adam.t = data["theta"], data["m"], data["v"], int(data["t"])
            start, best_score, cpu_before = int(data["iteration"]), float(data["best_score"]), float(data["cpu"])
            wall_before = float(data["wall"]) if "wall" in data else 0.0
            hard = [(int(m), int(s)) for m, s in data["hard"]]
            runner.env_steps, runner.episodes = int(data["env_steps"]), int(data["episodes"])
        best = np.load(best_file)
        log(f"[{name}] resuming at iteration {start}")
    else:
        result = runner.evaluate(make_driver(theta))
        best_score, best = kept(result), theta.copy()
        write_atomic(best_file, _npy(best))
        write_atomic(history_file, json.dumps({"iteration": 0, **result, "kept": True}) + "\n")
        log(f"[{name} {0:5d}] {_summary(result)}")
    for iteration in range(start, iterations):
        if es.hard_cases and iteration % es.eval_every == 0:
            def drive(cases: list[tuple[int, int]], weights: np.ndarray = theta) -> tuple[np.ndarray, ...]:
                nearest = np.zeros((1, len(cases)))
                costs, finished = runner.rollouts(vector, weights[None], cases, estimator, nearest)
                return finished[0], nearest[0], costs[0]
            hard = mine_hard_cases(drive, hard, es, iteration)
        rng = np.random.default_rng([es.seed, iteration, 41 if estimator is None else 43])
        eps = rng.standard_normal((es.population // 2, vector.size))
        thetas = np.concatenate([theta + es.sigma * eps, theta - es.sigma * eps])
        starts = with_hard_cases(iteration_starts(rng, es, iteration), hard, es, iteration)
        costs, finished = runner.rollouts(vector, thetas, starts, estimator)
        theta = theta + adam.step(es_gradient(eps, candidate_costs(costs, starts, es.perturbed_weight), es.sigma))
        if (iteration + 1) % es.eval_every == 0 or iteration + 1 == iterations:
            result = runner.evaluate(make_driver(theta), beat=-best_score if math.isfinite(best_score) else None)
            better = kept(result) > best_score
            if better:
                best_score, best = kept(result), theta.copy()
                write_atomic(best_file, _npy(best))
            cpu = cpu_before + cpu_time() - c0
            line = {"iteration": iteration + 1, **result, "kept": better, "population_finished":
                    float(finished.mean()), "cpu_s": round(cpu, 1)}
            write_atomic(history_file, (history_file.read_text() if history_file.exists() else "")
                         + json.dumps(line) + "\n")
            buffer = io.BytesIO()
            np.savez(buffer, theta=theta, m=adam.m, v=adam.v, t=adam.t, iteration=iteration + 1,
                     best_score=best_score, cpu=cpu, wall=wall_before + time.perf_counter() - w0,
                     hard=np.array(hard, dtype=np.int64).reshape(-1, 2),
                     env_steps=runner.env_steps, episodes=runner.episodes)
            write_atomic(state_file, buffer.getvalue())
            log(f"[{name} {iteration + 1:5d}] {_summary(result)}{'  *kept*' if better else ''}")
    return best


def _stage_record(checkpoint: Path) -> dict[str, float | None]:
    """CPU and wall seconds (carried over resumes, to the last checkpoint; the evaluations included), env steps and
    episodes of an ES stage."""
    if not checkpoint.exists():  # a stage of 0 iterations
        return {"cpu_seconds": 0.0, "wall_seconds": 0.0, "env_steps": 0, "episodes": 0}
    with np.load(checkpoint) as data:
        return {"cpu_seconds": float(data["cpu"]), "wall_seconds": float(data["wall"]) if "wall" in data else None,
                "env_steps": int(data["env_steps"]), "episodes": int(data["episodes"])}


def estimator_record(out: Path, adapt: AdaptConfig) -> dict[str, float]:
    """CPU seconds, env steps and episodes of the estimator stage's rounds (their ``estimator<r>.npz``; a round
    resumed is counted as first run: its runs are driven again, seeded, and not counted twice)."""
    record: dict[str, Any] = {"cpu_seconds": 0.0, "wall_seconds": 0.0, "env_steps": 0, "episodes": 0}
    for r in range(adapt.rounds):
        with np.load(out / f"estimator{r}.npz") as data:
            record["cpu_seconds"] += float(data["cpu"])
            record["wall_seconds"] = None if "wall" not in data or record["wall_seconds"] is None \
                else record["wall_seconds"] + float(data["wall"])
            record["env_steps"] += int(data["env_steps"]) if "env_steps" in data else 0
            record["episodes"] += int(data["episodes"]) if "episodes" in data else 0
    return record


def _npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def _summary(result: dict[str, Any]) -> str:
    from .training import format_result

    if result["validation_finished"] is None:
        return f"{format_result(result)}  validation not driven (not faster than the kept one)"
    return (f"{format_result(result)}  validation {result['validation_finished']}/"
            f"{result['validation_cases']}")


# ----------------------------------------------------------------------------------------------- estimator stage
def collect(config: TrainConfig, adapt: AdaptConfig, vector: ActorVector, theta: np.ndarray,
            estimator: Layers | None, round_: int) -> tuple[np.ndarray, np.ndarray]:
    """Round ``round_``'s runs for the estimator: ``collect_starts`` envelope starts with sensor noise on each of
    ``collect_models`` models drawn from the training envelope, and as many runs per model on the nominal car from
    ``RANDOM_START`` for every 8 models (the estimate must also say "nominal"); driven by the actor with the true
    features (``estimator`` None) or the estimate. Returns the history windows and true features of every step."""
    envelope = adapt.es().training_envelope()
    batched = BatchedActor(vector.split(theta[None]))
    record: list[tuple[np.ndarray, np.ndarray]] = []
    models: list[Perturbation | None] = [envelope.sample_model(np.random.default_rng([adapt.seed, round_, 77, j]))
                                         for j in range(adapt.collect_models)]
    models += [None] * max(adapt.collect_models // 8, 1)
    for j, model in enumerate(models):
        kwargs = config.env_kwargs() if model is None else {**config.env_kwargs(), **model.env_kwargs(config.tyre)}
        vec = UTurnVectorEnv(adapt.collect_starts, **kwargs)
        seeds = [int(s) for s in np.random.default_rng([adapt.seed, round_, 78, j]).integers(
            COLLECT_SEEDS[0], COLLECT_SEEDS[1], adapt.collect_starts)]
        population_costs(vec, batched, 1, seeds, RANDOM_START if model is None else envelope.start_options(),
                         envelope.obs_noise, seeds[0], np.zeros(N_FEATURES) if model is None
                         else model_features(model), estimator, adapt.history, record=record)
    return np.concatenate([x for x, _ in record]), np.concatenate([y for _, y in record])


def collected_episodes(adapt: AdaptConfig) -> int:
    """The runs of one round of :func:`collect` (its env steps are the samples it records, one per car and step)."""
    return (adapt.collect_models + max(adapt.collect_models // 8, 1)) * adapt.collect_starts


COLLECT_SEEDS = (5 * 10**6, 6 * 10**6)  # start seeds of the estimator's runs: outside every other range


def fit(windows: np.ndarray, targets: np.ndarray, adapt: AdaptConfig, start: Layers | None,
        epochs: int, round_: int) -> tuple[list[tuple[np.ndarray, np.ndarray]], float]:
    """Least-squares fit of the estimator MLP (from ``start``'s weights if given); returns its layers and the
    final epoch's mean squared error. One torch thread, as every training process of the project."""
    import torch

    torch.set_num_threads(1)
    torch.manual_seed(adapt.seed * 1000 + round_)
    net = torch.nn.Sequential(torch.nn.Linear(windows.shape[1], adapt.hidden), torch.nn.ReLU(),
                              torch.nn.Linear(adapt.hidden, adapt.hidden), torch.nn.ReLU(),
                              torch.nn.Linear(adapt.hidden, N_FEATURES))
    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    if start is not None:
        with torch.no_grad():
            for layer, (w, b) in zip(linears, start):
                layer.weight.copy_(torch.from_numpy(w))
                layer.bias.copy_(torch.from_numpy(b))
    optimiser = torch.optim.Adam(net.parameters(), lr=1e-3)
    x, y = torch.from_numpy(windows), torch.from_numpy(targets)
    order = torch.Generator().manual_seed(adapt.seed * 1000 + round_)
    mse = math.nan
    for _ in range(epochs):
        total = 0.0
        for batch in torch.randperm(len(x), generator=order).split(512):
            loss = ((net(x[batch]) - y[batch]) ** 2).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * len(batch)
        mse = total / len(x)
    return [(m.weight.detach().double().numpy().copy(), m.bias.detach().double().numpy().copy()) for m in linears], mse


def estimator_stage(out: Path, config: TrainConfig, adapt: AdaptConfig, vector: ActorVector, theta: np.ndarray,
                    resume: bool, log: Any) -> Layers:
    """``rounds`` rounds of collection and fit (:func:`collect`, :func:`fit`): round 0 driven with the true
    features, the later ones with the previous round's estimator; every fit on the runs of all rounds so far.
    ``estimator<r>.npz`` after each round; a resumed stage drives the finished rounds' runs again (seeded, the
    same runs) and goes on from the last saved estimator."""
    estimator: Layers | None = None
    windows: list[np.ndarray] = []
    targets: list[np.ndarray] = []
    for round_ in range(adapt.rounds):
        saved = out / f"estimator{round_}.npz"
        c0, w0 = cpu_time(), time.perf_counter()
        x, y = collect(config, adapt, vector, theta, estimator, round_)
        windows.append(x)
        targets.append(y)
        if resume and saved.exists():
            with np.load(saved) as data:
                estimator = [(data[f"w{i}"], data[f"b{i}"]) for i in range(3)]
            log(f"[estimator round {round_}] read back {saved.name}")
            continue
        epochs = adapt.epochs if round_ == 0 else max(adapt.epochs // 2, 1)
        estimator, mse = fit(np.concatenate(windows), np.concatenate(targets), adapt, estimator, epochs, round_)
        error = np.sqrt(((mlp(estimator, x, False) - y) ** 2).mean(axis=0))
        arrays: dict[str, Any] = {"mse": mse, "rmse": error, "cpu": cpu_time() - c0,
                                  "wall": time.perf_counter() - w0, "env_steps": len(y),
                                  "episodes": collected_episodes(adapt)}
        for i, (w, b) in enumerate(estimator):
            arrays[f"w{i}"], arrays[f"b{i}"] = w, b
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        write_atomic(saved, buffer.getvalue())
        log(f"[estimator round {round_}] {len(np.concatenate(targets))} samples, fit mse {mse:.4f}, this round's "
            f"rms error per feature {', '.join(f'{n} {e:.3f}' for (_, n), e in zip(FEATURES, error))}")
    assert estimator is not None
    return estimator


# ------------------------------------------------------------------------------------------------- the pipeline
def adapt(source: str | Path, out: str | Path, config: AdaptConfig | None = None, resume: bool = False,
          log: Any = print, command: str | None = None) -> dict[str, Any]:
    """All three stages from the driver folder ``source`` into ``out``; the driver in ``out/driver``. Returns
    its evaluation (nominal gap and every validation case driven)."""
    import torch

    from . import SACDriver

    torch.set_num_threads(1)
    out = Path(out)
    settings_file = out / "adaptive.json"
    if resume:
        if not settings_file.exists():
            raise FileNotFoundError(f"--resume: no adaptive.json in {out}; start without --resume")
        saved = json.loads(settings_file.read_text())
        source, config = saved["source"], AdaptConfig(**{**LATER_OPTIONS, **saved["settings"]})
    elif out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} already holds a run; pass --resume to continue it or another --out")
    adapt_config = config or AdaptConfig()
    adapt_config.check()
    sac = SACDriver(source)
    out.mkdir(parents=True, exist_ok=True)
    if not resume:
        write_atomic(settings_file, json.dumps({"source": str(repo_relative(Path(source))), "command": command,
                                                "settings": asdict(adapt_config)}, indent=2))
    vector, theta = extended_actor(sac.policy.actor.state_dict())
    runner = Runner(sac.config, adapt_config)
    c0, w0 = cpu_time(), time.perf_counter()
    theta = es_stage("privileged", out, runner, vector, theta, adapt_config.privileged_iterations, None, resume, log)
    estimator = estimator_stage(out, sac.config, adapt_config, vector, theta, resume, log)
    runner.env_steps = runner.episodes = 0
    theta = es_stage("student", out, runner, vector, theta, adapt_config.student_iterations, estimator, resume, log)
    stages: dict[str, dict[str, Any]] = {name: _stage_record(out / f"{name}.npz") for name in ("privileged", "student")}
    stages["estimator"] = estimator_record(out, adapt_config)
    driver = AdaptiveDriver(actor_layers_of(vector, theta), estimator, adapt_config.history)
    c1, w1 = cpu_time(), time.perf_counter()
    result = runner.evaluate(driver, stop_on_fail=False)
    stages["evaluation"] = {"cpu_seconds": cpu_time() - c1, "wall_seconds": time.perf_counter() - w1,
                            "env_steps": 0, "episodes": 0}  # the final driver on every validation case
    meta = {"command": command, "source": str(repo_relative(Path(source))), "variant": "adaptive",
            "settings": asdict(adapt_config), "stages": stages,
            "cpu_seconds": sum(float(v["cpu_seconds"]) for v in stages.values()),
            "cpu_seconds_this_process": cpu_time() - c0, "wall_seconds_this_process": time.perf_counter() - w0,
            "result": result}
    driver.save(out / "driver", sac.config, meta)
    write_atomic(out / "driver" / "result.json", json.dumps(result, indent=2, default=float))
    log(f"[adaptive] {_summary(result)} -> {out / 'driver'}")
    return result


def main(argv: list[str] | None = None) -> None:
    import shlex
    import sys

    defaults = AdaptConfig()
    p = argparse.ArgumentParser(prog="python -m agents.adaptive", description=__doc__.split("\n\n")[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--from", dest="source", required=True, help="a driver folder (e.g. agents/models/sac-es/tyre4_awd)")
    p.add_argument("--out", type=Path, required=True, help="the run folder (the driver ends in OUT/driver)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out (its saved settings)")
    for f in fields(AdaptConfig):
        p.add_argument(f"--{f.name.replace('_', '-')}", type={"int": int, "str": str}.get(str(f.type), float),
                       default=getattr(defaults, f.name), help=f"(default {getattr(defaults, f.name)})")
    args = p.parse_args(argv)
    config = AdaptConfig(**{f.name: getattr(args, f.name) for f in fields(AdaptConfig)})
    try:
        config.check()
    except ValueError as err:
        p.error(str(err))
    command = "python -m agents.adaptive " + " ".join(shlex.quote(a) for a in (argv if argv is not None
                                                                                else sys.argv[1:]))
    adapt(args.source, args.out, config, resume=args.resume, command=command)


if __name__ == "__main__":
    main()
