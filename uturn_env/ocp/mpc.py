"""A linear time-varying MPC around the env optimum: the TV-LQR of :mod:`uturn_env.ocp.tracker` with the road edges
and the action bounds as constraints. (``ocp-tracker`` is now the NMPC of :mod:`uturn_env.ocp.nmpc`, which
re-linearises along its own prediction; this one stays as its linear baseline in ``eval.tracker``.)

The reference is the cell's tracker reference (:func:`~uturn_env.ocp.headroom.tracker_reference`): the shipped env
optimum, or in the cells of :data:`~uturn_env.ocp.headroom.TUNED_HEADROOM` the env optimum solved with the steer
command kept inside a tighter bound, so that the MPC (which keeps the env's full bounds) has steer rate left to
correct a perturbed start.

Same reference, same scheduling on ss and the same projected linearisation (A~_k, B~_k) as the LQR. At every
control step, with the car at ss in [ss_ref[k], ss_ref[k + 1]) and the deviation dz (15, TRACKED order) from the
reference interpolated at ss, a QP over the next ``horizon`` action deviations du_j = a_j - a_ref[k + j]:

    min  sum_{j<N} dz_j' Q dz_j + du_j' R du_j + dz_N' P_{k+N} dz_N + sum_j (rho1 s_j + rho2 s_j^2)
    s.t. dz_{j+1} = A~_{k+j} dz_j + B~_{k+j} du_j                                   (condensed out)
         -1 <= a_ref[k + j] + du_j <= 1                                               (hard)
         -right + margin - s <= y_ref + c' dz_{j+1} <= left - margin + s,  s >= 0      (soft, both axles)

with Q, R the LQR's weights, P_{k+N} the LQR's Riccati matrix (its cost-to-go) and y the lateral offsets of the
rear and front axle centres, sn - b sin(alpha) and sn + a sin(alpha), linearised at the reference
(c = e_sn -+ {b, a} cos(alpha_ref) e_alpha). The prediction matrices, the Hessian and the linear-term map are
condensed offline for every start index k; online only the bounds and the linear term change, and the QP (4N
variables: 2N actions, 2N slacks) is solved by a dense active-set solver (CasADi ``conic``). The first action
du_0 is applied. From the reference's own start the deviation is zero and the reference satisfies the
constraints, so du = 0 and the driver reproduces the env optimum.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..dynamics import ALPHA, SN, SS, V
from ..env import UTurnEnv
from .env_optimum import EnvOptimum
from .headroom import tracker_reference
from .tracker import (
    TRACKED,
    Linearisation,
    Tracker,
    TrackerWeights,
    linearise,
    make_tracker,
    riccati,
    state_from_obs,
    state_weights,
    tuned_weights,
)

#: Default horizon [control steps], edge margin [m] and slack penalties (linear, quadratic) of :class:`MPCTracker`.
HORIZON = 15
MARGIN = 0.01
SLACK_PENALTY = (1e4, 1e6)


def quiet_conic(name: str, plugin: str, pattern: dict[str, Any], options: dict[str, Any]) -> Any:
    """``casadi.conic(name, plugin, pattern, options)`` without the copyright banner that qpOASES prints for every
    new solver whatever its printLevel (CasADi writes it to Python's ``sys.stdout``; the NMPC makes a solver per
    episode, so a leaderboard run would print it hundreds of times)."""
    import casadi as ca

    with contextlib.redirect_stdout(io.StringIO()):
        return ca.conic(name, plugin, pattern, options)


@dataclass(frozen=True)
class MPCSettings:
    """Horizon [control steps], edge margin, slack penalties, QP solver (a CasADi ``conic`` plugin) and the
    optional speed cap of :class:`MPCTracker`."""

    horizon: int = HORIZON
    margin: float = MARGIN  # [m] kept from the road edges (the env optimum keeps 0.01 m)
    slack: tuple[float, float] = SLACK_PENALTY
    solver: str = "qpoases"
    speed_margin: float | None = None  # [m/s] if set: V <= V_ref(ss) - speed_margin at the predicted steps (soft)


#: The grid :data:`TUNED_MPC` is chosen from: (horizon, speed_margin) of :class:`MPCSettings`.
MPC_GRID: tuple[tuple[int, float | None], ...] = ((15, None), (15, 0.0), (25, None), (25, 0.0))

#: Per cell (tyre, layout): (horizon, speed_margin), the other settings as :class:`MPCSettings`' defaults. Chosen by
#: measurement (``python -m eval.tracker --tune-mpc``): for each cell the first point of :data:`MPC_GRID` (in its
#: order) with the most finished randomised starts on the tuning seeds 1000-1019 (``TUNING_SEEDS``); searched in the
#: four cells where the LQR misses the randomised-start target and the defaults do not meet it on those seeds, the
#: other cells keep the defaults.
TUNED_MPC: dict[tuple[int, str], tuple[int, float | None]] = {
    (2, "rwd"): (15, None), (3, "fwd"): (25, 0.0), (3, "rwd"): (15, None), (4, "rwd"): (15, None),
}


def mpc_settings(tyre: int, layout: str, point: tuple[int, float | None] | None = None) -> MPCSettings:
    """The settings of ``point`` (horizon, speed_margin), by default the cell's :data:`TUNED_MPC` (the defaults for a
    cell not in it)."""
    point = point if point is not None else TUNED_MPC.get((tyre, layout))
    if point is None:
        return MPCSettings()
    return MPCSettings(horizon=point[0], speed_margin=point[1])


class MPCTracker:
    """``mpc(obs) -> action``: the LTV-MPC of a cell (module docstring)."""

    def __init__(self, lqr: Tracker, linear: Linearisation, weights: TrackerWeights, settings: MPCSettings) -> None:
        import casadi as ca

        self.lqr = lqr
        self.settings = settings
        self.model, self.road, self.control_period = lqr.model, lqr.road, lqr.control_period
        n_steps = len(linear.a)
        horizon = settings.horizon
        q_diag, r = state_weights(weights)
        cost_to_go = riccati(linear, weights)[1]
        idx = list(TRACKED)
        i_sn, i_alpha = idx.index(SN), idx.index(ALPHA)
        veh = lqr.model.vehicle
        z_ref = lqr.z_ref
        n_x, n_u = len(idx), 2
        rows_per_step = 3 if settings.speed_margin is not None else 2  # rear, front axle (, speed)
        n_row = rows_per_step * horizon
        n_var = horizon * n_u + n_row  # actions, then one slack per constraint row
        i_v = idx.index(V)
        self._hess = np.zeros((n_steps, n_var, n_var))
        self._lin = np.zeros((n_steps, horizon * n_u, n_x))  # linear term of the actions = lin @ dz0
        edge_u = np.zeros((n_steps, n_row, horizon * n_u))
        self._row_x = np.zeros((n_steps, n_row, n_x))
        self._row_ref = np.zeros((n_steps, n_row))  # reference values of the rows at the predicted steps
        self._a_ref_next = np.zeros((n_steps, horizon * n_u))
        lo = np.tile([-self.road.right_width + settings.margin] * 2 + [-np.inf] * (rows_per_step - 2), horizon)
        hi = np.tile([self.road.left_width - settings.margin] * 2
                     + [-(settings.speed_margin or 0.0)] * (rows_per_step - 2), horizon)
        for k in range(n_steps):
            phi = np.eye(n_x)
            gam = np.zeros((n_x, horizon * n_u))
            hess = np.kron(np.eye(horizon), 2.0 * r)
            lin = np.zeros((horizon * n_u, n_x))
            for j in range(horizon):
                s = min(k + j, n_steps - 1)
                a_s, b_s = linear.a[s], linear.b[s]
                gam = a_s @ gam
                gam[:, j * n_u:(j + 1) * n_u] += b_s
                phi = a_s @ phi
                weight = cost_to_go[min(s + 1, n_steps)] if j == horizon - 1 else np.diag(q_diag)
                hess += 2.0 * gam.T @ weight @ gam
                lin += 2.0 * gam.T @ weight @ phi
                zr = z_ref[min(s + 1, n_steps)]
                cos_a, sin_a = np.cos(zr[ALPHA]), np.sin(zr[ALPHA])
                for axle, arm in enumerate((-veh.cg_to_rear, veh.cg_to_front)):
                    c = np.zeros(n_x)
                    c[i_sn], c[i_alpha] = 1.0, arm * cos_a
                    row = rows_per_step * j + axle
                    edge_u[k, row] = c @ gam
                    self._row_x[k, row] = c @ phi
                    self._row_ref[k, row] = zr[SN] + arm * sin_a
                if rows_per_step == 3:
                    row = rows_per_step * j + 2
                    edge_u[k, row] = gam[i_v]
                    self._row_x[k, row] = phi[i_v]
                self._a_ref_next[k, j * n_u:(j + 1) * n_u] = lqr.a_ref[s]
            self._hess[k, : horizon * n_u, : horizon * n_u] = 0.5 * (hess + hess.T)
            self._hess[k, horizon * n_u:, horizon * n_u:] = np.eye(n_row) * 2.0 * settings.slack[1]
            self._lin[k] = lin
        # constraint rows y = y_ref + E_u u + E_x dz0:  y - s <= hi  and  y + s >= lo
        n_con = 2 * n_row
        eye = np.eye(n_row)
        self._a_con = np.zeros((n_steps, n_con, n_var))
        self._a_con[:, :n_row, : horizon * n_u] = edge_u
        self._a_con[:, :n_row, horizon * n_u:] = -eye
        self._a_con[:, n_row:, : horizon * n_u] = edge_u
        self._a_con[:, n_row:, horizon * n_u:] = eye
        self._hi, self._lo = hi, lo
        self._g_slack = np.full(n_row, settings.slack[0])
        self._n_row = n_row
        pattern = {"h": ca.Sparsity.dense(n_var, n_var), "a": ca.Sparsity.dense(n_con, n_var)}
        options: dict = {"error_on_fail": False}
        if settings.solver == "qpoases":
            options.update(printLevel="none", sparse=False, hessian_type="posdef")
        elif settings.solver == "osqp":
            options.update(osqp={"verbose": False, "eps_abs": 1e-7, "eps_rel": 1e-7, "max_iter": 20000,
                                 "polish": True})
        self._solver = quiet_conic("mpc", settings.solver, pattern, options)
        self.calls = 0
        self.failures = 0

    def reset(self) -> None:
        pass

    def action(self, z: np.ndarray) -> np.ndarray:
        lqr = self.lqr
        ss = z[SS]
        k = int(np.clip(np.searchsorted(lqr.ss_ref, ss, side="right") - 1, 0, len(lqr.ss_ref) - 2))
        theta = float(np.clip((ss - lqr.ss_ref[k]) / (lqr.ss_ref[k + 1] - lqr.ss_ref[k]), 0.0, 1.0))
        z_ref = lqr.z_ref[k] + theta * (lqr.z_ref[k + 1] - lqr.z_ref[k])
        a_ref0 = lqr.a_ref[k] + theta * (lqr.a_ref[k + 1] - lqr.a_ref[k])
        dz = (z - z_ref)[list(TRACKED)]
        n_row = self._n_row
        a_ref = self._a_ref_next[k].copy()
        a_ref[:2] = a_ref0
        g = np.concatenate([self._lin[k] @ dz, self._g_slack])
        offset = self._row_ref[k] + self._row_x[k] @ dz
        inf = 1e20
        lba = np.concatenate([np.full(n_row, -inf), np.maximum(self._lo - offset, -inf)])
        uba = np.concatenate([self._hi - offset, np.full(n_row, inf)])
        lbx = np.concatenate([-1.0 - a_ref, np.zeros(n_row)])
        ubx = np.concatenate([1.0 - a_ref, np.full(n_row, inf)])
        self.calls += 1
        sol = self._solver(h=self._hess[k], g=g, a=self._a_con[k], lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        if not self._solver.stats()["success"]:
            self.failures += 1
            return np.clip(a_ref0 + lqr.gains[k] @ dz, -1.0, 1.0)
        du = np.asarray(sol["x"]).ravel()[:2]
        return np.clip(a_ref0 + du, -1.0, 1.0)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.action(state_from_obs(obs, self.model, self.road))


def make_mpc(tyre: int, layout: str, reference: EnvOptimum | None = None, weights: TrackerWeights | None = None,
             settings: MPCSettings | None = None, linear: Linearisation | None = None) -> MPCTracker:
    """The LTV-MPC of a cell around ``reference`` (by default the cell's tracker reference,
    :func:`~uturn_env.ocp.headroom.tracker_reference`: the shipped env optimum, or in the cells of
    :data:`~uturn_env.ocp.headroom.TUNED_HEADROOM` the env optimum with steer-rate headroom), with the LQR weights
    ``weights`` (the cell's ``TUNED`` by default) and ``settings`` (the cell's :data:`TUNED_MPC` by default);
    ``linear``: its :func:`~uturn_env.ocp.tracker.linearise` if already computed."""
    reference = reference if reference is not None else tracker_reference(tyre, layout)
    weights = weights or tuned_weights(tyre, layout)
    linear = linear if linear is not None else linearise(UTurnEnv(tyre, layout), reference)
    lqr = make_tracker(tyre, layout, reference, weights, linear)
    return MPCTracker(lqr, linear, weights, settings or mpc_settings(tyre, layout))


__all__ = ["HORIZON", "MARGIN", "MPC_GRID", "SLACK_PENALTY", "TUNED_MPC", "MPCSettings", "MPCTracker", "make_mpc",
           "mpc_settings"]
