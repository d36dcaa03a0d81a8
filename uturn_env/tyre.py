"""Tyre forces: Pacejka magic formula and combined slip by the similarity method (MODEL.md §3, eqs. 10-18).

Written once for every backend (see :mod:`uturn_env.backend`).
"""

from __future__ import annotations

from typing import Any

from .backend import NUMPY
from .params import Guards, Tyre


def magic_formula(sigma: Any, tyre: Tyre, ops: Any = NUMPY) -> Any:
    """Friction coefficient mu(sigma) = D sin(C arctan(B sigma - E (B sigma - arctan(B sigma))))."""
    b_sigma = tyre.B * sigma
    return tyre.D * ops.sin(tyre.C * ops.arctan(b_sigma - tyre.E * (b_sigma - ops.arctan(b_sigma))))


def theoretical_slips(vx: Any, vy: Any, wheel_speed: Any, guards: Guards, ops: Any = NUMPY) -> tuple[Any, Any]:
    """Theoretical slips (eq. 14) from the wheel-centre velocity (vx, vy) in the wheel frame and omega r.

    sigma_x = kappa / (1 + kappa) and sigma_y = tan(lambda) / (1 + kappa) with the practical slips of eqs. 10-13;
    algebraically sigma_x = (omega r - vx) / (omega r) and sigma_y = -vy / (omega r), which stays finite for a
    locked wheel or a car at 90 deg of drift (MODEL.md §11). omega r is floored at ``guards.min_wheel_speed``
    (only active below 0.1 m/s of wheel speed, i.e. a locked wheel).
    """
    denominator = ops.fmax(wheel_speed, guards.min_wheel_speed)
    return (wheel_speed - vx) / denominator, -vy / denominator


def combined_slip_forces(vx: Any, vy: Any, wheel_speed: Any, load: Any, tyre: Tyre, guards: Guards,
                         ops: Any = NUMPY) -> tuple[Any, Any]:
    """Steady-state normalised (longitudinal, lateral) tyre forces s0, f0 of one axle (eqs. 14-18)."""
    sigma_x, sigma_y = theoretical_slips(vx, vy, wheel_speed, guards, ops)
    # (14) combined slip; the epsilon keeps sqrt differentiable at zero slip and is below double precision otherwise
    sigma = ops.sqrt(sigma_x * sigma_x + sigma_y * sigma_y + guards.slip_epsilon**2)
    mu_over_sigma = magic_formula(sigma, tyre, ops) / sigma
    # (15, 16) mu_s = (sigma_x / sigma) mu(sigma), mu_f = (sigma_y / sigma) mu(sigma); (17, 18) times the load
    return load * sigma_x * mu_over_sigma, load * sigma_y * mu_over_sigma


def practical_slips(vx: Any, vy: Any, wheel_speed: Any, ops: Any = NUMPY) -> tuple[Any, Any]:
    """Practical slips (kappa, lambda) of eqs. 10-13, for reporting (singular when vx = 0)."""
    return (wheel_speed - vx) / vx, -ops.arctan(vy / vx)
