"""The OCP-assisted variant ("sac-demo"): SAC started from demonstrations of the cell's optimum.

Not the default drivers (those are pure RL, ``demo_episodes = 0``): runs of this variant carry
``variant = "sac-demo"`` in their config, ``agents.export`` ships them apart (``agents/models/sac-demo/``, loaded with
``agents.load(tyre, layout, variant="sac-demo")``, ``meta.json`` says ``uses_ocp_data``), and the leaderboard scores
a run with ``--drivers run:<name>``. It measures how far SAC gets when it is shown the optimal-control solution
first. ``python train.py --tyre 1 --layout awd --demo-episodes 20 --learning-starts 0``.

* **Demonstrations.** The cell's shipped optimum (:func:`uturn_env.ocp.load_optimum`) is replayed open loop through
  the training env (:class:`uturn_env.ocp.ReplayDriver`, the env's own integrator and control period): once from the
  nominal start without noise, then ``demo_episodes - 1`` times from randomised starts (``RANDOM_START``) with
  Gaussian noise of ``demo_action_noise`` on the actions. Every transition (with the env's reward, including the
  crash penalty where an open-loop replay leaves the road near the end) goes into the SAC replay buffer before the
  first update; the buffer is large enough that they stay for the whole run.
* **Behaviour cloning.** The actor's mean action is then fitted to the demonstrated actions (``bc_steps`` Adam steps
  of squared error on the squashed mean), so the first rollouts already drive the optimum's line; SAC's own
  updates take over from there (critics learn from demonstrations and own transitions alike).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from uturn_env import RANDOM_START, UTurnEnv


@dataclass
class Demonstrations:
    """Transitions as arrays: obs (n, 27), action (n, 2), reward (n,), next_obs (n, 27), done (n,)."""

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    done: np.ndarray
    episodes: int
    finished: int  # episodes that reached the finish line
    nominal_time: float  # [s] the noise-free replay's manoeuvre time (nan when it left the road)

    def __len__(self) -> int:
        return int(self.obs.shape[0])


def record(tyre: int, layout: str, episodes: int, action_noise: float, seed: int = 0,
           env_kwargs: dict[str, Any] | None = None) -> Demonstrations:
    """Replay the cell's optimum through the env ``episodes`` times (see the module docstring)."""
    from uturn_env.ocp import ReplayDriver, load_optimum

    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"demo episodes must be an int >= 1, got {episodes!r}")
    if not (isinstance(action_noise, (int, float)) and np.isfinite(action_noise) and action_noise >= 0):
        raise ValueError(f"demo action noise must be a finite number >= 0, got {action_noise!r}")
    kwargs = dict(env_kwargs or {})
    kwargs.update(tyre=tyre, layout=layout)
    env = UTurnEnv(**kwargs)
    replay = ReplayDriver(load_optimum(tyre, layout), control_period=env.control_period, limits=env.model.limits)
    rng = np.random.default_rng(seed)
    rows: dict[str, list[Any]] = {k: [] for k in ("obs", "action", "reward", "next_obs", "done")}
    finished, nominal_time = 0, float("nan")
    for episode in range(episodes):
        noisy = episode > 0
        obs, _ = env.reset(seed=seed + episode, options=RANDOM_START if noisy else None)
        replay.reset()
        for _ in range(400):
            action = replay(obs)
            if noisy and action_noise:
                action = np.clip(action + rng.normal(0.0, action_noise, 2), -1.0, 1.0).astype(np.float32)
            next_obs, reward, terminated, truncated, info = env.step(action)
            for key, value in zip(rows, (obs, action, reward, next_obs, terminated)):
                rows[key].append(value)
            obs = next_obs
            if terminated or truncated:
                break
        if info["termination"] == "finished":
            finished += 1
            if not noisy:
                nominal_time = float(info["manoeuvre_time"])
    return Demonstrations(
        obs=np.asarray(rows["obs"], dtype=np.float32), action=np.asarray(rows["action"], dtype=np.float32),
        reward=np.asarray(rows["reward"], dtype=np.float32), next_obs=np.asarray(rows["next_obs"], dtype=np.float32),
        done=np.asarray(rows["done"], dtype=np.float32), episodes=episodes, finished=finished,
        nominal_time=nominal_time)


def fill_buffer(buffer: Any, demos: Demonstrations) -> None:
    """Add the transitions to an SB3 replay buffer, ``buffer.n_envs`` at a time (the last chunk wraps around)."""
    n_envs = int(buffer.n_envs)
    count = len(demos)
    for start in range(0, count, n_envs):
        idx = np.arange(start, start + n_envs) % count
        buffer.add(demos.obs[idx], demos.next_obs[idx], demos.action[idx], demos.reward[idx], demos.done[idx],
                   [{} for _ in range(n_envs)])


def behaviour_clone(model: Any, demos: Demonstrations, steps: int, batch_size: int = 256, seed: int = 0) -> float:
    """Fit the SAC actor's squashed mean action to the demonstrated actions; returns the final mean squared error."""
    import torch

    actor = model.actor
    device = model.device
    obs = torch.as_tensor(demos.obs, device=device)
    target = torch.as_tensor(demos.action, device=device)
    generator = torch.Generator().manual_seed(seed)
    loss_value = float("nan")
    actor.set_training_mode(True)
    for _ in range(int(steps)):
        idx = torch.randint(0, obs.shape[0], (min(batch_size, obs.shape[0]),), generator=generator)
        mean, _, _ = actor.get_action_dist_params(obs[idx])
        loss = torch.mean((torch.tanh(mean) - target[idx]) ** 2)
        actor.optimizer.zero_grad()
        loss.backward()
        actor.optimizer.step()
        loss_value = float(loss.detach())
    actor.set_training_mode(False)
    return loss_value
