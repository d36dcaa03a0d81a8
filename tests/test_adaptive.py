"""Adaptive drivers (agents.adaptive): features, the driver against the shipped one and against the batched
rollouts that train it, save/load, the estimator fit, a paused and resumed ES stage, bad settings."""

from dataclasses import replace

import numpy as np
import pytest

from agents import SACDriver, model_folder
from agents.adaptive import (
    N_FEATURES,
    AdaptConfig,
    AdaptiveDriver,
    BatchedActor,
    History,
    Runner,
    actor_layers_of,
    es_stage,
    extended_actor,
    fit,
    kept,
    mlp,
    model_features,
    population_costs,
)
from uturn_env import UTurnEnv
from uturn_env.evaluation import rollout
from uturn_env.params import Perturbation
from uturn_env.robustness import ENVELOPE
from uturn_env.vector import UTurnVectorEnv

CELL = (4, "awd")
CAR = Perturbation("test car", mass_scale=1.07, friction_scale=0.97, inertia_scale=0.94)


@pytest.fixture(scope="module")
def source():
    driver = SACDriver(model_folder(*CELL, "sac"))  # an SAC actor (the default may be an adaptive driver)
    vector, theta = extended_actor(driver.policy.actor.state_dict())
    return driver, vector, theta


def test_features_are_the_scaled_model_errors():
    np.testing.assert_array_equal(model_features(Perturbation("nominal")), np.zeros(N_FEATURES))
    for corner in ENVELOPE.corners():  # +-1 at the test envelope's edges
        np.testing.assert_allclose(np.abs(model_features(corner)), 1.0, rtol=1e-12)
    np.testing.assert_allclose(model_features(CAR), [0.7, -0.6, -0.6], rtol=1e-12)


def test_history_holds_the_last_steps_in_order():
    history = History(1, 3)
    rows = []
    for k in range(5):
        seen = np.full((1, 27), float(k))
        window = history.push(seen).reshape(3, 29)
        rows.append(window.copy())
        history.acted(np.array([[k + 0.5, -k]]))
    np.testing.assert_array_equal(rows[0][:2], 0.0)  # before the start: zeros
    np.testing.assert_array_equal(rows[4][:, 0], [2.0, 3.0, 4.0])  # oldest first
    np.testing.assert_array_equal(rows[4][-1, 27:], [3.5, -3.0])  # with the action before the newest observation


def test_zero_feature_weights_drive_as_the_source_driver(source):
    """The new inputs start at zero weight: whatever the features say, the car drives as the shipped SB3 actor
    (float64 numpy here, float32 torch there)."""
    driver, vector, theta = source
    shipped = rollout(UTurnEnv(**driver.config.env_kwargs()), driver, seed=0)
    adaptive = AdaptiveDriver(actor_layers_of(vector, theta), None, 20)
    adaptive.features = np.array([1.0, -1.0, 1.0])
    mine = rollout(UTurnEnv(**driver.config.env_kwargs()), adaptive, seed=0)
    assert mine.finished and shipped.finished
    assert abs(mine.time - shipped.time) < 1e-4


def _perturbed(vector, theta, seed=3):
    """The source weights with the feature columns (and everything else) moved: features now matter."""
    rng = np.random.default_rng(seed)
    layers = actor_layers_of(vector, theta)
    w0 = layers[0][0].copy()
    w0[:, -N_FEATURES:] = rng.normal(0.0, 0.05, (w0.shape[0], N_FEATURES))
    flat = theta.copy()
    flat[: w0.size] = w0.ravel()
    return flat


def _estimator(rng, history=20):
    sizes = [history * 29, 16, 16, N_FEATURES]
    return [(rng.normal(0.0, 2.0 / np.sqrt(n), (m, n)), rng.normal(0.0, 0.1, m)) for n, m in zip(sizes, sizes[1:])]


@pytest.mark.parametrize("mode", ["privileged", "student"])
def test_batched_rollouts_match_the_driver(source, mode):
    """The batched training rollouts (float32 torch actor, one history per car) and the driver that is scored
    (float64 numpy, one car) give the same manoeuvre times, on a perturbed car, with the features given or
    estimated."""
    driver, vector, theta = source
    flat = _perturbed(vector, theta)
    estimator = _estimator(np.random.default_rng(5)) if mode == "student" else None
    kwargs = {**driver.config.env_kwargs(), **CAR.env_kwargs(CELL[0])}
    seeds = [21, 22]
    options = ENVELOPE.start_options()
    vec = UTurnVectorEnv(len(seeds), **kwargs)
    costs, finished = population_costs(vec, BatchedActor(vector.split(flat[None])), 1, seeds, options, 0.0, 0,
                                       model_features(CAR), estimator, 20)
    for k, seed in enumerate(seeds):
        single = AdaptiveDriver(actor_layers_of(vector, flat), estimator, 20)
        single.features = model_features(CAR)
        run = rollout(UTurnEnv(**kwargs), single, seed=seed, options=options)
        assert run.finished == finished[0, k]
        if run.finished:
            assert abs(run.time - costs[0, k]) < 2e-3
    assert finished.any()


def test_saved_driver_drives_the_same(source, tmp_path):
    driver, vector, theta = source
    flat = _perturbed(vector, theta)
    adaptive = AdaptiveDriver(actor_layers_of(vector, flat), _estimator(np.random.default_rng(1)), 20)
    adaptive.save(tmp_path / "d", driver.config, {"command": "test"})
    loaded = AdaptiveDriver.load(tmp_path / "d")
    assert loaded.meta["command"] == "test" and loaded.config.cell == driver.config.cell
    env = UTurnEnv(**driver.config.env_kwargs())
    a, b = rollout(env, adaptive, seed=4), rollout(env, loaded, seed=4)
    np.testing.assert_array_equal(a.states, b.states)
    with pytest.raises(FileNotFoundError, match="no adaptive driver"):
        AdaptiveDriver.load(tmp_path)


def test_estimator_fit_recovers_a_known_map():
    """Targets made by a known function of the inputs: the fitted MLP reproduces it on new inputs."""
    rng = np.random.default_rng(0)
    x = rng.normal(0.0, 1.0, (6000, 40)).astype(np.float32)
    mix = rng.normal(0.0, 0.3, (40, N_FEATURES))

    def truth(inputs):
        return np.tanh(inputs @ mix)

    layers, mse = fit(x, truth(x).astype(np.float32), replace(AdaptConfig(), hidden=64), None, 40, 0)
    new = rng.normal(0.0, 1.0, (500, 40))
    error = np.sqrt(((mlp(layers, new, False) - truth(new)) ** 2).mean())
    spread = truth(new).std()
    assert mse < 0.01 and error < 0.15 * spread


def test_paused_and_resumed_stage_is_one_run(source, tmp_path):
    driver, vector, theta = source
    config = AdaptConfig(population=4, starts=2, eval_every=5, validation=2, model_pool=2)
    logs: list[str] = []

    def run(out, iterations, resume):
        return es_stage("privileged", out, Runner(driver.config, config), vector, theta, iterations, None, resume,
                        logs.append)

    straight = run(tmp_path / "a", 10, False)
    run(tmp_path / "b", 5, False)
    resumed = run(tmp_path / "b", 10, True)
    np.testing.assert_array_equal(straight, resumed)
    with np.load(tmp_path / "a" / "privileged.npz") as a, np.load(tmp_path / "b" / "privileged.npz") as b:
        np.testing.assert_array_equal(a["theta"], b["theta"])
        assert int(a["iteration"]) == int(b["iteration"]) == 10


@pytest.mark.parametrize("field, value, words", [
    ("population", 5, "population must be even"), ("history", 0, "history must be an integer >= 1"),
    ("sigma", 0.0, "sigma must be a number > 0"), ("rounds", 1.5, "rounds must be an integer"),
    ("feature_noise", -0.1, "feature_noise must be a number >= 0"), ("feature_noise", float("nan"), "feature_noise"),
])
def test_bad_settings_are_named(field, value, words):
    with pytest.raises(ValueError, match=words):
        replace(AdaptConfig(), **{field: value}).check()


def test_validation_is_skipped_only_for_evaluations_not_faster_than_the_kept_one(source):
    # an evaluation not faster than the kept actor cannot become it (kept() ranks finishing every case first, then
    # the nominal time), so its validation cases need not be driven; a faster one's must be, exactly as without beat
    driver, vector, theta = source
    runner = Runner(driver.config, AdaptConfig(validation=2, model_pool=2))
    adaptive = AdaptiveDriver(actor_layers_of(vector, theta), None, 20)
    full = runner.evaluate(adaptive)
    assert full["validation_finished"] is not None and full["termination"] == "finished"
    faster = runner.evaluate(adaptive, beat=full["time"] + 1e-9)
    assert faster == full
    for beat in (full["time"], full["time"] - 0.01):
        slower = runner.evaluate(adaptive, beat=beat)
        assert slower["validation_finished"] is None and slower["time"] == full["time"]
        assert kept(slower) == -np.inf


def test_rollout_trig_reaches_the_training_rollouts_only(source):
    # the privileged and student iterations drive the population in the env of rollout_trig (the SIMD sin, cos
    # and atan are within 2 ulp, so the runs' costs agree closely but not in every bit); the evaluation that keeps
    # an actor stays in the default env
    driver, vector, theta = source
    flat = _perturbed(vector, theta)
    starts = [(-1, 0), (0, 11), (1, 12)]
    runs = {}
    for trig in ("libm", "vector"):
        runner = Runner(driver.config, AdaptConfig(validation=1, model_pool=2, rollout_trig=trig))
        runs[trig] = runner.rollouts(vector, flat[None], starts, None)
        assert {vec._template.integrator.trig for vec in runner._vecs.values()} == {trig}
    (cost_l, fin_l), (cost_v, fin_v) = runs["libm"], runs["vector"]
    assert fin_l.all() and (fin_l == fin_v).all()
    assert np.allclose(cost_l, cost_v, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="rollout_trig must be one of"):
        AdaptConfig(rollout_trig="fast").check()


class _Recording:
    """A batched actor that keeps the features it is shown at every step (the inputs' last columns)."""

    def __init__(self, actor):
        self.actor, self.shown = actor, []

    def __call__(self, x):
        self.shown.append(np.array(x[..., -N_FEATURES:]))
        return self.actor(x)


def test_feature_noise_is_a_run_offset_and_a_step_error_shared_by_the_candidates(source):
    # the privileged actors see features = true + e_run + e_step, both N(0, sigma) per feature; the same errors for
    # every candidate on a start (ES compares the candidates on the same runs); with an estimator nothing changes
    driver, vector, theta = source
    flat = _perturbed(vector, theta)
    kwargs = {**driver.config.env_kwargs(), **CAR.env_kwargs(CELL[0])}
    seeds, sigma, truth = list(range(100, 140)), 0.2, model_features(CAR)

    def shown(noise, estimator=None):
        actor = _Recording(BatchedActor(vector.split(np.stack([flat, theta]))))
        costs, finished = population_costs(UTurnVectorEnv(2 * len(seeds), **kwargs), actor, 2, seeds,
                                           ENVELOPE.start_options(), 0.0, 7, truth, estimator, 20,
                                           feature_noise=noise)
        return np.array(actor.shown), costs, finished  # shown: (steps, candidates, starts, features)

    exact, costs0, finished0 = shown(0.0)
    np.testing.assert_array_equal(exact, np.broadcast_to(truth, exact.shape))
    blurred, costs, _ = shown(sigma)
    np.testing.assert_array_equal(blurred[:, 0], blurred[:, 1])
    error = blurred[:, 0] - truth  # (steps, starts, features)
    run_mean = error.mean(axis=0)
    assert 0.75 * sigma < run_mean.std() < 1.3 * sigma  # 120 run offsets (plus sigma / sqrt(steps) of the steps')
    assert 0.95 * sigma < (error - run_mean).std() < 1.05 * sigma  # the step errors about each run's offset
    assert not np.array_equal(costs, costs0)
    estimator = _estimator(np.random.default_rng(5))
    _, with_noise, finished_noise = shown(sigma, estimator)
    _, without, finished_without = shown(0.0, estimator)
    np.testing.assert_array_equal(with_noise, without)
    np.testing.assert_array_equal(finished_noise, finished_without)


def test_feature_noise_reaches_the_privileged_training_rollouts_only(source):
    driver, vector, theta = source
    flat = _perturbed(vector, theta)
    starts = [(-1, 0), (0, 11), (1, 12)]
    estimator = _estimator(np.random.default_rng(5))
    runs = {}
    for noise in (0.0, 0.3):
        runner = Runner(driver.config, AdaptConfig(validation=1, model_pool=2, feature_noise=noise))
        runs[noise] = (runner.rollouts(vector, flat[None], starts, None),
                       runner.rollouts(vector, flat[None], starts, estimator))
    assert not np.array_equal(runs[0.0][0][0], runs[0.3][0][0])  # privileged: the costs move
    np.testing.assert_array_equal(runs[0.0][1][0], runs[0.3][1][0])  # student: the estimate is what it sees
