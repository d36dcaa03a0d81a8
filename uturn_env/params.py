"""Parameters of the model: vehicle (Table 2), tyres (Table 1), layouts, driver limits (MODEL.md §9).

Every parameter set is a frozen dataclass with the unit of each field in its comment. Named presets:
``TYRES[1..4]``, ``LAYOUTS["fwd" | "rwd" | "awd"]`` and ``DRIVER_LIMITS``. A custom tyre or torque split is just
another instance (``Tyre(B=..., C=..., D=..., E=...)``, ``Layout("custom", drive_split=0.3)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any


def _check_finite(obj: object, positive: tuple[str, ...] = (), nonneg: tuple[str, ...] = ()) -> None:
    for f in fields(obj):  # type: ignore[arg-type]
        value = getattr(obj, f.name)
        if isinstance(value, str):
            continue
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{type(obj).__name__}.{f.name} must be a finite number, got {value!r}")
        if f.name in positive and not value > 0:
            raise ValueError(f"{type(obj).__name__}.{f.name} must be > 0, got {value!r}")
        if f.name in nonneg and not value >= 0:
            raise ValueError(f"{type(obj).__name__}.{f.name} must be >= 0, got {value!r}")


@dataclass(frozen=True)
class Vehicle:
    """Vehicle of Table 2 (MODEL.md §5)."""

    g: float = 9.81  # [m/s^2] gravity
    mass: float = 1300.0  # [kg] M
    yaw_inertia: float = 2000.0  # [kg m^2] IG
    cg_height: float = 0.50  # [m] h, centre-of-mass height
    cg_to_rear: float = 1.53  # [m] b, centre of mass -> rear axle
    cg_to_front: float = 0.96  # [m] a, centre of mass -> front axle
    axle_inertia: float = 1.8  # [kg m^2] IM, spin inertia of one axle
    wheel_radius: float = 0.28  # [m] r
    drag: float = 0.2107  # [kg/m] KD = rho Cx A / 2
    relaxation_length: float = 0.50  # [m] sigma_r, tyre relaxation length (all four forces)
    load_lag: float = 0.25  # [s] tau_N, suspension time lag of the vertical loads
    max_power: float = 110e3  # [W] Pmax, engine power
    brake_split: float = 0.4  # [-] kt while braking (gamma_t < 0): share of torque on the rear axle
    width: float = 1.8  # [m] body width, drawing only (not in the paper)

    def __post_init__(self) -> None:
        _check_finite(
            self,
            positive=("g", "mass", "yaw_inertia", "cg_to_rear", "cg_to_front", "axle_inertia", "wheel_radius",
                      "relaxation_length", "load_lag", "max_power", "width"),
            nonneg=("drag", "cg_height"),
        )
        if not 0.0 <= self.brake_split <= 1.0:
            raise ValueError(f"Vehicle.brake_split must be in [0, 1], got {self.brake_split!r}")

    @property
    def wheelbase(self) -> float:
        """[m] a + b."""
        return self.cg_to_front + self.cg_to_rear

    @property
    def weight(self) -> float:
        """[N] M g: the unit of every normalised force."""
        return self.mass * self.g

    @property
    def static_load_front(self) -> float:
        """[-] normalised static front load b / (a + b)."""
        return self.cg_to_rear / self.wheelbase

    @property
    def static_load_rear(self) -> float:
        """[-] normalised static rear load a / (a + b)."""
        return self.cg_to_front / self.wheelbase


@dataclass(frozen=True)
class Tyre:
    """Pacejka magic-formula coefficients of one tyre-road pair (Table 1), used for both slip directions."""

    B: float  # [-] stiffness factor
    C: float  # [-] shape factor
    D: float  # [-] peak friction coefficient
    E: float  # [-] curvature factor
    name: str = "custom"

    def __post_init__(self) -> None:
        _check_finite(self, positive=("B", "C", "D"))

    @property
    def stiffness(self) -> float:
        """[-] normalised slip stiffness B C D (dmu/dsigma at zero slip)."""
        return self.B * self.C * self.D


#: Table 1. Keyed by the paper's tyre number.
TYRES: dict[int, Tyre] = {
    1: Tyre(B=6.8488, C=1.4601, D=1.0, E=-3.6121, name="dry asphalt"),
    2: Tyre(B=11.415, C=1.4601, D=0.6, E=-0.20939, name="wet asphalt"),
    3: Tyre(B=15.289, C=1.0901, D=0.6, E=0.86215, name="dirt"),
    4: Tyre(B=1.5289, C=1.0901, D=0.6, E=-0.95084, name="gravel"),
}


@dataclass(frozen=True)
class Layout:
    """Drivetrain: share of the propulsive torque sent to the rear axle (kt in eq. 28)."""

    name: str
    drive_split: float  # [-] kt while driving (gamma_t > 0): 0 = FWD, 1 = RWD, 0.5 = AWD

    def __post_init__(self) -> None:
        _check_finite(self)
        if not 0.0 <= self.drive_split <= 1.0:
            raise ValueError(f"Layout.drive_split must be in [0, 1], got {self.drive_split!r}")


LAYOUTS: dict[str, Layout] = {
    "fwd": Layout("fwd", 0.0),
    "rwd": Layout("rwd", 1.0),
    "awd": Layout("awd", 0.5),
}


@dataclass(frozen=True)
class DriverLimits:
    """Magnitude and bandwidth limits of the driver (eqs. 30-32; values of MODEL.md §9, not in the paper)."""

    max_steer: float = math.radians(30.0)  # [rad] delta_max, road-wheel angle
    max_steer_rate: float = 1.0  # [rad/s] road-wheel steer rate
    max_torque_rate: float = 1.0  # [m/s] rate of the normalised total torque gamma_t
    max_torque: float = 1.0  # [m] upper bound of gamma_t (propulsion; the power limit binds first)
    min_torque: float = -1.0  # [m] lower bound of gamma_t (braking; the tyres bind first)

    def __post_init__(self) -> None:
        _check_finite(self, positive=("max_steer", "max_steer_rate", "max_torque_rate", "max_torque"))
        if not self.min_torque < 0:
            raise ValueError(f"DriverLimits.min_torque must be < 0, got {self.min_torque!r}")
        if not self.max_steer < math.pi / 2:
            raise ValueError(f"DriverLimits.max_steer must be < pi/2 rad, got {self.max_steer!r}")


DRIVER_LIMITS = DriverLimits()


@dataclass(frozen=True)
class Guards:
    """Numerical guards of MODEL.md §11. Inactive in the normal operating range, where the equations are exact."""

    min_speed: float = 0.5  # [m/s] floor of V in g/V (eq. 2) and of the relaxation speed V cos(beta) (eqs. 19-22)
    min_wheel_speed: float = 0.1  # [m/s] floor of omega r in the slip denominators (eq. 14, locked wheel)
    slip_epsilon: float = 1e-8  # [-] sigma = sqrt(sx^2 + sy^2 + eps^2): smooth at zero slip, exact to 1e-16 elsewhere
    min_axle_speed: float = 1.0  # [rad/s] floor of the driven spin in the power limit (eq. 33)
    torque_switch_width: float = 0.0  # [m] 0: exact drive/brake switch of kt (eq. 28); > 0: tanh blend (optimiser)


GUARDS = Guards()


@dataclass(frozen=True)
class Model:
    """Everything the equations need: one cell of the benchmark."""

    tyre: Tyre
    layout: Layout
    vehicle: Vehicle = field(default_factory=Vehicle)
    limits: DriverLimits = DRIVER_LIMITS
    guards: Guards = GUARDS


TyreLike = int | Tyre
LayoutLike = str | Layout


def get_tyre(tyre: TyreLike) -> Tyre:
    """A tyre preset by number (1-4) or a custom :class:`Tyre`; clear error otherwise."""
    if isinstance(tyre, Tyre):
        return tyre
    if isinstance(tyre, (int, str)) and not isinstance(tyre, bool):
        try:
            key = int(tyre)
        except ValueError:
            key = -1
        if key in TYRES and str(tyre).strip() == str(key):
            return TYRES[key]
    raise ValueError(f"unknown tyre {tyre!r}: allowed are 1, 2, 3, 4 ({', '.join(t.name for t in TYRES.values())}) "
                     "or a uturn_env.Tyre instance")


def get_layout(layout: LayoutLike) -> Layout:
    """A layout preset by name ('fwd', 'rwd', 'awd', any case) or a custom :class:`Layout`."""
    if isinstance(layout, Layout):
        return layout
    if isinstance(layout, str) and layout.lower() in LAYOUTS:
        return LAYOUTS[layout.lower()]
    raise ValueError(f"unknown layout {layout!r}: allowed are 'fwd', 'rwd', 'awd' or a uturn_env.Layout instance")


def make_model(tyre: TyreLike, layout: LayoutLike, vehicle: Vehicle | None = None,
               limits: DriverLimits | None = None) -> Model:
    """Build the :class:`Model` of one cell from presets or custom instances."""
    if vehicle is not None and not isinstance(vehicle, Vehicle):
        raise ValueError(f"vehicle must be a uturn_env.Vehicle, got {vehicle!r}")
    if limits is not None and not isinstance(limits, DriverLimits):
        raise ValueError(f"limits must be a uturn_env.DriverLimits, got {limits!r}")
    return Model(tyre=get_tyre(tyre), layout=get_layout(layout), vehicle=vehicle or Vehicle(),
                 limits=limits or DRIVER_LIMITS)


@dataclass(frozen=True)
class Perturbation:
    """A variation of a cell's model: vehicle mass, yaw inertia and tyre peak friction D scaled (the robustness test
    models of the leaderboard, :mod:`uturn_env.robustness`, and the randomised training models of the drivers)."""

    name: str
    mass_scale: float = 1.0
    friction_scale: float = 1.0
    inertia_scale: float = 1.0

    def __post_init__(self) -> None:
        _check_finite(self, positive=("mass_scale", "friction_scale", "inertia_scale"))

    def env_kwargs(self, tyre: TyreLike) -> dict[str, Any]:
        """``tyre`` and ``vehicle`` arguments of :class:`uturn_env.UTurnEnv` for this variation of surface ``tyre``."""
        base, vehicle = get_tyre(tyre), Vehicle()
        return {"tyre": replace(base, D=base.D * self.friction_scale),
                "vehicle": replace(vehicle, mass=vehicle.mass * self.mass_scale,
                                   yaw_inertia=vehicle.yaw_inertia * self.inertia_scale)}
