"""Tests of the pinhole camera (render.camera).

* Round trips pixel -> receiver plane -> pixel, for a tilted camera and for a
  flat and a tilted receiver, in float64 (1e-9 px) and float32 (1e-3 px).
* The receiver homography against project(), the normalised DLT against the
  homography and against scikit-image's ProjectiveTransform (an independent
  implementation).
* Independent closed forms: a camera looking straight down at z = 0 (image
  footprint w h / f by h_s h / f, centre pixel below the camera, pixel offsets
  h dx / fx), projection with an identity rotation, f / sqrt(f^2 + r^2) at the
  image corner.
* Degenerate rays (parallel to the plane, pointing away): hits False, no NaN
  in values or gradients.
* Gradients against float64 fourth-order central differences; jit, vmap,
  broadcasting and float32 in -> float32 out.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from skimage.transform import ProjectiveTransform

from render.camera import (
    PinholeCamera,
    apply_homography,
    cos4_falloff,
    homography_from_correspondences,
    intersect_plane,
    intrinsic_matrix,
    look_at,
    off_axis_cosine,
    pixel_centers,
    pixel_rays,
    pixel_to_receiver,
    project,
    receiver_homography,
)
from render.scene import Receiver, default_receiver, receiver_points

# The tilted camera of the round-trip tests: 35 mm lens on a 36 x 24 mm sensor.
POSITION = (0.3, -2.0, 1.6)  # m
TARGET = (0.0, 0.0, 0.0)  # m
UP = (0.0, 0.0, 1.0)
FOCAL_LENGTH = 0.035  # m
SENSOR_SIZE = (0.036, 0.024)  # m
RESOLUTION = (320, 240)  # px
ODD_RESOLUTION = (321, 241)  # px, so that a pixel centre sits on the optical axis

FD_STEP = 1e-4  # times the parameter's scale
GRAD_RTOL = 1e-6

_project = jax.jit(project)
_pixel_to_receiver = jax.jit(pixel_to_receiver)
_intersect_plane = jax.jit(intersect_plane)
_apply_homography = jax.jit(apply_homography)
_receiver_homography = jax.jit(receiver_homography)
_homography_from_correspondences = jax.jit(homography_from_correspondences)
_pixel_rays = jax.jit(pixel_rays)
_pixel_centers = jax.jit(pixel_centers)
_off_axis_cosine = jax.jit(off_axis_cosine)
_cos4_falloff = jax.jit(cos4_falloff)
_intrinsic_matrix = jax.jit(intrinsic_matrix)


def _camera(dtype=jnp.float64, resolution=RESOLUTION, position=POSITION, target=TARGET, up=UP):
    return look_at(position, target, up, FOCAL_LENGTH, SENSOR_SIZE, resolution, dtype)


def _receiver(kind: str, dtype=jnp.float64) -> Receiver:
    """The plane z = 0 ("flat") or a plane tilted by ~20 degrees ("tilted")."""
    flat = default_receiver(dtype)
    if kind == "flat":
        return flat
    normal = np.array([0.2, -0.3, 1.0])
    normal /= np.linalg.norm(normal)
    u_axis = np.array([1.0, 0.0, 0.0]) - normal[0] * normal
    u_axis /= np.linalg.norm(u_axis)
    return dataclasses.replace(
        flat,
        origin=jnp.asarray([0.1, 0.2, -0.05], dtype),
        normal=jnp.asarray(normal, dtype),
        u_axis=jnp.asarray(u_axis, dtype),
    )


# ---------------------------------------------------------------- look_at


def test_look_at_axes_are_a_right_handed_frame_with_up_up():
    cam = _camera()
    r = np.asarray(cam.world_from_camera)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-15)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-15)
    view = np.subtract(TARGET, POSITION)
    np.testing.assert_allclose(r[:, 2], view / np.linalg.norm(view), atol=1e-15)
    # The target is at the principal point, and a point above it appears higher (smaller y).
    (xy, depth) = _project(cam, jnp.array([TARGET, (0.0, 0.0, 0.1)]))
    np.testing.assert_allclose(xy[0], [159.5, 119.5], atol=1e-12)
    assert xy[1, 1] < xy[0, 1] and float(depth[0]) == pytest.approx(np.linalg.norm(view), abs=1e-15)
    assert cam.resolution == RESOLUTION and isinstance(cam.resolution[0], int)


def test_look_at_raises_on_degenerate_concrete_arguments():
    with pytest.raises(ValueError, match="target must differ from position"):
        _camera(target=POSITION)
    with pytest.raises(ValueError, match="up must be nonzero and not parallel"):
        _camera(up=(-0.6, 4.0, -3.2))  # 2 (target - position)
    with pytest.raises(ValueError, match="up must be nonzero"):
        _camera(up=(0.0, 0.0, 0.0))
    # Traced arguments are not checked (the pytree stays check-free).
    traced = jax.jit(lambda p: look_at(p, p, UP, FOCAL_LENGTH, SENSOR_SIZE, RESOLUTION).world_from_camera)
    assert traced(jnp.asarray(POSITION)).shape == (3, 3)


# ---------------------------------------------------------------- intrinsics and projection


def test_intrinsic_matrix_and_pixel_centers_values():
    cam = _camera(resolution=ODD_RESOLUTION)
    fx = FOCAL_LENGTH * 321 / SENSOR_SIZE[0]
    fy = FOCAL_LENGTH * 241 / SENSOR_SIZE[1]
    np.testing.assert_allclose(_intrinsic_matrix(cam), [[fx, 0, 160.0], [0, fy, 120.0], [0, 0, 1]], rtol=1e-15)
    x, y = _pixel_centers(cam)
    assert x.shape == y.shape == (241, 321)
    assert float(x[7, 11]) == 11.0 and float(y[7, 11]) == 7.0


def test_project_closed_form_with_identity_rotation():
    cam = PinholeCamera(position=jnp.array([0.1, 0.2, 0.3]), world_from_camera=jnp.eye(3),
                        focal_length=jnp.asarray(0.05), sensor_size=jnp.array([0.04, 0.03]), resolution=(400, 200))
    fx, fy = 0.05 * 400 / 0.04, 0.05 * 200 / 0.03
    camera_frame = np.array([[0.1, -0.05, 2.0], [-0.3, 0.2, 1.5], [0.2, 0.1, -1.0]])
    xy, depth = _project(cam, jnp.asarray(camera_frame) + cam.position)
    expected = np.stack([fx * camera_frame[:, 0] / camera_frame[:, 2] + 199.5,
                         fy * camera_frame[:, 1] / camera_frame[:, 2] + 99.5], axis=-1)
    np.testing.assert_allclose(xy, expected, rtol=1e-14)
    np.testing.assert_allclose(depth, camera_frame[:, 2], rtol=1e-15)
    # The ray through the projection points back at the point.
    rays = _pixel_rays(cam, xy[:2, 0], xy[:2, 1])
    np.testing.assert_allclose(rays, camera_frame[:2] / np.linalg.norm(camera_frame[:2], axis=1, keepdims=True),
                               atol=1e-15)


@pytest.mark.parametrize("kind", ["flat", "tilted"])
@pytest.mark.parametrize("dtype, tol", [(jnp.float64, 1e-9), (jnp.float32, 1e-3)])
def test_pixel_to_receiver_round_trip(kind, dtype, tol):
    cam = _camera(dtype)
    receiver = _receiver(kind, dtype)
    x, y = _pixel_centers(cam)
    # Also sub-pixel positions out to the image border.
    # (of the grid's shape, so that the jitted functions compile once per dtype).
    rng = np.random.default_rng(0)
    xs = jnp.asarray(rng.uniform(-0.5, RESOLUTION[0] - 0.5, x.shape), dtype)
    ys = jnp.asarray(rng.uniform(-0.5, RESOLUTION[1] - 0.5, x.shape), dtype)
    for px, py in ((x, y), (xs, ys)):
        st, points, hits = _pixel_to_receiver(cam, receiver, px, py)
        assert bool(jnp.all(hits))
        xy, depth = _project(cam, points)
        assert bool(jnp.all(depth > 0))
        np.testing.assert_allclose(xy[..., 0], px, atol=tol, rtol=0)
        np.testing.assert_allclose(xy[..., 1], py, atol=tol, rtol=0)
        # Through the receiver coordinates too.
        xy_st, _ = _project(cam, receiver_points(receiver, st[..., 0], st[..., 1]))
        np.testing.assert_allclose(xy_st, xy, atol=tol, rtol=0)


def test_down_looking_camera_footprint_and_offsets():
    """Camera at height h above (x0, y0, 0), looking straight down, +y world up in the image."""
    x0, y0, height = 0.2, -0.1, 1.5
    w, h_s = SENSOR_SIZE
    nx, ny = ODD_RESOLUTION
    cam = look_at((x0, y0, height), (x0, y0, 0.0), (0.0, 1.0, 0.0), FOCAL_LENGTH, SENSOR_SIZE, ODD_RESOLUTION)
    receiver = default_receiver()
    cx, cy = (nx - 1) / 2, (ny - 1) / 2
    x = jnp.array([-0.5, nx - 0.5, cx, cx, cx, cx + 7.0, cx])
    y = jnp.array([cy, cy, -0.5, ny - 0.5, cy, cy, cy - 5.0])
    st, points, hits = _pixel_to_receiver(cam, receiver, x, y)
    assert bool(jnp.all(hits))
    # Footprint of the whole image: w h / f wide, h_s h / f tall, centred below the camera.
    assert float(st[1, 0] - st[0, 0]) == pytest.approx(w * height / FOCAL_LENGTH, rel=1e-13)
    assert float(st[2, 1] - st[3, 1]) == pytest.approx(h_s * height / FOCAL_LENGTH, rel=1e-13)
    np.testing.assert_allclose(0.5 * (st[0] + st[1]), [x0, y0], atol=1e-14)
    # The central pixel sees the point below the camera.
    np.testing.assert_allclose(points[4], [x0, y0, 0.0], atol=1e-15)
    # Offsets: dx = 7 px to the right is +x by h dx / fx; dy = -5 px (up) is +y by h 5 / fy.
    fx, fy = FOCAL_LENGTH * nx / w, FOCAL_LENGTH * ny / h_s
    np.testing.assert_allclose(st[5], [x0 + height * 7.0 / fx, y0], atol=1e-14)
    np.testing.assert_allclose(st[6], [x0, y0 + height * 5.0 / fy], atol=1e-14)
    # The image corners, from the sensor half-diagonal.
    corner_st, _, _ = _pixel_to_receiver(cam, receiver, jnp.array([-0.5, nx - 0.5]), jnp.array([-0.5, ny - 0.5]))
    half = 0.5 * height / FOCAL_LENGTH * np.array([w, h_s])
    np.testing.assert_allclose(corner_st, [[x0 - half[0], y0 + half[1]], [x0 + half[0], y0 - half[1]]], atol=1e-14)


# ---------------------------------------------------------------- homographies


@pytest.mark.parametrize("kind", ["flat", "tilted"])
def test_receiver_homography_agrees_with_project(kind):
    cam = _camera()
    receiver = _receiver(kind)
    h = _receiver_homography(cam, receiver)
    assert float(h[2, 2]) == 1.0
    st = jnp.asarray(np.random.default_rng(1).uniform(-0.6, 0.6, (200, 2)))
    xy, _ = _project(cam, receiver_points(receiver, st[:, 0], st[:, 1]))
    np.testing.assert_allclose(_apply_homography(h, st), xy, atol=1e-9, rtol=0)


# Four receiver points in general position (a skewed quadrilateral) [m].
FOUR_ST = np.array([[-0.4, -0.3], [0.5, -0.35], [0.45, 0.4], [-0.5, 0.3]])


def _receiver_pixels(cam, receiver, st):
    xy, _ = _project(cam, receiver_points(receiver, st[:, 0], st[:, 1]))
    return np.asarray(xy)


@pytest.mark.parametrize("kind", ["flat", "tilted"])
def test_homography_from_four_correspondences(kind):
    cam = _camera()
    receiver = _receiver(kind)
    xy = _receiver_pixels(cam, receiver, FOUR_ST)
    h_true = np.asarray(_receiver_homography(cam, receiver))
    h = np.asarray(_homography_from_correspondences(FOUR_ST, xy))
    np.testing.assert_allclose(h, h_true, rtol=1e-9)
    h_skimage = ProjectiveTransform.from_estimate(FOUR_ST, xy).params
    np.testing.assert_allclose(h, h_skimage, rtol=1e-9)


def test_homography_least_squares_matches_skimage():
    """12 points: exact data recover H; noisy data agree with scikit-image's estimate.

    Both minimise the algebraic error |A h| after an isotropic similarity
    normalisation, but scikit-image scales to an RMS distance of sqrt(2) and
    we (Hartley) to a mean distance of sqrt(2). The two estimates coincide for
    exact data and differ at second order in the noise sigma: here 0.5 px of
    noise moves their reprojections apart by 6e-5 px (and 6e-7 px at 0.05 px,
    the sigma^2 scaling), so 1e-3 sigma separates that from any real
    disagreement, which would be of the order of sigma.
    """
    cam = _camera()
    receiver = _receiver("tilted")
    rng = np.random.default_rng(2)
    st = rng.uniform(-0.5, 0.5, (12, 2))
    xy = _receiver_pixels(cam, receiver, st)
    h_true = np.asarray(_receiver_homography(cam, receiver))
    h_exact = np.asarray(_homography_from_correspondences(st, xy))
    np.testing.assert_allclose(h_exact, h_true, rtol=1e-9)
    np.testing.assert_allclose(h_exact, ProjectiveTransform.from_estimate(st, xy).params, rtol=1e-9)

    sigma = 0.5  # px
    noisy = xy + rng.normal(0.0, sigma, xy.shape)
    h = _homography_from_correspondences(st, noisy)
    h_skimage = ProjectiveTransform.from_estimate(st, noisy).params
    np.testing.assert_allclose(_apply_homography(h, st), _apply_homography(h_skimage, st), atol=1e-3 * sigma, rtol=0)
    # And it is a fit: the residuals are of the size of the noise.
    residual = np.asarray(_apply_homography(h, st)) - noisy
    assert 0.3 * sigma < np.sqrt(np.mean(residual**2)) < sigma


def test_apply_homography_broadcasts_and_guards_the_line_at_infinity():
    h = jnp.array([[2.0, 0.0, 1.0], [0.0, 3.0, -1.0], [1.0, 0.0, 1.0]])
    xy = jnp.array([[[0.0, 1.0], [1.0, 2.0], [-1.0, 0.5]]] * 2)
    out = _apply_homography(h, xy)
    assert out.shape == (2, 3, 2)
    np.testing.assert_allclose(out[0, 1], [3.0 / 2.0, 5.0 / 2.0], rtol=1e-15)
    assert bool(jnp.all(jnp.isinf(out[:, 2])))  # w' = 1 - 1 = 0
    grad = jax.jit(jax.grad(lambda m: jnp.sum(jnp.where(jnp.isfinite(_apply_homography(m, xy)), _apply_homography(m, xy), 0))))(h)
    assert bool(jnp.all(jnp.isfinite(grad)))


# ---------------------------------------------------------------- off-axis falloff


def test_off_axis_cosine_and_cos4():
    cam = _camera(resolution=ODD_RESOLUTION)
    nx, ny = ODD_RESOLUTION
    w, h_s = SENSOR_SIZE
    assert float(_off_axis_cosine(cam, 160.0, 120.0)) == 1.0
    # Pixel (0, 0) is 160 pixels of w / nx and 120 of h / ny from the centre; the
    # image corner (-0.5, -0.5) is half the sensor diagonal away.
    r_pixel = np.hypot(160 * w / nx, 120 * h_s / ny)
    r_corner = np.hypot(w / 2, h_s / 2)
    cos = _off_axis_cosine(cam, jnp.array([0.0, -0.5]), jnp.array([0.0, -0.5]))
    expected = FOCAL_LENGTH / np.sqrt(FOCAL_LENGTH**2 + np.array([r_pixel, r_corner]) ** 2)
    np.testing.assert_allclose(cos, expected, rtol=1e-14)
    np.testing.assert_allclose(_cos4_falloff(cam, jnp.array([0.0, -0.5]), jnp.array([0.0, -0.5])), expected**4,
                               rtol=1e-14)
    # It is the cosine of the world ray with the optical axis, for any pixel.
    x, y = _pixel_centers(cam)
    axis = cam.world_from_camera[:, 2]
    np.testing.assert_allclose(_off_axis_cosine(cam, x, y), _pixel_rays(cam, x, y) @ axis, atol=1e-15)


# ---------------------------------------------------------------- degenerate rays


def test_parallel_and_backward_rays_have_no_hit_and_no_nan():
    # Horizontal optical axis 1 m above z = 0: the middle row is parallel to the
    # plane, rows above it point away from it, rows below hit it.
    nx, ny = 9, 7
    cam = look_at((0.0, -2.0, 1.0), (0.0, 0.0, 1.0), UP, FOCAL_LENGTH, SENSOR_SIZE, (nx, ny))
    receiver = default_receiver()
    x, y = _pixel_centers(cam)
    st, points, hits = _pixel_to_receiver(cam, receiver, x, y)
    _, distance = _intersect_plane(cam, x, y, receiver.origin, receiver.normal)
    row = np.arange(ny)[:, None] * np.ones((1, nx))
    np.testing.assert_array_equal(hits, row > 3)
    assert bool(jnp.all(jnp.isinf(distance[3]))) and bool(jnp.all(distance[:3] < 0))
    assert bool(jnp.all(distance[4:] > 0))
    for out in (st, points, distance):
        assert not bool(jnp.any(jnp.isnan(out)))
    assert bool(jnp.all(jnp.isfinite(st[hits])))

    def masked(position, focal_length):
        moved = dataclasses.replace(cam, position=position, focal_length=focal_length)
        st, points, hits = _pixel_to_receiver(moved, receiver, x, y)
        _, distance = _intersect_plane(moved, x, y, receiver.origin, receiver.normal)
        finite = jnp.isfinite(distance)
        return (jnp.sum(jnp.where(hits[..., None], st, 0.0)) + jnp.sum(jnp.where(hits[..., None], points, 0.0))
                + jnp.sum(jnp.where(finite, distance, 0.0)))

    grads = jax.jit(jax.grad(masked, argnums=(0, 1)))(cam.position, cam.focal_length)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in grads)

    # A point in the camera's focal plane projects to +inf with a finite gradient.
    side_point = cam.position + cam.world_from_camera[:, 0]
    xy, depth = _project(cam, side_point)
    assert float(depth) == 0.0 and bool(jnp.all(jnp.isinf(xy)))
    grad = jax.jit(jax.grad(lambda p: jnp.sum(jnp.where(jnp.isfinite(_project(cam, p)[0]), _project(cam, p)[0], 0.0))))(
        side_point)
    assert bool(jnp.all(jnp.isfinite(grad)))


# ---------------------------------------------------------------- gradients


def _central_difference(f, params, scales):
    """Fourth-order central differences of the scalar f at params, step FD_STEP * scale."""
    grad = np.zeros_like(params)
    for k in range(params.size):
        step = np.zeros_like(params)
        step[k] = FD_STEP * scales[k]
        values = [float(f(jnp.asarray(params + m * step))) for m in (2, 1, -1, -2)]
        grad[k] = (-values[0] + 8 * values[1] - 8 * values[2] + values[3]) / (12 * step[k])
    return grad


def _camera_from_params(params):
    """Camera from (position [m] (3), target [m] (3), focal length [m])."""
    return look_at(params[:3], params[3:6], UP, params[6], SENSOR_SIZE, RESOLUTION)


PARAMS = np.array([*POSITION, 0.05, -0.1, 0.02, FOCAL_LENGTH])
# Lengths scale with the ~1 m scene, the focal length with itself.
SCALES = np.array([1.0] * 6 + [FOCAL_LENGTH])


_GRAD_RNG = np.random.default_rng(3)
_GRAD_WORLD = _GRAD_RNG.uniform(-0.5, 0.5, (20, 3))  # m
_GRAD_PIXEL_WEIGHTS = _GRAD_RNG.normal(size=(20, 2))
_GRAD_X = _GRAD_RNG.uniform(0.0, RESOLUTION[0] - 1.0, 30)  # px
_GRAD_Y = _GRAD_RNG.uniform(0.0, RESOLUTION[1] - 1.0, 30)  # px
_GRAD_POINT_WEIGHTS = _GRAD_RNG.normal(size=(30, 3))


@jax.jit
def _project_objective(params):
    xy, depth = project(_camera_from_params(params), _GRAD_WORLD)
    return jnp.sum(_GRAD_PIXEL_WEIGHTS * xy) + jnp.sum(depth)


@jax.jit
def _receiver_objective(params, receiver):
    st, points, hits = pixel_to_receiver(_camera_from_params(params), receiver, _GRAD_X, _GRAD_Y)
    return (jnp.sum(jnp.where(hits[:, None], _GRAD_POINT_WEIGHTS * points, 0.0))
            + jnp.sum(jnp.where(hits[:, None], st, 0.0)))


def test_project_gradient_matches_finite_differences():
    grad = np.asarray(jax.jit(jax.grad(_project_objective))(jnp.asarray(PARAMS)))
    fd = _central_difference(_project_objective, PARAMS, SCALES)
    np.testing.assert_allclose(grad, fd, rtol=GRAD_RTOL, atol=1e-9 * np.max(np.abs(fd)))


_receiver_objective_grad = jax.jit(jax.grad(_receiver_objective))


@pytest.mark.parametrize("kind", ["flat", "tilted"])
def test_pixel_to_receiver_gradient_matches_finite_differences(kind):
    receiver = _receiver(kind)
    grad = np.asarray(_receiver_objective_grad(jnp.asarray(PARAMS), receiver))
    fd = _central_difference(lambda p: _receiver_objective(p, receiver), PARAMS, SCALES)
    np.testing.assert_allclose(grad, fd, rtol=GRAD_RTOL, atol=1e-9 * np.max(np.abs(fd)))


# ---------------------------------------------------------------- transformations, shapes, dtypes


def test_jit_and_vmap_over_camera_positions():
    positions = jnp.array([POSITION, (0.5, -1.5, 1.2), (-0.4, -2.5, 2.0), (0.0, -1.0, 3.0)])
    cameras = jax.jit(jax.vmap(lambda p: look_at(p, TARGET, UP, FOCAL_LENGTH, SENSOR_SIZE, RESOLUTION)))(positions)
    assert cameras.position.shape == (4, 3) and cameras.resolution == RESOLUTION
    world = jnp.asarray(np.random.default_rng(5).uniform(-0.5, 0.5, (6, 3)))
    xy, depth = jax.jit(jax.vmap(project, in_axes=(0, None)))(cameras, world)
    receiver = _receiver("tilted")
    homographies = jax.jit(jax.vmap(receiver_homography, in_axes=(0, None)))(cameras, receiver)
    assert xy.shape == (4, 6, 2) and depth.shape == (4, 6) and homographies.shape == (4, 3, 3)
    for k in range(4):
        single = _camera(position=tuple(float(c) for c in positions[k]))
        xy_k, depth_k = _project(single, world)
        np.testing.assert_allclose(xy[k], xy_k, rtol=1e-13)
        np.testing.assert_allclose(depth[k], depth_k, rtol=1e-13)
        np.testing.assert_allclose(homographies[k], _receiver_homography(single, receiver), rtol=1e-13)


def test_broadcasting_shapes():
    cam = _camera()
    x = jnp.arange(5.0)[:, None]
    y = jnp.arange(4.0)[None, :]
    assert _pixel_rays(cam, x, y).shape == (5, 4, 3)
    assert _off_axis_cosine(cam, x, y).shape == (5, 4)
    assert _cos4_falloff(cam, 3.0, y).shape == (1, 4)
    points, distance = _intersect_plane(cam, x, y, jnp.zeros(3), jnp.array([0.0, 0.0, 1.0]))
    assert points.shape == (5, 4, 3) and distance.shape == (5, 4)
    st, points, hits = _pixel_to_receiver(cam, default_receiver(), x, y)
    assert st.shape == (5, 4, 2) and points.shape == (5, 4, 3) and hits.shape == (5, 4) and hits.dtype == bool
    xy, depth = _project(cam, jnp.zeros((2, 3, 3)))
    assert xy.shape == (2, 3, 2) and depth.shape == (2, 3)
    xy, depth = _project(cam, jnp.zeros(3))
    assert xy.shape == (2,) and depth.shape == ()
    # Unit rays, whatever the pixel.
    np.testing.assert_allclose(jnp.linalg.norm(_pixel_rays(cam, x, y), axis=-1), 1.0, rtol=1e-15)


def test_float32_in_float32_out():
    f32 = jnp.float32
    cam = _camera(f32)
    receiver = _receiver("tilted", f32)
    x, y = _pixel_centers(cam)
    st, points, hits = _pixel_to_receiver(cam, receiver, x, y)
    outputs = {
        "position": cam.position, "world_from_camera": cam.world_from_camera,
        "focal_length": cam.focal_length, "sensor_size": cam.sensor_size,
        "intrinsic_matrix": _intrinsic_matrix(cam), "pixel_centers": x,
        "pixel_rays": _pixel_rays(cam, x, y), "st": st, "points": points,
        "intersect_plane": _intersect_plane(cam, x, y, receiver.origin, receiver.normal)[1],
        "off_axis_cosine": _off_axis_cosine(cam, x, y), "cos4_falloff": _cos4_falloff(cam, x, y),
    }
    xy, depth = _project(cam, points)
    h = _receiver_homography(cam, receiver)
    outputs.update(project=xy, depth=depth, receiver_homography=h,
                   apply_homography=_apply_homography(h, jnp.asarray(FOUR_ST, f32)),
                   homography_from_correspondences=_homography_from_correspondences(
                       jnp.asarray(FOUR_ST, f32), _apply_homography(h, jnp.asarray(FOUR_ST, f32))))
    wrong = {name: out.dtype for name, out in outputs.items() if out.dtype != f32}
    assert not wrong
    np.testing.assert_allclose(outputs["homography_from_correspondences"], h, rtol=1e-3, atol=1e-5 * float(jnp.max(jnp.abs(h))))
