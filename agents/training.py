"""SAC training on the batched U-turn env: model construction, evaluation and checkpoint callbacks, resume."""

from __future__ import annotations

import csv
import io
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.noise import ActionNoise, VectorizedActionNoise
from stable_baselines3.common.vec_env import VecMonitor

from uturn_env import RANDOM_START, UTurnEnv
from uturn_env.evaluation import rollout
from uturn_env.files import atomic_path, write_atomic
from uturn_env.robustness import Case
from uturn_env.vector import make_sb3_vec_env

from .config import TrainConfig, cpu_time, load_config

CHECKPOINTS = "checkpoints"


def optimum_time(tyre: int, layout: str) -> float | None:
    """The cell's OCP minimum time [s] from the shipped optima, or None where there is none."""
    try:
        from uturn_env.ocp import load_optimum

        return float(load_optimum(tyre, layout).manoeuvre_time)
    except Exception:  # noqa: BLE001 - no optimum shipped: gaps are reported as NaN
        return None


class PolicyDriver:
    """A deterministic SB3 policy (or model: anything with ``predict``) as a driver ``obs -> action``, float32.

    A SAC policy (or model) without gSDE is driven through its actor's own layers, the steps of SB3's
    ``predict(obs, deterministic=True)`` without its per-call bookkeeping (mode switch, input checks): the same
    tensors and operations, so the same bits, in a fraction of the time (tests/test_agents.py compares the two)."""

    def __init__(self, policy: Any) -> None:
        from gymnasium import spaces
        from stable_baselines3.sac.policies import SACPolicy

        self.policy = policy
        inner = getattr(policy, "policy", policy)
        self._sac = (inner if isinstance(inner, SACPolicy) and not inner.actor.use_sde and inner.squash_output
                     and isinstance(inner.action_space, spaces.Box) else None)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if self._sac is None:
            action, _ = self.policy.predict(np.asarray(obs, dtype=np.float32), deterministic=True)
            return np.asarray(action, dtype=np.float32)
        policy, actor = self._sac, self._sac.actor
        batch = np.array(obs, dtype=np.float32).reshape((-1, *tuple(policy.observation_space.shape or ())))
        with torch.no_grad():
            features = actor.extract_features(torch.as_tensor(batch, device=policy.device), actor.features_extractor)
            mean = torch.tanh(actor.mu(actor.latent_pi(features)))
        action = policy.unscale_action(mean.cpu().numpy().reshape((-1, *tuple(policy.action_space.shape or ()))))
        return np.asarray(action.squeeze(axis=0) if np.ndim(obs) == 1 else action, dtype=np.float32)


def evaluate(driver: Any, config: TrainConfig, starts: int, cases: Sequence[Case] | None = None,
             beat: float | None = None) -> dict[str, Any]:
    """Nominal start plus ``starts`` seeded randomised starts (or, if given, the robustness ``cases``: models,
    starts and sensor noise); time and gap are those of the nominal run, the finish rate over all runs.

    ``beat``: the :func:`score` of the kept actor. The runs stop as soon as even finishing every run still to go
    would not score above it (the actor cannot be kept: at once for a nominal time too slow, else at the first run
    that does not finish once the kept actor finishes everything); the result then has ``finish_rate`` NaN."""
    env = UTurnEnv(**config.env_kwargs())
    nominal = rollout(env, driver, seed=0)
    time_ = nominal.time if nominal.finished else math.nan
    runs: list[tuple[Case | None, int, dict[str, Any] | None]] = (
        [(None, 1000 + i, RANDOM_START) for i in range(starts)] if cases is None
        else [(case, case.seed, case.options) for case in cases])
    finished = [nominal.finished]
    for case, seed, options in runs:
        at_most = {"time": time_, "finish_rate": float(np.mean(finished + [True] * (len(runs) + 1 - len(finished))))}
        if beat is not None and score(at_most) <= beat:
            break
        run_env = env if case is None else case.env(config.tyre, config.layout, config.control_period)
        finished.append(rollout(run_env, driver, seed=seed, options=options).finished)
    best = optimum_time(config.tyre, config.layout)
    rate = float(np.mean(finished)) if len(finished) == len(runs) + 1 else math.nan
    return {"time": time_, "gap_percent": 100 * (time_ / best - 1) if best else math.nan,
            "finish_rate": rate, "exit_speed_kmh": nominal.exit_speed * 3.6,
            "max_drift_deg": math.degrees(nominal.max_drift), "termination": nominal.termination}


def format_result(result: dict[str, Any]) -> str:
    """``6.200 s (+2.60 %)`` for a finished nominal run, ``DNF (off_road)`` otherwise."""
    time_ = result.get("time", math.nan)
    if not (isinstance(time_, (int, float)) and math.isfinite(time_)):
        return f"DNF ({result.get('termination', 'unknown')})"
    gap = result.get("gap_percent", math.nan)
    return f"{time_:.3f} s ({gap:+.2f} %)" if math.isfinite(gap) else f"{time_:.3f} s"


def format_finish(result: dict[str, Any]) -> str:
    """``finish 97 %``, or ``finish -`` where the other runs were not driven (``evaluate(..., beat=...)``)."""
    rate = result.get("finish_rate", math.nan)
    return f"finish {100 * rate:.0f} %" if math.isfinite(rate) else "finish -"


def score(result: dict[str, Any]) -> float:
    """Higher is better: finishing everything first, then a short nominal time."""
    time_ = result["time"] if math.isfinite(result["time"]) else 100.0
    return result["finish_rate"] * 100.0 - time_


class EvalCheckpointCallback(BaseCallback):
    """Every ``eval_freq`` steps: deterministic evaluation (printed, logged to TensorBoard and eval.csv, best model
    kept); every ``checkpoint_freq`` steps: model + replay buffer + counters (and the CPU time so far), so a killed
    run resumes. With ``progress`` a progress bar shows the steps and the last evaluation's gap."""

    def __init__(self, config: TrainConfig, run_dir: Path, best_score: float = -math.inf, cpu_before: float = 0.0,
                 progress: bool = False, cases: Sequence[Case] | None = None) -> None:
        super().__init__()
        self.config, self.run_dir = config, run_dir
        self.best_score = best_score
        self.cases = cases
        self._last_eval = self._last_ckpt = 0
        self._start = time.time()
        self.cpu_before, self._cpu0 = cpu_before, cpu_time()
        self._progress = progress
        self._bar: Any = None

    def cpu_seconds(self) -> float:
        return self.cpu_before + cpu_time() - self._cpu0

    def _on_training_start(self) -> None:
        self._last_eval = self._last_ckpt = self.num_timesteps
        if self._progress:
            from tqdm import tqdm

            self._bar = tqdm(total=self.config.timesteps, initial=self.num_timesteps, desc="sac", unit="step",
                             dynamic_ncols=True)
            self._bar.set_postfix_str("no evaluation yet")

    def _on_training_end(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def _on_step(self) -> bool:
        if self._bar is not None:
            self._bar.update(self.num_timesteps - self._bar.n)
        if self.num_timesteps - self._last_eval >= self.config.eval_freq:
            self._last_eval = self.num_timesteps
            self.run_evaluation()
        if self.num_timesteps - self._last_ckpt >= self.config.checkpoint_freq:
            self._last_ckpt = self.num_timesteps
            save_checkpoint(self.model, self.run_dir, self.best_score, self.cpu_seconds())
        return True

    def run_evaluation(self) -> dict[str, Any]:
        result = evaluate(PolicyDriver(self.model.policy), self.config, self.config.eval_starts, self.cases)
        result["timesteps"] = self.num_timesteps
        result["wall_s"] = round(time.time() - self._start, 1)
        result["cpu_s"] = round(self.cpu_seconds(), 1)
        for key in ("time", "gap_percent", "finish_rate", "exit_speed_kmh", "max_drift_deg"):
            self.logger.record(f"eval/{key}", result[key])
        append_history(self.run_dir / "eval.csv", result)
        improved = score(result) > self.best_score
        if improved:
            self.best_score = score(result)
            save_policy(self.model, self.run_dir / "best", self.config, result)
        line = (f"{format_result(result)}  {format_finish(result)}"
                f"{'  *best*' if improved else ''}")
        if self._bar is not None:
            self._bar.set_postfix_str(line)
            self._bar.write(f"[eval {self.num_timesteps:>7d} steps] {line}")
        else:
            print(f"[eval {self.num_timesteps:>7d} steps] {line}", flush=True)
        return result


def append_history(path: Path, row: dict[str, Any]) -> None:
    new = not path.exists()
    with path.open("a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)


def save_policy(model: Any, folder: Path, config: TrainConfig, result: dict[str, Any] | None = None) -> None:
    """What inference needs: the policy weights (``policy.pt``) and ``config.json`` (+ ``result.json``)."""
    write_driver(folder, model.policy.actor.state_dict(), config, result)


def write_driver(folder: Path, actor_state: dict[str, Any], config: TrainConfig,
                 result: dict[str, Any] | None = None) -> None:
    """A driver folder (what :class:`agents.SACDriver` loads) from an actor state dict, each file atomically."""
    folder.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(actor_state, buffer)
    write_atomic(folder / "policy.pt", buffer.getvalue())
    write_atomic(folder / "config.json", config.to_json())
    if result is not None:
        write_atomic(folder / "result.json", json.dumps(result, indent=2, default=float))


def save_checkpoint(model: Any, run_dir: Path, best_score: float, cpu_s: float = 0.0) -> None:
    folder = run_dir / CHECKPOINTS
    folder.mkdir(parents=True, exist_ok=True)
    # the model is renamed into place first, then the replay buffer (the inner block ends first)
    with atomic_path(folder / "replay_buffer.pkl") as buffer_tmp, atomic_path(folder / "model.zip") as model_tmp:
        model.save(model_tmp)
        model.save_replay_buffer(buffer_tmp)
    write_atomic(folder / "state.json", json.dumps({"timesteps": model.num_timesteps, "best_score": best_score,
                                                                  "cpu_s": cpu_s}))


def make_env(config: TrainConfig) -> VecMonitor:
    vec = make_sb3_vec_env(num_envs=config.n_envs, seed=config.seed, **config.env_kwargs())
    options = config.start_options()
    if options:
        vec.set_options(options)
    return VecMonitor(vec)


class CorrelatedNoise(ActionNoise):
    """Temporally correlated exploration noise added to SAC's sampled actions: a stationary AR(1) process
    ``x' = rho x + sqrt(1 - rho^2) std eps`` with ``rho = exp(-control_period / correlation_time)``, restarted
    (drawn from its stationary law) at every episode start.

    SAC's own Gaussian noise is white from one 0.05 s control step to the next; the actions are steer and torque
    *rates*, so white noise averages out in the steer angle and the torque and barely moves the car off its current
    line. Correlated noise explores whole manoeuvres (turning in earlier, braking later) for a fraction of a second.
    The critics still learn the value of the policy itself: their targets use the policy's own next action."""

    def __init__(self, std: float, correlation_time: float, control_period: float, rng: np.random.Generator) -> None:
        super().__init__()
        self.std = float(std)
        self.rho = math.exp(-control_period / correlation_time)
        self.rng = rng
        self.reset()

    def reset(self) -> None:
        self.x = self.rng.normal(0.0, self.std, 2)

    def __call__(self) -> np.ndarray:
        self.x = self.rho * self.x + math.sqrt(1.0 - self.rho**2) * self.std * self.rng.normal(size=2)
        return self.x.astype(np.float32)


def make_noise(config: TrainConfig) -> VectorizedActionNoise | None:
    """The run's extra exploration noise (``noise_std`` > 0), one process per car of the batched env."""
    if not config.noise_std:
        return None
    base = CorrelatedNoise(config.noise_std, config.noise_time, config.control_period, np.random.default_rng(0))
    noise = VectorizedActionNoise(base, config.n_envs)
    for car, process in enumerate(noise.noises):  # the copies would share one random stream otherwise
        assert isinstance(process, CorrelatedNoise)
        process.rng = np.random.default_rng([config.seed, car, 7919])
        process.reset()
    return noise


def build_model(config: TrainConfig, env: Any, tensorboard: Path | None) -> SAC:
    return SAC(
        "MlpPolicy", env, learning_rate=config.learning_rate, buffer_size=config.buffer_size,
        batch_size=config.batch_size, gamma=config.gamma, tau=config.tau, learning_starts=config.learning_starts,
        train_freq=config.train_freq, gradient_steps=config.gradient_steps, n_steps=config.n_steps,
        ent_coef=config.ent_coef,
        target_entropy=config.target_entropy, action_noise=make_noise(config),
        policy_kwargs={"net_arch": list(config.net_arch)},
        tensorboard_log=str(tensorboard) if tensorboard else None, seed=config.seed, device=config.device,
        verbose=0,
    )


def train(config: TrainConfig, run_dir: Path, resume: bool = False, progress_bar: bool = True,
          cases: Sequence[Case] | None = None) -> dict[str, Any]:
    """Train (or resume) one run in ``run_dir``. The final policy is ``run_dir/final``, the best evaluated one
    ``run_dir/best``. Returns a summary: env steps, episodes, CPU and wall seconds (carried over resumes), the best
    and the final evaluation. ``cases``: the robustness cases of the evaluations (default: randomised starts)."""
    torch.set_num_threads(config.threads)
    run_dir = Path(run_dir)
    ckpt = run_dir / CHECKPOINTS
    env = make_env(config)
    best_score, cpu_before = -math.inf, 0.0
    if resume:
        if not (ckpt / "model.zip").exists():
            raise FileNotFoundError(f"--resume: no checkpoint in {ckpt}; start without --resume")
        saved = load_config(run_dir / "config.json")
        if (saved.tyre, saved.layout) != (config.tyre, config.layout):
            raise ValueError(f"--resume: {run_dir} holds cell {saved.cell}, not {config.cell}")
        config = saved if config.timesteps == saved.timesteps else type(saved)(**{**saved.__dict__,
                                                                                  "timesteps": config.timesteps})
        model = SAC.load(ckpt / "model.zip", env=env, device=config.device)
        model.action_noise = make_noise(config)
        model.load_replay_buffer(ckpt / "replay_buffer.pkl")
        state = json.loads((ckpt / "state.json").read_text())
        best_score, cpu_before = state["best_score"], float(state.get("cpu_s", 0.0))
        buffer = model.replay_buffer
        print(f"resuming {run_dir} at {model.num_timesteps} steps (buffer {buffer.size() if buffer else 0})")
    else:
        if ckpt.exists():
            raise FileExistsError(f"{run_dir} already holds a run; pass --resume to continue it or another --out")
        run_dir.mkdir(parents=True, exist_ok=True)
        model = build_model(config, env, run_dir / "tb")
        if config.init_from:  # transfer between cells: start from another run's actor, critics and temperature
            source = Path(config.init_from)
            if not source.exists():
                raise FileNotFoundError(f"--init-from: {source} does not exist")
            try:
                model.set_parameters(str(source), exact_match=True, device=config.device)
            except Exception as err:  # noqa: BLE001 - wrong architecture or not an SB3 SAC file
                raise ValueError(f"--init-from: cannot load {source} into this model: {err}") from err
            print(f"initialised from {source}")
        if config.demo_episodes:  # the OCP-assisted variant (agents.demos); never the default drivers
            from .demos import behaviour_clone, fill_buffer, record

            demos = record(config.tyre, config.layout, config.demo_episodes, config.demo_action_noise,
                           seed=config.seed, env_kwargs=config.env_kwargs())
            fill_buffer(model.replay_buffer, demos)
            mse = behaviour_clone(model, demos, config.bc_steps, config.batch_size, config.seed)
            summary = {"episodes": demos.episodes, "transitions": len(demos), "finished": demos.finished,
                       "nominal_replay_time": demos.nominal_time, "bc_steps": config.bc_steps, "bc_mse": mse}
            write_atomic(run_dir / "demos.json", json.dumps(summary, indent=2))
            print(f"demonstrations: {len(demos)} transitions from {demos.episodes} replays of the optimum "
                  f"({demos.finished} finished); behaviour cloning mse {mse:.4f}")
    write_atomic(run_dir / "config.json", config.to_json())
    callback = EvalCheckpointCallback(config, run_dir, best_score, cpu_before, progress=progress_bar, cases=cases)
    callback.init_callback(model)
    remaining = config.timesteps - model.num_timesteps
    final_file = run_dir / "final" / "result.json"
    if remaining <= 0 and final_file.exists():
        print(f"{run_dir}: the budget of {config.timesteps} steps is already reached ({model.num_timesteps} done); "
              "pass a larger --timesteps to continue")
        final = json.loads(final_file.read_text())
    else:
        if remaining > 0:
            model.learn(total_timesteps=remaining, callback=CallbackList([callback]), reset_num_timesteps=not resume,
                        progress_bar=False, tb_log_name="sac")
        final = callback.run_evaluation()
        save_checkpoint(model, run_dir, callback.best_score, callback.cpu_seconds())
        save_policy(model, run_dir / "final", config, final)
    state = json.loads((ckpt / "state.json").read_text())
    best_file = run_dir / "best" / "result.json"
    return {"env_steps": int(model.num_timesteps), "episodes": int(getattr(model, "_episode_num", 0)),
            "cpu_seconds": float(state.get("cpu_s", 0.0)), "final": final,
            "best": json.loads(best_file.read_text()) if best_file.exists() else None}

