"""The env step's derivatives and the analytic policy gradient, against central differences of the env itself."""

from dataclasses import replace

import numpy as np
import pytest

from agents import model_folder
from agents.finetune import ActorVector
from agents.gradient import GradConfig, drive, policy_gradient
from uturn_env import RANDOM_START
from uturn_env.jacobians import StepJacobians
from uturn_env.simulate import N_SIM
from uturn_env.vector import UTurnVectorEnv

CELL = (4, "awd")


@pytest.fixture(scope="module")
def setup():
    from agents import SACDriver

    driver = SACDriver(model_folder(*CELL, "sac"))  # an SAC actor (the default may be an adaptive driver)
    vector = ActorVector(driver.policy.actor.state_dict())
    theta = vector.flatten(driver.policy.actor.state_dict())
    vec = UTurnVectorEnv(4, **driver.config.env_kwargs())
    return vector, theta, vec, StepJacobians.from_env(vec)


def _start(vec):
    vec.reset(seed=[10, 11, 12, 13], options={**RANDOM_START, "reset_mask": np.array([False, True, True, True])})
    return vec.reset(options={"reset_mask": np.array([True, False, False, False])})[0]  # car 0: the Table 3 start


def test_step_jacobians_match_central_differences(setup):
    vector, theta, vec, jacobians = setup
    first = _start(vec)
    runs = drive(vec, vector.split(theta))
    np.testing.assert_array_equal(runs.X[0], first)  # the actor starts from what the env's reset reported
    picks = [(k, b) for k in (5, 40, 80, 120) for b in range(2)]
    z = np.array([runs.Z[k, b] for k, b in picks])
    a = np.array([runs.A[k, b] for k, b in picks])
    jz, ja = jacobians.step(z, a)
    jo = jacobians.observation(z)
    integ = vec.integrator

    def control(zz, aa):
        n = len(zz)
        out, obs, code, frac = np.empty((n, N_SIM)), np.empty((n, 27)), np.empty(n), np.empty(n)
        integ.control(np.ascontiguousarray(zz), np.ascontiguousarray(aa), out, obs, code, frac)
        return out

    scale = np.maximum(np.abs(z), 1e-2)
    # a car on the engine power cap (its torque is the cap: headroom, observation 18, exactly 0) sits on a kink of
    # the torque and headroom observations (17, 18: the observation of a state caps its torque first), where no
    # derivative exists (central differences average the two sides): those entries are left out
    headroom = integ.observe(z)[:, 18]
    kink = (headroom == 0.0) | (headroom == 1.0)
    for i in range(N_SIM):
        h = 1e-6 * scale[:, i]
        dz = np.zeros_like(z)
        dz[:, i] = h
        fd = (control(z + dz, a) - control(z - dz, a)) / (2 * h[:, None])
        np.testing.assert_allclose(jz[:, :, i], fd, rtol=1e-4, atol=1e-5 * (1 + np.abs(fd).max()))
        fd_obs = (integ.observe(z + dz) - integ.observe(z - dz)) / (2 * h[:, None])
        fd_obs[kink, 17:19] = jo[kink, 17:19, i]
        np.testing.assert_allclose(jo[:, :, i], fd_obs, rtol=1e-4, atol=1e-5 * (1 + np.abs(fd_obs).max()))
    for j in range(2):
        da = np.zeros_like(a)
        da[:, j] = 1e-6
        fd = (control(z, a + da) - control(z, a - da)) / 2e-6
        np.testing.assert_allclose(ja[:, :, j], fd, rtol=1e-4, atol=1e-5 * (1 + np.abs(fd).max()))


def test_policy_gradient_matches_central_differences(setup):
    """The analytic gradient of the runs' summed cost (times plus edge term) along random weight directions equals
    the central difference of the same runs driven again with the perturbed weights."""
    vector, theta, vec, jacobians = setup
    cfg = GradConfig(edge_margin=0.3)  # an edge term that is active on these runs, so it is checked too

    def cost(weights):
        _start(vec)
        runs = drive(vec, vector.split(weights))
        return runs, policy_gradient(runs, vector.split(weights), jacobians, vec.control_period, vec.road.length,
                                     1.0, cfg.edge_margin, cfg.edge_weight)

    runs, (grad, base) = cost(theta)
    assert runs.finished.all() and (base > runs.times(vec.control_period)).any()  # the edge term is in play
    rng = np.random.default_rng(0)
    for _ in range(3):
        d = rng.standard_normal(theta.size)
        d /= np.linalg.norm(d)
        eps = 1e-4  # smaller steps meet the float32 rounding of the actor input (noise of ~1e-7 per run)
        plus, minus = cost(theta + eps * d)[1][1], cost(theta - eps * d)[1][1]
        fd = (plus.sum() - minus.sum()) / (2 * eps)
        assert grad @ d == pytest.approx(fd, rel=0.02, abs=1e-3), (grad @ d, fd)


def test_resumed_run_equals_one_run(tmp_path):
    """A gradient run paused at an evaluation and resumed ends with the weights of the run made in one go."""
    from agents.gradient import CHECKPOINT, finetune_gradient

    source = model_folder(*CELL, "sac")
    config = GradConfig(iterations=4, eval_every=2, eval_starts=1, random_starts=1)
    finetune_gradient(source, tmp_path / "one", config, log=lambda *_: None)
    finetune_gradient(source, tmp_path / "two", replace(config, iterations=2), log=lambda *_: None)
    finetune_gradient(source, tmp_path / "two", config, resume=True, log=lambda *_: None)
    one, two = np.load(tmp_path / "one" / CHECKPOINT), np.load(tmp_path / "two" / CHECKPOINT)
    assert int(two["iteration"]) == 4
    np.testing.assert_array_equal(one["theta"], two["theta"])
    np.testing.assert_array_equal(one["v"], two["v"])
    with pytest.raises(FileExistsError, match="already holds a run"):
        finetune_gradient(source, tmp_path / "one", config, log=lambda *_: None)


def test_bad_settings_are_named():
    with pytest.raises(ValueError, match="lr must be a finite number > 0, got -1"):
        GradConfig(lr=-1).check()
    with pytest.raises(ValueError, match=r"edge_margin must be in \[0, 1\), got 1.5"):
        GradConfig(edge_margin=1.5).check()
    with pytest.raises(ValueError, match="iterations must be an integer >= 1, got 0"):
        GradConfig(iterations=0).check()
    with pytest.raises(ValueError, match="robust_validation must be true or false, got 'yes'"):
        GradConfig(robust_validation="yes").check()  # type: ignore[arg-type]


def test_no_submodule_hides_a_name_the_package_exports():
    """A submodule named like one of the package's exports (``uturn_env.derivatives``, the model's right-hand side)
    replaces that name on the package once imported: it did, when the step Jacobians' module had that name and the
    tests that called the function failed after this file had run."""
    import importlib
    import pkgutil

    import uturn_env

    exported = {name: getattr(uturn_env, name) for name in uturn_env.__all__}
    for module in pkgutil.walk_packages(uturn_env.__path__, "uturn_env."):
        importlib.import_module(module.name)
    assert {name: getattr(uturn_env, name) for name in uturn_env.__all__} == exported
