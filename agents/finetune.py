"""Evolution-strategies fine-tuning of a trained SAC actor on the manoeuvre time: the ``sac-es`` drivers.

    python -m agents.finetune --tyre 1 --layout awd            # from models/tyre1_awd -> runs/es_tyre1_awd, 1800 its
    python -m agents.finetune --tyre 1 --layout awd --resume   # continue after a kill

Why: SAC's critics learn the value of the stochastic policy through a function approximator; the kept actors
settle 10-15 % above the optimum and keep 1.4-2.3 m away from every road edge (the optimum uses the full width).
Here the deterministic actor is improved directly on what the benchmark scores, with no critic in between:
antithetic evolution strategies (Salimans et al., 2017) over all actor weights, fitness = mean cost over a batch
of randomised starts (``uturn_env.RANDOM_START``, fresh every iteration, the same for the whole population):
the manoeuvre time of a finished run, ``UNFINISHED_COST - 10 s * distance covered / L`` (20-30 s, worse than any
finish) of a run that did not finish. Centered-rank fitness shaping, Adam. Every ``eval_every`` iterations the mean
weights are evaluated like the SAC training does (nominal start + seeded randomised starts, the float32 torch
actor); the kept policy (``best/``) is the best of those under the same rule (finish every start first, then the
nominal time).

Still pure RL: the only signal is the environment's outcome of each run (time / crash); no OCP data. The whole
population runs as one batched env (``uturn_env.UTurnVectorEnv``): one car per (candidate, start).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from uturn_env import RANDOM_START
from uturn_env.dynamics import SS
from uturn_env.episode import FINISHED
from uturn_env.params import Perturbation
from uturn_env.vector import UTurnVectorEnv

from .config import TrainConfig, repo_relative, write_atomic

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


def population_costs(vec: UTurnVectorEnv, actor: ActorVector, thetas: np.ndarray,
                     seeds: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Drive every candidate of ``thetas`` (P, size) from the randomised starts ``seeds`` (K); one car per
    (candidate, start) of ``vec`` (P * K cars). Returns the costs (P, K) and whether each run finished (P, K)."""
    p, k = len(thetas), len(seeds)
    if vec.num_envs != p * k:
        raise ValueError(f"the batched env has {vec.num_envs} cars, need {p} candidates x {k} starts")
    obs, _ = vec.reset(seed=[s for _ in range(p) for s in seeds], options=RANDOM_START)
    cost = np.zeros(p * k)
    finished = np.zeros(p * k, dtype=bool)
    active = np.ones(p * k, dtype=bool)
    layers = actor.split(thetas)  # once per population, not per step
    while active.any():  # the env truncates every run at max_episode_steps
        act = forward(layers, obs.reshape(p, k, -1).astype(np.float64)).reshape(p * k, -1)
        obs, _, terminated, truncated, info = vec.step(act.astype(np.float32))
        ended = active & (terminated | truncated)
        ok = ended & (info["termination"] == FINISHED)
        cost[ok] = info["manoeuvre_time"][ok]
        failed = ended & ~ok
        covered = np.clip(info["state"][failed, SS] / vec.road.length, 0.0, 1.0)
        cost[failed] = UNFINISHED_COST - 10.0 * covered
        finished |= ok
        active &= ~ended
    return cost.reshape(p, k), finished.reshape(p, k)


def start_groups(starts: int, model_spread: float) -> list[tuple[Perturbation, list[int]]]:
    """Which model each of the ``starts`` randomised starts of an iteration is driven on: all on the cell's own model,
    or with ``model_spread`` s > 0 in turn on the nominal model and the four corners mass x (1 +- s), friction D x
    (1 +- s) (start k on model k mod 5). Returns (model, start indices) per model used."""
    models = [Perturbation("nominal")]
    if model_spread:
        models += [Perturbation(f"m{m:+g}D{d:+g}", mass_scale=1 + m * model_spread, friction_scale=1 + d * model_spread)
                   for m in (-1, 1) for d in (-1, 1)]
    groups = [(model, [k for k in range(starts) if k % len(models) == i]) for i, model in enumerate(models)]
    return [(model, index) for model, index in groups if index]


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


def finetune(tyre: int, layout: str, out: Path, *, source: str | None = None, iterations: int = 1800,
             population: int = 48, starts: int = 6, sigma: float = 0.01, lr: float = 0.001, eval_every: int = 10,
             eval_starts: int = 20, seed: int = 0, model_spread: float = 0.0, resume: bool = False,
             log: Any = print) -> dict[str, Any]:
    """Run (or resume) one fine-tuning in ``out``; returns the kept evaluation. See the module docstring."""
    from . import SACDriver
    from .training import PolicyDriver, evaluate, score, write_driver

    out = Path(out)
    settings: dict[str, Any] = {"tyre": tyre, "layout": layout, "source": str(source_folder(tyre, layout, source)),
                "iterations": iterations, "population": population, "starts": starts, "sigma": sigma, "lr": lr,
                "eval_every": eval_every, "eval_starts": eval_starts, "seed": seed, "model_spread": model_spread}
    for name in ("iterations", "population", "starts", "eval_every", "eval_starts"):
        if isinstance(settings[name], bool) or not isinstance(settings[name], int) or settings[name] < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {settings[name]!r}")
    if population % 2:
        raise ValueError(f"population must be even (antithetic pairs), got {population}")
    if not (isinstance(model_spread, (int, float)) and 0.0 <= model_spread < 0.5):
        raise ValueError(f"model_spread must be a number in [0, 0.5), got {model_spread!r}")
    for name in ("sigma", "lr"):
        if not (isinstance(settings[name], (int, float)) and math.isfinite(settings[name]) and settings[name] > 0):
            raise ValueError(f"{name} must be a number > 0, got {settings[name]!r}")
    state_file = out / CHECKPOINT
    if resume:
        if not state_file.exists():
            raise FileNotFoundError(f"--resume: no {CHECKPOINT} in {out}; start without --resume")
        saved = json.loads((out / "finetune.json").read_text())
        settings = {**saved, "iterations": iterations}
    elif out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} already holds a run; pass --resume to continue it or another --out")
    driver = SACDriver(settings["source"])
    config: TrainConfig = driver.config
    if (config.tyre, config.layout) != (tyre, layout):
        raise ValueError(f"{settings['source']} holds cell {config.cell}, not {tyre}-{layout}")
    actor_module = driver.policy.actor
    vector = ActorVector(actor_module.state_dict())
    theta = vector.flatten(actor_module.state_dict())
    adam = Adam(vector.size, settings["lr"])
    start_iteration, best_score, best_result, wall_before = 0, -math.inf, None, 0.0
    if resume:
        with np.load(state_file) as data:
            theta, adam.m, adam.v = data["theta"], data["m"], data["v"]
            adam.t, start_iteration, best_score = int(data["t"]), int(data["iteration"]), float(data["best_score"])
            wall_before = float(data["wall"]) if "wall" in data else 0.0
        best_result = json.loads((out / "best" / "result.json").read_text()) if (out / "best").exists() else None
        log(f"resuming {out} at iteration {start_iteration}")
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "finetune.json", json.dumps(settings, indent=2))
    half = settings["population"] // 2
    groups = start_groups(settings["starts"], float(settings.get("model_spread", 0.0)))
    vecs = [UTurnVectorEnv(settings["population"] * len(index),
                           **{**config.env_kwargs(), **perturbation.env_kwargs(config.tyre)})
            for perturbation, index in groups]

    def evaluate_theta(vector_theta: np.ndarray) -> dict[str, Any]:
        actor_module.load_state_dict(vector.state_dict(vector_theta))
        return evaluate(PolicyDriver(driver.policy), config, settings["eval_starts"])

    def checkpoint(iteration: int) -> None:
        buffer = io.BytesIO()
        np.savez(buffer, theta=theta, m=adam.m, v=adam.v, t=adam.t, iteration=iteration, best_score=best_score,
                 wall=wall_before + time.perf_counter() - t0)
        write_atomic(state_file, buffer.getvalue())

    if start_iteration == 0:
        best_result = evaluate_theta(theta)
        best_score = score(best_result)
        best_result.update(iteration=0, es_cost=math.nan)
        write_driver(out / "best", vector.state_dict(theta), config, best_result)
        _history(out, best_result)
        log(_line(best_result, "start"))
    t0 = time.perf_counter()
    for iteration in range(start_iteration, settings["iterations"]):
        rng = np.random.default_rng([settings["seed"], iteration])
        eps = rng.standard_normal((half, vector.size))
        thetas = np.concatenate([theta + settings["sigma"] * eps, theta - settings["sigma"] * eps])
        seeds = [int(x) for x in rng.integers(10**6, 2 * 10**6, settings["starts"])]
        costs = np.zeros((len(thetas), len(seeds)))
        finished = np.zeros((len(thetas), len(seeds)), dtype=bool)
        for vec, (_, index) in zip(vecs, groups):
            costs[:, index], finished[:, index] = population_costs(vec, vector, thetas, [seeds[k] for k in index])
        mean_cost = costs.mean(axis=1)
        theta = theta + adam.step(es_gradient(eps, mean_cost, settings["sigma"]))
        if (iteration + 1) % settings["eval_every"] == 0 or iteration + 1 == settings["iterations"]:
            result = evaluate_theta(theta)
            result.update(iteration=iteration + 1, es_cost=float(mean_cost.mean()),
                          es_finished=float(finished.mean()), wall_s=round(wall_before + time.perf_counter() - t0, 1))
            tag = ""
            if score(result) > best_score:
                best_score, best_result, tag = score(result), result, "*best*"
                write_driver(out / "best", vector.state_dict(theta), config, result)
            _history(out, result)
            log(_line(result, tag))
            checkpoint(iteration + 1)
    return best_result or {}


HISTORY_FIELDS = ("iteration", "time", "gap_percent", "finish_rate", "exit_speed_kmh", "max_drift_deg",
                  "termination", "es_cost", "es_finished", "wall_s")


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
    return (f"[es {result['iteration']:5d}] time {result['time']:.3f} s  gap {result['gap_percent']:+.2f} %  "
            f"finish {100 * result['finish_rate']:.0f} %  population cost {result.get('es_cost', math.nan):.3f} s  "
            f"{tag}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m agents.finetune", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tyre", type=int, required=True, help="road surface 1-4")
    p.add_argument("--layout", required=True, help="fwd, rwd or awd")
    p.add_argument("--from", dest="source", help="driver folder to start from (default: the shipped SAC driver, "
                   "models/tyre<T>_<layout>)")
    p.add_argument("--out", type=Path, help="run folder (default runs/es_tyre<T>_<layout>)")
    p.add_argument("--iterations", type=int, default=1800, help="ES iterations (default 1800, the shipped drivers)")
    p.add_argument("--population", type=int, default=48, help="candidates per iteration, even (default 48)")
    p.add_argument("--starts", type=int, default=6, help="randomised starts per candidate (default 6)")
    p.add_argument("--sigma", type=float, default=0.01, help="std of the weight perturbations (default 0.01)")
    p.add_argument("--lr", type=float, default=0.001, help="Adam step size (default 0.001)")
    p.add_argument("--eval-every", type=int, default=10, help="iterations between evaluations (default 10)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--model-spread", type=float, default=0.0, metavar="S",
                   help="also drive the randomised starts on models with mass and tyre friction scaled by 1 +- S "
                        "(robustness; default 0: the cell's own model only)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from uturn_env.params import get_layout, get_tyre

    try:
        get_tyre(args.tyre)
        layout = get_layout(args.layout).name
        out = args.out or Path("runs") / f"es_tyre{args.tyre}_{layout}"
        result = finetune(args.tyre, layout, out, source=args.source, iterations=args.iterations,
                          population=args.population, starts=args.starts, sigma=args.sigma, lr=args.lr,
                          eval_every=args.eval_every, seed=args.seed, model_spread=args.model_spread,
                          resume=args.resume)
    except (FileExistsError, FileNotFoundError, ValueError) as err:
        parser.error(str(err))  # exit status 2
    print(f"done: kept iteration {result.get('iteration')} ({result.get('time', math.nan):.3f} s) in {out / 'best'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
