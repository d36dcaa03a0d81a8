"""Time integration of the model with the driver state (steer, torque) and the rate-limited driver.

The simulated state ``z`` is the 14 states of MODEL.md followed by the driver state (delta [rad], gamma_t [m]);
the driver commands their rates, held constant over each substep. One RK4 substep is written once, backend-generic,
on top of :func:`uturn_env.dynamics.derivatives`. Two evaluators share it:

* ``"c"``: the substep is written as C over vectors of :data:`uturn_env.simd.LANES` cars (:mod:`uturn_env.simd`),
  the driver rates and the step outcome as scalar C by CasADi; compiled once per model into a small shared library
  (cached on disk) and called through ctypes, for single cars and batches alike (OpenMP over the batch);
* ``"numpy"``: the same Python expressions evaluated on numpy arrays of shape (N,) -- the reference, and the
  fallback where no C compiler is available.
"""

from __future__ import annotations

import ctypes
import functools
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

from . import episode, simd
from .backend import NUMPY, CasadiOps
from .dynamics import N_SIM, N_STATES, OMEGA_F, OMEGA_R, SS, STEER, TORQUE, derivatives, power_limited_torque
from .files import atomic_path
from .params import Model
from .road import Road

N_OBS = episode.OBSERVATION_SIZE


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
#include <math.h>
#include <stdlib.h>
#include <string.h>
#define NZ %(nz)d
#define NOBS %(nobs)d
#define DIVERGED %(diverged)d.0

typedef struct { const double** arg; double** res; casadi_int* iw; double* w; } work_t;

static int work_alloc(work_t* wk) {
  casadi_int a = 0, r = 0, i = 0, w = 0, sa, sr, si, sw;
  if (uturn_pre_work(&sa, &sr, &si, &sw)) return 1;
  a = sa > a ? sa : a; r = sr > r ? sr : r; i = si > i ? si : i; w = sw > w ? sw : w;
  if (uturn_post_work(&sa, &sr, &si, &sw)) return 1;
  a = sa > a ? sa : a; r = sr > r ? sr : r; i = si > i ? si : i; w = sw > w ? sw : w;
  wk->arg = (const double**)malloc(sizeof(double*) * (a > 4 ? a : 4));
  wk->res = (double**)malloc(sizeof(double*) * (r > 4 ? r : 4));
  wk->iw = (casadi_int*)malloc(sizeof(casadi_int) * (i > 0 ? i : 1));
  wk->w = (double*)malloc(sizeof(double) * (w > 0 ? w : 1));
  return 0;
}

static void work_free(work_t* wk) { free(wk->arg); free(wk->res); free(wk->iw); free(wk->w); }

/* n_sub RK4 substeps of m <= LANES cars at constant rates, one car per lane (lanes past m repeat car m - 1):
   z (m, NZ), rates (m, 2) -> out (m, NZ) */
static void integrate(int n_sub, long m, const double* z, const double* rates, double* out) {
  vd a[NZ], b[NZ], r[2];
  for (int l = 0; l < LANES; ++l) {
    long c = l < m ? l : m - 1;
    for (int j = 0; j < NZ; ++j) a[j][l] = z[c * NZ + j];
    r[0][l] = rates[2 * c]; r[1][l] = rates[2 * c + 1];
  }
  const vd* arg[2]; vd* res[1];
  vd* src = a; vd* dst = b;
  for (int k = 0; k < n_sub; ++k) {
    arg[0] = src; arg[1] = r; res[0] = dst;
    uturn_substep_lanes(arg, res, (int)m);
    vd* t = src; src = dst; dst = t;
  }
  for (long l = 0; l < m; ++l)
    for (int j = 0; j < NZ; ++j) out[l * NZ + j] = src[j][l];
}

static int outcome(work_t* wk, const double* before, const double* after, double* z, double* obs, double* code,
                   double* frac) {
  wk->arg[0] = before; wk->arg[1] = after;
  wk->res[0] = z; wk->res[1] = obs; wk->res[2] = code; wk->res[3] = frac;
  return uturn_post(wk->arg, wk->res, wk->iw, wk->w, 0);
}

/* the integrator alone: z (n, NZ), rates (n, 2) -> out (n, NZ) */
int uturn_batch(long n, int n_sub, const double* z, const double* rates, double* out) {
#pragma omp parallel for schedule(static) if (n >= 256)
  for (long i = 0; i < n; i += LANES)
    integrate(n_sub, n - i < LANES ? n - i : LANES, z + i * NZ, rates + 2 * i, out + i * NZ);
  return 0;
}

/* one control step of m <= LANES cars */
static int control_block(work_t* wk, int n_sub, long m, const double* z, const double* action, double* zo,
                         double* ob, double* code, double* frac) {
  double rates[2 * LANES], next[NZ * LANES];
  int failed = 0;
  for (long l = 0; l < m; ++l) {
    wk->arg[0] = z + l * NZ; wk->arg[1] = action + 2 * l; wk->res[0] = rates + 2 * l;
    failed |= uturn_pre(wk->arg, wk->res, wk->iw, wk->w, 0);
  }
  integrate(n_sub, m, z, rates, next);
  for (long l = 0; l < m; ++l) {
    const double* zi = z + l * NZ; const double* after = next + l * NZ;
    int finite = 1;
    for (int k = 0; k < NZ; ++k) finite &= isfinite(after[k]) ? 1 : 0;
    if (finite) {
      failed |= outcome(wk, zi, after, zo + l * NZ, ob + l * NOBS, code + l, frac + l);
    } else {
      failed |= outcome(wk, zi, zi, zo + l * NZ, ob + l * NOBS, code + l, frac + l);
      code[l] = DIVERGED; frac[l] = 1.0;
    }
  }
  return failed;
}

/* observations of n states (as a control step that ends in them reports them) */
int uturn_observe(long n, const double* z, double* zout, double* obs, double* code, double* frac) {
  work_t wk;
  int failed = 0;
  if (work_alloc(&wk)) return 1;
  for (long i = 0; i < n; ++i)
    failed |= outcome(&wk, z + i * NZ, z + i * NZ, zout + i * NZ, obs + i * NOBS, code + i, frac + i);
  work_free(&wk);
  return failed;
}

/* one control step: driver rates, n_sub substeps, power cap, observation, termination code, finish fraction.
   A car whose state turns non-finite keeps its previous state and gets the code DIVERGED. */
int uturn_control(long n, int n_sub, const double* z, const double* action, double* zout, double* obs,
                  double* code, double* frac) {
  int failed = 0;
  if (n < 256) {  /* small batches (the single env): no thread team */
    work_t wk;
    if (work_alloc(&wk)) return 1;
    for (long i = 0; i < n; i += LANES)
      failed |= control_block(&wk, n_sub, n - i < LANES ? n - i : LANES, z + i * NZ, action + 2 * i, zout + i * NZ,
                              obs + i * NOBS, code + i, frac + i);
    work_free(&wk);
    return failed;
  }
#pragma omp parallel reduction(|:failed)
  {
    work_t wk;
    if (work_alloc(&wk)) { failed = 1; } else {
#pragma omp for schedule(static)
      for (long i = 0; i < n; i += LANES)
        failed |= control_block(&wk, n_sub, n - i < LANES ? n - i : LANES, z + i * NZ, action + 2 * i,
                                zout + i * NZ, obs + i * NOBS, code + i, frac + i);
      work_free(&wk);
    }
  }
  return failed;
}
"""

_LOCK = threading.Lock()
_LIBS: dict[str, Any] = {}
_SOURCE_VERSION = "9"  # bump when the equations or the wrapper change, so cached libraries are rebuilt


def cache_dir() -> Path:
    """Where compiled models are kept: $UTURN_ENV_CACHE, else ~/.cache/uturn_env."""
    return Path(os.environ.get("UTURN_ENV_CACHE", Path.home() / ".cache" / "uturn_env"))


#: How the compiled RK4 substep computes sin, cos and atan (:data:`uturn_env.simd.TRIGS`): "libm", the C library's
#: (the bits every shipped driver and result was made with), or "vector", the routines of :mod:`uturn_env.simd`
#: (within 2 ulp of the correctly rounded values; faster: the side-by-side CPU times are in results/bench_trig.txt).
DEFAULT_TRIG = "libm"


def check_trig(trig: str) -> str:
    if trig not in simd.TRIGS:
        raise ValueError(f"unknown trig {trig!r}: allowed are {', '.join(map(repr, simd.TRIGS))}")
    return trig


def compile_flags() -> list[str]:
    """The C compiler's flags: $UTURN_ENV_CFLAGS (default -O2), no fused multiply-adds, and AVX2 where this CPU has
    it (4 doubles per instruction; without it the same code runs on SSE2 at about a third of the speed). The
    results do not depend on the instruction set: the code is plain IEEE arithmetic, never contracted. With GCC,
    no second scheduling pass (measured: the substep compiles in half the time and runs ~15 % faster without it;
    scheduling never changes a result)."""
    flags = [*os.environ.get("UTURN_ENV_CFLAGS", "-O2").split(), "-ffp-contract=off"]
    if "clang" not in Path(_compiler()).name:
        flags.append("-fno-schedule-insns2")
    if _cpu_has_avx2():
        flags.append("-mavx2")
    return flags


def _compiler() -> str:
    compiler = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if compiler is None:
        raise RuntimeError("no C compiler found (set CC)")
    return compiler


@functools.cache
def _cpu_has_avx2() -> bool:
    try:
        with open("/proc/cpuinfo") as info:
            return any(line.startswith("flags") and " avx2" in line for line in info)
    except OSError:  # not Linux: the portable build
        return False


@functools.cache
def _source_digest() -> str:
    """sha256 of the modules the compiled code is generated from, as this process loaded them (read once)."""
    text = ""
    for module in ("dynamics.py", "tyre.py", "simulate.py", "backend.py", "road.py", "episode.py", "simd.py"):
        text += (Path(__file__).parent / module).read_text()
    return hashlib.sha256(text.encode()).hexdigest()


def _model_key(model: Model, road: Road, dt: float, h: float, trig: str) -> str:
    # the dynamics source is part of the key, so an edited equation never meets a stale library
    text = repr((_SOURCE_VERSION, model, road, dt, h, compile_flags(), trig, _source_digest()))
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def _symbolic_functions(model: Model, road: Road, dt: float, h: float) -> list[Any]:
    """The three CasADi functions compiled into the library: driver rates, one RK4 substep, step outcome."""
    import casadi as ca

    ops = CasadiOps()
    z, z0 = ca.SX.sym("z", N_SIM), ca.SX.sym("z_before", N_SIM)
    action, rates = ca.SX.sym("action", 2), ca.SX.sym("rates", 2)
    zl, z0l = [z[i] for i in range(N_SIM)], [z0[i] for i in range(N_SIM)]
    opts = {"cse": True}
    pre = ca.Function("uturn_pre", [z, action],
                      [ca.vertcat(*episode.control_rates(zl, [action[0], action[1]], model, dt, ops))], opts)
    sub = ca.Function("uturn_substep", [z, rates],
                      [ca.vertcat(*rk4_substep(zl, [rates[0], rates[1]], h, model, road, ops))], opts)
    z_end, obs, code, frac = episode.control_outcome(z0l, zl, model, road, ops)
    post = ca.Function("uturn_post", [z0, z], [ca.vertcat(*z_end), ca.vertcat(*obs), code, frac], opts)
    return [pre, sub, post]


def build_library(source: str, target: Path, flags: list[str] | None = None) -> Path:
    """Compiles C ``source`` into the shared library ``target`` (written atomically), with :func:`compile_flags`
    unless ``flags`` are given, and OpenMP where the compiler has it."""
    compiler = _compiler()
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp, atomic_path(target) as lib:  # never half-written
        path = Path(tmp) / "source.c"
        path.write_text(source)
        cmd = [compiler, *(compile_flags() if flags is None else flags), "-fPIC", "-shared", "-fopenmp", "-o",
               str(lib), str(path), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:  # retry without OpenMP (e.g. clang without libomp)
            cmd.remove("-fopenmp")
            proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"compiling the model failed: {proc.stderr[-2000:]}")
    return target


_SCALAR_LANES = r"""
/* trig "libm": the substep one lane at a time through CasADi's scalar code (the C library's sin, cos and atan),
   the first m lanes only (the others are padding) */
static void uturn_substep_lanes(const vd** arg, vd** res, int m) {
  double z[%(nz)d], rates[2], out[%(nz)d], w[%(sz_w)d];
  long long iw[%(sz_iw)d];
  const double* a[%(sz_arg)d]; double* r[%(sz_res)d];
  for (int l = 0; l < m; ++l) {
    for (int j = 0; j < %(nz)d; ++j) z[j] = arg[0][j][l];
    rates[0] = arg[1][0][l]; rates[1] = arg[1][1][l];
    a[0] = z; a[1] = rates; r[0] = out;
    uturn_substep(a, r, iw, w, 0);
    for (int j = 0; j < %(nz)d; ++j) res[0][j][l] = out[j];
  }
}
"""


def model_source(model: Model, road: Road, dt: float, h: float, trig: str = DEFAULT_TRIG) -> str:
    """The C source of a model's library: CasADi's scalar code of the driver rates and the step outcome; the RK4
    substep over vectors of :data:`uturn_env.simd.LANES` cars (trig "vector": :mod:`uturn_env.simd`'s code; trig
    "libm": CasADi's scalar code, lane by lane, which compiles in half the time of the vector walker's libm form
    and runs faster); and the batch loops (``_WRAPPER``)."""
    import casadi as ca

    pre, sub, post = _symbolic_functions(model, road, dt, h)
    scalar_funs = (pre, post) if check_trig(trig) == "vector" else (pre, sub, post)
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator("uturn_model.c", {"with_header": False, "casadi_int": "long long int"})
        for fun in scalar_funs:  # scalar C, one car per call
            gen.add(fun)
        gen.generate(tmp + os.sep)
        scalar = (Path(tmp) / "uturn_model.c").read_text()
    if trig == "vector":
        lanes = simd.prelude() + simd.function_source(sub, "uturn_substep_lanes", trig)
    else:
        lanes = simd.prelude() + _SCALAR_LANES % {"nz": N_SIM, "sz_w": max(sub.sz_w(), 1),
                                                   "sz_iw": max(sub.sz_iw(), 1), "sz_arg": max(sub.sz_arg(), 2),
                                                   "sz_res": max(sub.sz_res(), 1)}
    return scalar + lanes + _WRAPPER % {"nz": N_SIM, "nobs": N_OBS, "diverged": episode.DIVERGED}


def _compile(model: Model, road: Road, dt: float, h: float, trig: str) -> Path:
    target = cache_dir() / f"uturn_{_model_key(model, road, dt, h, trig)}.so"
    if not target.exists():
        build_library(model_source(model, road, dt, h, trig), target)
    return target


def _load_library(model: Model, road: Road, dt: float, h: float, trig: str) -> Any:
    with _LOCK:
        key = _model_key(model, road, dt, h, trig)
        if key not in _LIBS:
            lib = ctypes.CDLL(str(_compile(model, road, dt, h, trig)))
            ptr = ctypes.c_void_p
            lib.uturn_batch.restype = lib.uturn_control.restype = lib.uturn_observe.restype = ctypes.c_int
            lib.uturn_observe.argtypes = [ctypes.c_long, ptr, ptr, ptr, ptr, ptr]
            lib.uturn_batch.argtypes = [ctypes.c_long, ctypes.c_int, ptr, ptr, ptr]
            lib.uturn_control.argtypes = [ctypes.c_long, ctypes.c_int, ptr, ptr, ptr, ptr, ptr, ptr]
            _LIBS[key] = lib
        return _LIBS[key]


class Integrator:
    """Advances N cars by one control period ``dt`` with ``substeps`` RK4 substeps at constant driver rates.

    :meth:`step` integrates at given rates; :meth:`control` is a whole control step of the env (driver rates from
    the actions, integration, power cap, observation, termination code, finish fraction), in one compiled call.
    ``trig`` (:data:`DEFAULT_TRIG`) picks the compiled substep's sin, cos and atan; the numpy backend always uses
    numpy's.
    """

    def __init__(self, model: Model, road: Road, dt: float, substeps: int, backend: str = "auto",
                 trig: str = DEFAULT_TRIG) -> None:
        self.trig = check_trig(trig)
        if backend not in ("auto", "c", "numpy"):
            raise ValueError(f"unknown backend {backend!r}: allowed are 'auto', 'c', 'numpy'")
        if not (isinstance(substeps, int) and substeps >= 1):
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        self.model, self.road, self.dt, self.substeps = model, road, float(dt), substeps
        self.h = self.dt / substeps
        self._lib: Any = None
        if backend in ("auto", "c"):
            self._lib = self._attach(required=backend == "c", stacklevel=3)
        self.backend = "c" if self._lib is not None else "numpy"
        self._addresses: dict[int, tuple[np.ndarray, int]] = {}

    def _attach(self, required: bool, stacklevel: int) -> Any:
        """The compiled library of this model (built or found in the disk cache); None with a warning when it
        cannot be had and ``required`` is false."""
        try:
            return _load_library(self.model, self.road, self.dt, self.h, self.trig)
        except Exception as err:  # noqa: BLE001 - any build problem falls back to numpy unless C is required
            if required:
                raise RuntimeError(f"the C backend is unavailable: {err}") from err
            warnings.warn(f"uturn_env: C backend unavailable ({err}); using the slower numpy backend",
                          RuntimeWarning, stacklevel=stacklevel)
            return None

    # Pickling and deep copies: the ctypes library handle and the address cache (pointers into this process's
    # arrays) stay behind; the copy re-attaches the library from the disk cache, as the constructor does.
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_lib"] = None
        state["_addresses"] = {}
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._addresses = {}
        self._lib = self._attach(required=True, stacklevel=3) if self.backend == "c" else None

    def _address(self, array: np.ndarray) -> int:
        """Data pointer of an array; cached per array object (``ndarray.ctypes`` costs microseconds per access)."""
        entry = self._addresses.get(id(array))
        if entry is None or entry[0] is not array:
            if len(self._addresses) > 64:
                self._addresses.clear()
            entry = (array, array.ctypes.data)
            self._addresses[id(array)] = entry
        return entry[1]

    def step(self, z: np.ndarray, rates: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """z: (N, 16) float64 C-contiguous, rates: (N, 2) [rad/s, m/s]; returns z after dt, shape (N, 16)."""
        if out is None:
            out = np.empty_like(z)
        if self._lib is not None:
            failed = self._lib.uturn_batch(z.shape[0], self.substeps, z.ctypes.data, rates.ctypes.data,
                                           out.ctypes.data)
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

    def control(self, z: np.ndarray, actions: np.ndarray, z_out: np.ndarray, obs: np.ndarray, code: np.ndarray,
                frac: np.ndarray, rows: int | None = None) -> None:
        """One env control step for N cars, into the given arrays: z (N, 16), actions (N, 2) in [-1, 1] (clipped),
        z_out (N, 16), obs (N, 27) float64, code (N,) float64 termination codes, frac (N,) finish fractions.
        All arrays float64 and C-contiguous. With ``rows`` only the first ``rows`` cars of each array are stepped
        (the rest untouched): a batch of changing size in buffers allocated once, whose addresses stay cached."""
        if rows is not None:
            if not 0 <= rows <= z.shape[0]:
                raise ValueError(f"rows must be in [0, {z.shape[0]}], got {rows!r}")
            if self._lib is None:
                z, actions, z_out, obs, code, frac = (x[:rows] for x in (z, actions, z_out, obs, code, frac))
        if self._lib is not None:
            addr = self._address
            failed = self._lib.uturn_control(z.shape[0] if rows is None else rows, self.substeps, addr(z),
                                             addr(actions), addr(z_out), addr(obs), addr(code), addr(frac))
            if failed:  # pragma: no cover
                raise RuntimeError("the compiled model reported an evaluation failure")
            return
        cols = [z[:, i] for i in range(N_SIM)]
        with np.errstate(all="ignore"):
            rates = episode.control_rates(cols, [actions[:, 0], actions[:, 1]], self.model, self.dt, NUMPY)
            nxt = cols
            for _ in range(self.substeps):
                nxt = rk4_substep(nxt, rates, self.h, self.model, self.road, NUMPY)
            after = np.stack(nxt, axis=1)
            finite = np.isfinite(after).all(axis=1)
            after[~finite] = z[~finite]
            z_end, ob, cd, fr = episode.control_outcome(cols, list(after.T), self.model, self.road, NUMPY)
        z_out[:] = np.stack(z_end, axis=1)
        obs[:] = np.stack(np.broadcast_arrays(*ob), axis=1)
        code[:] = np.where(finite, cd, episode.DIVERGED)
        frac[:] = np.where(finite, fr, 1.0)

    def observe(self, z: np.ndarray) -> np.ndarray:
        """(N, 27) float64 observations of the states z (N, 16), as a control step would report them."""
        if self._lib is not None:
            n = z.shape[0]
            z = np.ascontiguousarray(z, dtype=np.float64)
            obs, z_out, code, frac = np.empty((n, N_OBS)), np.empty_like(z), np.empty(n), np.empty(n)
            if self._lib.uturn_observe(n, z.ctypes.data, z_out.ctypes.data, obs.ctypes.data, code.ctypes.data,
                                       frac.ctypes.data):  # pragma: no cover
                raise RuntimeError("the compiled model reported an evaluation failure")
            return obs
        cols = list(z.T)
        _, ob, _, _ = episode.control_outcome(cols, cols, self.model, self.road, NUMPY)
        return np.stack(np.broadcast_arrays(*ob), axis=1)
