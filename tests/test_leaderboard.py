"""The leaderboard (``python -m eval.leaderboard``) and its driver loading (``eval.drivers``), on one cell."""

from __future__ import annotations

import csv
import json
import math
import sys
import textwrap

import numpy as np
import pytest

from eval import leaderboard
from eval.drivers import (
    DriverSource,
    DriverSpecError,
    check_control_period,
    discover_runs,
    plugin_source,
    resolve_sources,
)
from uturn_env.ocp import optimum_path

#: Gravel FWD: one of the cells whose optimum, replayed open loop, stays on the road (results/replay.md: in most
#: cells the replay drifts a few cm past the edge that the optimum touches and ends off the road).
CELL = (4, "fwd")
CELL_ARG = "4-fwd"
#: [%] |gap to the OCP| of the optimum replayed open loop through the env's own integrator (ReplayDriver). Measured:
#: gravel FWD +0.02 % (8.375 s vs 8.373 s); gravel AWD on a road widened to 12 m -0.055 %.
REPLAY_TOLERANCE_PCT = 0.2

BAD_PLUGIN = "tests_lb_plugins:hard_left_brake"


@pytest.fixture(scope="module", autouse=True)
def plugin_module(tmp_path_factory: pytest.TempPathFactory):
    """An importable plug-in module with a plain driver and a (tyre, layout) factory."""
    folder = tmp_path_factory.mktemp("plugins")
    (folder / "tests_lb_plugins.py").write_text(textwrap.dedent("""
        import numpy as np

        def hard_left_brake(obs):  # a deliberately bad driver: full left steer, full braking
            return np.array([1.0, -1.0], dtype=np.float32)

        def reference_factory(tyre, layout):
            from uturn_env.drivers import PathFollower
            return PathFollower(tyre=tyre) if layout == "awd" else None

        def not_a_driver(tyre, layout):
            return 42

        def coarse_follower(tyre, layout):  # a driver made for a control period other than the env's
            from uturn_env.drivers import PathFollower
            return PathFollower(tyre=tyre, control_period=0.1)

        def three_args(a, b, c):
            return None

        NOT_CALLABLE = 3
    """))
    sys.path.insert(0, str(folder))
    yield folder
    sys.path.remove(str(folder))
    sys.modules.pop("tests_lb_plugins", None)


@pytest.fixture(scope="module")
def board(tmp_path_factory: pytest.TempPathFactory, plugin_module):
    """One CLI run on one cell: reference, the OCP replay (if shipped) and the bad driver as a plug-in."""
    out = tmp_path_factory.mktemp("board")
    assert leaderboard.main(["--cells", CELL_ARG, "--drivers", "ocp,reference", "--driver", f"bad={BAD_PLUGIN}",
                             "--out", str(out), "--quiet"]) == 0
    rows = json.loads((out / "leaderboard.json").read_text())["rows"]
    return out, {row["driver"]: row for row in rows}


def test_outputs_are_written_and_parse(board) -> None:
    out, rows = board
    assert {"reference", "bad"} <= set(rows)
    with open(out / "leaderboard.csv", newline="") as handle:
        records = list(csv.DictReader(handle))
    assert [r["driver"] for r in records] == list(rows)  # same rows, same (ranked) order
    assert set(records[0]) == set(leaderboard.COLUMNS)
    for record in records:
        assert (int(record["tyre"]), record["layout"]) == CELL
        float(record["time_s"]), float(record["random_finish_rate"])  # numbers (NaN allowed)
    text = (out / "leaderboard.md").read_text()
    assert "| driver |" in text and "Tyre 4 (gravel), FWD" in text and "| reference |" in text
    assert (out / "leaderboard" / "cell_tyre4_fwd.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out.glob(".*")), "temporary files left behind"


def test_reference_row_values(board) -> None:
    _, rows = board
    ref = rows["reference"]
    assert ref["termination"] == "finished"
    assert ref["time_s"] > leaderboard.TABLE4[CELL][0]  # nobody beats the paper's optimum by much
    assert ref["gap_paper_pct"] == pytest.approx(100 * (ref["time_s"] / leaderboard.TABLE4[CELL][0] - 1))
    assert ref["random_finish_rate"] >= 0.5 and ref["robust_finish_rate"] >= 0.5
    # the row is the env's own rollout of the nominal start, in the table's units
    from uturn_env import UTurnEnv
    from uturn_env.drivers import PathFollower
    from uturn_env.evaluation import rollout

    episode = rollout(UTurnEnv(*CELL), PathFollower(tyre=CELL[0]), seed=0)
    assert ref["time_s"] == episode.time
    assert ref["exit_speed_kmh"] == pytest.approx(episode.exit_speed * 3.6)
    assert ref["max_drift_deg"] == pytest.approx(math.degrees(episode.max_drift))
    assert ref["counter_steer"] == episode.counter_steer
    if not optimum_path(*CELL).is_file():
        assert ref["gap_ocp_pct"] is None and ref["ocp_time_s"] is None  # NaN -> null: no optimum, no gap


def test_bad_driver_scores_worse_than_reference(board) -> None:
    _, rows = board
    bad, ref = rows["bad"], rows["reference"]
    assert bad["termination"] != "finished" and bad["time_s"] is None
    assert bad["random_finish_rate"] == 0.0 < ref["random_finish_rate"]
    assert bad["robust_finish_rate"] == 0.0 < ref["robust_finish_rate"]
    assert list(rows).index("bad") > list(rows).index("reference")  # ranked below


def test_ocp_replay_matches_the_optimum(board) -> None:
    if not optimum_path(*CELL).is_file():
        pytest.skip(f"no shipped optimum at {optimum_path(*CELL)}")
    _, rows = board
    assert "ocp" in rows, "an optimum is shipped but the leaderboard has no ocp row (failed solve?)"
    ocp = rows["ocp"]
    assert ocp["termination"] == "finished", (
        f"the open-loop replay of the optimum ended {ocp['termination']!r}: the optimum rides the road edge "
        "(eqs. 34-35) and the replay drifts a few cm, so it needs a margin to the edge")
    assert abs(ocp["gap_ocp_pct"]) < REPLAY_TOLERANCE_PCT
    assert ocp["time_s"] < rows["reference"]["time_s"]


def test_ocp_replay_integrator_drift() -> None:
    """The replay's time drift alone, on a road wide enough that the few cm of lateral drift cannot end the run."""
    if not optimum_path(*CELL).is_file():
        pytest.skip(f"no shipped optimum at {optimum_path(*CELL)}")
    from uturn_env import UTurnEnv, u_turn
    from uturn_env.evaluation import rollout
    from uturn_env.ocp import ReplayDriver, load_optimum

    optimum = load_optimum(*CELL)
    episode = rollout(UTurnEnv(*CELL, road=u_turn(width=12.0)), ReplayDriver(optimum), seed=0)
    assert episode.finished
    assert abs(100 * (episode.time / optimum.manoeuvre_time - 1)) < REPLAY_TOLERANCE_PCT
    assert episode.exit_speed == pytest.approx(optimum.exit_speed, rel=0.02)


def test_rerun_gives_identical_numbers(board, tmp_path) -> None:
    out, _ = board
    assert leaderboard.main(["--cells", CELL_ARG, "--drivers", "ocp,reference", "--driver", f"bad={BAD_PLUGIN}",
                             "--out", str(tmp_path), "--quiet", "--no-figures"]) == 0
    for name in ("leaderboard.json", "leaderboard.csv", "leaderboard.md"):
        assert (tmp_path / name).read_text() == (out / name).read_text(), name


def test_plugin_factory_and_plain_driver() -> None:
    factory = plugin_source("tests_lb_plugins:reference_factory")
    assert factory.make(4, "awd") is not None and factory.make(4, "fwd") is None  # None: cell skipped
    plain = plugin_source("mine=tests_lb_plugins:hard_left_brake")
    assert plain.name == "mine"
    assert np.array_equal(plain.make(1, "rwd")(np.zeros(27)), [1.0, -1.0])
    cls = plugin_source("uturn_env.drivers:PathFollower")  # a class taking tyre: built per cell
    assert cls.make(2, "fwd").tyre == 2 and cls.make(3, "awd").tyre == 3
    result = leaderboard.evaluate_cell(4, "fwd", [factory, plain])
    assert [r.driver for r in result.rows] == ["mine"]  # the factory skipped this cell


def test_plugin_that_returns_no_driver_is_named() -> None:
    source = plugin_source("tests_lb_plugins:not_a_driver")
    with pytest.raises(DriverSpecError, match="tests_lb_plugins:not_a_driver"):
        source.make(4, "awd")


@pytest.mark.parametrize("spec, message", [
    ("no_such_module_xyz:drive", "cannot import module"),
    ("tests_lb_plugins:missing", "has no attribute"),
    ("tests_lb_plugins:NOT_CALLABLE", "is not callable"),
    ("tests_lb_plugins:three_args", "must take one argument"),
    ("uturn_env.ocp:ReplayDriver", "must take one argument"),
    ("nowhere/model.zip", "no such model file"),
    ("just-a-word", "not a model file"),
])
def test_bad_driver_spec_is_a_clear_error(spec: str, message: str, capsys, tmp_path) -> None:
    with pytest.raises(DriverSpecError, match=message):
        plugin_source(spec)
    with pytest.raises(SystemExit) as exit_info:
        leaderboard.main(["--cells", CELL_ARG, "--drivers", "none", "--driver", spec, "--out", str(tmp_path)])
    assert exit_info.value.code == 2
    assert repr(spec) in capsys.readouterr().err
    assert not (tmp_path / "leaderboard.json").exists()


def test_bad_builtin_name_and_cell(capsys, tmp_path) -> None:
    with pytest.raises(DriverSpecError, match="'bogus'"):
        resolve_sources(["reference", "bogus"])
    for argv, value in ((["--drivers", "bogus"], "'bogus'"), (["--cells", "5-awd"], "'5-awd'"),
                        (["--drivers", "run:no_such_run"], "run:no_such_run")):
        with pytest.raises(SystemExit):
            leaderboard.main([*argv, "--out", str(tmp_path)])
        assert value in capsys.readouterr().err


def test_a_driver_with_another_control_period_is_refused(capsys, tmp_path) -> None:
    with pytest.raises(SystemExit) as exit_info:
        leaderboard.main(["--cells", CELL_ARG, "--drivers", "none", "--driver", "tests_lb_plugins:coarse_follower",
                          "--out", str(tmp_path), "--quiet"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert ("driver 'tests_lb_plugins:coarse_follower' declares control_period 0.1 s; the leaderboard drives every "
            "driver at the env's control period, 0.05 s") in err
    assert list(tmp_path.iterdir()) == []  # refused before anything was scored or written
    trained = type("Trained", (), {"config": type("Config", (), {"control_period": 0.02})(),
                                   "__call__": lambda self, obs: np.zeros(2)})()
    with pytest.raises(DriverSpecError, match="driver 'run:x' declares control_period 0.02 s"):
        leaderboard.evaluate_driver("run:x", trained, *CELL)
    # every built-in driver is made for the env's period (runs/ is this machine's, not checked here)
    period = leaderboard.UTurnEnv(*CELL).control_period
    for source in resolve_sources(["ocp", "env-optimum", "ocp-tracker", "reference", "sac", "sac-es"]):
        driver = source.make(*CELL)
        assert driver is not None, source.name
        check_control_period(source.name, driver, period)


def test_parse_cells() -> None:
    assert leaderboard.parse_cells("1-fwd,4-awd,tyre2_rwd,4awd") == [(1, "fwd"), (2, "rwd"), (4, "awd")]
    assert len(leaderboard.parse_cells("all")) == 12


def test_duplicate_names_are_refused() -> None:
    with pytest.raises(DriverSpecError, match="twice"):
        resolve_sources(["reference"], ["reference=tests_lb_plugins:hard_left_brake"])


def test_runs_are_found_in_their_own_cell(tmp_path) -> None:
    best = tmp_path / "my_run" / "best"
    best.mkdir(parents=True)
    (best / "config.json").write_text(json.dumps({"tyre": 2, "layout": "rwd"}))
    (best / "policy.pt").write_bytes(b"")
    (tmp_path / "unfinished" / "best").mkdir(parents=True)  # no checkpoint yet: ignored
    # a pipeline run (python train.py): its driver/ is the run's driver, not a stage's best/ inside it
    pipeline = tmp_path / "tyre3_fwd"
    for folder, cell in ((pipeline / "driver", (3, "fwd")), (pipeline / "best", (1, "awd"))):
        folder.mkdir(parents=True)
        (folder / "config.json").write_text(json.dumps({"tyre": cell[0], "layout": cell[1]}))
        (folder / "policy.pt").write_bytes(b"")
    sources = discover_runs(tmp_path)
    assert [(s.name, s.cells) for s in sources] == [("run:my_run", ((2, "rwd"),)), ("run:tyre3_fwd", ((3, "fwd"),))]
    assert sources[0].make(4, "awd") is None  # never loaded outside its cell
    with pytest.raises(DriverSpecError, match="no driver in"):
        resolve_sources(["run:unfinished"], [], None, tmp_path)


def test_sb3_zip_plugin(tmp_path) -> None:
    from stable_baselines3 import PPO

    from uturn_env import UTurnEnv

    model = PPO("MlpPolicy", UTurnEnv(4, "awd"), n_steps=64, batch_size=64, device="cpu", seed=0)
    model.save(tmp_path / "ppo_model.zip")
    source = plugin_source(str(tmp_path / "ppo_model.zip"))
    assert isinstance(source, DriverSource) and source.name == "ppo_model"
    driver = source.make(4, "awd")
    assert type(driver.model).__name__ == "PPO"  # the algorithm read from the file
    action = driver(np.zeros(27, dtype=np.float32))
    assert action.shape == (2,) and np.all(np.abs(action) <= 1.0) and not math.isnan(float(action[0]))
    with pytest.raises(DriverSpecError, match="--algo"):
        plugin_source(str(tmp_path / "ppo_model.zip"), algo="DQN")


def test_update_keeps_the_other_cells(tmp_path) -> None:
    out = tmp_path / "board"
    args = ["--drivers", "reference", "--out", str(out), "--no-figures", "--quiet"]
    assert leaderboard.main(["--cells", "4-fwd", *args]) == 0
    first = json.loads((out / "leaderboard.json").read_text())["rows"]
    assert leaderboard.main(["--cells", "4-rwd", "--update", *args]) == 0
    rows = json.loads((out / "leaderboard.json").read_text())["rows"]
    assert [(r["tyre"], r["layout"]) for r in rows] == [(4, "fwd"), (4, "rwd")]
    assert rows[0] == first[0]  # kept as it was
    assert "## Tyre 4 (gravel), FWD" in (out / "leaderboard.md").read_text()
    assert leaderboard.main(["--cells", "4-rwd", *args]) == 0  # without --update only the given cells
    assert len(json.loads((out / "leaderboard.json").read_text())["rows"]) == 1
