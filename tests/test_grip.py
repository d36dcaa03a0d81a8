"""The price of not knowing the grip (eval.grip) against the friction-scaling closed form."""

import math

import pytest

from eval.grip import driver_row, grip_response, scaled_optimum, to_markdown
from uturn_env import ocp


def test_scaled_optimum_within_the_friction_limited_scaling():
    # A car whose every force is friction-limited has T(k D) = T(D) / sqrt(k); power limits and the fixed start
    # speed make the real car less sensitive, so the scaled optimum lies between the nominal one and that bound.
    base = ocp.load_optimum(1, "awd").manoeuvre_time
    for k in (0.95, 1.05):
        t = scaled_optimum(1, "awd", k).manoeuvre_time
        bound = base / math.sqrt(k)
        assert min(base, bound) < t < max(base, bound), (k, t, base, bound)
    with pytest.raises(ValueError, match="friction scale"):
        scaled_optimum(1, "awd", -1.0)


def test_markdown_lists_every_scale():
    rows = [{"tyre": 1, "layout": "awd", "time": 6.0,
             "scaled": {"0.95": {"time": 6.1, "gap_pct": 1.67}, "1.05": {"time": 5.9, "gap_pct": -1.67}}}]
    text = to_markdown(rows, (0.95, 1.05))
    assert "| 1-awd | 6.000 | 6.100 | +1.67 | 5.900 | -1.67 |" in text


def test_grip_response_closed_forms():
    optima = {"0.95": 8.2, "1.05": 7.8}
    assert grip_response({"0.95": 9.2, "1.05": 8.8}, optima) == pytest.approx(1.0)  # follows the grip fully
    assert grip_response({"0.95": 9.0, "1.05": 9.0}, optima) == 0.0  # drives every car the same
    assert math.isnan(grip_response({"0.95": math.nan, "1.05": 9.0}, optima))


def test_driver_row_drives_the_scaled_cars():
    # The env optimum replayed open loop is exact on the nominal car (its recorded time) and, as the same actions on
    # a car with other grip, drives a different run there: the scaled cars are really the scaled models.
    best = ocp.load_env_optimum(1, "fwd")
    row = {"time": ocp.load_optimum(1, "fwd").manoeuvre_time,
           "scaled": {"0.95": {"time": 6.26}, "1.05": {"time": 6.02}}}
    runs = driver_row(1, "fwd", row, driver=ocp.ActionReplayDriver(best.actions))["runs"]
    assert runs["1"]["termination"] == "finished"
    assert runs["1"]["time"] == pytest.approx(best.manoeuvre_time, abs=1e-9)
    for key in ("0.95", "1.05"):
        assert (runs[key]["termination"], runs[key]["time"]) != (runs["1"]["termination"], runs["1"]["time"])
