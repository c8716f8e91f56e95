"""Lens distortion: the map between a sensor's pixels and the ideal pinhole image.

A real lens bends rays: the pixel that records a receiver point lies at a
*distorted* position (x_s, y_s) [px], not where the pinhole camera of
:mod:`render.camera` would put it, the *ideal* position (x_i, y_i) [px]. The
model is Brown-Conrady with the parameterisation OpenCV uses (so its
coefficients come straight from ``cv2.calibrateCamera``): with the ideal
normalised coordinates x = (x_i - cx) / fx, y = (y_i - cy) / fy and
r^2 = x^2 + y^2,

    x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2),
    y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y,

and the sensor position is (x_s, y_s) = (fx x_d + cx, fy y_d + cy). The
intrinsics (fx, fy, cx, cy) [px] are the camera's
(:func:`render.camera.intrinsic_matrix`), so ideal and sensor coordinates share
one pixel grid; the coefficients are dimensionless.

:func:`distort` maps ideal -> sensor in closed form; :func:`undistort` inverts
it by Newton's method (a fixed number of steps, so it jits and
differentiates). :func:`ideal_footprints` gives, for sensor footprints, their
ideal centres and the 2 x 2 Jacobian d(ideal) / d(sensor) that turns a
footprint's square into the parallelogram the ideal camera sees
(:func:`render.measurement.footprint_radiance`'s ``footprint_shape``): the
square's image is that parallelogram to first order, in error by the
distortion's second derivatives times the footprint's width squared
(below 1e-6 px for a pixel of a lens with |k1| < 0.5 at f > 300 px).

Every function is pure JAX; dtypes follow the inputs.

References:
    D. C. Brown, "Decentering distortion of lenses", Photogrammetric
    Engineering 32(3), 444-462 (1966).
    OpenCV, "Camera calibration and 3D reconstruction" (calib3d module
    documentation): the coefficient order (k1, k2, p1, p2, k3).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

# Newton steps of undistort: quadratic convergence from the sensor position reaches float64
# rounding in 4 to 6 steps for |k1| r^2 < 0.3 (tests/render/test_distortion.py); 10 leave a margin.
UNDISTORT_STEPS = 10


@dataclasses.dataclass(frozen=True)
class LensDistortion:
    """Brown-Conrady distortion with OpenCV's coefficients, on a camera's pixel grid.

    Attributes:
        focal_px: (fx, fy) [px], shape (2,).
        principal_point_px: (cx, cy) [px], shape (2,).
        radial: (k1, k2, k3) [1], shape (3,).
        tangential: (p1, p2) [1], shape (2,).
    """

    focal_px: Array
    principal_point_px: Array
    radial: Array
    tangential: Array


jax.tree_util.register_dataclass(
    LensDistortion, data_fields=["focal_px", "principal_point_px", "radial", "tangential"], meta_fields=[])


def lens_distortion(camera, k1=0.0, k2=0.0, p1=0.0, p2=0.0, k3=0.0, dtype=None) -> LensDistortion:
    """The distortion of ``camera`` (a :class:`render.camera.PinholeCamera`) with the given
    coefficients (OpenCV's order k1, k2, p1, p2, k3), on its intrinsics."""
    from render.camera import intrinsic_matrix

    k = intrinsic_matrix(camera)
    dtype = k.dtype if dtype is None else dtype
    k = k.astype(dtype)
    return LensDistortion(focal_px=jnp.stack([k[0, 0], k[1, 1]]), principal_point_px=jnp.stack([k[0, 2], k[1, 2]]),
                          radial=jnp.asarray([k1, k2, k3], dtype), tangential=jnp.asarray([p1, p2], dtype))


def _normalised_distortion(d: LensDistortion, x, y):
    """(x_d, y_d) of ideal normalised (x, y)."""
    k1, k2, k3 = d.radial[0], d.radial[1], d.radial[2]
    p1, p2 = d.tangential[0], d.tangential[1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xy = x * y
    return (x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * xy)


def _normalised_jacobian(d: LensDistortion, x, y):
    """d(x_d, y_d) / d(x, y) at ideal normalised (x, y): four arrays (a, b, c, e) of
    [[a, b], [c, e]]."""
    k1, k2, k3 = d.radial[0], d.radial[1], d.radial[2]
    p1, p2 = d.tangential[0], d.tangential[1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    d_radial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r^2
    a = radial + 2.0 * x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x
    b = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
    c = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
    e = radial + 2.0 * y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x
    return a, b, c, e


def distort(d: LensDistortion, x, y) -> tuple[Array, Array]:
    """Sensor pixel coordinates [px] of ideal pixel coordinates (x, y) [px] (broadcastable)."""
    fx, fy = d.focal_px[0], d.focal_px[1]
    cx, cy = d.principal_point_px[0], d.principal_point_px[1]
    xd, yd = _normalised_distortion(d, (jnp.asarray(x) - cx) / fx, (jnp.asarray(y) - cy) / fy)
    return fx * xd + cx, fy * yd + cy


def undistort(d: LensDistortion, x, y, steps: int = UNDISTORT_STEPS) -> tuple[Array, Array]:
    """Ideal pixel coordinates [px] of sensor pixel coordinates (x, y) [px] (broadcastable):
    the inverse of :func:`distort`, by ``steps`` Newton steps from the sensor position."""
    fx, fy = d.focal_px[0], d.focal_px[1]
    cx, cy = d.principal_point_px[0], d.principal_point_px[1]
    xt, yt = jnp.broadcast_arrays((jnp.asarray(x) - cx) / fx, (jnp.asarray(y) - cy) / fy)

    u, v = jax.lax.fori_loop(0, int(steps), lambda _, uv: newton_step(d, uv[0], uv[1], xt, yt), (xt, yt))
    return fx * u + cx, fy * v + cy


def ideal_footprints(d: LensDistortion, x, y) -> tuple[Array, Array, Array]:
    """Ideal centres and shapes of square sensor footprints centred on (x, y) [px].

    Returns:
        (x_i, y_i, shape): the ideal coordinates [px] of the centres, shape broadcast(x, y).shape,
        and the Jacobian d(x_i, y_i) / d(x_s, y_s) [1] there, that shape + (2, 2): a footprint
        {(x_s, y_s) + q : q in [-w/2, w/2]^2} of the sensor is, to first order,
        {(x_i, y_i) + shape q} in the ideal image.
    """
    xi, yi = undistort(d, x, y)
    (s00, s01), (s10, s11) = footprint_shape_entries(d, xi, yi)
    shape = jnp.stack([jnp.stack([s00, s01], axis=-1), jnp.stack([s10, s11], axis=-1)], axis=-2)
    return xi, yi, shape


# ---------------------------------------------------------------- shared by the JAX and NumPy paths
# Plain arithmetic on the lens's fields and the coordinates: NumPy arrays in, NumPy out (fit/lens.py,
# the checks below); JAX arrays in, JAX out (the functions above).

def newton_step(d: LensDistortion, u, v, xt, yt):
    """One Newton step (u, v) -> (u', v') [1] towards the ideal normalised point whose distortion is
    the sensor's normalised (xt, yt)."""
    du, dv = _normalised_distortion(d, u, v)
    a, b, c, e = _normalised_jacobian(d, u, v)
    ru, rv = du - xt, dv - yt
    det = a * e - b * c
    return u - (e * ru - b * rv) / det, v - (a * rv - c * ru) / det


def footprint_shape_entries(d: LensDistortion, x_ideal, y_ideal):
    """((s00, s01), (s10, s11)): d(ideal px) / d(sensor px) [1] at ideal pixel coordinates,
    diag(f) J^-1 diag(1 / f) with J the normalised distortion's Jacobian."""
    fx, fy = d.focal_px[0], d.focal_px[1]
    cx, cy = d.principal_point_px[0], d.principal_point_px[1]
    a, b, c, e = _normalised_jacobian(d, (x_ideal - cx) / fx, (y_ideal - cy) / fy)
    det = a * e - b * c
    return (e / det, -b / det * fx / fy), (-c / det * fy / fx, a / det)


def distort_normalised(d: LensDistortion, x, y):
    """(x_d, y_d) [1] of ideal normalised coordinates (the model's formula; any array kind)."""
    return _normalised_distortion(d, x, y)


# ---------------------------------------------------------------- checks (NumPy, float64)

COEFFICIENT_NAMES = ("k1", "k2", "p1", "p2", "k3")  # OpenCV's order
ROUND_TRIP_PX = 1e-9  # px: undistort must return the frame's corners this closely
RADIAL_SAMPLES = 4096  # radii in [0, r_corner] where d(r_d)/d(r) > 0 is checked


def _numpy_lens(coefficients) -> LensDistortion:
    """Normalised (f = 1, c = 0) float64 NumPy distortion of coefficients (k1, k2, p1, p2, k3)."""
    k1, k2, p1, p2, k3 = (float(c) for c in coefficients)
    return LensDistortion(focal_px=np.ones(2), principal_point_px=np.zeros(2), radial=np.array([k1, k2, k3]),
                          tangential=np.array([p1, p2]))


def undistort_normalised_numpy(lens: LensDistortion, xy: np.ndarray) -> np.ndarray:
    """:func:`undistort`'s Newton steps on normalised coordinates (N, 2), in float64 NumPy
    (independent of jax_enable_x64; ``lens`` with NumPy fields); a diverging step gives inf or NaN."""
    u, v = xy[:, 0].copy(), xy[:, 1].copy()
    with np.errstate(all="ignore"):
        for _ in range(UNDISTORT_STEPS):
            u, v = newton_step(lens, u, v, xy[:, 0], xy[:, 1])
    return np.stack([u, v], axis=-1)


def invertibility_problem(coefficients, focal_px, resolution) -> str | None:
    """Why coefficients (k1, k2, p1, p2, k3) do not give an invertible map over a frame, or None.

    The frame's outer corners (the sensor's (+-nx/2, +-ny/2) px from the image centre) must come
    back from :func:`undistort` to ROUND_TRIP_PX, with d(sensor)/d(ideal) of positive determinant
    there, and the radial map r_d = r (1 + k1 r^2 + k2 r^4 + k3 r^6) must increase on [0, r_corner],
    r_corner the largest ideal normalised radius of those corners (a lens whose image folds back
    has no inverse). ``focal_px``: (fx, fy) [px]; ``resolution``: (nx, ny) [px].
    """
    lens = _numpy_lens(coefficients)
    k1, k2, _, _, k3 = (float(c) for c in coefficients)
    fx, fy = (float(f) for f in focal_px)
    nx, ny = resolution
    sensor = np.array([[-nx / fx, -ny / fy], [nx / fx, -ny / fy], [nx / fx, ny / fy], [-nx / fx, ny / fy]]) / 2.0
    ideal = undistort_normalised_numpy(lens, sensor)
    with np.errstate(all="ignore"):
        returned = np.stack(_normalised_distortion(lens, ideal[:, 0], ideal[:, 1]), axis=-1)
    error = (float(np.max(np.abs((returned - sensor) * np.array([fx, fy]))))
             if np.all(np.isfinite(returned)) else float("inf"))
    if not error <= ROUND_TRIP_PX:
        return f"undistort misses the frame's corners by {error:.3g} px (> {ROUND_TRIP_PX:g} px)"
    a, b, c, e = _normalised_jacobian(lens, ideal[:, 0], ideal[:, 1])
    if not np.all(a * e - b * c > 0.0):
        return "the map folds over (det d(sensor)/d(ideal) <= 0) at a frame corner"
    radius = float(np.max(np.hypot(ideal[:, 0], ideal[:, 1])))
    r = np.linspace(0.0, radius, RADIAL_SAMPLES)
    slope = 1.0 + r**2 * (3.0 * k1 + r**2 * (5.0 * k2 + 7.0 * k3 * r**2))  # d(r_d)/d(r)
    if not np.all(slope > 0.0):
        where = float(r[np.argmax(~(slope > 0.0))])
        return (f"it is not monotonic over the frame: d(r_d)/d(r) <= 0 at the normalised radius {where:.4g}, "
                f"inside the ideal radius {radius:.4g} of the frame corners")
    return None
