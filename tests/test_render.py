"""Top-down renderer: frame format, the car moves and is drawn where the state says, human mode runs headless."""

from __future__ import annotations

import math

import numpy as np
import pytest

import uturn_env
from uturn_env.dynamics import ALPHA, BETA, SN, SS, V
from uturn_env.render import CAR, HEIGHT_PX, WIDTH_PX, Renderer

CAR_RGB = np.array([int(CAR[i : i + 2], 16) for i in (1, 3, 5)])


def car_pixels(frame: np.ndarray) -> np.ndarray:
    """(row, column) of every pixel of the car-body colour."""
    close = np.abs(frame.astype(int) - CAR_RGB).max(axis=2) <= 12
    return np.argwhere(close)


def make_env(**kwargs) -> uturn_env.UTurnEnv:
    return uturn_env.UTurnEnv(tyre=1, layout="awd", render_mode="rgb_array", **kwargs)


def state(env: uturn_env.UTurnEnv, ss: float, sn: float, alpha: float, speed: float = 15.0) -> np.ndarray:
    z = env.sim_state
    z[SS], z[SN], z[ALPHA], z[V], z[BETA] = ss, sn, alpha, speed, 0.0
    return z


def test_rgb_array_frame_format():
    env = make_env()
    env.reset(seed=0)
    first = env.render()
    env.step(np.array([0.5, 1.0]))
    frame = env.render()
    assert frame.shape == first.shape == (HEIGHT_PX, WIDTH_PX, 3)
    assert frame.dtype == np.uint8
    assert frame.std() > 10  # a drawn scene, not a blank canvas
    env.close()


def test_car_moves_and_background_stays():
    env = make_env()
    env.reset(seed=0)
    renderer = Renderer(env.road, env.model, human=False)
    near, far = state(env, 5.0, 0.0, 0.0), state(env, 20.0, 0.0, 0.0)
    frame_near, frame_far = renderer.draw(near, [], 0.0), renderer.draw(far, [], 0.0)
    changed = np.argwhere((frame_near != frame_far).any(axis=2))
    assert len(changed) > 200
    # every changed pixel lies within 4 m of one of the two car positions: the road is the same background
    scale = renderer.pixel(1.0, 0.0)[1] - renderer.pixel(0.0, 0.0)[1]  # [px/m]
    centres = np.array([renderer.pixel(5.0, 0.0), renderer.pixel(20.0, 0.0)])  # on the first straight: (ss, sn)
    distance = np.min(np.linalg.norm(changed[:, None, :] - centres[None], axis=2), axis=1)
    assert distance.max() < 4.0 * scale
    # the car-coloured blob moved forward (+x = to the right in the frame) by about 15 m
    shift = car_pixels(frame_far)[:, 1].mean() - car_pixels(frame_near)[:, 1].mean()
    assert shift == pytest.approx(15.0 * scale, rel=0.1)


def test_car_moves_between_env_steps():
    env = make_env()
    env.reset(seed=0)
    before = env.render()
    for _ in range(20):
        env.step(np.array([0.0, 1.0]))
    after = env.render()
    assert not np.array_equal(before, after)
    assert car_pixels(after)[:, 1].mean() > car_pixels(before)[:, 1].mean() + 10


@pytest.mark.parametrize("ss, sn, alpha", [(10.0, 2.0, 0.3), (30.0 + 5 * math.pi, -1.5, -0.4), (80.0, 1.0, 0.0)])
def test_car_drawn_at_the_state_position_and_heading(ss, sn, alpha):
    env = make_env()
    env.reset(seed=0)
    renderer = Renderer(env.road, env.model, human=False)
    frame = renderer.draw(state(env, ss, sn, alpha), [], 1.0)
    veh = env.model.vehicle
    x, y, psi = (float(v[0]) for v in env.road.centre_line(np.array([ss])))
    x, y = x - sn * math.sin(psi), y + sn * math.cos(psi)
    heading = psi + alpha
    # the body's geometric centre is (a - b) / 2 ahead of the centre of mass
    offset = (veh.cg_to_front - veh.cg_to_rear) / 2
    expected = np.array(renderer.pixel(x + offset * math.cos(heading), y + offset * math.sin(heading)))
    scale = renderer.pixel(1.0, 0.0)[1] - renderer.pixel(0.0, 0.0)[1]
    pixels = car_pixels(frame)
    assert len(pixels) > 100
    assert np.linalg.norm(pixels.mean(axis=0) - expected) < 0.7 * scale
    assert np.linalg.norm(pixels - expected, axis=1).max() < 3.5 * scale  # nothing car-coloured elsewhere
    # long axis of the blob along the heading (image rows grow downwards, so y flips)
    rows, cols = (pixels - pixels.mean(axis=0)).T
    _, vectors = np.linalg.eigh(np.cov(np.vstack((cols, -rows))))
    axis = vectors[:, -1]
    drawn = math.atan2(axis[1], axis[0])
    assert abs(math.remainder(drawn - heading, math.pi)) < math.radians(8)


def test_human_mode_runs_headless(monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    env = uturn_env.UTurnEnv(tyre=1, layout="awd", render_mode="human")
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.array([0.5, 1.0]))
    assert env.render() is None
    env.close()
    env.close()
