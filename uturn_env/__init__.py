"""uturn_env: the minimum-time U-turn of Tavernini et al. (2013) as a Gymnasium environment.

``import uturn_env`` registers ``UTurn-v0`` (single car, ``gym.make``) with a native batched version
(``gym.make_vec``). The physics is in :mod:`uturn_env.dynamics`, the optimum in :mod:`uturn_env.ocp`.
"""

from gymnasium.envs.registration import register, registry

from .dynamics import STATE_NAMES, STATE_UNITS, derivatives, trim_state
from .env import MAX_EPISODE_STEPS, RANDOM_START, START_SPEED, UTurnEnv
from .params import (
    DRIVER_LIMITS,
    LAYOUTS,
    TYRES,
    DriverLimits,
    Layout,
    Model,
    Tyre,
    Vehicle,
    get_layout,
    get_tyre,
    make_model,
)
from .road import U_TURN, Road, u_turn
from .vector import UTurnVectorEnv

__version__ = "0.1.0"

ENV_ID = "UTurn-v0"

if ENV_ID not in registry:
    register(
        id=ENV_ID,
        entry_point="uturn_env.env:UTurnEnv",
        vector_entry_point="uturn_env.vector:UTurnVectorEnv",
        max_episode_steps=MAX_EPISODE_STEPS,
    )

__all__ = [
    "DRIVER_LIMITS", "ENV_ID", "LAYOUTS", "MAX_EPISODE_STEPS", "RANDOM_START", "START_SPEED", "STATE_NAMES",
    "STATE_UNITS", "TYRES", "U_TURN", "DriverLimits", "Layout", "Model", "Road", "Tyre", "UTurnEnv",
    "UTurnVectorEnv", "Vehicle", "derivatives", "get_layout", "get_tyre", "make_model", "trim_state", "u_turn",
]
