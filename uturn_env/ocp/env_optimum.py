"""The env's own optimum: the fastest sequence of env actions, found through the env's discrete control step.

The OCP (:mod:`uturn_env.ocp.solve`) is a continuous-time problem: the steer and torque rates change on its mesh,
the drive/brake switch of the torque split is a 1e-3 m tanh blend and a small penalty on the rates regularises it.
The env holds an action for a whole control period (0.05 s), switches the torque split exactly and caps the torque
by the engine power inside and after each step. Replayed open loop, the OCP optimum drifts a few cm and, riding the
road edge, leaves the road in most cells. This module optimises the env's actions themselves:

* variables: one action a_k in [-1, 1]^2 per control period and the simulator state z_k (the 14 states, steer,
  torque) at every control-step end (multiple shooting), k = 0..N;
* dynamics: z_{k+1} = F(z_k, a_k), where F is the env's control step built from the same CasADi expressions that
  :mod:`uturn_env.simulate` compiles to C (:func:`uturn_env.simulate._symbolic_functions`: the driver rates,
  ``substeps`` RK4 substeps with the power-limited torque and the brake lock, the torque cap after the step) -- not
  a re-implementation. Two of its pieces are clips, the driver's steer limit and the engine power cap (inside the
  integrator and after the step); at a solution they sit exactly on their kinks (full lock, full power), which
  makes IPOPT cycle. So the NLP uses the same functions generated with those two clips out of reach (F_smooth of
  :func:`env_step_functions`) and imposes instead that the steer command stays within +-delta_max and that the
  torque is at or under the power cap at every RK4 stage point: where these hold, F_smooth equals F (the clips
  do not act), and the replay in the env is the NLP's trajectory. The cap binds on the full-power straights; a
  torque that follows it from below loses to the env's "push against the cap" only the curvature of the cap
  within one step (second order);
* objective: the env's manoeuvre time (N - 1) dt + dt (L - ss_{N-1}) / (ss_N - ss_{N-1}) (the finish is
  interpolated in the last step exactly as the env does), with ss_{N-1} < L <= ss_N; N is adjusted until neither
  bound is active;
* road edges (eqs. 34-35) as the env checks them, at every control-step end, but :data:`ROAD_MARGIN` inside them,
  so that the replay is not on a knife's edge (any last-digit difference between the C library and CasADi's
  evaluation, or another compiler, would otherwise decide whether the car finishes);
* boundary conditions: the env's nominal start (Table 3), and, by default, Table 3's finish beta = Omega = alpha = 0
  at the interpolated exit, so that the problem is the OCP's, in the env's time steps;
* initial guess: the cell's OCP optimum, sampled at the control periods (states) and differenced (actions).

The result is replayed through ``gym.make("uturn_env:UTurn-v0", tyre=T, layout=L)``, and the replay's own
``manoeuvre_time`` is what :class:`EnvOptimum` records; the shipped files are ``uturn_env/data/env_optima/``
(``python -m eval.solve_ocp --env``), loaded by :func:`load_env_optimum`.
"""

from __future__ import annotations

import math
import os
import time as _time
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..dynamics import ALPHA, BETA, N_SIM, OMEGA, OMEGA_F, OMEGA_R, SS, STATE_NAMES, STEER, TORQUE, V
from ..env import UTurnEnv
from ..files import atomic_path, read_npz
from ..params import TYRES, Tyre
from .result import SUCCESS_STATUSES, OCPResult, load_optimum

#: [m] how far inside the road edges the env optimum keeps both axle centres at every control-step end.
ROAD_MARGIN = 0.01
ENV_FILE_FORMAT = 1  # version of the .npz layout written by EnvOptimum.save
#: [m] the finish line is crossed in the last step: ss_{N-1} <= L - FINISH_GAP and ss_N >= L + FINISH_GAP.
FINISH_GAP = 1e-4
#: Typical magnitudes of the simulator state (14 states, steer, torque): the NLP works on z / scale.
Z_SCALE = np.array([20.0, 0.5, 1.0, 70.0, 70.0, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 100.0, 5.0, 1.0, 0.5, 0.3])


@dataclass(frozen=True)
class EnvOptimum:
    """The env actions of one cell and their replay in the env (``states`` and the times are the replay's)."""

    tyre: int | str
    layout: str
    actions: np.ndarray  # (n, 2) env actions in [-1, 1], one per control period
    states: np.ndarray  # (n + 1, 16) the env's simulator state along the replay (14 states, steer, torque)
    manoeuvre_time: float  # [s] the replay's info["manoeuvre_time"]
    exit_speed: float  # [m/s] the replay's info["exit_speed"]
    nlp_time: float  # [s] the NLP's own value of the manoeuvre time (the same steps, evaluated by CasADi)
    ocp_time: float  # [s] the OCP optimum of the cell (the warm start), for the comparison
    margin: float  # [m] ROAD_MARGIN used
    friction_scale: float  # tyre D of the car solved for, relative to the cell's (1: the cell itself)
    exit_conditions: bool  # Table 3's beta = Omega = alpha = 0 imposed at the exit
    control_period: float  # [s]
    substeps: int
    status: str  # IPOPT return_status
    success: bool
    iterations: int
    wall_time: float  # [s] builds + solves (all the N tried)

    @property
    def t(self) -> np.ndarray:
        """[s] time of each row of ``states``."""
        return np.arange(len(self.states)) * self.control_period

    @property
    def edge_distance(self) -> float:
        """[m] the smallest distance of an axle centre to a road edge over the control-step ends before the
        finish (the env's road-edge rule, :func:`uturn_env.episode.edge_distance`, on the env's U-turn)."""
        from ..episode import edge_distance

        env = UTurnEnv(int(self.tyre), self.layout)
        return float(np.min(edge_distance(list(self.states[:-1].T), env.model, env.road, _numpy_ops())))

    def save(self, path: str | os.PathLike) -> Path:
        """Write to ``path`` (.npz) atomically (a temporary file in the same folder, then a rename)."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        values = {name: np.asarray(getattr(self, name)) for name in _FIELDS}
        with atomic_path(path) as tmp:
            np.savez(tmp, format=np.asarray(ENV_FILE_FORMAT), **values)  # type: ignore[arg-type]
        return path


_FIELDS = ("tyre", "layout", "actions", "states", "manoeuvre_time", "exit_speed", "nlp_time", "ocp_time", "margin",
           "friction_scale",
           "exit_conditions", "control_period", "substeps", "status", "success", "iterations", "wall_time")


def _numpy_ops() -> Any:
    from ..backend import NUMPY

    return NUMPY


def load_env(path: str | os.PathLike) -> EnvOptimum:
    """Read an :class:`EnvOptimum` written by :meth:`EnvOptimum.save`; ValueError on a corrupt or foreign file."""
    path = Path(path)
    content = read_npz(path, "env optimum")
    missing = [k for k in ("format", *_FIELDS) if k not in content]
    if missing:
        raise ValueError(f"{path} is not an env optimum: missing {', '.join(missing)}")
    if int(content["format"]) != ENV_FILE_FORMAT:
        raise ValueError(f"{path} has file format {int(content['format'])}; this version reads {ENV_FILE_FORMAT}")
    actions, states = np.asarray(content["actions"], float), np.asarray(content["states"], float)
    if actions.ndim != 2 or actions.shape[1] != 2 or states.shape != (len(actions) + 1, N_SIM):
        raise ValueError(f"{path}: inconsistent array shapes")
    tyre = content["tyre"].item()
    return EnvOptimum(
        tyre=int(tyre) if isinstance(tyre, (int, np.integer)) else str(tyre), layout=str(content["layout"]),
        actions=actions, states=states, manoeuvre_time=float(content["manoeuvre_time"]),
        exit_speed=float(content["exit_speed"]), nlp_time=float(content["nlp_time"]),
        ocp_time=float(content["ocp_time"]), margin=float(content["margin"]),
        friction_scale=float(content["friction_scale"]),
        exit_conditions=bool(content["exit_conditions"]), control_period=float(content["control_period"]),
        substeps=int(content["substeps"]), status=str(content["status"]), success=bool(content["success"]),
        iterations=int(content["iterations"]), wall_time=float(content["wall_time"]))


def env_optimum_path(tyre: int, layout: str) -> Path:
    """Where the shipped env optimum of a cell lives: ``uturn_env/data/env_optima/tyre{T}_{layout}.npz``."""
    return Path(str(resources.files("uturn_env"))) / "data" / "env_optima" / f"tyre{tyre}_{layout}.npz"


def load_env_optimum(tyre: int, layout: str) -> EnvOptimum:
    """The shipped env optimum of one of the 12 cells (default env: limits, 0.05 s, 5 substeps)."""
    load_optimum(tyre, layout)  # the same argument checks (and the OCP optimum must be shipped too)
    path = env_optimum_path(int(tyre), layout.lower())
    if not path.is_file():
        raise FileNotFoundError(f"no shipped env optimum for tyre {tyre} {layout}: {path} is missing; "
                                "generate it with `python -m eval.solve_ocp --env`")
    return load_env(path)


# ------------------------------------------------------------------------------------------------------- the step
class _StagedRoad:
    """Stands in for the road inside :func:`uturn_env.simulate.rk4_substep`: the k-th curvature asked for is the
    k-th of ``curvatures`` (the segment each RK4 stage point is held in), whatever its ss."""

    def __init__(self, curvatures: Any) -> None:
        self._next = iter(curvatures)

    def curvature(self, ss: Any, ops: Any) -> Any:
        return next(self._next)


def stage_count(env: UTurnEnv) -> int:
    """RK4 stage points per control step (4 per substep)."""
    return 4 * env.integrator.substeps


def env_step_functions(env: UTurnEnv) -> tuple[Any, Any]:
    """(F, F_held) for the env's control step; z: the 16 simulator states, a: the action.

    * F(z, a) -> z_next: the env's control step, composed of the same CasADi functions the C library is generated
      from (:func:`uturn_env.simulate._symbolic_functions`: driver rates, ``substeps`` RK4 substeps, step outcome);
    * F_held(z, a, K, kt, lock) -> (z_next, over_cap, stage_ss, stage_torque, unlocked): the same step, with the
      five switches that make F non-smooth held fixed: at each of its ``stage_count`` RK4 stage points the road
      curvature is the given K (a step function of ss in the env) and the torque split the given kt (the env
      switches between the layout's drive split and the brake split on the sign of gamma_t, eq. 28); after each
      substep each wheel is locked at omega = 0 or not as ``lock`` (2 per substep: rear, front) says (the env's
      brake lock, a projection); the driver's steer clip and the engine power cap are out of reach (delta_max
      1.5 rad, 1e15 W). The stage derivatives are :func:`uturn_env.simulate.augmented_derivatives` (the env's
      own), combined as in :func:`uturn_env.simulate.rk4_substep`; the driver rates and the end of the step are
      :func:`uturn_env.episode.control_rates` and :func:`uturn_env.episode.control_outcome`. ``over_cap`` is the
      torque minus the real power cap (eq. 33), ``stage_ss`` and ``stage_torque`` the ss and gamma_t at every
      stage point, ``unlocked`` the wheel spins after each substep before the lock. Where each stage point lies
      in the segment of its K, its gamma_t has the sign of its kt (>= 0 for the drive split, <= 0 for the brake
      split), a locked wheel's ``unlocked`` spin is <= 0 while braking and a free one's >= 0, the steer command is
      within +-delta_max and ``over_cap`` <= 0, F_held equals F.
    """
    import casadi as ca

    from ..backend import CasadiOps
    from ..episode import control_outcome, control_rates, power_cap
    from ..simulate import _symbolic_functions, augmented_derivatives
    from .transcription import PARAMETER_NAMES, _symbolic_model, parameter_values

    integrator, model = env.integrator, env.model
    z, a = ca.SX.sym("z", N_SIM), ca.SX.sym("a", 2)
    pre, sub, post = _symbolic_functions(model, env.road, integrator.dt, integrator.h)
    rates = pre(z, a)
    x = z
    for _ in range(integrator.substeps):
        x = sub(x, rates)
    step = ca.Function("env_step", [z, a], [post(z, x)[0]])

    n_stage = stage_count(env)
    curvatures, splits = ca.SX.sym("K", n_stage), ca.SX.sym("kt", n_stage)
    held_limits = replace(model.limits, max_steer=1.5)
    numbers = dict(zip(PARAMETER_NAMES, parameter_values(model)))
    numbers["max_power"] = 1e15

    def held_model(kt: Any) -> Any:
        values = {**numbers, "drive_split": kt, "brake_split": kt}
        return _symbolic_model([values[name] for name in PARAMETER_NAMES], held_limits, model.guards)

    ops = CasadiOps()
    zl = [z[i] for i in range(N_SIM)]
    rl = control_rates(zl, [a[0], a[1]], held_model(0.5), integrator.dt, ops)
    h = integrator.h
    locks = ca.SX.sym("lock", 2 * integrator.substeps)
    xl, over_cap, stage_ss, stage_torque, unlocked = zl, [], [], [], []
    for j in range(integrator.substeps):
        stage, slopes = xl, []
        for i, c in enumerate((0.5, 0.5, 1.0, 0.0)):
            index = 4 * j + i
            over_cap.append(stage[TORQUE] - power_cap(stage, model, ops))
            stage_ss.append(stage[SS])
            stage_torque.append(stage[TORQUE])
            road = _StagedRoad([curvatures[index]])
            k = augmented_derivatives(stage, rl, held_model(splits[index]), road, ops)  # type: ignore[arg-type]
            slopes.append(k)
            stage = [xi + c * h * ki for xi, ki in zip(xl, k)]
        xl = [xi + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4) for xi, k1, k2, k3, k4 in zip(xl, *slopes)]
        for w, i in enumerate((OMEGA_R, OMEGA_F)):  # the brake lock of rk4_substep, held: a locked wheel stays at 0
            unlocked.append(xl[i])
            xl[i] = (1.0 - locks[2 * j + w]) * xl[i]
    z_end = control_outcome(zl, xl, held_model(0.5), env.road, ops)[0]
    step_held = ca.Function("env_step_held", [z, a, curvatures, splits, locks],
                            [ca.vertcat(*z_end), ca.vertcat(*over_cap), ca.vertcat(*stage_ss),
                             ca.vertcat(*stage_torque), ca.vertcat(*unlocked)])
    return step, step_held


def replay(tyre: int | str | Tyre, layout: str, actions: np.ndarray) -> dict[str, Any]:
    """Drive ``actions`` open loop through ``gym.make("uturn_env:UTurn-v0", tyre=tyre, layout=layout)`` from
    ``reset()``: termination, manoeuvre time and exit speed (NaN unless finished), steps, the simulator states."""
    import gymnasium as gym

    env = gym.make("uturn_env:UTurn-v0", tyre=tyre, layout=layout)
    env.reset()
    states = [env.unwrapped.sim_state]  # type: ignore[attr-defined]
    info: dict[str, Any] = {"termination": "running"}
    for action in np.asarray(actions, dtype=np.float64):
        _, _, terminated, truncated, info = env.step(action)
        states.append(env.unwrapped.sim_state)  # type: ignore[attr-defined]
        if terminated or truncated:
            break
    env.close()
    finished = info["termination"] == "finished"
    return {"termination": info["termination"], "steps": len(states) - 1, "states": np.array(states),
            "manoeuvre_time": float(info["manoeuvre_time"]) if finished else math.nan,
            "exit_speed": float(info["exit_speed"]) if finished else math.nan}


# ------------------------------------------------------------------------------------------------------- the NLP
@dataclass(frozen=True)
class _EnvNLP:
    solver: Any
    n_steps: int
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    stage_block: int  # where the stage-point bounds start in g


def _build(env: UTurnEnv, n_steps: int, margin: float, exit_conditions: bool, options: dict[str, Any],
           verbose: bool, action_limits: tuple[float, float] = (1.0, 1.0)) -> _EnvNLP:
    import casadi as ca

    from ..backend import CasadiOps
    from ..episode import axle_offsets

    model, road, dt = env.model, env.road, env.control_period
    lim = model.limits
    n = n_steps
    _, step = env_step_functions(env)
    n_stage = stage_count(env)
    zs, za = ca.SX.sym("z", N_SIM), ca.SX.sym("a", 2)
    rear, front = axle_offsets([zs[i] for i in range(N_SIM)], model, CasadiOps())
    edges = ca.Function("edges", [zs], [ca.vertcat(rear, front)])
    steer_next = ca.Function("steer_next", [zs, za], [zs[STEER] + za[0] * lim.max_steer_rate * dt])

    z_scaled = ca.MX.sym("Z", N_SIM, n + 1)
    act = ca.MX.sym("A", 2, n)
    curvatures = ca.MX.sym("K", n_stage, n)  # parameters: the curvature and the torque split held at each stage
    splits = ca.MX.sym("kt", n_stage, n)
    n_lock = 2 * env.integrator.substeps
    locks = ca.MX.sym("lock", n_lock, n)
    scale = ca.DM(Z_SCALE)
    z_si = ca.diag(scale) @ z_scaled
    z_next, over_cap, stage_ss, stage_torque, unlocked = step.map(n)(z_si[:, :n], act, curvatures, splits, locks)
    defects = (z_next - z_si[:, 1:]) / ca.repmat(scale, 1, n)
    offsets = edges.map(n)(z_si[:, 1:])
    steer_end = steer_next.map(n)(z_si[:, :n], act)
    ss_before, ss_after = z_si[SS, n - 1], z_si[SS, n]
    frac = (road.length - ss_before) / (ss_after - ss_before)
    manoeuvre_time = dt * (n - 1) + dt * frac
    g = [ca.vec(defects), ca.vec(over_cap) / 0.3, ca.vec(offsets), ca.vec(steer_end), ss_before, ss_after,
         ca.vec(stage_ss) / 100.0, ca.vec(stage_torque) / 0.3, ca.vec(unlocked) / 70.0]
    half = road.left_width - margin, road.right_width - margin
    # the bounds of the held modes (ss in the held segment and gamma_t of the held sign at the stage points, the
    # wheel spin before the lock: the blocks after the finish) are set per solve
    held_size = (2 * n_stage + n_lock) * n
    lbg: list[Any] = [np.zeros(N_SIM * n), np.full(n_stage * n, -np.inf), np.tile([-half[1], -half[1]], n),
                      np.full(n, -lim.max_steer), [-np.inf, road.length + FINISH_GAP], np.full(held_size, -np.inf)]
    ubg: list[Any] = [np.zeros(N_SIM * n), np.zeros(n_stage * n), np.tile([half[0], half[0]], n),
                      np.full(n, lim.max_steer), [road.length - FINISH_GAP, np.inf], np.full(held_size, np.inf)]
    stage_block = sum(len(b) for b in lbg[:-1])
    if exit_conditions:  # Table 3 at the finish, at the exit the env interpolates
        exit_state = z_si[:, n - 1] + frac * (z_si[:, n] - z_si[:, n - 1])
        g.append(ca.vertcat(exit_state[BETA], exit_state[OMEGA], exit_state[ALPHA]))
        lbg.append(np.zeros(3))
        ubg.append(np.zeros(3))
    nlp = {"x": ca.vertcat(ca.vec(z_scaled), ca.vec(act)),
           "p": ca.vertcat(ca.vec(curvatures), ca.vec(splits), ca.vec(locks)),
           "f": manoeuvre_time / 10.0, "g": ca.vertcat(*g)}
    solver = ca.nlpsol("uturn_env_optimum", "ipopt", nlp, {"print_time": verbose, "ipopt": options})
    start = np.asarray(env.reset()[1]["state"].tolist() + [0.0, 0.0]) / Z_SCALE  # reset() without options: Table 3
    lbz, ubz = np.full((n + 1, N_SIM), -np.inf), np.full((n + 1, N_SIM), np.inf)
    lbz[0] = ubz[0] = start
    bound = np.tile(np.asarray(action_limits, dtype=float), n)
    lbx = np.concatenate([lbz.ravel(), -bound])
    ubx = np.concatenate([ubz.ravel(), bound])
    return _EnvNLP(solver=solver, n_steps=n, lbx=lbx, ubx=ubx, lbg=np.concatenate(lbg), ubg=np.concatenate(ubg),
                   stage_block=stage_block)


#: [m] a stage point held in a segment stays this far inside it (the env's curvature is a step at the jump).
SEGMENT_GAP = 1e-6


def stage_modes(env: UTurnEnv, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(segment, driving) at every RK4 stage point (arrays (N, stage_count)) of a run given by its step-end states
    and actions: the road segment each stage point is in (its ss linearly interpolated in time between the step
    ends) and whether its gamma_t is > 0 (the torque moves linearly in a step: the rate is held)."""
    n_sub, dt = env.integrator.substeps, env.control_period
    offsets = np.concatenate([(j + np.array([0.0, 0.5, 0.5, 1.0])) / n_sub for j in range(n_sub)])
    ss = states[:-1, SS, None] + offsets[None, :] * (states[1:, SS] - states[:-1, SS])[:, None]
    segment = np.searchsorted(np.asarray(env.road.breakpoints), ss, side="right")
    torque = states[:-1, TORQUE, None] + offsets[None, :] * dt * actions[:, 1:2] * env.model.limits.max_torque_rate
    return segment, torque > 0


def wheel_locks(env: UTurnEnv, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """(N, 2 substeps) whether the env's brake lock holds the rear / front wheel at omega = 0 after each substep,
    stepping the env's own substep from every step-start state of the run."""
    from ..simulate import _symbolic_functions

    integrator = env.integrator
    pre, sub, _ = _symbolic_functions(env.model, env.road, integrator.dt, integrator.h)
    n = len(actions)
    x = states[:n].T
    rates = pre.map(n)(x, actions.T)
    out = np.zeros((n, 2 * integrator.substeps), dtype=bool)
    for j in range(integrator.substeps):
        nxt = np.asarray(sub.map(n)(x, rates))
        for w, i in enumerate((OMEGA_R, OMEGA_F)):
            out[:, 2 * j + w] = (nxt[TORQUE] < 0) & (np.asarray(x)[i] >= 0) & (nxt[i] == 0.0)
        x = nxt
    return out


def run_modes(env: UTurnEnv, states: np.ndarray, actions: np.ndarray,
              step_held: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The held modes of an env run (its step-end states and actions), as F_held's parameters: (curvature K,
    torque split kt, lock) per step, arrays (N, stage_count), (N, stage_count), (N, 2 substeps). The segments come
    from F_held's own stage ss (iterated from the interpolated ones to a fixed point), so that
    F_held(states[k], actions[k], ...) equals the env's step wherever the run is an env run."""
    if step_held is None:
        step_held = env_step_functions(env)[1]
    road, model = env.road, env.model
    segment, driving, locks = _modes(env, states, actions)
    curvatures = np.array([k for _, k in road.segments])
    split = np.where(driving, model.layout.drive_split, model.vehicle.brake_split)
    n = len(actions)
    for _ in range(10):  # to a fixed point: the segments F_held's own stage points lie in
        stage_ss = np.asarray(step_held.map(n)(states[:n].T, actions.T, curvatures[segment].T, split.T,
                                               locks.T.astype(float))[2]).T
        again = np.searchsorted(np.asarray(road.breakpoints), stage_ss, side="right")
        if np.array_equal(again, segment):
            break
        segment = again
    return curvatures[segment], split, locks.astype(float)


def _modes(env: UTurnEnv, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    segment, driving = stage_modes(env, states, actions)
    return segment, driving, wheel_locks(env, states, actions)


def _held_modes(env: UTurnEnv, nlp: _EnvNLP, segment: np.ndarray, driving: np.ndarray,
                locks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(parameters K, kt and lock, lbg, ubg) holding every stage point in its segment and its torque sign, and
    every wheel locked or free after every substep."""
    road, model = env.road, env.model
    jumps = np.concatenate([[-np.inf], np.asarray(road.breakpoints), [np.inf]])
    lo, hi = jumps[segment] + SEGMENT_GAP, jumps[segment + 1] - SEGMENT_GAP
    curvature = np.array([k for _, k in road.segments])[segment]
    split = np.where(driving, model.layout.drive_split, model.vehicle.brake_split)
    lbg, ubg = nlp.lbg.copy(), nlp.ubg.copy()
    size = segment.size
    ss_block = slice(nlp.stage_block, nlp.stage_block + size)
    torque_block = slice(nlp.stage_block + size, nlp.stage_block + 2 * size)
    lock_block = slice(nlp.stage_block + 2 * size, nlp.stage_block + 2 * size + locks.size)
    lbg[ss_block], ubg[ss_block] = lo.ravel() / 100.0, hi.ravel() / 100.0
    lbg[torque_block] = np.where(driving, 0.0, -np.inf).ravel()
    ubg[torque_block] = np.where(driving, np.inf, 0.0).ravel()
    # the env locks a wheel only while gamma_t < 0 at the substep's end (its 4th stage point): keep it so there
    n, n_sub = locks.shape[0], locks.shape[1] // 2
    end_torque = ubg[torque_block].reshape(driving.shape)
    locked = locks.reshape(n, n_sub, 2).any(axis=2)
    end_torque[:, 3::4] = np.where(locked, -1e-6 / 0.3, end_torque[:, 3::4])
    ubg[torque_block] = end_torque.ravel()
    lbg[lock_block] = np.where(locks, -np.inf, 0.0).ravel()
    ubg[lock_block] = np.where(locks, 0.0, np.inf).ravel()
    return np.concatenate([curvature.ravel(), split.ravel(), locks.astype(float).ravel()]), lbg, ubg


def _guess(env: UTurnEnv, n_steps: int, warm_start: OCPResult | EnvOptimum,
           sampled: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(states (n + 1, 16), actions (n, 2)) for the NLP.

    From an OCP optimum: its open-loop replay in the env (:class:`~uturn_env.ocp.replay.ReplayDriver`) on a road
    2 m wider, so that the guess obeys the env's step exactly and only misses the road edges by the replay's drift
    of a few cm; with ``sampled``, the OCP's states sampled every control period and its steer and torque
    differenced (closer to the edges, but off the env's dynamics by the hold). From an env optimum: its own states
    and actions. Cut to n steps, or extended by holding the last action, straight on.
    """
    dt, lim, length = env.control_period, env.model.limits, env.road.length
    if isinstance(warm_start, EnvOptimum):
        states, actions = warm_start.states.copy(), warm_start.actions.copy()
    elif sampled:
        t = np.arange(n_steps + 1) * dt
        values = warm_start.at_time(t)
        states = np.stack([values[name] for name in STATE_NAMES] + [values["steer"], values["torque"]], axis=1)
        after = t > warm_start.manoeuvre_time
        states[after, SS] = length + (t[after] - warm_start.manoeuvre_time) * values["V"][after]
        actions = np.clip(np.stack([np.diff(states[:, STEER]) / (lim.max_steer_rate * dt),
                                    np.diff(states[:, TORQUE]) / (lim.max_torque_rate * dt)], axis=1), -1.0, 1.0)
    else:
        from .replay import ReplayDriver

        road = env.road
        wide = replace(road, left_width=road.left_width + 1.0, right_width=road.right_width + 1.0)
        sim = UTurnEnv(env.model.tyre, env.model.layout, vehicle=env.model.vehicle, road=wide, limits=lim,
                       control_period=dt, substeps=env.integrator.substeps)
        driver = ReplayDriver(warm_start, control_period=dt, limits=lim)
        obs, _ = sim.reset()
        rows, acts = [sim.sim_state], []
        for _ in range(n_steps):
            action = driver(obs)
            obs, _, terminated, _, _ = sim.step(action)
            rows.append(sim.sim_state)
            acts.append(np.asarray(action, dtype=float))
            if terminated:
                break
        states, actions = np.array(rows), np.array(acts)
    while len(actions) < n_steps:  # extend: one more step of the last action, straight on
        nxt = states[-1].copy()
        nxt[SS] += nxt[V] * dt
        states, actions = np.vstack([states, nxt]), np.vstack([actions, actions[-1]])
    return states[: n_steps + 1], actions[:n_steps]


def solve_env(tyre: int, layout: str, *, warm_start: OCPResult | EnvOptimum | None = None,
              margin: float = ROAD_MARGIN, n_steps: int | None = None, exit_conditions: bool = True,
              friction_scale: float = 1.0, action_limits: tuple[float, float] = (1.0, 1.0),
              ipopt_options: dict[str, Any] | None = None, max_tries: int = 6, verbose: bool = False) -> EnvOptimum:
    """The env optimum of a cell (module docstring), replayed in the env.

    Args:
        tyre, layout: the cell (the default env: driver limits, 0.05 s control period, 5 substeps).
        warm_start: the initial guess; the cell's shipped OCP optimum by default.
        margin: [m] distance kept from the road edges (:data:`ROAD_MARGIN`).
        n_steps: the number of control periods N to start from (default: as many as the warm start's time needs); it
            is decreased while the finish could be reached a step earlier (ss_{N-1} <= L - FINISH_GAP active) and
            increased while it cannot be reached (ss_N >= L + FINISH_GAP active), at most ``max_tries`` solves.
        exit_conditions: impose Table 3's beta = Omega = alpha = 0 at the exit (the OCP's finish).
        friction_scale: solve for a car whose tyre peak friction D is scaled by this (the recorded replay is that
            car's too): below 1, a trajectory with a grip reserve, as a reference for a feedback driver.
        action_limits: (steer, torque): the actions are kept within +-these, fractions of the env's [-1, 1]
            (its steer and torque rate limits): below 1, a trajectory with actuator headroom, as a reference for
            a feedback driver (the recorded replay is in the env with its own limits).
        ipopt_options: IPOPT options overriding the defaults.
    """
    if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not 0.0 <= margin < 1.0:
        raise ValueError(f"margin must be a number in [0, 1) m, got {margin!r}")
    if isinstance(friction_scale, bool) or not isinstance(friction_scale, (int, float)) or not (
            0.5 <= friction_scale <= 1.5):
        raise ValueError(f"friction_scale must be a number in [0.5, 1.5], got {friction_scale!r}")
    if (not isinstance(action_limits, (tuple, list)) or len(action_limits) != 2
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.1 <= v <= 1.0
                   for v in action_limits)):
        raise ValueError(f"action_limits must be two numbers in [0.1, 1] (steer, torque), got {action_limits!r}")
    started = _time.perf_counter()
    ocp = load_optimum(tyre, layout)
    guess_from: OCPResult | EnvOptimum = warm_start if warm_start is not None else ocp
    cell_tyre = replace(TYRES[tyre], D=TYRES[tyre].D * friction_scale) if friction_scale != 1.0 else tyre
    env = UTurnEnv(cell_tyre, layout)
    dt = env.control_period
    guess_time = guess_from.manoeuvre_time if isinstance(guess_from, OCPResult) else len(guess_from.actions) * dt
    n = n_steps if n_steps is not None else int(math.ceil(guess_time / dt))
    options = {"tol": 1e-8, "max_iter": 400, "mu_init": 1e-3, "print_level": 5 if verbose else 0, "sb": "yes",
               "linear_solver": "mumps", "mumps_pivot_order": 5}
    options.update(ipopt_options or {})
    builds: dict[tuple[int, float], _EnvNLP] = {}
    iterations = 0
    n_first = n
    # first from the OCP sampled every control period; if that fails, from its open-loop replay, then from the
    # replay with a larger initial barrier parameter, and last with no wheel ever locked by the brakes (measured:
    # dirt RWD converges from the replay; gravel RWD, whose optimum brakes the front wheels to the lock on the
    # monotonic gravel tyre, not with the lock held as a mode)
    kinds: tuple[tuple[str, float], ...] = ((("env", float(options["mu_init"])),) if isinstance(guess_from, EnvOptimum)
                                            else (("sampled", 1e-3), ("replay", 1e-3), ("replay", 0.1),
                                                  ("replay-no-lock", 0.1)))
    for kind, mu_init in kinds:
        tried: dict[int, tuple[np.ndarray, np.ndarray, float, str]] = {}
        start_from, n = guess_from, n_first
        for _ in range(max_tries):
            if (n, mu_init) not in builds:
                builds[(n, mu_init)] = _build(env, n, margin, exit_conditions, {**options, "mu_init": mu_init},
                                              verbose, (float(action_limits[0]), float(action_limits[1])))
            nlp = builds[(n, mu_init)]
            states, actions = _guess(env, n, start_from, sampled=kind == "sampled")
            no_lock = kind.endswith("no-lock")
            x0 = np.concatenate([(states / Z_SCALE).ravel(), actions.ravel()])
            x0[:N_SIM] = nlp.lbx[:N_SIM]
            modes = _modes(env, states, actions)
            if no_lock:
                modes = (modes[0], modes[1], np.zeros_like(modes[2]))
            held, lbg, ubg = _held_modes(env, nlp, *modes)
            solution = nlp.solver(x0=x0, p=held, lbx=nlp.lbx, ubx=nlp.ubx, lbg=lbg, ubg=ubg)
            stats = nlp.solver.stats()
            iterations += int(stats.get("iter_count", 0))
            w = np.asarray(solution["x"]).ravel()
            z = w[: (n + 1) * N_SIM].reshape(n + 1, N_SIM) * Z_SCALE
            acts = w[(n + 1) * N_SIM:].reshape(n, 2)
            status = str(stats.get("return_status", "unknown"))
            tried[n] = (z, acts, 10.0 * float(solution["f"]), status)
            if status not in SUCCESS_STATUSES:
                break
            start_from = _as_guess(z, acts, dt)
            length = env.road.length
            if z[n - 1, SS] >= length - FINISH_GAP - 1e-6 and n - 1 not in tried:
                n -= 1  # the finish is reachable a step earlier
            elif z[n, SS] <= length + FINISH_GAP + 1e-6 and n + 1 not in tried:
                n += 1  # the finish bound holds the car back
            else:
                break
        ok = {k: v for k, v in tried.items() if v[3] in SUCCESS_STATUSES}
        if ok:
            break
    best_n = min(ok, key=lambda k: ok[k][2]) if ok else n
    z, acts, nlp_time, status = tried[best_n]
    run = replay(cell_tyre, layout, acts)
    success = status in SUCCESS_STATUSES and run["termination"] == "finished"
    return EnvOptimum(
        tyre=tyre, layout=layout, actions=acts, states=run["states"], manoeuvre_time=run["manoeuvre_time"],
        exit_speed=run["exit_speed"], nlp_time=nlp_time, ocp_time=float(ocp.manoeuvre_time), margin=float(margin),
        friction_scale=float(friction_scale),
        exit_conditions=bool(exit_conditions), control_period=dt, substeps=env.integrator.substeps, status=status,
        success=success, iterations=iterations, wall_time=_time.perf_counter() - started)


def _as_guess(states: np.ndarray, actions: np.ndarray, dt: float) -> EnvOptimum:
    """A solved iterate as an EnvOptimum-shaped warm start (only states and actions are read)."""
    return EnvOptimum(tyre=0, layout="", actions=actions, states=states, manoeuvre_time=math.nan,
                      exit_speed=math.nan, nlp_time=math.nan, ocp_time=math.nan, margin=math.nan, friction_scale=1.0,
                      exit_conditions=True, control_period=dt, substeps=0, status="", success=False, iterations=0,
                      wall_time=0.0)


__all__ = ["ENV_FILE_FORMAT", "FINISH_GAP", "ROAD_MARGIN", "EnvOptimum", "env_optimum_path", "env_step_functions",
           "load_env", "load_env_optimum", "replay", "run_modes", "solve_env", "stage_count", "stage_modes",
           "wheel_locks"]
