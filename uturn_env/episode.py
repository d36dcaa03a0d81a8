"""Episode rules shared by :class:`~uturn_env.env.UTurnEnv` and :class:`~uturn_env.vector.UTurnVectorEnv`.

Each function is written once against a backend (CasADi for the compiled control step, ``NUMPY`` for arrays of N
cars, ``MATH`` for one car as Python floats), so the single and the batched env apply literally the same rules: the
rate-limited driver, the observation, the road boundaries (eqs. 34-35), the finish interpolation, the termination
reasons and the reward.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from .dynamics import (
    ALPHA,
    BETA,
    F_F,
    F_R,
    N_F,
    N_R,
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
    engine_torque_cap,
)
from .params import DriverLimits, Model
from .road import Road

#: Distances ahead [m] at which the observation previews the road curvature.
PREVIEW_DISTANCES = (0.0, 5.0, 10.0, 15.0, 20.0, 30.0, 40.0)
CURVATURE_SCALE = 10.0  # [m] curvature is observed as K * 10 m (1 on the paper's arc)
SPEED_SCALE = 30.0  # [m/s]
YAW_RATE_SCALE = 2.0  # [rad/s]

#: Termination reasons, in ``info["termination"]`` (single env) / as integer codes (batched env).
RUNNING, FINISHED, OFF_ROAD, STALLED, SPUN_OUT, WRONG_WAY, DIVERGED = 0, 1, 2, 3, 4, 5, 6
TERMINATION_NAMES = ("running", "finished", "off_road", "stalled", "spun_out", "wrong_way", "diverged")
STALL_SPEED = 1.0  # [m/s] below this the car has stalled
SPIN_OUT_DRIFT = math.pi / 2  # [rad] |beta| beyond 90 deg: sliding sideways or backwards
WRONG_WAY_DISTANCE = -5.0  # [m] behind the start line

OBSERVATION_LABELS = (
    ("speed V / 30 m/s", "-"), ("drift angle beta", "rad"), ("yaw rate Omega / 2 rad/s", "-"),
    ("rear longitudinal slip (omegaR r - Vx) / max(omegaR r, Vx)", "-"),
    ("front longitudinal slip (omegaF r - Vx) / max(omegaF r, Vx)", "-"),
    ("rear lateral force fR", "M g"), ("front lateral force fF", "M g"),
    ("rear longitudinal force sR", "M g"), ("front longitudinal force sF", "M g"),
    ("rear vertical load nR", "M g"), ("front vertical load nF", "M g"),
    ("lateral offset sn / half-width", "-"), ("rear axle offset (sn - b sin alpha) / half-width", "-"),
    ("front axle offset (sn + a sin alpha) / half-width", "-"),
    ("sin of relative heading alpha", "-"), ("cos of relative heading alpha", "-"),
    ("steer delta / delta_max", "-"), ("torque gamma_t / gamma_max", "-"),
    ("power-limit headroom (cap - gamma_t) / gamma_max, clipped to [0, 1]", "-"),
    ("distance to go / road length", "-"),
) + tuple((f"curvature K(ss + {d:g} m) * 10 m", "-") for d in PREVIEW_DISTANCES)
OBSERVATION_SIZE = len(OBSERVATION_LABELS)


def observation_bounds(model: Model, road: Road) -> tuple[list[float], list[float]]:
    """Finite (low, high) of every observation entry; observations are clipped to them (far outside the range
    any car on the road reaches, so clipping only acts on terminal states of crashed cars)."""
    k_max = max(max(abs(k) for _, k in road.segments) * CURVATURE_SCALE, 1.0)
    torque_low = model.limits.min_torque / model.limits.max_torque
    low = [0.0, -math.pi, -10.0, -2.0, -2.0] + [-5.0] * 4 + [-1.0, -1.0] + [-5.0] * 3 + [-1.0, -1.0]
    high = [5.0, math.pi, 10.0, 2.0, 2.0] + [5.0] * 4 + [2.0, 2.0] + [5.0] * 3 + [1.0, 1.0]
    low += [-1.0, torque_low, 0.0, -1.0] + [-k_max] * len(PREVIEW_DISTANCES)
    high += [1.0, 1.0, 1.0, 2.0] + [k_max] * len(PREVIEW_DISTANCES)
    return low, high


def driver_rates(steer: Any, torque: Any, action0: Any, action1: Any, limits: DriverLimits, dt: float,
                 ops: Any) -> tuple[Any, Any]:
    """Steer and torque rates over one control period (eqs. 30-32): action in [-1, 1] scales the rate limits,
    and the rate is cut so that delta stays in [-delta_max, delta_max] and gamma_t in [gamma_min, gamma_max]."""
    steer_end = ops.fmin(ops.fmax(steer + action0 * limits.max_steer_rate * dt, -limits.max_steer), limits.max_steer)
    torque_end = ops.fmin(ops.fmax(torque + action1 * limits.max_torque_rate * dt, limits.min_torque),
                          limits.max_torque)
    return (steer_end - steer) / dt, (torque_end - torque) / dt


def axle_offsets(z: Sequence[Any], model: Model, ops: Any) -> tuple[Any, Any]:
    """Lateral offsets [m] of the rear and front axle centres: sn - b sin(alpha), sn + a sin(alpha) (eqs. 34-35)."""
    sin_a = ops.sin(z[ALPHA])
    return z[SN] - model.vehicle.cg_to_rear * sin_a, z[SN] + model.vehicle.cg_to_front * sin_a


def drive_spin(z: Sequence[Any], model: Model) -> Any:
    """The torque-weighted axle spin of eq. 33 while driving, kt omegaR + (1 - kt) omegaF with kt the layout's
    drive split [rad/s] (linear in the spins: also their derivatives)."""
    kt = model.layout.drive_split
    return kt * z[OMEGA_R] + (1.0 - kt) * z[OMEGA_F]


def power_cap(z: Sequence[Any], model: Model, ops: Any) -> Any:
    """Largest propulsive gamma_t [m] the engine can deliver at the current axle spins (eq. 33)."""
    return engine_torque_cap(drive_spin(z, model), model, ops)


def _slip(wheel_speed: Any, vx: Any, ops: Any) -> Any:
    return (wheel_speed - vx) / ops.fmax(ops.fmax(ops.fabs(wheel_speed), ops.fabs(vx)), 1.0)


def observe(z: Sequence[Any], model: Model, road: Road, ops: Any) -> list[Any]:
    """The scaled observation vector (see OBSERVATION_LABELS), one entry per row."""
    veh, limits = model.vehicle, model.limits
    r = veh.wheel_radius
    half_width = 0.5 * (road.left_width + road.right_width)
    speed, drift = z[V], z[BETA]
    vx_rear = speed * ops.cos(drift)
    vx_front = speed * ops.cos(drift - z[STEER]) + z[OMEGA] * veh.cg_to_front * ops.sin(z[STEER])
    rear_offset, front_offset = axle_offsets(z, model, ops)
    headroom = ops.fmin(ops.fmax((power_cap(z, model, ops) - z[TORQUE]) / limits.max_torque, 0.0), 1.0)
    obs = [
        speed / SPEED_SCALE, drift, z[OMEGA] / YAW_RATE_SCALE,
        _slip(z[OMEGA_R] * r, vx_rear, ops), _slip(z[OMEGA_F] * r, vx_front, ops),
        z[F_R], z[F_F], z[S_R], z[S_F], z[N_R], z[N_F],
        z[SN] / half_width, rear_offset / half_width, front_offset / half_width,
        ops.sin(z[ALPHA]), ops.cos(z[ALPHA]),
        z[STEER] / limits.max_steer, z[TORQUE] / limits.max_torque, headroom,
        (road.length - z[SS]) / road.length,
    ]
    obs += [road.curvature(z[SS] + d, ops) * CURVATURE_SCALE for d in PREVIEW_DISTANCES]
    return obs


def edge_distance(z: Sequence[Any], model: Model, road: Road, ops: Any) -> Any:
    """[m] distance of the nearer axle centre to the nearer road edge (eqs. 34-35): negative once the car is off
    the road (the ``off_road`` rule of :func:`termination`)."""
    rear_offset, front_offset = axle_offsets(z, model, ops)
    return ops.fmin(road.left_width - ops.fmax(rear_offset, front_offset),
                    ops.fmin(rear_offset, front_offset) + road.right_width)


def termination(z: Sequence[Any], model: Model, road: Road, ops: Any) -> Any:
    """Termination code after a step: FINISHED beats the failures; RUNNING (0) while the episode goes on."""
    rear_offset, front_offset = axle_offsets(z, model, ops)
    low, high = -road.right_width, road.left_width
    off_road = ops.any_of(rear_offset < low, rear_offset > high, front_offset < low, front_offset > high)
    code = ops.if_else(z[SS] < WRONG_WAY_DISTANCE, WRONG_WAY, RUNNING)
    code = ops.if_else(ops.fabs(z[BETA]) > SPIN_OUT_DRIFT, SPUN_OUT, code)
    code = ops.if_else(z[V] < STALL_SPEED, STALLED, code)
    code = ops.if_else(off_road, OFF_ROAD, code)
    return ops.if_else(z[SS] >= road.length, FINISHED, code)


def finish_fraction(ss_before: Any, ss_after: Any, finish: float, ops: Any) -> Any:
    """Fraction of the last step at which the car crossed the finish line (linear in ss), in [0, 1]."""
    gained = ops.fmax(ss_after - ss_before, 1e-12)
    return ops.fmin(ops.fmax((finish - ss_before) / gained, 0.0), 1.0)


def step_reward(ss_before: Any, ss_after: Any, code: Any, frac: Any, dt: float, road: Road, progress_weight: float,
                reference_speed: float, crash_penalty: float, ops: Any) -> tuple[Any, Any, Any]:
    """The reward's parts of one step (UTurnEnv docstring, Rewards): time -frac dt, potential-based progress
    w (min(ss', L) - min(ss, L)) / v_ref, and -crash_penalty on a failure termination."""
    length = road.length
    reward_time = -frac * dt
    progress = ops.fmin(ss_after, length) - ops.fmin(ss_before, length)
    reward_progress = progress_weight * progress / reference_speed
    reward_penalty = ops.if_else(code > FINISHED, -crash_penalty, 0.0)
    return reward_time, reward_progress, reward_penalty


def control_rates(z: Sequence[Any], action: Sequence[Any], model: Model, dt: float, ops: Any) -> list[Any]:
    """Start of a control step: the driver rates the action commands (see :func:`driver_rates`)."""
    a0 = ops.fmin(ops.fmax(action[0], -1.0), 1.0)
    a1 = ops.fmin(ops.fmax(action[1], -1.0), 1.0)
    return list(driver_rates(z[STEER], z[TORQUE], a0, a1, model.limits, dt, ops))


def control_outcome(before: Sequence[Any], after: Sequence[Any], model: Model, road: Road,
                    ops: Any) -> tuple[list[Any], list[Any], Any, Any]:
    """End of a control step: (state with gamma_t capped by the engine power (eq. 33, no wind-up), clipped
    observation, termination code, fraction of the step before the finish line)."""
    z = list(after)
    z[TORQUE] = ops.if_else(z[TORQUE] > 0, ops.fmin(z[TORQUE], power_cap(z, model, ops)), z[TORQUE])
    low, high = observation_bounds(model, road)
    obs = [ops.fmin(ops.fmax(o, lo), hi) for o, lo, hi in zip(observe(z, model, road, ops), low, high)]
    code = termination(z, model, road, ops)
    frac = ops.if_else(code == FINISHED, finish_fraction(before[SS], z[SS], road.length, ops), 1.0)
    return z, obs, code, frac
