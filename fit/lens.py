"""A capture's lens distortion on the fitting side: capture.json's ``camera.distortion``, and the
ideal image in which the renderer sees each value.

A frame's pixel (x, y) records the ray of the ideal pinhole camera through
(x_i, y_i) = undistort(x, y) (:mod:`render.distortion`, OpenCV's Brown-Conrady
coefficients on the camera's own intrinsics). The fit keeps every value's
sensor coordinates (the pixel grid, the binning's blocks, the masks), and the
renderer sees the value at its ideal centre with the footprint's shape A =
d(ideal) / d(sensor) there (:func:`render.measurement.footprint_radiance`'s
``footprint_shape``). Fiducial and marker corners are measured on the sensor:
they are undistorted before a homography is fitted to them, and a marker's
image is undistorted back onto the sensor to mask its pixels.

Everything here is float64 NumPy (independent of jax_enable_x64); the
formulas are those of :mod:`render.distortion`.
"""

from __future__ import annotations

import numpy as np

from render import distortion as lens_model
from render.camera import intrinsic_matrix

KEYS = lens_model.COEFFICIENT_NAMES


class LensError(ValueError):
    """A malformed ``camera.distortion``; the message is one line naming the field."""


def from_document(distortion_doc, camera, field: str = "camera.distortion"):
    """The :class:`render.distortion.LensDistortion` (NumPy float64, on ``camera``'s intrinsics) of
    a ``camera.distortion`` object {k1, k2, p1, p2, k3} (each optional, 0 by default), or None where
    it is absent, null or all zero.

    Raises:
        LensError: not an object, an unknown key, a coefficient that is not a finite number, or
            coefficients that do not give an invertible map over the frame
            (:func:`render.distortion.invertibility_problem`).
    """
    if distortion_doc is None:
        return None
    if not isinstance(distortion_doc, dict):
        raise LensError(f"{field} must be an object with keys {', '.join(KEYS)} [1], got {distortion_doc!r}")
    unknown = sorted(set(distortion_doc) - set(KEYS))
    if unknown:
        raise LensError(f"{field}: unknown key {unknown[0]!r} (the keys are {', '.join(KEYS)}, OpenCV's "
                        f"Brown-Conrady coefficients [1])")
    coefficients = []
    for key in KEYS:
        value = distortion_doc.get(key, 0.0)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
            raise LensError(f"{field}.{key} must be a finite number [1], got {value!r}")
        coefficients.append(float(value))
    if not any(coefficients):
        return None
    k = np.asarray(intrinsic_matrix(camera), np.float64)
    problem = lens_model.invertibility_problem(coefficients, (k[0, 0], k[1, 1]), camera.resolution)
    if problem is not None:
        shown = ", ".join(f"{key}={value:g}" for key, value in zip(KEYS, coefficients))
        raise LensError(f"{field} must be invertible over the frame: {problem}, got {shown}")
    k1, k2, p1, p2, k3 = coefficients
    return lens_model.LensDistortion(focal_px=np.array([k[0, 0], k[1, 1]]), principal_point_px=k[:2, 2].copy(),
                                     radial=np.array([k1, k2, k3]), tangential=np.array([p1, p2]))


def as_document(lens) -> dict | None:
    """The ``camera.distortion`` object of a distortion (None for none)."""
    if lens is None:
        return None
    k1, k2, k3 = (float(v) for v in lens.radial)
    p1, p2 = (float(v) for v in lens.tangential)
    return {"k1": k1, "k2": k2, "p1": p1, "p2": p2, "k3": k3}


def _normalised(lens, x, y):
    return ((np.asarray(x, np.float64) - lens.principal_point_px[0]) / lens.focal_px[0],
            (np.asarray(y, np.float64) - lens.principal_point_px[1]) / lens.focal_px[1])


def undistort_pixels(lens, xy) -> np.ndarray:
    """Ideal pixel coordinates (..., 2) [px] of sensor ones (unchanged without a lens)."""
    xy = np.asarray(xy, np.float64)
    if lens is None:
        return xy
    x, y = _normalised(lens, xy[..., 0], xy[..., 1])
    flat = lens_model.undistort_normalised_numpy(lens, np.stack([x.ravel(), y.ravel()], axis=-1))
    ideal = flat * lens.focal_px + lens.principal_point_px
    return ideal.reshape(xy.shape)


def distort_pixels(lens, xy) -> np.ndarray:
    """Sensor pixel coordinates (..., 2) [px] of ideal ones (unchanged without a lens)."""
    xy = np.asarray(xy, np.float64)
    if lens is None:
        return xy
    x, y = _normalised(lens, xy[..., 0], xy[..., 1])
    xd, yd = lens_model.distort_normalised(lens, x, y)
    return np.stack([xd * lens.focal_px[0] + lens.principal_point_px[0],
                     yd * lens.focal_px[1] + lens.principal_point_px[1]], axis=-1)


def ideal_footprints(lens, x, y):
    """(x_i, y_i, shape): the ideal centres [px] of sensor footprints centred on (x, y) [px] and
    d(ideal) / d(sensor) there, shape + (2, 2) (:func:`render.distortion.ideal_footprints`);
    (x, y, None) without a lens."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if lens is None:
        return x, y, None
    ideal = undistort_pixels(lens, np.stack([x, y], axis=-1))
    (s00, s01), (s10, s11) = lens_model.footprint_shape_entries(lens, ideal[..., 0], ideal[..., 1])
    shape = np.stack([np.stack([s00, s01], axis=-1), np.stack([s10, s11], axis=-1)], axis=-2)
    return ideal[..., 0], ideal[..., 1], shape


def largest_reach(shape) -> float:
    """The half-width [1] of the smallest axis-aligned square holding A [-1, 1]^2 for every footprint
    shape A (..., 2, 2), i.e. the largest row sum max(|a_00| + |a_01|, |a_10| + |a_11|); 1 for None:
    how far a unit footprint reaches at most, for growing masks."""
    if shape is None:
        return 1.0
    return float(np.max(np.sum(np.abs(np.asarray(shape)), axis=-1)))
