"""Minimum-time U-turn as an optimal-control problem: direct collocation with CasADi and IPOPT.

The problem (MODEL.md §3-§8) is transcribed with the distance along the road ``ss`` as the independent variable,
so the free final time becomes a state ``t`` with dt/dss = 1 / (dss/dt) = (1 - sn K) / (V cos(alpha + beta)):

* variables: the 13 vehicle states other than ss, the driver states delta [rad] and gamma_t [m], and t [s], at every
  mesh node and collocation point; the controls are the steer and torque rates, constant on each mesh interval;
* objective: t at the finish line ss = L (eq. 29);
* dynamics: dx/dss = (dx/dt) / (dss/dt) with dx/dt from :func:`uturn_env.dynamics.derivatives` -- the same lines the
  env integrates; orthogonal collocation (Radau by default) of a chosen degree on each interval;
* path constraints: |delta| <= delta_max, gamma_t in [min_torque, max_torque] and the rate limits (eqs. 30-32), the
  engine power gamma_t * driven_spin * M g <= Pmax (eq. 33), both axle centres on the road (eqs. 34-35);
* boundary conditions (Table 3): the 55 km/h trim state with delta = gamma_t = 0 at ss = 0; beta = Omega = alpha = 0
  at ss = L, everything else free;
* initial guess: a friction-limited speed profile along the centre line, or a previous :class:`OCPResult`
  interpolated on ss (``warm_start``);
* solve: IPOPT with the exact Hessian of the SX-expanded problem, MUMPS with METIS ordering
  (``mumps_pivot_order`` 5). Measured on this problem (idle 2-core machine, the same 12-cell chain): METIS made
  the KKT factorisations ~40 % cheaper per iteration than MUMPS' automatic choice and, through different pivoting and
  inertia corrections, cut several warm starts from 150-250 IPOPT iterations to 20-50 (gravel RWD 132 s -> 1.3 s);
  the 12-cell chain went from 238 s to 94 s with the same optima (<= 0.007 %). Probed and not adopted: MUMPS
  without its scaling (``mumps_scaling`` 0) took gravel RWD from gravel AWD's optimum in 26 final-mesh iterations
  instead of 70 (2.0 s against 9.8 s, the other core busy), but the whole chain took 80.6 s against 75.7 s in the
  same session (more iterations in other cells) and ended 0.002 % / 0.007 % above the shipped optima of dry and
  gravel FWD; SPRAL (``linear_solver`` "spral", no GPU, no scaling) took the same 26 iterations at about twice
  MUMPS' cost per factorisation; a primal-dual warm start on the final mesh (the parent cell's multipliers too,
  ``warm_start_init_point``, mu_init 1e-6) against the primal one, six parent -> cell pairs: fewer iterations in
  three (gravel AWD from dirt AWD 27 / 35, dry FWD from dry AWD 30 / 51, dirt RWD from wet RWD 33 / 52), more in
  two (gravel RWD from gravel AWD 40 / 33, dry RWD from dry FWD 167 / 90), and the iteration limit for gravel FWD
  from gravel AWD (56 primal);
* results: :class:`OCPResult`, with time-domain interpolation, ``save``/``load``; :class:`ReplayDriver` replays
  one open loop through the env.

Mesh nodes sit on the curvature jumps of the road (``road.breakpoints``) and K is evaluated once per interval at its
midpoint, so the collocation polynomials never see the discontinuity.

The shipped optimum of gravel / all-wheel drive, 1.6 % faster than the paper's 7.850 s (Table 4):

>>> best = load_optimum(4, "awd")
>>> best.success, best.status, round(best.manoeuvre_time, 3), round(best.exit_speed * 3.6, 1)
(True, 'Solve_Succeeded', 7.728, 59.2)
>>> round(100 * (best.manoeuvre_time / 7.850 - 1), 1)
-1.6

``solve(4, "awd", mesh=20, degree=2)`` re-solves the same cell on a coarse mesh,
``solve(4, "awd", warm_start=best)`` on the default mesh.

Modules: :mod:`~uturn_env.ocp.result` (the result and its file format, the shipped optima),
:mod:`~uturn_env.ocp.transcription` (the NLP and the cache of built solvers), :mod:`~uturn_env.ocp.solve`
(initial guess, cold / warm solves, the 12-cell chain), :mod:`~uturn_env.ocp.replay` (the open-loop replay drivers),
:mod:`~uturn_env.ocp.env_optimum` (the env's own optimum: env actions optimised through the env's step,
:func:`load_env_optimum`), :mod:`~uturn_env.ocp.nmpc` (``ocp-tracker``, a nonlinear MPC around it), its linear
predecessors :mod:`~uturn_env.ocp.mpc` (an LTV-MPC) and :mod:`~uturn_env.ocp.tracker` (a TV-LQR), and
:mod:`~uturn_env.ocp.headroom` (their references).
"""

from __future__ import annotations

from ..env import START_SPEED
from ..paper import TABLE4 as PAPER_TABLE4
from ..params import DriverLimits
from .env_optimum import (
    ROAD_MARGIN,
    EnvOptimum,
    env_optimum_path,
    load_env,
    load_env_optimum,
    solve_env,
)
from .replay import ActionReplayDriver, ReplayDriver
from .result import (
    FILE_FORMAT,
    I_STEER,
    I_TIME,
    I_TORQUE,
    N_OCP,
    OCP_NAMES,
    SUCCESS_STATUSES,
    TRAJECTORY_NAMES,
    VEHICLE_STATES,
    OCPResult,
    load,
    load_optimum,
    optimum_path,
)
from .solve import (
    CHAIN,
    WARM_DIRECT,
    WARM_FROM,
    friction_guess,
    layout_name,
    solve,
    solve_all,
    solve_cold,
    solve_warm,
)
from .transcription import (
    CACHE_SIZE,
    PARAMETER_NAMES,
    TRANSCRIPTIONS,
    VEHICLE_FIELDS,
    _symbolic_model,
    cache_info,
    clear_cache,
    collocation_coefficients,
    make_mesh,
    parameter_values,
)

__all__ = [
    "CACHE_SIZE", "CHAIN", "FILE_FORMAT", "I_STEER", "I_TIME", "I_TORQUE", "N_OCP", "OCP_NAMES", "PAPER_TABLE4",
    "PARAMETER_NAMES", "START_SPEED", "SUCCESS_STATUSES", "TRAJECTORY_NAMES", "TRANSCRIPTIONS", "VEHICLE_FIELDS",
    "VEHICLE_STATES", "WARM_DIRECT", "WARM_FROM",
    "ROAD_MARGIN", "ActionReplayDriver", "EnvOptimum", "env_optimum_path", "load_env", "load_env_optimum",
    "solve_env",
    "DriverLimits", "OCPResult", "ReplayDriver", "_symbolic_model", "cache_info", "clear_cache",
    "collocation_coefficients", "friction_guess", "layout_name", "load", "load_optimum", "make_mesh",
    "optimum_path", "parameter_values", "solve", "solve_all", "solve_cold", "solve_warm",
]
