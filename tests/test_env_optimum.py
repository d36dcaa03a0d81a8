"""The env's own optimum (uturn_env.ocp.env_optimum): shipped action sequences that the registered env finishes in
exactly the recorded time, the step function the optimiser uses against the compiled one, and the file format."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from uturn_env import ocp
from uturn_env.dynamics import N_SIM, SS
from uturn_env.env import UTurnEnv
from uturn_env.ocp import env_optimum
from uturn_env.paper import CELLS

#: [%] the issue's goal for the env optimum against the OCP optimum (the hold of the actions over 0.05 s).
GOAL_PCT = 0.3


@pytest.mark.parametrize("cell", CELLS, ids=[f"{t}-{lay}" for t, lay in CELLS])
def test_shipped_env_optimum_replays_to_its_recorded_time(cell: tuple[int, str]) -> None:
    best = ocp.load_env_optimum(*cell)
    assert best.success, best.status
    actions = best.actions
    assert actions.ndim == 2 and actions.shape[1] == 2 and np.all(np.abs(actions) <= 1.0)
    env = gym.make("uturn_env:UTurn-v0", tyre=cell[0], layout=cell[1])
    env.reset()
    info: dict = {}
    steps = 0
    for action in actions:
        _, _, terminated, truncated, info = env.step(action)
        steps += 1
        if terminated or truncated:
            break
    assert info["termination"] == "finished" and steps == len(actions), (steps, info["termination"])
    assert info["manoeuvre_time"] == best.manoeuvre_time  # exactly: the env is deterministic
    # against the independent answer, the OCP optimum of the same cell: within the goal above it, and not far below
    # (the env checks the road edges at the step ends only and switches the torque split exactly)
    ocp_time = ocp.load_optimum(*cell).manoeuvre_time
    assert -0.3 < 100 * (best.manoeuvre_time / ocp_time - 1) < GOAL_PCT
    # the documented margin to the road edges, on the replay's own states
    assert best.edge_distance >= best.margin - 1e-6 and best.margin == ocp.ROAD_MARGIN


def test_the_optimisers_step_is_the_compiled_step() -> None:
    """The CasADi step F the NLP is built on, and F_held (switches held) where its conditions hold, give the env's
    compiled control step on the shipped optimum's states and actions."""
    best = ocp.load_env_optimum(2, "rwd")
    env = UTurnEnv(2, "rwd")
    step, step_held = env_optimum.env_step_functions(env)
    n = len(best.actions)
    z = np.ascontiguousarray(best.states[:-1])
    compiled, obs, code, frac = np.empty_like(z), np.empty((n, 27)), np.empty(n), np.empty(n)
    env.integrator.control(z, np.ascontiguousarray(best.actions), compiled, obs, code, frac)
    symbolic = np.asarray(step.map(n)(z.T, best.actions.T)).T
    np.testing.assert_allclose(symbolic, compiled, rtol=1e-10, atol=1e-10)
    curvature, split, locks = env_optimum.run_modes(env, best.states, best.actions, step_held)
    held = np.asarray(step_held.map(n)(z.T, best.actions.T, curvature.T, split.T, locks.T)[0]).T
    np.testing.assert_allclose(held, compiled, rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(compiled[:, SS], best.states[1:, SS])  # and the shipped states are the env's


def test_action_replay_driver_and_file_errors(tmp_path) -> None:
    best = ocp.load_env_optimum(4, "awd")
    driver = ocp.ActionReplayDriver(best.actions)
    env = UTurnEnv(4, "awd")
    obs, _ = env.reset()
    for _ in range(len(best.actions)):
        obs, _, terminated, _, info = env.step(driver(obs))
        if terminated:
            break
    assert info["manoeuvre_time"] == best.manoeuvre_time
    driver.reset()
    np.testing.assert_array_equal(driver(obs), best.actions[0])
    path = best.save(tmp_path / "cell.npz")
    again = ocp.load_env(path)
    np.testing.assert_array_equal(again.actions, best.actions)
    assert again.states.shape == (len(best.actions) + 1, N_SIM) and again.manoeuvre_time == best.manoeuvre_time
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="not a readable env optimum"):
        ocp.load_env(bad)
    np.savez(tmp_path / "foreign.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="missing"):
        ocp.load_env(tmp_path / "foreign.npz")
    with pytest.raises(ValueError, match="layout"):
        ocp.load_env_optimum(1, "4wd")


def test_solve_env_rejects_bad_action_limits():
    from uturn_env.ocp import solve_env

    for bad in ((0.05, 1.0), (1.0, 1.2), (0.9,), "0.9", (True, 1.0)):
        with pytest.raises(ValueError, match="action_limits"):
            solve_env(4, "awd", action_limits=bad)  # type: ignore[arg-type]
