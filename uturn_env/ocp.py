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
  the 12-cell chain went from 238 s to 94 s with the same optima (<= 0.007 %);
* results: :class:`OCPResult`, with time-domain interpolation, ``save``/``load`` and a replay driver for the env.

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
"""

from __future__ import annotations

import math
import os
import tempfile
import time as _time
from collections import OrderedDict
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from .backend import NUMPY, CasadiOps
from .dynamics import (
    ALPHA,
    BETA,
    F_F,
    F_R,
    N_F,
    N_R,
    N_STATES,
    OMEGA,
    OMEGA_F,
    OMEGA_R,
    S_F,
    S_R,
    SN,
    SS,
    STATE_NAMES,
    V,
    derivatives,
    driven_spin,
    trim_state,
)
from .episode import axle_offsets
from .params import TYRES, DriverLimits, Layout, LayoutLike, Model, Tyre, TyreLike, Vehicle, make_model
from .road import U_TURN, Road

START_SPEED = 55.0 / 3.6  # [m/s] Table 3
SUCCESS_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
TRANSCRIPTIONS = ("radau", "legendre")
FILE_FORMAT = 1  # version of the .npz layout written by OCPResult.save

#: Table 4 of the paper (MODEL.md §10): (tyre, layout) -> (manoeuvre time [s], exit speed [km/h]).
PAPER_TABLE4: dict[tuple[int, str], tuple[float, float]] = {
    (1, "awd"): (6.140, 73.0), (1, "fwd"): (6.223, 70.0), (1, "rwd"): (6.510, 67.0),
    (2, "awd"): (7.375, 67.0), (2, "fwd"): (7.601, 57.0), (2, "rwd"): (8.094, 51.0),
    (3, "awd"): (7.400, 66.0), (3, "fwd"): (7.860, 55.0), (3, "rwd"): (8.369, 49.0),
    (4, "awd"): (7.850, 59.0), (4, "fwd"): (8.572, 50.0), (4, "rwd"): (9.215, 44.0),
}

#: OCP state vector: the vehicle states other than ss (which is the independent variable), then the driver, then t.
VEHICLE_STATES = tuple(i for i in range(N_STATES) if i != SS)
OCP_NAMES = tuple(STATE_NAMES[i] for i in VEHICLE_STATES) + ("steer", "torque", "t")
N_OCP = len(OCP_NAMES)
I_STEER, I_TORQUE, I_TIME = N_OCP - 3, N_OCP - 2, N_OCP - 1
#: Names of the trajectories an OCPResult holds on its points (the 14 states, then delta and gamma_t).
TRAJECTORY_NAMES = STATE_NAMES + ("steer", "torque")


# ------------------------------------------------------------------------------------------------------- results
@dataclass(frozen=True)
class OCPResult:
    """One solved (or failed) cell. Arrays are on the solution points: mesh nodes and collocation points, in ss order.

    ``success`` is True only for IPOPT's ``Solve_Succeeded`` and ``Solved_To_Acceptable_Level`` (the acceptable
    level is IPOPT's: tolerances 1e-6 on the scaled problem over 15 iterations), so a failed solve never passes for
    an optimum; ``manoeuvre_time`` is then the last iterate's and must not be used.
    """

    tyre: int | str  # Table 1 number (1-4), or the name of a custom Tyre
    layout: str  # "fwd", "rwd", "awd", or a custom Layout's name
    manoeuvre_time: float  # [s] t at ss = L
    exit_speed: float  # [m/s] V at ss = L
    status: str  # IPOPT return_status
    success: bool
    iterations: int
    wall_time: float  # [s] NLP build + solve
    ss: np.ndarray  # [m] (P,) solution points
    t: np.ndarray  # [s] (P,) time at the points
    states: np.ndarray  # (P, 14) MODEL.md states (STATE_NAMES), SI units
    steer: np.ndarray  # [rad] (P,) delta
    torque: np.ndarray  # [m] (P,) gamma_t
    mesh: np.ndarray  # [m] (N + 1,) interval boundaries
    steer_rate: np.ndarray  # [rad/s] (N,) d(delta)/dt on each interval
    torque_rate: np.ndarray  # [m/s] (N,) d(gamma_t)/dt on each interval
    limits: DriverLimits = field(default_factory=DriverLimits)
    degree: int = 3
    transcription: str = "radau"

    def state(self, name: str) -> np.ndarray:
        """One trajectory by name: a MODEL.md state (STATE_NAMES), ``steer`` or ``torque``."""
        if name == "steer":
            return self.steer
        if name == "torque":
            return self.torque
        if name not in STATE_NAMES:
            raise ValueError(f"unknown trajectory {name!r}: allowed are {', '.join(TRAJECTORY_NAMES)}")
        return self.states[:, STATE_NAMES.index(name)]

    def at_time(self, t: Any) -> dict[str, np.ndarray]:
        """All trajectories linearly interpolated at time(s) t [s] (held at the ends), plus the rates held per
        interval. Keys: STATE_NAMES, ``steer``, ``torque``, ``steer_rate``, ``torque_rate``."""
        t = np.asarray(t, dtype=float)
        out = {name: np.interp(t, self.t, self.states[:, i]) for i, name in enumerate(STATE_NAMES)}
        out["steer"] = np.interp(t, self.t, self.steer)
        out["torque"] = np.interp(t, self.t, self.torque)
        t_mesh = np.interp(self.mesh, self.ss, self.t)
        k = np.clip(np.searchsorted(t_mesh, t, side="right") - 1, 0, len(self.steer_rate) - 1)
        out["steer_rate"], out["torque_rate"] = self.steer_rate[k], self.torque_rate[k]
        return out

    def at_ss(self, ss: Any) -> np.ndarray:
        """The 16 OCP variables (OCP_NAMES order) linearly interpolated at distance(s) ss [m]."""
        ss = np.asarray(ss, dtype=float)
        cols = [self.states[:, i] for i in VEHICLE_STATES] + [self.steer, self.torque, self.t]
        return np.stack([np.interp(ss, self.ss, c) for c in cols], axis=-1)

    def save(self, path: str | os.PathLike) -> Path:
        """Write the result to ``path`` (.npz) atomically: a temporary file in the same folder, then a rename."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {name: getattr(self, name) for name in _ARRAY_FIELDS}
        scalars = {name: np.asarray(getattr(self, name)) for name in _SCALAR_FIELDS}
        limits = np.array([getattr(self.limits, k) for k in _LIMIT_FIELDS])
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".npz.tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, format=np.asarray(FILE_FORMAT), state_names=np.asarray(STATE_NAMES),
                         limits=limits, **arrays, **scalars)  # type: ignore[arg-type]
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file the usual permissions
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.remove(tmp)
            raise
        return path


_ARRAY_FIELDS = ("ss", "t", "states", "steer", "torque", "mesh", "steer_rate", "torque_rate")
_SCALAR_FIELDS = ("tyre", "layout", "manoeuvre_time", "exit_speed", "status", "success", "iterations", "wall_time",
                  "degree", "transcription")
_LIMIT_FIELDS = ("max_steer", "max_steer_rate", "max_torque_rate", "max_torque", "min_torque")


def load(path: str | os.PathLike) -> OCPResult:
    """Read an :class:`OCPResult` written by :meth:`OCPResult.save`; ValueError on a corrupt or foreign file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no OCP result at {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            content = {k: data[k] for k in data.files}
    except Exception as err:  # zipfile.BadZipFile, EOFError, OSError, ValueError ...
        raise ValueError(f"{path} is not a readable OCP result (.npz): {err}") from err
    missing = [k for k in ("format", "state_names", "limits", *_ARRAY_FIELDS, *_SCALAR_FIELDS) if k not in content]
    if missing:
        raise ValueError(f"{path} is not an OCP result: missing {', '.join(missing)}")
    if int(content["format"]) != FILE_FORMAT:
        raise ValueError(f"{path} has file format {int(content['format'])}; this version reads format {FILE_FORMAT}")
    if tuple(str(s) for s in content["state_names"]) != STATE_NAMES:
        raise ValueError(f"{path} stores states {list(content['state_names'])}, expected {list(STATE_NAMES)}")
    n_points = content["ss"].shape[0]
    if content["states"].shape != (n_points, N_STATES) or any(content[k].shape != (n_points,)
                                                               for k in ("t", "steer", "torque")):
        raise ValueError(f"{path}: inconsistent array shapes")
    tyre_value = content["tyre"].item()
    scalars = {k: content[k].item() for k in _SCALAR_FIELDS}
    scalars["tyre"] = int(tyre_value) if isinstance(tyre_value, (int, np.integer)) else str(tyre_value)
    scalars["status"], scalars["layout"] = str(scalars["status"]), str(scalars["layout"])
    scalars["transcription"] = str(scalars["transcription"])
    scalars["success"], scalars["iterations"], scalars["degree"] = (bool(scalars["success"]),
                                                                    int(scalars["iterations"]), int(scalars["degree"]))
    limits = DriverLimits(**{k: float(v) for k, v in zip(_LIMIT_FIELDS, content["limits"])})
    arrays = {k: np.asarray(content[k], dtype=float) for k in _ARRAY_FIELDS}
    return OCPResult(limits=limits, **scalars, **arrays)  # type: ignore[arg-type]


def optimum_path(tyre: int, layout: str) -> Path:
    """Where the shipped optimum of a cell lives: ``uturn_env/data/optima/tyre{T}_{layout}.npz``."""
    return Path(str(resources.files("uturn_env"))) / "data" / "optima" / f"tyre{tyre}_{layout}.npz"


def load_optimum(tyre: int, layout: str) -> OCPResult:
    """The shipped minimum-time solution of one of the 12 cells (default limits, U-turn)."""
    if isinstance(tyre, bool) or tyre not in TYRES:
        raise ValueError(f"unknown tyre {tyre!r}: allowed are 1, 2, 3, 4")
    if not isinstance(layout, str) or layout.lower() not in ("fwd", "rwd", "awd"):
        raise ValueError(f"unknown layout {layout!r}: allowed are 'fwd', 'rwd', 'awd'")
    path = optimum_path(int(tyre), layout.lower())
    if not path.is_file():
        raise FileNotFoundError(f"no shipped optimum for tyre {tyre} {layout}: {path} is missing; "
                                "generate it with `python -m eval.solve_ocp --all`")
    return load(path)


# ------------------------------------------------------------------------------------------------------- mesh
def make_mesh(road: Road, mesh: int | float) -> np.ndarray:
    """Interval boundaries [m] with a node on every curvature jump.

    ``mesh`` is either the number of intervals (int, shared among the segments in proportion to their length, at
    least one each) or the largest interval length in metres (float).
    """
    if isinstance(mesh, bool) or not isinstance(mesh, (int, float)) or not math.isfinite(mesh) or mesh <= 0:
        raise ValueError(f"mesh must be a number of intervals (int >= {len(road.segments)}) or a spacing in m "
                         f"(float > 0), got {mesh!r}")
    lengths = [length for length, _ in road.segments]
    if isinstance(mesh, int):
        if mesh < len(lengths):
            raise ValueError(f"mesh must have at least one interval per road segment ({len(lengths)}), got {mesh}")
        counts = [max(1, round(mesh * length / road.length)) for length in lengths]
    else:
        counts = [max(1, math.ceil(length / mesh - 1e-9)) for length in lengths]
    edges = np.concatenate([[0.0], np.cumsum(lengths)])
    parts = [np.linspace(edges[i], edges[i + 1], n + 1)[:-1] for i, n in enumerate(counts)]
    return np.concatenate(parts + [[road.length]])


def collocation_coefficients(degree: int, transcription: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(tau, C, D): points in [0, 1] (tau[0] = 0), derivative matrix C[r, k] = dL_r/dtau(tau_k), end weights D."""
    import casadi as ca

    tau = np.array([0.0] + list(ca.collocation_points(degree, transcription)))
    if transcription == "radau":
        tau[-1] = 1.0
    n = degree + 1
    c_mat, d_vec = np.zeros((n, n)), np.zeros(n)
    for r in range(n):
        basis = np.poly1d([1.0])
        for k in range(n):
            if k != r:
                basis *= np.poly1d([1.0, -tau[k]]) / (tau[r] - tau[k])
        d_vec[r] = basis(1.0)
        deriv = np.polyder(basis)
        c_mat[r] = [deriv(tau[k]) for k in range(n)]
    return tau, c_mat, d_vec


# ------------------------------------------------------------------------------------------------------- scaling
def _scales(limits: DriverLimits) -> np.ndarray:
    """Typical magnitude of each OCP variable: the NLP works on x / scale, all O(1)."""
    s = np.ones(N_OCP)
    typical = {V: 20.0, BETA: 0.5, OMEGA: 1.0, OMEGA_R: 70.0, OMEGA_F: 70.0, F_R: 0.5, F_F: 0.5, S_R: 0.5, S_F: 0.5,
               N_R: 0.5, N_F: 0.5, SN: 5.0, ALPHA: 1.0}
    for j, i in enumerate(VEHICLE_STATES):
        s[j] = typical[i]
    s[I_STEER], s[I_TORQUE], s[I_TIME] = limits.max_steer, 0.3, 10.0
    return s


def _bounds(lim: DriverLimits) -> tuple[np.ndarray, np.ndarray]:
    """Simple bounds of the OCP variables (SI): the driver magnitude limits, plus generous physical boxes."""
    lo, hi = np.full(N_OCP, -np.inf), np.full(N_OCP, np.inf)
    box = {V: (1.0, 80.0), BETA: (-1.4, 1.4), OMEGA: (-5.0, 5.0), OMEGA_R: (0.0, 600.0), OMEGA_F: (0.0, 600.0),
           N_R: (0.0, 2.0), N_F: (0.0, 2.0), ALPHA: (-1.4, 1.4)}
    for j, i in enumerate(VEHICLE_STATES):
        if i in box:
            lo[j], hi[j] = box[i]
    lo[I_STEER], hi[I_STEER] = -lim.max_steer, lim.max_steer  # (30)
    lo[I_TORQUE], hi[I_TORQUE] = lim.min_torque, lim.max_torque
    lo[I_TIME] = 0.0
    return lo, hi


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


# ------------------------------------------------------------------------------------------------------- solve
#: The numbers of a cell that enter the NLP as parameters (``p`` of nlpsol), so that one built solver serves every
#: tyre, layout and vehicle: the Pacejka coefficients, the drive split kt, then every field of :class:`Vehicle`.
VEHICLE_FIELDS = tuple(f.name for f in fields(Vehicle))
PARAMETER_NAMES = ("B", "C", "D", "E", "drive_split") + VEHICLE_FIELDS
#: How many built solvers :func:`solve` keeps (least recently used dropped first); see :func:`clear_cache`.
CACHE_SIZE = 8


@dataclass(frozen=True)
class _Transcription:
    """A built NLP and what is needed to fill it for one cell: reused by every :func:`solve` with the same key."""

    solver: Any  # casadi.Function (nlpsol), parameters p = PARAMETER_NAMES values
    edges: np.ndarray  # [m] (N + 1,) mesh
    lbx: np.ndarray  # scaled simple bounds; the start block (the first N_OCP entries) is set per cell
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    scale: np.ndarray  # (N_OCP,) variable scales
    rate_scale: np.ndarray  # (2,) rate scales
    state_index: np.ndarray  # (S, N_OCP) positions in w of each state block
    state_ss: np.ndarray  # [m] (S,) ss of each state block
    keep: np.ndarray  # (P,) state blocks that are solution points (no duplicate Radau end point), sorted by ss
    u_index: np.ndarray  # (N, 2) positions in w of each interval's rates
    build_time: float  # [s]


_CACHE: OrderedDict[Any, _Transcription] = OrderedDict()


def clear_cache() -> None:
    """Forget the built solvers kept by :func:`solve`."""
    _CACHE.clear()


def cache_info() -> int:
    """How many built solvers :func:`solve` holds now."""
    return len(_CACHE)


def parameter_values(model: Model) -> np.ndarray:
    """The NLP parameter vector (PARAMETER_NAMES order) of a cell."""
    tyre, veh = model.tyre, model.vehicle
    return np.array([tyre.B, tyre.C, tyre.D, tyre.E, model.layout.drive_split]
                    + [getattr(veh, name) for name in VEHICLE_FIELDS], dtype=float)


def _symbolic_model(p: Any, limits: DriverLimits, guards: Any) -> Any:
    """A stand-in for :class:`Model` whose tyre, layout and vehicle numbers are the symbols ``p``, for
    :func:`uturn_env.dynamics.derivatives` (which only reads attributes). The Vehicle properties (weight, wheelbase,
    static loads) are evaluated on the symbols by their own definitions."""
    values = dict(zip(PARAMETER_NAMES, [p[i] for i in range(len(PARAMETER_NAMES))]))
    vehicle = SimpleNamespace(**{name: values[name] for name in VEHICLE_FIELDS})
    for name, attr in vars(Vehicle).items():
        if isinstance(attr, property) and attr.fget is not None:
            setattr(vehicle, name, attr.fget(vehicle))
    tyre = SimpleNamespace(B=values["B"], C=values["C"], D=values["D"], E=values["E"], name="parametric")
    layout = SimpleNamespace(name="parametric", drive_split=values["drive_split"])
    return SimpleNamespace(tyre=tyre, layout=layout, vehicle=vehicle, limits=limits, guards=guards)


def _build(road: Road, limits: DriverLimits, guards: Any, edges: np.ndarray, degree: int, transcription: str,
           rate_penalty: float, options: dict[str, Any], verbose: bool) -> _Transcription:
    """Transcribe the OCP (module docstring) with the cell's numbers as parameters and build the IPOPT solver."""
    import casadi as ca

    started = _time.perf_counter()
    n_int = len(edges) - 1
    widths = np.diff(edges)
    curvatures = road.curvature(0.5 * (edges[:-1] + edges[1:]), NUMPY)
    tau, c_mat, d_vec = collocation_coefficients(degree, transcription)
    scale = _scales(limits)
    rate_scale = np.array([limits.max_steer_rate, limits.max_torque_rate])
    ops = CasadiOps()

    # ---- one interval's equations on scaled variables, the cell's numbers as parameters
    params = ca.SX.sym("p", len(PARAMETER_NAMES))
    model = _symbolic_model(params, limits, guards)
    veh = model.vehicle
    xs = ca.SX.sym("x", N_OCP)
    us = ca.SX.sym("u", 2)
    ks = ca.SX.sym("K")
    x_si, u_si = xs * scale, us * rate_scale

    # ---- objective and dynamics: dx/dss = (dx/dt) / (dss/dt), from the one implementation of the equations
    x14: list[Any] = [0.0] * N_STATES
    for j, i in enumerate(VEHICLE_STATES):
        x14[i] = x_si[j]
    dxdt = derivatives(x14, (x_si[I_STEER], x_si[I_TORQUE]), model, ks, ops)
    ss_rate = dxdt[SS]  # [m/s] dss/dt
    dxdss = ca.vertcat(*[dxdt[i] for i in VEHICLE_STATES], u_si[0], u_si[1], 1.0) / ss_rate
    rhs = ca.Function("rhs", [xs, us, ks, params], [dxdss / scale])

    # ---- path constraints: power (33), rear and front axle on the road (34, 35), moving forward along the road
    spin = driven_spin(x_si[I_TORQUE], x14[OMEGA_R], x14[OMEGA_F], model, ops)
    power = x_si[I_TORQUE] * spin * veh.weight / veh.max_power
    rear, front = axle_offsets(x14, model, ops)  # the env's road-edge rule, the same expression
    path = ca.Function("path", [xs, ks, params], [ca.vertcat(power, rear, front, ss_rate)])
    path_lo = [-np.inf, -road.right_width, -road.right_width, 0.5]
    path_hi = [1.0, road.left_width, road.left_width, np.inf]

    w: list[Any] = []  # decision variables and their bounds
    w_lo: list[Any] = []
    w_hi: list[Any] = []
    state_blocks: list[int] = []
    state_ss: list[float] = []
    u_blocks: list[int] = []
    duplicates: set[int] = set()
    g: list[Any] = []
    g_lo: list[Any] = []
    g_hi: list[Any] = []
    x_lo, x_hi = _bounds(limits)
    x_lo, x_hi = x_lo / scale, x_hi / scale

    def new_state(name: str, ss_point: float, lo: np.ndarray = x_lo, hi: np.ndarray = x_hi) -> Any:
        var = ca.SX.sym(name, N_OCP)
        state_blocks.append(len(w))
        state_ss.append(ss_point)
        w.append(var)
        w_lo.append(lo)
        w_hi.append(hi)
        return var

    # ---- boundary conditions at the start (Table 3): fixed per cell through lbx = ubx (see solve)
    x_k = new_state("x0", 0.0)
    for k in range(n_int):
        u_k = ca.SX.sym(f"u{k}", 2)
        u_blocks.append(len(w))
        w.append(u_k)
        w_lo.append(-np.ones(2))  # (31, 32) rate limits
        w_hi.append(np.ones(2))
        g.append(path(x_k, curvatures[k], params))
        g_lo.append(path_lo)
        g_hi.append(path_hi)
        points = [x_k] + [new_state(f"x{k}_{r}", edges[k] + tau[r] * widths[k]) for r in range(1, degree + 1)]
        if tau[-1] == 1.0:  # Radau: the last collocation point is the next mesh node again
            duplicates.add(len(state_blocks) - 1)
        for r in range(1, degree + 1):
            slope = sum(c_mat[q, r] * points[q] for q in range(degree + 1))
            g.append(slope - widths[k] * rhs(points[r], u_k, curvatures[k], params))
            g_lo.append(np.zeros(N_OCP))
            g_hi.append(np.zeros(N_OCP))
            g.append(path(points[r], curvatures[k], params))
            g_lo.append(path_lo)
            g_hi.append(path_hi)
        x_end = sum(d_vec[q] * points[q] for q in range(degree + 1))
        if k == n_int - 1:  # ---- boundary conditions at the finish (Table 3): beta = Omega = alpha = 0
            fin_lo, fin_hi = x_lo.copy(), x_hi.copy()
            for i in (BETA, OMEGA, ALPHA):
                fin_lo[VEHICLE_STATES.index(i)] = fin_hi[VEHICLE_STATES.index(i)] = 0.0
            x_k = new_state("xN", edges[-1], fin_lo, fin_hi)
        else:
            x_k = new_state(f"x{k + 1}", edges[k + 1])
        g.append(x_k - x_end)
        g_lo.append(np.zeros(N_OCP))
        g_hi.append(np.zeros(N_OCP))
    g.append(path(x_k, curvatures[-1], params))
    g_lo.append(path_lo)
    g_hi.append(path_hi)

    objective = w[-1][I_TIME]  # t at ss = L, scaled (29)
    if rate_penalty > 0:  # optional regularisation: rate_penalty * sum over intervals of |u / u_max|^2 * width
        objective = objective + rate_penalty * sum(widths[k] * ca.sumsqr(w[i]) for k, i in enumerate(u_blocks))
    nlp = {"x": ca.vertcat(*w), "p": params, "f": objective, "g": ca.vertcat(*g)}
    solver = ca.nlpsol("uturn_ocp", "ipopt", nlp, {"expand": True, "print_time": verbose, "ipopt": options})

    offsets = np.cumsum([0] + [int(v.numel()) for v in w])
    state_index = np.array([np.arange(offsets[i], offsets[i + 1]) for i in state_blocks])
    u_index = np.array([np.arange(offsets[i], offsets[i + 1]) for i in u_blocks])
    ss_all = np.array(state_ss)
    keep = np.array([i for i in range(len(state_blocks)) if i not in duplicates])
    keep = keep[np.argsort(ss_all[keep], kind="stable")]
    build_time = _time.perf_counter() - started
    if verbose:
        print(f"NLP built in {build_time:.2f} s")
    return _Transcription(
        solver=solver, edges=edges, lbx=np.concatenate(w_lo), ubx=np.concatenate(w_hi), lbg=np.concatenate(g_lo),
        ubg=np.concatenate(g_hi), scale=scale, rate_scale=rate_scale, state_index=state_index, state_ss=ss_all,
        keep=keep, u_index=u_index, build_time=build_time)


def _transcription(road: Road, limits: DriverLimits, guards: Any, edges: np.ndarray, degree: int,
                   transcription: str, rate_penalty: float, options: dict[str, Any],
                   verbose: bool) -> _Transcription:
    """The cached build for this structure, or a new one (kept, least recently used dropped beyond CACHE_SIZE)."""
    key = (road, limits, guards, tuple(edges.tolist()), degree, transcription, rate_penalty,
           tuple(sorted((name, repr(value)) for name, value in options.items())))
    built = _CACHE.get(key)
    if built is not None:
        _CACHE.move_to_end(key)
        return built
    built = _build(road, limits, guards, edges, degree, transcription, rate_penalty, options, verbose)
    _CACHE[key] = built
    while len(_CACHE) > max(CACHE_SIZE, 1):
        _CACHE.popitem(last=False)
    return built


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
    solution = nlp.solver(x0=x0, p=parameter_values(model), lbx=lbx, ubx=ubx, lbg=nlp.lbg, ubg=nlp.ubg)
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
    )


def solve_cold(tyre: TyreLike, layout: LayoutLike, *, coarse_mesh: int | float = 30, coarse_degree: int = 2,
               **kwargs: Any) -> OCPResult:
    """Solve without a previous solution: first on a coarse mesh from :func:`friction_guess`, then on the requested
    mesh warm-started from it. ``kwargs`` go to both :func:`solve` calls (except ``mesh``/``degree``, final only).
    The returned wall_time is the sum of both solves."""
    final = {k: kwargs.pop(k) for k in ("mesh", "degree") if k in kwargs}
    kwargs.pop("warm_start", None)
    coarse = solve(tyre, layout, mesh=coarse_mesh, degree=coarse_degree, **kwargs)
    fine = solve(tyre, layout, warm_start=coarse, **final, **kwargs)
    return replace(fine, wall_time=fine.wall_time + coarse.wall_time)


def solve_warm(tyre: TyreLike, layout: LayoutLike, warm_start: OCPResult, *, coarse_mesh: int | float | None = 30,
               coarse_degree: int = 2, **kwargs: Any) -> OCPResult:
    """Solve a cell from another cell's solution: first on the coarse mesh warm-started from it (IPOPT's default
    mu_init), then on the requested mesh from that; ``coarse_mesh=None`` skips the coarse step. Measured on this
    problem: which of the two is cheaper depends on the cell and the guess (see :data:`WARM_FROM`); through the coarse
    mesh is the default. The returned wall_time is the sum of both solves."""
    final = {k: kwargs.pop(k) for k in ("mesh", "degree") if k in kwargs}
    kwargs.pop("warm_start", None)
    if coarse_mesh is None:
        return solve(tyre, layout, warm_start=warm_start, **final, **kwargs)
    coarse_options = {"mu_init": 0.1, **(kwargs.pop("ipopt_options", None) or {})}
    coarse = solve(tyre, layout, mesh=coarse_mesh, degree=coarse_degree, warm_start=warm_start,
                   ipopt_options=coarse_options, **kwargs)
    if not coarse.success:
        coarse = replace(warm_start, wall_time=coarse.wall_time)  # fall back on the neighbour itself
    fine = solve(tyre, layout, warm_start=coarse, **final, **kwargs)
    return replace(fine, wall_time=fine.wall_time + coarse.wall_time)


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


# ------------------------------------------------------------------------------------------------------- replay
@dataclass
class ReplayDriver:
    """Open-loop replay of an OCP solution in the env: ``action = ReplayDriver(result)(obs)``.

    At each control step it commands the rates that bring the env's delta and gamma_t (read from the observation)
    to the OCP's values one control period later, clipped to [-1, 1]. It counts its own steps; call ``reset()`` at
    the start of every episode.
    """

    result: OCPResult
    control_period: float = 0.05  # [s] the env's control period
    limits: DriverLimits | None = None  # the env's driver limits (the result's by default)
    step_count: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.result, OCPResult):
            raise ValueError(f"result must be an OCPResult, got {type(self.result).__name__}")
        if self.limits is None:
            self.limits = self.result.limits

    def reset(self) -> None:
        self.step_count = 0

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        lim = self.limits
        assert lim is not None
        steer = float(obs[16]) * lim.max_steer  # observation rows 16, 17: delta / delta_max, gamma_t / gamma_max
        torque = float(obs[17]) * lim.max_torque
        dt = self.control_period
        self.step_count += 1
        target = self.result.at_time(self.step_count * dt)
        action = [(float(target["steer"]) - steer) / (lim.max_steer_rate * dt),
                  (float(target["torque"]) - torque) / (lim.max_torque_rate * dt)]
        return np.clip(np.array(action, dtype=np.float32), -1.0, 1.0)


__all__ = [
    "CACHE_SIZE", "CHAIN", "PAPER_TABLE4", "PARAMETER_NAMES", "SUCCESS_STATUSES", "TRAJECTORY_NAMES", "WARM_DIRECT",
    "WARM_FROM",
    "OCPResult", "ReplayDriver", "cache_info", "clear_cache", "collocation_coefficients", "friction_guess", "load",
    "load_optimum", "make_mesh", "optimum_path", "parameter_values", "solve", "solve_all", "solve_cold",
    "solve_warm",
]
