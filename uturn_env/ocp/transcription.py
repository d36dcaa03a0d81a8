"""Transcription of the minimum-time OCP into an NLP, and the cache of built solvers.

Direct collocation with ss as the independent variable (see :mod:`uturn_env.ocp`): mesh nodes on the curvature
jumps of the road, K evaluated once per interval at its midpoint, orthogonal collocation (Radau or Legendre) of a
chosen degree on each interval, the cell's numbers (tyre, layout, vehicle) as NLP parameters so that one build
serves every cell, and the built IPOPT solvers kept in a small LRU cache keyed by the problem's structure.
"""

from __future__ import annotations

import math
import time as _time
from collections import OrderedDict
from dataclasses import dataclass, fields
from types import SimpleNamespace
from typing import Any

import numpy as np

from ..backend import NUMPY, CasadiOps
from ..dynamics import (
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
    V,
    derivatives,
    driven_spin,
)
from ..episode import axle_offsets
from ..params import DriverLimits, Model, Vehicle
from ..road import Road
from .result import I_STEER, I_TIME, I_TORQUE, N_OCP, VEHICLE_STATES

TRANSCRIPTIONS = ("radau", "legendre")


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
