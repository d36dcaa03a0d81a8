"""Time integration of the model with the driver state (steer, torque) and the rate-limited driver.

The simulated state ``z`` is the 14 states of MODEL.md followed by the driver state (delta [rad], gamma_t [m]);
the driver commands their rates, held constant over each substep. One RK4 substep is written once, backend-generic,
on top of :func:`uturn_env.dynamics.derivatives`. Two evaluators share it:

* ``"c"``: CasADi turns the substep into C, which is compiled once per model into a small shared library (cached
  on disk) and called through ctypes, for single cars and batches alike (OpenMP over the batch);
* ``"numpy"``: the same Python expressions evaluated on numpy arrays of shape (N,) -- the reference, and the
  fallback where no C compiler is available.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .backend import NUMPY, CasadiOps
from .dynamics import N_STATES, OMEGA_F, OMEGA_R, SS, derivatives, power_limited_torque
from .params import Model
from .road import Road

STEER, TORQUE = N_STATES, N_STATES + 1  # indices of the driver state in z
N_SIM = N_STATES + 2  # length of z


def augmented_derivatives(z: Sequence[Any], rates: Sequence[Any], model: Model, road: Road, ops: Any) -> list[Any]:
    """dz/dt: the vehicle with the power-limited torque (eq. 33) and the driver state moving at ``rates``."""
    torque = power_limited_torque(z[TORQUE], z[OMEGA_R], z[OMEGA_F], model, ops)
    dx = derivatives(z[:N_STATES], (z[STEER], torque), model, road.curvature(z[SS], ops), ops)
    return dx + [rates[0], rates[1]]


def rk4_substep(z: Sequence[Any], rates: Sequence[Any], h: float, model: Model, road: Road, ops: Any) -> list[Any]:
    """One classical Runge-Kutta step of length h [s], then the brake lock.

    Brake lock (a departure from the paper's eqs. 4-5, which would let a braking torque spin a wheel backwards):
    while braking, a wheel that was turning forwards stops at omega = 0 instead of crossing it, the way a friction
    brake locks a wheel. A projection, not a stiff smooth term, so the equations stay exact everywhere else.
    """
    k1 = augmented_derivatives(z, rates, model, road, ops)
    z2 = [zi + 0.5 * h * ki for zi, ki in zip(z, k1)]
    k2 = augmented_derivatives(z2, rates, model, road, ops)
    z3 = [zi + 0.5 * h * ki for zi, ki in zip(z, k2)]
    k3 = augmented_derivatives(z3, rates, model, road, ops)
    z4 = [zi + h * ki for zi, ki in zip(z, k3)]
    k4 = augmented_derivatives(z4, rates, model, road, ops)
    out = [zi + h / 6.0 * (a + 2.0 * b + 2.0 * c + d) for zi, a, b, c, d in zip(z, k1, k2, k3, k4)]
    for i in (OMEGA_R, OMEGA_F):
        locks = (out[TORQUE] < 0) * (z[i] >= 0)
        out[i] = ops.if_else(locks, ops.fmax(out[i], 0.0), out[i])
    return out


# ----------------------------------------------------------------------------------------------------- C backend
_WRAPPER = r"""
#include <stdlib.h>
#ifdef _OPENMP
#include <omp.h>
#endif
int uturn_batch(long n, int n_sub, const double* z, const double* rates, double* out) {
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  if (uturn_substep_work(&sz_arg, &sz_res, &sz_iw, &sz_w)) return 1;
  int failed = 0;
#pragma omp parallel if (n >= 256) reduction(|:failed)
  {
    const double** arg = (const double**)malloc(sizeof(double*) * (sz_arg > 2 ? sz_arg : 2));
    double** res = (double**)malloc(sizeof(double*) * (sz_res > 1 ? sz_res : 1));
    casadi_int* iw = (casadi_int*)malloc(sizeof(casadi_int) * (sz_iw > 0 ? sz_iw : 1));
    double* w = (double*)malloc(sizeof(double) * (sz_w > 0 ? sz_w : 1));
    double buf[2][%(nz)d];
#pragma omp for schedule(static)
    for (long i = 0; i < n; ++i) {
      const double* src = z + i * %(nz)d;
      for (int k = 0; k < n_sub; ++k) {
        double* dst = (k == n_sub - 1) ? out + i * %(nz)d : buf[k & 1];
        arg[0] = src; arg[1] = rates + 2 * i; res[0] = dst;
        failed |= uturn_substep(arg, res, iw, w, 0);
        src = dst;
      }
    }
    free(arg); free(res); free(iw); free(w);
  }
  return failed;
}
"""

_LOCK = threading.Lock()
_LIBS: dict[str, Any] = {}
_SOURCE_VERSION = "5"  # bump when the equations or the wrapper change, so cached libraries are rebuilt


def cache_dir() -> Path:
    """Where compiled models are kept: $UTURN_ENV_CACHE, else ~/.cache/uturn_env."""
    return Path(os.environ.get("UTURN_ENV_CACHE", Path.home() / ".cache" / "uturn_env"))


def _model_key(model: Model, road: Road, h: float) -> str:
    text = repr((_SOURCE_VERSION, model.tyre, model.layout, model.vehicle, model.guards, road.segments, h))
    # the dynamics source is part of the key, so an edited equation never meets a stale library
    for module in ("dynamics.py", "tyre.py", "simulate.py", "backend.py", "road.py"):
        text += (Path(__file__).parent / module).read_text()
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def _compile(model: Model, road: Road, h: float) -> Path:
    import casadi as ca

    key = _model_key(model, road, h)
    target = cache_dir() / f"uturn_{key}.so"
    if target.exists():
        return target
    compiler = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if compiler is None:
        raise RuntimeError("no C compiler found (set CC)")
    ops = CasadiOps()
    z = ca.SX.sym("z", N_SIM)
    rates = ca.SX.sym("rates", 2)
    z_next = rk4_substep([z[i] for i in range(N_SIM)], [rates[0], rates[1]], h, model, road, ops)
    fun = ca.Function("uturn_substep", [z, rates], [ca.vertcat(*z_next)])
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        gen = ca.CodeGenerator("uturn_model.c", {"with_header": False, "casadi_int": "long long int"})
        gen.add(fun)
        gen.generate(tmp + os.sep)
        source = Path(tmp) / "uturn_model.c"
        source.write_text(source.read_text() + _WRAPPER % {"nz": N_SIM})
        lib = Path(tmp) / "lib.so"
        cmd = [compiler, "-O2", "-fPIC", "-shared", "-fopenmp", "-o", str(lib), str(source), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:  # retry without OpenMP (e.g. clang without libomp)
            cmd.remove("-fopenmp")
            proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"compiling the model failed: {proc.stderr[-2000:]}")
        os.replace(lib, target)  # atomic: a half-written library is never seen
    return target


def _load_library(model: Model, road: Road, h: float) -> Any:
    with _LOCK:
        key = _model_key(model, road, h)
        if key not in _LIBS:
            lib = ctypes.CDLL(str(_compile(model, road, h)))
            fn = lib.uturn_batch
            fn.restype = ctypes.c_int
            fn.argtypes = [ctypes.c_long, ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
            _LIBS[key] = fn
        return _LIBS[key]


class Integrator:
    """Advances N cars by one control period ``dt`` with ``substeps`` RK4 substeps at constant driver rates."""

    def __init__(self, model: Model, road: Road, dt: float, substeps: int, backend: str = "auto") -> None:
        if backend not in ("auto", "c", "numpy"):
            raise ValueError(f"unknown backend {backend!r}: allowed are 'auto', 'c', 'numpy'")
        if not (isinstance(substeps, int) and substeps >= 1):
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        self.model, self.road, self.dt, self.substeps = model, road, float(dt), substeps
        self.h = self.dt / substeps
        self._c_fn = None
        if backend in ("auto", "c"):
            try:
                self._c_fn = _load_library(model, road, self.h)
            except Exception as err:  # noqa: BLE001 - any build problem falls back to numpy under "auto"
                if backend == "c":
                    raise RuntimeError(f"the C backend is unavailable: {err}") from err
                warnings.warn(f"uturn_env: C backend unavailable ({err}); using the slower numpy backend",
                              RuntimeWarning, stacklevel=2)
        self.backend = "c" if self._c_fn is not None else "numpy"

    def step(self, z: np.ndarray, rates: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """z: (N, 16) float64 C-contiguous, rates: (N, 2) [rad/s, m/s]; returns z after dt, shape (N, 16)."""
        if out is None:
            out = np.empty_like(z)
        if self._c_fn is not None:
            failed = self._c_fn(z.shape[0], self.substeps, z.ctypes.data, rates.ctypes.data, out.ctypes.data)
            if failed:  # pragma: no cover - the generated code only fails on a work-size mismatch
                raise RuntimeError("the compiled model reported an evaluation failure")
            return out
        cols = [z[:, i] for i in range(N_SIM)]
        r = [rates[:, 0], rates[:, 1]]
        with np.errstate(all="ignore"):
            for _ in range(self.substeps):
                cols = rk4_substep(cols, r, self.h, self.model, self.road, NUMPY)
        out[:] = np.stack(cols, axis=1)
        return out
