"""Fit a capture: free parameters by name, a closed-form start, a jaxopt solve, covariance.

The public entry point is :func:`fit_capture`. A fit's compiled solver is
cached by its structure (free parameters, frames and pixel count), so
fitting many captures of the same shape compiles once.
"""

from __future__ import annotations

import copy
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from fit import model
from fit.capture_file import Capture
from fit.solvers import MAX_ITERATIONS, Solution, make_solver, solve
from render.camera import pixel_centers
from render.scene import RectLight
from shadowfit.scene_file import scene_from_dict

PLACEHOLDER = {"radiance": 1.0, "intensity": 1.0, "albedo": 0.5, "size": [1.0, 1.0], "radius": 1.0}  # start values of unknown fields [SI]
SIZE_CANDIDATES = (0.05, 0.1, 0.2, 0.4, 0.8)  # start sizes tried, times the light's distance to the receiver [1]
_COMPILED: dict = {}


@dataclasses.dataclass(frozen=True)
class FitResult:
    """A fit's outcome.

    Attributes:
        layout: the free parameters' layout.
        theta: optimum in fitted coordinates (P,).
        values: name -> natural value (array), fitted parameters only.
        standard_errors: name -> standard error of the natural value.
        covariance_theta: covariance of theta (P, P).
        correlation: correlation matrix (P, P), order of ``layout.labels()``.
        chi2: sum of squared whitened residuals.
        dof: degrees of freedom (used values - P).
        solution: the solver's report (iterations, converged, ...).
        singular_values: of the whitened Jacobian at the optimum, descending.
        scenes: every pose's fitted scene.
        timings_s: seconds for "start", "compile_and_solve" (first solve of this
            structure includes compilation), "covariance".
    """

    layout: model.ParameterLayout
    theta: np.ndarray
    values: dict
    standard_errors: dict
    covariance_theta: np.ndarray
    correlation: np.ndarray
    chi2: float
    dof: int
    solution: Solution
    singular_values: np.ndarray
    scenes: tuple
    timings_s: dict

    @property
    def reduced_chi2(self) -> float:
        return self.chi2 / max(self.dof, 1)

    @property
    def converged(self) -> bool:
        return self.solution.converged


def default_free(scene) -> tuple[str, ...]:
    """The free parameters a scene suggests: the light's emission and size, and the albedo."""
    light = scene.light
    if isinstance(light, RectLight):
        return ("radiance", "size", "albedo")
    name = type(light).__name__
    if name == "DiskLight":
        return ("radiance", "radius", "albedo")
    if name == "PointLight":
        raise ValueError("point-light scenes are fitted through the point model of a rect or disk light")
    return ("radiance", "albedo")


def scenes_from_capture(capture: Capture, fill: dict | None = None) -> tuple:
    """Every pose's scene, unknown (null) fields set from ``fill`` or placeholders.

    Args:
        capture: the loaded capture.
        fill: {"light.size": [w, h], ...} start values for unknown fields.
    """
    fill = dict(fill or {})
    scenes = []
    for data in capture.poses:
        data = copy.deepcopy(data)
        for name in capture.unknown:
            section, key = name.split(".", 1)
            if data[section].get(key) is None:
                data[section][key] = fill.get(name, PLACEHOLDER.get(key))
        scene, _ = scene_from_dict(data)
        scenes.append(scene)
    return tuple(scenes)


def observations(capture: Capture) -> model.Observations:
    """Every pixel of every frame as fit data; clipped and hot pixels get weight 0."""
    x, y = pixel_centers(capture.camera)
    count = x.size
    signal = capture.signal.reshape(len(capture.signal), count)
    weight = capture.usable.reshape(signal.shape) / model.noise_sigma(signal, capture.sensor)
    return model.Observations(
        signal=jnp.asarray(signal), weight=jnp.asarray(weight), exposure=jnp.asarray(capture.exposure_s),
        x=jnp.asarray(x).ravel(), y=jnp.asarray(y).ravel(), channel=jnp.asarray(capture.channel).ravel(),
        illumination=jnp.asarray(capture.illumination).ravel(),
    )


def _functions(layout, frame_pose, solver, max_iterations):
    """(residual, jacobian, solve), jitted, shared by every fit of this structure."""
    key = (layout.names, tuple(sorted((k, (s.start, s.stop)) for k, s in layout.slices.items())), layout.point,
           frame_pose, solver, max_iterations)
    if key not in _COMPILED:
        def residual(theta, data, scenes, base_center, camera, sensor):
            return model.whitened_residuals(theta, layout, scenes, frame_pose, base_center, camera, sensor, data)

        residual = jax.jit(residual)
        # jacfwd of the jitted residual: the same compiled derivative as jaxopt's own, so it compiles once
        _COMPILED[key] = (residual, jax.jacfwd(residual), make_solver(residual, solver, max_iterations))
    return _COMPILED[key]


def initial_theta(layout, capture: Capture, scenes, data, residual, base_center) -> np.ndarray:
    """A closed-form start: for each candidate size (a scan over SIZE_CANDIDATES times the light's
    distance), the emission that best fits linearly (the signal is proportional to it); the
    candidate with the lowest chi^2 wins."""
    scene = scenes[0]
    theta = np.zeros(layout.size)
    for name in layout.names:
        sl = layout.slices[name]
        if name == "position":
            theta[sl] = np.asarray(model.light_center(scene.light))
        elif name == "albedo":
            theta[sl] = model.to_theta(name, float(scene.receiver.albedo))
        elif name in ("radiance", "intensity"):
            theta[sl] = 0.0
    distance = float(abs(np.dot(np.asarray(model.light_center(scene.light)) - np.asarray(scene.receiver.origin),
                                np.asarray(scene.receiver.normal))))
    size_names = [n for n in ("size", "radius") if n in layout.names]
    candidates = [None] if not size_names else [c * distance for c in SIZE_CANDIDATES]
    emission = "radiance" if "radiance" in layout.names else ("intensity" if "intensity" in layout.names else None)
    args = (data, scenes, base_center, cameras_of(capture), capture.sensor)
    best = None
    for candidate in candidates:
        trial = theta.copy()
        if candidate is not None:
            width = layout.slices[size_names[0]]
            aspect = _aspect(scene.light) if size_names[0] == "size" else np.ones(1)
            trial[width] = np.log(candidate * aspect)
        if emission is not None:
            sl = layout.slices[emission]
            trial[sl] = 0.0
            r0 = np.asarray(residual(jnp.asarray(trial), *args))  # = w (d - p1) with unit emission
            weighted_data = np.asarray((data.signal * data.weight).ravel())
            weighted_model = weighted_data - r0  # = w p1
            scale = float(weighted_data @ weighted_model / max(weighted_model @ weighted_model, 1e-300))
            trial[sl] = np.log(max(scale, 1e-300))
        chi2 = float(np.sum(np.asarray(residual(jnp.asarray(trial), *args)) ** 2))
        if best is None or chi2 < best[0]:
            best = (chi2, trial)
    return best[1]


def cameras_of(capture: Capture):
    return capture.camera


def _aspect(light) -> np.ndarray:
    size = np.asarray(light.size, np.float64)
    return size / np.sqrt(size[0] * size[1])


def fit_capture(capture: Capture, free=None, solver: str = "lm", start: dict | None = None,
                max_iterations: int = MAX_ITERATIONS) -> FitResult:
    """Fit the named parameters of a capture's scene to its frames.

    Args:
        capture: from :func:`fit.capture_file.load_capture`.
        free: parameter names (see :mod:`fit.model`); None for :func:`default_free`.
        solver: "lm", "gn" or "lbfgsb".
        start: optional start values {name: natural value} replacing the closed-form start.
        max_iterations: solver iteration limit.

    Returns:
        A :class:`FitResult`. ``result.converged`` is False when the solver
        did not reach an optimum; the result is still returned, never hidden.
    """
    timings = {}
    clock = time.perf_counter()
    scenes = scenes_from_capture(capture)
    free = default_free(scenes[0]) if free is None else tuple(free)
    layout = model.layout_for(free, scenes[0])
    frame_pose = tuple(int(p) for p in capture.pose)
    residual, jacobian, compiled = _functions(layout, frame_pose, solver, max_iterations)
    data = observations(capture)
    base_center = jnp.asarray(model.light_center(scenes[0].light))
    args = (data, scenes, base_center, capture.camera, capture.sensor)
    theta0 = initial_theta(layout, capture, scenes, data, residual, base_center)
    for name, value in (start or {}).items():
        theta0[layout.slices[name]] = model.to_theta(name, value)
    timings["start"] = time.perf_counter() - clock
    clock = time.perf_counter()
    solution = solve(compiled, residual, jacobian, theta0, args, solver, max_iterations)
    timings["compile_and_solve"] = time.perf_counter() - clock
    clock = time.perf_counter()
    result = summarise(layout, solution, np.asarray(jacobian(jnp.asarray(solution.theta), *args), np.float64),
                       int(np.count_nonzero(np.asarray(data.weight))), scenes, base_center, timings)
    timings["covariance"] = time.perf_counter() - clock
    return result


def summarise(layout, solution: Solution, jac: np.ndarray, used: int, scenes, base_center, timings) -> FitResult:
    """Covariance (J^T J)^-1 of the whitened problem (the noise model is absolute), the delta method
    to natural values, correlations and singular values."""
    singular = np.linalg.svd(jac, compute_uv=False)
    covariance = np.linalg.pinv(jac.T @ jac)
    sigma_theta = np.sqrt(np.diag(covariance))
    correlation = covariance / np.outer(sigma_theta, sigma_theta)
    values, errors = {}, {}
    for name in layout.names:
        sl = layout.slices[name]
        values[name] = np.asarray(model.from_theta(name, jnp.asarray(solution.theta[sl])), np.float64)
        errors[name] = model.natural_jacobian(name, solution.theta[sl]) * sigma_theta[sl]
    fitted = tuple(model.apply(jnp.asarray(solution.theta), layout, s, base_center) for s in scenes)
    return FitResult(layout=layout, theta=solution.theta, values=values, standard_errors=errors,
                     covariance_theta=covariance, correlation=correlation, chi2=2.0 * solution.cost,
                     dof=used - layout.size, solution=solution, singular_values=singular, scenes=fitted,
                     timings_s=timings)
