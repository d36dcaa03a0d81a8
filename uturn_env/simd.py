"""C code that evaluates a CasADi SX function for several cars at once, one car per SIMD lane.

CasADi's own code generator (used for the driver rates and the step outcome, see :mod:`uturn_env.simulate`) writes
scalar C: one car per call, each sin, cos and atan a call into the C library. The RK4 substep is ~1000 such
operations, 62 of them transcendental, and those library calls are most of the env step's time. This module walks
the same SX algorithm (``Function.instruction_*``) and writes it over GCC vector types of ``LANES`` doubles, so that
every instruction advances ``LANES`` cars, with sin, cos and atan computed by the vector routines below in plain
IEEE arithmetic (no library calls).

Bits: every arithmetic instruction is the IEEE operation CasADi's scalar code does (+, -, *, /, sqrt are correctly
rounded, comparisons and selections exact), and the code is compiled with ``-ffp-contract=off`` (no fused
multiply-adds), so the result of an instruction does not depend on the lane, the instruction set the compiler picks
(SSE2 or AVX2) or the machine. Only sin, cos and atan differ from the C library's, by at most 2 ulp of the correctly
rounded values (tested against mpmath on wide ranges): Taylor polynomials (coefficients computed below from their
closed forms, evaluated by Estrin's scheme) after a Cody-Waite range reduction (constants computed below from pi).
``trig="libm"`` writes the library calls instead, one lane at a time: the same bits as CasADi's scalar code, which
the tests use to check the walker (the env's "libm" library uses CasADi's scalar code itself, which compiles
faster).
"""

from __future__ import annotations

from decimal import Decimal, localcontext
from fractions import Fraction
from math import factorial
from typing import Any

#: Doubles per vector: 4 (one AVX register; two SSE2 registers where AVX is not enabled, with the same results).
LANES = 4

#: pi to 60 digits, the one source of the range-reduction constants below.
_PI = Decimal("3.14159265358979323846264338327950288419716939937510582097494459")


def _split(value: Fraction | Decimal, bits: int) -> float:
    """``value`` rounded to ``bits`` significant bits, as an exactly representable double."""
    value = Fraction(value)
    if value == 0:
        return 0.0
    exponent = 0
    a = abs(value)
    while a >= 2:
        a /= 2
        exponent += 1
    while a < 1:
        a *= 2
        exponent -= 1
    quantum = Fraction(2) ** (exponent - bits + 1)
    return float(round(value / quantum) * quantum)


def reduction_constants() -> tuple[float, float, float]:
    """pi/2 as P1 + P2 + P3 (Cody and Waite): P1 and P2 with 32 significant bits, so that k P1 and k P2 are exact
    for integer |k| < 2**21; P3 the rest, rounded to double."""
    half_pi = Fraction(_PI) / 2
    p1 = _split(half_pi, 32)
    p2 = _split(half_pi - Fraction(p1), 32)
    p3 = float(half_pi - Fraction(p1) - Fraction(p2))
    return p1, p2, p3


#: Reduction is done in vector arithmetic for |x| up to this bound (k below 2**20); larger arguments (only seen in
#: a diverging car) go to the C library, lane by lane.
REDUCTION_LIMIT = 1.0e6


def sin_coefficients() -> list[float]:
    """sin r = r + r^3 (c0 + c1 r^2 + ...): the Taylor coefficients (-1)^k / (2k+1)!, k = 1..9 (|r| <= pi/4: the
    first omitted term is below 1e-19 of r)."""
    return [float(Fraction((-1) ** k, factorial(2 * k + 1))) for k in range(1, 10)]


def cos_coefficients() -> list[float]:
    """cos r = 1 - r^2/2 + r^4 (c0 + c1 r^2 + ...): (-1)^k / (2k)!, k = 2..9."""
    return [float(Fraction((-1) ** k, factorial(2 * k))) for k in range(2, 10)]


def atan_coefficients() -> list[float]:
    """atan t = t + t^3 (c0 + c1 t^2 + ...): (-1)^k / (2k+1), k = 1..22 (|t| <= tan(pi/8): the first omitted term
    is below 1e-18 of t)."""
    return [float(Fraction((-1) ** k, 2 * k + 1)) for k in range(1, 23)]


def _c(value: float) -> str:
    """A double as an exact C literal."""
    if value != value:
        return "NAN"
    if value in (float("inf"), float("-inf")):
        return "INFINITY" if value > 0 else "(-INFINITY)"
    return value.hex()


def _estrin(var: str, coefficients: list[float], out: str) -> str:
    """C statements setting ``out`` = c0 + c1 x + c2 x^2 + ... (x the vector ``var``) by Estrin's scheme: pairs,
    then pairs of pairs with x^2, x^4, ..., so that the dependency chain is log2(n) multiply-adds long (Horner's
    would be n long, and the vector units would wait on it)."""
    lines, terms, power, level = [], [f"splat({_c(c)})" for c in coefficients], var, 0
    while len(terms) > 1:
        pairs = []
        for i in range(0, len(terms), 2):
            if i + 1 < len(terms):
                name = f"{out}_{level}_{i // 2}"
                lines.append(f"  vd {name} = {terms[i]} + {terms[i + 1]} * {power};")
                pairs.append(name)
            else:
                pairs.append(terms[i])
        terms, level = pairs, level + 1
        if len(terms) > 1:
            lines.append(f"  vd {var}_{level} = {power} * {power};")
            power = f"{var}_{level}"
    lines.append(f"  vd {out} = {terms[0]};")
    return "\n".join(lines)


def prelude() -> str:
    """Types, helpers and the vector sin, cos and atan, written once for every generated function."""
    p1, p2, p3 = reduction_constants()
    half_pi, quarter_pi = Fraction(_PI) / 2, Fraction(_PI) / 4
    half_pi_lo = float(half_pi - Fraction(float(half_pi)))  # the parts of pi/2 and pi/4 below the double
    quarter_pi_lo = float(quarter_pi - Fraction(float(quarter_pi)))
    with localcontext() as context:
        context.prec = 60
        root2 = Fraction(Decimal(2).sqrt())
    tan_pi_8, tan_3pi_8 = float(root2 - 1), float(root2 + 1)  # tan(pi/8) = sqrt(2) - 1, tan(3pi/8) = sqrt(2) + 1
    return rf"""
#include <math.h>
#define LANES {LANES}
typedef double vd __attribute__((vector_size(8 * LANES)));
typedef long long vl __attribute__((vector_size(8 * LANES)));

static inline vd splat(double x) {{ vd v; for (int l = 0; l < LANES; ++l) v[l] = x; return v; }}
static inline vd pick(vl mask, vd yes, vd no) {{ return (vd)((mask & (vl)yes) | (~mask & (vl)no)); }}
static inline vd truth(vl mask) {{ return (vd)(mask & (vl)splat(1.0)); }}
static inline vd v_fabs(vd x) {{ return (vd)((vl)x & ~(vl)splat(-0.0)); }}
static inline vd v_fmax(vd a, vd b) {{ return pick((a > b) | (b != b), a, b); }}  /* fmax: NaN loses */
static inline vd v_fmin(vd a, vd b) {{ return pick((a < b) | (b != b), a, b); }}
static inline vd v_sqrt(vd x) {{ vd r; for (int l = 0; l < LANES; ++l) r[l] = __builtin_sqrt(x[l]); return r; }}
static inline int any_lane(vl mask) {{ for (int l = 0; l < LANES; ++l) if (mask[l]) return 1; return 0; }}

/* sin r and cos r for |r| <= pi/4 (Taylor polynomials) */
static inline vd sin_kernel(vd r, vd r2) {{
{_estrin("r2", sin_coefficients(), "p")}
  return r + (r * r2) * p;
}}
static inline vd cos_kernel(vd r2) {{
{_estrin("r2", cos_coefficients(), "p")}
  return (splat(1.0) - splat(0.5) * r2) + (r2 * r2) * p;
}}

/* sin x and cos x together: x = k pi/2 + r with |r| <= pi/4 (Cody-Waite, pi/2 in three parts) */
static void __attribute__((noinline, cold)) sincos_large(vd x, vl large, vd* s, vd* c) {{
  for (int l = 0; l < LANES; ++l) if (large[l]) {{ (*s)[l] = sin(x[l]); (*c)[l] = cos(x[l]); }}
}}
static inline void v_sincos(vd x, vd* s, vd* c) {{
  vl large = v_fabs(x) > splat({_c(REDUCTION_LIMIT)});
  vd safe = pick(large, splat(0.0), x);
  /* adding and removing 1.5 2^52 rounds to the nearest integer k; the low bits of the sum are k mod 4 */
  vd shifted = safe * splat({_c(float(1 / half_pi))}) + splat(0x1.8p52);
  vd k = shifted - splat(0x1.8p52);
  vl q = (vl)shifted & 3;
  vd r = ((safe - k * splat({_c(p1)})) - k * splat({_c(p2)})) - k * splat({_c(p3)});
  vd r2 = r * r, sr = sin_kernel(r, r2), cr = cos_kernel(r2);
  vl odd = (q & 1) != 0;
  vd sv = pick(odd, cr, sr), cv = pick(odd, sr, cr);
  *s = pick((q & 2) != 0, -sv, sv);
  *s = pick(x == splat(0.0), x, *s);  /* sin(-0) = -0 */
  *c = pick(((q + 1) & 2) != 0, -cv, cv);
  if (any_lane(large)) sincos_large(x, large, s, c);
}}
static inline vd v_sin(vd x) {{ vd s, c; v_sincos(x, &s, &c); return s; }}
static inline vd v_cos(vd x) {{ vd s, c; v_sincos(x, &s, &c); return c; }}

/* atan t for |t| <= tan(pi/8) (Taylor polynomial) */
static inline vd atan_kernel(vd t) {{
  vd t2 = t * t;
{_estrin("t2", atan_coefficients(), "p")}
  return t + (t * t2) * p;
}}

/* atan x: |x| > tan(3pi/8): pi/2 - atan(1/|x|); |x| > tan(pi/8): pi/4 + atan((|x|-1)/(|x|+1)); the sign of x */
static inline vd v_atan(vd x) {{
  vd a = v_fabs(x);
  vl high = a > splat({_c(tan_3pi_8)});
  vl mid = (a > splat({_c(tan_pi_8)})) & ~high;
  vd t = pick(high, splat(-1.0) / a, pick(mid, (a - splat(1.0)) / (a + splat(1.0)), a));
  /* the base angle in two parts (hi + lo), so that it adds no rounding of its own */
  vd hi = pick(high, splat({_c(float(half_pi))}), pick(mid, splat({_c(float(quarter_pi))}), splat(0.0)));
  vd lo = pick(high, splat({_c(half_pi_lo)}), pick(mid, splat({_c(quarter_pi_lo)}), splat(0.0)));
  vd y = hi + (lo + atan_kernel(t));
  y = pick(a != a, a, y);  /* NaN stays NaN */
  return (vd)((vl)y | ((vl)x & (vl)splat(-0.0)));
}}
"""


_BINARY = {"OP_ADD": "{a} + {b}", "OP_SUB": "{a} - {b}", "OP_MUL": "{a} * {b}", "OP_DIV": "{a} / {b}",
           "OP_LT": "truth({a} < {b})", "OP_LE": "truth({a} <= {b})", "OP_EQ": "truth({a} == {b})",
           "OP_NE": "truth({a} != {b})", "OP_AND": "truth(({a} != splat(0.0)) & ({b} != splat(0.0)))",
           "OP_OR": "truth(({a} != splat(0.0)) | ({b} != splat(0.0)))",
           "OP_IF_ELSE_ZERO": "pick({a} != splat(0.0), {b}, splat(0.0))",
           "OP_FMAX": "v_fmax({a}, {b})", "OP_FMIN": "v_fmin({a}, {b})"}
_UNARY = {"OP_ASSIGN": "{a}", "OP_NEG": "-{a}", "OP_SQ": "{a} * {a}", "OP_TWICE": "{a} + {a}",
          "OP_INV": "splat(1.0) / {a}", "OP_SQRT": "v_sqrt({a})", "OP_FABS": "v_fabs({a})",
          "OP_NOT": "truth({a} == splat(0.0))", "OP_SIN": "v_sin({a})", "OP_COS": "v_cos({a})",
          "OP_ATAN": "v_atan({a})"}
_LIBM = {"OP_SIN": "sin", "OP_COS": "cos", "OP_ATAN": "atan"}
#: How sin, cos and atan are computed: "libm" (the C library, one lane at a time: CasADi's bits) or "vector".
TRIGS = ("libm", "vector")


def _sincos_pairs(fun: Any, ops: list[str]) -> dict[int, int]:
    """Instruction pairs (both ways) that take the sin and the cos of the same value: a register read by a sin (cos)
    and, before anything writes that register again, by a cos (sin)."""
    pairs: dict[int, int] = {}
    for k, op in enumerate(ops):
        if op not in ("OP_SIN", "OP_COS") or k in pairs:
            continue
        source = fun.instruction_input(k)[0]
        if fun.instruction_output(k)[0] == source:
            continue
        want = "OP_COS" if op == "OP_SIN" else "OP_SIN"
        for j in range(k + 1, len(ops)):
            if ops[j] == want and j not in pairs and fun.instruction_input(j)[0] == source:
                pairs[k], pairs[j] = j, k
                break
            if ops[j] != "OP_OUTPUT" and source in fun.instruction_output(j)[:1]:
                break
    return pairs


def function_source(fun: Any, name: str, trig: str = "vector") -> str:
    """C source of ``void name(const vd** arg, vd** res, int lanes_used)``: ``fun`` evaluated on LANES cars at
    once (all of them, whatever ``lanes_used``: the argument is there for a scalar stand-in with the same call).

    ``arg[i][j]`` holds nonzero j of input i for every lane, ``res[i][j]`` the same for the outputs. ``fun`` must
    be an SX function built from the operations this module knows (an unknown one raises, naming it).
    """
    import casadi as ca

    if trig not in TRIGS:
        raise ValueError(f"unknown trig {trig!r}: allowed are {', '.join(map(repr, TRIGS))}")
    if not fun.is_a("SXFunction"):
        raise TypeError(f"function {fun.name()!r} is not an SX function; only SX algorithms can be written")
    names = {getattr(ca, n): n for n in dir(ca) if n.startswith("OP_")}
    ops = [names[fun.instruction_id(k)] for k in range(fun.n_instructions())]
    partner = _sincos_pairs(fun, ops) if trig == "vector" else {}
    lines = [f"static void {name}(const vd** arg, vd** res, int lanes_used) {{",
             "  (void)lanes_used;  /* every lane is computed: one vector instruction does them all */",
             f"  vd w[{max(fun.sz_w(), 1)}];"]
    for k, op in enumerate(ops):
        args, outs = fun.instruction_input(k), fun.instruction_output(k)
        if op == "OP_INPUT":
            lines.append(f"  w[{outs[0]}] = arg[{args[0]}][{args[1]}];")
        elif op == "OP_OUTPUT":
            lines.append(f"  res[{outs[0]}][{outs[1]}] = w[{args[0]}];")
        elif op == "OP_CONST":
            lines.append(f"  w[{outs[0]}] = splat({_c(fun.instruction_constant(k))});")
        elif k in partner and partner[k] > k:  # the first of a sin/cos pair: both from one reduction
            mine, other = ("s", "c") if op == "OP_SIN" else ("c", "s")
            lines.append(f"  vd s{k}, c{k}; v_sincos(w[{args[0]}], &s{k}, &c{k}); w[{outs[0]}] = {mine}{k};")
            lines.append(f"  vd pair{partner[k]} = {other}{k};")
        elif k in partner:
            lines.append(f"  w[{outs[0]}] = pair{k};")
        elif trig == "libm" and op in _LIBM:
            lines.append(f"  for (int l = 0; l < LANES; ++l) w[{outs[0]}][l] = {_LIBM[op]}(w[{args[0]}][l]);")
        elif op in _UNARY:
            lines.append(f"  w[{outs[0]}] = {_UNARY[op].format(a=f'w[{args[0]}]')};")
        elif op in _BINARY:
            lines.append(f"  w[{outs[0]}] = {_BINARY[op].format(a=f'w[{args[0]}]', b=f'w[{args[1]}]')};")
        else:
            allowed = sorted({"OP_INPUT", "OP_OUTPUT", "OP_CONST", *_UNARY, *_BINARY})
            raise NotImplementedError(f"operation {op} in function {fun.name()!r} has no vector form; "
                                      f"known are {', '.join(allowed)}")
    lines.append("}")
    return "\n".join(lines) + "\n"
