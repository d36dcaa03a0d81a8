"""Speed benchmark of the simulator, measured side by side in one run.

    python -m eval.bench_env [--steps 20000] > results/bench_env.txt     # absolute speeds (an idle machine)
    python -m eval.bench_env --trig > results/bench_trig.txt            # libm against vector, side by side

The first prints microseconds per ``step`` of ``gym.make("UTurn-v0")`` and of Gymnasium's ``Pendulum-v1`` (the
reference: target ratio <= 1) and agent-steps/s of the batched env at N = 1, 64, 1024, 4096 (target >= 250k at
4096); the second (``--trig``: ratios, which hold on a loaded machine too) the two ways the compiled step can
compute sin, cos and atan (``trig``: "libm", the C library's, the default, and "vector", the routines of
:mod:`uturn_env.simd`) side by side, alternating, one thread: CPU time of the batched env and of the ES stage's
population rollouts (48 candidates x 6 starts of the shipped gravel-AWD driver, as one iteration of
``agents.finetune`` drives them).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from typing import Any

import gymnasium as gym
import numpy as np

import uturn_env  # noqa: F401 - registers UTurn-v0


def time_single(env_id: str, steps: int, **kwargs: Any) -> float:
    env = gym.make(env_id, **kwargs)
    env.reset(seed=0)
    shape = env.action_space.shape
    assert shape is not None  # a Box action space
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, *shape)).astype(np.float32)
    if env_id.startswith("UTurn"):
        actions[:, 1] = 0.2  # keep the car running (a crash would add resets to the timing)
        actions[:, 0] *= 0.05
    best = float("inf")
    for _ in range(3):
        env.reset(seed=0)
        start = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
        best = min(best, (time.perf_counter() - start) / steps)
    return best * 1e6


def time_batched(n: int, seconds: float = 1.5) -> float:
    venv = gym.make_vec("uturn_env:UTurn-v0", num_envs=n)
    venv.reset(seed=0)
    actions = np.zeros((n, 2), dtype=np.float32)
    actions[:, 1] = 0.2
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        venv.step(actions)
        steps += 1
    return steps * n / (time.perf_counter() - start)


def _rollout_timers() -> dict[str, Any]:
    """Per trig: a function that drives one ES population (48 x 6 cars) and returns its CPU seconds and costs."""
    import torch

    from agents import model_folder
    from agents.finetune import ActorVector, BatchedActor, population_costs
    from uturn_env import RANDOM_START
    from uturn_env.vector import UTurnVectorEnv

    torch.set_num_threads(1)
    state = torch.load(model_folder(4, "awd") / "policy.pt", weights_only=True)  # the actor's state dict
    vector = ActorVector(state)
    theta = vector.flatten(state)
    eps = np.random.default_rng(0).normal(size=(24, vector.size)) * 0.02
    thetas = np.concatenate([theta + eps, theta - eps])  # antithetic, as the ES draws them
    batched = BatchedActor(vector.split(thetas))
    timers = {}
    for trig in ("libm", "vector"):
        vec = UTurnVectorEnv(len(thetas) * 6, tyre=4, layout="awd", trig=trig)

        def run(vec: UTurnVectorEnv = vec) -> tuple[float, np.ndarray]:
            start = time.process_time()
            costs, _ = population_costs(vec, vector, thetas, [1, 2, 3, 4, 5, 6], options=RANDOM_START,
                                        batched=batched)
            return time.process_time() - start, costs

        timers[trig] = run
    return timers


def trig_side_by_side(repeats: int) -> list[str]:
    """The vector trig against the C library's: batched env CPU per agent-step and ES population CPU, alternating."""
    envs = {}
    for trig in ("libm", "vector"):
        envs[trig] = gym.make_vec("uturn_env:UTurn-v0", num_envs=288, trig=trig)
        envs[trig].reset(seed=0)
    timers = _rollout_timers()
    actions = np.zeros((288, 2), dtype=np.float32)
    actions[:, 1] = 0.2
    step_cpu: dict[str, list[float]] = {k: [] for k in envs}
    es_cpu: dict[str, list[float]] = {k: [] for k in envs}
    costs = {}
    for _ in range(repeats):
        for trig, venv in envs.items():
            start = time.process_time()
            for _ in range(200):
                venv.step(actions)
            step_cpu[trig].append((time.process_time() - start) / (200 * 288) * 1e6)
            seconds, costs[trig] = timers[trig]()
            es_cpu[trig].append(seconds)
    lines = [f"sin, cos and atan of the RK4 substep (trig), side by side ({repeats} alternating repeats, CPU time, "
             "one thread; medians):"]
    for trig in envs:
        lines.append(f"  {trig:6s}  batched env N = 288 {statistics.median(step_cpu[trig]):6.2f} us CPU per "
                     f"agent-step;  ES population 48 x 6 {statistics.median(es_cpu[trig]):6.3f} s CPU")
    step_ratio = statistics.median(step_cpu["vector"]) / statistics.median(step_cpu["libm"])
    es_ratio = statistics.median(es_cpu["vector"]) / statistics.median(es_cpu["libm"])
    gap = float(np.max(np.abs(costs["vector"] - costs["libm"])))
    lines.append(f"  ratio vector / libm: batched env {step_ratio:.2f}, ES population {es_ratio:.2f}; "
                 f"largest difference of a run's cost {gap:.1e} s")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20000, help="steps per single-env timing")
    parser.add_argument("--trig", action="store_true", help="only the libm / vector comparison")
    parser.add_argument("--repeats", type=int, default=6, help="alternating repeats of the trig comparison")
    args = parser.parse_args()
    print(f"1-minute load average of the machine at the start: {os.getloadavg()[0]:.2f}")
    if args.trig:
        os.environ["OMP_NUM_THREADS"] = "1"  # before the first model library (and its OpenMP runtime) loads
        for line in trig_side_by_side(args.repeats):
            print(line)
        print(f"1-minute load average at the end: {os.getloadavg()[0]:.2f}")
        return
    uturn = time_single("UTurn-v0", args.steps)
    pendulum = time_single("Pendulum-v1", args.steps)
    print(f"single env step, gym.make wrappers included (best of 3 x {args.steps} steps):")
    print(f"  UTurn-v0     {uturn:8.2f} us/step")
    print(f"  Pendulum-v1  {pendulum:8.2f} us/step")
    print(f"  ratio UTurn / Pendulum = {uturn / pendulum:.2f}  (target <= 1)")
    print("batched env (gym.make_vec, native vector entry point):")
    for n in (1, 64, 1024, 4096):
        print(f"  N = {n:5d}  {time_batched(n):12,.0f} agent-steps/s")
    print("target: >= 250,000 agent-steps/s at N = 4096")
    print(f"1-minute load average at the end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
