"""The vector C code of uturn_env.simd: CasADi's bits instruction by instruction, sin/cos/atan within 2 ulp of the
correctly rounded values, and results that do not depend on the lane, the batch or the instruction set."""

from __future__ import annotations

import ctypes
import math
import platform

import casadi as ca
import numpy as np
import pytest

from uturn_env import UTurnEnv, simd, simulate

_APPLY = r"""
void apply(long n, const double* x, double* y) {  /* x (n, NIN), y (n, NOUT), n a multiple of LANES */
  for (long i = 0; i < n; i += LANES) {
    vd a[NIN], o[NOUT];
    for (int l = 0; l < LANES; ++l) for (int j = 0; j < NIN; ++j) a[j][l] = x[(i + l) * NIN + j];
    const vd* arg[1] = {a}; vd* res[1] = {o};
    f_lanes(arg, res, LANES);
    for (int l = 0; l < LANES; ++l) for (int j = 0; j < NOUT; ++j) y[(i + l) * NOUT + j] = o[j][l];
  }
}
"""


def lanes_function(fun: ca.Function, path, trig: str = "vector"):
    """``fun`` (one dense input, one dense output) compiled by uturn_env.simd; returns x (n, nin) -> y (n, nout)."""
    nin, nout = fun.nnz_in(0), fun.nnz_out(0)
    source = (simd.prelude() + simd.function_source(fun, "f_lanes", trig)
              + f"#define NIN {nin}\n#define NOUT {nout}\n" + _APPLY)
    lib = ctypes.CDLL(str(simulate.build_library(source, path / f"{fun.name()}_{trig}.so")))

    def call(x: np.ndarray) -> np.ndarray:
        n = len(x)
        padded = np.zeros((-(-n // simd.LANES) * simd.LANES, nin))
        padded[:n] = x
        y = np.empty((len(padded), nout))
        lib.apply(ctypes.c_long(len(padded)), ctypes.c_void_p(padded.ctypes.data), ctypes.c_void_p(y.ctypes.data))
        return y[:n]

    return call


def casadi_values(fun: ca.Function, x: np.ndarray) -> np.ndarray:
    """CasADi's own evaluation (its virtual machine, the C library's math), point by point."""
    return np.array([np.array(fun(row)).ravel() for row in x])


def every_operation() -> ca.Function:
    """A function with every operation the walker writes, each with inputs of both signs, zeros and equal pairs."""
    x = ca.SX.sym("x", 3)
    a, b, c = x[0], x[1], x[2]
    outs = [a + b, a - b, a * b, a / b, a < b, a <= b, a == b, a != b, ca.logic_and(a, b), ca.logic_or(a, c),
            ca.if_else(a < b, c, 0.0), ca.fmax(a, b), ca.fmin(a, c), -a, a * a, 2 * b, 1 / c, ca.sqrt(ca.fabs(a)),
            ca.fabs(b), ca.logic_not(c), ca.sin(a), ca.cos(b), ca.atan(c), ca.sin(b) * ca.cos(b) + 0.5,
            ca.if_else(b > 0, ca.sin(c), ca.cos(c))]
    return ca.Function("every_op", [x], [ca.vertcat(*outs)], {"cse": True})


def sample_points(rng: np.random.Generator, n: int = 400) -> np.ndarray:
    x = rng.normal(size=(n, 3)) * rng.choice([1e-3, 1.0, 30.0], size=(n, 3))
    x[::7, 0] = x[::7, 1]   # equal pairs
    x[::11, 2] = 0.0        # zeros
    x[::13, 1] = -0.0
    return x


def test_the_walker_with_the_c_librarys_math_gives_casadis_bits(tmp_path):
    fun = every_operation()
    x = sample_points(np.random.default_rng(0))
    with np.errstate(all="ignore"):
        expected = casadi_values(fun, x)
    got = lanes_function(fun, tmp_path, "libm")(x)
    np.testing.assert_array_equal(got, expected)  # NaN where CasADi gives NaN (sqrt, 0/0), the same bits elsewhere


def test_only_sin_cos_and_atan_differ_in_the_vector_code(tmp_path):
    fun = every_operation()
    x = sample_points(np.random.default_rng(1))
    with np.errstate(all="ignore"):
        expected = casadi_values(fun, x)
    got = lanes_function(fun, tmp_path)(x)
    exact_rows = list(range(20))  # everything before the first transcendental output
    np.testing.assert_array_equal(got[:, exact_rows], expected[:, exact_rows])
    np.testing.assert_allclose(got[:, 20:], expected[:, 20:], rtol=1e-15, atol=1e-16)


def test_the_substep_with_the_c_librarys_math_gives_casadis_bits(tmp_path, monkeypatch):
    """The whole RK4 substep of a cell, through the env's library, against CasADi's evaluation of the same SX: the
    default math keeps the bits the shipped drivers and results were made with."""
    assert simulate.DEFAULT_TRIG == "libm"
    monkeypatch.setenv("UTURN_ENV_CACHE", str(tmp_path))
    env = UTurnEnv(2, "rwd", trig="libm")
    integ = env.integrator
    one = simulate.Integrator(integ.model, integ.road, integ.h, 1, "c")
    _, sub, _ = simulate._symbolic_functions(integ.model, integ.road, integ.dt, integ.h)
    env.reset(seed=3)
    rng = np.random.default_rng(2)
    base = env._z[0]
    z = base + rng.normal(size=(37, base.size)) * (np.abs(base) + 0.3) * 0.3
    rates = rng.normal(size=(37, 2))
    expected = np.array([np.array(sub(z[k], rates[k])).ravel() for k in range(len(z))])
    np.testing.assert_array_equal(one.step(z, rates), expected)


def _ulps(got: np.ndarray, exact: np.ndarray) -> np.ndarray:
    return np.abs(got - exact) / np.spacing(np.abs(exact))


def test_vector_sin_cos_atan_are_within_two_ulp(tmp_path):
    mpmath = pytest.importorskip("mpmath")
    x = ca.SX.sym("x")
    fun = ca.Function("trig", [x], [ca.vertcat(ca.sin(x), ca.cos(x), ca.atan(x))])
    rng = np.random.default_rng(4)
    xs = np.concatenate([rng.uniform(-4, 4, 3000), rng.uniform(-1e3, 1e3, 1000),
                         10 ** rng.uniform(-12, 5.9, 1000) * rng.choice([-1, 1], 1000),
                         np.pi / 4 * np.arange(-40, 41), np.tan(np.pi / 8 * np.arange(-3, 4))])
    got = lanes_function(fun, tmp_path)(xs[:, None])
    mpmath.mp.prec = 120
    for column, exact_fn in enumerate((mpmath.sin, mpmath.cos, mpmath.atan)):
        exact = np.array([float(exact_fn(mpmath.mpf(float(v)))) for v in xs])
        assert _ulps(got[:, column], exact).max() <= 2.0, exact_fn


def test_vector_trig_special_values(tmp_path):
    x = ca.SX.sym("x")
    fun = ca.Function("trig", [x], [ca.vertcat(ca.sin(x), ca.cos(x), ca.atan(x))])
    xs = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 1e7, -3e12, 1e300, 5e-324])
    got = lanes_function(fun, tmp_path)(xs[:, None])
    assert np.signbit(got[1, 0]) and got[1, 0] == 0.0 and np.signbit(got[1, 2])  # sin(-0) = atan(-0) = -0
    assert got[2, 2] == math.atan(math.inf) and got[3, 2] == -math.atan(math.inf)
    assert np.isnan(got[4]).all() and np.isnan(got[2:4, :2]).all()
    for row in (5, 6, 7):  # beyond the vector reduction: the C library's values
        assert got[row, 0] == math.sin(xs[row]) and got[row, 1] == math.cos(xs[row])
    assert got[8, 0] == 5e-324 and got[8, 2] == 5e-324


def test_a_car_gives_the_same_bits_in_any_lane_and_batch(tmp_path, monkeypatch):
    monkeypatch.setenv("UTURN_ENV_CACHE", str(tmp_path))
    integ = UTurnEnv(3, "fwd", trig="vector").integrator
    rng = np.random.default_rng(5)
    env = UTurnEnv(3, "fwd")
    env.reset(seed=1)
    cars = env._z[0] + rng.normal(size=(9, env._z.shape[1])) * 0.05
    rates = rng.normal(size=(9, 2))
    alone = np.stack([integ.step(cars[k:k + 1], rates[k:k + 1])[0] for k in range(9)])
    for order in (np.arange(9), np.arange(9)[::-1], rng.permutation(9)):
        batch = integ.step(np.ascontiguousarray(cars[order]), np.ascontiguousarray(rates[order]))
        np.testing.assert_array_equal(batch, alone[order])


@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64") or not simulate._cpu_has_avx2(),
                    reason="needs an x86-64 CPU with AVX2 and FMA")
@pytest.mark.parametrize("trig", simd.TRIGS)
def test_the_bits_do_not_depend_on_the_instruction_set(tmp_path, monkeypatch, trig):
    """The model library built for SSE2, for AVX2 and for AVX2 with FMA (which the flags forbid to contract)."""
    monkeypatch.setenv("UTURN_ENV_CACHE", str(tmp_path))
    integ = UTurnEnv(1, "awd").integrator
    source = simulate.model_source(integ.model, integ.road, integ.dt, integ.h, trig)
    portable = [f for f in simulate.compile_flags() if f != "-mavx2"]
    results = []
    env = UTurnEnv(1, "awd")
    env.reset(seed=0)
    rng = np.random.default_rng(6)
    z = np.ascontiguousarray(env._z[0] + rng.normal(size=(13, env._z.shape[1])) * 0.05)
    rates = np.ascontiguousarray(rng.normal(size=(13, 2)))
    for name, flags in (("sse2", portable), ("avx2", [*portable, "-mavx2"]), ("fma", [*portable, "-mavx2", "-mfma"])):
        lib = ctypes.CDLL(str(simulate.build_library(source, tmp_path / f"{name}.so", flags)))
        out = np.empty_like(z)
        assert lib.uturn_batch(ctypes.c_long(13), ctypes.c_int(5), ctypes.c_void_p(z.ctypes.data),
                               ctypes.c_void_p(rates.ctypes.data), ctypes.c_void_p(out.ctypes.data)) == 0
        results.append(out)
    np.testing.assert_array_equal(results[0], results[1])
    np.testing.assert_array_equal(results[0], results[2])


def test_unknown_operation_and_math_are_named():
    x = ca.SX.sym("x")
    with pytest.raises(NotImplementedError, match="OP_EXP"):
        simd.function_source(ca.Function("f", [x], [ca.exp(x)]), "f_lanes")
    with pytest.raises(ValueError, match="'fast'"):
        simd.function_source(ca.Function("f", [x], [x]), "f_lanes", "fast")
    with pytest.raises(ValueError, match="unknown trig 'approximate': allowed are 'libm', 'vector'"):
        UTurnEnv(1, "awd", trig="approximate")


def test_an_edited_equation_gets_its_own_library(tmp_path):
    """The generating sources are part of the library's cache key: a copy of the package with one edited line in
    dynamics.py (a comment) keys every model differently."""
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    import uturn_env

    copy = tmp_path / "uturn_env"
    shutil.copytree(Path(uturn_env.__file__).parent, copy, ignore=shutil.ignore_patterns("data", "__pycache__"))
    shutil.copytree(Path(uturn_env.__file__).parent / "data", copy / "data")
    code = ("from uturn_env import UTurnEnv, simulate; i = UTurnEnv(1, 'awd', backend='numpy').integrator; "
            "print(simulate._model_key(i.model, i.road, i.dt, i.h, 'libm'))")

    def key(root: Path) -> str:
        out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        return out.stdout.strip()

    before = key(tmp_path)
    assert before == key(tmp_path)  # the same sources, the same key
    with open(copy / "dynamics.py", "a") as f:
        f.write("# an edit\n")
    assert key(tmp_path) != before
