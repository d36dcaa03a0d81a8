"""Reset starts must put the car centre and both axle centres on the road (eqs. 34-35), single and batched."""

import math

import numpy as np
import pytest

from uturn_env import RANDOM_START, UTurnEnv, UTurnVectorEnv

A, B, HALF_WIDTH = 0.96, 1.53, 5.0  # Table 2: centre of mass -> front / rear axle [m]; the road is 10 m wide


@pytest.mark.parametrize("options,where", [
    ({"offset": 7.0}, "car centre at 7 m"),
    ({"offset": -5.5}, "car centre at -5.5 m"),
    # 4.5 + a sin(0.6) = 5.042 m > 5: the front axle alone is off the road
    ({"offset": 4.5, "heading": 0.6}, "front axle at 5.042 m"),
    # -4.5 - b sin(0.6) = -5.364 m < -5: the rear axle alone
    ({"offset": -4.5, "heading": 0.6}, "rear axle at -5.364 m"),
    # sideways, nose to the right: the rear axle at 4 + b = 5.53 m
    ({"offset": 4.0, "heading": -math.pi / 2}, "rear axle at 5.53 m"),
])
def test_start_off_the_road_is_refused(options, where):
    assert 4.5 + A * math.sin(0.6) > HALF_WIDTH and -4.5 - B * math.sin(0.6) < -HALF_WIDTH and 4.0 + B > HALF_WIDTH
    for env in (UTurnEnv(1, "awd"), UTurnVectorEnv(num_envs=2, tyre=1, layout="awd")):
        with pytest.raises(ValueError, match="reset start off the road") as err:
            env.reset(seed=0, options=options)
        message = str(err.value)
        assert where in message and f"offset {options['offset']!r} m" in message and "[-5, 5] m" in message


def test_start_just_on_the_road_is_accepted():
    env = UTurnEnv(1, "awd")
    # the front axle exactly 1 mm inside the left edge: 4.5 + a sin(alpha) = 4.999
    heading = math.asin(0.499 / A)
    _, info = env.reset(seed=0, options={"offset": 4.5, "heading": heading})
    s = info["state"]
    assert s[12] == 4.5 and s[13] == heading
    assert s[12] + A * math.sin(s[13]) == pytest.approx(HALF_WIDTH - 1e-3, abs=1e-12)
    with pytest.raises(ValueError, match="front axle at 5.002 m"):  # 2 mm further out
        env.reset(seed=0, options={"offset": 4.503, "heading": heading})
    env.reset(seed=0, options={"offset": -HALF_WIDTH})  # the edge itself is on the road


def test_a_refused_batched_reset_leaves_every_car_as_it_was():
    venv = UTurnVectorEnv(num_envs=3, tyre=1, layout="awd")
    venv.reset(seed=0)
    venv.step(np.zeros((3, 2)))
    before = venv.states
    # offset 4.8 with offset noise 0.5: with these seeds the first two cars draw a start on the road, the third
    # one beyond 5 m (4.5985 / 4.5368 / 5.2505 m); the whole reset is refused
    with pytest.raises(ValueError, match="car centre at 5.25 m"):
        venv.reset(seed=[2, 3, 1], options={"offset": 4.8, "offset_noise": 0.5})
    assert np.array_equal(venv.states, before)


def test_random_starts_stay_valid():
    env = UTurnEnv(4, "awd")
    venv = UTurnVectorEnv(num_envs=64, tyre=4, layout="awd")
    venv.reset(seed=0, options=RANDOM_START)
    for seed in range(64):
        env.reset(seed=seed, options=RANDOM_START)
        assert abs(env.state[12]) <= 0.5 and abs(env.state[13]) <= 0.05
    assert np.all(np.abs(venv.states[:, 12]) <= 0.5)
    # near the edge the noise can push a start off: refused, never silently clipped
    offsets = []
    for seed in range(40):
        try:
            offsets.append(env.reset(seed=seed, options={"offset": 4.6, "offset_noise": 0.5})[1]["state"][12])
        except ValueError as err:
            assert "reset start off the road" in str(err)
    assert offsets and all(o <= HALF_WIDTH for o in offsets) and len(offsets) < 40
