"""Roll a driver through the env and summarise the run: shared by the training callbacks and the leaderboard.

A *driver* is any callable ``obs -> action``; if it has a ``reset()`` method it is called at every episode start
(stateful drivers such as the OCP replay).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .dynamics import BETA, SS
from .env import MAX_EPISODE_STEPS, UTurnEnv

Driver = Callable[[np.ndarray], Any]


@dataclass
class Episode:
    """One run: outcome, finish values and the trajectory (per control step)."""

    termination: str
    time: float  # [s] manoeuvre time if finished, else time at the end
    exit_speed: float  # [m/s] NaN unless finished
    max_drift: float  # [rad] max |beta|
    counter_steer: bool  # steered against the turn (delta < -1 deg) while drifting out (beta < -2 deg)
    ret: float  # undiscounted return
    t: np.ndarray = field(repr=False)
    states: np.ndarray = field(repr=False)  # (steps + 1, 14)
    steer: np.ndarray = field(repr=False)
    torque: np.ndarray = field(repr=False)

    @property
    def finished(self) -> bool:
        return self.termination == "finished"

    @property
    def ss(self) -> np.ndarray:
        return self.states[:, SS]


def rollout(env: UTurnEnv | Any, driver: Driver, seed: int | None = 0, options: dict[str, Any] | None = None,
            max_steps: int = MAX_EPISODE_STEPS) -> Episode:
    """Drive one episode of ``env`` (a UTurnEnv, possibly wrapped) with ``driver``."""
    if hasattr(driver, "reset"):
        driver.reset()
    obs, info = env.reset(seed=seed, options=options)
    t, states, steer, torque = [0.0], [info["state"]], [info["steer"]], [info["torque"]]
    total = 0.0
    termination = "truncated"
    for _ in range(max_steps):
        obs, reward, terminated, truncated, info = env.step(driver(obs))
        total += float(reward)
        t.append(info["t"])
        states.append(info["state"])
        steer.append(info["steer"])
        torque.append(info["torque"])
        if terminated or truncated:
            termination = info["termination"] if terminated else "truncated"
            break
    states_arr, steer_arr = np.array(states), np.array(steer)
    drifting_out = states_arr[:, BETA] < -math.radians(2.0)
    counter = bool(np.any(drifting_out & (steer_arr < -math.radians(1.0))))
    finished = termination == "finished"
    return Episode(termination=termination, time=float(info["manoeuvre_time"] if finished else info["t"]),
                   exit_speed=float(info["exit_speed"]) if finished else math.nan,
                   max_drift=float(np.abs(states_arr[:, BETA]).max()), counter_steer=counter, ret=total,
                   t=np.array(t), states=states_arr, steer=steer_arr, torque=np.array(torque))
