"""eval.time_loss: the gap split along the road, the axle edge distance and the price of a road-edge margin."""

import math

import numpy as np
import pytest

from eval import time_loss
from uturn_env.dynamics import ALPHA, SN
from uturn_env.params import make_model
from uturn_env.road import U_TURN


def _states(sn, alpha):
    z = np.zeros((len(sn), 14))
    z[:, SN], z[:, ALPHA] = sn, alpha
    return z


def test_edge_distance_closed_form():
    model = make_model(4, "awd")
    a, b = model.vehicle.cg_to_front, model.vehicle.cg_to_rear
    # straight along the road: both axles at sn; the nearer edge is 5 - |sn| away (10 m road)
    d = time_loss.edge_distance(_states([0.0, 1.5, -4.0, 5.5], [0.0] * 4), model, U_TURN)
    assert d == pytest.approx([5.0, 3.5, 1.0, -0.5])
    # turned by 30 deg to the left at sn = 3: the front axle is a/2 further left, the rear b/2 further right
    d = time_loss.edge_distance(_states([3.0], [math.radians(30.0)]), model, U_TURN)
    assert d == pytest.approx([min(2.0 - a / 2, 8.0 + b / 2)])


def test_times_at_a_constant_speed_run():
    t = np.arange(0.0, 10.0, 0.05)
    ss = 9.0 * t  # 9 m/s
    assert time_loss.times_at(ss, t, (30.0, 61.4)) == pytest.approx([30.0 / 9.0, 61.4 / 9.0])
    with pytest.raises(ValueError, match="before 100"):
        time_loss.times_at(ss, t, (100.0,))


def test_segment_deficits_add_up_to_the_gap_of_the_two_runs():
    import gymnasium as gym

    import agents
    from uturn_env.evaluation import rollout
    from uturn_env.ocp import load_env_optimum
    from uturn_env.ocp.replay import ActionReplayDriver

    env = gym.make("uturn_env:UTurn-v0", tyre=4, layout="awd")
    best = rollout(env, ActionReplayDriver(load_env_optimum(4, "awd").actions), seed=None, options=None)
    run = rollout(env, agents.load(4, "awd"), seed=None, options=None)
    assert best.finished and run.finished
    deficits = time_loss.segment_deficits(run, best, env.unwrapped.road)
    assert len(deficits) == 3
    assert sum(deficits) == pytest.approx(run.time - best.time, abs=1e-12)
    # the first straight's deficit is the difference of the times each run reaches its end (30 m)
    first = time_loss.times_at(run.ss, run.t, (30.0,))[0] - time_loss.times_at(best.ss, best.t, (30.0,))[0]
    assert deficits[0] == pytest.approx(first)


def test_interpolate_price():
    prices = {"0.5": 1.0, "1": 2.5, "1.5": math.nan}
    assert time_loss.interpolate_price(prices, 0.25) == pytest.approx(0.5)
    assert time_loss.interpolate_price(prices, 0.75) == pytest.approx(1.75)
    assert math.isnan(time_loss.interpolate_price(prices, 1.2))


def test_no_margin_is_the_shipped_optimum_and_a_margin_costs():
    prices = time_loss.margin_price(4, "awd", (0.0, 0.5))
    assert abs(prices["0"]) < 0.05  # the un-narrowed road: the shipped optimum again
    # the narrower road's runs are a subset of the wide road's, and the optimum rides the edge: strictly slower
    assert prices["0.5"] > 0.1
    with pytest.raises(ValueError, match="margin must be"):
        time_loss.margin_price(4, "awd", (5.0,))


def test_cells_option_keeps_the_other_cells_rows(tmp_path, monkeypatch):
    import json

    prices = {f"{m:g}": 0.5 * m for m in time_loss.MARGINS}

    def row(tyre, layout, margins):
        return {"tyre": tyre, "layout": layout, "termination": "off_road", "margin_price_pct": prices}

    monkeypatch.setattr(time_loss, "cell_row", row)
    time_loss.main(["--cells", "4-awd,2-fwd", "--out", str(tmp_path)])
    time_loss.main(["--cells", "1-fwd", "--out", str(tmp_path)])
    rows = json.loads((tmp_path / "time_loss.json").read_text())
    assert [(r["tyre"], r["layout"]) for r in rows] == [(1, "fwd"), (2, "fwd"), (4, "awd")]
    assert "--cells 1-fwd,2-fwd,4-awd" in (tmp_path / "time_loss.md").read_text()
