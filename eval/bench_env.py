"""Speed benchmark of the simulator, measured side by side in one run.

    python -m eval.bench_env [--steps 20000]

Prints microseconds per ``step`` of ``gym.make("UTurn-v0")`` and of Gymnasium's ``Pendulum-v1`` (the reference:
target ratio <= 1), and agent-steps/s of the batched env at N = 1, 64, 1024, 4096 (target >= 250k at 4096).
"""

from __future__ import annotations

import argparse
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20000, help="steps per single-env timing")
    args = parser.parse_args()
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


if __name__ == "__main__":
    main()
