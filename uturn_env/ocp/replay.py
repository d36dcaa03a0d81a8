"""Open-loop replay of an OCP solution through the env: :class:`ReplayDriver`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..params import DriverLimits
from .result import OCPResult


@dataclass
class ReplayDriver:
    """Open-loop replay of an OCP solution in the env: ``action = ReplayDriver(result)(obs)``.

    At each control step it commands the rates that bring the env's delta and gamma_t (read from the observation)
    to the OCP's values one control period later, clipped to [-1, 1]. It counts its own steps; call ``reset()`` at
    the start of every episode.
    """

    result: OCPResult
    control_period: float = 0.05  # [s] the env's control period
    limits: DriverLimits | None = None  # the env's driver limits (the result's by default)
    step_count: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.result, OCPResult):
            raise ValueError(f"result must be an OCPResult, got {type(self.result).__name__}")
        if self.limits is None:
            self.limits = self.result.limits

    def reset(self) -> None:
        self.step_count = 0

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        lim = self.limits
        assert lim is not None
        steer = float(obs[16]) * lim.max_steer  # observation rows 16, 17: delta / delta_max, gamma_t / gamma_max
        torque = float(obs[17]) * lim.max_torque
        dt = self.control_period
        self.step_count += 1
        target = self.result.at_time(self.step_count * dt)
        action = [(float(target["steer"]) - steer) / (lim.max_steer_rate * dt),
                  (float(target["torque"]) - torque) / (lim.max_torque_rate * dt)]
        return np.clip(np.array(action, dtype=np.float32), -1.0, 1.0)


@dataclass
class ActionReplayDriver:
    """Open-loop replay of a fixed action sequence (an :class:`~uturn_env.ocp.env_optimum.EnvOptimum`'s
    ``actions``): the k-th call of an episode returns the k-th action, whatever the observation; after the last one,
    zero rates. It counts its own steps; call ``reset()`` at the start of every episode."""

    actions: np.ndarray  # (n, 2) in [-1, 1]
    step_count: int = 0

    def __post_init__(self) -> None:
        self.actions = np.asarray(self.actions, dtype=np.float64)
        if self.actions.ndim != 2 or self.actions.shape[1] != 2:
            raise ValueError(f"actions must have shape (n, 2), got {self.actions.shape}")

    def reset(self) -> None:
        self.step_count = 0

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        k = self.step_count
        self.step_count += 1
        return self.actions[k].copy() if k < len(self.actions) else np.zeros(2)
