"""train.py as the whole pipeline (SAC, plain ES, adapt): a tiny run, resume at every stage, provenance, shipping."""

import json
import math
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import stable_baselines3
import torch

import agents
from uturn_env import UTurnEnv
from uturn_env.evaluation import rollout

ROOT = Path(__file__).resolve().parents[1]
TINY_SAC = ["--timesteps", "400", "--learning-starts", "100", "--eval-freq", "200", "--checkpoint-freq", "200",
            "--eval-starts", "1", "--max-timesteps", "400"]  # no extension: a tiny actor never finishes
TINY_ES = ["--es-iterations", "2", "--es-eval-every", "1", "--es-eval-starts", "2", "--es-model-pool", "2",
           "--es-population", "4", "--es-starts", "3"]
TINY_ADAPT = ["--adapt", "--adapt-privileged-iterations", "2", "--adapt-student-iterations", "2",
              "--adapt-eval-every", "1",
              "--adapt-validation", "2", "--adapt-collect-models", "2", "--adapt-collect-starts", "2",
              "--adapt-rounds", "1", "--adapt-epochs", "1", "--adapt-population", "4", "--adapt-starts", "3",
              "--adapt-model-pool", "2", "--adapt-hidden", "8"]
TINY_ES_PLAIN = [*TINY_ES, "--no-adapt"]  # SAC, then ES (its kept actor the driver), whatever the cell's recipe appends
TINY_ES += TINY_ADAPT  # the whole-pipeline runs of these tests but the candidates' end with a tiny adapt stage
ONE = ["--candidates", "1"]  # one candidate: the tests of the stages themselves
TINY_SCREEN = ["--screen-iterations", "1", "--screen-window", "1"]  # two candidates, screened after 1 ES iteration


def train(*args):
    return subprocess.run([sys.executable, "train.py", *args, "--no-progress"], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)


def same_settings(command, argv):
    """Whether a recorded command line parses to the same SAC, ES and candidate settings as ``argv``."""
    from agents.cli import parse

    words = shlex.split(command)
    assert words[:2] == ["python", "train.py"]
    return parse(words[2:])[1:] == parse(argv)[1:]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipeline") / "run"
    done = train("--tyre", "2", "--layout", "fwd", "--out", str(out), *TINY_SAC, *TINY_ES, *ONE)
    assert done.returncode == 0, done.stderr[-3000:]
    return out, done


def test_one_command_runs_both_stages_and_records_provenance(tiny_run):
    out, done = tiny_run
    assert "stage sac:" in done.stdout and "stage es:" in done.stdout and "stage adapt:" in done.stdout
    assert "nan" not in done.stdout.lower()  # an evaluation that does not finish prints DNF (reason)
    meta = json.loads((out / "driver" / "meta.json").read_text())
    # the command records every flag that made the run: parsed back it gives the run's settings
    assert meta["command"].startswith("python train.py --tyre 2 --layout fwd --candidates 1 --timesteps 400")
    assert same_settings(meta["command"], ["--tyre", "2", "--layout", "fwd", *TINY_SAC, *TINY_ES, *ONE])
    assert meta["from_scratch"] is True and meta["uses_ocp_data"] is False and meta["variant"] == "sac-es"
    assert meta["driver"] == "adaptive" and set(meta["stages"]) == {"sac", "es", "adapt"}
    stages = meta["stages"]
    assert stages["sac"]["env_steps"] == 400
    assert stages["es"]["iterations"] == 2 and stages["es"]["episodes"] == 2 * 4 * 3  # iterations x pop x starts
    assert stages["es"]["env_steps"] >= stages["es"]["episodes"]  # every episode is at least one step
    adapt = stages["adapt"]
    assert set(adapt["parts"]) == {"privileged", "estimator", "student", "evaluation"}
    # iterations x pop x starts, and the hard-case mining's runs
    assert adapt["iterations"] == 4 and adapt["parts"]["privileged"]["episodes"] > 2 * 4 * 3
    assert adapt["parts"]["estimator"]["episodes"] == (2 + 1) * 2  # (models + nominal runs) x starts, one round
    assert adapt["episodes"] == sum(part["episodes"] for part in adapt["parts"].values())
    assert adapt["cpu_seconds"] == pytest.approx(sum(part["cpu_seconds"] for part in adapt["parts"].values()),
                                                 abs=0.1)
    assert meta["cpu_seconds"] == pytest.approx(sum(stages[s]["cpu_seconds"] for s in ("sac", "es", "adapt")), abs=0.2)
    assert 0 < stages["sac"]["cpu_seconds"] and 0 < stages["es"]["cpu_seconds"] and 0 < adapt["cpu_seconds"]
    assert meta["wall_seconds"] >= 0.5 * meta["cpu_seconds"]
    assert meta["threads"]["torch_threads"] == 1 and "cpu_model" in meta["threads"] and meta["git_commit"]
    assert meta["packages"]["numpy"] == np.__version__ and meta["packages"]["torch"] == torch.__version__
    assert meta["packages"]["stable-baselines3"] == stable_baselines3.__version__
    assert meta["settings"]["es"]["iterations"] == 2 and meta["settings"]["es"]["population"] == 4
    assert meta["settings"]["sac"]["timesteps"] == 400 and meta["settings"]["sac"]["tyre"] == 2
    assert meta["settings"]["adapt"]["privileged_iterations"] == 2 and meta["settings"]["adapt"]["seed"] == 0
    driver = agents.load_folder(out / "driver")
    assert type(driver).__name__ == "AdaptiveDriver"
    episode = rollout(UTurnEnv(2, "fwd"), driver, seed=0)
    assert episode.termination == meta["result"]["termination"]  # the driver's own nominal run
    # the adapt stage starts from the ES stage's last mean weights (es/last), not from its kept actor
    state = json.loads((out / "pipeline.json").read_text())
    assert state["stages"]["adapt"]["source"].endswith("es/last")
    from agents.finetune import ActorVector

    last = torch.load(out / "es" / "last" / "policy.pt", weights_only=True)
    with np.load(out / "es" / "es_state.npz") as es_state:
        assert np.array_equal(ActorVector(last).flatten(last), es_state["theta"].astype(np.float32))


def test_the_command_is_deterministic(tiny_run, tmp_path):
    # the same command in another folder makes the same driver, weight for weight (what lets a fresh clone re-make
    # the shipped drivers exactly)
    import torch

    out, _ = tiny_run
    again = tmp_path / "again"
    done = train("--tyre", "2", "--layout", "fwd", "--out", str(again), *TINY_SAC, *TINY_ES, *ONE)
    assert done.returncode == 0, done.stderr[-3000:]
    for stage in ("sac/best", "es/last"):
        first = torch.load(out / stage / "policy.pt", weights_only=True)
        second = torch.load(again / stage / "policy.pt", weights_only=True)
        assert first.keys() == second.keys() and all(torch.equal(first[k], second[k]) for k in first), stage
    with np.load(out / "driver" / "adaptive.npz") as first, np.load(again / "driver" / "adaptive.npz") as second:
        assert first.files == second.files and all(np.array_equal(first[k], second[k]) for k in first.files)
    # the ES stage's last mean weights (the kept driver of a tiny run may still be its start)
    with np.load(out / "es" / "es_state.npz") as first, np.load(again / "es" / "es_state.npz") as second:
        assert np.array_equal(first["theta"], second["theta"]) and np.array_equal(first["m"], second["m"])


def test_resume_of_a_finished_run_says_so(tiny_run):
    out, _ = tiny_run
    again = train("--tyre", "2", "--layout", "fwd", "--out", str(out), "--resume", *TINY_SAC, *TINY_ES, *ONE)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "stage sac: already done" in again.stdout and "stage es: already done" in again.stdout
    assert "stage adapt: already done" in again.stdout
    refused = train("--tyre", "2", "--layout", "fwd", "--out", str(out), *TINY_SAC, *TINY_ES, *ONE)
    assert refused.returncode == 2 and "--resume" in refused.stderr


def test_resume_continues_the_stage_it_reached(tmp_path):
    out = tmp_path / "run"
    first = train("--tyre", "4", "--layout", "rwd", "--out", str(out), "--stage", "sac", *TINY_SAC)
    assert first.returncode == 0, first.stderr[-3000:]
    assert not (out / "es").exists() and not (out / "driver").exists()
    # like a kill after the SAC checkpoint: a larger budget continues SAC, then runs ES
    longer = [*TINY_SAC]
    longer[1] = longer[-1] = "600"
    no_decay = ["--es-decay-iterations", "0"]  # a step decay at the end of the budget would not let it grow
    resumed = train("--tyre", "4", "--layout", "rwd", "--out", str(out), "--resume", *longer, *TINY_ES, *ONE,
                    *no_decay)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resuming" in resumed.stdout and "at 400 steps" in resumed.stdout
    state = json.loads((out / "pipeline.json").read_text())
    assert state["stages"]["sac"]["env_steps"] == 600 and state["stages"]["es"]["iterations"] == 2
    more = train("--tyre", "4", "--layout", "rwd", "--out", str(out), "--resume", *longer,
                 *TINY_ES[:1], "3", *TINY_ES[2:], *ONE, *no_decay)
    assert more.returncode == 0, more.stderr[-3000:]
    assert "stage sac: already done" in more.stdout and "resuming" in more.stdout
    assert "stage adapt: adapting" in more.stdout  # from the ES stage's new last weights, not read back
    rows = (out / "es" / "es.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["0", "1", "2", "3"]
    assert json.loads((out / "driver" / "meta.json").read_text())["stages"]["es"]["iterations"] == 3


def test_sac_stage_trains_on_while_its_actor_does_not_finish(tmp_path):
    # 200 steps: the actor never finishes, so SAC goes on 200 steps at a time up to max_timesteps, then ES runs
    out = tmp_path / "run"
    args = ["--tyre", "1", "--layout", "awd", "--out", str(out), *TINY_SAC[2:-2], "--timesteps", "200",
            "--max-timesteps", "600", "--extend-steps", "200", *TINY_ES, *ONE]
    done = train(*args)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("training on to") == 2, done.stdout
    state = json.loads((out / "pipeline.json").read_text())
    assert state["stages"]["sac"]["env_steps"] == 600 and state["stages"]["es"]["iterations"] == 2
    assert state["stages"]["sac"]["best"]["finish_rate"] < 1.0
    again = train(*args, "--resume")
    assert again.returncode == 0 and "stage sac: already done" in again.stdout, again.stdout
    # a larger cap on a finished run: SAC goes on, and the ES stage of the earlier actor is redone from the new one
    more = train(*[a if a != "600" else "800" for a in args], "--resume")
    assert more.returncode == 0, more.stderr[-3000:]
    assert "is redone" in more.stdout and "resuming" in more.stdout, more.stdout
    state = json.loads((out / "pipeline.json").read_text())
    assert state["stages"]["sac"]["env_steps"] == 800 and state["stages"]["es"]["iterations"] == 2
    assert state["stages"]["es"]["source"].endswith("sac/best")


def test_sac_stage_done_rule():
    from agents.config import TrainConfig
    from agents.pipeline import sac_stage_done

    sac = TrainConfig(timesteps=80000, max_timesteps=160000)
    finishing, crashing = {"finish_rate": 1.0}, {"finish_rate": 0.8}
    assert sac_stage_done({"env_steps": 80000, "best": finishing}, sac)
    assert not sac_stage_done({"env_steps": 80000, "best": crashing}, sac)
    assert not sac_stage_done({"env_steps": 60000, "best": finishing}, sac)
    assert sac_stage_done({"env_steps": 160000, "best": crashing}, sac)
    assert not sac_stage_done(None, sac) and not sac_stage_done({"env_steps": 90000, "best": None}, sac)
    assert TrainConfig(timesteps=80000).timestep_cap == 160000  # twice the budget unless max_timesteps says


def test_sac_budget_already_reached_is_reported_not_a_crash(tiny_run, capsys):
    from agents.config import load_config
    from agents.training import train as train_sac

    out, _ = tiny_run
    config = load_config(out / "sac" / "config.json")
    summary = train_sac(config, out / "sac", resume=True, progress_bar=False)
    assert "already reached" in capsys.readouterr().out
    assert summary["env_steps"] == 400


def test_export_ships_both_stages_of_a_from_scratch_run(tiny_run, tmp_path):
    import shutil

    from agents.export import export

    tiny, done = tiny_run
    assert "this run failed" in done.stdout  # a tiny driver does not finish, and the command says so
    with pytest.raises(ValueError, match="does not finish the nominal run"):
        export(tiny, models=tmp_path / "models")  # so it is not shipped
    out = tmp_path / "run"  # the same run as if its driver had finished, to ship
    shutil.copytree(tiny, out)
    state = json.loads((out / "pipeline.json").read_text())
    state["driver"]["result"]["termination"] = "finished"
    (out / "pipeline.json").write_text(json.dumps(state))
    written = export(out, models=tmp_path / "models")
    assert written == [tmp_path / "models" / "sac-es" / "tyre2_fwd", tmp_path / "models" / "tyre2_fwd"]
    assert (written[0] / "adaptive.npz").read_bytes() == (tiny / "driver" / "adaptive.npz").read_bytes()
    for curve in ("es.csv", "privileged.jsonl", "student.jsonl"):  # the learning curves of every ES stage
        assert (written[0] / curve).is_file(), curve
    assert type(agents.load_folder(written[0])).__name__ == "AdaptiveDriver"
    es_meta = json.loads((written[0] / "meta.json").read_text())
    sac_meta = json.loads((written[1] / "meta.json").read_text())
    assert es_meta["command"] == sac_meta["command"] == json.loads((tiny / "driver" / "meta.json").read_text())[
        "command"]
    assert sac_meta["variant"] == "sac" and es_meta["variant"] == "sac-es"
    assert agents.SACDriver(written[1]).config.layout == "fwd"


def test_export_refuses_a_stage_only_run(tmp_path):
    from agents.export import export

    out = tmp_path / "sac_only"
    done = train("--tyre", "1", "--layout", "awd", "--out", str(out), "--stage", "sac", *TINY_SAC)
    assert done.returncode == 0, done.stderr[-3000:]
    with pytest.raises(ValueError, match="has not finished"):
        export(out, models=tmp_path / "models")


def test_bad_arguments_are_clear_errors(tmp_path):
    bad = train("--tyre", "7", "--layout", "awd", "--out", str(tmp_path / "x"))
    assert bad.returncode == 2 and "unknown tyre 7" in bad.stderr
    bad = train("--tyre", "1", "--layout", "4wd", "--out", str(tmp_path / "x"))
    assert bad.returncode == 2 and "unknown layout '4wd'" in bad.stderr
    bad = train("--tyre", "1", "--layout", "awd", "--out", str(tmp_path / "x"), "--es-population", "5")
    assert bad.returncode == 2 and "population must be even" in bad.stderr
    bad = train("--tyre", "1", "--layout", "awd", "--out", str(tmp_path / "x"), "--stage", "es")
    assert bad.returncode == 2 and "--from" in bad.stderr
    bad = train("--tyre", "1", "--layout", "awd", "--out", str(tmp_path / "x"), "--stage", "adapt")
    assert bad.returncode == 2 and "the adapt stage" in bad.stderr and "--from" in bad.stderr
    bad = train("--tyre", "1", "--layout", "awd", "--out", str(tmp_path / "x"), "--adapt-population", "5")
    assert bad.returncode == 2 and "population must be even" in bad.stderr
    missing = train("--tyre", "1", "--layout", "awd", "--out", str(tmp_path / "none"), "--resume")
    assert missing.returncode == 2 and "does not exist" in missing.stderr


def test_results_print_dnf_with_the_reason():
    from agents.training import format_result

    assert format_result({"time": math.nan, "gap_percent": math.nan, "termination": "off_road"}) == "DNF (off_road)"
    assert format_result({"time": 7.0, "gap_percent": 1.234, "termination": "finished"}) == "7.000 s (+1.23 %)"


@pytest.fixture(scope="module")
def two_candidates(tmp_path_factory):
    out = tmp_path_factory.mktemp("candidates") / "run"
    done = train("--tyre", "2", "--layout", "fwd", "--seed", "1", "--out", str(out), *TINY_SAC, *TINY_ES_PLAIN,
                 *TINY_SCREEN)
    assert done.returncode == 0, done.stderr[-3000:]
    return out, done


def test_two_candidates_are_screened_and_the_kept_one_is_finished(two_candidates, tmp_path):

    from agents.pipeline import Selection, screen

    out, done = two_candidates
    state = json.loads((out / "pipeline.json").read_text())
    # run seed 1 with two candidates: seeds 2 and 3, each in its own folder, each paused after one ES iteration
    assert sorted(state["candidates"]) == ["seed2", "seed3"] and "screen:" in done.stdout
    selection = Selection(candidates=2, screen_iterations=1, screen_window=1)
    scores = {name: screen(out / name, selection) for name in ("seed2", "seed3")}
    kept, other = state["kept"], ({"seed2", "seed3"} - {state["kept"]}).pop()

    def key(s):
        return (math.inf if s["time"] is None else s["time"], s["es_cost"], s["seed"])

    assert key(scores[kept]) < key(scores[other])
    rows = (out / other / "es" / "es.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["0", "1"]  # the other one stopped at the screen
    assert not (out / other / "driver").exists()
    meta = json.loads((out / "driver" / "meta.json").read_text())
    assert meta["command"].startswith("python train.py --tyre 2 --layout fwd --seed 1 --screen-iterations 1 "
                                      "--screen-window 1 --timesteps 400")
    assert same_settings(meta["command"], ["--tyre", "2", "--layout", "fwd", "--seed", "1", *TINY_SAC, *TINY_ES_PLAIN,
                                           *TINY_SCREEN])
    assert meta["kept_seed"] == scores[kept]["seed"] and set(meta["stages"]) == {"screen", "sac", "es"}
    assert meta["stages"]["es"]["iterations"] == 2
    # the budget holds the other candidate's work up to the screen: its SAC stage and its first ES iteration
    assert meta["stages"]["screen"]["cpu_seconds"] == pytest.approx(scores[other]["cpu_seconds"], abs=0.1)
    other_sac = json.loads((out / other / "pipeline.json").read_text())["stages"]["sac"]
    assert meta["stages"]["screen"]["episodes"] == other_sac["episodes"] + 1 * 4 * 3  # + 1 iteration x pop x starts
    assert meta["stages"]["screen"]["env_steps"] > other_sac["env_steps"] == 400
    assert meta["cpu_seconds"] == pytest.approx(sum(s["cpu_seconds"] for s in meta["stages"].values()), abs=0.3)
    # the kept candidate, paused at the screen and resumed, ends exactly like one uninterrupted run of its seed
    alone = tmp_path / "alone"
    single = train("--tyre", "2", "--layout", "fwd", "--seed", str(meta["kept_seed"]), "--out", str(alone),
                   *TINY_SAC, *TINY_ES_PLAIN, *ONE)
    assert single.returncode == 0, single.stderr[-3000:]
    with np.load(alone / "es" / "es_state.npz") as first, np.load(out / kept / "es" / "es_state.npz") as second:
        assert all(np.array_equal(first[k], second[k]) for k in ("theta", "m", "v", "t", "iteration"))
    a = torch.load(alone / "driver" / "policy.pt", weights_only=True)  # the default pipeline: the ES actor
    b = torch.load(out / "driver" / "policy.pt", weights_only=True)
    assert all(torch.equal(a[k], b[k]) for k in a) and meta["driver"] == "actor"
    again = train("--tyre", "2", "--layout", "fwd", "--seed", "1", "--out", str(out), "--resume", *TINY_SAC,
                  *TINY_ES_PLAIN, *TINY_SCREEN)
    assert again.returncode == 0 and "already at the screen" in again.stdout, again.stdout[-3000:]
    assert "stage es: already done" in again.stdout
    # resuming the finished run keeps what it recorded of each candidate at the screen (the kept one ran past it)
    assert json.loads((out / "pipeline.json").read_text())["candidates"] == state["candidates"]
    assert state["candidates"][kept]["env_steps"] is not None


def test_export_ships_the_kept_candidate(two_candidates, tmp_path):
    import shutil

    from agents.export import export

    tiny, _ = two_candidates
    out = tmp_path / "run"
    shutil.copytree(tiny, out)
    state = json.loads((out / "pipeline.json").read_text())
    state["driver"]["result"]["termination"] = "finished"  # as if it had finished, to ship
    (out / "pipeline.json").write_text(json.dumps(state))
    es_folder, sac_folder = export(out, models=tmp_path / "models")
    kept = out / state["kept"]
    assert (sac_folder / "policy.pt").read_bytes() == (kept / "sac" / "best" / "policy.pt").read_bytes()
    assert (es_folder / "es.csv").read_bytes() == (kept / "es" / "es.csv").read_bytes()


def test_the_screen_reads_the_window_before_it(tmp_path):
    from agents.pipeline import Selection, screen

    folder = tmp_path / "cand"
    (folder / "es").mkdir(parents=True)
    (folder / "pipeline.json").write_text(json.dumps({"seed": 5, "stages": {
        "sac": {"cpu_seconds": 10.0, "wall_seconds": 20.0, "env_steps": 100, "episodes": 4},
        "es": {"iterations": 40, "env_steps": 50, "episodes": 6}}}))
    header = "iteration,time,gap_percent,finish_rate,exit_speed_kmh,max_drift_deg,termination,es_cost,es_finished,"
    lines = [header + "wall_s,cpu_s"]
    for it, time_, term in ((10, 9.0, "finished"), (20, 8.0, "finished"), (30, 7.5, "off_road"),
                            (40, 7.0, "finished")):
        lines.append(f"{it},{time_},1,1,60,5,{term},{it / 10},1,{it},{it / 2}")
    (folder / "es" / "es.csv").write_text("\n".join(lines) + "\n")
    result = screen(folder, Selection(2, 40, 30))  # iterations 20, 30 (DNF), 40: median of 8, inf, 7
    assert result["time"] == 8.0 and result["es_cost"] == 3.0 and result["seed"] == 5
    assert result["cpu_seconds"] == 10.0 + 20.0 and result["env_steps"] == 150  # SAC + ES up to the screen
    assert screen(folder, Selection(2, 40, 20))["time"] is None  # iterations 30 (DNF) and 40: half DNF
    assert screen(folder, Selection(2, 30, 10))["env_steps"] is None  # ES ran past the screen: not recorded
    with pytest.raises(ValueError, match="no ES evaluation at iteration 35"):
        screen(folder, Selection(2, 35, 10))


def test_bad_candidate_settings_are_clear_errors(tmp_path):
    bad = train("--tyre", "1", "--layout", "awd", "--out", str(tmp_path / "x"), "--candidates", "0")
    assert bad.returncode == 2 and "candidates must be an integer >= 1" in bad.stderr
    bad = train("--tyre", "1", "--layout", "awd", "--out", str(tmp_path / "x"), "--es-iterations", "200")
    assert bad.returncode == 2 and "screen_iterations (300) must be below the ES iterations (200)" in bad.stderr
    bad = train("--tyre", "1", "--layout", "awd", "--out", str(tmp_path / "x"), "--screen-iterations", "305")
    assert bad.returncode == 2 and "multiple of the ES eval_every" in bad.stderr
    bad = train("--tyre", "1", "--layout", "awd", "--out", str(tmp_path / "x"), "--stage", "sac",
                "--candidates", "3")
    assert bad.returncode == 2 and "needs the whole pipeline" in bad.stderr


def test_the_driver_records_the_commit_its_run_started_on(tmp_path, monkeypatch):
    """A checkout that moves on while a run trains must not lend the run its later commit."""
    from agents import cli, pipeline

    real_run = subprocess.run
    checkout = {"head": "a" * 40}

    def fake_run(cmd, *args, **kwargs):
        if cmd[:1] == ["git"]:  # rev-parse HEAD, status --porcelain: a clean checkout at checkout["head"]
            out = checkout["head"] + "\n" if "rev-parse" in cmd else ""
            return subprocess.CompletedProcess(cmd, 0, stdout=out, stderr="")
        return real_run(cmd, *args, **kwargs)

    real_one = pipeline._run_one

    def moved_on(*args, **kwargs):
        checkout["head"] = "b" * 40  # a commit lands while the stages run
        return real_one(*args, **kwargs)

    monkeypatch.setattr(pipeline.subprocess, "run", fake_run)
    monkeypatch.setattr(pipeline, "_run_one", moved_on)
    pipeline.git_commit.cache_clear()
    try:
        out = tmp_path / "run"
        assert cli.main(["--tyre", "2", "--layout", "fwd", "--out", str(out), *TINY_SAC, *TINY_ES, *ONE,
                         "--no-progress"]) in (0, None)
    finally:
        pipeline.git_commit.cache_clear()
    assert json.loads((out / "driver" / "meta.json").read_text())["git_commit"] == "a" * 40


def test_the_adapt_stage_alone_starts_from_a_given_driver(tiny_run, tmp_path):
    out, _ = tiny_run
    alone = tmp_path / "adapt_only"
    done = train("--tyre", "2", "--layout", "fwd", "--out", str(alone), "--stage", "adapt", "--from",
                 str(out / "es" / "last"), *TINY_ADAPT[1:])
    assert done.returncode == 0, done.stderr[-3000:]
    meta = json.loads((alone / "driver" / "meta.json").read_text())
    assert meta["from_scratch"] is False and meta["command"] is None and set(meta["stages"]) == {"adapt"}
    # from the same weights with the same settings and seed: the whole run's adapt stage, array for array
    with np.load(alone / "driver" / "adaptive.npz") as a, np.load(out / "driver" / "adaptive.npz") as b:
        assert all(np.array_equal(a[k], b[k]) for k in a.files)


def test_a_run_records_the_cpu_its_time_was_counted_on(tmp_path):
    from agents.pipeline import cpu_model

    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: Example CPU 9000\ncpu MHz\t\t: 2999.6\n\n"
                    "processor\t: 1\nmodel name\t: Other\ncpu MHz\t\t: 1.0\n")
    assert cpu_model(info) == "Example CPU 9000 (3000 MHz)"
    info.write_text("processor\t: 0\nmodel name\t: No clock given\n")
    assert cpu_model(info) == "No clock given"
