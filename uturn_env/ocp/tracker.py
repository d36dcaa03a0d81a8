"""``ocp-tracker``: a time-varying LQR around the env optimum, indexed by the distance along the road.

The reference is an :class:`~uturn_env.ocp.env_optimum.EnvOptimum`: states z_k and actions a_k at the control-step
ends of the env's own optimal run. Offline, the env step F (the same CasADi function the optimum was found with,
:func:`~uturn_env.ocp.env_optimum.env_step_functions`) is linearised at every (z_k, a_k): A_k = dF/dz, B_k = dF/da.
The tracker schedules on ss, not on time -- a car that is late or early is compared with the reference at the same
place on the road -- so the deviation is projected onto the plane ss = ss_ref: with the reference's tangent
z'_ref = dz_ref/dss, a deviation dz maps to dz - z'_ref dss, and the step becomes A~_k = P_{k+1} A_k,
B~_k = P_{k+1} B_k with P = I - z'_ref e_ss^T, ss dropped from the state (15 states). A backward Riccati recursion
on these gives the gains K_k (cost: Q on the scaled deviations, R on the actions, :class:`TrackerWeights`).

Online, per control step: the 16 simulator states are read back from the observation (:func:`state_from_obs`,
the inverse of :func:`uturn_env.episode.observe`), the reference state, action and gain are interpolated at the
car's ss, and a = clip(a_ref + K dz, -1, 1). A few dozen numpy operations: tens of microseconds
(``eval.tracker`` measures it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..dynamics import (
    ALPHA,
    BETA,
    F_F,
    F_R,
    N_F,
    N_R,
    N_SIM,
    OMEGA,
    OMEGA_F,
    OMEGA_R,
    S_F,
    S_R,
    SN,
    SS,
    STEER,
    TORQUE,
    V,
)
from ..env import UTurnEnv
from ..episode import SPEED_SCALE, YAW_RATE_SCALE
from ..params import Model
from ..road import Road
from .env_optimum import (
    Z_SCALE,
    EnvOptimum,
    env_step_functions,
    load_env_optimum,
    run_modes,
    stage_count,
)

#: The tracked states: all simulator states but ss (the scheduling variable).
TRACKED = tuple(i for i in range(N_SIM) if i != SS)


@dataclass(frozen=True)
class TrackerWeights:
    """LQR weights on the scaled deviations dz / Z_SCALE (state) and on the actions (rates / rate limits)."""

    state: dict[int, float] = field(default_factory=lambda: {
        V: 1.0, BETA: 4.0, OMEGA: 2.0, OMEGA_R: 0.05, OMEGA_F: 0.05, F_R: 0.05, F_F: 0.05, S_R: 0.05, S_F: 0.05,
        N_R: 0.01, N_F: 0.01, SN: 20.0, ALPHA: 8.0, STEER: 1.0, TORQUE: 0.5})
    action: tuple[float, float] = (1.0, 1.0)
    terminal_scale: float = 1.0


#: The grid :data:`TUNED` is chosen from: lateral offset (SN), heading (ALPHA), speed (V) and action weights.
TUNING_GRID: tuple[tuple[float, ...], ...] = ((20.0, 200.0, 2000.0), (8.0, 80.0, 800.0), (1.0, 200.0, 1000.0),
                                              (1.0, 3.0))
#: The seeds TUNED is chosen on (``RANDOM_START``), not the leaderboard's 0-19, which score it.
TUNING_SEEDS = tuple(range(1000, 1020))

#: Per cell (tyre, layout): the weights on SN, ALPHA and V and the action weight of :class:`TrackerWeights` (the
#: other weights as its defaults). Chosen by measurement (``python -m eval.tracker --tune``): for each cell the
#: first point of :data:`TUNING_GRID` (in its order) with the most finished randomised starts on
#: :data:`TUNING_SEEDS`.
TUNED: dict[tuple[int, str], tuple[float, float, float, float]] = {
    (1, "awd"): (20.0, 80.0, 1.0, 1.0), (1, "fwd"): (20.0, 8.0, 1.0, 1.0), (1, "rwd"): (20.0, 80.0, 200.0, 1.0),
    (2, "awd"): (20.0, 8.0, 1000.0, 1.0), (2, "fwd"): (20.0, 8.0, 1000.0, 1.0),
    (2, "rwd"): (20.0, 8.0, 1000.0, 3.0),
    (3, "awd"): (20.0, 80.0, 200.0, 1.0), (3, "fwd"): (20.0, 800.0, 1000.0, 1.0),
    (3, "rwd"): (20.0, 8.0, 1.0, 3.0),
    (4, "awd"): (20.0, 8.0, 1000.0, 3.0), (4, "fwd"): (20.0, 8.0, 1.0, 3.0), (4, "rwd"): (20.0, 800.0, 200.0, 1.0),
}


def grid_weights(sn: float, alpha: float, speed: float, action: float) -> TrackerWeights:
    """:class:`TrackerWeights` with these weights on SN, ALPHA, V and the actions, the others as its defaults."""
    base = TrackerWeights()
    return TrackerWeights(state={**base.state, SN: sn, ALPHA: alpha, V: speed}, action=(action, action))


def tuned_weights(tyre: int, layout: str) -> TrackerWeights:
    """The weights of :data:`TUNED` for a cell (the defaults for a cell not in it)."""
    if (tyre, layout) not in TUNED:
        return TrackerWeights()
    return grid_weights(*TUNED[(tyre, layout)])


def state_from_obs(obs: np.ndarray, model: Model, road: Road) -> np.ndarray:
    """The 16 simulator states (14 states, steer, torque) from an observation (inverse of
    :func:`uturn_env.episode.observe`; exact up to the observation's float32 rounding, for any car on the road)."""
    o = np.asarray(obs, dtype=np.float64)
    veh, lim = model.vehicle, model.limits
    half_width = 0.5 * (road.left_width + road.right_width)
    z = np.empty(N_SIM)
    z[V], z[BETA], z[OMEGA] = o[0] * SPEED_SCALE, o[1], o[2] * YAW_RATE_SCALE
    z[STEER], z[TORQUE] = o[16] * lim.max_steer, o[17] * lim.max_torque
    vx_rear = z[V] * math.cos(z[BETA])
    vx_front = z[V] * math.cos(z[BETA] - z[STEER]) + z[OMEGA] * veh.cg_to_front * math.sin(z[STEER])
    z[OMEGA_R] = _wheel_speed(o[3], vx_rear) / veh.wheel_radius
    z[OMEGA_F] = _wheel_speed(o[4], vx_front) / veh.wheel_radius
    z[F_R], z[F_F], z[S_R], z[S_F], z[N_R], z[N_F] = o[5:11]
    z[SN] = o[11] * half_width
    z[ALPHA] = math.atan2(o[14], o[15])
    z[SS] = road.length * (1.0 - o[19])
    return z


def _wheel_speed(slip: float, vx: float) -> float:
    """omega r from the observed slip (w - vx) / max(|w|, |vx|, 1) (episode._slip), for vx >= 0."""
    if slip >= 0.0:
        w = vx / (1.0 - slip) if slip < 1.0 else vx + slip
        return w if w >= 1.0 else vx + slip
    return vx + slip * max(abs(vx), 1.0)


@dataclass
class Tracker:
    """The gains and the reference of one cell; ``tracker(obs) -> action``."""

    reference: EnvOptimum
    model: Model
    road: Road
    ss_ref: np.ndarray  # [m] (n + 1,) reference ss at the step ends
    z_ref: np.ndarray  # (n + 1, 16)
    a_ref: np.ndarray  # (n + 1, 2) the action taken from each reference state (the last one repeated)
    gains: np.ndarray  # (n + 1, 2, 15) on the tracked deviations (TRACKED order, SI units)
    control_period: float = 0.05

    def reset(self) -> None:
        pass

    def action(self, z: np.ndarray) -> np.ndarray:
        """The action for the simulator state z (16)."""
        ss = z[SS]
        k = int(np.clip(np.searchsorted(self.ss_ref, ss, side="right") - 1, 0, len(self.ss_ref) - 2))
        theta = float(np.clip((ss - self.ss_ref[k]) / (self.ss_ref[k + 1] - self.ss_ref[k]), 0.0, 1.0))
        z_ref = self.z_ref[k] + theta * (self.z_ref[k + 1] - self.z_ref[k])
        a_ref = self.a_ref[k] + theta * (self.a_ref[k + 1] - self.a_ref[k])
        gain = self.gains[k] + theta * (self.gains[k + 1] - self.gains[k])
        dz = (z - z_ref)[list(TRACKED)]
        return np.clip(a_ref + gain @ dz, -1.0, 1.0)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.action(state_from_obs(obs, self.model, self.road))


def _tangents(ss: np.ndarray, z: np.ndarray) -> np.ndarray:
    """dz/dss of the reference at its points (central differences, one-sided at the ends)."""
    return np.gradient(z, ss, axis=0)


@dataclass(frozen=True)
class Linearisation:
    """The env step linearised along a reference, projected onto ss = ss_ref (module docstring): A~_k (n, 15, 15)
    and B~_k (n, 15, 2) on the TRACKED deviations, SI units."""

    a: np.ndarray
    b: np.ndarray


def step_jacobian_function(env: UTurnEnv) -> tuple[Any, Any]:
    """(J, F_held): J(z, a, K, kt, lock) -> (dF/dz, dF/da), the Jacobians of the env step with its modes held
    (:func:`~uturn_env.ocp.env_optimum.env_step_functions`' F_held, also returned)."""
    import casadi as ca

    _, step_held = env_step_functions(env)
    z, a, ks, kts, locks = (ca.SX.sym(name, size) for name, size in
                            (("z", N_SIM), ("a", 2), ("K", stage_count(env)), ("kt", stage_count(env)),
                             ("lock", 2 * env.integrator.substeps)))
    out = step_held(z, a, ks, kts, locks)[0]
    jac = ca.Function("env_step_jacobian", [z, a, ks, kts, locks], [ca.jacobian(out, z), ca.jacobian(out, a)])
    return jac, step_held


def step_jacobians(env: UTurnEnv, reference: EnvOptimum) -> tuple[np.ndarray, np.ndarray]:
    """(A_k, B_k): dF/dz (n, 16, 16) and dF/da (n, 16, 2) of the env step at every reference step (z_k, a_k),
    with the modes the reference's own step takes there held (:func:`~uturn_env.ocp.env_optimum.run_modes`: the
    road segment and the drive/brake torque split at every RK4 stage point, and which wheels the brake lock holds
    at omega = 0 after every substep). A wheel the reference's step locks has zero derivatives there, as the env's
    lock (a projection onto omega = 0) has for a small deviation; the road curvature and the split are those of
    the reference's stage points."""
    jac, step_held = step_jacobian_function(env)
    n = len(reference.actions)
    z_ref = reference.states[: n + 1]
    curvature, split, locked = run_modes(env, z_ref, reference.actions, step_held)  # the reference's smooth pieces
    a_big, b_big = jac.map(n)(z_ref[:n].T, reference.actions.T, curvature.T, split.T, locked.T)
    a_all = np.asarray(a_big).reshape(N_SIM, n, N_SIM).transpose(1, 0, 2)
    b_all = np.asarray(b_big).reshape(N_SIM, n, 2).transpose(1, 0, 2)
    return a_all, b_all


def linearise(env: UTurnEnv, reference: EnvOptimum) -> Linearisation:
    """:func:`step_jacobians` projected onto the planes ss = ss_ref of the next step ends, ss dropped."""
    a_all, b_all = step_jacobians(env, reference)
    n = len(reference.actions)
    z_ref = reference.states[: n + 1]
    tangent = _tangents(z_ref[:, SS], z_ref)
    idx = list(TRACKED)
    e_ss = np.zeros(N_SIM)
    e_ss[SS] = 1.0
    a_proj = np.empty((n, len(idx), len(idx)))
    b_proj = np.empty((n, len(idx), 2))
    for k in range(n):
        proj = np.eye(N_SIM) - np.outer(tangent[k + 1], e_ss)  # onto ss = ss_ref at the next step end
        a_proj[k] = (proj @ a_all[k])[np.ix_(idx, idx)]
        b_proj[k] = (proj @ b_all[k])[idx]
    return Linearisation(a=a_proj, b=b_proj)


def state_weights(weights: TrackerWeights) -> tuple[np.ndarray, np.ndarray]:
    """(q, R): the diagonal of the state weight on the TRACKED deviations in SI units (15) and the action weight."""
    idx = list(TRACKED)
    return np.array([weights.state.get(i, 0.0) for i in idx]) / Z_SCALE[idx] ** 2, np.diag(weights.action)


def riccati(linear: Linearisation, weights: TrackerWeights) -> tuple[np.ndarray, np.ndarray]:
    """The backward Riccati recursion on ``linear``: the gains K_k (n + 1, 2, 15, the last one repeated) and the
    cost-to-go matrices P_k (n + 1, 15, 15; P_n the terminal weight)."""
    q, r = state_weights(weights)
    n = len(linear.a)
    p = np.diag(q) * weights.terminal_scale
    gains = np.zeros((n + 1, 2, len(q)))
    costs = np.zeros((n + 1, len(q), len(q)))
    costs[n] = p
    for k in range(n - 1, -1, -1):
        a_k, b_k = linear.a[k], linear.b[k]
        s = r + b_k.T @ p @ b_k
        gain = -np.linalg.solve(s, b_k.T @ p @ a_k)
        gains[k] = gain
        a_cl = a_k + b_k @ gain
        p = np.diag(q) + gain.T @ r @ gain + a_cl.T @ p @ a_cl
        p = 0.5 * (p + p.T)
        costs[k] = p
    gains[n] = gains[n - 1]
    return gains, costs


def lqr_gains(linear: Linearisation, weights: TrackerWeights) -> np.ndarray:
    """The gains K_k (n + 1, 2, 15) of the backward Riccati recursion on ``linear`` (the last one repeated)."""
    return riccati(linear, weights)[0]


def make_tracker(tyre: int, layout: str, reference: EnvOptimum | None = None,
                 weights: TrackerWeights | None = None, linear: Linearisation | None = None) -> Tracker:
    """The TV-LQR tracker of a cell around ``reference`` (the shipped env optimum by default), with ``weights``
    (:func:`tuned_weights` of the cell by default); ``linear``: its :func:`linearise` if already computed."""
    reference = reference if reference is not None else load_env_optimum(tyre, layout)
    weights = weights or tuned_weights(tyre, layout)
    env = UTurnEnv(tyre, layout)
    linear = linear if linear is not None else linearise(env, reference)
    n = len(reference.actions)
    z_ref = reference.states[: n + 1]
    a_ref = np.vstack([reference.actions, reference.actions[-1:]])
    return Tracker(reference=reference, model=env.model, road=env.road, ss_ref=z_ref[:, SS], z_ref=z_ref,
                   a_ref=a_ref, gains=lqr_gains(linear, weights), control_period=env.control_period)


__all__ = ["TRACKED", "TUNED", "TUNING_GRID", "TUNING_SEEDS", "Linearisation", "Tracker", "TrackerWeights",
           "grid_weights", "linearise", "lqr_gains", "make_tracker", "riccati", "state_from_obs", "state_weights",
           "step_jacobian_function", "step_jacobians", "tuned_weights"]
