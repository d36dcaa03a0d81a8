"""Hyperparameters of the SAC drivers for the RL Baselines3 Zoo (``rl_zoo3``), and the wrapper they name.

``agents/zoo/sac.yml`` holds ``UTurn-v0``'s entry in the zoo's format, with the defaults of
``agents.config.TrainConfig``; train any cell with

    python -m rl_zoo3.train --algo sac --env UTurn-v0 --gym-packages uturn_env \\
        --conf-file agents/zoo/sac.yml --env-kwargs tyre:4 layout:"'awd'"

(:data:`CONF_FILE` is the file's installed path). The zoo saves the model to ``logs/sac/UTurn-v0_<run>/UTurn-v0.zip``,
which the leaderboard scores with ``python -m eval.leaderboard --driver <that zip>``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym

CONF_FILE = Path(__file__).resolve().parent / "sac.yml"


class RandomStarts(gym.Wrapper):
    """Every reset is a ``uturn_env.RANDOM_START`` start (``TrainConfig.random_starts``, True by default);
    options passed to ``reset`` override those of the set."""

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        from uturn_env import RANDOM_START

        return self.env.reset(seed=seed, options={**RANDOM_START, **(options or {})})
