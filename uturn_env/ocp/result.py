"""The result of a solve and its file format: :class:`OCPResult`, ``save``/:func:`load`, the shipped optima.

The OCP's variables (:data:`OCP_NAMES`) are the 13 vehicle states other than ss (the independent variable), the
driver states delta and gamma_t, and the time t. An :class:`OCPResult` holds the 14 MODEL.md states, delta and
gamma_t on the solution points, and the rates on each mesh interval; it is written as one ``.npz``
(:data:`FILE_FORMAT`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..dynamics import N_STATES, SS, STATE_NAMES
from ..files import atomic_path, read_npz
from ..params import TYRES, DriverLimits

SUCCESS_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
FILE_FORMAT = 1  # version of the .npz layout written by OCPResult.save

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
    #: [s] CPU time of the solver call (this process) and of it in NLP function evaluations (t_proc_nlp_*), for
    #: the benchmark's "where the time goes"; not saved (nan for a loaded result).
    solver_cpu_time: float = math.nan
    function_cpu_time: float = math.nan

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
        arrays = {name: getattr(self, name) for name in _ARRAY_FIELDS}
        scalars = {name: np.asarray(getattr(self, name)) for name in _SCALAR_FIELDS}
        limits = np.array([getattr(self.limits, k) for k in _LIMIT_FIELDS])
        with atomic_path(path) as tmp:
            np.savez(tmp, format=np.asarray(FILE_FORMAT), state_names=np.asarray(STATE_NAMES),
                     limits=limits, **arrays, **scalars)  # type: ignore[arg-type]
        return path


_ARRAY_FIELDS = ("ss", "t", "states", "steer", "torque", "mesh", "steer_rate", "torque_rate")
_SCALAR_FIELDS = ("tyre", "layout", "manoeuvre_time", "exit_speed", "status", "success", "iterations", "wall_time",
                  "degree", "transcription")
_LIMIT_FIELDS = ("max_steer", "max_steer_rate", "max_torque_rate", "max_torque", "min_torque")


def load(path: str | os.PathLike) -> OCPResult:
    """Read an :class:`OCPResult` written by :meth:`OCPResult.save`; ValueError on a corrupt or foreign file."""
    path = Path(path)
    content = read_npz(path, "OCP result")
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
