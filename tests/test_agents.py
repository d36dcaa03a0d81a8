"""train.py and agents/: a smoke run, resume, bad input, and the shipped drivers."""

import csv
import json
import math
import subprocess
import sys
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest

import agents
from agents.config import TrainConfig, resolve
from uturn_env import UTurnEnv
from uturn_env.evaluation import rollout
from uturn_env.paper import CELLS

ROOT = Path(__file__).resolve().parents[1]


def run_train(*args):
    return subprocess.run([sys.executable, "train.py", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)


def test_sac_stage_smoke_resume_and_transfer(tmp_path):
    out = tmp_path / "run"
    common = ["--tyre", "2", "--layout", "rwd", "--out", str(out), "--no-progress", "--eval-freq", "150",
              "--checkpoint-freq", "150", "--stage", "sac", "--max-timesteps", "500"]
    first = run_train(*common, "--timesteps", "300", "--max-timesteps", "300")
    assert first.returncode == 0, first.stderr[-2000:]
    sac = out / "sac"
    state = json.loads((sac / "checkpoints" / "state.json").read_text())
    assert state["timesteps"] == 300 and state["cpu_s"] > 0
    config = json.loads((sac / "config.json").read_text())
    assert config["tyre"] == 2 and config["layout"] == "rwd" and config["timesteps"] == 300
    driver = agents.SACDriver(sac / "final")
    obs, _ = UTurnEnv(2, "rwd").reset(seed=0)
    assert driver(obs).shape == (2,)
    resumed = run_train(*common, "--timesteps", "500", "--resume")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "resuming" in resumed.stdout and "at 300 steps" in resumed.stdout
    assert json.loads((sac / "checkpoints" / "state.json").read_text())["timesteps"] == 500
    rows = (sac / "eval.csv").read_text().splitlines()
    assert len(rows) >= 4 and rows[0].startswith("time,")
    # transfer: a new cell starts from this run's weights (no gradient step before learning_starts)
    other = tmp_path / "transfer"
    moved = run_train("--tyre", "3", "--layout", "rwd", "--out", str(other), "--no-progress", "--timesteps", "20",
                      "--max-timesteps", "20", "--stage", "sac", "--init-from", str(sac / "checkpoints" / "model.zip"))
    assert moved.returncode == 0, moved.stderr[-2000:]
    import torch

    source = torch.load(sac / "final" / "policy.pt", weights_only=True)
    copied = torch.load(other / "sac" / "final" / "policy.pt", weights_only=True)
    assert all(torch.equal(source[k], copied[k]) for k in source)
    bad = run_train("--tyre", "3", "--layout", "rwd", "--out", str(tmp_path / "t2"), "--no-progress",
                    "--timesteps", "20", "--stage", "sac", "--init-from", str(tmp_path / "nope.zip"))
    assert bad.returncode == 2 and "does not exist" in bad.stderr


def test_config_resolution():
    config = resolve(4, "AWD", {"seed": 3, "timesteps": None})
    assert config.layout == "awd" and config.seed == 3
    assert config.timesteps == 100000  # the tyre 4 AWD block of agents/sac.toml
    assert resolve(1, "awd").timesteps == 80000 and resolve(1, "awd").n_envs == 4
    with pytest.raises(ValueError, match="unknown hyperparameter"):
        resolve(1, "awd", {"learning_rat": 1.0})
    assert resolve(1, "awd", {"n_steps": 5}).n_steps == 5 and resolve(1, "awd").n_steps == 1
    with pytest.raises(ValueError, match="n_steps must be >= 1, got 0"):
        resolve(1, "awd", {"n_steps": 0})
    with pytest.raises(ValueError, match=r"gamma must be in \(0, 1\], got 1.5"):
        resolve(1, "awd", {"gamma": 1.5})
    with pytest.raises(ValueError, match="crash_penalty must be a number >= 0, got -1"):
        resolve(1, "awd", {"crash_penalty": -1.0})


def test_training_defaults_have_one_home(tmp_path):
    """The defaults are TrainConfig's; the hyperparameter file holds per-cell overrides only."""
    assert resolve(2, "rwd") == TrainConfig(tyre=2, layout="rwd")  # no block: the dataclass defaults
    assert resolve(4, "awd") == TrainConfig(timesteps=100000)
    second_home = tmp_path / "recipes.toml"
    second_home.write_text("[default]\ntimesteps = 1000\n\n[cell.4-awd]\ntimesteps = 100000\n")
    with pytest.raises(ValueError, match=r"unexpected top-level key\(s\) \['default'\]"):
        resolve(1, "awd", path=second_home)
    typo = tmp_path / "typo.toml"
    typo.write_text("[cell.4-AWD]\ntimesteps = 100000\n")
    with pytest.raises(ValueError, match=r"unknown cell block\(s\) \['4-AWD'\]; allowed are 1-awd, 1-fwd"):
        resolve(4, "awd", path=typo)
    from agents.cli import build_parser

    helps = {a.dest: a.help for a in build_parser()._actions}
    assert helps["sac_timesteps"] == "(default 80000; agents/recipes.toml: 4-awd 100000)"
    assert helps["sac_learning_rate"] == "(default 0.0007)"


RECIPE = """[cell.4-awd]
timesteps = 100000

[cell.2-fwd.es]
iterations = 3200
rollout_trig = "vector"

[cell.2-fwd.adapt]
rollout_trig = "vector"

[cell.3-rwd.adapt]
"""


def test_a_cell_recipe_sets_the_es_and_adapt_stages_of_the_plain_command(tmp_path, monkeypatch):
    """agents/recipes.toml's [cell.T-L.es] and [cell.T-L.adapt] tables: the plain command of that cell trains with
    them (and appends the adapt stage), its recorded command stays plain, the other cells keep the defaults."""
    import agents.config
    from agents.adaptive import AdaptConfig
    from agents.cli import build_parser, parse
    from agents.finetune import ESConfig
    from agents.pipeline import command_line, recipe

    path = tmp_path / "recipes.toml"
    path.write_text(RECIPE)
    sac, es, adapt, adapts = recipe(2, "FWD", 3, path=path)
    assert (es.iterations, es.rollout_trig, es.seed, adapt.rollout_trig, adapt.seed, adapts) == (
        3200, "vector", 3, "vector", 3, True)
    assert es == ESConfig(seed=3, iterations=3200, rollout_trig="vector") and sac == TrainConfig(2, "fwd", 3)
    assert recipe(3, "rwd", path=path)[2:] == (AdaptConfig(), True)  # an empty table: the defaults, appended
    assert recipe(2, "rwd", path=path)[1:] == (ESConfig(), AdaptConfig(), False)  # no block
    assert recipe(2, "fwd", path=path, with_adapt=False)[3] is False
    assert recipe(2, "fwd", 0, es={"iterations": 10, "sigma": None}, path=path)[1].iterations == 10  # flags win
    monkeypatch.setattr(agents.config, "HYPERPARAMS", path)
    args, sac, es, selection, adapt = parse(["--tyre", "2", "--layout", "fwd"])
    assert args.adapt is True and es.iterations == 3200 and adapt.rollout_trig == "vector"
    assert command_line(2, "fwd", 0, selection, sac, es, adapt) == "python train.py --tyre 2 --layout fwd"
    assert command_line(2, "fwd", 0, selection, sac, es, None) == "python train.py --tyre 2 --layout fwd --no-adapt"
    assert parse(["--tyre", "2", "--layout", "fwd", "--no-adapt"])[0].adapt is False
    # the same settings in a cell whose recipe has none of them are flags
    other = recipe(2, "rwd", es={"iterations": 3200, "rollout_trig": "vector"}, adapt={"rollout_trig": "vector"})
    assert command_line(2, "rwd", 0, selection, *other[:3]) == (
        "python train.py --tyre 2 --layout rwd --es-iterations 3200 --es-rollout-trig vector --adapt "
        "--adapt-rollout-trig vector")
    assert command_line(2, "fwd", 0, selection, sac, replace(es, iterations=4000), adapt) == (
        "python train.py --tyre 2 --layout fwd --es-iterations 4000")
    helps = {a.dest: a.help for a in build_parser()._actions}
    assert helps["es_iterations"] == "(default 4000; agents/recipes.toml: 2-fwd 3200)"
    assert helps["adapt_rollout_trig"] == "(default 'libm'; agents/recipes.toml: 2-fwd 'vector')"
    assert "2-fwd, 3-rwd appends it" in helps["adapt"]


def test_a_bad_cell_recipe_is_named(tmp_path):
    from agents.pipeline import recipe

    path = tmp_path / "recipes.toml"
    path.write_text("[cell.2-fwd.ES]\niterations = 3200\n")
    with pytest.raises(ValueError, match=r"\[cell.2-fwd\] has unknown sub-table\(s\) \['ES'\]; allowed are es, adapt"):
        recipe(2, "fwd", path=path)
    path.write_text("[cell.2-fwd.es]\niteration = 3200\n")
    with pytest.raises(ValueError, match=r"unknown ESConfig field\(s\) \['iteration'\] in the 2-fwd block"):
        recipe(2, "fwd", path=path)
    path.write_text("[cell.2-fwd.adapt]\nhistory = 0\n")
    with pytest.raises(ValueError, match="history"):
        recipe(2, "fwd", path=path)


def test_corrupt_model_file_gives_clear_error(tmp_path):
    folder = tmp_path / "m"
    folder.mkdir()
    (folder / "config.json").write_text(resolve(1, "awd").to_json())
    (folder / "policy.pt").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="not a valid policy file"):
        agents.SACDriver(folder)
    with pytest.raises(FileNotFoundError, match="no trained driver"):
        agents.SACDriver(tmp_path)


SHIPPED = [cell for cell in CELLS if agents.model_folder(*cell, variant="sac").exists()]


@pytest.mark.parametrize("tyre,layout", SHIPPED)
def test_shipped_driver_reproduces_its_recorded_time(tyre, layout):
    driver = agents.load(tyre, layout, variant="sac")
    recorded = driver.meta["time"]
    episode = rollout(UTurnEnv(**driver.config.env_kwargs()), driver, seed=0)
    if np.isnan(recorded):
        assert not episode.finished
    else:
        assert episode.finished and episode.time == pytest.approx(recorded, rel=0.01)


def test_demonstrations_replay_the_optimum():
    from agents.demos import behaviour_clone, fill_buffer, record
    from uturn_env.ocp import load_optimum

    demos = record(4, "fwd", 3, 0.1, seed=0)
    # the noise-free replay of gravel FWD finishes within 0.1 % of the optimum (results/replay.md: +0.002 s)
    assert demos.nominal_time == pytest.approx(load_optimum(4, "fwd").manoeuvre_time, rel=1e-3)
    assert demos.finished >= 1 and len(demos) > 3 * 100 and demos.done.sum() == 3
    # telescoping reward of the nominal replay: -T + L / 20 m/s (up to the float32 storage)
    first = int(np.argmax(demos.done)) + 1
    assert demos.reward[:first].sum() == pytest.approx(-demos.nominal_time + 91.416 / 20.0, abs=1e-4)
    config = resolve(4, "fwd", {"n_envs": 4})
    from agents.training import build_model, make_env

    model = build_model(config, make_env(config), None)
    fill_buffer(model.replay_buffer, demos)
    assert model.replay_buffer.size() * 4 >= len(demos)
    before = behaviour_clone(model, demos, 1, seed=0)
    after = behaviour_clone(model, demos, 300, seed=0)
    assert after < 0.5 * before
    with pytest.raises(ValueError, match="demo episodes must be"):
        record(4, "fwd", 0, 0.1)


def test_demo_variant_is_labelled(tmp_path):
    out = tmp_path / "demo"
    done = run_train("--tyre", "4", "--layout", "fwd", "--out", str(out), "--no-progress", "--timesteps", "40",
                     "--demo-episodes", "2", "--bc-steps", "20", "--learning-starts", "0", "--eval-freq", "40",
                     "--stage", "sac")
    assert done.returncode == 0, done.stderr[-2000:]
    assert "demonstrations:" in done.stdout
    summary = json.loads((out / "sac" / "demos.json").read_text())
    assert summary["episodes"] == 2 and summary["transitions"] > 100
    assert agents.SACDriver(out / "sac" / "final").config.variant == "sac-demo"
    with pytest.raises(ValueError, match="unknown driver variant"):
        agents.model_folder(4, "fwd", "ppo")


SHIPPED_ES = [cell for cell in CELLS if agents.model_folder(*cell, variant="sac-es").exists()]


def _meta(tyre, layout, variant="sac-es"):
    return json.loads((agents.model_folder(tyre, layout, variant) / "meta.json").read_text())


MADE_BY_COMMAND = [cell for cell in SHIPPED_ES if _meta(*cell).get("from_scratch")]


def test_every_shipped_default_driver_was_made_by_the_one_command():
    """The issue's rule: no hand-made default driver ships (the earlier hand-chained ones are replaced)."""
    assert MADE_BY_COMMAND == SHIPPED_ES


#: Default drivers made by the one command before it screened two candidates (``--candidates 1`` then, the only
#: pipeline): cell -> why it is still shipped. The test below fails for them until they are made again, and for
#: any other cell whose driver was not made with today's default candidates.
#: Empty since gravel FWD was made again by today's two-candidate command.
MADE_WITH_ONE_CANDIDATE: dict[tuple[int, str], str] = {}


@pytest.mark.parametrize("tyre,layout", SHIPPED_ES)
def test_shipped_default_driver_was_made_with_the_default_candidates(tyre, layout):
    from agents.pipeline import Selection

    meta = _meta(tyre, layout)
    made = meta.get("selection", {"candidates": 1})  # a driver of before the screen: one candidate
    if (tyre, layout) in MADE_WITH_ONE_CANDIDATE:
        assert made == {"candidates": 1}
        pytest.xfail(MADE_WITH_ONE_CANDIDATE[tyre, layout])
    assert made == asdict(Selection())
    kept = meta["candidates"][meta["kept"]]
    assert kept["seed"] == meta["kept_seed"] and kept["seed"] in Selection().seeds(meta["seed"])
    assert all(kept["time"] <= c["time"] for c in meta["candidates"].values() if c["time"] is not None)


#: One-command drivers shipped although they miss the 100 % robustness target (the issue: ship the robust driver as
#: the default and report the trade-off): cell -> (runs of the robustness set it may leave unfinished, why). The
#: test fails when such a driver does worse, and when it finishes every run (then the entry goes).
#: Empty since dirt AWD and gravel AWD were made again with the hard cases: every default driver finishes every run.
SHORT_OF_ROBUSTNESS: dict[tuple[int, str], tuple[int, str]] = {}


@pytest.mark.parametrize("tyre,layout", MADE_BY_COMMAND)
def test_shipped_default_driver_is_what_the_one_command_made_and_is_robust(tyre, layout):
    from eval.leaderboard import robustness_runs
    from uturn_env.robustness import robustness_set

    meta = _meta(tyre, layout)
    seed = meta["seed"]
    assert meta["command"] == f"python train.py --tyre {tyre} --layout {layout}" + (f" --seed {seed}" if seed else "")
    # the stages of the kept candidate (the adapt stage where the cell's recipe appends it), and the other
    # candidates' work up to the screen (agents.pipeline)
    from agents.pipeline import recipe

    stages = {"sac", "es", "adapt"} if recipe(tyre, layout, seed)[3] else {"sac", "es"}
    assert set(meta["stages"]) in (stages, stages | {"screen"}) and meta["cpu_seconds"] <= 3600
    assert meta["cpu_seconds"] == pytest.approx(sum(s["cpu_seconds"] for s in meta["stages"].values()), abs=1.0)
    sac = _meta(tyre, layout, "sac")  # the SAC-stage actor of the same run ships beside it
    assert sac["command"] == meta["command"] and sac["git_commit"] == meta["git_commit"]
    driver = agents.load(tyre, layout)
    episodes = robustness_runs(driver, tyre, layout, robustness_set(), driver.config.control_period)
    failed = [e.termination for e in episodes if not e.finished]
    if (tyre, layout) in SHORT_OF_ROBUSTNESS:
        allowed, reason = SHORT_OF_ROBUSTNESS[tyre, layout]
        assert 0 < len(failed) <= allowed, failed
        pytest.xfail(reason)
    assert failed == []  # every run of the robustness set


#: Default drivers made before meta.json recorded the settings of their run (agents.pipeline): their settings can
#: only be read from the command and the commit. A driver shipped since is checked against today's defaults.
MADE_BEFORE_THE_SETTINGS_RECORD = "made before meta.json recorded the run's settings"


@pytest.mark.parametrize("tyre,layout", MADE_BY_COMMAND)
def test_shipped_default_driver_was_made_with_todays_settings(tyre, layout):
    from agents.adaptive import LATER_OPTIONS as ADAPT_LATER_OPTIONS
    from agents.finetune import EARLIER_DEFAULTS, LATER_OPTIONS
    from agents.pipeline import recipe

    meta = _meta(tyre, layout)
    if "settings" not in meta:
        pytest.xfail(MADE_BEFORE_THE_SETTINGS_RECORD)
    seed = meta.get("kept_seed", meta["seed"])
    sac, es, adapt, adapts = recipe(tyre, layout, seed)  # the cell's recipe today (agents/recipes.toml)
    recorded = {**LATER_OPTIONS, **meta["settings"]["es"]}  # an option added since the record: its earlier value
    today = json.loads(json.dumps(asdict(es)))
    assert meta["settings"]["sac"] == json.loads(json.dumps(asdict(sac)))
    # the adapt stage where the recipe appends it, with its settings; none where it does not
    assert ("adapt" in meta["stages"]) == adapts
    recorded_adapt = ({**ADAPT_LATER_OPTIONS, **meta["settings"]["adapt"]} if "adapt" in meta["settings"]
                      else None)  # an adapt option added since the record: its earlier value
    assert recorded_adapt == (json.loads(json.dumps(asdict(adapt))) if adapts else None)
    assert recorded.keys() == today.keys()
    changed = sorted(k for k in today if recorded[k] != today[k])
    # the only differences allowed: options added or whose default changed after the record, at their earlier value
    assert all((k in LATER_OPTIONS and recorded[k] == LATER_OPTIONS[k]) or recorded[k] in EARLIER_DEFAULTS.get(k, ())
               for k in changed), changed
    if changed:
        pytest.xfail(f"made before today's defaults of {', '.join(changed)}")


def test_every_cell_ships_both_pure_rl_driver_families():
    assert SHIPPED == list(CELLS) and SHIPPED_ES == list(CELLS)


def test_policy_driver_gives_the_bits_of_sb3_predict():
    from agents.training import PolicyDriver

    class Model:  # a model object, as eval.drivers passes: the same lean path through its .policy
        def __init__(self, policy):
            self.policy = policy

        def predict(self, obs, deterministic=False):
            return self.policy.predict(obs, deterministic=deterministic)

    from agents.pipeline import recipe

    # a cell whose default driver is an SB3 actor (its recipe appends no adapt stage: adaptive drivers have none)
    tyre, layout = next((t, lay) for t, lay in CELLS if not recipe(t, lay, 0)[3])
    rng = np.random.default_rng(5)
    for variant in ("sac", "sac-es"):
        policy = agents.load(tyre, layout, variant=variant).policy
        for drive in (PolicyDriver(policy), PolicyDriver(Model(policy))):
            assert drive._sac is policy  # the lean path, not predict
            for obs in rng.normal(0.0, 2.0, (300, 27)).astype(np.float32):
                expected, _ = policy.predict(obs, deterministic=True)
                got = drive(obs)
                assert got.dtype == np.float32 and got.shape == (2,)
                np.testing.assert_array_equal(got, np.asarray(expected, dtype=np.float32))

    class Constant:  # anything else with predict is driven through it
        def predict(self, obs, deterministic=False):
            return np.array([0.25, -0.5]), None

    assert PolicyDriver(Constant())._sac is None
    np.testing.assert_array_equal(PolicyDriver(Constant())(np.zeros(27)), np.array([0.25, -0.5], np.float32))


def test_batched_actor_is_the_sac_actor_and_the_batched_costs_are_the_single_env_times():
    import torch

    from agents.finetune import ActorVector, population_costs
    from uturn_env import RANDOM_START
    from uturn_env.vector import UTurnVectorEnv

    driver = agents.load(1, "fwd", variant="sac")
    state = driver.policy.actor.state_dict()
    vector = ActorVector(state)
    theta = vector.flatten(state)
    assert vector.size == 27 * 128 + 128 + 128 * 128 + 128 + 128 * 2 + 2
    obs = np.random.default_rng(0).uniform(-1, 1, (7, 27)).astype(np.float32)
    expected, _ = driver.policy.predict(obs, deterministic=True)
    assert np.allclose(vector.actions(theta[None], obs[None].astype(np.float64))[0], expected, atol=1e-5)
    back = vector.state_dict(theta)
    assert all(torch.allclose(back[k], state[k]) for k in state)
    # two candidates (the actor, and one with a broken output layer), two randomised starts
    broken = theta.copy()
    broken[-2:] = [5.0, -5.0]  # mu bias: steer hard left, brake: never finishes
    vec = UTurnVectorEnv(4, **driver.config.env_kwargs())
    costs, finished = population_costs(vec, vector, np.stack([theta, broken]), [11, 12])
    env = UTurnEnv(**driver.config.env_kwargs())
    for k, seed in enumerate([11, 12]):
        single = rollout(env, driver, seed=seed, options=RANDOM_START)
        assert finished[0, k] and costs[0, k] == pytest.approx(single.time, rel=1e-3)
    assert not finished[1].any() and np.all((costs[1] >= 20.0) & (costs[1] <= 30.0))
    # with a margin to the road edge: a finished run also pays weight x its shortfall, its nearest approach of an
    # axle centre to an edge from the single run's own states (eqs. 34-35, 5 m half-widths) before the finish
    margin, weight = 4.9, 10.0
    costs, finished = population_costs(vec, vector, np.stack([theta, broken]), [11, 12], edge_margin=margin,
                                       edge_weight=weight)
    half = driver.config.env_kwargs().get("road") or UTurnEnv().road
    a, b = UTurnEnv().model.vehicle.cg_to_front, UTurnEnv().model.vehicle.cg_to_rear
    for k, seed in enumerate([11, 12]):
        single = rollout(env, driver, seed=seed, options=RANDOM_START)
        sn, alpha = single.states[1:-1, 12], single.states[1:-1, 13]
        axles = np.concatenate([sn - b * np.sin(alpha), sn + a * np.sin(alpha)])
        nearest = min(half.left_width - axles.max(), axles.min() + half.right_width)
        assert 0.0 < nearest < margin
        assert finished[0, k] and costs[0, k] == pytest.approx(single.time + weight * (margin - nearest), rel=1e-3)
    assert not finished[1].any() and np.all((costs[1] >= 20.0) & (costs[1] <= 30.0))  # crashes cost as before


def test_finetune_writes_a_loadable_driver_and_resumes(tmp_path):
    from agents.finetune import ESConfig, finetune

    out = tmp_path / "es"
    small = {"iterations": 2, "population": 4, "starts": 2, "eval_every": 1, "eval_starts": 2, "robust": False,
             "decay_iterations": 0}  # a step decay at the end of the budget would not let a resume extend it
    first = finetune(4, "fwd", out, config=ESConfig(**small), log=lambda _: None)
    assert first["finish_rate"] == 1.0 and (out / "best" / "policy.pt").exists()
    rows = (out / "es.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["0", "1", "2"]
    # a run saved before the later options existed resumes with their earlier values, not today's defaults
    saved = json.loads((out / "finetune.json").read_text())
    (out / "finetune.json").write_text(json.dumps({k: v for k, v in saved.items()
                                                   if k not in ("perturbed_weight", "confirm_cases")}))
    finetune(4, "fwd", out, config=ESConfig(**{**small, "iterations": 3}), resume=True, log=lambda _: None)
    assert (out / "es.csv").read_text().splitlines()[-1].split(",")[0] == "3"
    resumed = json.loads((out / "finetune.json").read_text())
    assert (resumed["perturbed_weight"], resumed["confirm_cases"]) == (1.0, 0) != (ESConfig().perturbed_weight, 0)
    with pytest.raises(FileExistsError, match="already holds a run"):
        finetune(4, "fwd", out, config=ESConfig(**small))
    with pytest.raises(ValueError, match="population must be even"):
        finetune(4, "fwd", tmp_path / "odd", config=ESConfig(**{**small, "population": 3}))
    with pytest.raises(ValueError, match="sigma must be a number > 0"):
        finetune(4, "fwd", tmp_path / "sig", config=ESConfig(**{**small, "sigma": -1.0}))
    loaded = agents.SACDriver(out / "best")
    episode = rollout(UTurnEnv(**loaded.config.env_kwargs()), loaded, seed=0)
    assert episode.finished


def test_the_plain_iterations_can_spread_their_runs_over_more_candidates(tmp_path):
    from agents.finetune import CHECKPOINT, ESConfig, finetune, iteration_shape, iteration_starts

    config = ESConfig(population=48, starts=6, plain_population=144, plain_starts=2, plain_iterations=1200)
    assert [iteration_shape(config, i) for i in (0, 1199, 1200, 2499)] == [(144, 2)] * 2 + [(48, 6)] * 2
    assert [m for m, _ in iteration_starts(np.random.default_rng(0), config, 1199)] == [-2, -2]
    assert len(iteration_starts(np.random.default_rng(0), config, 1200)) == 6
    assert iteration_shape(ESConfig(plain_iterations=1200), 0) == (48, 6)  # 0: the robust phase's shape
    assert iteration_shape(ESConfig(robust=False, plain_population=8), 5000) == (8, 6)  # a plain run: always
    with pytest.raises(ValueError, match="plain_population must be even"):
        ESConfig(plain_population=7).check()
    # 2 plain iterations of 6 candidates x 1 start, then 1 robust one of 4 x 2: 2 * 6 + 4 * 2 runs
    out = tmp_path / "es"
    finetune(4, "fwd", out, config=ESConfig(iterations=3, population=4, starts=2, plain_population=6, plain_starts=1,
                                            plain_iterations=2, eval_every=1, eval_starts=1, model_pool=1,
                                            hard_cases=0),  # no mining runs: those are counted in the hard-case test
             log=lambda _: None)
    with np.load(out / CHECKPOINT) as state:
        assert int(state["episodes"]) == 2 * 6 + 4 * 2 and int(state["iteration"]) == 3


def test_perturbed_weight_sets_what_a_candidate_is_scored_on():
    from agents.finetune import ESConfig, candidate_costs

    # two candidates, starts: the nominal car (-1), two pool models; candidate 0 fast on the nominal car but
    # crashing on model 3, candidate 1 slower there and finishing everything
    starts = [(-1, 11), (3, 12), (5, 13)]
    costs = np.array([[8.0, 25.0, 9.0], [8.5, 9.5, 9.0]])
    assert np.allclose(candidate_costs(costs, starts, 1.0), [42.0 / 3, 27.0 / 3])  # the plain mean
    assert np.allclose(candidate_costs(costs, starts, 0.1), [(8.0 + 0.1 * 34.0) / 1.2, (8.5 + 0.1 * 18.5) / 1.2])
    assert np.allclose(candidate_costs(costs, starts, 0.0), [8.0, 8.5])  # the nominal car alone
    assert np.allclose(candidate_costs(costs, [(0, 1), (1, 2), (2, 3)], 0.0), costs.mean(axis=1))  # nothing left
    # a crash outweighs the nominal time at 0.1, not at 0: the constraint is the weight
    assert np.argmin(candidate_costs(costs, starts, 0.1)) == 1 and np.argmin(candidate_costs(costs, starts, 0.0)) == 0
    for bad in (-0.1, float("nan"), True, "0.1"):
        with pytest.raises(ValueError, match="perturbed_weight must be a number >= 0"):
            ESConfig(perturbed_weight=bad).check()


def test_a_fine_tuning_scores_its_candidates_with_its_perturbed_weight(tmp_path, monkeypatch):
    import agents.finetune as ft

    seen = []
    candidate_costs = ft.candidate_costs  # the real one, called by the spy

    def spy(costs, starts, weight):
        seen.append((costs.shape, [m >= 0 for m, _ in starts], weight))
        return candidate_costs(costs, starts, weight)

    monkeypatch.setattr(ft, "candidate_costs", spy)
    ft.finetune(4, "fwd", tmp_path / "es", config=ft.ESConfig(
        iterations=1, population=2, starts=2, plain_iterations=0, eval_every=1, eval_starts=1, model_pool=1,
        perturbed_weight=0.25), log=lambda _: None)
    assert seen == [((2, 2), [False, True], 0.25)]  # one robust iteration: the nominal start and a pool model


def test_a_new_kept_actor_must_finish_the_confirmation_cases(tmp_path, monkeypatch):
    import agents.finetune as ft
    from agents.finetune import ESConfig, confirmation_cases, validation_cases

    config = ESConfig(eval_starts=3, confirm_cases=4)
    assert [c.seed for c in confirmation_cases(config)] == [1003, 1004, 1005, 1006]  # after the validation ones
    assert confirmation_cases(config) == validation_cases(7)[3:]  # of the same kind
    with pytest.raises(ValueError, match="eval_starts \\+ confirm_cases \\+ decay_confirm_cases must be <= 1000"):
        ESConfig(eval_starts=20, confirm_cases=990).check()
    calls = []

    def fake(driver, config_sac, starts, cases=None, beat=None):  # each faster than the last; confirmations fail
        calls.append(None if cases is None else [c.seed for c in cases])
        confirming = cases is not None and cases[0].group == "validation" and cases[0].seed == 1001
        return {"time": 10.0 - len(calls), "gap_percent": 1.0, "finish_rate": 0.5 if confirming else 1.0,
                "exit_speed_kmh": 50.0, "max_drift_deg": 1.0, "termination": "finished"}

    monkeypatch.setattr("agents.training.evaluate", fake)
    tiny = dict(iterations=2, population=2, starts=2, plain_iterations=0, eval_every=1, eval_starts=1, model_pool=1,
                eval_corners=False)
    best = ft.finetune(4, "fwd", tmp_path / "confirmed", config=ft.ESConfig(**tiny, confirm_cases=2),
                       log=lambda _: None)
    # start, then per iteration the evaluation and, as it is faster, its confirmation on seeds 1001-1002
    assert calls == [[1000], [1000], [1001, 1002], [1000], [1001, 1002]]
    assert best["iteration"] == 0  # neither later actor finished its confirmation: the start stays kept
    calls.clear()
    best = ft.finetune(4, "fwd", tmp_path / "plain", config=ft.ESConfig(**tiny), log=lambda _: None)
    assert calls == [[1000], [1000], [1000]] and best["iteration"] == 2  # without confirmation: the fastest
    # decay_confirm_cases: only the evaluations of the decay phase (the last 2 of 4 iterations) confirm
    calls.clear()
    best = ft.finetune(4, "fwd", tmp_path / "decay", config=ft.ESConfig(**{**tiny, "iterations": 4},
                       decay_iterations=2, decay_confirm_cases=2), log=lambda _: None)
    assert calls == [[1000], [1000], [1000], [1000], [1001, 1002], [1000], [1001, 1002]]
    assert best["iteration"] == 2  # the fastest before the decay phase; the later ones failed their confirmation


def test_the_hard_list_holds_the_failures_first_then_the_runs_nearest_to_an_edge():
    from agents.finetune import hardest

    cases = [(0, 10), (1, 11), (0, 12), (2, 13), (1, 14)]
    finished = np.array([True, False, True, True, False])
    nearest = np.array([0.5, 0.0, 0.1, 0.9, 0.0])
    cost = np.array([8.0, 22.0, 8.1, 7.9, 25.0])  # (1, 14) crashed sooner (less covered): the harder failure
    assert hardest(cases, finished, nearest, cost, 4) == [(1, 14), (1, 11), (0, 12), (0, 10)]
    assert hardest(cases, finished, nearest, cost, 9) == [(1, 14), (1, 11), (0, 12), (0, 10), (2, 13)]
    assert hardest(cases, np.ones(5, bool), np.full(5, 0.3), cost, 2) == cases[:2]  # ties keep their order


def test_hard_cases_take_the_place_of_the_last_envelope_starts():
    from agents.finetune import ESConfig, with_hard_cases

    starts = [(-1, 5), (3, 6), (7, 7), (3, 8)]
    hard = [(9, 3_000_001), (4, 3_000_002)]
    config = ESConfig(starts=4, nominal_starts=1, hard_cases=2)
    mixed = with_hard_cases(starts, hard, config, iteration=1300)
    assert mixed[:2] == starts[:2] and all(case in hard for case in mixed[2:])
    assert mixed == with_hard_cases(starts, hard, config, iteration=1300)  # seeded by (seed, iteration)
    assert with_hard_cases(starts, [], config, 1300) == starts  # nothing mined yet
    assert with_hard_cases(starts, hard, ESConfig(starts=4, hard_cases=0), 1300) == starts
    every = with_hard_cases(starts, hard, ESConfig(starts=4, nominal_starts=1, hard_cases=3), 1300)
    assert every[0] == (-1, 5) and all(case in hard for case in every[1:])  # the nominal start always stays
    assert with_hard_cases(starts, hard, ESConfig(starts=4, nominal_starts=1, hard_cases=9), 1300)[0] == (-1, 5)
    with pytest.raises(ValueError, match="hard_cases must be an integer >= 0"):
        ESConfig(hard_cases=-1).check()


def test_mining_keeps_the_hardest_of_the_list_and_of_fresh_starts_on_every_pool_model():
    from agents.finetune import MINE_SEEDS, ESConfig, mine_hard_cases

    config = ESConfig(model_pool=3, mine_starts=2, hard_list=2)
    old = [(1, 42)]
    seen = []

    def drive(cases):  # the old case finishes nearest the edge, the first fresh case on model 2 crashes
        seen.append(list(cases))
        crash = next(k for k, (m, _) in enumerate(cases) if m == 2)
        finished = np.array([k != crash for k in range(len(cases))])
        nearest = np.array([0.05 if c == (1, 42) else 1.0 for c in cases])
        return finished, nearest, np.full(len(cases), 9.0)

    new = mine_hard_cases(drive, old, config, iteration=1210)
    cases = seen[0]
    assert cases[0] == (1, 42) and len(cases) == 1 + 3 * 2
    assert sorted(m for m, _ in cases[1:]) == [0, 0, 1, 1, 2, 2]  # mine_starts fresh starts per pool model
    assert all(MINE_SEEDS[0] <= s < MINE_SEEDS[1] for _, s in cases[1:])
    assert new == [next(c for c in cases if c[0] == 2), (1, 42)]
    assert mine_hard_cases(drive, old, config, 1210) == new and seen[1] == cases  # seeded by (seed, iteration)
    mine_hard_cases(drive, old, config, 1220)
    assert seen[2][0] == (1, 42) and seen[2][1:] != cases[1:]  # fresh starts at every mining


def test_a_fine_tuning_with_hard_cases_trains_on_them_and_resumes_with_its_list(tmp_path, monkeypatch):
    import agents.finetune as ft

    tiny = dict(iterations=4, population=4, starts=2, plain_iterations=0, eval_every=2, eval_starts=1,
                model_pool=2, mine_starts=1, hard_list=2, hard_cases=1, eval_corners=False)
    calls = []
    real = ft.population_costs

    def spy(vec, actor, thetas, seeds, **kwargs):
        calls.append((len(thetas), list(seeds)))
        return real(vec, actor, thetas, seeds, **kwargs)

    monkeypatch.setattr(ft, "population_costs", spy)
    ft.finetune(4, "fwd", tmp_path / "whole", config=ft.ESConfig(**tiny), log=lambda _: None)
    mined = [s for p, seeds in calls if p == 1 for s in seeds]
    trained = [s for p, seeds in calls if p == 4 for s in seeds]
    assert len(mined) == 2 + 4  # at iteration 0 the 2 fresh starts, at 2 the list of 2 and 2 fresh ones
    assert all(ft.MINE_SEEDS[0] <= s < ft.MINE_SEEDS[1] for s in mined)
    assert sum(ft.MINE_SEEDS[0] <= s < ft.MINE_SEEDS[1] for s in trained) == 4  # one hard start per iteration
    with np.load(tmp_path / "whole" / ft.CHECKPOINT) as state:
        whole, hard = state["theta"], state["hard"]
        assert int(state["episodes"]) == 4 * 4 * 2 + 6 and hard.shape == (2, 2)
    ft.finetune(4, "fwd", tmp_path / "paused", config=ft.ESConfig(**tiny), stop_at=2, log=lambda _: None)
    ft.finetune(4, "fwd", tmp_path / "paused", config=ft.ESConfig(**tiny), resume=True, log=lambda _: None)
    with np.load(tmp_path / "paused" / ft.CHECKPOINT) as state:
        assert np.array_equal(state["theta"], whole) and np.array_equal(state["hard"], hard)


def test_the_rollout_trig_reaches_the_population_rollouts_only(tmp_path, monkeypatch):
    import agents.finetune as ft

    tiny = dict(iterations=2, population=4, starts=2, plain_iterations=1, eval_every=2, eval_starts=1, model_pool=2,
                mine_starts=1, hard_list=2, hard_cases=1, eval_corners=False)
    seen = []
    real = ft.population_costs

    def spy(vec, *args, **kwargs):
        seen.append(vec.integrator.trig)
        return real(vec, *args, **kwargs)

    monkeypatch.setattr(ft, "population_costs", spy)
    ft.finetune(4, "fwd", tmp_path / "default", config=ft.ESConfig(**tiny), log=lambda _: None)
    assert seen and set(seen) == {"libm"}
    seen.clear()
    ft.finetune(4, "fwd", tmp_path / "vector", config=ft.ESConfig(**tiny, rollout_trig="vector"), log=lambda _: None)
    assert seen and set(seen) == {"vector"}
    assert json.loads((tmp_path / "vector" / "finetune.json").read_text())["rollout_trig"] == "vector"
    with pytest.raises(ValueError, match="rollout_trig must be one of 'libm', 'vector', got 'fast'"):
        ft.ESConfig(rollout_trig="fast").check()


def test_a_finished_fine_tuning_given_a_larger_budget_goes_on_as_one_run_of_that_budget(tmp_path):
    """``--resume`` with more ES iterations than a finished run had (a budget that is a multiple of eval_every)
    continues it to exactly the weights, hard list and evaluations of one run made with the larger budget."""
    import agents.finetune as ft

    tiny = dict(population=4, starts=2, plain_iterations=2, eval_every=2, eval_starts=1, model_pool=2,
                mine_starts=1, hard_list=2, hard_cases=1, eval_corners=False, decay_iterations=0)
    ft.finetune(4, "fwd", tmp_path / "whole", config=ft.ESConfig(iterations=6, **tiny), log=lambda _: None)
    ft.finetune(4, "fwd", tmp_path / "short", config=ft.ESConfig(iterations=4, **tiny), log=lambda _: None)
    ft.finetune(4, "fwd", tmp_path / "short", config=ft.ESConfig(iterations=6, **tiny), resume=True,
                log=lambda _: None)

    def evaluations(folder):
        return [(r["iteration"], r["time"], r["es_cost"]) for r in csv.DictReader((folder / "es.csv").open())]

    with np.load(tmp_path / "whole" / ft.CHECKPOINT) as whole, np.load(tmp_path / "short" / ft.CHECKPOINT) as short:
        assert int(short["iteration"]) == 6
        assert np.array_equal(short["theta"], whole["theta"]) and np.array_equal(short["hard"], whole["hard"])
    assert evaluations(tmp_path / "short") == evaluations(tmp_path / "whole")


def test_the_step_decay_falls_linearly_over_the_last_iterations_of_the_budget():
    from agents.finetune import ESConfig, decay

    config = ESConfig(iterations=10, decay_iterations=4, lr_final=0.2, sigma_final=0.6)
    factors = [decay(config, i) for i in range(10)]
    assert factors[:6] == [(1.0, 1.0)] * 6
    # iteration 6 + k is step k + 1 of 4 from 1 down to the final factor
    for k in range(4):
        assert factors[6 + k] == pytest.approx((1 - (k + 1) / 4 * 0.8, 1 - (k + 1) / 4 * 0.4), abs=1e-15)
    assert decay(ESConfig(iterations=10, decay_iterations=0), 9) == (1.0, 1.0)
    # a budget shorter than the decay decays over all of it
    assert decay(ESConfig(iterations=2, decay_iterations=800, sigma_final=0.5), 0) == (1.0, 0.75)
    with pytest.raises(ValueError, match="lr_final must be a number in"):
        ESConfig(lr_final=0.0).check()


def test_a_finished_fine_tuning_resumed_with_a_decay_after_it_goes_on_as_one_run_with_that_decay(tmp_path):
    """A run of 4 iterations without decay, resumed with 6 and the last 2 decayed, ends as one run of 6 with that
    decay; the decay changes the run; a decay over iterations already run is refused."""
    import agents.finetune as ft

    tiny = dict(population=4, starts=2, robust=False, eval_every=2, eval_starts=1)
    quiet = dict(log=lambda _: None)
    decayed = ft.ESConfig(iterations=6, decay_iterations=2, lr_final=0.1, sigma_final=0.5, **tiny)
    ft.finetune(4, "fwd", tmp_path / "whole", config=decayed, **quiet)
    ft.finetune(4, "fwd", tmp_path / "plain", config=ft.ESConfig(iterations=6, decay_iterations=0, **tiny), **quiet)
    ft.finetune(4, "fwd", tmp_path / "short", config=ft.ESConfig(iterations=4, decay_iterations=0, **tiny), **quiet)
    with pytest.raises(ValueError, match="step schedule"):
        ft.finetune(4, "fwd", tmp_path / "short", config=ft.ESConfig(iterations=6, decay_iterations=3, **tiny),
                    resume=True, **quiet)
    ft.finetune(4, "fwd", tmp_path / "short", config=decayed, resume=True, **quiet)

    def theta(name):
        with np.load(tmp_path / name / ft.CHECKPOINT) as data:
            return data["theta"]

    assert np.array_equal(theta("short"), theta("whole"))
    assert not np.array_equal(theta("plain"), theta("whole"))


def test_an_evaluation_that_cannot_beat_the_kept_actor_skips_the_other_runs(monkeypatch):
    import agents.training as training
    from agents import SACDriver, model_folder
    from agents.finetune import validation_cases
    from agents.training import PolicyDriver, evaluate, score

    driver = SACDriver(model_folder(4, "fwd"))
    cases = validation_cases(2)
    full = evaluate(PolicyDriver(driver.policy), driver.config, 0, cases=cases)
    assert full["finish_rate"] == 1.0
    driven = []
    real = training.rollout
    monkeypatch.setattr(training, "rollout", lambda *a, **k: driven.append(k.get("seed")) or real(*a, **k))
    # finishing everything scores 100 - time: a kept actor that scores as much cannot be beaten by this actor
    skipped = evaluate(PolicyDriver(driver.policy), driver.config, 0, cases=cases, beat=100.0 - full["time"])
    assert driven == [0] and math.isnan(skipped["finish_rate"]) and skipped["time"] == full["time"]
    assert not score(skipped) > -1e9  # a skipped evaluation is never kept
    driven.clear()
    run = evaluate(PolicyDriver(driver.policy), driver.config, 0, cases=cases, beat=100.0 - full["time"] - 1e-6)
    assert driven == [0, 1000, 1001] and run == full  # it could win: every run is driven, the result is the same
    driven.clear()  # without cases the randomised starts are the other runs
    evaluate(PolicyDriver(driver.policy), driver.config, 3, beat=100.0 - full["time"])
    assert driven == [0]


def test_an_evaluation_stops_at_the_failure_that_rules_out_keeping_it(monkeypatch):
    import types

    import agents.training as training
    from agents import SACDriver, model_folder
    from agents.training import evaluate, format_finish

    outcome = {0: True, 1000: True, 1001: False, 1002: True, 1003: True}  # scripted runs: the second start fails
    driven = []

    def scripted(env, driver, seed=0, options=None):
        driven.append(seed)
        return types.SimpleNamespace(finished=outcome[seed], time=8.0, exit_speed=10.0, max_drift=0.1,
                                     termination="finished" if outcome[seed] else "off_road")

    monkeypatch.setattr(training, "rollout", scripted)
    config = SACDriver(model_folder(4, "fwd")).config
    assert evaluate(None, config, 4)["finish_rate"] == 0.8  # all five driven without a score to beat
    driven.clear()  # kept: every run finished in 8.5 s (score 91.5); after the failure at most 4/5 * 100 - 8 = 72
    result = evaluate(None, config, 4, beat=100.0 - 8.5)
    assert driven == [0, 1000, 1001] and math.isnan(result["finish_rate"]) and result["time"] == 8.0
    assert format_finish(result) == "finish -" and format_finish({"finish_rate": 0.8}) == "finish 80 %"  # the log
    driven.clear()  # a kept actor that itself missed runs (score 3/5 * 100 - 9 = 51): 72 can still beat it
    assert evaluate(None, config, 4, beat=60.0 - 9.0)["finish_rate"] == 0.8 and driven == [0, 1000, 1001, 1002, 1003]


def test_skipping_the_validation_keeps_the_same_actor(tmp_path, monkeypatch):
    import agents.training as training
    from agents.finetune import ESConfig, finetune

    small = dict(iterations=6, population=4, starts=2, eval_every=1, eval_starts=2, plain_iterations=3, model_pool=2,
                 eval_corners=False, sigma=0.05)
    lazy = finetune(4, "fwd", tmp_path / "lazy", config=ESConfig(**small), log=lambda _: None)
    real = training.evaluate
    monkeypatch.setattr(training, "evaluate", lambda *a, beat=None, **k: real(*a, **k))  # validate every time
    full = finetune(4, "fwd", tmp_path / "full", config=ESConfig(**small), log=lambda _: None)
    keys = ("iteration", "time", "finish_rate")
    assert [lazy[k] for k in keys] == [full[k] for k in keys]
    weights = [(tmp_path / n / "best" / "policy.pt").read_bytes() for n in ("lazy", "full")]
    assert weights[0] == weights[1]
    read = {n: [r.split(",") for r in (tmp_path / n / "es.csv").read_text().splitlines()[1:]] for n in ("lazy", "full")}
    skipped = [a[0] for a in read["lazy"] if a[3] == "nan"]
    assert skipped  # some evaluations could not win (slower than the kept one) and skipped their validation
    for a, b in zip(read["lazy"], read["full"]):
        assert a[1] == b[1] and (a[3] == "nan" or a[3] == b[3])  # same nominal times; rates where driven


def test_es_gradient_and_adam_descend_a_quadratic():
    from agents.finetune import Adam, centered_ranks, es_gradient

    assert list(centered_ranks(np.array([3.0, 1.0, 2.0]))) == [0.5, -0.5, 0.0]
    rng = np.random.default_rng(0)
    scales = np.linspace(0.5, 2.0, 20)
    target = rng.normal(size=20)

    def cost(x):
        return ((x - target) ** 2 * scales).sum(axis=-1)

    theta = np.zeros(20)
    eps = rng.standard_normal((200, 20))
    grad = es_gradient(eps, cost(np.concatenate([theta + 0.01 * eps, theta - 0.01 * eps])), 0.01)
    true = 2 * (theta - target) * scales
    assert grad @ true / np.linalg.norm(grad) / np.linalg.norm(true) > 0.9  # points along the true gradient
    adam = Adam(20, lr=0.05)
    for _ in range(300):
        eps = rng.standard_normal((24, 20))
        theta = theta + adam.step(es_gradient(eps, cost(np.concatenate([theta + 0.01 * eps, theta - 0.01 * eps])),
                                              0.01))
    assert cost(theta) < 0.01 * cost(np.zeros(20))


def test_robust_iterations_mix_the_nominal_start_with_envelope_models():
    from agents.finetune import TRAINING_ENVELOPE, ESConfig, iteration_starts, training_models

    config = ESConfig(starts=6, nominal_starts=1, model_pool=16, models_per_iteration=2, plain_iterations=0)
    for iteration in range(20):
        starts = iteration_starts(np.random.default_rng([0, iteration]), config)
        models = [m for m, _ in starts]
        assert models[0] == -1 and all(0 <= m < 16 for m in models[1:])
        assert len(set(models[1:])) == 2  # two pool models per iteration, alternating over the other starts
    plain = iteration_starts(np.random.default_rng(0), ESConfig(robust=False))
    assert [m for m, _ in plain] == [-2] * 6
    phased = ESConfig(plain_iterations=10)  # plain RANDOM_START starts first, then the envelope
    assert [m for m, _ in iteration_starts(np.random.default_rng(0), phased, 9)] == [-2] * 6
    assert iteration_starts(np.random.default_rng(0), phased, 10)[0][0] == -1
    pool = training_models(TRAINING_ENVELOPE, 64, seed=0)
    assert len({p.name for p in pool}) == 64
    for p in pool:  # inside the training box: mass / inertia +-12 %, D +-6 %
        assert abs(p.mass_scale - 1) <= 0.12 and abs(p.inertia_scale - 1) <= 0.12
        assert abs(p.friction_scale - 1) <= 0.06
    assert max(p.friction_scale for p in pool) > 1.04 and min(p.friction_scale for p in pool) < 0.96
    assert training_models(TRAINING_ENVELOPE, 3, seed=1) != training_models(TRAINING_ENVELOPE, 3, seed=0)
    with pytest.raises(ValueError, match="nominal_starts must be"):
        ESConfig(starts=2, nominal_starts=3).check()


def test_validation_can_add_the_training_boxs_corners():
    from agents.finetune import TRAINING_ENVELOPE, ESConfig, validation_cases

    plain = validation_cases(20)
    with_corners = validation_cases(20, corners=TRAINING_ENVELOPE)
    assert with_corners[8:] == plain and len(with_corners) == 28  # the corners first (most often failed)
    corners = with_corners[:8]
    # the 2^3 sign combinations of mass / inertia +-12 %, D +-6 %, from the Table 3 start with the box's sensor noise
    signs = {(round((c.model.mass_scale - 1) / 0.12), round((c.model.inertia_scale - 1) / 0.12),
              round((c.model.friction_scale - 1) / 0.06)) for c in corners}
    assert signs == {(m, i, d) for m in (-1, 1) for i in (-1, 1) for d in (-1, 1)}
    for c in corners:
        assert abs(abs(c.model.mass_scale - 1) - 0.12) < 1e-12 and abs(abs(c.model.friction_scale - 1) - 0.06) < 1e-12
        assert c.options is None and c.obs_noise == 0.01
    assert len({c.seed for c in with_corners}) == 28  # no seed shared with the drawn cases
    with pytest.raises(ValueError, match="eval_corners must be true or false"):
        ESConfig(eval_corners=1).check()  # type: ignore[arg-type]


def test_a_ramp_widens_the_robust_starts_in_ten_steps():
    from agents.finetune import TRAINING_ENVELOPE, ESConfig, ramp_stage, scaled
    from uturn_env import RANDOM_START
    from uturn_env.params import Perturbation

    no_ramp = ESConfig(plain_iterations=1200)
    assert {ramp_stage(no_ramp, i) for i in (1200, 1500, 2499)} == {1.0}
    ramp = ESConfig(plain_iterations=1200, ramp_iterations=600)
    # 600 robust iterations in 10 steps of 60: 0.1 from iteration 1200, 0.2 from 1260, ..., 1.0 from 1740 on
    assert [ramp_stage(ramp, i) for i in (1200, 1259, 1260, 1739, 1740, 1799, 1800, 2400)] == \
        [0.1, 0.1, 0.2, 0.9, 1.0, 1.0, 1.0, 1.0]
    car = Perturbation("m", mass_scale=1.10, friction_scale=0.94, inertia_scale=0.88)
    box, half = scaled(TRAINING_ENVELOPE, car, 0.5)
    assert (half.mass_scale, half.friction_scale, half.inertia_scale) == pytest.approx((1.05, 0.97, 0.94))
    assert box.obs_noise == pytest.approx(0.005) and box.friction == pytest.approx(0.03)
    # the start box: RANDOM_START at stage 0, 2.2 x RANDOM_START at stage 1, 1.6 x halfway
    assert box.start_options() == pytest.approx({k: 1.6 * v for k, v in RANDOM_START.items()})
    assert scaled(TRAINING_ENVELOPE, car, 1.0) == (TRAINING_ENVELOPE, car)
    with pytest.raises(ValueError, match="ramp_iterations must be an integer >= 0"):
        ESConfig(ramp_iterations=-1).check()
