"""The camera's focal length in pixels from the markers' homographies (Zhang's constraints).

A plane's homography H ~ K [r1 r2 t] (receiver (s, t, 1) to pixel) constrains the intrinsics K
through the two orthonormality conditions of r1 and r2 (Zhang 2000, section 2.2), with
omega = K^-T K^-1:

    h1^T omega h2 = 0,    h1^T omega h1 = h2^T omega h2.

With square pixels and the principal point at the image centre (what the fitter's pinhole model
assumes), K = [[f, 0, cx], [0, f, cy], [0, 0, 1]] in pixels, and after moving the principal point
to the origin omega = diag(1/f^2, 1/f^2, 1): each condition is linear in 1/f^2,

    (h11 h12 + h21 h22) / f^2 + h31 h32 = 0,
    (h11^2 + h21^2 - h12^2 - h22^2) / f^2 + (h31^2 - h32^2) = 0,

and every pose adds two. f follows by least squares over them. It is undetermined when the
receiver is nearly parallel to the image plane (h31, h32 -> 0: no perspective). Its standard
error comes from the homographies' covariance (:mod:`fit.mapping_uncertainty`) by linear
propagation.

What it is for: a check of the EXIF focal length and sensor size (the focal length a lens reports
is often rounded; the focal-plane resolution some cameras compute for their JPEG), and a value
where the files give none. The fit uses the intrinsics only for the cos^4 falloff and to place
the camera for the occluded-view mask; the pixel-to-receiver map is the homography itself.

References:
    Z. Zhang, "A flexible new technique for camera calibration", IEEE TPAMI 22 (2000) 1330-1334.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

MIN_PERSPECTIVE = 1e-3  # [1]: |h31|, |h32| times the image size below this: no perspective to use


class IntrinsicsError(ValueError):
    """The homographies cannot determine the focal length; one line."""


@dataclasses.dataclass(frozen=True)
class FocalEstimate:
    """f [px] from the markers' homographies."""

    focal_px: float
    standard_error_px: float
    poses: int


def _rows(pixel_from_receiver, principal_point):
    cx, cy = principal_point
    shift = np.array([[1.0, 0.0, -cx], [0.0, 1.0, -cy], [0.0, 0.0, 1.0]])
    h = shift @ np.asarray(pixel_from_receiver, np.float64)
    h = h / np.linalg.norm(h[:, 0])
    (h11, h12, _), (h21, h22, _), (h31, h32, _) = h
    return np.array([[h11 * h12 + h21 * h22, h31 * h32],
                     [h11**2 + h21**2 - h12**2 - h22**2, h31**2 - h32**2]])


def _solve(rows) -> float:
    """1 / f^2 [px^-2] by least squares over the conditions a / f^2 + b = 0."""
    a, b = rows[:, 0], rows[:, 1]
    return -float(a @ b) / float(a @ a) if float(a @ a) > 0 else math.nan


def focal_from_homographies(pixel_from_receiver, principal_point, covariances=None,
                            image_size_px=None) -> FocalEstimate:
    """f [px] from one or more receiver -> pixel homographies (each (3, 3)).

    Args:
        pixel_from_receiver: a sequence of homographies, (P, 3, 3), receiver (s, t) [m] -> pixel [px].
        principal_point: (cx, cy) [px].
        covariances: optional (P, 8, 8): each homography's covariance (entries row-major, H33 = 1,
            :class:`fit.mapping_uncertainty.HomographyFit`); the standard error is NaN without.
        image_size_px: (nx, ny) [px], for the perspective check (the conditions' perspective terms
            times the image size squared must reach MIN_PERSPECTIVE of their other terms).

    Raises:
        IntrinsicsError: no perspective (the receiver faces the camera) or no real solution.
    """
    homographies = [np.asarray(h, np.float64) / h[2, 2] for h in pixel_from_receiver]
    rows = np.concatenate([_rows(h, principal_point) for h in homographies])
    inverse_square = _solve(rows)
    # the perspective terms against the image's size: without them the conditions say nothing
    size = max(image_size_px) if image_size_px is not None else 1.0
    perspective = float(np.max(np.abs(rows[:, 1]))) * size**2 / max(float(np.max(np.abs(rows[:, 0]))), 1e-300)
    if not (math.isfinite(inverse_square) and inverse_square > 0) or perspective < MIN_PERSPECTIVE:
        raise IntrinsicsError("the markers' homographies do not determine the focal length (the receiver is "
                              "nearly parallel to the image plane, or the markers are too few): give "
                              "camera.focal_length_m and camera.sensor_size_m in SETUP.json")
    focal = 1.0 / math.sqrt(inverse_square)
    error = math.nan
    if covariances is not None:
        variance = 0.0
        for p, (h, covariance) in enumerate(zip(homographies, covariances)):
            covariance = np.asarray(covariance, np.float64)
            if not np.any(covariance):
                continue
            h8 = h.ravel()[:8]
            gradient = np.zeros(8)
            for k in range(8):
                step = 1e-6 * max(abs(h8[k]), 1e-12)
                moved = []
                for sign in (1.0, -1.0):
                    trial = h8.copy()
                    trial[k] += sign * step
                    others = [g if q != p else np.append(trial, 1.0).reshape(3, 3) for q, g in enumerate(homographies)]
                    value = _solve(np.concatenate([_rows(g, principal_point) for g in others]))
                    moved.append(1.0 / math.sqrt(value) if value > 0 else math.nan)
                gradient[k] = (moved[0] - moved[1]) / (2.0 * step)
            variance += float(gradient @ covariance @ gradient)
        error = math.sqrt(variance)
    return FocalEstimate(focal_px=focal, standard_error_px=error, poses=len(homographies))
