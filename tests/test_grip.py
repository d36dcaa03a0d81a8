"""The price of not knowing the grip (eval.grip) against the friction-scaling closed form."""

import math

import pytest

from eval.grip import scaled_optimum, to_markdown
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
