"""Evolution-strategies fine-tuning of a trained SAC actor on the manoeuvre time: the ``sac-es`` drivers.

    python train.py --tyre 1 --layout awd                      # stage 2 of the pipeline (agents.pipeline)
    python train.py --tyre 1 --layout awd --stage es --from agents/models/tyre1_awd   # fine-tune a given driver

Why: SAC's critics learn the value of the stochastic policy through a function approximator; the kept actors
settle tens of per cent above the optimum (``results/training.md``, "after SAC").
Here the deterministic actor is improved directly on what the benchmark scores, with no critic in between:
antithetic evolution strategies (Salimans et al., 2017) over all actor weights, fitness = mean cost over a batch
of starts (fresh every iteration, the same for the whole population; for the robust drivers drawn with model
errors, wide starts and sensor noise from an envelope, each such start weighted ``perturbed_weight`` against the
nominal one, :class:`ESConfig`):
the manoeuvre time of a finished run, ``UNFINISHED_COST - 10 s * distance covered / L`` (20-30 s, worse than any
finish) of a run that did not finish. Centered-rank fitness shaping, Adam. Every ``eval_every`` iterations the mean
weights are evaluated like the SAC training does (nominal start + seeded randomised starts, the float32 torch
actor); the kept policy (``best/``) is the best of those under the same rule (finish every start first, then the
nominal time). An evaluation stops as soon as it cannot beat the kept actor even by finishing every run still to
go (``evaluate(..., beat=...)``: at once when its nominal time is too slow, else at the first validation run it
does not finish; its ``finish_rate`` in ``es.csv`` is then NaN, ``finish -`` in the log): the same actor is kept,
for less CPU time.

Still pure RL: the only signal is the environment's outcome of each run (time / crash); no OCP data. The whole
population runs as one batched env (``uturn_env.UTurnVectorEnv``): one car per (candidate, start).
"""

from __future__ import annotations

import io
import json
import math
import time
from dataclasses import asdict, dataclass, field, fields
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from uturn_env import RANDOM_START
from uturn_env.backend import NUMPY
from uturn_env.dynamics import SS
from uturn_env.episode import FINISHED, RUNNING, edge_distance
from uturn_env.files import write_atomic
from uturn_env.params import Perturbation
from uturn_env.robustness import ENVELOPE, Case, Envelope
from uturn_env.simd import TRIGS
from uturn_env.simulate import DEFAULT_TRIG
from uturn_env.vector import UTurnVectorEnv

from .config import TrainConfig, cpu_time, repo_relative

UNFINISHED_COST = 30.0  # [s] cost of a run that ends before the finish line, minus 10 s * covered share of L
CHECKPOINT = "es_state.npz"


def actor_layers(state: dict[str, Any]) -> list[str]:
    """The linear layers of an SB3 SAC actor state dict in forward order (latent_pi.0, .2, ..., mu); log_std is not
    used by the deterministic actor and is left as it is."""
    hidden = sorted({k.rsplit(".", 1)[0] for k in state if k.startswith("latent_pi.")},
                    key=lambda name: int(name.split(".")[1]))
    return [*hidden, "mu"]


class ActorVector:
    """The weights of the deterministic actor as one flat float64 vector, and back."""

    def __init__(self, state: dict[str, Any]) -> None:
        self.template = {k: v.detach().clone() for k, v in state.items()}
        self.layers = actor_layers(state)
        self.shapes = [(tuple(state[f"{n}.weight"].shape), tuple(state[f"{n}.bias"].shape)) for n in self.layers]
        self.size = sum(int(np.prod(w)) + int(np.prod(b)) for w, b in self.shapes)

    def flatten(self, state: dict[str, Any]) -> np.ndarray:
        parts = []
        for name in self.layers:
            parts += [state[f"{name}.weight"].detach().cpu().numpy().ravel(),
                      state[f"{name}.bias"].detach().cpu().numpy().ravel()]
        return np.concatenate(parts).astype(np.float64)

    def split(self, theta: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """(P, size) or (size,) -> per layer (weight (P, out, in), bias (P, out))."""
        theta = np.atleast_2d(theta)
        out, at = [], 0
        for w_shape, b_shape in self.shapes:
            nw, nb = int(np.prod(w_shape)), int(np.prod(b_shape))
            out.append((theta[:, at:at + nw].reshape(len(theta), *w_shape),
                        theta[:, at + nw:at + nw + nb].reshape(len(theta), *b_shape)))
            at += nw + nb
        return out

    def state_dict(self, theta: np.ndarray) -> dict[str, Any]:
        import torch

        state = {k: v.clone() for k, v in self.template.items()}
        for name, (w, b) in zip(self.layers, self.split(theta)):
            state[f"{name}.weight"] = torch.tensor(w[0], dtype=state[f"{name}.weight"].dtype)
            state[f"{name}.bias"] = torch.tensor(b[0], dtype=state[f"{name}.bias"].dtype)
        return state

    def actions(self, theta: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions tanh(mu(relu(...))) of P candidates on their K cars each: obs (P, K, n_obs)."""
        return forward(self.split(theta), obs)


def forward(layers: list[tuple[np.ndarray, np.ndarray]], obs: np.ndarray) -> np.ndarray:
    """The actor's forward pass on :meth:`ActorVector.split` weights: obs (P, K, n_obs) -> actions (P, K, 2)."""
    h = obs
    for i, (w, b) in enumerate(layers):
        h = np.matmul(h, np.transpose(w, (0, 2, 1))) + b[:, None, :]
        if i < len(layers) - 1:
            h = np.maximum(h, 0.0)
    return np.tanh(h)


class BatchedActor:
    """The deterministic actors of P candidates (:meth:`ActorVector.split` weights) as float32 torch tensors, for
    the population rollouts: the same arithmetic as the shipped float32 torch actor, and twice as fast as float64
    numpy on these small batched products."""

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]]) -> None:
        import torch

        self.torch = torch
        self.weights = [(torch.from_numpy(np.ascontiguousarray(np.transpose(w, (0, 2, 1)), dtype=np.float32)),
                         torch.from_numpy(np.ascontiguousarray(b[:, None, :], dtype=np.float32))) for w, b in layers]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """obs (P, K, n_obs) -> actions (P, K, 2)."""
        torch = self.torch
        with torch.no_grad():
            h = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))
            for i, (w, b) in enumerate(self.weights):
                h = torch.baddbmm(b, h, w)
                if i < len(self.weights) - 1:
                    h.relu_()  # in place: the same bits, without a new tensor per layer and step
            return h.tanh_().numpy()


def unfinished_cost(ss: np.ndarray, length: float) -> np.ndarray:
    """The cost of runs that ended before the finish at ``ss`` [m]: ``UNFINISHED_COST`` - 10 s x the share of the
    road (``length``) covered, so worse than any finish and better the further the car got."""
    return UNFINISHED_COST - 10.0 * np.clip(ss / length, 0.0, 1.0)


def population_costs(vec: UTurnVectorEnv, actor: ActorVector, thetas: np.ndarray, seeds: list[int],
                     options: dict[str, Any] | None = RANDOM_START, obs_noise: float = 0.0,
                     noise_seed: int = 0, batched: BatchedActor | None = None, edge_margin: float = 0.0,
                     edge_weight: float = 0.0, nearest_out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Drive every candidate of ``thetas`` (P, size) from the starts ``seeds`` (K; reset ``options``, RANDOM_START
    by default, None = Table 3), with Gaussian noise of std ``obs_noise`` on what the actor sees; one car per
    (candidate, start) of ``vec`` (P * K cars). Returns the costs (P, K) and whether each run finished (P, K).
    A finished run whose axles came nearer than ``edge_margin`` [m] to a road edge before the finish also pays
    ``edge_weight`` [s/m] times the shortfall (:func:`uturn_env.episode.edge_distance`). ``nearest_out`` (P, K), if
    given, receives each run's smallest axle distance to a road edge before its end [m]."""
    p, k = len(thetas), len(seeds)
    if vec.num_envs != p * k:
        raise ValueError(f"the batched env has {vec.num_envs} cars, need {p} candidates x {k} starts")
    obs, _ = vec.reset(seed=[s for _ in range(p) for s in seeds], options=options)
    noise = np.random.default_rng([noise_seed, 11]) if obs_noise else None
    cost = np.zeros(p * k)
    finished = np.zeros(p * k, dtype=bool)
    active = np.ones(p * k, dtype=bool)
    nearest = np.full(p * k, np.inf)  # [m] smallest edge distance of each run before its end
    if batched is None:
        batched = BatchedActor(actor.split(thetas))  # once per population, not per step
    while active.any():  # every run ends by max_episode_steps at the latest
        seen = obs.astype(np.float64)
        if noise is not None:  # drawn for every car, ended or not: the same noise stream whatever ends when
            seen = seen + noise.normal(0.0, obs_noise, seen.shape)
        act = batched(seen.reshape(p, k, -1)).reshape(p * k, -1)  # every car: the same arithmetic per row
        cars = np.flatnonzero(active)  # only the running cars are stepped (UTurnVectorEnv.step_cars)
        obs[cars], code, times, state, truncated = vec.step_cars(act[cars], cars)
        ended = (code != RUNNING) | truncated
        if edge_margin > 0.0 or nearest_out is not None:
            edge = edge_distance(list(state.T), vec.model, vec.road, NUMPY)
            nearest[cars] = np.where(ended, nearest[cars], np.minimum(nearest[cars], edge))
        ok = ended & (code == FINISHED)
        cost[cars[ok]] = times[ok] + edge_weight * np.maximum(edge_margin - nearest[cars[ok]], 0.0)
        failed = ended & ~ok
        cost[cars[failed]] = unfinished_cost(state[failed, SS], vec.road.length)
        finished[cars[ok]] = True
        active[cars[ended]] = False
    if nearest_out is not None:
        nearest_out[...] = nearest.reshape(p, k)
    return cost.reshape(p, k), finished.reshape(p, k)


#: What the robust drivers train on: a little wider than the test envelope (uturn_env.robustness.ENVELOPE), so
#: that its edges are inside the training distribution, not at its border.
TRAINING_ENVELOPE = Envelope(mass=0.12, yaw_inertia=0.12, friction=0.06, start_scale=2.2, obs_noise=0.01)


@dataclass
class ESConfig:
    """Settings of one fine-tuning (saved as ``finetune.json``; one home for their defaults).

    With ``robust`` the randomised starts of every iteration are drawn from ``envelope`` (model errors, wide starts,
    sensor noise; :class:`uturn_env.robustness.Envelope`): ``nominal_starts`` of the ``starts`` are the Table 3
    start on the cell's own model, each other one a start from the envelope's box on a model drawn from a pool of
    ``model_pool`` models sampled inside the envelope (fixed per run seed; ``models_per_iteration`` of them per
    iteration, as few batched rollouts are cheaper than many), with sensor noise. The evaluations
    that pick the kept actor then use ``eval_starts`` validation cases drawn from the test envelope (other seeds
    than the leaderboard's); with ``eval_corners`` also the 8 corners of the *training* envelope's model box (a
    little wider than the test box) from the Table 3 start with sensor noise, the extremes where a fast driver
    leaves the road first. With ``ramp_iterations`` > 0 the robust starts widen gradually: over the first
    ``ramp_iterations`` robust iterations the pool models' errors, the start box beyond ``RANDOM_START`` and the
    sensor noise grow from nothing to the envelope's, in ten equal steps (:func:`ramp_stage`). The first
    ``plain_iterations`` of a robust run use plain ``RANDOM_START`` starts on the cell's own model (cheaper, and
    faster progress from a slow actor); the robust starts come after. ``plain_population`` x ``plain_starts``
    (0: ``population`` x ``starts``) is the shape of those plain iterations (and of every iteration of a run
    without ``robust``), :func:`iteration_shape`: as many runs per iteration, spread over more candidates and fewer
    starts. ``perturbed_weight`` weighs each envelope start of a robust iteration against a nominal one in a
    candidate's cost (:func:`candidate_costs`): 1 is the plain mean over the starts; the default 0.1 makes the time
    on the nominal car the objective and the envelope starts a constraint (a run that leaves the road costs 20-30 s,
    so a crash still outweighs any time difference, while the perturbed times count for little; README findings:
    nearer the optimum; with ``eval_corners`` about as robust as the plain mean, more or less so by cell). With
    ``confirm_cases`` > 0 (robust runs) an evaluation that would become the kept actor must also finish
    ``confirm_cases`` further validation cases of the same kind (the next seeds after the ``eval_starts`` ones),
    run only then: a larger validation sample where it decides, for the price of a few extra evaluations per run
    (:func:`confirmation_cases`). With ``edge_margin`` > 0 [m] every finished training run (robust or plain
    iterations, every start) whose axles came nearer than that to a road edge pays ``edge_weight`` [s/m] times the
    shortfall on top of its time (:func:`population_costs`): a margin to the edge, which grip, mass and starts the
    driver was not tuned for eat into (the kept-actor choice is unchanged: the env's own rules). With
    ``hard_cases`` > 0 (robust runs) the last ``hard_cases`` envelope starts of every robust iteration (all of
    them where there are fewer) are instead drawn from a list of the ``hard_list`` cases (pool model, envelope
    start) that the current weights came nearest to failing, mined every ``eval_every`` iterations from that list
    and ``mine_starts`` fresh envelope starts on every pool model (:func:`mine_hard_cases`): a curriculum that puts
    the rare failures into many iterations in a row instead of one (prioritised replay of training cases, not of
    validation ones; README findings: with 2 of the 5 envelope starts from the list, the fast iterates finish
    their validation cases again). With ``decay_iterations`` > 0 the last ``decay_iterations`` iterations of the
    budget (all of it where it is shorter) anneal the search: Adam's learning rate falls linearly from ``lr`` to
    ``lr * lr_final`` and the perturbation scale from ``sigma`` to ``sigma * sigma_final`` (:func:`decay`). With the
    defaults of the last two only sigma falls, to half: ES descends the cost smoothed over perturbations of size
    sigma, and a smaller one brings that objective nearer the actor's own cost (README findings: a lower learning
    rate slowed the descent and gained nothing). With ``decay_confirm_cases`` > 0 a new kept actor of the decay
    phase must also finish that many more confirmation cases (as ``confirm_cases``, :func:`confirm_count`). Both
    stay off by default (README findings: ``--es-iterations 4800 --es-decay-iterations 800`` came nearer the optimum
    in every cell where it kept another actor, but the drivers of several cells left the road in runs of the
    robustness set and the envelope draw that the 4000-iteration drivers finished, 100 confirmation cases or
    not). ``rollout_trig`` is how the population rollouts' env computes sin, cos and atan (``trig`` of
    :class:`uturn_env.UTurnEnv`): "libm" (the default; the bits of the shipped drivers) or "vector" (the SIMD
    routines, within 2 ulp; cheaper rollouts, measured side by side in results/bench_trig.txt). The evaluations
    that keep an actor always run in the default env."""

    iterations: int = 4000
    population: int = 48
    starts: int = 6
    sigma: float = 0.01
    lr: float = 0.001
    eval_every: int = 10
    eval_starts: int = 20
    seed: int = 0
    robust: bool = True
    envelope: dict[str, float] = field(default_factory=lambda: asdict(TRAINING_ENVELOPE))
    model_pool: int = 16
    models_per_iteration: int = 2
    nominal_starts: int = 1
    plain_iterations: int = 1200
    eval_corners: bool = True
    ramp_iterations: int = 0
    plain_population: int = 0
    plain_starts: int = 0
    perturbed_weight: float = 0.1
    confirm_cases: int = 0
    edge_margin: float = 0.0
    edge_weight: float = 10.0
    hard_cases: int = 2
    hard_list: int = 16
    mine_starts: int = 2
    decay_iterations: int = 0
    lr_final: float = 1.0
    sigma_final: float = 0.5
    decay_confirm_cases: int = 0
    rollout_trig: str = DEFAULT_TRIG

    def check(self) -> None:
        for name in ("iterations", "population", "starts", "eval_every", "eval_starts", "model_pool",
                     "models_per_iteration"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.population % 2:
            raise ValueError(f"population must be even (antithetic pairs), got {self.population}")
        for name in ("sigma", "lr"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a number > 0, got {value!r}")
        for name in ("plain_iterations", "ramp_iterations", "plain_population", "plain_starts", "confirm_cases",
                     "hard_cases", "hard_list", "mine_starts", "decay_iterations", "decay_confirm_cases"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, int) and value >= 0):
                raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
        for name in ("perturbed_weight", "edge_margin", "edge_weight"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a number >= 0, got {value!r}")
        if self.eval_starts + self.confirm_cases + self.decay_confirm_cases > CONFIRM_SEED_ROOM:
            raise ValueError(f"eval_starts + confirm_cases + decay_confirm_cases must be <= {CONFIRM_SEED_ROOM} "
                             f"(validation seeds 1000 + k stay below the corners' 2000 + k), got {self.eval_starts} "
                             f"+ {self.confirm_cases} + {self.decay_confirm_cases}")
        if self.plain_population % 2:
            raise ValueError(f"plain_population must be even (antithetic pairs), got {self.plain_population}")
        if not (isinstance(self.nominal_starts, int) and 0 <= self.nominal_starts <= self.starts):
            raise ValueError(f"nominal_starts must be an integer in [0, starts={self.starts}], "
                             f"got {self.nominal_starts!r}")
        for name in ("lr_final", "sigma_final"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and 0.0 < value <= 1.0):
                raise ValueError(f"{name} must be a number in (0, 1], got {value!r}")
        if self.hard_cases and self.hard_list < 1:
            raise ValueError(f"hard_list must be an integer >= 1 with hard_cases, got {self.hard_list!r}")
        for name in ("robust", "eval_corners"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.rollout_trig not in TRIGS:
            raise ValueError(f"rollout_trig must be one of {', '.join(map(repr, TRIGS))}, got {self.rollout_trig!r}")
        self.training_envelope()

    def training_envelope(self) -> Envelope:
        try:
            return Envelope(**self.envelope)
        except TypeError as err:
            raise ValueError(f"envelope must have the fields of uturn_env.robustness.Envelope: {err}") from err


def training_models(envelope: Envelope, count: int, seed: int) -> list[Perturbation]:
    """The pool of randomised training models of a run."""
    return [envelope.sample_model(np.random.default_rng([seed, 23, j])) for j in range(count)]


#: Options added to ESConfig after runs began to save their settings: the value that reproduces a run saved before
#: the option existed. A resumed run or a settings record without such a field means this value, not today's default.
LATER_OPTIONS: dict[str, Any] = {"perturbed_weight": 1.0, "confirm_cases": 0, "edge_margin": 0.0, "edge_weight": 10.0,
                                 "hard_cases": 0, "hard_list": 16, "mine_starts": 2,
                                 "decay_iterations": 0, "lr_final": 1.0, "sigma_final": 0.5, "decay_confirm_cases": 0,
                                 "rollout_trig": "libm"}
# (without a decay, lr_final and sigma_final change nothing: any value reproduces such a run; today's defaults)

#: Defaults changed since runs began to save their settings: option -> its earlier default(s). A shipped driver
#: recorded with such a value was made by the command of its day (tests/test_agents.py marks it so); a finished
#: run resumed with today's larger ``iterations`` goes on exactly as one run of that budget (tested), so it is
#: made again by ``--resume`` alone. 2500 -> 4000 ES iterations: every one-command run still improved at 2500
#: (its kept actor from the last 250 iterations), and the extra 1500 keep the heaviest cell under 60 CPU-minutes.
EARLIER_DEFAULTS: dict[str, tuple[Any, ...]] = {"iterations": (2500,)}

RAMP_STEPS = 10  # a ramp widens the robust starts in this many equal steps
#: The driver folder of a fine-tuning's last weights (written when its budget is reached; ``best/`` is the kept
#: actor): where the pipeline's adapt stage starts, continuing the descent as the robust iterations of one ES run
#: would (the kept actor is the fastest evaluation that finished every validation case, not necessarily the last).
LAST = "last"
CONFIRM_SEED_ROOM = 1000  # validation cases (eval_starts, then confirm_cases) have the seeds 1000 .. 1999


def decay_start(config: ESConfig) -> int:
    """The first iteration of the decay phase: the last ``decay_iterations`` of the budget (all of it where it is
    shorter); ``iterations`` (no iteration) without a decay."""
    return config.iterations - min(config.decay_iterations, config.iterations)


def decay(config: ESConfig, iteration: int) -> tuple[float, float]:
    """(learning-rate factor, sigma factor) of an iteration: 1 before the decay phase (:func:`decay_start`), then
    falling linearly to ``lr_final`` / ``sigma_final``, reached by the last iteration."""
    begin = decay_start(config)
    if iteration < begin:
        return 1.0, 1.0
    done = (iteration - begin + 1) / (config.iterations - begin)
    return 1.0 - done * (1.0 - config.lr_final), 1.0 - done * (1.0 - config.sigma_final)


#: Settings that a resumed run takes from the command, not from the run's saved ones: the budget and what depends
#: on it. Allowed only where every iteration already run had the same step schedule (:func:`same_history`).
BUDGET_OPTIONS = ("iterations", "decay_iterations", "lr_final", "sigma_final", "decay_confirm_cases")


def same_history(saved: ESConfig, new: ESConfig, done: int) -> bool:
    """Whether ``new`` gives the first ``done`` iterations the same step schedule as ``saved``: a run resumed
    with ``new`` then goes on exactly as one run of ``new`` from scratch would."""
    return all(decay(saved, i) == decay(new, i) and confirm_count(saved, i) == confirm_count(new, i)
               for i in range(done))


def confirm_count(config: ESConfig, iteration: int) -> int:
    """How many confirmation cases a new kept actor must finish at the evaluation after ``iteration``: the
    ``confirm_cases``, and in the decay phase ``decay_confirm_cases`` more (robust runs)."""
    if not config.robust:
        return 0
    return config.confirm_cases + (config.decay_confirm_cases if iteration >= decay_start(config) else 0)


def ramp_stage(config: ESConfig, iteration: int) -> float:
    """The fraction of the envelope a robust iteration draws from: 1 without a ramp, else rising in
    :data:`RAMP_STEPS` equal steps over the first ``ramp_iterations`` robust iterations (first step 1/RAMP_STEPS)."""
    done = iteration - config.plain_iterations
    if not config.ramp_iterations or done >= config.ramp_iterations:
        return 1.0
    return (math.floor(RAMP_STEPS * max(done, 0) / config.ramp_iterations) + 1) / RAMP_STEPS


def scaled(envelope: Envelope, model: Perturbation, stage: float) -> tuple[Envelope, Perturbation]:
    """The envelope and a pool model shrunk towards the nominal car and ``RANDOM_START`` by ``stage`` (0-1)."""
    if stage == 1.0:
        return envelope, model
    box = Envelope(mass=envelope.mass * stage, yaw_inertia=envelope.yaw_inertia * stage,
                   friction=envelope.friction * stage, start_scale=1 + stage * (envelope.start_scale - 1),
                   obs_noise=envelope.obs_noise * stage)
    return box, Perturbation(f"{model.name} x{stage:g}", mass_scale=1 + stage * (model.mass_scale - 1),
                             friction_scale=1 + stage * (model.friction_scale - 1),
                             inertia_scale=1 + stage * (model.inertia_scale - 1))


def validation_cases(count: int, envelope: Envelope = ENVELOPE, corners: Envelope | None = None) -> list[Case]:
    """The cases that pick the kept actor of a robust run: models, wide starts and sensor noise drawn from the
    *test* envelope (``uturn_env.robustness.ENVELOPE``, what the drivers are scored on) with seeds 1000 + k; the
    leaderboard's robustness set uses other seeds, the training draws from the wider training envelope. With
    ``corners`` (an envelope), also the 8 corners of its model box from the Table 3 start with its sensor noise
    (seeds 2000 + k), first: the cases a fast driver fails most often, so that an evaluation that can no longer be
    kept stops early (:func:`agents.training.evaluate` with ``beat``; the order changes no outcome)."""
    cases = [Case("validation", envelope.sample_model(np.random.default_rng([1000 + k, 29])), 1000 + k,
                  envelope.start_options(), envelope.obs_noise) for k in range(count)]
    if corners is not None:
        cases = [Case("validation-corner", model, 2000 + k, None, corners.obs_noise)
                 for k, model in enumerate(corners.corners())] + cases
    return cases


def confirmation_cases(config: ESConfig, count: int | None = None) -> list[Case]:
    """The further validation cases that confirm a new kept actor (``count``, default ``ESConfig.confirm_cases``):
    those of :func:`validation_cases` after the first ``eval_starts``."""
    count = config.confirm_cases if count is None else count
    return validation_cases(config.eval_starts + count)[config.eval_starts:]


def is_plain(config: ESConfig, iteration: int) -> bool:
    """Whether an iteration draws plain RANDOM_START starts on the cell's own model (a run without ``robust``, or
    the first ``plain_iterations`` of a robust one)."""
    return not config.robust or iteration < config.plain_iterations


def iteration_shape(config: ESConfig, iteration: int) -> tuple[int, int]:
    """(candidates, starts) of one iteration: ``plain_population`` x ``plain_starts`` in the plain iterations
    where set (0 falls back to ``population`` / ``starts``), else ``population`` x ``starts``."""
    if is_plain(config, iteration):
        return config.plain_population or config.population, config.plain_starts or config.starts
    return config.population, config.starts


def iteration_starts(rng: np.random.Generator, config: ESConfig, iteration: int = 0) -> list[tuple[int, int]]:
    """(model, start seed) of each start of one iteration: model -1 is the cell's own model from the Table 3 start,
    j >= 0 the pool model j from an envelope start (robust runs); without ``robust`` all are RANDOM_START on the
    cell's own model (model -2), as in the first ``plain_iterations`` of a robust run."""
    starts = iteration_shape(config, iteration)[1]
    seeds = [int(x) for x in rng.integers(10**6, 2 * 10**6, starts)]
    if is_plain(config, iteration):
        return [(-2, s) for s in seeds]
    models = rng.choice(config.model_pool, size=min(config.models_per_iteration, config.model_pool), replace=False)
    return [(-1 if k < config.nominal_starts else int(models[(k - config.nominal_starts) % len(models)]), seeds[k])
            for k in range(config.starts)]


MINE_SEEDS = (3 * 10**6, 4 * 10**6)  # start seeds of the mined cases: outside the iterations' 10**6 .. 2 * 10**6


def hardest(cases: list[tuple[int, int]], finished: np.ndarray, nearest: np.ndarray, cost: np.ndarray,
            count: int) -> list[tuple[int, int]]:
    """The ``count`` hardest of ``cases`` for one actor: the runs it did not finish first (the least distance
    covered first, i.e. the highest cost), then the finished ones nearest to a road edge; ties keep their order."""
    order = sorted(range(len(cases)), key=lambda k: (bool(finished[k]), -cost[k] if not finished[k] else nearest[k]))
    return [cases[k] for k in order[:count]]


def mine_hard_cases(drive: Any, hard: list[tuple[int, int]], config: ESConfig,
                    iteration: int) -> list[tuple[int, int]]:
    """The new hard list of :class:`ESConfig` ``hard_cases``: the ``hard_list`` hardest (:func:`hardest`) of the
    current list and ``mine_starts`` fresh envelope starts (seeds :data:`MINE_SEEDS`) on every pool model, each case
    (pool model, start seed). ``drive(cases)`` runs the current weights on them: (finished, nearest, cost)."""
    rng = np.random.default_rng([config.seed, iteration, 89])
    fresh = [(j, int(s)) for j in range(config.model_pool) for s in rng.integers(*MINE_SEEDS, config.mine_starts)]
    cases = list(dict.fromkeys(hard + fresh))  # a case already in the list is run once
    finished, nearest, cost = drive(cases)
    return hardest(cases, finished, nearest, cost, config.hard_list)


def with_hard_cases(starts: list[tuple[int, int]], hard: list[tuple[int, int]], config: ESConfig,
                    iteration: int) -> list[tuple[int, int]]:
    """``starts`` of a robust iteration with its last ``hard_cases`` envelope starts drawn from ``hard``."""
    count = min(config.hard_cases, len(starts) - config.nominal_starts)
    if not hard or count <= 0:
        return starts
    rng = np.random.default_rng([config.seed, iteration, 71])
    picks = rng.choice(len(hard), size=count, replace=len(hard) < count)
    return starts[:len(starts) - count] + [hard[int(i)] for i in picks]


def candidate_costs(costs: np.ndarray, starts: list[tuple[int, int]], perturbed_weight: float) -> np.ndarray:
    """Each candidate's cost of one iteration: the mean of its ``costs`` (P, K) over the ``starts`` (K, as from
    :func:`iteration_starts`), an envelope start (pool model >= 0) weighted ``perturbed_weight`` against a start on
    the cell's own model."""
    weight = np.array([perturbed_weight if model >= 0 else 1.0 for model, _ in starts])
    if not weight.any():  # every start perturbed and weight 0: no objective left, fall back to the plain mean
        weight[:] = 1.0
    return (costs * weight).sum(axis=1) / weight.sum()  # weight 1: the same bits as costs.mean(axis=1)


def centered_ranks(values: np.ndarray) -> np.ndarray:
    """Ranks scaled to [-0.5, 0.5] (lowest value -0.5): fitness shaping that ignores the cost scale."""
    ranks = np.empty(len(values))
    ranks[np.argsort(values)] = np.arange(len(values))
    return ranks / max(len(values) - 1, 1) - 0.5


def es_gradient(eps: np.ndarray, costs: np.ndarray, sigma: float) -> np.ndarray:
    """Antithetic ES estimate of the gradient of the expected cost: ``eps`` (H, D) the perturbations of the first
    half of the population (the second half is ``-eps``), ``costs`` (2H,) in that order; centered-rank shaped."""
    half = len(eps)
    weights = centered_ranks(costs)
    return (weights[:half] - weights[half:]) @ eps / (half * sigma)


class Adam:
    """Adam on a flat parameter vector (descent on the gradient passed to ``step``)."""

    def __init__(self, size: int, lr: float, beta1: float = 0.9, beta2: float = 0.999) -> None:
        self.lr, self.beta1, self.beta2 = lr, beta1, beta2
        self.m, self.v, self.t = np.zeros(size), np.zeros(size), 0

    def step(self, grad: np.ndarray) -> np.ndarray:
        self.t += 1
        self.m = self.beta1 * self.m + (1 - self.beta1) * grad
        self.v = self.beta2 * self.v + (1 - self.beta2) * grad**2
        m_hat = self.m / (1 - self.beta1**self.t)
        v_hat = self.v / (1 - self.beta2**self.t)
        return -self.lr * m_hat / (np.sqrt(v_hat) + 1e-8)


def source_folder(tyre: int, layout: str, source: str | None) -> Path:
    """The driver folder a fine-tuning starts from (default: the shipped SAC driver), relative to the repository
    when inside it (so that the recorded command works on any clone)."""
    from . import model_folder

    return repo_relative(Path(source) if source else model_folder(tyre, layout, "sac"))


def finetune(tyre: int, layout: str, out: Path, *, source: str | None = None, config: ESConfig | None = None,
             resume: bool = False, log: Any = print, progress: Any = None,
             stop_at: int | None = None) -> dict[str, Any]:
    """Run (or resume) one fine-tuning in ``out``; returns the kept evaluation. See the module docstring.
    ``progress(iteration, total, result)`` is called after every iteration (``result`` after evaluations, else
    None). CPU and wall time are carried over resumes (``es_state.npz``). ``stop_at`` (a multiple of
    ``eval_every``) pauses the run after that many iterations, checkpointed: resumed later, it goes on exactly as
    if it had not stopped (the pipeline's screening of candidates, :mod:`agents.pipeline`)."""
    import torch

    from . import SACDriver
    from .training import PolicyDriver, evaluate, score, write_driver

    torch.set_num_threads(1)  # one core per run; parallelism comes from running runs side by side
    out = Path(out)
    es = config or ESConfig()
    es.check()
    if stop_at is not None and (isinstance(stop_at, bool) or not isinstance(stop_at, int) or stop_at < 1
                                or stop_at % es.eval_every):
        raise ValueError(f"stop_at must be a positive multiple of eval_every={es.eval_every}, got {stop_at!r}")
    end = es.iterations if stop_at is None else min(stop_at, es.iterations)
    settings: dict[str, Any] = {"tyre": tyre, "layout": layout, "source": str(source_folder(tyre, layout, source)),
                                **asdict(es)}
    state_file = out / CHECKPOINT
    if resume:
        if not state_file.exists():
            raise FileNotFoundError(f"--resume: no {CHECKPOINT} in {out}; start without --resume")
        saved = {**LATER_OPTIONS, **json.loads((out / "finetune.json").read_text())}
        known = {f.name for f in fields(ESConfig)}
        before = ESConfig(**{k: v for k, v in saved.items() if k in known})
        settings = {**saved, **{k: getattr(es, k) for k in BUDGET_OPTIONS}}
        es = ESConfig(**{k: v for k, v in settings.items() if k in known})
        es.check()
    elif out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} already holds a run; pass --resume to continue it or another --out")
    driver = SACDriver(settings["source"])
    config_sac: TrainConfig = driver.config
    if (config_sac.tyre, config_sac.layout) != (tyre, layout):
        raise ValueError(f"{settings['source']} holds cell {config_sac.cell}, not {tyre}-{layout}")
    actor_module = driver.policy.actor
    vector = ActorVector(actor_module.state_dict())
    theta = vector.flatten(actor_module.state_dict())
    adam = Adam(vector.size, es.lr)
    start_iteration, best_score, best_result, wall_before, cpu_before = 0, -math.inf, None, 0.0, 0.0
    hard: list[tuple[int, int]] = []  # the hard list of ESConfig.hard_cases: (pool model, envelope start seed)
    env_steps = episodes = 0  # of the training rollouts (evaluations not counted)
    if resume:
        with np.load(state_file) as data:
            theta, adam.m, adam.v = data["theta"], data["m"], data["v"]
            adam.t, start_iteration, best_score = int(data["t"]), int(data["iteration"]), float(data["best_score"])
            wall_before = float(data["wall"]) if "wall" in data else 0.0
            cpu_before = float(data["cpu"]) if "cpu" in data else 0.0
            env_steps = int(data["env_steps"]) if "env_steps" in data else 0
            episodes = int(data["episodes"]) if "episodes" in data else 0
            hard = [(int(m), int(s)) for m, s in data["hard"]] if "hard" in data else []
        if not same_history(before, es, min(start_iteration, es.iterations)):
            raise ValueError(f"--resume: {out} ran {start_iteration} iterations with a step schedule that these "
                             f"settings change (decay_iterations {before.decay_iterations} -> "
                             f"{es.decay_iterations} of {before.iterations} -> {es.iterations} iterations); a "
                             "schedule may change only after the iterations already run")
        best_result = json.loads((out / "best" / "result.json").read_text()) if (out / "best").exists() else None
        log(f"resuming {out} at iteration {start_iteration}")
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "finetune.json", json.dumps(settings, indent=2))
    envelope = es.training_envelope()
    env_kwargs = config_sac.env_kwargs()
    pool = training_models(envelope, es.model_pool, es.seed) if es.robust else []
    cases = validation_cases(es.eval_starts, corners=envelope if es.eval_corners else None) if es.robust else None
    confirm_lists = {n: confirmation_cases(es, n) for n in {confirm_count(es, 0), confirm_count(es, es.iterations - 1)}}
    vecs: dict[tuple[int, int, float], UTurnVectorEnv] = {}

    def vec_for(model: int, cars: int, stage: float = 1.0) -> UTurnVectorEnv:
        if (model, cars, stage) not in vecs:
            kwargs = ({**env_kwargs, **scaled(envelope, pool[model], stage)[1].env_kwargs(tyre)} if model >= 0
                      else env_kwargs)
            kwargs = {**kwargs, "trig": es.rollout_trig}
            vecs[model, cars, stage] = UTurnVectorEnv(cars, **kwargs)
        return vecs[model, cars, stage]

    def evaluate_theta(vector_theta: np.ndarray, beat: float | None = None) -> dict[str, Any]:
        actor_module.load_state_dict(vector.state_dict(vector_theta))
        return evaluate(PolicyDriver(driver.policy), config_sac, es.eval_starts, cases=cases, beat=beat)

    t0, c0 = time.perf_counter(), cpu_time()

    def checkpoint(iteration: int) -> None:
        buffer = io.BytesIO()
        np.savez(buffer, theta=theta, m=adam.m, v=adam.v, t=adam.t, iteration=iteration, best_score=best_score,
                 wall=wall_before + time.perf_counter() - t0, cpu=cpu_before + cpu_time() - c0,
                 env_steps=env_steps, episodes=episodes, hard=np.array(hard, dtype=np.int64).reshape(-1, 2))
        write_atomic(state_file, buffer.getvalue())

    if start_iteration == 0:
        best_result = evaluate_theta(theta)
        best_score = score(best_result)
        best_result.update(iteration=0, es_cost=math.nan)
        write_driver(out / "best", vector.state_dict(theta), config_sac, best_result)
        _history(out, best_result)
        log(_line(best_result, "start"))

    def rollouts(thetas: np.ndarray, starts: list[tuple[int, int]], stage: float,
                 batched: BatchedActor | None = None, edges: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every candidate of ``thetas`` on ``starts`` (model, seed), one batched rollout per model (pool models at
        ramp ``stage``), counted as training runs: costs, finished and (with ``edges``, else zeros) the nearest edge
        distance, each (P, K)."""
        nonlocal env_steps, episodes
        shape = (len(thetas), len(starts))
        costs, finished, nearest = np.zeros(shape), np.zeros(shape, dtype=bool), np.zeros(shape)
        for model in sorted({m for m, _ in starts}):
            index = [k for k, (m, _) in enumerate(starts) if m == model]
            model_stage = stage if model >= 0 else 1.0
            box = scaled(envelope, pool[model], model_stage)[0] if model >= 0 else envelope
            options = None if model == -1 else (RANDOM_START if model == -2 else box.start_options())
            noise = box.obs_noise if model >= 0 else 0.0
            vec = vec_for(model, len(thetas) * len(index), model_stage)
            edge = np.zeros((len(thetas), len(index)))
            costs[:, index], finished[:, index] = population_costs(
                vec, vector, thetas, [starts[k][1] for k in index], options=options,
                obs_noise=noise, noise_seed=starts[index[0]][1], batched=batched, edge_margin=es.edge_margin,
                edge_weight=es.edge_weight, nearest_out=edge if edges else None)
            nearest[:, index] = edge
            env_steps += int(vec.steps.sum())
            episodes += vec.num_envs
        return costs, finished, nearest

    def drive_cases(cases: list[tuple[int, int]], stage: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The current weights on envelope starts of pool models (the hard-case mining): finished, nearest, cost."""
        costs, finished, nearest = rollouts(theta[None], cases, stage, edges=True)
        return finished[0], nearest[0], costs[0]

    for iteration in range(start_iteration, end):
        if es.robust and es.hard_cases and not is_plain(es, iteration) and iteration % es.eval_every == 0:
            hard = mine_hard_cases(partial(drive_cases, stage=ramp_stage(es, iteration)), hard, es, iteration)
        rng = np.random.default_rng([es.seed, iteration])
        eps = rng.standard_normal((iteration_shape(es, iteration)[0] // 2, vector.size))
        lr_factor, sigma_factor = decay(es, iteration)
        sigma, adam.lr = es.sigma * sigma_factor, es.lr * lr_factor
        thetas = np.concatenate([theta + sigma * eps, theta - sigma * eps])
        batched = BatchedActor(vector.split(thetas))
        starts = iteration_starts(rng, es, iteration)
        if es.hard_cases and not is_plain(es, iteration):
            starts = with_hard_cases(starts, hard, es, iteration)
        costs, finished, _ = rollouts(thetas, starts, ramp_stage(es, iteration), batched)
        mean_cost = candidate_costs(costs, starts, es.perturbed_weight)
        theta = theta + adam.step(es_gradient(eps, mean_cost, sigma))
        result = None
        if (iteration + 1) % es.eval_every == 0 or iteration + 1 == es.iterations:
            result = evaluate_theta(theta, beat=best_score)
            result.update(iteration=iteration + 1, es_cost=float(mean_cost.mean()),
                          es_finished=float(finished.mean()), wall_s=round(wall_before + time.perf_counter() - t0, 1),
                          cpu_s=round(cpu_before + cpu_time() - c0, 1))
            tag = ""
            confirm = confirm_lists[confirm_count(es, iteration)]
            if score(result) > best_score and confirm:
                check = evaluate(PolicyDriver(driver.policy), config_sac, 0, cases=confirm)  # nominal + confirm
                result["confirm_finished"] = round(check["finish_rate"] * (len(confirm) + 1)) - 1
                tag = f"confirm {result['confirm_finished']}/{len(confirm)}  "
            if score(result) > best_score and result.get("confirm_finished", len(confirm)) == len(confirm):
                best_score, best_result, tag = score(result), result, tag + "*best*"
                write_driver(out / "best", vector.state_dict(theta), config_sac, result)
            _history(out, result)
            log(_line(result, tag))
            checkpoint(iteration + 1)
            if iteration + 1 == es.iterations:
                write_driver(out / LAST, vector.state_dict(theta), config_sac, result)
        if progress is not None:
            progress(iteration + 1, es.iterations, result)
    if start_iteration >= es.iterations:
        log(f"{out}: the budget of {es.iterations} iterations is already reached (kept iteration "
            f"{(best_result or {}).get('iteration')}); pass a larger iteration budget to continue")
    return best_result or {}


HISTORY_FIELDS = ("iteration", "time", "gap_percent", "finish_rate", "exit_speed_kmh", "max_drift_deg",
                  "termination", "es_cost", "es_finished", "wall_s", "cpu_s")


def wall_seconds(history: list[dict[str, str]]) -> float | None:
    """Total wall time [s] of a run from its es.csv rows. Runs written before the wall time was carried over a
    resume restart the count in each process: their segments are summed."""
    walls = [float(r["wall_s"]) for r in history if r.get("wall_s")]
    if not walls:
        return None
    return sum(a for a, b in zip(walls, walls[1:] + [-1.0]) if b < a)


def _history(out: Path, result: dict[str, Any]) -> None:
    from .training import append_history

    append_history(out / "es.csv", {k: result.get(k, "") for k in HISTORY_FIELDS})


def _line(result: dict[str, Any], tag: str) -> str:
    from .training import format_finish, format_result

    cost = result.get("es_cost", math.nan)
    population = f"population cost {cost:.3f} s  " if math.isfinite(cost) else ""
    return f"[es {result['iteration']:5d}] {format_result(result)}  {format_finish(result)}  {population}{tag}"
