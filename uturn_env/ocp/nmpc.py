"""``ocp-tracker``: a nonlinear MPC around the tracker reference, one real-time iteration per control step.

The LTV-MPC of :mod:`uturn_env.ocp.mpc` predicts with the env step linearised once, offline, along the reference.
Where a randomised start takes the car far from it -- the drifting cells, where the optimum counter-steers at full
lock with the body at up to 70 deg to the road -- that prediction is wrong and the car spins or leaves the road.
This driver re-linearises along its own prediction at every control step (the "real-time iteration" scheme of
nonlinear MPC: one Gauss-Newton SQP step per control period, warm-started from the previous one):

1. the previous step's action plan, shifted by one step (the reference's action at the end of the predicted run
   appended; at the first step of an episode: the reference's actions from the car's ss on), is driven through
   the env's own compiled control step from the current state (:meth:`uturn_env.simulate.Integrator.control`):
   the predicted run z^_0..z^_N;
2. the env step with its modes held (:func:`~uturn_env.ocp.tracker.step_jacobian_function`) is linearised along
   it: A_j, B_j, with the road segment and the drive/brake split of each RK4 stage point from the prediction
   (:func:`~uturn_env.ocp.env_optimum.stage_modes`) and a wheel held locked where the prediction ends its step
   with that wheel at omega = 0 while braking;
3. the deviations from the reference are taken where the predicted car is: at step j the reference is
   interpolated at ss^_j and the deviation projected onto that plane, as the LQR does (dz - z'_ref dss, ss
   dropped: the TRACKED states), so the cost is

       sum_{j=1..N-1} e_j' Q e_j + e_N' P e_N + sum_{j<N} (a_j - a_ref(ss^_j))' R (a_j - a_ref(ss^_j))

   with e_j = proj_j (z^_j + dz_j - z_ref(ss^_j)), dz_{j+1} = A_j dz_j + B_j du_j (dz_0 = 0: the state is
   measured), Q and R the cell's LQR weights (:func:`~uturn_env.ocp.tracker.tuned_weights`; the weight on V
   scaled by ``speed_weight``) and P the LQR's Riccati matrix at the reference point nearest to ss^_N;
4. the road edges of both axle centres, linearised at the prediction, are soft constraints (``margin`` inside the
   edges, penalties ``slack``), the action bounds hard, and so are the env's clips that the held step leaves out
   of reach: the steer within +-delta_max, the torque within its bounds and under the engine's power cap (eq. 33,
   linearised in the axle spin) at every predicted step end (the predicted run is an env run, so du = 0 always
   satisfies them; measured on the tuning seeds, without these rows the plan counted on steer past the lock and
   torque past the cap, and dry and wet RWD lost 1 and 2 of 20 starts); the condensed QP (2N actions, 2N slacks)
   is solved by qpOASES (CasADi ``conic``) and the first action applied. A QP that fails leaves the shifted plan
   unchanged.

One iteration costs the N-step rollout, one mapped Jacobian evaluation and a dense QP of 4N variables: a few
milliseconds at N = 15 (``eval.tracker`` measures it), well inside the 50 ms control period.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..backend import NUMPY
from ..dynamics import ALPHA, N_SIM, OMEGA_F, OMEGA_R, SN, SS, STEER, TORQUE, V
from ..env import UTurnEnv
from ..episode import axle_offsets, drive_spin, power_cap
from .env_optimum import EnvOptimum, stage_modes
from .headroom import tracker_reference
from .mpc import HORIZON, MARGIN, SLACK_PENALTY, quiet_conic
from .tracker import (
    TRACKED,
    Linearisation,
    TrackerWeights,
    _tangents,
    linearise,
    riccati,
    state_from_obs,
    state_weights,
    step_jacobian_function,
    tuned_weights,
)


@dataclass(frozen=True)
class NMPCSettings:
    """Horizon [control steps], edge margin [m], slack penalties and the factor on the LQR's weight on V."""

    horizon: int = HORIZON
    margin: float = MARGIN
    slack: tuple[float, float] = SLACK_PENALTY
    speed_weight: float = 1.0


#: The grid :data:`TUNED_NMPC` is chosen from: (horizon, speed_weight) of :class:`NMPCSettings`, in this order. A
#: speed weight below 1 lets a car that starts slow keep to the line at its own speed instead of pushing for the
#: reference's; a longer horizon sees more of the drift ahead.
NMPC_GRID: tuple[tuple[int, float], ...] = ((15, 1.0), (15, 0.2), (25, 1.0), (25, 0.2))

#: Per cell (tyre, layout): (horizon, speed_weight); a cell not in it uses the defaults of :class:`NMPCSettings`.
#: Chosen by measurement: for each cell the first point of :data:`NMPC_GRID` with the most finished randomised
#: starts on tuning seeds (never the leaderboard's). Searched again after reset() began to make a fresh QP solver per
#: episode: on the 20 seeds 1000-1019 (``python -m eval.tracker --tune-nmpc``) every cell but wet AWD, wet RWD and
#: gravel RWD finishes all 20 at the defaults; in those three 20 starts could not tell the points apart (wet AWD: 19,
#: 19 and 20 of 20 at the first three points, and the pick then finished 18 of the leaderboard's 20), so they were
#: searched on the 60 seeds 1000-1059 (``--tune-nmpc --cells 2-awd,2-rwd,4-rwd --tuning-starts 60``): wet AWD 59,
#: 58, 58, 57 of 60 in the grid's order (the defaults), wet RWD 56 and 60 (speed weight 0.2), gravel RWD 40, 40, 57,
#: 54 (horizon 25).
TUNED_NMPC: dict[tuple[int, str], tuple[int, float]] = {(2, "rwd"): (15, 0.2), (4, "rwd"): (25, 1.0)}


def nmpc_settings(tyre: int, layout: str, point: tuple[int, float] | None = None) -> NMPCSettings:
    """The settings of ``point`` (horizon, speed_weight), by default the cell's :data:`TUNED_NMPC` (the defaults
    for a cell not in it)."""
    point = point if point is not None else TUNED_NMPC.get((tyre, layout))
    if point is None:
        return NMPCSettings()
    return NMPCSettings(horizon=point[0], speed_weight=point[1])


class NMPCTracker:
    """``nmpc(obs) -> action``: the NMPC of a cell (module docstring); ``reset()`` at every episode start."""

    def __init__(self, env: UTurnEnv, reference: EnvOptimum, weights: TrackerWeights, settings: NMPCSettings,
                 linear: Linearisation | None = None) -> None:
        import casadi as ca

        horizon = settings.horizon
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be an int >= 1, got {horizon!r}")
        if not np.isfinite(settings.speed_weight) or settings.speed_weight < 0:
            raise ValueError(f"speed_weight must be a finite number >= 0, got {settings.speed_weight!r}")
        self.env, self.settings, self.reference = env, settings, reference
        self.model, self.road, self.control_period = env.model, env.road, env.control_period
        n = len(reference.actions)
        self.n_ref = n
        self.z_ref = reference.states[: n + 1]
        self.ss_ref = self.z_ref[:, SS]
        self.a_ref = np.vstack([reference.actions, reference.actions[-1:]])
        self.tangent = _tangents(self.ss_ref, self.z_ref)
        linear = linear if linear is not None else linearise(env, reference)
        self.cost_to_go = riccati(linear, weights)[1]
        q, self.r = state_weights(weights)
        self.q = q.copy()
        self.q[list(TRACKED).index(V)] *= settings.speed_weight
        jac, _ = step_jacobian_function(env)
        self._jac = jac.map(horizon)
        self._curvatures = np.array([k for _, k in self.road.segments])
        veh = self.model.vehicle
        self._arms = (-veh.cg_to_rear, veh.cg_to_front)
        n_row = 2 * horizon  # rear and front axle at every predicted step
        n_var = 2 * horizon + n_row
        pattern = {"h": ca.Sparsity.dense(n_var, n_var), "a": ca.Sparsity.dense(2 * n_row + 2 * horizon, n_var)}
        options: dict[str, Any] = {"error_on_fail": False, "printLevel": "none", "sparse": False,
                                   "hessian_type": "posdef"}
        # qpOASES hot-starts every QP from the previous one and, once one has failed, refuses the next ones
        # ("unable to perform homotopy"): a failed QP is retried once on a fresh solver, which is kept; reset()
        # starts every episode on a fresh one, so that a run does not depend on the runs driven before it
        self._new_qp = lambda: quiet_conic("nmpc", "qpoases", pattern, options)
        self._qp = self._new_qp()
        self._proj_rows = list(TRACKED)
        self._buffers = [np.zeros((1, N_SIM)), np.zeros((1, 2)), np.zeros((1, N_SIM)), np.zeros((1, 27)),
                         np.zeros(1), np.zeros(1)]
        self._plan: np.ndarray | None = None
        self._plan_end_ss = 0.0
        self.calls = 0
        self.failures = 0

    def reset(self) -> None:
        self._plan = None
        self._qp = self._new_qp()

    def _at_ss(self, ss: np.ndarray, table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``table`` (rows at the reference points) linearly interpolated at ss (held at the ends), and the nearest
        reference point of each ss."""
        k = np.clip(np.searchsorted(self.ss_ref, ss, side="right") - 1, 0, self.n_ref - 1)
        theta = np.clip((ss - self.ss_ref[k]) / (self.ss_ref[k + 1] - self.ss_ref[k]), 0.0, 1.0)
        return table[k] + theta[:, None] * (table[k + 1] - table[k]), k + (theta >= 0.5)

    def _predict(self, z: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The run (N + 1, 16) of ``actions`` from z through the env's compiled control step."""
        z_in, a_in, z_out, obs, code, frac = self._buffers
        run = np.empty((len(actions) + 1, N_SIM))
        run[0] = z
        for j, action in enumerate(actions):
            z_in[0], a_in[0] = run[j], action
            self.env.integrator.control(z_in, a_in, z_out, obs, code, frac)
            run[j + 1] = z_out[0]
        return run

    def _guess(self, z: np.ndarray) -> np.ndarray:
        horizon = self.settings.horizon
        if self._plan is None:  # first step of an episode: the reference's actions from the car's ss on
            k0 = int(np.clip(np.searchsorted(self.ss_ref, z[SS], side="right") - 1, 0, self.n_ref))
            plan = self.a_ref[np.minimum(k0 + np.arange(horizon), self.n_ref)].copy()
            plan[0] = self._at_ss(np.array([z[SS]]), self.a_ref)[0][0]
        else:
            tail = self._at_ss(np.array([self._plan_end_ss]), self.a_ref)[0]
            plan = np.vstack([self._plan[1:], tail])
        return np.clip(plan, -1.0, 1.0)

    def prediction(self, z: np.ndarray, plan: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(run, gamma): the run (N + 1, 16) of the action plan (N, 2) from z through the env's step, and its
        first-order response gamma (N, 16, 2N) to a change of the plan: run_{j+1}(plan + du) ~ run_{j+1} +
        gamma[j] du, du = (du_0, ..., du_{N-1}) flattened."""
        horizon = self.settings.horizon
        run = self._predict(z, plan)
        # ---- linearisation along the prediction, modes from the prediction
        segment, driving = stage_modes(self.env, run, plan)
        split = np.where(driving, self.model.layout.drive_split, self.model.vehicle.brake_split)
        locked = np.stack([(run[1:, TORQUE] < 0) & (run[1:, i] == 0.0) for i in (OMEGA_R, OMEGA_F)], axis=1)
        locks = np.repeat(locked[:, None, :], self.env.integrator.substeps, axis=1).reshape(horizon, -1)
        a_big, b_big = self._jac(run[:horizon].T, plan.T, self._curvatures[segment].T, split.T,
                                 locks.T.astype(float))
        a_all = np.asarray(a_big).reshape(N_SIM, horizon, N_SIM).transpose(1, 0, 2)
        b_all = np.asarray(b_big).reshape(N_SIM, horizon, 2).transpose(1, 0, 2)
        # ---- condensed: dz_{j+1} = gamma[j] du, du = (du_0, ..., du_{N-1})
        gamma = np.zeros((horizon, N_SIM, 2 * horizon))
        previous = np.zeros((N_SIM, 2 * horizon))
        for j in range(horizon):
            current = a_all[j] @ previous
            current[:, 2 * j:2 * j + 2] += b_all[j]
            gamma[j] = previous = current
        return run, gamma

    def action(self, z: np.ndarray) -> np.ndarray:
        """The action for the simulator state z (16)."""
        horizon, settings = self.settings.horizon, self.settings
        plan = self._guess(z)
        run, gamma = self.prediction(z, plan)
        self._plan_end_ss = float(run[-1, SS])
        # ---- cost: projected deviations from the reference at the predicted ss, actions from the reference's
        z_at, nearest = self._at_ss(run[1:, SS], self.z_ref)
        tangent_at, _ = self._at_ss(run[1:, SS], self.tangent)
        a_at, _ = self._at_ss(run[:horizon, SS], self.a_ref)
        hess = np.kron(np.eye(horizon), 2.0 * self.r)
        grad = (2.0 * (plan - a_at) @ self.r).ravel()
        stage_weight = np.diag(self.q)
        e_ss = np.zeros(N_SIM)
        e_ss[SS] = 1.0
        rows = np.zeros((2 * horizon, 2 * horizon))
        lo, hi = np.zeros(2 * horizon), np.zeros(2 * horizon)
        offsets = axle_offsets(list(run[1:].T), self.model, NUMPY)  # the env's road-edge rule (eqs. 34-35)
        for j in range(horizon):
            proj = (np.eye(N_SIM) - np.outer(tangent_at[j], e_ss))[self._proj_rows]
            offset = proj @ (run[j + 1] - z_at[j])
            sens = proj @ gamma[j]
            weight = self.cost_to_go[min(int(nearest[j]), self.n_ref)] if j == horizon - 1 else stage_weight
            hess += 2.0 * sens.T @ weight @ sens
            grad += 2.0 * sens.T @ weight @ offset
            for axle, arm in enumerate(self._arms):  # y = sn + arm sin(alpha), linearised at the prediction
                row = 2 * j + axle
                rows[row] = gamma[j][SN] + arm * np.cos(run[j + 1, ALPHA]) * gamma[j][ALPHA]
                y = offsets[axle][j]
                lo[row] = -self.road.right_width + settings.margin - y
                hi[row] = self.road.left_width - settings.margin - y
        # ---- the env's clips as hard rows (the held step has them out of reach; the predicted env run obeys
        # them, so du = 0 is feasible): the steer within +-delta_max, the torque within its bounds and under the
        # power cap, min(cap, max torque) linearised in the axle spin where the cap is the lower one
        lim = self.model.limits
        after = run[1:]
        spin = drive_spin(list(after.T), self.model)
        cap = np.asarray(power_cap(list(after.T), self.model, NUMPY), dtype=np.float64)
        top = np.minimum(cap, lim.max_torque)
        slope = np.where((cap < lim.max_torque) & (spin > self.model.guards.min_axle_speed),
                         -cap / np.maximum(spin, 1e-9), 0.0)
        spin_rows = drive_spin(list(np.moveaxis(gamma, 1, 0)), self.model)
        clip_rows = np.vstack([gamma[:, STEER], gamma[:, TORQUE] - slope[:, None] * spin_rows])
        clip_lo = np.minimum(np.concatenate([-lim.max_steer - after[:, STEER], lim.min_torque - after[:, TORQUE]]),
                             0.0)
        clip_hi = np.maximum(np.concatenate([lim.max_steer - after[:, STEER], top - after[:, TORQUE]]), 0.0)
        n_row, n_u = 2 * horizon, 2 * horizon
        h = np.zeros((n_u + n_row, n_u + n_row))
        h[:n_u, :n_u] = 0.5 * (hess + hess.T)
        h[n_u:, n_u:] = np.eye(n_row) * 2.0 * settings.slack[1]
        g = np.concatenate([grad, np.full(n_row, settings.slack[0])])
        a_con = np.zeros((2 * n_row + 2 * horizon, n_u + n_row))
        a_con[:n_row, :n_u] = a_con[n_row:2 * n_row, :n_u] = rows
        a_con[:n_row, n_u:], a_con[n_row:2 * n_row, n_u:] = -np.eye(n_row), np.eye(n_row)  # y - s <= hi, y + s >= lo
        a_con[2 * n_row:, :n_u] = clip_rows
        inf = 1e20
        lba = np.concatenate([np.full(n_row, -inf), lo, clip_lo])
        uba = np.concatenate([hi, np.full(n_row, inf), clip_hi])
        lbx = np.concatenate([(-1.0 - plan).ravel(), np.zeros(n_row)])
        ubx = np.concatenate([(1.0 - plan).ravel(), np.full(n_row, inf)])
        self.calls += 1
        solution = self._qp(h=h, g=g, a=a_con, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        if not self._qp.stats()["success"]:
            self._qp = self._new_qp()
            solution = self._qp(h=h, g=g, a=a_con, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        if self._qp.stats()["success"]:
            plan = np.clip(plan + np.asarray(solution["x"]).ravel()[:n_u].reshape(horizon, 2), -1.0, 1.0)
        else:
            self.failures += 1
        self._plan = plan
        return plan[0].copy()

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.action(state_from_obs(obs, self.model, self.road))


def make_nmpc(tyre: int, layout: str, reference: EnvOptimum | None = None, weights: TrackerWeights | None = None,
              settings: NMPCSettings | None = None, linear: Linearisation | None = None) -> NMPCTracker:
    """The NMPC of a cell around ``reference`` (by default the cell's tracker reference,
    :func:`~uturn_env.ocp.headroom.tracker_reference`), with the LQR weights ``weights`` (the cell's ``TUNED`` by
    default) and ``settings`` (:func:`nmpc_settings` of the cell by default); ``linear``: the reference's
    :func:`~uturn_env.ocp.tracker.linearise` if already computed (for the terminal cost)."""
    reference = reference if reference is not None else tracker_reference(tyre, layout)
    return NMPCTracker(UTurnEnv(tyre, layout), reference, weights or tuned_weights(tyre, layout),
                       settings or nmpc_settings(tyre, layout), linear)


__all__ = ["NMPC_GRID", "TUNED_NMPC", "NMPCSettings", "NMPCTracker",
           "make_nmpc", "nmpc_settings"]
