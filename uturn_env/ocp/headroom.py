"""References with actuator headroom for ``ocp-tracker``: the env optimum solved with a tighter steer-rate bound.

The shipped env optimum (:func:`~uturn_env.ocp.env_optimum.load_env_optimum`) uses the whole steer-rate range:
on the first straight of the drifting cells its steer command sits at +-1 for long stretches, so a car that starts
off it (a randomised start) has no steer rate left to get back onto it before the drift begins. A reference solved
with the steer command kept within +-``steer_limit`` (a fraction of the env's [-1, 1], the torque command's bound
unchanged; :func:`~uturn_env.ocp.env_optimum.solve_env`'s ``action_limits``) leaves the tracker the rest; the
tracker itself keeps the env's full bounds. It costs little time (gravel RWD: +0.03 % at 0.9).

The steer limit per cell is :data:`TUNED_HEADROOM` (1: the shipped env optimum itself), chosen on the tuning seeds.
The references are files ``uturn_env/ocp/references/tyre{T}_{layout}_steer{limit}.npz``
(``python -m eval.tracker --make-references`` writes them); one that is missing is solved on the spot (tens of
seconds), warm-started from the shipped env optimum, exactly as that command does.
"""

from __future__ import annotations

from pathlib import Path

from .env_optimum import EnvOptimum, load_env, load_env_optimum, solve_env

#: The steer limits :data:`TUNED_HEADROOM` is chosen from, in this order (1: no headroom).
STEER_LIMIT_GRID: tuple[float, ...] = (1.0, 0.9, 0.8, 0.7)

#: Per cell (tyre, layout): the steer limit of its tracker reference; a cell not in it uses 1 (the shipped env
#: optimum). Chosen by measurement (``python -m eval.tracker --tune-headroom``): for each cell that misses the
#: randomised-start target, the first limit of :data:`STEER_LIMIT_GRID` whose ``ocp-tracker`` (the NMPC of
#: :mod:`uturn_env.ocp.nmpc` with the cell's ``TUNED_NMPC``) finishes the most randomised starts on tuning seeds, the
#: shipped limit kept on a tie. Searched in wet and gravel RWD (where the LTV-MPC had needed it), last with the NMPC's
#: fresh solver per episode on the 60 seeds 1000-1059 (``--tune-headroom --cells 2-rwd,4-rwd --tuning-starts 60``):
#: wet RWD finishes 60/60 at every limit and keeps its 0.9, gravel RWD 42, 51, 54, 57 of 60 at 1, 0.9, 0.8, 0.7.
TUNED_HEADROOM: dict[tuple[int, str], float] = {(2, "rwd"): 0.9, (4, "rwd"): 0.7}

REFERENCE_DIR = Path(__file__).resolve().parent / "references"


def steer_limit(tyre: int, layout: str) -> float:
    """The cell's steer limit from :data:`TUNED_HEADROOM` (1 for a cell not in it)."""
    return TUNED_HEADROOM.get((tyre, layout), 1.0)


def _check_limit(limit: float) -> float:
    if isinstance(limit, bool) or not isinstance(limit, (int, float)) or not 0.1 <= limit <= 1.0:
        raise ValueError(f"steer_limit must be a number in [0.1, 1], got {limit!r}")
    return float(limit)


def reference_path(tyre: int, layout: str, limit: float) -> Path:
    """Where the reference of a cell with steer limit ``limit`` (< 1) is stored."""
    return REFERENCE_DIR / f"tyre{int(tyre)}_{layout}_steer{_check_limit(limit):g}.npz"


def solve_headroom(tyre: int, layout: str, limit: float) -> EnvOptimum:
    """The env optimum of a cell with the steer command within +-``limit``, warm-started from the shipped one;
    RuntimeError if IPOPT does not find one that finishes."""
    limit = _check_limit(limit)
    result = solve_env(tyre, layout, warm_start=load_env_optimum(tyre, layout), action_limits=(limit, 1.0))
    if not result.success:
        raise RuntimeError(f"no headroom reference for tyre {tyre} {layout} at steer limit {limit:g}: "
                           f"IPOPT {result.status}, replay finished: {result.manoeuvre_time == result.manoeuvre_time}")
    return result


def tracker_reference(tyre: int, layout: str, limit: float | None = None) -> EnvOptimum:
    """The reference ``ocp-tracker`` tracks in a cell: the shipped env optimum for steer limit 1, else the stored
    headroom reference (solved if missing). ``limit``: the cell's :func:`steer_limit` by default."""
    limit = _check_limit(steer_limit(tyre, layout) if limit is None else limit)
    if limit == 1.0:
        return load_env_optimum(tyre, layout)
    path = reference_path(tyre, layout, limit)
    return load_env(path) if path.is_file() else solve_headroom(tyre, layout, limit)


__all__ = ["REFERENCE_DIR", "STEER_LIMIT_GRID", "TUNED_HEADROOM", "reference_path", "solve_headroom", "steer_limit",
           "tracker_reference"]
