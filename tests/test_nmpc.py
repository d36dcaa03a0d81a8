"""ocp-tracker: the NMPC of uturn_env.ocp.nmpc (one real-time iteration per control step around the env optimum)."""

from __future__ import annotations

import numpy as np
import pytest

from eval.tracker import NOMINAL_GAP_TARGET
from uturn_env import RANDOM_START, UTurnEnv
from uturn_env.backend import NUMPY
from uturn_env.dynamics import OMEGA_F, OMEGA_R, STEER, TORQUE
from uturn_env.episode import power_cap
from uturn_env.evaluation import rollout
from uturn_env.ocp import CHAIN, load_optimum
from uturn_env.ocp.env_optimum import Z_SCALE
from uturn_env.ocp.headroom import tracker_reference
from uturn_env.ocp.mpc import make_mpc
from uturn_env.ocp.nmpc import NMPC_GRID, TUNED_NMPC, NMPCSettings, make_nmpc
from uturn_env.ocp.tracker import tuned_weights

#: Dirt FWD and two of its randomised starts (tuning seeds, not the leaderboard's 0-19) from which the LTV-MPC,
#: whose model is linearised once along the optimum, runs wide off the road and the NMPC finishes.
CELL = (3, "fwd")
LTV_OFF_ROAD_SEEDS = (1002, 1005)


@pytest.fixture(scope="module")
def nmpc():
    return make_nmpc(*CELL)


def test_from_the_reference_state_it_keeps_the_reference_action(nmpc):
    """On the reference itself the prediction is the reference and every deviation is zero: the QP's answer is
    du = 0, the env optimum's own action (the road edges are 1 cm away, not violated)."""
    reference = tracker_reference(*CELL)
    for k in (0, 40, 80, 120):
        nmpc.reset()
        action = nmpc.action(reference.states[k].copy())
        assert np.max(np.abs(action - reference.actions[k])) < 1e-6
    assert nmpc.failures == 0


def test_nominal_start_within_the_target(nmpc):
    """From the nominal start, through the observation (float32), the NMPC finishes within the target of the
    OCP optimum (measured: -0.06 %, the env optimum's own gap)."""
    episode = rollout(UTurnEnv(*CELL), nmpc, seed=0)
    assert episode.finished
    assert 100.0 * (episode.time / load_optimum(*CELL).manoeuvre_time - 1.0) <= NOMINAL_GAP_TARGET


def test_prediction_is_the_env_run_to_first_order():
    """gamma, the condensed linearisation along the predicted run, gives the env's own response to a small change
    of the plan where none of the env's clips acts on the prediction (steer lock, torque bounds and power cap,
    wheel lock, action bounds): the error of run + gamma du against the env run of plan + du is second order."""
    cell = (4, "fwd")
    nmpc = make_nmpc(*cell)
    env = UTurnEnv(*cell)
    lim = env.model.limits
    obs, _ = env.reset(seed=1002, options=dict(RANDOM_START))
    for _ in range(50):  # into the corner, off the power cap, the steer not at the lock
        obs, *_ = env.step(nmpc(obs))
    z = env.sim_state.copy()
    plan = nmpc._guess(z)
    run, gamma = nmpc.prediction(z, plan)
    after = run[1:]
    cap = np.minimum(np.asarray(power_cap(after.T, env.model, NUMPY)), lim.max_torque)
    assert np.abs(after[:, STEER]).max() < lim.max_steer - 1e-3 and np.all(np.abs(plan) < 0.99)
    assert np.all(after[:, TORQUE] < cap - 1e-3) and np.all(after[:, TORQUE] > lim.min_torque + 1e-3)
    assert np.all(after[:, [OMEGA_R, OMEGA_F]] > 1.0)
    direction = np.random.default_rng(0).uniform(-1.0, 1.0, plan.shape)
    errors = []
    for size in (1e-3, 5e-4):
        du = size * direction
        moved = nmpc._predict(z, plan + du)
        change = np.max(np.abs(moved[1:] - run[1:]) / Z_SCALE)  # on the states' typical scales
        assert change > size  # the plan change does move the car
        errors.append(np.max(np.abs(moved[1:] - (run[1:] + gamma @ du.ravel())) / Z_SCALE))
        assert errors[-1] < 0.01 * change
    assert errors[1] < 0.3 * errors[0]  # halving du quarters the error (second order), with room


def test_finishes_starts_the_ltv_mpc_runs_off_the_road_from(nmpc):
    env = UTurnEnv(*CELL)
    ltv = make_mpc(*CELL)
    for seed in LTV_OFF_ROAD_SEEDS:
        assert rollout(env, ltv, seed=seed, options=dict(RANDOM_START)).termination == "off_road"
        assert rollout(env, nmpc, seed=seed, options=dict(RANDOM_START)).finished


def test_tuned_settings_are_cells_and_grid_values():
    assert set(TUNED_NMPC) <= set(CHAIN)
    assert all(value in NMPC_GRID for value in TUNED_NMPC.values())


@pytest.mark.parametrize("settings, name", [(NMPCSettings(horizon=0), "horizon"),
                                            (NMPCSettings(speed_weight=-1.0), "speed_weight")])
def test_bad_settings_are_refused(settings, name):
    from uturn_env.ocp.nmpc import NMPCTracker

    with pytest.raises(ValueError, match=name):
        NMPCTracker(UTurnEnv(*CELL), tracker_reference(*CELL), tuned_weights(*CELL), settings)


def test_an_episode_does_not_depend_on_the_episodes_driven_before(nmpc):
    """reset() starts every episode from the same driver state: the QP solver hot-starts from the previous QP within
    an episode only, so a run is the same from a fresh driver and after other runs (the leaderboard's and the
    tuning's counts do not depend on the order of their episodes)."""
    env = UTurnEnv(*CELL)
    options = dict(RANDOM_START)
    fresh = rollout(env, make_nmpc(*CELL), seed=1005, options=options)
    rollout(env, nmpc, seed=1002, options=options)  # another episode first
    after = rollout(env, nmpc, seed=1005, options=options)
    assert np.array_equal(after.states, fresh.states)


def test_a_new_episode_prints_nothing(nmpc, capfd):
    """reset() makes a fresh qpOASES solver, whose copyright banner CasADi prints to sys.stdout whatever its
    printLevel; a leaderboard run resets the driver for every episode, so the banner must not get through."""
    capfd.readouterr()
    nmpc.reset()
    nmpc.reset()
    captured = capfd.readouterr()
    assert captured.out == "" and captured.err == ""
