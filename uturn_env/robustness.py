"""Model errors, wide starts and sensor noise: the robustness envelope, and the fixed test set drawn from it.

A driver is only useful if it survives a car that is not exactly the one it was trained on. The
:class:`Envelope` bounds the errors: vehicle mass and yaw inertia off by up to +-10 %, tyre peak friction D by up
to +-5 % (each independently, both signs), starts anywhere in twice the ``RANDOM_START`` box (speed +-2 m/s,
offset +-1 m, heading +-0.1 rad) and Gaussian noise of std 0.01 on every entry of the scaled observation (the
observation is built so that its entries are O(1): about 1 % of each). The driver is never told which case it
drives.

:func:`robustness_set` is the leaderboard's test set (``ROBUSTNESS_CASES`` = 50 runs per cell, fixed seeds):

* ``random``: the leaderboard's 20 randomised starts (``RANDOM_START``, seeds 0-19), nominal model;
* ``wide``: 10 starts from the doubled box (seeds 300-309), nominal model;
* ``corner``: the 8 corners of the model box (mass, inertia, D at their extremes), nominal start, sensor noise;
* ``mixed``: 12 models drawn uniformly inside the box, each from a wide start, with sensor noise (seeds 400-411).

Training draws its own cases from an envelope (``agents``), with other seeds, so the test set stays unseen.

50 fixed runs are a small sample of the envelope: a driver can finish all of them and still leave the road on
other cars and starts inside it. :func:`envelope_draw` is the larger check (``python -m eval.envelope_draw``):
``count`` runs of the ``mixed`` kind (a model drawn uniformly in the box, a start from the doubled box, sensor
noise) with seeds ``DRAW_SEED`` + k, disjoint from the set above, from the kept-actor validation of training
(1000 + k, 2000 + k) and from the training starts (10^6 and up).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from .env import RANDOM_START, UTurnEnv
from .params import Perturbation

NOMINAL = Perturbation("nominal")


@dataclass(frozen=True)
class Envelope:
    """Relative half-widths of the model errors, the start box as a multiple of ``RANDOM_START`` and the sensor
    noise (std, on the scaled observation)."""

    mass: float = 0.10
    yaw_inertia: float = 0.10
    friction: float = 0.05
    start_scale: float = 2.0
    obs_noise: float = 0.01

    def __post_init__(self) -> None:
        for name in ("mass", "yaw_inertia", "friction"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value < 0.5:
                raise ValueError(f"Envelope.{name} must be a number in [0, 0.5), got {value!r}")
        for name in ("start_scale", "obs_noise"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value < 10.0:
                raise ValueError(f"Envelope.{name} must be a number in [0, 10), got {value!r}")

    def start_options(self) -> dict[str, float]:
        """Reset options of a start drawn uniformly from ``start_scale`` times the ``RANDOM_START`` box."""
        return {key: value * self.start_scale for key, value in RANDOM_START.items()}

    def sample_model(self, rng: np.random.Generator, name: str = "") -> Perturbation:
        """A model drawn uniformly inside the box."""
        m, i, d = rng.uniform(-1.0, 1.0, 3)
        return Perturbation(name or f"m{m * self.mass:+.3f}I{i * self.yaw_inertia:+.3f}D{d * self.friction:+.3f}",
                            mass_scale=1 + m * self.mass, inertia_scale=1 + i * self.yaw_inertia,
                            friction_scale=1 + d * self.friction)

    def corners(self) -> list[Perturbation]:
        """The 8 corners of the model box."""
        return [Perturbation(f"mass{m * self.mass:+.0%} inertia{i * self.yaw_inertia:+.0%} D{d * self.friction:+.0%}",
                             mass_scale=1 + m * self.mass, inertia_scale=1 + i * self.yaw_inertia,
                             friction_scale=1 + d * self.friction)
                for m, i, d in itertools.product((-1, 1), repeat=3)]


ENVELOPE = Envelope()


class NoisyObservation(gym.ObservationWrapper):
    """Adds Gaussian noise of std ``std`` to every observation entry (seeded by ``seed``; reseeded by a reset with
    a seed). The env itself is untouched: the car, its termination and its reward are the true ones."""

    def __init__(self, env: gym.Env, std: float, seed: int | None = None) -> None:
        super().__init__(env)
        if isinstance(std, bool) or not isinstance(std, (int, float)) or not std >= 0:
            raise ValueError(f"observation noise std must be a number >= 0, got {std!r}")
        self.std = float(std)
        self._noise_seed = seed
        self._rng = np.random.default_rng(seed)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        if seed is not None:
            self._rng = np.random.default_rng([seed, 7] if self._noise_seed is None else [self._noise_seed, seed])
        return super().reset(seed=seed, options=options)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        if not self.std:
            return observation
        return (observation + self._rng.normal(0.0, self.std, observation.shape)).astype(observation.dtype)


@dataclass(frozen=True)
class Case:
    """One run of the robustness set: a model, a start (seed + reset options, None = Table 3) and sensor noise."""

    group: str
    model: Perturbation
    seed: int
    options: dict[str, float] | None
    obs_noise: float = 0.0

    def env(self, tyre: int, layout: str, control_period: float = 0.05, backend: str = "auto") -> gym.Env:
        """The case's car in ``tyre`` / ``layout``, with its observation noise; ``backend`` as in
        :class:`~uturn_env.env.UTurnEnv` (the numpy step builds without a compile, for resets alone)."""
        env: gym.Env = UTurnEnv(layout=layout, control_period=control_period, backend=backend,
                                **self.model.env_kwargs(tyre))
        return NoisyObservation(env, self.obs_noise) if self.obs_noise else env


GROUPS = ("random", "wide", "corner", "mixed")


def robustness_set(envelope: Envelope = ENVELOPE) -> list[Case]:
    """The fixed test set of the module docstring, drawn from ``envelope``."""
    wide = envelope.start_options()
    cases = [Case("random", NOMINAL, seed, dict(RANDOM_START)) for seed in range(20)]
    cases += [Case("wide", NOMINAL, seed, dict(wide)) for seed in range(300, 310)]
    cases += [Case("corner", model, 500 + k, None, envelope.obs_noise) for k, model in enumerate(envelope.corners())]
    rng = np.random.default_rng(400)
    cases += [Case("mixed", envelope.sample_model(rng), seed, dict(wide), envelope.obs_noise)
              for seed in range(400, 412)]
    return cases


ROBUSTNESS_CASES = len(robustness_set())


DRAW_SEED = 3000  # first seed of envelope_draw (module docstring: disjoint from every other seed range)


def envelope_draw(count: int, envelope: Envelope = ENVELOPE) -> list[Case]:
    """``count`` runs drawn from the whole envelope: run k is a model uniform in the box (its own generator,
    seeded ``[DRAW_SEED + k, 31]``, so the first runs of a larger draw are those of a smaller one), a start
    uniform in ``envelope.start_options()`` (reset seed ``DRAW_SEED + k``) and ``envelope.obs_noise``."""
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"count must be an integer >= 1, got {count!r}")
    wide = envelope.start_options()
    return [Case("draw", envelope.sample_model(np.random.default_rng([DRAW_SEED + k, 31])), DRAW_SEED + k,
                 dict(wide), envelope.obs_noise) for k in range(count)]
