"""Least-squares solvers: the only module that imports jaxopt.

Each solver minimises 0.5 sum r(theta, *data)^2 for whitened residuals r
and returns a :class:`Solution`. Data are passed positionally (jaxopt's
implicit differentiation fails on keyword data with jax 0.10); implicit
differentiation is off, since the fitter differentiates nothing through
the solve.

Stopping: Levenberg-Marquardt (jaxopt's) stops when the gradient's l2 norm
falls below ``tol``; with whitened residuals the gradient J^T r is in units
of sigma, so ``GRADIENT_TOLERANCE`` means the same in float32 and float64.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message="jaxopt is no longer maintained", category=DeprecationWarning)
    import jaxopt

SOLVERS = ("lm", "gn", "lbfgsb")
GRADIENT_TOLERANCE = 1e-6  # [sigma]: |J^T r| at which the solvers stop, whitened units
INITIAL_DAMPING = 1e-3  # [1]: LM's initial damping, times the largest diagonal entry of J^T J (Madsen-Nielsen tau)
NONFINITE_PENALTY = 1e6  # [sigma]: a residual that is not finite (a step out of the physical range) counts as this
STEP_TOLERANCE = 1e-10  # [1]: LM stops when a step changes theta by less than this, relatively
NEWTON_DECREMENT_TOLERANCE = 1e-6  # [chi^2]: what the remaining Gauss-Newton step may still gain at convergence
MAX_ITERATIONS = 100


@dataclasses.dataclass(frozen=True)
class Solution:
    """What a solver returns.

    Attributes:
        theta: the optimum, float64 (P,).
        cost: 0.5 sum r^2 at the optimum (chi^2 / 2).
        iterations: iterations taken.
        converged: the point is an optimum (see :func:`solve`).
        gradient_norm: |J^T r| at the optimum [sigma].
        solver: its name.
        newton_decrement: chi^2 decrease the remaining Gauss-Newton step predicts.
    """

    theta: np.ndarray
    cost: float
    iterations: int
    converged: bool
    gradient_norm: float
    solver: str
    newton_decrement: float


def make_solver(residual_fun: Callable, solver: str = "lm", max_iterations: int = MAX_ITERATIONS,
                tol: float = GRADIENT_TOLERANCE) -> Callable:
    """``solve(theta0, *data) -> (theta, iterations, error)`` for one residual function.

    The iterations run in Python around the jitted residual function and its
    Jacobian (jaxopt's ``jit=False``): compiling jaxopt's whole loop with the
    renderer's derivatives inside takes minutes on CPU, while the loop's own
    work (a P x P solve) is negligible.

    Args:
        residual_fun: r(theta, *data), whitened residuals (M,).
        solver: "lm" (Levenberg-Marquardt), "gn" (Gauss-Newton) or "lbfgsb" (L-BFGS-B on 0.5 |r|^2,
            unbounded: the parameters are already unconstrained).
        max_iterations: iteration limit.
        tol: stopping tolerance on the gradient norm [sigma].
    """
    residual_fun = jax.jit(residual_fun)  # jacfwd of it (jaxopt's and the caller's) compiles once
    guarded = jax.jit(lambda theta, *data: _finite_or_penalty(residual_fun(theta, *data)))
    if solver == "lm":
        algorithm = jaxopt.LevenbergMarquardt(residual_fun=guarded, maxiter=max_iterations, tol=tol,
                                              damping_parameter=INITIAL_DAMPING,
                                              stop_criterion="madsen-nielsen", xtol=STEP_TOLERANCE, gtol=tol,
                                              solver="cholesky", materialize_jac=True, implicit_diff=False,
                                              jit=False)
    elif solver == "gn":
        algorithm = jaxopt.GaussNewton(residual_fun=guarded, maxiter=max_iterations, tol=tol,
                                       implicit_diff=False, jit=False)
    elif solver == "lbfgsb":
        cost = jax.jit(jax.value_and_grad(lambda theta, *data: 0.5 * jnp.sum(guarded(theta, *data) ** 2)))
        algorithm = jaxopt.LBFGSB(fun=cost, value_and_grad=True, maxiter=max_iterations, tol=tol,
                                  implicit_diff=False, jit=False)
    else:
        raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")

    def solve(theta0, *data):
        if solver == "lbfgsb":
            unbounded = (jnp.full_like(theta0, -jnp.inf), jnp.full_like(theta0, jnp.inf))
            params, state = algorithm.run(theta0, unbounded, *data)
        else:
            params, state = algorithm.run(theta0, *data)
        return params, state.iter_num, state.error

    return solve


def _finite_or_penalty(residuals):
    """Residuals with NaN or infinities replaced by NONFINITE_PENALTY, so that a solver rejects a step
    out of the physical range (exp overflow of a log size) instead of accepting NaN."""
    return jnp.where(jnp.isfinite(residuals), residuals, NONFINITE_PENALTY)


def solve(compiled: Callable, residual_fun: Callable, jacobian_fun: Callable, theta0, data, solver: str,
          max_iterations: int = MAX_ITERATIONS) -> Solution:
    """Run a solver from :func:`make_solver` and report honestly whether it converged.

    Converged means the Gauss-Newton step left at the solver's point would
    lower chi^2 by less than ``NEWTON_DECREMENT_TOLERANCE``, i.e. the point is
    within about 1e-3 standard errors of the optimum, whatever the solver's
    own stopping test said; that step is then taken (when it lowers chi^2),
    which brings the point to the optimum within rounding.
    """
    theta, iterations, _ = compiled(jnp.asarray(theta0), *data)
    residuals = np.asarray(residual_fun(theta, *data), np.float64)
    jacobian = np.asarray(jacobian_fun(theta, *data), np.float64)
    finite = bool(np.all(np.isfinite(residuals)) and np.all(np.isfinite(jacobian))
                  and np.all(np.isfinite(np.asarray(theta))))
    if finite:
        gradient = jacobian.T @ residuals
        step, *_ = np.linalg.lstsq(jacobian, residuals, rcond=None)
        decrement = float(gradient @ step)  # predicted chi^2 decrease of the remaining Gauss-Newton step
        # One Gauss-Newton step polishes the optimum to rounding (quadratic convergence), kept if it helps.
        polished = np.asarray(theta, np.float64) - step
        polished_residuals = np.asarray(residual_fun(jnp.asarray(polished), *data), np.float64)
        if np.all(np.isfinite(polished_residuals)) and polished_residuals @ polished_residuals <= residuals @ residuals:
            theta, residuals = polished, polished_residuals
    else:  # a solver that left the physical range: report it, do not hide it
        gradient, decrement = np.full(jacobian.shape[1], np.nan), float("nan")
    return Solution(theta=np.asarray(theta, np.float64), cost=float(0.5 * residuals @ residuals),
                    iterations=int(iterations), converged=finite and decrement <= NEWTON_DECREMENT_TOLERANCE,
                    gradient_norm=float(np.linalg.norm(gradient)), solver=solver, newton_decrement=decrement)
