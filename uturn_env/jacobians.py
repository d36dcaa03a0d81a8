"""Derivatives of the env's control step, for gradient-based policy search through the simulator.

:class:`StepJacobians` gives, for a batch of cars, the Jacobians of one env control step
``z' = F(z, a)`` (the driver rates from the action, the RK4 substeps, the engine power cap at the end of the step:
:meth:`uturn_env.simulate.Integrator.control`) with respect to the simulated state ``z`` (16: the 14 states and
the driver's steer and torque) and the action ``a`` (2), and the Jacobian of the clipped observation (27) with
respect to the state. They are CasADi's exact derivatives of the same symbolic functions the env's compiled step
is generated from (:func:`uturn_env.simulate._symbolic_functions`), so where F is smooth they are F's derivatives
(tested against central differences of the env itself). F is piecewise smooth: the road curvature is a step
function of the distance ss, the torque split switches with the sign of the torque, a braked wheel is held at zero
spin, the steer and the power cap are clipped; there the derivative is the one of the branch taken (zero for the
curvature and a locked wheel), as for any automatic differentiation of branching code.

The Jacobian functions are compiled into a shared library per model (cached on disk next to the env's own,
:func:`uturn_env.simulate.cache_dir`) and evaluated over the batch by CasADi.
"""

from __future__ import annotations

import functools
import hashlib
import os
import tempfile
import threading
from pathlib import Path
from typing import Any

import numpy as np

from . import episode
from .backend import CasadiOps
from .params import Model
from .road import Road
from .simulate import N_OBS, N_SIM, _model_key, _symbolic_functions, build_library, cache_dir

#: Optimisation level of the Jacobian libraries: -O1 compiles in about half the time of -O2 and the evaluation
#: is not the bottleneck of a gradient step (the backward pass in numpy is).
DERIVATIVE_FLAGS = ["-O1", "-ffp-contract=off"]
_LOADED: dict[str, tuple[Any, Any]] = {}
_LOCK = threading.Lock()


def derivative_functions(model: Model, road: Road, dt: float, substeps: int) -> tuple[Any, Any]:
    """CasADi functions (J_step(z, a) -> (dz'/dz, dz'/da), J_obs(z) -> d obs / dz) of the env's control step."""
    import casadi as ca

    h = dt / substeps
    pre, sub, post = _symbolic_functions(model, road, dt, h)
    z, a = ca.SX.sym("z", N_SIM), ca.SX.sym("a", 2)
    rates = pre(z, a)
    x = z
    for _ in range(substeps):
        x = sub(x, rates)
    z_end = post(z, x)[0]
    step = ca.Function("uturn_step_jacobian", [z, a], [ca.jacobian(z_end, z), ca.jacobian(z_end, a)],
                       {"cse": True})
    ops = CasadiOps()
    zl = [z[i] for i in range(N_SIM)]
    low, high = episode.observation_bounds(model, road)
    obs = [ops.fmin(ops.fmax(o, lo), hi) for o, lo, hi in zip(episode.observe(zl, model, road, ops), low, high)]
    observation = ca.Function("uturn_observation_jacobian", [z], [ca.jacobian(ca.vertcat(*obs), z)], {"cse": True})
    return step, observation


@functools.cache
def _own_digest() -> str:
    return hashlib.sha256(Path(__file__).read_bytes()).hexdigest()


def _library(model: Model, road: Road, dt: float, substeps: int) -> Path:
    # the env's model key (model, road, step, the generating sources) and this module's source: an edited
    # derivative never meets a stale library
    key = hashlib.sha256(repr(("jacobians", _model_key(model, road, dt, dt / substeps, "libm"), substeps,
                               DERIVATIVE_FLAGS, _own_digest())).encode()).hexdigest()[:20]
    target = cache_dir() / f"uturn_jacobians_{key}.so"
    if not target.exists():
        import casadi as ca

        with tempfile.TemporaryDirectory() as tmp:
            gen = ca.CodeGenerator("uturn_jacobians.c", {"with_header": False})
            for fun in derivative_functions(model, road, dt, substeps):
                gen.add(fun)
            gen.generate(tmp + os.sep)
            source = (Path(tmp) / "uturn_jacobians.c").read_text()
        build_library(source, target, flags=DERIVATIVE_FLAGS)
    return target


class StepJacobians:
    """Batched Jacobians of the control step of one model (module docstring). ``from_env(env)`` for an env's
    (single or batched) step."""

    def __init__(self, model: Model, road: Road, dt: float, substeps: int) -> None:
        import casadi as ca

        path = str(_library(model, road, dt, substeps))
        with _LOCK:
            if path not in _LOADED:
                _LOADED[path] = (ca.external("uturn_step_jacobian", path),
                                 ca.external("uturn_observation_jacobian", path))
            self._step, self._observation = _LOADED[path]
        self._maps: dict[tuple[str, int], Any] = {}

    @classmethod
    def from_env(cls, env: Any) -> StepJacobians:
        integrator = env.unwrapped.integrator if hasattr(env, "unwrapped") else env.integrator
        return cls(integrator.model, integrator.road, integrator.dt, integrator.substeps)

    def _mapped(self, which: str, n: int) -> Any:
        if (which, n) not in self._maps:
            if len(self._maps) > 32:
                self._maps.clear()
            fun = self._step if which == "step" else self._observation
            self._maps[which, n] = fun.map(n)
        return self._maps[which, n]

    def step(self, z: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """z (M, 16), actions (M, 2) -> (dz'/dz (M, 16, 16), dz'/da (M, 16, 2))."""
        z, actions = np.atleast_2d(z), np.atleast_2d(actions)
        m = len(z)
        if m == 0:
            return np.zeros((0, N_SIM, N_SIM)), np.zeros((0, N_SIM, 2))
        dz, da = self._mapped("step", m)(z.T, actions.T)
        return (np.asarray(dz).reshape(N_SIM, m, N_SIM).transpose(1, 0, 2),
                np.asarray(da).reshape(N_SIM, m, 2).transpose(1, 0, 2))

    def observation(self, z: np.ndarray) -> np.ndarray:
        """z (M, 16) -> d obs / dz (M, 27, 16) of the clipped observation the env reports at z."""
        z = np.atleast_2d(z)
        m = len(z)
        if m == 0:
            return np.zeros((0, N_OBS, N_SIM))
        return np.asarray(self._mapped("obs", m)(z.T)).reshape(N_OBS, m, N_SIM).transpose(1, 0, 2)
