"""render.distortion against OpenCV's own projection and undistortion (independent code)."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from render.camera import intrinsic_matrix, look_at
from render.distortion import LensDistortion, distort, ideal_footprints, lens_distortion, undistort

FOCAL = (400.0, 410.0)
CENTRE = (127.5, 95.5)
K1, K2, P1, P2, K3 = -0.2, 0.05, 0.001, -0.002, 0.01


def _lens(dtype=jnp.float64):
    return LensDistortion(jnp.asarray(FOCAL, dtype), jnp.asarray(CENTRE, dtype), jnp.asarray([K1, K2, K3], dtype),
                          jnp.asarray([P1, P2], dtype))


def _points(count=200, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-10.0, 265.0, count), rng.uniform(-10.0, 201.0, count)


def _opencv():
    k = np.array([[FOCAL[0], 0.0, CENTRE[0]], [0.0, FOCAL[1], CENTRE[1]], [0.0, 0.0, 1.0]])
    return k, np.array([K1, K2, P1, P2, K3])


def test_distort_matches_opencv_project_points():
    xi, yi = _points()
    xs, ys = distort(_lens(), xi, yi)
    k, coefficients = _opencv()
    rays = np.stack([(xi - CENTRE[0]) / FOCAL[0], (yi - CENTRE[1]) / FOCAL[1], np.ones_like(xi)], axis=-1)
    projected, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), k, coefficients)
    np.testing.assert_allclose(np.asarray(xs), projected[:, 0, 0], atol=1e-9)
    np.testing.assert_allclose(np.asarray(ys), projected[:, 0, 1], atol=1e-9)


def test_undistort_inverts_and_matches_opencv():
    xi, yi = _points(seed=1)
    xs, ys = distort(_lens(), xi, yi)
    xu, yu = undistort(_lens(), xs, ys)
    np.testing.assert_allclose(np.asarray(xu), xi, atol=1e-10)
    np.testing.assert_allclose(np.asarray(yu), yi, atol=1e-10)
    k, coefficients = _opencv()
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    opencv = cv2.undistortPoints(np.stack([np.asarray(xs), np.asarray(ys)], -1)[:, None, :], k, coefficients, None,
                                 k, criteria=criteria)
    np.testing.assert_allclose(opencv[:, 0, 0], xi, atol=1e-6)  # OpenCV's fixed-point iteration stops earlier


def test_footprint_shape_is_the_jacobian_of_undistort():
    xs, ys = _points(seed=2)
    _, _, shape = ideal_footprints(_lens(), jnp.asarray(xs), jnp.asarray(ys))
    jacobian = jax.vmap(jax.jacfwd(lambda p: jnp.stack(undistort(_lens(), p[0], p[1]))))(jnp.stack([xs, ys], -1))
    np.testing.assert_allclose(np.asarray(shape), np.asarray(jacobian), atol=1e-12)
    # and float64 central differences of the closed form
    h = 1e-5
    for axis in range(2):
        step = np.zeros(2)
        step[axis] = h
        plus = np.stack(undistort(_lens(), xs + step[0], ys + step[1]), -1)
        minus = np.stack(undistort(_lens(), xs - step[0], ys - step[1]), -1)
        np.testing.assert_allclose((plus - minus) / (2 * h), np.asarray(shape)[..., :, axis], atol=1e-8)


def test_no_distortion_is_the_identity_and_lens_distortion_uses_the_camera():
    camera = look_at((0.0, -1.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.001, (0.0006, 0.00045), (256, 192))
    lens = lens_distortion(camera)
    k = np.asarray(intrinsic_matrix(camera))
    np.testing.assert_allclose(np.asarray(lens.focal_px), [k[0, 0], k[1, 1]])
    np.testing.assert_allclose(np.asarray(lens.principal_point_px), [k[0, 2], k[1, 2]])
    xs, ys = _points(seed=3)
    for function in (distort, undistort):
        x, y = function(lens, xs, ys)
        np.testing.assert_allclose(np.asarray(x), xs, atol=1e-12)
        np.testing.assert_allclose(np.asarray(y), ys, atol=1e-12)
    _, _, shape = ideal_footprints(lens, xs, ys)
    np.testing.assert_allclose(np.asarray(shape), np.broadcast_to(np.eye(2), shape.shape), atol=1e-15)


def test_float32_follows_the_inputs():
    lens = _lens(jnp.float32)
    x, y = undistort(lens, jnp.asarray([10.0, 200.0], jnp.float32), jnp.asarray([5.0, 150.0], jnp.float32))
    assert x.dtype == jnp.float32 and y.dtype == jnp.float32
    back = distort(lens, x, y)
    np.testing.assert_allclose(np.asarray(back[0]), [10.0, 200.0], atol=2e-3)


def test_footprint_area_ratio_is_the_area_of_the_undistorted_pixel():
    """det(shape) against the shoelace area of a sensor pixel's boundary (64 points a side),
    undistorted exactly: the flux share relative_illumination gives the pixel."""
    lens = _lens()
    centres = [(3.0, 4.0), (127.5, 95.5), (250.0, 180.0), (20.0, 170.0)]
    t = np.arange(64) / 64 - 0.5  # each side from its first corner
    for cx, cy in centres:
        side = [np.stack([t, np.full_like(t, -0.5)], -1), np.stack([np.full_like(t, 0.5), t], -1),
                np.stack([-t, np.full_like(t, 0.5)], -1), np.stack([np.full_like(t, -0.5), -t], -1)]
        boundary = np.concatenate(side) + [cx, cy]
        ux, uy = (np.asarray(a) for a in undistort(lens, boundary[:, 0], boundary[:, 1]))
        area = 0.5 * np.sum(ux * np.roll(uy, -1) - np.roll(ux, -1) * uy)
        _, _, shape = ideal_footprints(lens, jnp.asarray(cx), jnp.asarray(cy))
        # the centre's det differs from the pixel's mean at second order (1.0e-6 at the (3, 4) corner, det 1.12)
        assert abs(float(np.linalg.det(np.asarray(shape))) / area - 1.0) < 3e-6
