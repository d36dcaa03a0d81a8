"""The linear trackers around the env optimum: the LTV-MPC (uturn_env.ocp.mpc), the TV-LQR (uturn_env.ocp.tracker)."""

from __future__ import annotations

import numpy as np
import pytest

from eval.tracker import NOMINAL_GAP_TARGET
from uturn_env import RANDOM_START, UTurnEnv
from uturn_env.dynamics import OMEGA_F, OMEGA_R, SS
from uturn_env.evaluation import rollout
from uturn_env.ocp import CHAIN, ActionReplayDriver, load_env_optimum, load_optimum
from uturn_env.ocp.env_optimum import EnvOptimum, env_step_functions, replay, wheel_locks
from uturn_env.ocp.headroom import TUNED_HEADROOM, tracker_reference
from uturn_env.ocp.mpc import MPCSettings, make_mpc
from uturn_env.ocp.tracker import TRACKED, TUNED, linearise, make_tracker, state_from_obs, step_jacobians

CELL = (4, "fwd")
#: A randomised start of CELL (0.48 m right of the centre line, heading -0.03 rad) that the env optimum replayed
#: open loop leaves the road from, not one of the leaderboard's seeds 0-19.
PERTURBED_SEED = 1001


#: A cell and randomised start (seed 1013: 0.42 m right of the centre line, 0.59 m/s fast) that the TV-LQR leaves the
#: road from and the MPC, with the road edges as constraints, finishes; not one of the leaderboard's seeds 0-19.
MPC_CELL, MPC_SEED = (4, "awd"), 1013


@pytest.fixture(scope="module")
def linear():
    return linearise(UTurnEnv(*CELL), load_env_optimum(*CELL))


@pytest.fixture(scope="module")
def tracker(linear):
    return make_tracker(*CELL, linear=linear)


@pytest.fixture(scope="module")
def mpc(linear):
    return make_mpc(*CELL, linear=linear)


def test_mpc_nominal_start_reproduces_the_env_optimum(mpc):
    """The reference satisfies the MPC's constraints and the deviation is zero: du = 0, the env optimum's time."""
    reference = load_env_optimum(*CELL)
    episode = rollout(UTurnEnv(*CELL), mpc, seed=0)
    assert episode.finished
    assert abs(episode.time - reference.manoeuvre_time) < 1e-6
    assert mpc.failures == 0


def test_mpc_without_active_constraints_is_the_lqr(linear, tracker):
    """With the road edges out of reach and the actions inside their bounds, the condensed QP with the Riccati
    matrix as terminal cost gives the LQR's own action (the finite-horizon problem has the LQR as its solution)."""
    far = make_mpc(*CELL, linear=linear, settings=MPCSettings(margin=-20.0))
    rng = np.random.default_rng(0)
    scale = np.array([20.0, 0.5, 1.0, 70.0, 70.0, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 100.0, 5.0, 1.0, 0.5, 0.3])
    for k in (50, 60, 85, 95):  # reference actions inside (-0.97, 0.97) over the horizon
        z = tracker.z_ref[k].copy()
        dz = 1e-3 * scale * rng.standard_normal(len(z))
        dz[SS] = 0.0
        z += dz
        lqr_action = tracker.action(z)
        assert np.all(np.abs(lqr_action) < 0.99)
        assert np.max(np.abs(far.action(z) - lqr_action)) < 1e-6 * max(1.0, float(np.max(np.abs(lqr_action))))
        assert np.max(np.abs(lqr_action - tracker.a_ref[k])) > 1e-3  # the feedback is really there
    assert len(TRACKED) == 15


def test_mpc_finishes_a_start_the_lqr_leaves_the_road_from():
    env = UTurnEnv(*MPC_CELL)
    reference = load_env_optimum(*MPC_CELL)
    linear = linearise(env, reference)
    lqr = rollout(env, make_tracker(*MPC_CELL, reference, linear=linear), seed=MPC_SEED,
                  options=dict(RANDOM_START))
    mpc = rollout(env, make_mpc(*MPC_CELL, reference, linear=linear), seed=MPC_SEED, options=dict(RANDOM_START))
    assert lqr.termination == "off_road"
    assert mpc.finished


def test_nominal_start_reproduces_the_env_optimum(tracker):
    """From the nominal start the deviation is zero (up to the observation's float32 rounding), so the feedback
    is too: the tracker drives the env optimum's own actions and time."""
    reference = load_env_optimum(*CELL)
    episode = rollout(UTurnEnv(*CELL), tracker, seed=0)
    assert episode.finished
    assert abs(episode.time - reference.manoeuvre_time) < 1e-6


def test_feedback_finishes_a_start_the_open_loop_replay_does_not(tracker):
    env = UTurnEnv(*CELL)
    open_loop = rollout(env, ActionReplayDriver(load_env_optimum(*CELL).actions), seed=PERTURBED_SEED,
                        options=dict(RANDOM_START))
    closed_loop = rollout(env, tracker, seed=PERTURBED_SEED, options=dict(RANDOM_START))
    assert open_loop.termination == "off_road"
    assert closed_loop.finished


def test_state_from_obs_inverts_the_observation():
    env = UTurnEnv(*CELL)
    obs, _ = env.reset(seed=3, options=dict(RANDOM_START))
    driver = ActionReplayDriver(load_env_optimum(*CELL).actions)
    scale = np.array([20.0, 0.5, 1.0, 70.0, 70.0, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 100.0, 5.0, 1.0, 0.5, 0.3])
    worst = 0.0
    for _ in range(60):
        worst = max(worst, float(np.max(np.abs(state_from_obs(obs, env.model, env.road) - env.sim_state) / scale)))
        obs, _, terminated, _, _ = env.step(driver(obs))
        if terminated:
            break
    assert worst < 1e-5


def test_every_cell_has_tuned_weights():
    assert set(TUNED) == set(CHAIN)


def test_jacobians_hold_the_reference_wheel_lock():
    """The tracker's A_k is the env step's own derivative, with a wheel the reference's step locks held at omega = 0
    (zero derivatives): compared with forward differences of the env's real step (clips and lock included) along
    a run that brakes both wheels to the lock and lets them go again."""
    env = UTurnEnv(3, "fwd")
    env.reset()
    states, actions = [env.sim_state], []
    for k in range(24):
        action = np.array([0.0, -1.0 if k < 12 else 1.0])
        env.step(action)
        states.append(env.sim_state)
        actions.append(action)
    z, a = np.array(states), np.array(actions)
    locked = wheel_locks(env, z, a).any(axis=1)
    assert locked[7:20].all() and not locked[:6].any()  # the run locks the wheels, and not from the start
    reference = EnvOptimum(tyre=3, layout="fwd", actions=a, states=z, manoeuvre_time=np.nan, exit_speed=np.nan,
                           nlp_time=np.nan, ocp_time=np.nan, margin=0.0, friction_scale=1.0, exit_conditions=False,
                           control_period=env.control_period, substeps=env.integrator.substeps, status="",
                           success=False, iterations=0, wall_time=0.0)
    jac_z, _ = step_jacobians(env, reference)
    step = env_step_functions(env)[0]
    for k in (*range(1, 6), *range(8, 19)):  # clear of the lock's onset and release and of the first step's kink
        base = np.asarray(step(z[k], a[k])).ravel()
        fd = np.empty((len(base), len(base)))
        for i in range(len(base)):
            e = 1e-6 * max(1.0, abs(z[k, i]))
            dz = np.zeros(len(base))
            dz[i] = e
            fd[:, i] = (np.asarray(step(z[k] + dz, a[k])).ravel() - base) / e
        scale = np.maximum(1.0, np.abs(fd))
        assert np.max(np.abs(jac_z[k] - fd) / scale) < 1e-3, k
        if locked[k]:
            assert np.all(jac_z[k][[OMEGA_R, OMEGA_F]] == 0.0)


def test_headroom_references_keep_their_steer_limit_and_replay_in_the_env():
    """Each stored headroom reference keeps the steer command within its limit (and uses it: the bound is what
    changed it from the env optimum, whose steer command reaches +-1), finishes in the env replayed open loop from
    the nominal start with its recorded time, and stays within the nominal target of the OCP optimum."""
    assert TUNED_HEADROOM
    for (tyre, layout), limit in TUNED_HEADROOM.items():
        assert 0.1 <= limit < 1.0
        reference = tracker_reference(tyre, layout)
        steer = np.abs(reference.actions[:, 0])
        assert steer.max() <= limit + 1e-9
        assert steer.max() > limit - 1e-4
        assert np.abs(load_env_optimum(tyre, layout).actions[:, 0]).max() > 0.999
        run = replay(tyre, layout, reference.actions)
        assert run["termination"] == "finished"
        assert abs(run["manoeuvre_time"] - reference.manoeuvre_time) < 1e-9
        assert run["manoeuvre_time"] <= load_optimum(tyre, layout).manoeuvre_time * (1 + NOMINAL_GAP_TARGET / 100)


def test_mpc_tracks_the_headroom_reference_from_the_nominal_start():
    """From the nominal start the LTV-MPC drives the headroom reference's run, not the env optimum's: its time is
    within 2 ms of the reference's and far nearer to it than to the env optimum's (measured: wet RWD 0.0 against
    1.2 ms, gravel RWD 0.8 against 8.8 ms)."""
    for tyre, layout in TUNED_HEADROOM:
        reference = tracker_reference(tyre, layout)
        episode = rollout(UTurnEnv(tyre, layout), make_mpc(tyre, layout), seed=0)
        assert episode.finished
        to_reference = abs(episode.time - reference.manoeuvre_time)
        assert to_reference < 2e-3
        assert to_reference < 0.25 * abs(episode.time - load_env_optimum(tyre, layout).manoeuvre_time)


def test_headroom_rejects_a_bad_steer_limit():
    for bad in (0.0, 1.5, True, "0.9"):
        with pytest.raises(ValueError, match="steer_limit"):
            tracker_reference(2, "rwd", bad)  # type: ignore[arg-type]


def test_more_tuning_starts_extend_the_tuning_seeds_and_bad_counts_are_refused():
    from eval.leaderboard import RANDOM_STARTS
    from eval.tracker import tuning_seeds
    from uturn_env.ocp.tracker import TUNING_SEEDS

    assert tuning_seeds() == TUNING_SEEDS
    longer = tuning_seeds(60)
    assert longer[:len(TUNING_SEEDS)] == TUNING_SEEDS and len(set(longer)) == 60
    assert not set(longer) & set(RANDOM_STARTS)  # never the leaderboard's randomised starts
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="tuning starts"):
            tuning_seeds(bad)
