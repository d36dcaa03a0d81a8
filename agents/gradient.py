"""Analytic policy gradients: the manoeuvre time's exact gradient with respect to the actor's weights, by
back-propagation through the env's own step (a differentiable simulator; no critic, no OCP data).

    python -m agents.gradient --from agents/models/sac-es/tyre4_awd --out runs/grad_tyre4_awd   # the driver's cell

A batch of runs is driven by the deterministic actor ``a = tanh(mu(relu(...)))`` (float64, the weights of
:class:`agents.finetune.ActorVector`) in the env's compiled step. The cost of a run is its manoeuvre time T (the
env's: whole steps plus the fraction of the last one before the finish line, linear in ss) if it finished, plus
``edge_weight`` times the sum over its steps of the squared excess of each axle's scaled offset (observations 12
and 13, the road is [-1, 1]) over ``1 - edge_margin``. Its gradient follows the closed loop backwards
(:func:`policy_gradient`): with lambda_k = dcost/dz_k, g_k = B_k^T lambda_{k+1} the cotangent of the action at
step k and c_k the cotangent of the observation (its edge term plus the actor's input-vector product of g_k),
lambda_k = A_k^T lambda_{k+1} + C_k^T c_k, where A_k, B_k are the step's Jacobians and C_k the observation's
(:class:`uturn_env.jacobians.StepJacobians`); the weight gradient sums the actor's weight-vector products of
every g_k. A run that did not finish contributes its edge term only (its time is not defined). Tested against
central differences of the env's own runs (tests/test_gradient.py).

Findings (README, "What moved the gap"; ``python -m eval.tradeoff``, results/tradeoff.md): from the shipped
drivers, descending the nominal-model cost (the Table 3 start and randomised starts) brought most cells nearer the
optimum in a few CPU-minutes, while the faster iterates mostly left the road in runs of the robustness set that
the ES drivers finish; with the robust training starts of the ES stage in the batch the gradient kept no faster
iterate that finished every validation case. So this is a tool, not a stage of ``train.py``.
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

from uturn_env import RANDOM_START
from uturn_env.dynamics import SS
from uturn_env.episode import FINISHED, OBSERVATION_SIZE, RUNNING
from uturn_env.files import write_atomic
from uturn_env.jacobians import StepJacobians
from uturn_env.simulate import N_SIM
from uturn_env.vector import UTurnVectorEnv

from .config import cpu_time, repo_relative
from .finetune import ActorVector, Adam, ESConfig, validation_cases

EDGE_OBS = (12, 13)  # rear and front axle offset / half-width (UTurnEnv observation table)
CHECKPOINT = "grad_state.npz"
SNAPSHOTS = "snapshots"


@dataclass
class Rollouts:
    """A batch of runs of one actor: states Z (n+1, B, 16), observations O (n+1, B, 27) as the env reported them,
    actor inputs X (n, B, 27) (float32-rounded observations plus any sensor noise), actions A (n, B, 2), the
    hidden activations of every step, and per run the step count ``end`` at which it ended (-1: still running
    after the last step), its termination code and finish fraction."""

    Z: np.ndarray
    O: np.ndarray
    X: np.ndarray
    A: np.ndarray
    hidden: list[list[np.ndarray]]
    end: np.ndarray
    code: np.ndarray
    frac: np.ndarray

    @property
    def finished(self) -> np.ndarray:
        return self.code == FINISHED

    def times(self, dt: float) -> np.ndarray:
        """Manoeuvre time [s] of each finished run (NaN for the others), as the env computes it."""
        return np.where(self.finished, dt * (self.end - 1) + dt * self.frac, np.nan)


def actor_forward(layers: list[tuple[np.ndarray, np.ndarray]], x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """The deterministic actor of one weight vector (:meth:`ActorVector.split` rows 0) on inputs x (B, 27): actions
    and the activations [x, h1, ..., pre-tanh output]."""
    acts, h = [x], x
    for i, (w, b) in enumerate(layers):
        h = h @ w[0].T + b[0]
        if i < len(layers) - 1:
            h = np.maximum(h, 0.0)
        acts.append(h)
    return np.tanh(h), acts


def drive(vec: UTurnVectorEnv, layers: list[tuple[np.ndarray, np.ndarray]], noise: np.ndarray | None = None,
          steps: int = 400) -> Rollouts:
    """Drive the cars of ``vec`` from their current (reset) states until every run ended or ``steps`` steps;
    ``noise`` (steps, B, 27): sensor noise added to the actor's input. The states are stepped by the env's own
    compiled step (:meth:`uturn_env.simulate.Integrator.control`); a run's state stays frozen once it ended."""
    integrator, n_cars = vec.integrator, vec.num_envs
    Z = np.zeros((steps + 1, n_cars, N_SIM))
    O = np.zeros((steps + 1, n_cars, OBSERVATION_SIZE))
    X = np.zeros((steps, n_cars, OBSERVATION_SIZE))
    A = np.zeros((steps, n_cars, 2))
    Z[0] = vec.sim_states
    O[0] = integrator.observe(Z[0])  # what the env's reset reported
    end, code_end, frac_end = np.full(n_cars, -1), np.full(n_cars, float(RUNNING)), np.ones(n_cars)
    # buffers allocated once: the integrator caches their addresses (a fresh view per step would miss that cache)
    z_in, a_in, z_out, obs, code, frac = (np.empty((n_cars, N_SIM)), np.empty((n_cars, 2)), np.empty((n_cars, N_SIM)),
                                          np.empty((n_cars, OBSERVATION_SIZE)), np.empty(n_cars), np.empty(n_cars))
    running, hidden, k = np.ones(n_cars, dtype=bool), [], 0
    for k in range(steps):
        X[k] = O[k].astype(np.float32)
        if noise is not None:
            X[k] += noise[k]
        A[k], acts = actor_forward(layers, X[k])
        hidden.append(acts)
        z_in[:], a_in[:] = Z[k], A[k]
        integrator.control(z_in, a_in, z_out, obs, code, frac)
        z_out[~running], obs[~running] = Z[k][~running], O[k][~running]
        Z[k + 1], O[k + 1] = z_out, obs
        ended = running & (code != RUNNING)
        end[ended], code_end[ended], frac_end[ended] = k + 1, code[ended], frac[ended]
        running &= ~ended
        if not running.any():
            break
    n = k + 1
    return Rollouts(Z[: n + 1], O[: n + 1], X[:n], A[:n], hidden, end, code_end, frac_end)


def edge_cost(O: np.ndarray, valid: np.ndarray, margin: float, weight: float) -> tuple[np.ndarray, np.ndarray]:
    """Per run the edge term of the cost, and its derivative with respect to every observation (module docstring)."""
    limit = 1.0 - margin
    cost, grad = np.zeros(O.shape[1]), np.zeros_like(O)
    for i in EDGE_OBS:
        x = np.where(valid, O[:, :, i], 0.0)
        excess = np.maximum(x - limit, 0.0) - np.maximum(-limit - x, 0.0)
        cost += weight * (excess**2).sum(axis=0)
        grad[:, :, i] = 2.0 * weight * excess
    return cost, grad


def policy_gradient(runs: Rollouts, layers: list[tuple[np.ndarray, np.ndarray]], jacobians: StepJacobians,
                    dt: float, length: float, time_weight: np.ndarray | float = 1.0, edge_margin: float = 0.05,
                    edge_weight: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """(d sum of the runs' costs / d weights as one flat vector in :class:`ActorVector` order, the runs' costs).
    Cost of run i: ``time_weight[i] * T_i`` (finished runs) + its edge term (module docstring)."""
    Z, O, A, n = runs.Z, runs.O, runs.A, len(runs.A)
    n_cars = Z.shape[1]
    ends = np.where(runs.end < 0, n, runs.end)
    finished = runs.finished
    weight = np.broadcast_to(np.asarray(time_weight, dtype=float), (n_cars,))
    step_rows = np.nonzero(np.arange(n)[:, None] < ends[None, :])
    state_rows = np.nonzero(np.arange(n + 1)[:, None] <= ends[None, :])
    jac_z, jac_a = np.zeros((n, n_cars, N_SIM, N_SIM)), np.zeros((n, n_cars, N_SIM, 2))
    jac_z[step_rows], jac_a[step_rows] = jacobians.step(Z[step_rows], A[step_rows])
    jac_o = np.zeros((n + 1, n_cars, OBSERVATION_SIZE, N_SIM))
    jac_o[state_rows] = jacobians.observation(Z[state_rows])
    valid = np.arange(n + 1)[:, None] <= ends[None, :]
    edge, d_obs = edge_cost(O, valid, edge_margin, edge_weight)
    # the finish time T = dt (end - 1) + dt (L - s0) / (s1 - s0), s0, s1 the ss before and after the last step
    cars = np.arange(n_cars)
    s0, s1 = Z[ends - 1, cars, SS], Z[ends, cars, SS]
    gained = np.maximum(s1 - s0, 1e-12)
    dt_ds1 = np.where(finished, -weight * dt * (length - s0) / gained**2, 0.0)
    dt_ds0 = np.where(finished, weight * dt * (length - s1) / gained**2, 0.0)
    grads = [(np.zeros_like(w[0]), np.zeros_like(b[0])) for w, b in layers]
    lam_next = np.zeros((n_cars, N_SIM))
    for k in range(n, -1, -1):
        lam = np.zeros((n_cars, N_SIM))
        lam[ends == k, SS] += dt_ds1[ends == k]
        lam[ends - 1 == k, SS] += dt_ds0[ends - 1 == k]
        acting = (k < ends)[:, None]
        if k < n:
            g = np.einsum("bij,bi->bj", jac_a[k], lam_next) * acting  # cotangent of the action a_k
            c = d_obs[k] + _actor_vjp(layers, runs.hidden[k], A[k], g, grads) * acting
            lam += np.einsum("bij,bi->bj", jac_z[k], lam_next) * acting
        else:
            c = d_obs[k]
        if k > 0:  # z_0 is the start: nothing to propagate further
            lam += np.einsum("bij,bi->bj", jac_o[k], c)
        lam_next = lam
    flat = np.concatenate([np.concatenate([gw.ravel(), gb.ravel()]) for gw, gb in grads])
    cost = np.where(finished, weight * runs.times(dt), 0.0) + edge
    return flat, cost


def _actor_vjp(layers: list[tuple[np.ndarray, np.ndarray]], acts: list[np.ndarray], actions: np.ndarray,
               g: np.ndarray, grads: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Back-propagates the action cotangents g (B, 2) through the actor: accumulates the weight gradients into
    ``grads`` and returns the cotangent of the actor's input (B, 27)."""
    d = g * (1.0 - actions**2)
    for i in range(len(layers) - 1, -1, -1):
        gw, gb = grads[i]
        gw += d.T @ acts[i]
        gb += d.sum(axis=0)
        d = d @ layers[i][0][0]
        if i > 0:
            d = d * (acts[i] > 0)
    return d


@dataclass
class GradConfig:
    """Settings of a gradient fine-tuning (``grad.json``). Every iteration drives the Table 3 start and
    ``random_starts`` randomised starts (``RANDOM_START``) of the cell's own model; the runs' mean cost is descended
    with Adam (``lr``). Every ``eval_every`` iterations the weights are evaluated as the ES stage does (nominal
    start and ``eval_starts`` seeded randomised starts) and the best kept (finish everything first, then the
    nominal time). With ``robust_validation`` the evaluations are the ES stage's instead (``eval_starts`` cases
    drawn from the test envelope and the 8 corners of the training box, :func:`agents.finetune.validation_cases`):
    only an iterate that finishes all of them can replace the start."""

    iterations: int = 300
    lr: float = 1e-4
    random_starts: int = 7
    edge_margin: float = 0.05
    edge_weight: float = 10.0
    eval_every: int = 10
    eval_starts: int = 20
    seed: int = 0
    robust_validation: bool = False

    def check(self) -> None:
        for name, least in (("iterations", 1), ("eval_every", 1), ("random_starts", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"{name} must be an integer >= {least}, got {value!r}")
        for name in ("lr", "edge_weight"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if not isinstance(self.robust_validation, bool):
            raise ValueError(f"robust_validation must be true or false, got {self.robust_validation!r}")
        if not (isinstance(self.edge_margin, (int, float)) and 0 <= self.edge_margin < 1):
            raise ValueError(f"edge_margin must be in [0, 1), got {self.edge_margin!r}")


def finetune_gradient(source: str | Path, out: str | Path, config: GradConfig | None = None, *,
                      resume: bool = False, log: Any = print, snapshot_every: int = 0) -> dict[str, Any]:
    """Gradient fine-tuning of the driver in ``source`` into ``out`` (kept driver in ``out/best``, history in
    ``grad.csv``, checkpoint every evaluation; ``resume`` continues it exactly). With ``snapshot_every`` (a multiple
    of ``eval_every``) the weights at iteration 0 and every ``snapshot_every`` iterations are also kept, as
    ``out/snapshots/<iteration>.npy`` (:func:`load_snapshot`)."""
    import torch

    from . import SACDriver
    from .training import PolicyDriver, append_history, evaluate, score, write_driver

    torch.set_num_threads(1)
    cfg = config or GradConfig()
    cfg.check()
    if snapshot_every and (isinstance(snapshot_every, bool) or not isinstance(snapshot_every, int)
                           or snapshot_every < 0 or snapshot_every % cfg.eval_every):
        raise ValueError(f"snapshot_every must be a multiple of eval_every={cfg.eval_every}, got {snapshot_every!r}")
    out = Path(out)
    state_file = out / CHECKPOINT
    if resume and not state_file.exists():
        raise FileNotFoundError(f"--resume: no {CHECKPOINT} in {out}; start without --resume")
    if not resume and out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} already holds a run; pass --resume to continue it or another --out")
    driver = SACDriver(source)
    vector = ActorVector(driver.policy.actor.state_dict())
    theta = vector.flatten(driver.policy.actor.state_dict())
    adam = Adam(vector.size, cfg.lr)
    start, best_score, cpu_before = 0, -math.inf, 0.0
    if resume:
        with np.load(state_file) as data:
            theta, adam.m, adam.v, adam.t = data["theta"], data["m"], data["v"], int(data["t"])
            start, best_score, cpu_before = int(data["iteration"]), float(data["best_score"]), float(data["cpu"])
        log(f"resuming {out} at iteration {start}")
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "grad.json", json.dumps({"source": str(repo_relative(Path(source))), **asdict(cfg)}, indent=2))
    kwargs = driver.config.env_kwargs()
    nominal, randomised = UTurnVectorEnv(1, **kwargs), UTurnVectorEnv(max(cfg.random_starts, 1), **kwargs)
    jacobians = StepJacobians.from_env(nominal)
    dt, length = nominal.control_period, nominal.road.length
    c0 = cpu_time()

    def snapshot(iteration: int, weights: np.ndarray) -> None:
        if snapshot_every and iteration % snapshot_every == 0:
            buffer = io.BytesIO()
            np.save(buffer, weights)
            write_atomic(out / SNAPSHOTS / f"{iteration}.npy", buffer.getvalue())

    cases = (validation_cases(cfg.eval_starts, corners=ESConfig().training_envelope()) if cfg.robust_validation
             else None)

    def evaluate_theta(weights: np.ndarray) -> dict[str, Any]:
        driver.policy.actor.load_state_dict(vector.state_dict(weights))
        return evaluate(PolicyDriver(driver.policy), driver.config, cfg.eval_starts, cases=cases)

    if start == 0:
        result = evaluate_theta(theta)
        best_score = score(result)
        write_driver(out / "best", vector.state_dict(theta), driver.config, {**result, "iteration": 0})
        append_history(out / "grad.csv", _row(0, result, math.nan, cpu_before + cpu_time() - c0))
        snapshot(0, theta)
        log(f"start: {result['time']:.3f} s ({result['gap_percent']:+.2f} %)")
    for iteration in range(start, cfg.iterations):
        layers = vector.split(theta)
        nominal.reset()
        groups = [(nominal, 1.0)]
        if cfg.random_starts:
            randomised.reset(seed=[10**6 + cfg.seed * 10**5 + iteration * cfg.random_starts + i
                                   for i in range(cfg.random_starts)], options=RANDOM_START)
            groups.append((randomised, 1.0))
        total, costs, count = np.zeros_like(theta), [], 0
        for vec, weight in groups:
            runs = drive(vec, layers)
            grad, cost = policy_gradient(runs, layers, jacobians, dt, length, weight, cfg.edge_margin,
                                         cfg.edge_weight)
            total += grad
            costs.append(cost)
            count += vec.num_envs
        theta = theta + adam.step(total / count)
        if (iteration + 1) % cfg.eval_every == 0 or iteration + 1 == cfg.iterations:
            result = evaluate_theta(theta)
            tag = ""
            if score(result) > best_score:
                best_score, tag = score(result), " *best*"
                write_driver(out / "best", vector.state_dict(theta), driver.config,
                             {**result, "iteration": iteration + 1})
            mean_cost = float(np.concatenate(costs).mean())
            append_history(out / "grad.csv", _row(iteration + 1, result, mean_cost, cpu_before + cpu_time() - c0))
            log(f"iteration {iteration + 1}: {result['time']:.3f} s ({result['gap_percent']:+.2f} %), finish "
                f"{result['finish_rate']:.2f}{tag}")
            snapshot(iteration + 1, theta)
            buffer = io.BytesIO()
            np.savez(buffer, theta=theta, m=adam.m, v=adam.v, t=adam.t, iteration=iteration + 1,
                     best_score=best_score, cpu=cpu_before + cpu_time() - c0)
            write_atomic(state_file, buffer.getvalue())
    if start >= cfg.iterations:
        log(f"{out}: the budget of {cfg.iterations} iterations is already reached")
    return json.loads((out / "best" / "result.json").read_text())


def load_snapshot(source: str | Path, weights: str | Path) -> Any:
    """The driver of ``source`` (an :class:`agents.SACDriver` folder) with the actor weights of a snapshot file."""
    from . import SACDriver

    driver = SACDriver(source)
    vector = ActorVector(driver.policy.actor.state_dict())
    theta = np.load(weights)
    if theta.shape != (vector.size,):
        raise ValueError(f"{weights} holds {theta.shape} weights, the actor of {source} has {vector.size}")
    driver.policy.actor.load_state_dict(vector.state_dict(theta))
    return driver


def _row(iteration: int, result: dict[str, Any], cost: float, cpu: float) -> dict[str, Any]:
    return {"iteration": iteration, "time": result["time"], "gap_percent": result["gap_percent"],
            "finish_rate": result["finish_rate"], "cost": cost, "cpu_s": round(cpu, 1)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m agents.gradient", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--from", dest="source", required=True, help="driver folder to start from")
    parser.add_argument("--out", required=True, help="run folder")
    parser.add_argument("--resume", action="store_true")
    for f in fields(GradConfig):
        if isinstance(f.default, bool):
            parser.add_argument("--" + f.name.replace("_", "-"), action=argparse.BooleanOptionalAction,
                                default=f.default)
        else:
            parser.add_argument("--" + f.name.replace("_", "-"), type=type(f.default), default=f.default)
    args = parser.parse_args(argv)
    config = GradConfig(**{f.name: getattr(args, f.name) for f in fields(GradConfig)})
    t0 = time.perf_counter()
    result = finetune_gradient(args.source, args.out, config, resume=args.resume)
    print(f"kept iteration {result.get('iteration')}: {result['gap_percent']:+.2f} % "
          f"({time.perf_counter() - t0:.0f} s wall)")


if __name__ == "__main__":
    main()
