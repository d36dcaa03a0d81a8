"""The 14 equations of motion of MODEL.md §3, written once for every backend.

``derivatives(x, u, model, curvature)`` returns dx/dt as a list of 14 entries in MODEL.md order. ``x`` is any
sequence of 14 entries (floats, numpy arrays of N cars, or CasADi symbols) and ``u = (steer, torque)``. The env,
the batched env, the generated C code and the optimal-control problem all evaluate these same lines.

Departures from the paper, all of them numerical guards that are inactive in the normal operating range (MODEL.md
§11), where the equations equal the paper's to double precision:

* slips in the algebraic form sigma = (omega r - v) / (omega r) with omega r floored at 0.1 m/s (locked wheel);
* V floored at 0.5 m/s in g/V (eq. 2) and V cos(beta) floored at 0.5 m/s in the relaxation rate (eqs. 19-22);
* (in the simulator, not here) a braking torque stops a wheel but never spins it backwards: see
  :func:`uturn_env.simulate.rk4_substep`;
* 1 - sn K floored at 0.05 in the curvilinear coordinates (only reachable far off the road);
* optionally (``guards.torque_switch_width`` > 0, the optimiser only) a smooth drive/brake torque split.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from .backend import ops_for
from .params import Model
from .tyre import combined_slip_forces

#: Names of the 14 states, MODEL.md order; SI units in STATE_UNITS.
STATE_NAMES = ("V", "beta", "Omega", "omegaR", "omegaF", "fR", "fF", "sR", "sF", "nR", "nF", "ss", "sn", "alpha")
STATE_UNITS = ("m/s", "rad", "rad/s", "rad/s", "rad/s", "-", "-", "-", "-", "-", "-", "m", "m", "rad")
(V, BETA, OMEGA, OMEGA_R, OMEGA_F, F_R, F_F, S_R, S_F, N_R, N_F, SS, SN, ALPHA) = range(14)
N_STATES = 14
#: The simulated state z appends the driver state to the 14: steer delta [rad] and total torque gamma_t [m].
STEER, TORQUE = N_STATES, N_STATES + 1
N_SIM = N_STATES + 2

MIN_ROAD_FACTOR = 0.05  # [-] floor of 1 - sn K (guard, far off the road only)


def rear_share(torque: Any, model: Model, ops: Any) -> Any:
    """kt of eq. 28: the layout's drive split while driving (gamma_t > 0), the brake split while braking.

    An exact switch by default. With ``guards.torque_switch_width`` > 0 the switch is the smooth blend
    brake + (drive - brake) (1 + tanh(gamma_t / width)) / 2, which the optimiser uses: the exact switch puts a kink
    in kt gamma_t at gamma_t = 0 that stalls IPOPT's convergence wherever the optimal torque changes sign.
    """
    drive, brake = model.layout.drive_split, model.vehicle.brake_split
    width = model.guards.torque_switch_width
    if width > 0:
        return brake + (drive - brake) * 0.5 * (1.0 + ops.tanh(torque / width))
    return ops.if_else(torque > 0, drive, brake)


def torque_split(torque: Any, model: Model, ops: Any) -> tuple[Any, Any]:
    """Rear and front axle torques (eq. 28): kt = layout split while driving, brake split while braking."""
    kt = rear_share(torque, model, ops)
    return kt * torque, (1.0 - kt) * torque


def driven_spin(torque: Any, omega_rear: Any, omega_front: Any, model: Model, ops: Any) -> Any:
    """Torque-weighted axle spin kt omegaR + (1 - kt) omegaF [rad/s]: power = gamma_t * this * M g (eq. 33)."""
    kt = rear_share(torque, model, ops)
    return kt * omega_rear + (1.0 - kt) * omega_front


def engine_torque_cap(spin: Any, model: Model, ops: Any) -> Any:
    """Eq. 33 solved for gamma_t: the largest propulsive torque [m] at the torque-weighted axle spin ``spin``
    [rad/s], Pmax / (M g spin), with the spin floored at ``guards.min_axle_speed``."""
    vehicle = model.vehicle
    return vehicle.max_power / (vehicle.mass * vehicle.g * ops.fmax(spin, model.guards.min_axle_speed))


def power_limited_torque(torque: Any, omega_rear: Any, omega_front: Any, model: Model, ops: Any = None) -> Any:
    """The propulsive torque the engine can deliver: min(gamma_t, Pmax / (M g (kt omegaR + (1 - kt) omegaF))).

    Enforces eq. 33 in the simulator; braking (gamma_t <= 0) is not limited. The optimiser imposes eq. 33 as a
    constraint instead, so there this function is the identity on feasible points.
    """
    ops = ops or ops_for(torque, omega_rear, omega_front)
    cap = engine_torque_cap(driven_spin(torque, omega_rear, omega_front, model, ops), model, ops)
    return ops.if_else(torque > 0, ops.fmin(torque, cap), torque)


def wheel_velocities(x: Sequence[Any], steer: Any, model: Model, ops: Any) -> tuple[Any, Any, Any, Any]:
    """Wheel-centre velocities in each wheel's frame: (vx_rear, vy_rear, vx_front, vy_front) [m/s]."""
    vehicle = model.vehicle
    speed, drift, yaw_rate = x[V], x[BETA], x[OMEGA]
    vx_rear = speed * ops.cos(drift)
    vy_rear = speed * ops.sin(drift) - yaw_rate * vehicle.cg_to_rear
    vx_front = speed * ops.cos(drift - steer) + yaw_rate * vehicle.cg_to_front * ops.sin(steer)
    vy_front = speed * ops.sin(drift - steer) + yaw_rate * vehicle.cg_to_front * ops.cos(steer)
    return vx_rear, vy_rear, vx_front, vy_front


def steady_tyre_forces(x: Sequence[Any], steer: Any, model: Model, ops: Any) -> tuple[Any, Any, Any, Any]:
    """Steady-state forces (fR0, fF0, sR0, sF0) the relaxed forces tend to (eqs. 10-18)."""
    vehicle, guards = model.vehicle, model.guards
    vx_rear, vy_rear, vx_front, vy_front = wheel_velocities(x, steer, model, ops)
    r = vehicle.wheel_radius
    s_rear0, f_rear0 = combined_slip_forces(vx_rear, vy_rear, x[OMEGA_R] * r, x[N_R], model.tyre, guards, ops)
    s_front0, f_front0 = combined_slip_forces(vx_front, vy_front, x[OMEGA_F] * r, x[N_F], model.tyre, guards, ops)
    return f_rear0, f_front0, s_rear0, s_front0


def derivatives(x: Sequence[Any], u: Sequence[Any], model: Model, curvature: Any, ops: Any = None) -> list[Any]:
    """dx/dt of the 14-state model (MODEL.md §3) in MODEL.md order and SI units.

    Args:
        x: the 14 states (V, beta, Omega, omegaR, omegaF, fR, fF, sR, sF, nR, nF, ss, sn, alpha).
        u: (steer delta [rad], total torque gamma_t [m], normalised by M g) as applied to the wheels.
        model: parameters of the cell (:class:`uturn_env.params.Model`).
        curvature: road curvature K [1/m] at ss (> 0 for a left turn).
        ops: backend; picked from the inputs when omitted.
    """
    steer, torque = u[0], u[1]
    ops = ops or ops_for(*x, steer, torque, curvature)
    veh, guards = model.vehicle, model.guards
    g, mass, a, b, h = veh.g, veh.mass, veh.cg_to_front, veh.cg_to_rear, veh.cg_height
    speed, drift, yaw_rate = x[V], x[BETA], x[OMEGA]
    f_rear, f_front, s_rear, s_front = x[F_R], x[F_F], x[S_R], x[S_F]
    sn, alpha = x[SN], x[ALPHA]

    cos_b, sin_b = ops.cos(drift), ops.sin(drift)
    cos_db, sin_db = ops.cos(steer - drift), ops.sin(steer - drift)
    cos_d, sin_d = ops.cos(steer), ops.sin(steer)
    safe_speed = ops.fmax(speed, guards.min_speed)

    # (1) speed; (2) drift -- the paper prints fF cos(beta) in eq. 2, the rear lateral force is fR cos(beta)
    d_speed = (g * (s_front * cos_db - f_front * sin_db + s_rear * cos_b + f_rear * sin_b)
               - veh.drag * speed * speed * cos_b**3 / mass)
    d_drift = (-yaw_rate + g / safe_speed * (s_front * sin_db + f_front * cos_db - s_rear * sin_b + f_rear * cos_b)
               + veh.drag * speed * sin_b * cos_b**2 / mass)
    # (3) yaw
    d_yaw_rate = mass * g / veh.yaw_inertia * (a * (f_front * cos_d + s_front * sin_d) - b * f_rear)

    # (28) torque split; (4, 5) wheel spin
    torque_rear, torque_front = torque_split(torque, model, ops)
    r = veh.wheel_radius
    d_omega_rear = (torque_rear - r * s_rear) * mass * g / veh.axle_inertia
    d_omega_front = (torque_front - r * s_front) * mass * g / veh.axle_inertia

    # (6-9) load transfer with the suspension lag
    long_force = s_front * cos_d - f_front * sin_d + s_rear
    d_load_rear = (a / (a + b) + h * long_force / (a + b) - x[N_R]) / veh.load_lag
    d_load_front = (b / (a + b) - h * long_force / (a + b) - x[N_F]) / veh.load_lag

    # (10-18) steady-state forces, (19-22) relaxation at rate V cos(beta) / sigma_r (floored, guard)
    f_rear0, f_front0, s_rear0, s_front0 = steady_tyre_forces(x, steer, model, ops)
    relax = ops.fmax(speed * cos_b, guards.min_speed) / veh.relaxation_length
    d_f_rear = (f_rear0 - f_rear) * relax
    d_f_front = (f_front0 - f_front) * relax
    d_s_rear = (s_rear0 - s_rear) * relax
    d_s_front = (s_front0 - s_front) * relax

    # (23-25) curvilinear road coordinates
    heading = alpha + drift
    d_ss = speed * ops.cos(heading) / ops.fmax(1.0 - sn * curvature, MIN_ROAD_FACTOR)
    d_sn = speed * ops.sin(heading)
    d_alpha = yaw_rate - curvature * d_ss

    return [d_speed, d_drift, d_yaw_rate, d_omega_rear, d_omega_front, d_f_rear, d_f_front, d_s_rear, d_s_front,
            d_load_rear, d_load_front, d_ss, d_sn, d_alpha]


def trim_state(speed: float, model: Model, sn: float = 0.0, alpha: float = 0.0, ss: float = 0.0) -> list[float]:
    """Start state of Table 3: straight running at ``speed`` [m/s], free-rolling wheels, static loads, no forces."""
    veh = model.vehicle
    spin = speed / veh.wheel_radius
    return [speed, 0.0, 0.0, spin, spin, 0.0, 0.0, 0.0, 0.0, veh.static_load_rear, veh.static_load_front,
            ss, sn, alpha]
