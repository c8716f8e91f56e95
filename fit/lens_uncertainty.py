"""The lens calibration's uncertainty in a fit's covariance.

A lens's distortion coefficients come from a calibration (:mod:`fit.lens_calibration`) with a
covariance Sigma_k (capture.json ``camera.distortion_covariance``). They move every value's ideal
centre and footprint, the cos^4 relative illumination's area ratio, and with the fiducial mapping
the homographies (fitted to undistorted corners). With a capture's hundreds of thousands of
values the fit's statistical errors are small enough that Sigma_k matters (on the shipped photo
example, a calibration 2 sigma off in k1 and k2 moved the albedo by 4.5 of its statistical
errors). Its share of theta's covariance is carried to first order, as for the fiducial
homographies (:mod:`fit.mapping_uncertainty`): along each principal axis v of Sigma_k (eigenvalue
lambda) the coefficients move by sqrt(lambda) v, the problem is rebuilt with them (the same
frames and weights), and the optimum's shift is the Gauss-Newton step's change at the optimum
theta; the share is the sum of the shifts' outer products.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from fit import evaluate, lens


class LensCovarianceError(ValueError):
    """A malformed ``camera.distortion_covariance``; one line naming the field."""


def covariance_from_document(document, distortion_doc, field: str = "camera.distortion_covariance"):
    """(names, covariance (K, K)) of a ``camera.distortion_covariance`` object {"coefficients":
    [names], "covariance": [[...]]}, or None where it is absent or null.

    Raises:
        LensCovarianceError: not such an object, names outside k1, k2, p1, p2, k3 or repeated, a
            matrix that is not K x K, finite, symmetric and positive semi-definite, or a covariance
            without ``camera.distortion``.
    """
    if document is None:
        return None
    if not isinstance(document, dict) or set(document) != {"coefficients", "covariance"}:
        raise LensCovarianceError(f"{field} must be an object with keys coefficients (names) and covariance "
                                  f"(a matrix [1]), got {document!r}")
    if not distortion_doc:
        raise LensCovarianceError(f"{field} is given without camera.distortion")
    names = document["coefficients"]
    if (not isinstance(names, list) or not names or len(set(names)) != len(names)
            or any(name not in lens.KEYS for name in names)):
        raise LensCovarianceError(f"{field}.coefficients must be distinct names from {', '.join(lens.KEYS)}, "
                                  f"got {names!r}")
    try:
        matrix = np.array(document["covariance"], np.float64)
    except (TypeError, ValueError):
        matrix = None
    k = len(names)
    if matrix is None or matrix.shape != (k, k) or not np.all(np.isfinite(matrix)):
        raise LensCovarianceError(f"{field}.covariance must be a finite {k} x {k} matrix [1], "
                                  f"got {document['covariance']!r}")
    scale = max(float(np.max(np.abs(matrix))), 1e-300)
    if not np.allclose(matrix, matrix.T, rtol=0.0, atol=1e-9 * scale) or np.linalg.eigvalsh(matrix).min() < -1e-9 * scale:
        raise LensCovarianceError(f"{field}.covariance must be symmetric and positive semi-definite")
    return tuple(names), 0.5 * (matrix + matrix.T)


def _moved_problem(problem, capture, coefficients: dict, illumination, base_illumination):
    """The problem with the lens's coefficients replaced: the values' ideal centres and shapes, their
    responses (the relative illumination's ratio to ``base_illumination``, the capture's own), and
    with fiducials the homographies."""
    from fit import capture_file, fitter

    moved_lens = lens.from_document(coefficients, capture.camera)
    moved = dataclasses.replace(capture, distortion=moved_lens)
    x, y, shape = moved.ideal_values()
    ratio = illumination(moved_lens) / base_illumination
    data = problem.data
    dtype = data.x.dtype
    psf_x, psf_y, psf_shape = fitter._psf_grid(moved, problem.measurement)
    replaced = dict(x=jnp.asarray(x.ravel(), dtype), y=jnp.asarray(y.ravel(), dtype),
                    footprint_shape=None if shape is None else jnp.asarray(shape.reshape(-1, 2, 2), dtype),
                    response=jnp.asarray(np.asarray(data.response) * ratio.ravel(), data.response.dtype),
                    psf_x=jnp.asarray(psf_x, dtype) if np.size(psf_x) else data.psf_x,
                    psf_y=jnp.asarray(psf_y, dtype) if np.size(psf_y) else data.psf_y,
                    psf_footprint_shape=None if psf_shape is None else jnp.asarray(psf_shape, dtype))
    if capture.homographies is not None:
        homographies = capture_file._fiducial_homographies(capture.document, moved_lens)
        replaced["homographies"] = jnp.asarray(homographies, dtype)
    return dataclasses.replace(problem, data=dataclasses.replace(data, **replaced), memo={})


def lens_covariance(problem, theta, capture) -> tuple[np.ndarray, dict]:
    """(Sigma_k's share of theta's covariance (P, P), a report) for a :class:`fit.evaluate.PoseByPose`
    problem at its optimum theta, the capture carrying ``distortion_covariance``."""
    from fit import capture_file

    names, sigma_k = capture.distortion_covariance
    base = lens.as_document(capture.distortion)
    theta = np.asarray(theta, np.float64)
    normal, gradient, _ = problem.normal_equations(theta)
    base_step = evaluate.gauss_newton_step(normal, gradient)
    illumination = capture_file.relative_illumination_of(capture)
    base_illumination = illumination(capture.distortion)
    share = np.zeros((theta.size, theta.size))
    eigenvalues, vectors = np.linalg.eigh(sigma_k)
    directions = 0
    for value, vector in zip(eigenvalues, vectors.T):
        if value <= 0.0:
            continue
        coefficients = dict(base)
        for name, component in zip(names, vector):
            coefficients[name] = base[name] + float(np.sqrt(value) * component)
        other = _moved_problem(problem, capture, coefficients, illumination, base_illumination)
        moved_normal, moved_gradient, _ = other.normal_equations(theta)
        shift = -(evaluate.gauss_newton_step(moved_normal, moved_gradient) - base_step)
        share += np.outer(shift, shift)
        directions += 1
    report = {"coefficients": list(names), "covariance": sigma_k.tolist(), "directions": directions}
    return share, report
