"""The batched env equals the single env; autoreset semantics; the stable-baselines3 adapter."""

import gymnasium as gym
import numpy as np
import pytest

from uturn_env import RANDOM_START, UTurnEnv, UTurnVectorEnv
from uturn_env.drivers import PathFollower
from uturn_env.vector import make_sb3_vec_env


@pytest.mark.parametrize("backend", ["c", "numpy"])
def test_batched_equals_single(backend):
    n, steps = 4, 160
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (steps, 2))
    actions[:, 1] = np.abs(actions[:, 1])
    venv = UTurnVectorEnv(num_envs=n, tyre=2, layout="awd", backend=backend)
    vobs, _ = venv.reset(seed=[11] * n, options=RANDOM_START)
    env = UTurnEnv(2, "awd", backend=backend)
    obs, _ = env.reset(seed=11, options=RANDOM_START)
    done_single = False
    for k in range(steps):
        vobs, vrew, vterm, vtrunc, vinfo = venv.step(np.repeat(actions[k : k + 1], n, axis=0))
        if done_single:
            break
        obs, rew, term, trunc, info = env.step(actions[k])
        for i in range(n):
            np.testing.assert_allclose(vinfo["state"][i], info["state"], rtol=0, atol=1e-10)
            np.testing.assert_allclose(vobs[i], obs, rtol=0, atol=1e-6)
            assert vrew[i] == pytest.approx(rew, abs=1e-10) and vterm[i] == term
        done_single = term or trunc
    assert done_single or k == steps - 1


def test_batched_distance_starts_equal_single():
    options = {**RANDOM_START, "distance_noise": 30.0}
    venv = UTurnVectorEnv(num_envs=5, tyre=1, layout="rwd")
    vobs, _ = venv.reset(seed=list(range(5)), options=options)
    env = UTurnEnv(1, "rwd")
    for i in range(5):
        obs, info = env.reset(seed=i, options=options)
        np.testing.assert_array_equal(venv.states[i], info["state"])
        np.testing.assert_allclose(vobs[i], obs, atol=1e-6)


def test_batched_equals_single_through_a_finish():
    n = 3
    driver = PathFollower(tyre=3)
    env = UTurnEnv(3, "fwd")
    obs, _ = env.reset(seed=2, options=RANDOM_START)
    venv = UTurnVectorEnv(num_envs=n, tyre=3, layout="fwd")
    venv.reset(seed=[2] * n, options=RANDOM_START)
    while True:
        a = driver(obs)
        obs, _, term, trunc, info = env.step(a)
        _, vrew, vterm, _, vinfo = venv.step(np.repeat(a[None], n, axis=0))
        if term:
            break
    assert info["termination"] == "finished" and vterm.all()
    assert vinfo["_manoeuvre_time"].all()
    np.testing.assert_allclose(vinfo["manoeuvre_time"], info["manoeuvre_time"], atol=1e-10)
    np.testing.assert_allclose(vinfo["exit_speed"], info["exit_speed"], atol=1e-10)


def test_next_step_autoreset():
    venv = gym.make_vec("uturn_env:UTurn-v0", num_envs=2, max_episode_steps=3)
    venv.reset(seed=0)
    for _ in range(3):
        _, _, term, trunc, _ = venv.step(np.zeros((2, 2)))
    assert trunc.all() and not term.any()
    obs, reward, term, trunc, info = venv.step(np.ones((2, 2)))  # this step resets instead of stepping
    assert np.all(reward == 0) and not (term.any() or trunc.any())
    np.testing.assert_allclose(info["state"][:, 0], 55 / 3.6)
    assert np.all(info["t"] == 0)


def test_same_step_autoreset_reports_final_obs():
    venv = UTurnVectorEnv(num_envs=2, max_episode_steps=2, autoreset_mode="SameStep")
    venv.reset(seed=0)
    venv.step(np.zeros((2, 2)))
    obs, _, _, trunc, info = venv.step(np.zeros((2, 2)))
    assert trunc.all() and info["_final_obs"].all()
    assert info["final_obs"][0, 0] != obs[0, 0]  # the reset observation differs from the final one
    np.testing.assert_allclose(venv.states[:, 0], 55 / 3.6)


def test_bad_batched_input():
    with pytest.raises(ValueError, match="num_envs must be an integer >= 1"):
        UTurnVectorEnv(num_envs=0)
    venv = UTurnVectorEnv(num_envs=2)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(2, 2\)"):
        venv.step(np.zeros(2))
    with pytest.raises(ValueError, match="must be finite"):
        venv.step(np.array([[0.0, 0.0], [np.nan, 0.0]]))
    with pytest.raises(ValueError, match="unknown layout"):
        UTurnVectorEnv(num_envs=2, layout="4x4")


def test_sb3_adapter_trains_and_matches():
    from stable_baselines3.common.env_checker import check_env as sb3_check  # noqa: F401
    from stable_baselines3.common.vec_env import VecMonitor

    vec = make_sb3_vec_env(num_envs=3, seed=4, tyre=1, layout="awd")
    obs = vec.reset()
    assert obs.shape == (3, 27)
    single = UTurnEnv(1, "awd")
    sobs, _ = single.reset(seed=4)
    np.testing.assert_allclose(obs[0], sobs)
    mon = VecMonitor(vec)
    mon.reset()
    finished = []
    for _ in range(400):
        obs, reward, done, infos = mon.step(np.tile([0.0, 1.0], (3, 1)))  # full throttle: off the road at the arc
        for i in np.flatnonzero(done):
            finished.append(infos[i])
        if finished:
            break
    assert finished and finished[0]["termination"] == "off_road"
    assert "terminal_observation" in finished[0] and "episode" in finished[0]
