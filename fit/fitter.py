"""Fit a capture: free parameters by name, a closed-form start, a jaxopt solve, covariance.

The public entry point is :func:`fit_capture`. A fit's compiled solver is
cached by its structure (free parameters, frames and pixel count), so
fitting many captures of the same shape compiles once.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from fit import evaluate, goodness, lens_uncertainty, mapping_uncertainty, model, outliers
from fit.binning import straddling_blocks
from fit.capture_file import PLACEHOLDER, SATURATION_MARGIN_DN, Capture, binned  # noqa: F401  (PLACEHOLDER: public here too)
from fit.identify import diagnose
from fit.regions import region_maps
from fit.solvers import MAX_ITERATIONS, Solution, make_solver, solve
from fit.evaluate import PoseByPose, WholeProgram
from render.measurement import footprint_radiance, shadow_kink_in_footprint
from render.scene import RectLight

CLIP_GUARD_SIGMA = 4.0  # [1]: pixels predicted within this many sigma of the white level are left out
START_AGREEMENT_SIGMA = 1e-3  # [standard errors]: a start whose optimum is this close reached the kept one
SIZE_CANDIDATES = (0.05, 0.1, 0.2, 0.4, 0.8)  # start sizes tried, times the light's distance to the receiver [1]
MEASUREMENTS = ("footprint", "center")
COARSE_VALUES = 6000  # values per frame beyond which a fit starts on a coarser binning (coarse_binning)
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
        solution: the solver's report (converged, ...) of the last solve; its ``iterations`` count
            every solve of the fit (each start's, every refit's, a coarse stage's), LM iterations
            and Gauss-Newton steps.
        singular_values: of the whitened Jacobian at the optimum, descending.
        verdicts: unresolved directions (:func:`fit.identify.diagnose`).
        used: number of (pixel, frame) values fitted.
        observations: the data and final weights the optimum is for.
        scenes: every pose's fitted scene.
        starts: the multi-start summary: "count" solves, how many
            "reached_optimum" (the kept one, within 1e-3 standard errors) and
            "converged", and each one's "chi2".
        data: what was fitted: "frames", "values" (frames x values per
            frame), "used", "binning" [px], "pixel_mapping", "dtype".
        outliers: the values left out as outliers (:class:`fit.outliers.Outliers`).
        model_mismatch: None, or the verdict of :func:`fit.goodness.verdict`
            (the reduced chi^2 exceeds what the noise allows).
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
    verdicts: tuple = ()
    used: int = 0
    observations: object = None
    starts: dict | None = None
    data: dict | None = None
    outliers: object = None
    model_mismatch: dict | None = None

    @property
    def reduced_chi2(self) -> float:
        return self.chi2 / max(self.dof, 1)

    @property
    def converged(self) -> bool:
        return self.solution.converged

    @property
    def image_shape(self) -> tuple[int, int]:
        """(ny, nx) of the fitted values' grid."""
        return tuple(self.data["image_shape"])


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
    """Every pose's scene, unknown (null) fields set from ``fill`` or placeholders
    (:meth:`fit.capture_file.Capture.pose_scenes`: parsed once per capture).

    Args:
        capture: the loaded capture.
        fill: {"light.size": [w, h], ...} start values for unknown fields.
    """
    return capture.pose_scenes(fill)


def measurement_of(capture: Capture, kind: str = "footprint") -> model.Measurement:
    """The measurement model of a capture: footprints as wide as its binning, its PSF (capture.json
    ``optics.psf_sigma_px``, in units of the values' grid: px / binning)."""
    if kind not in MEASUREMENTS:
        raise ValueError(f"measurement must be one of {', '.join(MEASUREMENTS)}, got {kind!r}")
    psf = float(getattr(capture, "psf_sigma_px", 0.0) or 0.0) / capture.binning
    if kind == "center" and psf > 0.0:
        raise ValueError("the centre-sampled measurement model has no PSF; use the footprint model")
    return model.Measurement(kind=kind, width_px=float(capture.binning), psf_sigma_px=psf,
                             grid=tuple(capture.x_px.shape) if psf > 0.0 else ())


def footprint_valid(capture: Capture, scenes, measurement: model.Measurement) -> np.ndarray:
    """(P, ny, nx) bool: values whose footprint the model treats exactly (``valid`` of
    :func:`render.measurement.footprint_radiance`), per pose; with a PSF, also every value within its
    kernel radius of an invalid one. Validity depends only on the camera, the receiver, its patches
    and the occluders, none of them fitted."""
    shape = capture.x_px.shape
    if measurement.kind == "center":
        return np.ones((len(scenes),) + shape, bool)
    out = []
    for p, scene in enumerate(scenes):
        valid = _pose_map(capture, p, lambda camera, x, y, homography, shape: _validity(
            scene, camera, x, y, measurement.width_px, measurement.order, homography, shape))
        out.append(_within_psf(valid, measurement))
    return np.stack(out)


def _within_psf(valid: np.ndarray, measurement: model.Measurement) -> np.ndarray:
    """``valid`` (ny, nx) less every value within the PSF's kernel radius of an invalid one."""
    if measurement.psf_sigma_px == 0.0:
        return valid
    radius = model.psf_radius_px(measurement.psf_sigma_px)
    return ~ndimage.binary_dilation(~valid, structure=np.ones((3, 3), bool), iterations=radius)


def problem_footprint_valid(capture: Capture, problem: evaluate.PoseByPose, measurement: model.Measurement
                            ) -> np.ndarray:
    """:func:`footprint_valid` from the footprint geometry a float64 :class:`fit.evaluate.PoseByPose`
    keeps (:meth:`~fit.evaluate.PoseByPose.pose_valid`: the same footprints, computed once for both);
    poses without a frame count as valid (no value uses them)."""
    ny, nx = capture.x_px.shape
    m = model.psf_radius_px(measurement.psf_sigma_px) if measurement.psf_sigma_px > 0.0 else 0
    fitted = set(int(q) for q in capture.pose)
    out = []
    for p in range(len(problem.scenes)):
        if p not in fitted:
            out.append(np.ones((ny, nx), bool))
            continue
        valid = problem.pose_valid(p).reshape(ny + 2 * m, nx + 2 * m)[m:m + ny, m:m + nx]
        out.append(_within_psf(valid, measurement))
    return np.stack(out)


def _pose_map(capture: Capture, p: int, function) -> np.ndarray:
    """``function(camera, x, y, homography, shape)`` over every value of pose p
    (:func:`fit.evaluate.map_values`)."""
    return evaluate.map_values(capture, p, function)


@functools.partial(jax.jit, static_argnames=("order",))
def _validity(scene, camera, x, y, width_px, order, homography, shape=None):
    return footprint_radiance(scene, camera, x, y, width_px, order, homography, shape)[1]


def fitted_mask(capture: Capture, scenes, measurement: model.Measurement | None = None,
                valid: np.ndarray | None = None) -> np.ndarray:
    """(F, ny, nx) bool: the values a fit uses: neither clipped nor hot, (binned) no edge inside
    the block (:func:`fit.binning.straddling_blocks`), and a footprint the model treats exactly
    (``valid``, (P, ny, nx): :func:`footprint_valid`, computed here when not given)."""
    measurement = measurement_of(capture) if measurement is None else measurement
    valid = footprint_valid(capture, scenes, measurement) if valid is None else valid
    return capture.usable & ~straddling_blocks(capture, scenes)[capture.pose] & valid[capture.pose]


def observations(capture: Capture, scenes, measurement: model.Measurement | None = None,
                 valid: np.ndarray | None = None) -> model.Observations:
    """Every value (pixel or binned block) of every frame as fit data; those outside
    :func:`fitted_mask` get weight 0. The weights are the measured values' sigma, for the first
    solve only (see :func:`guarded_weights`)."""
    measurement = measurement_of(capture) if measurement is None else measurement
    count = capture.x_px.size
    signal = capture.signal.reshape(len(capture.signal), count)
    weight = fitted_mask(capture, scenes, measurement, valid).reshape(signal.shape) / model.noise_sigma(
        signal, capture.sensor, capture.pixels_per_value, capture_prnu(capture))
    st = capture.receiver_st()
    empty = jnp.zeros(0)
    psf_x, psf_y, psf_shape = _psf_grid(capture, measurement)
    x, y, shape = capture.ideal_values()  # the values as the renderer's ideal camera sees them
    return model.Observations(
        signal=jnp.asarray(signal), weight=jnp.asarray(weight), exposure=jnp.asarray(capture.exposure_s),
        x=jnp.asarray(x).ravel(), y=jnp.asarray(y).ravel(),
        response=jnp.asarray(capture.response).ravel(),
        receiver_st=empty if st is None else jnp.asarray(st.reshape(len(st), count, 2)),
        homographies=empty if capture.homographies is None else jnp.asarray(capture.homographies),
        psf_x=psf_x, psf_y=psf_y,
        footprint_shape=None if shape is None else jnp.asarray(shape.reshape(count, 2, 2)),
        psf_footprint_shape=psf_shape,
    )


def _psf_grid(capture: Capture, measurement: model.Measurement):
    """The values' grid widened by the PSF kernel's radius (flattened x, y [px] in the ideal image,
    and with a lens distortion the footprints' shapes, else None), or empty arrays and None: the
    margin at the geometric block centres, the interior at the values' own centres."""
    if measurement.psf_sigma_px == 0.0:
        return jnp.zeros(0), jnp.zeros(0), None
    m = model.psf_radius_px(measurement.psf_sigma_px)
    b = capture.binning
    ny, nx = capture.x_px.shape
    columns, rows = np.meshgrid(np.arange(-m, nx + m), np.arange(-m, ny + m))
    x = (columns + 0.5) * b - 0.5
    y = (rows + 0.5) * b - 0.5
    x[m:m + ny, m:m + nx] = capture.x_px
    y[m:m + ny, m:m + nx] = capture.y_px
    x, y, shape = capture.ideal_values(x, y)
    return (jnp.asarray(x.ravel()), jnp.asarray(y.ravel()),
            None if shape is None else jnp.asarray(shape.reshape(-1, 2, 2)))


def _functions(layout, frame_pose, mapping, solver, max_iterations, measurement: model.Measurement | None = None):
    """(residual, jacobian, solve), jitted: the whole-program model of every frame (jaxopt's
    solvers; the default "lm" works pose by pose, :mod:`fit.evaluate`); residual and Jacobian are
    shared by every fit of this structure whatever the solver, so they compile once."""
    measurement = model.Measurement() if measurement is None else measurement
    key = (layout.names, tuple(sorted((k, (s.start, s.stop)) for k, s in layout.slices.items())), layout.point,
           frame_pose, mapping, measurement)
    if key not in _COMPILED:
        def residual(theta, data, scenes, base_center, camera, sensor):
            theta = theta.astype(data.signal.dtype)  # the solver's float64 theta in a float32 model
            return model.whitened_residuals(theta, layout, scenes, frame_pose, base_center, camera, sensor, data,
                                            mapping, measurement)

        residual = jax.jit(residual)
        # jacfwd of the jitted residual: the same compiled derivative as jaxopt's own, so it compiles once
        _COMPILED[key] = (residual, jax.jacfwd(residual), {})
    residual, jacobian, solvers = _COMPILED[key]
    if (solver, max_iterations) not in solvers:
        solvers[(solver, max_iterations)] = make_solver(residual, solver, max_iterations, jacobian_fun=jacobian)
    return residual, jacobian, solvers[(solver, max_iterations)]


def least_squares(layout, capture: Capture, scenes, data: model.Observations, measurement: model.Measurement,
                  solver: str = "lm", max_iterations: int = MAX_ITERATIONS, dtype=jnp.float64, progress=None):
    """(problem, compiled): the fit's least-squares problem and, for jaxopt's solvers, their
    compiled solve (None for the direct LM).

    "lm" gets :class:`fit.evaluate.PoseByPose` (pose by pose, normal equations without the
    Jacobian; ``progress(done, total)`` after each pose); the jaxopt solvers get
    :class:`fit.evaluate.WholeProgram` (one program of every frame, its Jacobian materialized).
    """
    frame_pose = tuple(int(p) for p in capture.pose)
    base_center = jnp.asarray(model.light_center(scenes[0].light))
    args = cast_floats((data, scenes, base_center, capture.camera, capture.sensor), dtype)
    if solver == "lm":
        return PoseByPose(layout, capture.pixel_mapping, measurement, *args, frame_pose=frame_pose,
                          progress=progress), None
    residual, jacobian, compiled = _functions(layout, frame_pose, capture.pixel_mapping, solver, max_iterations,
                                              measurement)
    return WholeProgram(residual, jacobian, args), compiled


def initial_theta(layout, scenes, problem) -> np.ndarray:
    """A closed-form start: for each candidate size (a scan over SIZE_CANDIDATES times the light's
    distance), the emission that best fits linearly (the signal is proportional to it); the
    candidate with the lowest chi^2 wins.

    Args:
        layout: the free parameters.
        scenes: every pose's scene (float64).
        problem: the fit's least-squares problem (:func:`least_squares`).
    """
    data = problem.observations
    scene = scenes[0]
    theta = np.zeros(layout.size)
    for name in layout.names:
        sl = layout.slices[name]
        if name == "position":
            theta[sl] = np.asarray(model.light_center(scene.light))
        elif name == "albedo":
            theta[sl] = model.to_theta(name, float(scene.receiver.albedo))
        elif name in ("radiance", "intensity"):
            theta[sl] = 0.0  # unit emission; scaled below
    distance = float(abs(np.dot(np.asarray(model.light_center(scene.light)) - np.asarray(scene.receiver.origin),
                                np.asarray(scene.receiver.normal))))
    size_names = [n for n in ("size", "radius") if n in layout.names]
    candidates = [None] if not size_names else [c * distance for c in SIZE_CANDIDATES]
    emission = "radiance" if "radiance" in layout.names else ("intensity" if "intensity" in layout.names else None)
    best = None
    for candidate in candidates:
        trial = theta.copy()
        if candidate is not None:
            width = layout.slices[size_names[0]]
            aspect = _aspect(scene.light) if size_names[0] == "size" else np.ones(1)
            trial[width] = np.log(candidate * aspect)
        residuals = problem.residuals(trial)
        if emission is not None:  # the signal is proportional to the emission: its best scale is linear
            weighted_data = np.asarray((data.signal * data.weight).ravel(), np.float64)
            weighted_model = weighted_data - residuals  # w p1, with unit emission (its log is 0)
            scale = max(float(weighted_data @ weighted_model / max(weighted_model @ weighted_model, 1e-300)), 1e-300)
            trial[layout.slices[emission]] = np.log(scale)
            residuals = weighted_data - scale * weighted_model
        chi2 = float(residuals @ residuals)
        if best is None or chi2 < best[0]:
            best = (chi2, trial)
    return best[1]


def _aspect(light) -> np.ndarray:
    size = np.asarray(light.size, np.float64)
    return size / np.sqrt(size[0] * size[1])


def guarded_weights(capture: Capture, predicted, used) -> np.ndarray:
    """1 / sigma at the predicted signal where ``used`` and the prediction (of a block's brightest
    pixel, when binned) is more than CLIP_GUARD_SIGMA below the white level; 0 elsewhere.

    Weights from the measured values (the first solve's) bias the fit: a
    value that fluctuated low gets a larger weight, which pulls the emission
    down by about one electron per pixel, many standard errors over 1e5
    values. Weights from the model's prediction do not (Pearson's chi^2 in
    place of Neyman's). A value whose prediction is near the white level is
    clipped when the noise pushes it up and kept when it pushes it down, so
    the kept ones are biased low (censoring): those are left out.
    """
    sigma = model.noise_sigma(predicted, capture.sensor, capture.pixels_per_value, capture_prnu(capture))
    peak = predicted * capture.peak_share.ravel()  # the brightest pixel of a binned block
    headroom = float(capture.sensor.white_level) - float(capture.sensor.black_level) - SATURATION_MARGIN_DN
    return np.where(used & (peak + CLIP_GUARD_SIGMA * model.noise_sigma(peak, capture.sensor) < headroom),
                    1.0 / sigma, 0.0)


def fit_capture(capture: Capture, free=None, solver: str = "lm", start: dict | None = None,
                max_iterations: int = MAX_ITERATIONS, albedo: float | None = None,
                noise_known: bool = True, starts: int = 1, seed: int = 0,
                dtype=jnp.float64, noise_known_exactly: bool = False,
                measurement: str = "footprint", progress=None, pose_progress=None,
                coarse: int | str = "auto") -> FitResult:
    """Fit the named parameters of a capture's scene to its frames.

    Args:
        capture: from :func:`fit.capture_file.load_capture`.
        free: parameter names (see :mod:`fit.model`); None for :func:`default_free`.
        solver: "lm" (the direct Levenberg-Marquardt), "jaxopt-lm", "gn" or "lbfgsb" (:mod:`fit.solvers`).
        start: optional start values {name: natural value} replacing the closed-form start.
        max_iterations: solver iteration limit.
        albedo: where the receiver's albedo is unknown and not free, the
            value to hold it at [1] (default: PLACEHOLDER's 0.5).
        noise_known: the sensor's gain and read noise in capture.json are
            calibrated (the covariance is (J^T J)^-1); False scales it by
            the reduced chi^2, for noise known only up to a factor.
        noise_known_exactly: where the fit has a ``model_mismatch`` verdict
            (:mod:`fit.goodness`), keep the covariance (J^T J)^-1 instead of
            scaling it by the reduced chi^2 (the default scales it).
        measurement: "footprint" (each value the average over its square,
            with the capture's PSF) or "center" (the centre ray: the model
            before footprints, biased where edges are in view; for comparison).
        starts: solves from this many starts: the start, and starts - 1
            random ones off from it by a factor in [1/3, 3] (log-uniform) per
            parameter; the lowest chi^2 is kept and ``result.starts`` says
            how many reached it.
        seed: the random starts' seed.
        dtype: float dtype of the model evaluation (jnp.float64 or
            jnp.float32); the solver's bookkeeping stays float64.
        progress: optional callable(message): a line per solver iteration (the direct LM's).
        pose_progress: optional callable(done, total) after each pose of every model evaluation
            (the direct LM's; e.g. a transient :class:`shadowfit.progress.ProgressBar`).
        coarse: "auto" (the default), a whole factor >= 2, or 1 (none): coarse to fine. The whole
            fit (start scan, solves, outlier loop, multi-start) first runs on the capture binned
            this much further (:func:`fit.capture_file.binned`; "auto": :func:`coarse_binning`, the
            direct LM only), then the full-resolution fit starts from that optimum: no start scan
            and no first solve, each solve of its outlier loop Gauss-Newton steps first
            (``solve(near_optimum=True)``). The optimum is the full-resolution one (the same
            convergence test); only the number of full-resolution evaluations drops. Where the
            coarse fit has an identifiability verdict or did not converge, the full fit runs alone.

    After the first solve, values beyond ``fit.outliers.OUTLIER_SIGMA`` of
    the prediction are left out and the fit repeated until that set is
    stable (:mod:`fit.outliers`; ``result.outliers``); a reduced chi^2
    beyond what the noise allows gives ``result.model_mismatch``
    (:mod:`fit.goodness`).

    Returns:
        A :class:`FitResult`. ``result.converged`` is False when the solver
        did not reach an optimum; the result is still returned, never hidden.

    Raises:
        fit.outliers.OutlierError: more than half the values are outliers.
    """
    if isinstance(starts, bool) or not isinstance(starts, (int, np.integer)) or starts < 1:
        raise ValueError(f"starts must be a whole number >= 1, got {starts!r}")
    factor = _coarse_factor(capture, coarse, solver)
    options = dict(solver=solver, max_iterations=max_iterations, albedo=albedo, dtype=dtype,
                   measurement=measurement, pose_progress=pose_progress)
    alone = dict(options, start=start, starts=starts, seed=seed, noise_known=noise_known,
                 noise_known_exactly=noise_known_exactly, progress=progress)  # the fit without a coarse stage
    if factor == 1:
        return _fit(capture, free, **alone)
    clock = time.perf_counter()
    total = capture.binning * factor

    def coarse_progress(message):
        if progress is not None:
            progress(f"coarse stage (binned {total} px): {message}")

    rough = _fit(binned(capture, factor), free, start=start, starts=starts, seed=seed, noise_known=True,
                 noise_known_exactly=True, progress=coarse_progress, **options)
    coarse_s = time.perf_counter() - clock
    if not (np.all(np.isfinite(rough.theta)) and rough.converged and not rough.verdicts):
        # The coarse stage did not determine every parameter (its blocks lost what separates them, e.g. a
        # reference patch narrower than a block with an edge left out), or did not converge: its optimum is
        # no start to reject outliers from. The full fit alone.
        if progress is not None:
            progress(f"the coarse stage (binned {total} px) did not determine every parameter; fitting "
                     "at full resolution from the closed-form start")
        return _fit(capture, free, **alone)
    return _fit(capture, free, noise_known=noise_known, noise_known_exactly=noise_known_exactly,
                progress=progress, refine=(rough, total, coarse_s), **options)


def coarse_binning(capture: Capture, budget: int = COARSE_VALUES) -> int:
    """The further binning factor of a fit's coarse stage (see :func:`fit_capture`): 1 where the
    capture has at most ``budget`` values per frame, else the smallest factor (even for an
    unbinned capture: whole Bayer cells) that brings it within the budget."""
    ny, nx = capture.x_px.shape
    if ny * nx <= budget:
        return 1
    step = 2 if capture.binning == 1 else 1
    factor = step
    while (ny // factor) * (nx // factor) > budget:
        factor += step
    return factor


def _coarse_factor(capture: Capture, coarse, solver: str) -> int:
    if isinstance(coarse, str):
        if coarse != "auto":
            raise ValueError(f"coarse must be 'auto' or a whole number >= 1, got {coarse!r}")
        return coarse_binning(capture) if solver == "lm" else 1
    if isinstance(coarse, bool) or not isinstance(coarse, (int, np.integer)) or coarse < 1:
        raise ValueError(f"coarse must be 'auto' or a whole number >= 1, got {coarse!r}")
    return int(coarse)


def _fit(capture: Capture, free, solver, start=None, max_iterations=MAX_ITERATIONS, albedo=None,
         noise_known=True, starts=1, seed=0, dtype=jnp.float64, noise_known_exactly=False,
         measurement="footprint", progress=None, pose_progress=None, refine=None) -> FitResult:
    """One stage of :func:`fit_capture` on the capture as given. ``refine``: None, or (the coarse
    stage's FitResult, its binning [px], its seconds): start from its optimum, no start scan and no
    first solve; the outlier loop as always (its 20-sigma round first: a parameter the coarse blocks
    determine less well than a few full-resolution pixels do may put the coarse prediction several
    sigma off a whole feature, which must not be rejected as outliers)."""
    timings = {} if refine is None else {"coarse": refine[2]}
    clock = time.perf_counter()
    scenes = scenes_from_capture(capture, None if albedo is None else {"receiver.albedo": albedo})
    free = default_free(scenes[0]) if free is None else tuple(free)
    layout = model.layout_for(free, scenes[0])
    measured_by = measurement_of(capture, measurement)
    base_center = jnp.asarray(model.light_center(scenes[0].light))
    if solver == "lm" and measured_by.kind == "footprint" and jnp.dtype(dtype) == jnp.float64:
        # which footprints are exact comes with the problem's footprint geometry (computed once for both)
        every = np.ones((len(scenes),) + capture.x_px.shape, bool)
        problem, compiled = least_squares(layout, capture, scenes, observations(capture, scenes, measured_by, every),
                                          measured_by, solver, max_iterations, dtype, pose_progress)
        valid = problem_footprint_valid(capture, problem, measured_by)
        problem = problem.reweighted(np.asarray(problem.observations.weight, np.float64)
                                     * valid[capture.pose].reshape(len(capture.signal), -1))
        data = problem.observations
    else:  # (a float32 model's footprints would be judged in float32)
        valid = footprint_valid(capture, scenes, measured_by)
        data = observations(capture, scenes, measured_by, valid)
        problem, compiled = least_squares(layout, capture, scenes, data, measured_by, solver, max_iterations, dtype,
                                          pose_progress)
    if refine is None:
        theta0 = initial_theta(layout, scenes, problem)
        for name, value in (start or {}).items():
            theta0[layout.slices[name]] = model.to_theta(name, value)
    else:
        theta0 = np.asarray(refine[0].theta, np.float64)
    timings["start"] = time.perf_counter() - clock
    clock = time.perf_counter()

    def iteration_progress(iteration, chi2):
        if progress is not None:
            progress(f"iteration {iteration}: chi2 = {chi2:.8g}")

    if refine is None:
        trials = [solve(problem, theta, solver, compiled, max_iterations, progress=iteration_progress)
                  for theta in [theta0] + random_starts(layout, scenes[0], theta0, starts - 1, seed)]
        solution = best_start = min(trials, key=lambda t: t.cost if np.isfinite(t.cost) else np.inf)
    else:  # the coarse optimum; the outlier loop's first round refits it at full resolution
        solution = Solution(theta=theta0, cost=float("nan"), iterations=0, converged=False,
                            gradient_norm=float("nan"), solver=solver, newton_decrement=float("nan"))
    found = None
    if np.all(np.isfinite(solution.theta)):  # the reweighted solves, leaving out the outliers
        allowed = fitted_mask(unsuspected(capture), scenes, measured_by, valid).reshape(weight_shape(capture))
        solution, problem, found = _without_outliers(capture, solution, problem, compiled, solver, max_iterations,
                                                     layout, scenes, base_center, measured_by, iteration_progress,
                                                     allowed)
    # iterations: every solve's (each start's, every refit's, the coarse stage's)
    earlier = sum(t.iterations for t in trials if t is not best_start) if refine is None else refine[0].solution.iterations
    solution = dataclasses.replace(solution, iterations=solution.iterations + earlier)
    timings["compile_and_solve"] = time.perf_counter() - clock
    clock = time.perf_counter()
    weight = np.asarray(problem.observations.weight)
    if solution.normal is not None and solution.residuals is not None:  # the last evaluation's, at this theta
        normal, final_residuals = solution.normal, solution.residuals
    else:
        normal, _, final_residuals = problem.normal_equations(solution.theta)
    result = summarise(layout, solution, normal, int(np.count_nonzero(weight)), scenes, base_center, timings)
    summary = {"frames": int(len(capture.signal)), "values": int(weight.size),
               "used": result.used, "binning": int(capture.binning), "pixel_mapping": capture.pixel_mapping,
               "dtype": str(np.dtype(problem.observations.signal.dtype)), "image_shape": list(capture.x_px.shape),
               "measurement": {"kind": measured_by.kind, "footprint_px": measured_by.width_px,
                               "gauss_legendre_order": measured_by.order if measured_by.kind == "footprint" else None,
                               "psf_sigma_px": measured_by.psf_sigma_px * capture.binning,
                               "values_left_out_as_inexact": int(np.count_nonzero(
                                   capture.usable & ~valid[capture.pose]))},
               "coarse_binning": None if refine is None else int(refine[1])}
    agreement = start_agreement(trials, best_start, result) if refine is None else refine[0].starts
    result = dataclasses.replace(result, observations=problem.observations, starts=agreement, data=summary,
                                 outliers=found)
    mismatched = result.reduced_chi2 > goodness.mismatch_limit(result.dof) and np.isfinite(result.chi2)
    if not noise_known or (mismatched and not noise_known_exactly):
        result = scaled_by_reduced_chi2(result)
    if mismatched:
        where = goodness.where_mismatched(final_residuals.reshape(weight.shape), weight > 0, capture.x_px.shape,
                                          region_maps(capture, result.scenes))
        result = dataclasses.replace(result, model_mismatch=goodness.verdict(
            result.chi2, result.dof, where, scaled=not noise_known or not noise_known_exactly))
    if capture.pixel_mapping == "fiducials" and isinstance(problem, evaluate.PoseByPose) \
            and measured_by.kind == "footprint" and np.all(np.isfinite(result.covariance_theta)):
        result = with_mapping_uncertainty(result, capture, problem)
    if capture.distortion_covariance is not None and isinstance(problem, evaluate.PoseByPose) \
            and measured_by.kind == "footprint" and np.all(np.isfinite(result.covariance_theta)):
        result = with_lens_uncertainty(result, capture, problem)
    timings["covariance"] = time.perf_counter() - clock
    return result


def with_mapping_uncertainty(result: FitResult, capture: Capture, problem) -> FitResult:
    """The result with the fiducial homographies' uncertainty added to its covariance
    (:mod:`fit.mapping_uncertainty`); ``data["fiducial_mapping"]`` gets the error budget."""
    fits = mapping_uncertainty.pose_homography_fits(capture.document, capture.distortion)
    if not any(np.any(f.covariance) for f in fits):
        return result
    share, poses = mapping_uncertainty.mapping_covariance(problem, result.theta, np.asarray(capture.homographies),
                                                         fits)
    return _with_covariance_share(result, share, "fiducial_mapping", "standard_errors_statistical",
                                  "standard_errors_mapping", {"poses": poses})


def with_lens_uncertainty(result: FitResult, capture: Capture, problem) -> FitResult:
    """The result with the lens calibration's uncertainty (capture.json ``camera.distortion_covariance``)
    added to its covariance (:mod:`fit.lens_uncertainty`); ``data["lens_distortion"]`` gets the
    error budget: each parameter's standard error before it and the lens's share."""
    share, report = lens_uncertainty.lens_covariance(problem, result.theta, capture)
    return _with_covariance_share(result, share, "lens_distortion", "standard_errors_without_lens",
                                  "standard_errors_lens", report)


def _with_covariance_share(result: FitResult, share, key: str, before_key: str, share_key: str,
                           extra: dict) -> FitResult:
    """The result with ``share`` (P, P) added to theta's covariance; ``data[key]`` gets each
    parameter's standard errors (natural units) before it (``before_key``) and of the share alone
    (``share_key``), and ``extra``."""
    before = result.covariance_theta
    covariance = before + share
    sigma = np.sqrt(np.diag(covariance))
    before_errors, share_errors, errors = {}, {}, {}
    for name in result.layout.names:
        sl = result.layout.slices[name]
        jacobian = model.natural_jacobian(name, result.theta[sl])
        errors[name] = jacobian * sigma[sl]
        before_errors[name] = (jacobian * np.sqrt(np.diag(before))[sl]).tolist()
        share_errors[name] = (jacobian * np.sqrt(np.diag(share))[sl]).tolist()
    data = dict(result.data or {})
    data[key] = {before_key: before_errors, share_key: share_errors, **extra}
    return dataclasses.replace(result, covariance_theta=covariance, standard_errors=errors,
                               correlation=covariance / np.outer(sigma, sigma), data=data)


def kink_free(capture: Capture, scenes, measurement: model.Measurement) -> np.ndarray:
    """(F, N) bool: values whose footprint no kink of the irradiance crosses
    (:func:`render.measurement.shadow_kink_in_footprint`) in their pose's scene.

    Where the irradiance's derivative jumps (the borders of umbra and penumbra) the footprint's
    polynomial rule errs at first order in the footprint's size, and such values line up along the
    shadow's borders, so they would bias the light's size; they are left out. The kinks move with
    the light's fitted size and position: the mask is recomputed from the fitted scenes. With a
    PSF, values within ceil(2 sigma) of a kink are left out too (the blur carries the error)."""
    if measurement.kind == "center" or not any(scene.occluders for scene in scenes):
        return np.ones((len(capture.signal), capture.x_px.size), bool)
    per_pose = []
    for p, scene in enumerate(scenes):
        kinks = _pose_map(capture, p, lambda camera, x, y, homography, shape: _kinks(
            scene, camera, x, y, measurement.width_px, homography, shape))
        if measurement.psf_sigma_px > 0.0:
            kinks = ndimage.binary_dilation(kinks, structure=np.ones((3, 3), bool),
                                            iterations=int(np.ceil(2.0 * measurement.psf_sigma_px)))
        per_pose.append(~kinks.ravel())
    return np.stack(per_pose)[capture.pose]


@jax.jit
def _kinks(scene, camera, x, y, width_px, homography, shape=None):
    return shadow_kink_in_footprint(scene, camera, x, y, width_px, homography, footprint_shape=shape)


KINK_ROUNDS = 3  # times the kink mask is recomputed from the fitted scenes before it must be stable
WEIGHTS_AT_SIGMA = 0.05  # [standard errors]: the final weights come from a prediction this close to the optimum
WEIGHT_ROUNDS = 3  # reweighted solves at most, to bring it there (each from the last optimum)
INTERMEDIATE_DECREMENT = 1e-3  # [chi^2]: an outlier round's solve stops here (within 0.03 standard errors);
# the last one is then finished to fit.solvers.NEWTON_DECREMENT_TOLERANCE


def unsuspected(capture: Capture) -> Capture:
    """The capture with the neighbour test's suspects (``capture.suspect``) no longer hot."""
    if capture.suspect is None:
        return capture
    return dataclasses.replace(capture, hot=capture.hot & ~capture.suspect, suspect=None)


def weight_shape(capture: Capture) -> tuple[int, int]:
    """(F, N): frames x values, the shape of a fit's weights."""
    return (len(capture.signal), capture.x_px.size)


def _without_outliers(capture, solution, problem, compiled, solver, max_iterations, layout=None, scenes=(),
                      base_center=None, measurement=None, progress=None, allowed=None):
    """The outlier loop of :mod:`fit.outliers` around the solver: returns (solution, problem, Outliers).

    ``allowed`` (F, N): the values the loop may use, the first solve's and the neighbour test's
    suspects (readmitted where the fitted model explains them; :attr:`fit.capture_file.Capture.suspect`);
    None: the first solve's.
    Every refit starts at the last optimum, with Gauss-Newton steps first (``solve(near_optimum=True)``).

    Every refit weights the values by the noise model at the current prediction (:func:`guarded_weights`
    explains why); the loop refits at least once, so the first solve's weights from the measured
    values never reach the result. Fixed smooth weights give an unbiased estimating equation, whatever
    small error the prediction they come from has; but the optimum still moves with that prediction
    (by about 1e-2 standard errors per 0.3 of them between the two points), so that it would depend
    on the path that led to it (a coarse stage's start, the first solve's). The weights are therefore
    refitted until the prediction they come from lies within WEIGHTS_AT_SIGMA standard errors of the
    optimum: the fixed point, the same whatever the path (to about 1e-3 standard errors)."""
    usable = np.asarray(problem.observations.weight) > 0
    if allowed is not None:
        usable = usable | allowed
    signal = np.asarray(problem.observations.signal, np.float64)
    state = {"solution": solution, "problem": problem}

    def fitted_scenes():
        theta = jnp.asarray(state["solution"].theta)
        return tuple(model.apply(theta, layout, scene, base_center) for scene in scenes)

    mask = kink_free(capture, fitted_scenes(), measurement) if layout is not None else True
    candidates = usable & mask

    def z_of():  # a refit at this theta may follow: its tangents are rendered with the prediction
        predicted = state["problem"].predicted(state["solution"].theta, with_tangents=True)
        sigma = model.noise_sigma(predicted, capture.sensor, capture.pixels_per_value, capture_prnu(capture))
        return (signal - predicted) / sigma

    def refit(mask, strict=False):
        predicted = state["problem"].predicted(state["solution"].theta)
        state["weights_at"] = np.asarray(state["solution"].theta, np.float64)
        weight = guarded_weights(capture, predicted, candidates & ~mask)
        new_problem = problem.reweighted(weight)
        # a round that another may follow needs its optimum to a few 1e-2 standard errors only
        new = solve(new_problem, state["solution"].theta, solver, compiled, max_iterations, progress=progress,
                    near_optimum=True, accept_decrement=None if strict else INTERMEDIATE_DECREMENT)
        keep(new, new_problem)

    def keep(new, new_problem):
        state["iterations"] = state.get("iterations", 0) + new.iterations
        if np.all(np.isfinite(new.theta)):
            state["solution"], state["problem"] = new, new_problem
        else:  # diverged (a degenerate model): keep the last finite solve, reported as not converged
            state["solution"] = dataclasses.replace(state["solution"], converged=False)

    found = outliers.reject(candidates, z_of, refit)
    for _ in range(KINK_ROUNDS if layout is not None else 0):
        mask = kink_free(capture, fitted_scenes(), measurement)
        if np.array_equal(usable & mask, candidates):
            break
        candidates = usable & mask
        found = outliers.reject(candidates, z_of, refit)
    if "weights_at" in state and not state["solution"].converged:  # the last round's optimum, to the strict tolerance
        keep(solve(state["problem"], state["solution"].theta, solver, compiled, max_iterations, progress=progress,
                   near_optimum=True, evaluated=state["solution"]), state["problem"])
    for _ in range(WEIGHT_ROUNDS):  # the weights at the optimum (see above)
        normal = state["solution"].normal
        if normal is None or "weights_at" not in state or not np.all(np.isfinite(normal)):
            break
        sigma = np.sqrt(np.maximum(np.diag(np.linalg.pinv(normal)), 0.0))
        moved = np.abs(np.asarray(state["solution"].theta) - state["weights_at"])
        if np.all(moved <= WEIGHTS_AT_SIGMA * sigma):
            break
        refit(found.mask, strict=True)
    total = state.get("iterations", 0) + solution.iterations
    return dataclasses.replace(state["solution"], iterations=total), state["problem"], found


def capture_prnu(capture) -> float:
    """The capture's photo-response non-uniformity [1] (0 where capture.json gives none)."""
    return float(getattr(capture, "prnu_rms", 0.0) or 0.0)


def predicted_values(capture: Capture, result: FitResult, albedo: float | None = None) -> np.ndarray:
    """The fitted model's black-subtracted DN of every value and frame, masked ones too, (F, ny, nx).

    Evaluated with the fit's own compiled model (no new compilation).

    Args:
        capture: the capture the result was fitted to.
        result: from :func:`fit_capture`.
        albedo: the albedo the fit held fixed (``fit_capture``'s ``albedo``), if any.
    """
    scenes = scenes_from_capture(capture, None if albedo is None else {"receiver.albedo": albedo})
    data = result.observations
    problem, _ = least_squares(result.layout, capture, scenes, data,
                               measurement_of(capture, result.data["measurement"]["kind"]), result.solution.solver,
                               MAX_ITERATIONS, data.signal.dtype)
    return problem.predicted(result.theta).reshape(capture.signal.shape)


def cast_floats(tree, dtype):
    """Every floating-point leaf of a pytree as ``dtype`` (integers and booleans unchanged)."""
    return jax.tree.map(lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating)
                        else a, tree)


def random_starts(layout, scene, theta0, count: int, seed: int) -> list:
    """``count`` starts off from ``theta0``: each positive parameter times a factor in [1/3, 3]
    (log-uniform, one per parameter), the albedo's odds likewise, the light's height over the
    receiver plane times a factor in [3^-1/4, 3^1/4] (its position), all seeded."""
    rng = np.random.default_rng(seed)
    origin, normal = np.asarray(scene.receiver.origin, np.float64), np.asarray(scene.receiver.normal, np.float64)
    out = []
    for _ in range(count):
        theta = np.array(theta0, np.float64)
        for name in layout.names:
            sl = layout.slices[name]
            factor = rng.uniform(-np.log(3.0), np.log(3.0))
            if model.TRANSFORMS[name] in ("log", "logit"):
                theta[sl] += factor  # log(value) or log-odds shift = a factor on the value (odds)
            else:  # position: the light's height over the receiver plane
                height = float(np.dot(theta[sl] - origin, normal))
                theta[sl] = theta[sl] + normal * height * (np.exp(0.25 * factor) - 1.0)
        out.append(theta)
    return out


def start_agreement(trials, best, result) -> dict:
    """How many of the multi-start solves reached the kept one (``best``): within 1e-3 standard
    errors (``result``'s) in every fitted coordinate, and converged."""
    sigma = np.sqrt(np.diag(result.covariance_theta))
    same = [bool(t.converged and np.all(np.abs(t.theta - best.theta) <= START_AGREEMENT_SIGMA * sigma))
            for t in trials]
    return {"count": len(trials), "reached_optimum": int(sum(same)), "converged": int(sum(t.converged for t in trials)),
            "chi2": [2.0 * t.cost for t in trials]}


def scaled_by_reduced_chi2(result: FitResult) -> FitResult:
    """The result with its covariance and standard errors scaled by chi^2 / dof (noise level estimated from the fit)."""
    factor = result.reduced_chi2
    errors = {name: value * np.sqrt(factor) for name, value in result.standard_errors.items()}
    return dataclasses.replace(result, covariance_theta=result.covariance_theta * factor, standard_errors=errors)


def summarise(layout, solution: Solution, normal: np.ndarray, used: int, scenes, base_center, timings) -> FitResult:
    """Covariance (J^T J)^-1 of the whitened problem (the noise model is absolute; ``normal`` is
    J^T J at the optimum), the delta method to natural values, correlations and singular values."""
    normal = np.asarray(normal, np.float64)
    if not np.all(np.isfinite(normal)):  # the solver left the physical range (solution.converged is False)
        singular = np.full(layout.size, np.nan)
        covariance = np.full((layout.size, layout.size), np.nan)
    else:
        singular, _ = evaluate.spectrum(normal)
        covariance = np.linalg.pinv(normal)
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
                     timings_s=timings, verdicts=tuple(diagnose(layout, normal)) if np.all(np.isfinite(normal)) else (),
                     used=used)


def true_theta(layout, truth_scene) -> np.ndarray:
    """The fitted coordinates of the true parameters (from a truth.json scene dictionary)."""
    light, receiver = truth_scene["light"], truth_scene["receiver"]
    theta = np.zeros(layout.size)
    for name in layout.names:
        sl = layout.slices[name]
        value = {"radiance": light.get("radiance"), "size": light.get("size"), "radius": light.get("radius"),
                 "albedo": receiver.get("albedo"), "position": light.get("center")}.get(name)
        if name == "intensity":
            area = (np.prod(light["size"]) if light.get("size") else np.pi * light["radius"] ** 2)
            value = light["radiance"] * area
        theta[sl] = model.to_theta(name, value)
    return theta


def cramer_rao_bound(capture: Capture, truth: dict, free, solver: str = "lm", measurement: str = "footprint") -> dict:
    """Cramer-Rao bound of the natural parameters at the truth: name -> standard deviation.

    The Fisher information J^T J of the whitened residuals at the true
    parameters, with sigma from the sensor model at the true expected signal
    (not the measured one) and the capture's masks; the bound is the square
    root of the diagonal of its inverse, through the delta method.

    Args:
        capture: the loaded capture.
        truth: the parsed truth.json.
        free: the parameter names fitted.
    """
    scenes = scenes_from_capture(capture)
    layout = model.layout_for(tuple(free), scenes[0])
    measured_by = measurement_of(capture, measurement)
    data = observations(capture, scenes, measured_by)
    base_center = jnp.asarray(model.light_center(scenes[0].light))
    theta = true_theta(layout, truth["scene"])
    # the fitter's masks: fitted_mask, the neighbour test's suspects readmitted (the model explains them)
    mask = fitted_mask(unsuspected(capture), scenes, measured_by).reshape(weight_shape(capture))
    true_scenes = tuple(model.apply(jnp.asarray(theta), layout, scene, base_center) for scene in scenes)
    mask &= kink_free(capture, true_scenes, measured_by)  # the fit leaves out the kinks where they truly are
    problem, _ = least_squares(layout, capture, scenes, data, measured_by, solver)
    expected = problem.predicted(theta)
    weight = guarded_weights(capture, expected, mask)  # the fitter's selection
    normal, _, _ = problem.reweighted(weight).normal_equations(theta)
    sigma_theta = np.sqrt(np.diag(np.linalg.inv(normal)))
    return {name: model.natural_jacobian(name, np.asarray(theta)[layout.slices[name]]) * sigma_theta[layout.slices[name]]
            for name in layout.names}
