"""The batched env equals the single env; autoreset semantics; the stable-baselines3 adapter."""

import gymnasium as gym
import numpy as np
import pytest

from uturn_env import RANDOM_START, UTurnEnv, UTurnVectorEnv
from uturn_env.drivers import PathFollower
from uturn_env.episode import TERMINATION_NAMES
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
            assert TERMINATION_NAMES[vinfo["termination"][i]] == info["termination"]
        done_single = term or trunc
    # these random actions leave the road after 50 steps: the comparison covered the episode's end, and the next
    # batched step was the autoreset (NEXT_STEP: zero reward, the clock back at 0)
    assert done_single and info["termination"] == "off_road" and k == 50
    assert np.all(vrew == 0.0) and np.all(vinfo["t"] == 0.0) and not vterm.any()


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


def test_step_cars_is_the_full_step_of_those_cars_and_leaves_the_others():
    # the reference: the same cars through the full step of a second batch (and the single env's finish time)
    n = 4
    driver = PathFollower(tyre=3)
    full, lean = (UTurnVectorEnv(num_envs=n, tyre=3, layout="fwd") for _ in range(2))
    full.reset(seed=[2, 3, 4, 5], options=RANDOM_START)
    obs, _ = lean.reset(seed=[2, 3, 4, 5], options=RANDOM_START)
    cars, parked = np.array([0, 2, 3]), lean.states[1].copy()
    ended_at = {}
    for step in range(400):
        actions = np.stack([driver(o) for o in obs])
        fobs, _, fterm, _, finfo = full.step(actions)
        run = np.array([c for c in cars if c not in ended_at])
        if not len(run):
            break
        obs[run], code, times, state, truncated = lean.step_cars(actions[run], run)
        assert not truncated.any()
        np.testing.assert_array_equal(state, finfo["state"][run])
        np.testing.assert_array_equal(lean.states[run], finfo["state"][run])
        for j, c in enumerate(run):
            if code[j] != 0:
                ended_at[c] = step
                assert fterm[c] and code[j] == finfo["termination"][c]
                assert TERMINATION_NAMES[code[j]] == "finished" and times[j] == finfo["manoeuvre_time"][c]
            else:
                np.testing.assert_array_equal(obs[c], fobs[c])
        np.testing.assert_array_equal(lean.states[1], parked)  # not stepped
    assert sorted(ended_at) == [0, 2, 3] and lean.steps[1] == 0
    env = UTurnEnv(3, "fwd")
    o, _ = env.reset(seed=2, options=RANDOM_START)
    while True:
        o, _, term, _, info = env.step(driver(o))
        if term:
            break
    assert lean.time[0] == pytest.approx(info["manoeuvre_time"], abs=1e-10)
    with pytest.raises(ValueError, match=r"shape \(2, 2\)"):
        lean.step_cars(np.zeros((3, 2)), np.array([0, 1]))


def test_step_cars_truncates_as_step_does():
    # max_episode_steps 3: the full step's truncated flags are the reference, step by step
    full, lean = (UTurnVectorEnv(num_envs=3, tyre=3, layout="fwd", max_episode_steps=3) for _ in range(2))
    full.reset(seed=[2, 3, 4], options=RANDOM_START)
    lean.reset(seed=[2, 3, 4], options=RANDOM_START)
    cars = np.array([0, 2])
    for _ in range(3):
        _, _, fterm, ftrunc, _ = full.step(np.zeros((3, 2)))
        _, code, _, _, truncated = lean.step_cars(np.zeros((2, 2)), cars)
        np.testing.assert_array_equal(truncated, ftrunc[cars])
        assert not fterm.any() and (code == 0).all()
    assert truncated.all()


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


def test_sb3_checker_accepts_the_single_env():
    import warnings

    from stable_baselines3.common.env_checker import check_env as sb3_check

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # SB3 reports its objections as warnings
        sb3_check(UTurnEnv(1, "awd"), warn=True, skip_render_check=True)


def test_sb3_sac_trains_on_the_batched_adapter():
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import VecMonitor

    vec = VecMonitor(make_sb3_vec_env(num_envs=4, seed=0, tyre=1, layout="awd", max_episode_steps=40))
    model = SAC("MlpPolicy", vec, learning_starts=100, batch_size=64, policy_kwargs={"net_arch": [32, 32]}, seed=0,
                device="cpu")
    before = [p.detach().clone() for p in model.actor.parameters()]
    model.learn(300)
    assert model.num_timesteps >= 300
    # 300 transitions from 4 cars: the buffer holds them all (75 rows of 4) and the truncations at 40 steps were
    # reset by the adapter, so episodes were completed
    assert model.replay_buffer.size() * vec.num_envs >= 300 and len(model.ep_info_buffer) > 0
    # gradient steps after learning_starts moved the actor
    assert any(not torch.equal(a, p) for a, p in zip(before, model.actor.parameters()))
    action, _ = model.predict(vec.reset(), deterministic=True)
    assert action.shape == (4, 2) and np.all(np.abs(action) <= 1.0)


def test_sb3_adapter_matches_the_single_env():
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
