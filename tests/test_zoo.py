"""rl-zoo3: the shipped hyperparameters are TrainConfig's, the zoo trains with them, the leaderboard loads its model."""

from __future__ import annotations

import ast
import inspect
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.config import TrainConfig, resolve
from agents.zoo import CONF_FILE, RandomStarts
from uturn_env import UTurnEnv

ROOT = Path(__file__).resolve().parents[1]
ZOO_KEYS = {  # sac.yml key -> agents.config.TrainConfig field
    "n_timesteps": "timesteps", "n_envs": "n_envs", "learning_rate": "learning_rate", "buffer_size": "buffer_size",
    "batch_size": "batch_size", "gamma": "gamma", "tau": "tau", "learning_starts": "learning_starts",
    "train_freq": "train_freq", "gradient_steps": "gradient_steps", "ent_coef": "ent_coef",
    "target_entropy": "target_entropy",
}


def zoo_entry() -> dict:
    yaml = pytest.importorskip("yaml", reason="reading the zoo file needs PyYAML (installed with rl-zoo3)")
    return yaml.safe_load(CONF_FILE.read_text())["UTurn-v0"]


def test_zoo_file_has_the_training_defaults():
    entry = zoo_entry()
    default = resolve(1, "awd")  # a cell without its own block in agents/recipes.toml: TrainConfig's defaults
    assert default == TrainConfig(tyre=1, layout="awd")
    for zoo_key, field in ZOO_KEYS.items():
        assert entry[zoo_key] == getattr(default, field), zoo_key
    call = ast.parse(entry["policy_kwargs"], mode="eval").body
    assert isinstance(call, ast.Call)
    kwargs = {k.arg: ast.literal_eval(k.value) for k in call.keywords}
    assert kwargs == {"net_arch": list(default.net_arch)}
    assert default.random_starts and entry["env_wrapper"] == "agents.zoo.RandomStarts"
    # the env side of the training defaults is UTurn-v0's defaults, which the zoo gets
    assert {k: v for k, v in default.env_kwargs().items() if k not in ("tyre", "layout")} == {
        k: p.default for k, p in inspect.signature(UTurnEnv).parameters.items()
        if k in default.env_kwargs() and k not in ("tyre", "layout")}


def test_random_starts_wrapper_perturbs_the_start():
    import uturn_env

    env = uturn_env.UTurnEnv(4, "awd")
    nominal = env.reset(seed=3)[1]["state"]
    wrapped = RandomStarts(uturn_env.UTurnEnv(4, "awd"))
    perturbed = wrapped.reset(seed=3)[1]["state"]
    assert not np.allclose(perturbed, nominal)
    again = uturn_env.UTurnEnv(4, "awd").reset(seed=3, options=dict(uturn_env.RANDOM_START))[1]["state"]
    np.testing.assert_array_equal(perturbed, again)


def test_zoo_trains_briefly_and_the_leaderboard_loads_the_model(tmp_path):
    pytest.importorskip("rl_zoo3", reason="rl-zoo3 is not installed (pip install rl-zoo3, or the [test] extra)")
    from eval.drivers import load_sb3

    command = [sys.executable, "-m", "rl_zoo3.train", "--algo", "sac", "--env", "UTurn-v0",
               "--gym-packages", "uturn_env", "--conf-file", str(CONF_FILE), "-n", "200",
               "--env-kwargs", "tyre:4", "layout:'awd'", "--hyperparams", "learning_starts:100",
               "--eval-freq", "-1", "--seed", "0", "-f", str(tmp_path / "logs")]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, (str(ROOT), os.environ.get("PYTHONPATH")))),
           "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    saved = tmp_path / "logs" / "sac" / "UTurn-v0_1" / "UTurn-v0.zip"
    assert saved.is_file()
    driver = load_sb3(saved)
    model = driver.model
    assert type(model).__name__ == "SAC"
    # the zoo used sac.yml: the training defaults' batch, update ratio, network and entropy target; and it trained
    assert (model.batch_size, model.gradient_steps, model.target_entropy) == (256, 2, -2.0)
    assert model.policy.net_arch == [128, 128]
    assert model._n_updates > 0
    import uturn_env

    obs, _ = uturn_env.UTurnEnv(4, "awd").reset(seed=0)
    action = driver(obs)
    assert action.shape == (2,) and np.all(np.abs(action) <= 1.0)
