"""The robustness envelope and its test set, against the numbers of the envelope's definition (issue text: starts up
to twice RANDOM_START, mass and yaw inertia +-10 %, tyre D +-5 %, ~1 % observation noise) and Table 2."""

import itertools

import numpy as np
import pytest

from uturn_env import RANDOM_START, TYRES, UTurnEnv, Vehicle
from uturn_env.params import Perturbation
from uturn_env.robustness import ENVELOPE, Envelope, NoisyObservation, robustness_set


def test_the_set_covers_the_envelope_with_fixed_cases():
    cases = robustness_set()
    groups = [c.group for c in cases]
    assert len(cases) == 50
    assert [groups.count(g) for g in ("random", "wide", "corner", "mixed")] == [20, 10, 8, 12]
    random = [c for c in cases if c.group == "random"]
    assert [c.seed for c in random] == list(range(20)) and all(c.options == RANDOM_START for c in random)
    assert all(c.model == Perturbation("nominal") and c.obs_noise == 0 for c in random)
    wide = {"speed_noise": 2.0, "offset_noise": 1.0, "heading_noise": 0.1}
    for c in cases:
        if c.group in ("wide", "mixed"):
            assert c.options == pytest.approx(wide)
    corners = {(round(c.model.mass_scale, 9), round(c.model.inertia_scale, 9), round(c.model.friction_scale, 9))
               for c in cases if c.group == "corner"}
    assert corners == set(itertools.product((0.9, 1.1), (0.9, 1.1), (0.95, 1.05)))
    mixed = [c.model for c in cases if c.group == "mixed"]
    assert all(abs(m.mass_scale - 1) <= 0.1 and abs(m.inertia_scale - 1) <= 0.1 and abs(m.friction_scale - 1) <= 0.05
               for m in mixed)
    assert len({m.name for m in mixed}) == 12  # distinct models, not one repeated
    assert all(c.obs_noise == 0.01 for c in cases if c.group in ("corner", "mixed"))
    assert robustness_set() == cases  # seeded: the same set every time


def test_perturbation_scales_table2_and_table1():
    kwargs = Perturbation("x", mass_scale=1.1, inertia_scale=0.9, friction_scale=1.05).env_kwargs(3)
    assert kwargs["vehicle"].mass == pytest.approx(1430.0) and kwargs["vehicle"].yaw_inertia == pytest.approx(1800.0)
    assert kwargs["tyre"].D == pytest.approx(1.05 * TYRES[3].D) and kwargs["tyre"].C == TYRES[3].C
    assert kwargs["vehicle"].cg_to_front == Vehicle().cg_to_front
    env = UTurnEnv(layout="awd", **kwargs)
    assert env.model.vehicle.mass == pytest.approx(1430.0)
    with pytest.raises(ValueError, match="inertia_scale must be > 0"):
        Perturbation("bad", inertia_scale=0.0)


def test_envelope_validation_and_sampling():
    with pytest.raises(ValueError, match="Envelope.friction must be a number in"):
        Envelope(friction=0.7)
    rng = np.random.default_rng(0)
    models = [ENVELOPE.sample_model(rng) for _ in range(500)]
    frictions = np.array([m.friction_scale for m in models])
    assert frictions.min() >= 0.95 and frictions.max() <= 1.05
    assert abs(frictions.mean() - 1.0) < 0.005  # uniform on [0.95, 1.05]: mean 1, std 0.05 / sqrt(3)
    assert np.std(frictions) == pytest.approx(0.05 / np.sqrt(3), rel=0.1)


def test_sensor_noise_has_the_stated_std_and_leaves_the_car_alone():
    clean, noisy = UTurnEnv(4, "awd"), NoisyObservation(UTurnEnv(4, "awd"), 0.01)
    diffs = []
    obs_c, _ = clean.reset(seed=3)
    obs_n, _ = noisy.reset(seed=3)
    diffs.append(obs_n - obs_c)
    for _ in range(60):
        obs_c, r_c, *_ = clean.step([0.1, 0.5])
        obs_n, r_n, *_ = noisy.step([0.1, 0.5])
        assert r_n == r_c  # same car, same reward: only what the driver sees changes
        diffs.append(obs_n - obs_c)
    diffs = np.array(diffs)
    assert np.std(diffs) == pytest.approx(0.01, rel=0.1) and abs(np.mean(diffs)) < 0.002
    again = NoisyObservation(UTurnEnv(4, "awd"), 0.01)
    assert np.array_equal(again.reset(seed=3)[0], noisy.reset(seed=3)[0])  # seeded by the reset
    with pytest.raises(ValueError, match="observation noise std must be"):
        NoisyObservation(UTurnEnv(4, "awd"), -1.0)


def test_every_case_starts_on_the_road():
    for case in robustness_set():
        env = case.env(4, "rwd")
        env.reset(seed=case.seed, options=case.options)  # a start off the road would raise


def test_the_envelope_draw_is_inside_the_envelope_and_apart_from_every_other_seed():
    from agents.finetune import validation_cases
    from uturn_env.robustness import envelope_draw

    draw = envelope_draw(300)
    assert len(draw) == 300 and envelope_draw(40) == draw[:40]  # a larger draw extends a smaller one
    wide = {"speed_noise": 2.0, "offset_noise": 1.0, "heading_noise": 0.1}
    for c in draw:
        m = c.model
        assert abs(m.mass_scale - 1) <= 0.1 and abs(m.inertia_scale - 1) <= 0.1 and abs(m.friction_scale - 1) <= 0.05
        assert c.options == pytest.approx(wide) and c.obs_noise == 0.01
    scales = np.array([[c.model.mass_scale, c.model.inertia_scale, c.model.friction_scale] for c in draw])
    # uniform in the box: each scale's mean near 1 (std of the mean of 300 uniforms: half-width / 30) and its
    # extremes near the box edges
    assert np.allclose(scales.mean(axis=0), 1.0, atol=3 * np.array([0.1, 0.1, 0.05]) / 30)
    assert np.all(scales.max(axis=0) > 1 + 0.95 * np.array([0.1, 0.1, 0.05]))
    assert np.all(scales.min(axis=0) < 1 - 0.95 * np.array([0.1, 0.1, 0.05]))
    seeds = {c.seed for c in draw}
    assert len(seeds) == 300
    assert not seeds & {c.seed for c in robustness_set()}
    assert not seeds & {c.seed for c in validation_cases(1000, corners=ENVELOPE)}
    assert max(seeds) < 10**6  # the training starts' seeds are 10^6 and up (agents.finetune.iteration_starts)
    for bad in (0, -3, 2.0, True):
        with pytest.raises(ValueError, match="count must be an integer >= 1"):
            envelope_draw(bad)
