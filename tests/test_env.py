"""UTurnEnv: Gymnasium API, registration, rewards, episode ends, integrator accuracy, bad input."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import uturn_env
from uturn_env import RANDOM_START, UTurnEnv, UTurnVectorEnv
from uturn_env.drivers import PathFollower

CELLS = [(t, lay) for t in (1, 2, 3, 4) for lay in ("fwd", "rwd", "awd")]
DT, V_REF, PENALTY = 0.05, 20.0, 10.0  # the defaults: control period [s], reference speed [m/s], crash penalty [s]
U_TURN_LENGTH = 30.0 + 10.0 * math.pi + 30.0  # MODEL.md §7: 30 m straight, 180 deg arc of radius 10 m, 30 m straight


@pytest.mark.parametrize("tyre,layout", CELLS)
def test_check_env_no_warnings(tyre, layout):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(UTurnEnv(tyre, layout), skip_render_check=True)


def test_registration():
    env = gym.make("uturn_env:UTurn-v0", tyre=4, layout="awd")
    assert env.unwrapped.model.tyre.name == "gravel" and env.unwrapped.model.layout.drive_split == 0.5
    assert env.spec.max_episode_steps == uturn_env.MAX_EPISODE_STEPS
    env = gym.make("UTurn-v0", tyre=1, layout="fwd")
    assert env.unwrapped.model.layout.name == "fwd"
    venv = gym.make_vec("uturn_env:UTurn-v0", num_envs=3, tyre=2, layout="rwd")
    assert isinstance(venv, UTurnVectorEnv) and venv.num_envs == 3
    assert venv.max_episode_steps == uturn_env.MAX_EPISODE_STEPS and venv.model.tyre.name == "wet asphalt"


def drive(env, driver, seed=0, options=None, states=None):
    """One episode; the 14 states at the reset and after every step are appended to ``states`` if given."""
    obs, info = env.reset(seed=seed, options=options)
    if states is not None:
        states.append(info["state"])
    total, steps = 0.0, 0
    actions = []
    while True:
        action = driver(obs)
        actions.append(action)
        obs, reward, terminated, truncated, info = env.step(action)
        if states is not None:
            states.append(info["state"])
        total += reward
        steps += 1
        if terminated or truncated:
            return total, info, np.array(actions)


def crossing_time(states, length, dt=DT):
    """When the car crossed ss = length, by linear interpolation of ss between the two states around it."""
    ss = np.array([s[11] for s in states])
    k = int(np.argmax(ss >= length))
    assert k > 0 and ss[k] >= length > ss[k - 1]
    return (k - 1) * dt + dt * (length - ss[k - 1]) / (ss[k] - ss[k - 1])


def test_finished_return_is_minus_time_plus_constant():
    states = []
    total, info, actions = drive(UTurnEnv(3, "awd"), PathFollower(tyre=3), states=states)
    assert info["termination"] == "finished"
    finish = crossing_time(states, U_TURN_LENGTH)
    # the finish time is interpolated inside the last step, not rounded to the step
    assert (len(actions) - 1) * DT < finish < len(actions) * DT
    assert info["manoeuvre_time"] == pytest.approx(finish, abs=1e-12)
    # the time terms sum to -T and the potential-based progress terms telescope to L / v_ref = 4.571 s
    assert U_TURN_LENGTH / V_REF == pytest.approx(4.5708, abs=1e-4)
    assert total == pytest.approx(-finish + U_TURN_LENGTH / V_REF, abs=1e-9)
    for key in ("exit_speed", "exit_drift", "exit_yaw_rate", "exit_heading"):
        assert math.isfinite(info[key])
    # without shaping the return is exactly -T
    states0 = []
    total0, info0, _ = drive(UTurnEnv(3, "awd", progress_weight=0.0), PathFollower(tyre=3), states=states0)
    assert total0 == pytest.approx(-crossing_time(states0, U_TURN_LENGTH), abs=1e-12)


def test_finish_time_on_a_straight_road():
    """Coasting down a 10 m straight: ss grows at the speed V (alpha = beta = 0, no curvature), so the finish
    time lies between 10 m / max V and 10 m / min V (V decays slightly while coasting); the return is
    -T + 10 m / v_ref."""
    straight = uturn_env.Road(segments=((10.0, 0.0),))
    states = []
    total, info, actions = drive(UTurnEnv(1, "awd", road=straight), lambda obs: np.zeros(2), states=states)
    assert info["termination"] == "finished" and len(actions) == 14  # 10 m at 55 km/h: 0.6545 s
    speeds = np.array([s[0] for s in states])
    assert np.all(np.array([s[[1, 13]] for s in states]) == 0.0)  # straight running
    assert 10.0 / speeds.max() <= info["manoeuvre_time"] <= 10.0 / speeds.min()
    assert 10.0 / speeds.max() == pytest.approx(10.0 / (55 / 3.6))
    assert info["manoeuvre_time"] == pytest.approx(crossing_time(states, 10.0), abs=1e-12)
    assert total == pytest.approx(-info["manoeuvre_time"] + 10.0 / V_REF, abs=1e-12)


def test_halving_the_step_changes_the_finish_time_by_less_than_0p1_percent():
    coarse = UTurnEnv(3, "awd", substeps=5)
    _, info, actions = drive(coarse, PathFollower(tyre=3))
    assert info["termination"] == "finished"
    times = []
    for substeps in (5, 10, 20):
        env = UTurnEnv(3, "awd", substeps=substeps)
        env.reset(seed=0)
        for a in actions:
            _, _, terminated, _, step_info = env.step(a)
            if terminated:
                break
        assert step_info["termination"] == "finished"
        times.append(step_info["manoeuvre_time"])
    assert times[0] == pytest.approx(info["manoeuvre_time"], abs=1e-12)
    assert abs(times[1] - times[0]) / times[1] < 1e-3
    assert abs(times[2] - times[1]) / times[2] < 1e-3


def test_edge_distance_is_the_off_road_rule():
    from uturn_env.backend import NUMPY
    from uturn_env.episode import OFF_ROAD, edge_distance, termination

    env = UTurnEnv(4, "rwd")
    a, b = env.model.vehicle.cg_to_front, env.model.vehicle.cg_to_rear
    z = np.zeros((16, 4))
    z[0], z[11] = 10.0, 20.0  # moving, on the first straight (no other termination)
    z[12], z[13] = [3.0, 0.0, -4.5, 1.0], [0.0, math.pi / 2, 0.0, -math.pi / 2]
    # closed forms on the 5 m half-widths: 5 - 3; across the road (axles at -b, +a); 0.5 m from the right edge;
    # across the other way (rear axle at 1 + b)
    expected = [2.0, 5.0 - max(a, b), 0.5, 5.0 - (1.0 + b)]
    assert np.allclose(edge_distance(list(z), env.model, env.road, NUMPY), expected)
    rng = np.random.default_rng(0)
    z = np.zeros((16, 500))
    z[0], z[11], z[12], z[13] = 10.0, 20.0, rng.uniform(-6, 6, 500), rng.uniform(-1.5, 1.5, 500)
    edge = edge_distance(list(z), env.model, env.road, NUMPY)
    assert ((edge < 0) == (termination(list(z), env.model, env.road, NUMPY) == OFF_ROAD)).all() and (edge < 0).any()


def test_off_road_terminates_with_penalty():
    env = UTurnEnv(1, "awd")
    env.reset(seed=0)
    total, steps = 0.0, 0
    for _ in range(400):  # full throttle, no steering: leaves the road at the arc
        _, reward, terminated, truncated, info = env.step(np.array([0.0, 1.0]))
        total, steps = total + reward, steps + 1
        if terminated:
            break
    # the return: -(time driven) + (distance driven) / v_ref - the penalty
    assert info["state"][11] < U_TURN_LENGTH
    assert total == pytest.approx(-steps * DT + info["state"][11] / V_REF - PENALTY, abs=1e-9)
    assert info["termination"] == "off_road"
    assert info["reward_penalty"] == -PENALTY
    # the car is off the road: its front axle is beyond the outer (right) edge or the left one
    s = info["state"]
    front = s[12] + env.model.vehicle.cg_to_front * math.sin(s[13])
    rear = s[12] - env.model.vehicle.cg_to_rear * math.sin(s[13])
    assert max(abs(front), abs(rear)) > 5.0


def test_stall_and_truncation():
    straight = uturn_env.Road(segments=((500.0, 0.0),))
    env = gym.make("UTurn-v0", tyre=1, layout="awd", road=straight)
    env.reset(seed=0)
    for _ in range(400):  # brake hard and hold: the car stops
        _, _, terminated, truncated, info = env.step(np.array([0.0, -1.0]))
        if terminated or truncated:
            break
    assert terminated and info["termination"] == "stalled"
    env = gym.make("UTurn-v0", tyre=1, layout="awd", max_episode_steps=10)
    env.reset(seed=0)
    for _ in range(10):
        _, _, terminated, truncated, _ = env.step(np.array([0.0, 0.0]))
    assert truncated and not terminated


def test_start_state_is_table3():
    env = UTurnEnv(2, "fwd")
    obs, info = env.reset(seed=0)
    s = info["state"]
    assert s[0] == pytest.approx(55 / 3.6)
    assert s[3] == pytest.approx(s[0] / 0.28) and s[4] == pytest.approx(s[0] / 0.28)
    assert s[9] == pytest.approx(0.96 / 2.49) and s[10] == pytest.approx(1.53 / 2.49)
    assert np.all(s[[1, 2, 5, 6, 7, 8, 11, 12, 13]] == 0)
    assert info["steer"] == 0 and info["torque"] == 0
    assert env.observation_space.contains(obs)


def test_seeded_random_starts_are_reproducible():
    env = UTurnEnv(4, "awd")
    a, _ = env.reset(seed=5, options=RANDOM_START)
    b, _ = env.reset(seed=5, options=RANDOM_START)
    c, _ = env.reset(seed=6, options=RANDOM_START)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    s = env.state
    assert abs(s[0] - 55 / 3.6) <= 1.0 and abs(s[12]) <= 0.5 and abs(s[13]) <= 0.05
    d, _ = env.reset(seed=5)
    assert env.state[0] == pytest.approx(55 / 3.6)  # randomisation is off by default


def test_distance_starts_down_the_road():
    env = UTurnEnv(1, "awd")
    length = env.road.length
    obs, info = env.reset(seed=0, options={"distance": 40.0})
    assert info["state"][11] == 40.0 and info["t"] == 0.0
    assert obs[19] == pytest.approx((length - 40.0) / length, abs=1e-6)
    assert obs[20] == pytest.approx(1.0)  # on the arc: K * 10 m = 1
    # the distance draw comes after speed/offset/heading, so RANDOM_START resets are unchanged by it
    env.reset(seed=3, options=RANDOM_START)
    plain = env.state.copy()
    spread = [env.reset(seed=s, options={**RANDOM_START, "distance_noise": 30.0})[1]["state"] for s in range(200)]
    assert np.array_equal(spread[3][[0, 12, 13]], plain[[0, 12, 13]])
    ss = np.array([s[11] for s in spread])
    assert ss.min() == 0.0 and ss.max() <= 30.0
    assert 0.4 < np.mean(ss == 0.0) < 0.6  # noise clipped at the start line: about half start there
    # the progress reward counts from the start's own distance, not from the start line
    seed = int(np.argmax(ss > 0.0))
    env.reset(seed=seed, options={**RANDOM_START, "distance_noise": 30.0})
    _, reward, _, _, info = env.step(np.array([0.0, 0.0], dtype=np.float32))
    assert reward == pytest.approx(-DT + (info["state"][11] - ss[seed]) / V_REF, abs=1e-12)
    assert 0.7 < info["state"][11] - ss[seed] < 0.85  # one step at about 55 km/h


@pytest.mark.parametrize("options,match", [
    ({"distance": -1.0}, "'distance' must be in"),
    ({"distance": 91.5}, "'distance' must be in"),
    ({"distance_noise": -2.0}, "'distance_noise' must be >= 0"),
    ({"distance": float("nan")}, "'distance' must be a finite number"),
    ({"start_line": 1.0}, "unknown reset option"),
])
def test_bad_distance_options(options, match):
    with pytest.raises(ValueError, match=match):
        UTurnEnv(1, "awd").reset(seed=0, options=options)


@pytest.mark.parametrize("kwargs,match", [
    ({"tyre": 5}, "unknown tyre 5"),
    ({"layout": "xwd"}, "unknown layout 'xwd'"),
    ({"max_steer_rate": -1.0}, "max_steer_rate must be > 0"),
    ({"max_steer": float("nan")}, "max_steer must be a finite number"),
    ({"control_period": 0.0}, "control_period must be a finite number > 0"),
    ({"substeps": 0}, "substeps must be an integer >= 1"),
    ({"render_mode": "ascii"}, "unknown render_mode 'ascii'"),
    ({"backend": "gpu"}, "unknown backend 'gpu'"),
    ({"crash_penalty": -1}, "crash_penalty must be"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        UTurnEnv(**kwargs)


@pytest.mark.parametrize("action,match", [
    (np.array([0.0]), r"shape \(2,\)"),
    (np.array([[0.0, 1.0]]), r"shape \(2,\)"),
    (np.array([np.nan, 0.0]), "must be finite"),
    (np.array([0.0, np.inf]), "must be finite"),
    ("fast", "must be 2 numbers"),
])
def test_bad_actions(action, match):
    env = UTurnEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


def test_bad_reset_options():
    env = UTurnEnv()
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"sped": 3})
    with pytest.raises(ValueError, match="start speed must be"):
        env.reset(options={"speed": 0.5})


def test_rate_limits_and_power_limit():
    env = UTurnEnv(1, "rwd")
    env.reset(seed=0)
    for _ in range(30):  # 1.5 s of full steer rate: delta saturates at max_steer
        env.step(np.array([1.0, 1.0]))
    lim, model = env.model.limits, env.model
    assert env.sim_state[14] == pytest.approx(lim.max_steer)
    z = env.sim_state
    power = z[15] * z[3] * model.vehicle.mass * model.vehicle.g  # RWD: all torque on the rear axle
    assert power <= model.vehicle.max_power * (1 + 1e-9)
    env.reset(seed=0)
    env.step(np.array([0.5, 0.0]))
    assert env.sim_state[14] == pytest.approx(0.5 * lim.max_steer_rate * 0.05)
    env2 = UTurnEnv(1, "rwd", max_steer_rate=0.5)
    env2.reset(seed=0)
    env2.step(np.array([1.0, 0.0]))
    assert env2.sim_state[14] == pytest.approx(0.5 * 0.05)


def test_step_reward_is_minus_dt_plus_progress():
    env = UTurnEnv(1, "awd")
    env.reset(seed=0)
    _, reward, _, _, info = env.step(np.array([0.2, 0.5]))
    ss = info["state"][11]
    assert 0.7 < ss < 0.8  # about 55 km/h x 0.05 s = 0.764 m
    assert reward == pytest.approx(-DT + ss / V_REF, abs=1e-12)
    assert info["reward_time"] == -DT and info["reward_penalty"] == 0.0
    assert info["reward_progress"] == pytest.approx(ss / V_REF, abs=1e-12)
    weighted = UTurnEnv(1, "awd", progress_weight=2.5, reference_speed=10.0)
    weighted.reset(seed=0)
    _, reward, _, _, info = weighted.step(np.array([0.2, 0.5]))
    assert reward == pytest.approx(-DT + 2.5 * info["state"][11] / 10.0, abs=1e-12)


def test_custom_road_without_touching_physics():
    from uturn_env import Road

    chicane = Road(segments=((20.0, 0.0), (10.0, 1 / 15), (10.0, -1 / 15), (20.0, 0.0)), name="chicane")
    env = UTurnEnv(3, "awd", road=chicane)
    states = []
    total, info, _ = drive(env, PathFollower(tyre=3), states=states)
    assert info["termination"] == "finished"
    assert total == pytest.approx(-crossing_time(states, 60.0) + 60.0 / V_REF, abs=1e-9)


def test_make_without_prior_import():
    import subprocess
    import sys

    code = ("import gymnasium as gym; env = gym.make('uturn_env:UTurn-v0', tyre=4, layout='awd'); "
            "v = gym.make_vec('uturn_env:UTurn-v0', num_envs=2); print(type(env.unwrapped).__name__, type(v).__name__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["UTurnEnv", "UTurnVectorEnv"]


def test_the_env_runs_without_the_training_stack():
    """Importing uturn_env and stepping the env (single and batched) loads neither torch nor stable-baselines3."""
    import subprocess
    import sys

    code = ("import sys, numpy as np, gymnasium as gym, uturn_env; "
            "env = gym.make('uturn_env:UTurn-v0', tyre=4, layout='awd'); env.reset(seed=0); env.step(np.zeros(2)); "
            "v = uturn_env.UTurnVectorEnv(2); v.reset(seed=0); v.step(np.zeros((2, 2))); "
            "print(sorted(m for m in ('torch', 'stable_baselines3') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["[]"]
