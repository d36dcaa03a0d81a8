"""The few math primitives the equations need, for numpy (scalars and batches) and CasADi (symbols).

The equations in :mod:`uturn_env.tyre` and :mod:`uturn_env.dynamics` are written once against this interface, so
the same lines of physics evaluate numpy floats, numpy arrays of N cars, and CasADi SX/MX expressions for the
optimal-control problem and the generated C code.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

try:  # casadi is a hard dependency of the package, but keep the numpy path importable without it
    import casadi as ca
except ImportError:  # pragma: no cover
    ca = None  # type: ignore[assignment]


class NumpyOps:
    """numpy backend: works elementwise on floats and on arrays of any shape."""

    name = "numpy"
    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)
    tan = staticmethod(np.tan)
    arctan = staticmethod(np.arctan)
    arctan2 = staticmethod(np.arctan2)
    sqrt = staticmethod(np.sqrt)
    tanh = staticmethod(np.tanh)
    fmax = staticmethod(np.maximum)
    fmin = staticmethod(np.minimum)
    fabs = staticmethod(np.abs)

    @staticmethod
    def if_else(cond: Any, if_true: Any, if_false: Any) -> Any:
        return np.where(cond, if_true, if_false)

    @staticmethod
    def heaviside(x: Any) -> Any:
        """1 where x >= 0, else 0."""
        return np.where(np.asarray(x) >= 0, 1.0, 0.0)

    @staticmethod
    def any_of(*conditions: Any) -> Any:
        """Elementwise logical or."""
        return np.logical_or.reduce(conditions)


class CasadiOps:
    """CasADi backend: builds symbolic expressions (SX or MX)."""

    name = "casadi"

    def __init__(self) -> None:
        if ca is None:  # pragma: no cover
            raise ImportError("the CasADi backend needs the 'casadi' package")
        self.sin, self.cos, self.tan = ca.sin, ca.cos, ca.tan
        self.arctan, self.arctan2, self.sqrt, self.tanh = ca.atan, ca.atan2, ca.sqrt, ca.tanh
        self.fmax, self.fmin, self.fabs = ca.fmax, ca.fmin, ca.fabs

    @staticmethod
    def if_else(cond: Any, if_true: Any, if_false: Any) -> Any:
        return ca.if_else(cond, if_true, if_false)

    @staticmethod
    def heaviside(x: Any) -> Any:
        return ca.if_else(x >= 0, 1.0, 0.0)

    @staticmethod
    def any_of(*conditions: Any) -> Any:
        out = conditions[0]
        for c in conditions[1:]:
            out = ca.logic_or(out, c)
        return out


NUMPY = NumpyOps()


def ops_for(*values: Any) -> Any:
    """The backend that fits the given values: CasADi if any is symbolic, numpy otherwise."""
    if ca is not None:
        for v in values:
            if isinstance(v, (ca.SX, ca.MX, ca.DM)):
                return CasadiOps()
    return NUMPY


class MathOps:
    """Python-float backend (the math module): the fastest way to evaluate a handful of scalar expressions."""

    name = "math"
    sin, cos, tan = staticmethod(math.sin), staticmethod(math.cos), staticmethod(math.tan)
    arctan, arctan2, sqrt = staticmethod(math.atan), staticmethod(math.atan2), staticmethod(math.sqrt)
    tanh, fabs = staticmethod(math.tanh), staticmethod(abs)
    fmax, fmin = staticmethod(max), staticmethod(min)

    @staticmethod
    def if_else(cond: Any, if_true: Any, if_false: Any) -> Any:
        return if_true if cond else if_false

    @staticmethod
    def heaviside(x: Any) -> Any:
        return 1.0 if x >= 0 else 0.0

    @staticmethod
    def any_of(*conditions: Any) -> Any:
        return any(conditions)


MATH = MathOps()
