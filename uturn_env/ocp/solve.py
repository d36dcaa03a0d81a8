"""Solve strategy: the initial guess, one solve, cold and warm solves, and the 12-cell warm-start chain."""

from __future__ import annotations

import math
import time as _time
from dataclasses import replace
from typing import Any

import numpy as np

from ..backend import NUMPY
from ..dynamics import F_F, F_R, N_F, N_R, N_STATES, OMEGA, OMEGA_F, OMEGA_R, SS, V, trim_state
from ..env import START_SPEED
from ..params import TYRES, DriverLimits, Layout, LayoutLike, Model, Tyre, TyreLike, Vehicle, make_model
from ..road import U_TURN, Road
from .result import I_STEER, I_TIME, I_TORQUE, N_OCP, SUCCESS_STATUSES, VEHICLE_STATES, OCPResult
from .transcription import TRANSCRIPTIONS, _transcription, make_mesh, parameter_values


# ------------------------------------------------------------------------------------------------------- guess
def friction_guess(model: Model, road: Road, ss: np.ndarray) -> np.ndarray:
    """A cold initial guess (OCP_NAMES order) along the centre line: corner speed sqrt(0.7 D g / K), braking at
    0.5 D g before each corner and accelerating at 0.3 D g after, steady-state cornering forces."""
    veh, grip = model.vehicle, model.tyre.D * model.vehicle.g
    ss = np.asarray(ss, dtype=float)
    speed = np.full_like(ss, START_SPEED)
    start = 0.0
    for length, k in road.segments:
        if k != 0:
            v_corner = math.sqrt(0.7 * grip / abs(k))
            before = np.sqrt(v_corner**2 + 2 * 0.5 * grip * np.maximum(start - ss, 0.0))
            after = np.sqrt(v_corner**2 + 2 * 0.3 * grip * np.maximum(ss - start - length, 0.0))
            speed = np.minimum(speed, np.where(ss < start, before, np.where(ss > start + length, after, v_corner)))
        start += length
    seg_start = 0.0
    for i, (length, _) in enumerate(road.segments):  # exit straights accelerate from the corner speed
        if i and road.segments[i - 1][1] != 0:
            mask = ss > seg_start
            v_exit = math.sqrt(0.7 * grip / abs(road.segments[i - 1][1]))
            speed[mask] = np.sqrt(v_exit**2 + 2 * 0.3 * grip * (ss[mask] - seg_start))
        seg_start += length
    curv = road.curvature(ss, NUMPY)
    lateral = speed**2 * curv / veh.g
    guess = np.zeros((ss.size, N_OCP))
    x14 = np.zeros((ss.size, N_STATES))
    x14[:, V], x14[:, OMEGA] = speed, speed * curv
    x14[:, OMEGA_R] = x14[:, OMEGA_F] = speed / veh.wheel_radius
    x14[:, F_R] = lateral * veh.cg_to_front / veh.wheelbase
    x14[:, F_F] = lateral * veh.cg_to_rear / veh.wheelbase
    x14[:, N_R], x14[:, N_F] = veh.static_load_rear, veh.static_load_front
    guess[:, : N_OCP - 3] = x14[:, VEHICLE_STATES]
    guess[:, I_STEER] = np.clip(veh.wheelbase * curv, -model.limits.max_steer, model.limits.max_steer)
    guess[:, I_TIME] = np.concatenate([[0.0], np.cumsum(np.diff(ss) * 2.0 / (speed[1:] + speed[:-1]))])
    return guess


def solve(
    tyre: TyreLike,
    layout: LayoutLike,
    *,
    road: Road | None = None,
    vehicle: Vehicle | None = None,
    limits: DriverLimits | None = None,
    mesh: int | float = 60,
    degree: int = 3,
    transcription: str = "radau",
    torque_switch_width: float = 1e-3,
    rate_penalty: float = 1e-4,
    warm_start: OCPResult | None = None,
    ipopt_options: dict[str, Any] | None = None,
    verbose: bool = False,
) -> OCPResult:
    """Minimum-time solution of one cell.

    The NLP is built once per structure (road, driver limits, mesh, degree, transcription, torque_switch_width,
    rate_penalty, IPOPT options) and kept (:data:`CACHE_SIZE` builds, :func:`clear_cache`): the tyre, the layout
    and the vehicle enter it as parameters (:data:`PARAMETER_NAMES`), so the 12 cells share one build. The
    returned ``wall_time`` counts the build only for the call that made it.

    Args:
        tyre, layout, vehicle, limits: the cell (see :func:`uturn_env.params.make_model`).
        road: the road (the U-turn by default).
        mesh: number of intervals (int) or largest interval length [m] (float); nodes always on the curvature jumps.
        degree: collocation polynomial degree (1-9); ``transcription``: "radau" or "legendre" points.
        torque_switch_width: [m] width of the smooth drive/brake switch of the torque split (eq. 28, see
            :func:`uturn_env.dynamics.rear_share`); the blend only differs from the exact switch for |gamma_t| of a
            few widths, i.e. a few 1e-3 M g r of torque while the torque changes sign.
        rate_penalty: weight of the regularisation rate_penalty * sum_k h_k |u_k / u_max|^2 added to t_f / 10 s:
            it removes the chattering of the singular arcs, which stalls IPOPT on fine meshes (without it, gravel AWD
            on 120 intervals hits the iteration limit). Its cost on the manoeuvre time, measured on gravel AWD with
            60 intervals: 7.7282 s against 7.7234 s unregularised (+0.06 %).
        warm_start: a previous result, interpolated on ss as the initial guess (any mesh, any cell).
        ipopt_options: IPOPT options overriding the defaults (names without the "ipopt." prefix).
        verbose: print IPOPT's iterations.
    """
    model = make_model(tyre, layout, vehicle, limits)
    if isinstance(torque_switch_width, bool) or not isinstance(torque_switch_width, (int, float)) or not (
            math.isfinite(torque_switch_width) and torque_switch_width >= 0):
        raise ValueError(f"torque_switch_width must be a finite number >= 0 m, got {torque_switch_width!r}")
    model = replace(model, guards=replace(model.guards, torque_switch_width=float(torque_switch_width)))
    road = road if road is not None else U_TURN
    if not isinstance(road, Road):
        raise ValueError(f"road must be a uturn_env.Road, got {road!r}")
    if isinstance(degree, bool) or not isinstance(degree, int) or not 1 <= degree <= 9:
        raise ValueError(f"degree must be an int in 1..9, got {degree!r}")
    if transcription not in TRANSCRIPTIONS:
        raise ValueError(f"unknown transcription {transcription!r}: allowed are {', '.join(TRANSCRIPTIONS)}")
    if isinstance(rate_penalty, bool) or not isinstance(rate_penalty, (int, float)) or not (
            math.isfinite(rate_penalty) and rate_penalty >= 0):
        raise ValueError(f"rate_penalty must be a finite number >= 0, got {rate_penalty!r}")
    if warm_start is not None and not isinstance(warm_start, OCPResult):
        raise ValueError(f"warm_start must be an OCPResult or None, got {type(warm_start).__name__}")
    if ipopt_options is not None and not isinstance(ipopt_options, dict):
        raise ValueError(f"ipopt_options must be a dict, got {ipopt_options!r}")
    started = _time.perf_counter()
    edges = make_mesh(road, mesh)
    options = {"tol": 1e-8, "acceptable_tol": 1e-6, "acceptable_iter": 15, "max_iter": 1000,
               "mu_strategy": "adaptive", "print_level": 5 if verbose else 0, "sb": "yes", "linear_solver": "mumps",
               "mumps_pivot_order": 5}
    if warm_start is not None:
        options["mu_init"] = 1e-3
    options.update(ipopt_options or {})
    nlp = _transcription(road, model.limits, model.guards, edges, degree, transcription, float(rate_penalty),
                         options, verbose)
    scale, rate_scale = nlp.scale, nlp.rate_scale

    # ---- the cell's start state (Table 3): trim at 55 km/h, delta = gamma_t = 0, t = 0
    start = np.zeros(N_OCP)
    start[: N_OCP - 3] = np.asarray(trim_state(START_SPEED, model))[list(VEHICLE_STATES)]
    start_scaled = start / scale
    lbx, ubx = nlp.lbx.copy(), nlp.ubx.copy()
    lbx[nlp.state_index[0]] = ubx[nlp.state_index[0]] = start_scaled

    # ---- initial guess
    ss_points = nlp.state_ss
    guess_si = warm_start.at_ss(ss_points) if warm_start is not None else friction_guess(model, road, ss_points)
    x0 = np.zeros(lbx.size)
    x0[nlp.state_index] = guess_si / scale
    mids = 0.5 * (edges[:-1] + edges[1:])
    if warm_start is not None:
        t_mid = np.interp(mids, warm_start.ss, warm_start.t)
        rates = warm_start.at_time(t_mid)
        u_guess = np.stack([rates["steer_rate"], rates["torque_rate"]], axis=1) / rate_scale
    else:
        u_guess = np.zeros((len(edges) - 1, 2))
    x0[nlp.u_index] = np.clip(u_guess, -1.0, 1.0)
    x0[nlp.state_index[0]] = start_scaled
    x0[nlp.state_index[-1]] = np.clip(x0[nlp.state_index[-1]], lbx[nlp.state_index[-1]], ubx[nlp.state_index[-1]])

    # ---- solve
    cpu_started = _time.process_time()
    solution = nlp.solver(x0=x0, p=parameter_values(model), lbx=lbx, ubx=ubx, lbg=nlp.lbg, ubg=nlp.ubg)
    solver_cpu = _time.process_time() - cpu_started
    stats = nlp.solver.stats()
    wall = _time.perf_counter() - started

    # ---- results: unscale, drop the duplicate Radau end points (equal to the next node), sort by ss
    w_opt = np.asarray(solution["x"]).ravel()
    values = w_opt[nlp.state_index[nlp.keep]] * scale
    ss_keep = nlp.state_ss[nlp.keep]
    states = np.zeros((len(ss_keep), N_STATES))
    for j, i in enumerate(VEHICLE_STATES):
        states[:, i] = values[:, j]
    states[:, SS] = ss_keep
    u_opt = w_opt[nlp.u_index] * rate_scale
    status = str(stats.get("return_status", "unknown"))
    lim = model.limits
    return OCPResult(
        tyre=_tyre_key(model.tyre), layout=model.layout.name, manoeuvre_time=float(values[-1, I_TIME]),
        exit_speed=float(values[-1, VEHICLE_STATES.index(V)]), status=status, success=status in SUCCESS_STATUSES,
        iterations=int(stats.get("iter_count", -1)), wall_time=wall, ss=ss_keep, t=values[:, I_TIME],
        states=states, steer=values[:, I_STEER], torque=values[:, I_TORQUE], mesh=edges,
        steer_rate=u_opt[:, 0], torque_rate=u_opt[:, 1], limits=lim, degree=degree, transcription=transcription,
        solver_cpu_time=solver_cpu,
        function_cpu_time=float(sum(v for k, v in stats.items() if k.startswith("t_proc_nlp_"))),
    )


def _combined(coarse: OCPResult, fine: OCPResult) -> OCPResult:
    """The final-mesh result of a two-step solve, with the time of both steps."""
    return replace(fine, wall_time=fine.wall_time + coarse.wall_time,
                   solver_cpu_time=fine.solver_cpu_time + coarse.solver_cpu_time,
                   function_cpu_time=fine.function_cpu_time + coarse.function_cpu_time)


def solve_cold(tyre: TyreLike, layout: LayoutLike, *, coarse_mesh: int | float = 30, coarse_degree: int = 2,
               **kwargs: Any) -> OCPResult:
    """Solve without a previous solution: first on a coarse mesh from :func:`friction_guess`, then on the requested
    mesh warm-started from it. ``kwargs`` go to both :func:`solve` calls (except ``mesh``/``degree``, final only).
    The returned wall_time is the sum of both solves."""
    final = {k: kwargs.pop(k) for k in ("mesh", "degree") if k in kwargs}
    kwargs.pop("warm_start", None)
    coarse = solve(tyre, layout, mesh=coarse_mesh, degree=coarse_degree, **kwargs)
    return _combined(coarse, solve(tyre, layout, warm_start=coarse, **final, **kwargs))


def solve_warm(tyre: TyreLike, layout: LayoutLike, warm_start: OCPResult, *, coarse_mesh: int | float | None = 30,
               coarse_degree: int = 2, **kwargs: Any) -> OCPResult:
    """Solve a cell from another cell's solution: first on the coarse mesh warm-started from it (IPOPT's default
    mu_init), then on the requested mesh from that; ``coarse_mesh=None`` skips the coarse step. Measured on this
    problem: which of the two is cheaper depends on the cell and the guess (see :data:`WARM_FROM`); through the coarse
    mesh is the default. ``kwargs`` (``ipopt_options`` included) go to both solves, except ``mesh``/``degree``
    (final only). The returned wall_time is the sum of both solves."""
    final = {k: kwargs.pop(k) for k in ("mesh", "degree") if k in kwargs}
    kwargs.pop("warm_start", None)
    if coarse_mesh is None:
        return solve(tyre, layout, warm_start=warm_start, **final, **kwargs)
    user_options = kwargs.pop("ipopt_options", None)
    coarse_options = {"mu_init": 0.1, **(user_options or {})}
    coarse = solve(tyre, layout, mesh=coarse_mesh, degree=coarse_degree, warm_start=warm_start,
                   ipopt_options=coarse_options, **kwargs)
    kwargs["ipopt_options"] = user_options  # the caller's options hold for the final mesh as well
    if not coarse.success:
        coarse = replace(warm_start, wall_time=coarse.wall_time, solver_cpu_time=coarse.solver_cpu_time,
                         function_cpu_time=coarse.function_cpu_time)  # fall back on the neighbour itself
    return _combined(coarse, solve(tyre, layout, warm_start=coarse, **final, **kwargs))


#: The order in which :func:`solve_all` solves the 12 cells: surfaces in order of falling grip, AWD -> FWD -> RWD.
CHAIN = tuple((tyre, layout) for tyre in (1, 2, 3, 4) for layout in ("awd", "fwd", "rwd"))
#: Which solved cell warm-starts which (a tree rooted at dry AWD, the one cold solve). Chosen by a survey of every
#: earlier-solved neighbour in the chain's own context (IPOPT iterations, MUMPS with METIS): the iteration count of a
#: warm start is erratic -- wet RWD took 350 final-mesh iterations from wet AWD, 16-218 from dry RWD depending on
#: how dry RWD itself was reached -- and two guesses lead dirt FWD into a 0.24 % worse local optimum (7.785 s: through
#: the coarse mesh from dirt AWD, and from wet FWD), so the tree below is a measured one, not a rule; the slow test
#: and ``eval.bench_ocp`` check that it still reproduces the shipped optima.
WARM_FROM: dict[tuple[int, str], tuple[int, str]] = {
    (1, "fwd"): (1, "awd"), (1, "rwd"): (1, "fwd"),
    (2, "awd"): (1, "awd"), (2, "fwd"): (1, "fwd"), (2, "rwd"): (1, "rwd"),
    (3, "awd"): (2, "awd"), (3, "fwd"): (2, "awd"), (3, "rwd"): (2, "rwd"),
    (4, "awd"): (3, "awd"), (4, "fwd"): (4, "awd"), (4, "rwd"): (4, "awd"),
}
#: Cells that :func:`solve_all` warm-starts on the final mesh directly from their parent, without the coarse step
#: of :func:`solve_warm` (measured cheaper there: wet AWD 58 final-mesh iterations, 4.4 s against 7.9 s).
WARM_DIRECT: frozenset[tuple[int, str]] = frozenset({(2, "awd")})


def solve_all(cells: Any = CHAIN, *, warm_from: dict[tuple[int, str], tuple[int, str]] | None = None,
              warm_direct: Any = None, on_result: Any = None, **kwargs: Any) -> dict[tuple[int, str], OCPResult]:
    """Solve cells in order, each warm-started (:func:`solve_warm`) from the solved cell ``warm_from`` names
    (:data:`WARM_FROM` by default; the cells of ``warm_direct``, :data:`WARM_DIRECT` by default, without the coarse
    step), or from the last cell solved when that one is not solved (yet); the first cell, and any cell whose warm
    solve fails, is solved with :func:`solve_cold` instead. ``on_result(result)`` is called after each cell;
    ``kwargs`` go to :func:`solve`. One NLP build serves all cells (see :func:`solve`)."""
    warm_from = WARM_FROM if warm_from is None else warm_from
    warm_direct = WARM_DIRECT if warm_direct is None else frozenset(warm_direct)
    results: dict[tuple[int, str], OCPResult] = {}
    previous: OCPResult | None = None
    for tyre, layout in cells:
        parent = results.get(warm_from.get((tyre, layout)))  # type: ignore[arg-type]
        guess = parent if parent is not None and parent.success else previous
        result = None
        if guess is not None:
            direct = (tyre, layout) in warm_direct and guess is parent
            skip_coarse: dict[str, Any] = {"coarse_mesh": None} if direct else {}
            result = solve_warm(tyre, layout, guess, **skip_coarse, **kwargs)
        if result is None or not result.success:
            spent = result.wall_time if result is not None else 0.0
            result = solve_cold(tyre, layout, **kwargs)
            result = replace(result, wall_time=result.wall_time + spent)
        results[(tyre, layout)] = result
        if on_result is not None:
            on_result(result)
        if result.success:
            previous = result
    return results


def _tyre_key(tyre: Tyre) -> int | str:
    for key, preset in TYRES.items():
        if preset == tyre:
            return key
    return tyre.name


def layout_name(layout: Layout | str) -> str:
    return layout.name if isinstance(layout, Layout) else str(layout)
