"""UTurnVectorEnv: N cars stepped as numpy arrays through the same equations and episode rules as UTurnEnv.

``gym.make_vec("uturn_env:UTurn-v0", num_envs=N)`` returns this class. The physics is the compiled (or numpy)
integrator of :mod:`uturn_env.simulate` over the whole batch; the driver, observation, termination and reward rules
are the functions of :mod:`uturn_env.episode`, evaluated with the numpy backend. :func:`make_sb3_vec_env` wraps it
for stable-baselines3, which does not accept Gymnasium vector envs.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import episode
from .backend import NUMPY
from .dynamics import ALPHA, BETA, N_SIM, N_STATES, OMEGA, SS, STEER, TORQUE, V
from .env import MAX_EPISODE_STEPS, UTurnEnv, start_state


class UTurnVectorEnv(VectorEnv):
    """``num_envs`` independent U-turn cars. Takes every argument of :class:`UTurnEnv` (same meaning) plus
    ``num_envs``, ``max_episode_steps`` (truncation, 400 by default as for the registered id) and
    ``autoreset_mode`` (Gymnasium's ``NEXT_STEP`` by default, or ``SAME_STEP``).

    ``info`` holds arrays over the batch: ``state`` (N, 14), ``steer``, ``torque``, ``t``, the reward parts,
    ``termination`` (integer codes, names in ``uturn_env.episode.TERMINATION_NAMES``) and, masked by
    ``_manoeuvre_time`` etc., the finish values of the cars that finished in this step.

    ``pickle`` and ``copy.deepcopy`` carry the whole batch (states, times, step counts, every car's RNG, the reset
    options); the copy shares nothing with the original.
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, *, max_episode_steps: int = MAX_EPISODE_STEPS,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP, render_mode: str | None = None,
                 **env_kwargs: Any) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, int) or max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be an integer >= 1, got {max_episode_steps!r}")
        try:
            self.autoreset_mode = AutoresetMode(autoreset_mode)
        except ValueError as err:
            raise ValueError(f"unknown autoreset_mode {autoreset_mode!r}: allowed are 'NextStep', 'SameStep'") from err
        if self.autoreset_mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ValueError(f"unsupported autoreset_mode {autoreset_mode!r}: allowed are NEXT_STEP and SAME_STEP")
        if render_mode is not None:
            raise ValueError("the batched env does not render; use UTurnEnv(render_mode=...) for pictures")
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        # one scalar env validates the arguments and holds the model, road and integrator we share
        self._template = UTurnEnv(**env_kwargs)
        self.model, self.road = self._template.model, self._template.road
        self.integrator = self._template.integrator
        self.control_period = self._template.control_period
        self.num_envs = int(num_envs)
        self.max_episode_steps = max_episode_steps
        self.render_mode = None
        self.single_action_space = self._template.action_space
        self.single_observation_space = self._template.observation_space
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)

        n = self.num_envs
        self._z = np.zeros((n, N_SIM))
        self._next = np.zeros((n, N_SIM))
        self._obs = np.zeros((n, episode.OBSERVATION_SIZE))
        self._code, self._frac = np.zeros(n), np.zeros(n)
        self.time = np.zeros(n)
        self.steps = np.zeros(n, dtype=np.int64)
        self._needs_reset = np.zeros(n, dtype=bool)
        self._rngs = [seeding.np_random(None)[0] for _ in range(n)]
        self._options: dict[str, Any] | None = None
        self._lean: tuple[np.ndarray, ...] | None = None  # step_cars' buffers, made at its first call

    # ------------------------------------------------------------------ API
    @property
    def states(self) -> np.ndarray:
        """(N, 14): the 14 states of every car, MODEL.md order, SI units (a copy)."""
        return self._z[:, :N_STATES].copy()

    @property
    def sim_states(self) -> np.ndarray:
        """(N, 16): what the integrator steps for every car, the 14 states followed by the driver's steer [rad] and
        torque [m] (a copy; :mod:`uturn_env.jacobians` takes these)."""
        return self._z.copy()

    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset all cars. ``seed``: an int (car i gets seed + i), a list of N seeds, or None.
        ``options`` as for :meth:`UTurnEnv.reset`, plus ``reset_mask`` (bool array: reset only those cars)."""
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        mask = np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        if mask.shape != (self.num_envs,):
            raise ValueError(f"reset_mask must be a bool array of shape ({self.num_envs},), got {mask.shape}")
        if seed is not None:
            seeds = [seed + i for i in range(self.num_envs)] if isinstance(seed, int) else list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed must be an int or a list of {self.num_envs} seeds, got {seed!r}")
            for i, s in enumerate(seeds):
                if mask[i]:
                    self._rngs[i] = seeding.np_random(s)[0]
        self._options = options
        self._reset_cars(np.flatnonzero(mask))
        self._needs_reset[mask] = False
        return self._observation(), self._info()

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        a = check_actions(actions, self.num_envs)
        restart: Any = np.flatnonzero(self._needs_reset) if self.autoreset_mode == AutoresetMode.NEXT_STEP else []
        before = self._z
        self.integrator.control(before, a, self._next, self._obs, self._code, self._frac)
        self._z, self._next = self._next, self._z
        z = self._z
        code, truncated = self._advance(self._code, self._frac, slice(None))
        finished = code == episode.FINISHED
        frac = self._frac
        tpl = self._template
        reward_time, reward_progress, reward_penalty = episode.step_reward(
            before[:, SS], z[:, SS], code, frac, self.control_period, self.road, tpl.progress_weight,
            tpl.reference_speed, tpl.crash_penalty, NUMPY)
        reward = reward_time + reward_progress + reward_penalty
        terminated = code != episode.RUNNING

        info = self._info()
        info.update(reward_time=reward_time, reward_progress=reward_progress, reward_penalty=reward_penalty,
                    termination=code)
        exit_values = before + frac[:, None] * (z - before)
        for key, value in (("manoeuvre_time", self.time), ("exit_speed", exit_values[:, V]),
                           ("exit_drift", exit_values[:, BETA]), ("exit_yaw_rate", exit_values[:, OMEGA]),
                           ("exit_heading", exit_values[:, ALPHA])):
            info[key] = np.where(finished, value, np.nan)
            info["_" + key] = finished.copy()

        if len(restart):  # NEXT_STEP autoreset: these cars ended last step; this step resets them
            self._reset_cars(restart)
            reward[restart] = 0.0
            terminated[restart] = truncated[restart] = False
            for key in ("reward_time", "reward_progress", "reward_penalty"):
                info[key][restart] = 0.0
            info["termination"][restart] = episode.RUNNING
            for key in ("manoeuvre_time", "exit_speed", "exit_drift", "exit_yaw_rate", "exit_heading"):
                info[key][restart], info["_" + key][restart] = np.nan, False
            info.update({k: v for k, v in self._info().items() if k in ("state", "steer", "torque", "t")})
        done = terminated | truncated
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._needs_reset = done
            return self._observation(fresh=len(restart) > 0), reward, terminated, truncated, info
        # SAME_STEP: report the final observation and reset the finished cars now
        final_obs = self._observation(fresh=False)
        ended = np.flatnonzero(done)
        if len(ended):
            self._reset_cars(ended)
            info["final_obs"] = final_obs
            info["_final_obs"] = done.copy()
            info["final_info"] = {k: v for k, v in info.items() if not k.startswith("final")}
            info["_final_info"] = done.copy()
        return self._observation(fresh=len(ended) > 0), reward, terminated, truncated, info

    def step_cars(self, actions: Any, cars: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                                  np.ndarray]:
        """A lean control step of the cars ``cars`` (an index array) alone, for population rollouts that only need
        each run's end: per car the same arithmetic as :meth:`step`, but no rewards, no ``info`` and no autoreset;
        the other cars keep their state, a car that ended stays where it ended (call :meth:`reset` before
        :meth:`step` again). ``actions`` (len(cars), 2) as for :meth:`step`. Returns the stepped cars'
        observations (float32, as :meth:`step` reports them), termination codes (int64), times [s] (the
        manoeuvre time of a car that finished in this step), states (n, 14) and truncation flags (still running
        at ``max_episode_steps``: :meth:`step`'s ``truncated``)."""
        cars = np.asarray(cars, dtype=np.int64)
        a = check_actions(actions, len(cars))
        n = len(cars)
        if self._lean is None:  # buffers of the whole batch, used for their first n rows (addresses stay cached)
            self._lean = (np.empty((self.num_envs, N_SIM)), np.empty((self.num_envs, 2)),
                          np.empty((self.num_envs, N_SIM)), np.empty((self.num_envs, episode.OBSERVATION_SIZE)),
                          np.empty(self.num_envs), np.empty(self.num_envs))
        before, acts, after, obs, code, frac = self._lean
        np.take(self._z, cars, axis=0, out=before[:n])
        acts[:n] = a
        self.integrator.control(before, acts, after, obs, code, frac, rows=n)
        self._z[cars] = after[:n]
        codes, truncated = self._advance(code[:n], frac[:n], cars)
        return obs[:n].astype(np.float32), codes, self.time[cars], after[:n, :N_STATES].copy(), truncated

    def _advance(self, code: np.ndarray, frac: np.ndarray, cars: Any) -> tuple[np.ndarray, np.ndarray]:
        """After the control step of the cars ``cars`` (an index array, or ``slice(None)`` for all): their clocks and
        step counts move on; returns their termination codes (int64) and truncation flags (the one home of the
        truncation rule: still running at ``max_episode_steps``)."""
        self.time[cars] += frac * self.control_period
        self.steps[cars] += 1
        codes = code.astype(np.int64)
        return codes, (codes == episode.RUNNING) & (self.steps[cars] >= self.max_episode_steps)

    # ------------------------------------------------------------------ helpers
    def _reset_cars(self, index: np.ndarray | list[int]) -> None:
        # all start rows first: a start off the road (ValueError) leaves every car as it was
        rows = [start_state(self._options, self._rngs[i], self.model, self.road) for i in index]
        for i, row in zip(index, rows):
            self._z[i] = row
            self.time[i] = 0.0
            self.steps[i] = 0

    def _observation(self, fresh: bool = True) -> np.ndarray:
        """Observations of all cars; after a control step (fresh=False) the step's own ones are reused."""
        return (self.integrator.observe(self._z) if fresh else self._obs).astype(np.float32)

    def _info(self) -> dict[str, Any]:
        return {"state": self._z[:, :N_STATES].copy(), "steer": self._z[:, STEER].copy(),
                "torque": self._z[:, TORQUE].copy(), "t": self.time.copy()}


def check_actions(actions: Any, num_envs: int) -> np.ndarray:
    """Actions as a (N, 2) float64 array clipped to [-1, 1]; a clear error for a bad shape or NaN/inf."""
    try:
        arr = np.asarray(actions, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"actions must be a ({num_envs}, 2) array of numbers, got {actions!r}") from err
    if arr.shape != (num_envs, 2):
        raise ValueError(f"actions must have shape ({num_envs}, 2), got {arr.shape}")
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"actions must be finite, got {arr[tuple(bad)]!r} at index {tuple(int(i) for i in bad)}")
    return np.clip(arr, -1.0, 1.0)


def make_sb3_vec_env(num_envs: int = 1, seed: int | None = None, **env_kwargs: Any) -> Any:
    """A stable-baselines3 ``VecEnv`` over :class:`UTurnVectorEnv` (SB3 does not accept Gymnasium vector envs).

    SB3 semantics: finished cars are reset in the same step, their last observation is in
    ``infos[i]["terminal_observation"]`` and ``infos[i]["TimeLimit.truncated"]`` marks a truncation; the finish
    values (``manoeuvre_time``, ``exit_speed``, ...) and ``termination`` name are in ``infos[i]`` at the end.
    """
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv

    class SB3UTurnVecEnv(VecEnv):
        def __init__(self) -> None:
            self.venv = UTurnVectorEnv(num_envs, autoreset_mode=AutoresetMode.SAME_STEP, **env_kwargs)
            super().__init__(self.venv.num_envs, self.venv.single_observation_space, self.venv.single_action_space)
            self._actions = np.zeros((self.num_envs, 2))
            if seed is not None:
                self.seed(seed)

        def reset(self) -> np.ndarray:
            seeds = None if all(s is None for s in self._seeds) else self._seeds
            options = self._options[0] if self._options and self._options[0] else None
            obs, _ = self.venv.reset(seed=seeds, options=options)
            self._reset_seeds()
            return obs

        def step_async(self, actions: np.ndarray) -> None:
            self._actions = actions

        def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
            obs, reward, terminated, truncated, info = self.venv.step(self._actions)
            done = terminated | truncated
            infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
            for i in np.flatnonzero(done):
                entry = {"terminal_observation": info["final_obs"][i],
                         "TimeLimit.truncated": bool(truncated[i] and not terminated[i]),
                         "termination": episode.TERMINATION_NAMES[int(info["termination"][i])]}
                if info["_manoeuvre_time"][i]:
                    for key in ("manoeuvre_time", "exit_speed", "exit_drift", "exit_yaw_rate", "exit_heading"):
                        entry[key] = float(info[key][i])
                infos[i] = entry
            return obs, reward.astype(np.float32), done, infos

        def close(self) -> None:
            self.venv.close()

        def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
            return [getattr(self.venv._template, attr_name) for _ in self._get_indices(indices)]

        def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
            raise AttributeError(f"cannot set {attr_name!r}: the batched U-turn env shares one configuration")

        def env_method(self, method_name: str, *args: Any, indices: Any = None, **kwargs: Any) -> list[Any]:
            method = getattr(self.venv._template, method_name)
            return [method(*args, **kwargs) for _ in self._get_indices(indices)]

        def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
            return [False for _ in self._get_indices(indices)]

    return SB3UTurnVecEnv()
