"""Copies of the envs (pickle round trips and deep copies) carry the whole episode and are independent."""

import copy
import pickle

import gymnasium as gym
import numpy as np
import pytest

from uturn_env import RANDOM_START, UTurnEnv, UTurnVectorEnv

COPIERS = {"pickle": lambda env: pickle.loads(pickle.dumps(env)), "deepcopy": copy.deepcopy}


def random_actions(seed, n, shape=(2,)):
    return np.random.default_rng(seed).uniform(-1.0, 1.0, (n, *shape))


@pytest.mark.parametrize("how", sorted(COPIERS))
@pytest.mark.parametrize("backend, trig", [("c", "libm"), ("c", "vector"), ("numpy", "libm")])
def test_single_env_copy_continues_identically(how, backend, trig):
    env = UTurnEnv(4, "awd", backend=backend, trig=trig)
    env.reset(seed=3, options=RANDOM_START)
    for a in random_actions(0, 5):
        env.step(a)
    twin = COPIERS[how](env)
    assert twin.integrator.backend == backend and twin.integrator.trig == trig
    assert twin.time == env.time and np.array_equal(twin.sim_state, env.sim_state)
    for a in random_actions(1, 20):
        mine, theirs = env.step(a), twin.step(a)
        assert np.array_equal(mine[0], theirs[0]) and mine[1:4] == theirs[1:4]
        assert mine[4]["t"] == theirs[4]["t"] and np.array_equal(mine[4]["state"], theirs[4]["state"])
    # the RNG state was copied too: the next randomised starts agree
    assert np.array_equal(env.reset(options=RANDOM_START)[0], twin.reset(options=RANDOM_START)[0])
    # independent: driving the copy leaves the original where it was
    before, t_before = env.sim_state, env.time
    for a in random_actions(2, 5):
        twin.step(a)
    assert np.array_equal(env.sim_state, before) and env.time == t_before
    assert not np.array_equal(twin.sim_state, before)


@pytest.mark.parametrize("how", sorted(COPIERS))
def test_vector_env_copy_continues_identically(how):
    n = 4
    venv = UTurnVectorEnv(num_envs=n, tyre=2, layout="rwd", max_episode_steps=12)
    venv.reset(seed=7, options=RANDOM_START)
    for a in random_actions(0, 5, (n, 2)):
        venv.step(a)
    twin = COPIERS[how](venv)
    assert twin.integrator is twin._template.integrator and twin.integrator is not venv.integrator
    # 20 more steps: through the truncation at 12 steps and the autoreset with the copied RNGs and options
    for a in random_actions(1, 20, (n, 2)):
        obs, rew, term, trunc, info = venv.step(a)
        tobs, trew, tterm, ttrunc, tinfo = twin.step(a)
        assert np.array_equal(obs, tobs) and np.array_equal(rew, trew)
        assert np.array_equal(term, tterm) and np.array_equal(trunc, ttrunc)
        assert np.array_equal(info["state"], tinfo["state"]) and np.array_equal(info["t"], tinfo["t"])
    assert np.array_equal(venv.steps, twin.steps)
    before = venv.states
    for a in random_actions(2, 3, (n, 2)):
        twin.step(a)
    assert np.array_equal(venv.states, before) and not np.array_equal(twin.states, before)


def test_wrapped_env_deep_copies():
    env = gym.make("uturn_env:UTurn-v0", tyre=4, layout="awd")
    env.reset(seed=0)
    for a in random_actions(0, 3):
        env.step(a)
    twin = copy.deepcopy(env)
    for a in random_actions(1, 10):
        mine, theirs = env.step(a), twin.step(a)
        assert np.array_equal(mine[0], theirs[0]) and mine[1:4] == theirs[1:4]
    assert twin.unwrapped is not env.unwrapped


def test_rendering_env_copies_without_its_window():
    env = UTurnEnv(1, "awd", render_mode="rgb_array")
    env.reset(seed=0)
    env.step(np.array([0.0, 1.0]))
    first = env.render()
    twin = copy.deepcopy(env)
    assert twin._renderer is None and twin.path == env.path
    assert np.array_equal(twin.render(), first)
    env.close()
    twin.close()
