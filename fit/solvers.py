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

SOLVERS = ("lm", "jaxopt-lm", "gn", "lbfgsb")
DAMPING_UP, DAMPING_DOWN = 4.0, 1.0 / 3.0  # [1]: the direct LM's damping factors after a rejected / accepted step
GRADIENT_TOLERANCE = 1e-6  # [sigma]: |J^T r| at which the solvers stop, whitened units
INITIAL_DAMPING = 1e-3  # [1]: LM's initial damping, times the largest diagonal entry of J^T J (Madsen-Nielsen tau)
NONFINITE_PENALTY = 1e6  # [sigma]: a residual that is not finite (a step out of the physical range) counts as this
STEP_TOLERANCE = 1e-5  # [1]: LM stops when a step changes theta by less than this, relatively (the
# Gauss-Newton polish of solve() then finishes the convergence)
NEWTON_DECREMENT_TOLERANCE = 1e-6  # [chi^2]: what the remaining Gauss-Newton step may still gain at convergence
# (1e-3 standard errors from the optimum). A float32 model's rounding (the renderer's 1e-4 of E, the
# footprint's coverage and node sums) moves its optimum and its Jacobian by a few 1e-2 standard errors
# (measured with the footprint model: a remaining decrement of 7e-4 on the 96 x 64 px test capture), so
# a float32 fit is converged within about 3e-2 standard errors: 1e-3 chi^2.
FLOAT32_NEWTON_DECREMENT_TOLERANCE = 1e-3
MAX_ITERATIONS = 100
MAX_POLISH_STEPS = 3  # Gauss-Newton steps after the solver (see solve())
POLISHED_DECREMENT = 1e-12  # [chi^2]: until the step left would gain less than this (about rounding)


@dataclasses.dataclass(frozen=True)
class Solution:
    """What a solver returns.

    Attributes:
        theta: the optimum, float64 (P,).
        cost: 0.5 sum r^2 at the optimum (chi^2 / 2).
        iterations: iterations taken: the solver's, plus the Gauss-Newton steps of :func:`solve`.
        converged: the point is an optimum (see :func:`solve`).
        gradient_norm: |J^T r| at the optimum [sigma].
        solver: its name.
        newton_decrement: chi^2 decrease the remaining Gauss-Newton step predicts.
        normal: J^T J (P, P) at ``theta``, float64, as the last evaluation left it (the covariance
            needs no other evaluation); None where unknown.
        residuals: the whitened residuals at ``theta`` (M,), float64; None where unknown.
        gradient: J^T r at ``theta`` (P,), float64; None where unknown.
    """

    theta: np.ndarray
    cost: float
    iterations: int
    converged: bool
    gradient_norm: float
    solver: str
    newton_decrement: float
    normal: np.ndarray | None = dataclasses.field(default=None, repr=False, compare=False)
    residuals: np.ndarray | None = dataclasses.field(default=None, repr=False, compare=False)
    gradient: np.ndarray | None = dataclasses.field(default=None, repr=False, compare=False)


def make_solver(residual_fun: Callable, solver: str = "lm", max_iterations: int = MAX_ITERATIONS,
                tol: float = GRADIENT_TOLERANCE, jacobian_fun: Callable | None = None) -> Callable:
    """``solve(theta0, *data) -> (theta, iterations, error)`` for one residual function.

    Levenberg-Marquardt and Gauss-Newton iterate in Python around the jitted
    residual function and its Jacobian (jaxopt's ``jit=False``): compiling
    jaxopt's whole loop with the renderer's derivatives inside costs another
    compilation of them per fit structure, while the loop's own work (a
    P x P solve) is small. L-BFGS-B is compiled whole (``jit=True``): run
    eagerly, jaxopt's L-BFGS-B and its line search retrace the cost at every
    step (measured here: 130 s against 0.3 s warm on a 4-parameter fit).

    Args:
        residual_fun: r(theta, *data), whitened residuals (M,); pass it jitted (the eager solvers
            call it as it is, and its Jacobian is taken of it, so both compile once).
        solver: "lm" (Levenberg-Marquardt on the normal equations, written here: the default),
            "jaxopt-lm" (jaxopt's Levenberg-Marquardt), "gn" (jaxopt's Gauss-Newton) or "lbfgsb"
            (jaxopt's L-BFGS-B on 0.5 |r|^2, unbounded: the parameters are already unconstrained).
            The direct LM is the default because jaxopt's eager loop costs about 0.3 s of dispatch
            per iteration on top of the compiled residual and Jacobian (measured on a 48 x 32 px,
            4-frame fit: 10 ms per residual, 70 ms per Jacobian, 1.5 s per jaxopt solve of 5
            iterations), more than the model itself for captures of up to about 10^5 values.
        max_iterations: iteration limit.
        tol: stopping tolerance on the gradient norm [sigma].
        jacobian_fun: J(theta, *data), the materialized Jacobian (M, P), for
            Gauss-Newton's products with J^T and J^T J; default jacfwd of
            ``residual_fun``.
    """
    if jacobian_fun is None:
        jacobian_fun = jax.jit(jax.jacfwd(residual_fun))

    # The eager solvers call the caller's compiled residual and Jacobian and guard their values
    # outside them: wrapping them in a new jitted function (or letting jaxopt take jacfwd of one)
    # would compile the renderer and its derivative once more per fit structure (measured: 4
    # compilations of 5 to 13 s each instead of 2 on a 4-parameter fit with an occluder).
    def guarded(theta, *data):
        return _finite_or_penalty(residual_fun(theta, *data))

    def guarded_jacobian(theta, *data):
        jacobian = jacobian_fun(theta, *data)
        return jnp.where(jnp.isfinite(jacobian), jacobian, 0.0)

    if solver == "lm":
        def direct(theta0, *data):
            return direct_levenberg_marquardt(MaterializedProblem(residual_fun, jacobian_fun, data), theta0,
                                              max_iterations, tol)
        return direct
    if solver == "jaxopt-lm":
        algorithm = _LevenbergMarquardt(residual_fun=guarded, maxiter=max_iterations, tol=tol,
                                        damping_parameter=INITIAL_DAMPING,
                                        stop_criterion="madsen-nielsen", xtol=STEP_TOLERANCE, gtol=tol,
                                        solver="cholesky", materialize_jac=True, jac_fun=guarded_jacobian,
                                        implicit_diff=False, jit=False)
    elif solver == "gn":
        algorithm = _DenseGaussNewton(residual_fun=guarded, maxiter=max_iterations, tol=tol,
                                      implicit_diff=False, jit=False)
        algorithm.jacobian_fun = guarded_jacobian
    elif solver == "lbfgsb":
        cost = jax.jit(jax.value_and_grad(
            lambda theta, *data: 0.5 * jnp.sum(_finite_or_penalty(residual_fun(theta, *data)) ** 2)))
        algorithm = jaxopt.LBFGSB(fun=cost, value_and_grad=True, maxiter=max_iterations, tol=tol,
                                  implicit_diff=False, jit=True)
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


class _LevenbergMarquardt(jaxopt.LevenbergMarquardt):
    """jaxopt's Levenberg-Marquardt using the given ``jac_fun`` with ``materialize_jac=True``: jaxopt
    0.8.5 sets its internal Jacobian only with ``materialize_jac=False`` and otherwise fails."""

    def __post_init__(self):
        super().__post_init__()
        if self.materialize_jac and self.jac_fun is not None:
            self._jac_fun = self.jac_fun


class _DenseGaussNewton(jaxopt.GaussNewton):
    """jaxopt's Gauss-Newton iteration (its loop, conjugate-gradient step and stopping test) with its
    products J^T r and J^T J v taken with the materialized Jacobian: jaxopt forms each by a fresh
    jvp and vjp of the residual function, which outside a compiled loop retraces the renderer at
    every product; with a few parameters and 1e4 to 1e6 residuals one Jacobian per iteration is
    cheaper. The Jacobian of the last point is kept for the step's products."""

    jacobian_fun = None
    _last = (None, None)

    def _jacobian(self, params, *args):
        if self._last[0] is not params:
            self._last = (params, self.jacobian_fun(params, *args))
        return self._last[1]

    def _jt_op(self, params, residual, *args, **kwargs):
        return self._jacobian(params, *args).T @ residual

    def _jtj_op(self, params, vec, *args, **kwargs):
        jacobian = self._jacobian(params, *args)
        return jacobian.T @ (jacobian @ vec)


def direct_levenberg_marquardt(problem, theta0, max_iterations: int = MAX_ITERATIONS,
                               tol: float = GRADIENT_TOLERANCE, progress=None):
    """Levenberg-Marquardt on the normal equations (J^T J + mu I) step = -J^T r of a problem with
    ``residuals(theta)`` and ``normal_equations(theta) -> (J^T J, J^T r, residuals)`` (float64
    NumPy; :mod:`fit.evaluate`), in NumPy around its compiled model (Levenberg's damping, as
    jaxopt's; mu / 3 after an accepted step, mu x 4 after a rejected one). The Jacobian itself is
    never needed. Non-finite residuals (a step out of the physical range) reject the step; non-finite
    normal-equation entries count as 0.

    Stops when |J^T r| < tol [sigma], when a step changes theta by less than STEP_TOLERANCE
    relatively, or after ``max_iterations`` normal-equation evaluations. Returns (theta, iterations,
    gradient norm) like a jaxopt run; :func:`solve` then polishes and judges convergence.

    Args:
        progress: optional callable(iteration, chi2) after each accepted or final step.
    """
    theta = np.asarray(theta0, np.float64)
    residuals = _guarded(problem.residuals(theta))
    cost = float(residuals @ residuals)
    mu, iterations, gradient_norm = None, 0, float("inf")
    while iterations < max_iterations:
        normal, gradient, _ = problem.normal_equations(theta)
        normal, gradient = _zero_nonfinite(normal), _zero_nonfinite(gradient)
        iterations += 1
        gradient_norm = float(np.linalg.norm(gradient))
        if gradient_norm < tol:
            break
        if mu is None:  # Levenberg's damping mu I, mu starting at tau max diag(J^T J) (Madsen-Nielsen)
            mu = INITIAL_DAMPING * float(np.max(np.diag(normal)))
        converged_step = False
        while True:
            try:
                step = np.linalg.solve(normal + mu * np.eye(len(theta)), -gradient)
            except np.linalg.LinAlgError:
                mu *= DAMPING_UP
                continue
            trial = theta + step
            trial_residuals = _guarded(problem.residuals(trial))
            trial_cost = float(trial_residuals @ trial_residuals)
            if np.isfinite(trial_cost) and trial_cost <= cost:
                converged_step = bool(np.all(np.abs(step) <= STEP_TOLERANCE * (np.abs(theta) + STEP_TOLERANCE)))
                theta, residuals, cost = trial, trial_residuals, trial_cost
                mu = max(mu * DAMPING_DOWN, 1e-15 * float(np.max(np.diag(normal))))
                break
            mu *= DAMPING_UP
            if mu > 1e12 * float(np.max(np.diag(normal))):  # no step lowers chi^2: at the optimum to rounding
                converged_step = True
                break
        if progress is not None:
            progress(iterations, cost)
        if converged_step:
            break
    return theta, iterations, gradient_norm


def _guarded(residuals) -> np.ndarray:
    residuals = np.asarray(residuals, np.float64)
    return np.where(np.isfinite(residuals), residuals, NONFINITE_PENALTY)


def _zero_nonfinite(values) -> np.ndarray:
    values = np.asarray(values, np.float64)
    return np.where(np.isfinite(values), values, 0.0)


def _finite_or_penalty(residuals):
    """Residuals with NaN or infinities replaced by NONFINITE_PENALTY, so that a solver rejects a step
    out of the physical range (exp overflow of a log size) instead of accepting NaN."""
    return jnp.where(jnp.isfinite(residuals), residuals, NONFINITE_PENALTY)


@dataclasses.dataclass
class MaterializedProblem:
    """A least-squares problem from a residual function and its materialized Jacobian (M, P) with
    their data: the interface of :class:`fit.evaluate.PoseByPose` (``residuals``,
    ``normal_equations``) for jaxopt's solvers and for small problems."""

    residual_fun: Callable
    jacobian_fun: Callable
    data: tuple

    def residuals(self, theta) -> np.ndarray:
        return np.asarray(self.residual_fun(jnp.asarray(theta), *self.data), np.float64)

    def normal_equations(self, theta):
        residuals = self.residuals(theta)
        jacobian = np.asarray(self.jacobian_fun(jnp.asarray(theta), *self.data), np.float64)
        return jacobian.T @ jacobian, jacobian.T @ residuals, residuals


def solve(problem, theta0, solver: str = "lm", compiled: Callable | None = None,
          max_iterations: int = MAX_ITERATIONS, progress=None, near_optimum: bool = False,
          accept_decrement: float | None = None, evaluated: Solution | None = None) -> Solution:
    """Run a solver and report honestly whether it converged.

    Args:
        problem: ``residuals(theta)`` and ``normal_equations(theta)`` (:class:`fit.evaluate.PoseByPose`
            or :class:`MaterializedProblem`).
        theta0: the start.
        solver: its name (:data:`SOLVERS`).
        compiled: for the jaxopt solvers, ``solve(theta0, *data) -> (theta, iterations, error)`` from
            :func:`make_solver` (its data are ``problem.data``); None for the direct LM, which works on
            the problem's normal equations.
        progress: optional callable(iteration, chi2) of the direct LM.
        near_optimum: theta0 is expected within a few standard errors of the optimum (a fit of the
            same data binned coarser, :func:`fit.fitter.fit_capture`): Gauss-Newton steps first
            (two normal-equation evaluations where they converge), the solver only if they do not.
        accept_decrement: with ``near_optimum``, the Gauss-Newton steps stop once the step left
            would gain at most this [chi^2] (an intermediate solve, e.g. of an outlier round that
            another will follow); ``converged`` is still judged at the strict tolerance.
        evaluated: with ``near_optimum``, a Solution of this same problem at ``theta0`` whose
            normal equations it carries: the first evaluation is not repeated.

    The solver's point is polished by Gauss-Newton steps (at most
    ``MAX_POLISH_STEPS``, each kept only if it lowers chi^2 or moves theta
    by less than 1e-3 standard errors (where comparing chi^2 is comparing
    rounding), until the step
    left would gain less than ``POLISHED_DECREMENT``; near the optimum they
    converge quadratically, to rounding). Converged means the
    Gauss-Newton step left at the returned point would lower chi^2 by less
    than ``NEWTON_DECREMENT_TOLERANCE``, i.e. the point is within about 1e-3
    standard errors of the optimum (float32 data:
    ``FLOAT32_NEWTON_DECREMENT_TOLERANCE``, 3e-2), whatever the solver's own
    stopping test said. The solver may therefore stop early (``STEP_TOLERANCE``).
    """
    tolerance = (FLOAT32_NEWTON_DECREMENT_TOLERANCE if _model_dtype(problem) == jnp.float32
                 else NEWTON_DECREMENT_TOLERANCE)
    if near_optimum:
        # stops as soon as the point is converged (each further evaluation a full-resolution one)
        enough = tolerance if accept_decrement is None else max(tolerance, accept_decrement)
        polished = _polish(problem, np.asarray(theta0, np.float64), tolerance, enough, evaluated)
        if polished.converged or polished.newton_decrement <= enough:
            return dataclasses.replace(polished, solver=solver)
        steps = polished.iterations
        theta0 = polished.theta if np.all(np.isfinite(polished.theta)) else theta0
    else:
        steps = 0
    if compiled is None:
        theta, iterations, _ = direct_levenberg_marquardt(problem, theta0, max_iterations, progress=progress)
    else:
        theta, iterations, _ = compiled(jnp.asarray(theta0), *problem.data)
    polished = _polish(problem, np.asarray(theta, np.float64), tolerance)
    return dataclasses.replace(polished, iterations=steps + int(iterations) + polished.iterations, solver=solver)


def _polish(problem, theta, tolerance, enough: float = POLISHED_DECREMENT, evaluated: Solution | None = None) -> Solution:
    """Gauss-Newton steps from theta while they lower chi^2 (see :func:`solve`), until the step left
    would gain less than ``enough`` [chi^2]; converged where that is at most ``tolerance``;
    ``iterations``: the steps kept. ``evaluated``: a Solution at theta carrying its normal equations."""
    from fit.evaluate import gauss_newton_step

    if evaluated is not None and evaluated.normal is not None and evaluated.gradient is not None:
        normal, gradient, residuals = evaluated.normal, evaluated.gradient, evaluated.residuals
    else:
        normal, gradient, residuals = problem.normal_equations(theta)
    decrement, polishes, steps = float("nan"), 0, 0
    while _finite(theta, residuals, normal, gradient):
        step = gauss_newton_step(normal, gradient)
        decrement = float(gradient @ step)  # predicted chi^2 decrease of the remaining Gauss-Newton step
        if decrement <= enough or polishes == MAX_POLISH_STEPS:
            break
        # A Gauss-Newton step from near the optimum converges quadratically; kept only if it lowers chi^2.
        polished = theta - step
        polished_normal, polished_gradient, polished_residuals = problem.normal_equations(polished)
        polishes += 1
        # Within 1e-3 standard errors the chi^2 comparison is rounding; the Gauss-Newton step is then exact.
        # (the diagonal of a near-singular pinv can round below 0 far from the optimum: clipped)
        small = np.all(np.abs(step) <= 1e-3 * np.sqrt(np.maximum(np.diag(np.linalg.pinv(normal)), 0.0)))
        if not (_finite(polished, polished_residuals, polished_normal, polished_gradient)
                and (small or polished_residuals @ polished_residuals <= residuals @ residuals)):
            break
        theta, residuals, normal, gradient = polished, polished_residuals, polished_normal, polished_gradient
        steps += 1
    finite = _finite(theta, residuals, normal, gradient)  # False: a solver that left the physical range, reported
    return Solution(theta=theta, cost=float(0.5 * residuals @ residuals) if finite else float("nan"),
                    iterations=steps, converged=finite and decrement <= tolerance,
                    gradient_norm=float(np.linalg.norm(gradient)), solver="", newton_decrement=decrement,
                    normal=np.asarray(normal, np.float64), residuals=np.asarray(residuals, np.float64),
                    gradient=np.asarray(gradient, np.float64))


def _model_dtype(problem):
    data = getattr(problem, "data", None)
    leaves = jax.tree.leaves(data)
    return leaves[0].dtype if leaves else jnp.float64


def _finite(*arrays) -> bool:
    return bool(all(np.all(np.isfinite(np.asarray(a))) for a in arrays))
