"""The SAC "optimal drivers": configuration (:mod:`agents.config`), training (:mod:`agents.training`) and loading.

>>> import agents                                             # doctest: +SKIP
>>> driver = agents.load(tyre=4, layout="awd")                # doctest: +SKIP
>>> action = driver(obs)                                      # doctest: +SKIP
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

MODELS = Path(__file__).resolve().parent / "models"  # the shipped drivers, installed with the package


class SACDriver:
    """A trained SAC actor as a deterministic driver ``obs -> action`` (numpy in, numpy out)."""

    def __init__(self, folder: str | Path) -> None:
        import torch
        from stable_baselines3 import SAC

        from uturn_env import UTurnEnv

        from .config import load_config

        folder = Path(folder)
        weights = folder / "policy.pt"
        if not weights.exists():
            raise FileNotFoundError(f"no trained driver in {folder} (expected policy.pt and config.json)")
        self.config = load_config(folder / "config.json")
        self.meta: dict[str, Any] = {}
        for name in ("result.json", "meta.json"):
            if (folder / name).exists():
                self.meta.update(json.loads((folder / name).read_text()))
        env = UTurnEnv(**self.config.env_kwargs())
        model = SAC("MlpPolicy", env, policy_kwargs={"net_arch": list(self.config.net_arch)}, device="cpu",
                    buffer_size=1, learning_starts=0)
        try:
            state = torch.load(weights, map_location="cpu", weights_only=True)
            model.policy.actor.load_state_dict(state)
        except Exception as err:  # noqa: BLE001 - any unpickling/shape problem is a corrupt model file
            raise ValueError(f"{weights} is not a valid policy file for this config: {err}") from err
        model.policy.set_training_mode(False)
        self.policy = model.policy
        self.folder = folder

        from .training import PolicyDriver

        self._drive = PolicyDriver(self.policy)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self._drive(obs)


#: Shipped driver families, all but the last pure RL (no optimal-control data in training):
#: "sac-es" (the default): the SAC actors fine-tuned by evolution strategies on the manoeuvre time
#: (agents.finetune; with ``train.py --adapt``, its adaptive ES, agents.adaptive), in agents/models/sac-es/;
#: "sac": the SAC actors as ``train.py`` left them, in agents/models/;
#: "sac-demo": the OCP-assisted variant, started from demonstrations of the optimum (agents.demos), in
#: agents/models/sac-demo/.
VARIANTS = ("sac-es", "sac", "sac-demo")
DEFAULT_VARIANT = "sac-es"


def model_folder(tyre: int, layout: str, variant: str = DEFAULT_VARIANT, root: Path | None = None) -> Path:
    """Where the shipped ``variant`` driver of a cell lives (under ``root``, default the package's agents/models/)."""
    from uturn_env.paper import cell_name
    from uturn_env.params import get_layout, get_tyre

    get_tyre(tyre)
    if variant not in VARIANTS:
        raise ValueError(f"unknown driver variant {variant!r}: allowed are {', '.join(VARIANTS)}")
    root = MODELS if root is None else Path(root)
    base = root if variant == "sac" else root / variant
    return base / cell_name(tyre, get_layout(layout).name)


#: The weights file of each kind of driver folder: an SAC actor (:class:`SACDriver`) or an adaptive driver
#: (:class:`agents.adaptive.AdaptiveDriver`, what ``python train.py --adapt`` makes).
WEIGHT_FILES = ("policy.pt", "adaptive.npz")


def weights_file(folder: str | Path) -> Path:
    """The weights file of a driver folder (:data:`WEIGHT_FILES`); FileNotFoundError naming them if it has none."""
    for name in WEIGHT_FILES:
        if (Path(folder) / name).is_file():
            return Path(folder) / name
    raise FileNotFoundError(f"no trained driver in {folder} (expected {' or '.join(WEIGHT_FILES)} and config.json)")


def load_folder(folder: str | Path) -> Any:
    """The driver of a folder, whichever kind it holds (:func:`weights_file`): observations in, actions out."""
    if weights_file(folder).name == "policy.pt":
        return SACDriver(folder)
    from .adaptive import AdaptiveDriver

    return AdaptiveDriver.load(folder)


def actor_default(tyre: int, layout: str) -> Path:
    """The shipped default driver folder of a cell where it is an SAC actor (made without ``--adapt``): what the
    analyses that move an actor's weights start from (eval.tradeoff, eval.adaptation). ValueError naming the cell
    where the default is an adaptive driver."""
    folder = model_folder(tyre, layout)
    if weights_file(folder).name != "policy.pt":
        raise ValueError(f"the default driver of {tyre}-{layout} ({folder}) is an adaptive driver (python train.py "
                         "--adapt); this analysis starts from an SAC actor (a default made without --adapt)")
    return folder


def load(tyre: int, layout: str, variant: str = DEFAULT_VARIANT) -> Any:
    """The shipped driver of a cell: by default the fine-tuned one (``agents/models/sac-es/tyre<T>_<layout>/``),
    with ``variant="sac"`` the SAC actor before fine-tuning (``agents/models/tyre<T>_<layout>/``), with
    ``variant="sac-demo"`` the OCP-assisted one (``agents/models/sac-demo/tyre<T>_<layout>/``). Each folder's
    ``meta.json`` holds the exact command that made it. A driver made with ``python train.py ... --adapt`` is an
    :class:`agents.adaptive.AdaptiveDriver` (call ``reset()`` before each run, as ``uturn_env.evaluation.rollout``
    does), one made without it an :class:`SACDriver` (:func:`load_folder`)."""
    folder = model_folder(tyre, layout, variant)
    if not folder.exists():
        raise FileNotFoundError(f"no shipped {variant} driver for tyre {tyre}, layout {layout!r} "
                                f"(looked in {folder})")
    return load_folder(folder)
