"""Footprints of a distorting lens: parallelograms in the ideal image (``footprint_shape``).

Truth: the mean over a sensor pixel's square of centre-ray radiances, every lattice sample
mapped to the ideal image by the exact inverse distortion (render.distortion.undistort),
against the footprint model at the pixel's ideal centre with the first-order shape A.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage

from render.camera import pixel_centers, receiver_homography
from render.distortion import ideal_footprints, lens_distortion, undistort
from render.measurement import footprint_edges, footprint_radiance, pixel_radiance, shadow_kink_in_footprint
from tests.render.test_footprint import RESOLUTION, _camera, _fibonacci_lattice, _pixel_state, _scene

K1, K2 = -0.25, 0.05  # strong barrel distortion: the frame corner's footprint is 6 % smaller in area
CLASS_LATTICE = 12  # F_12 = 144 samples per pixel sort the pixels
LATTICE = 17  # F_17 = 1597 samples per pixel
SMOOTH_STRIDE = 3  # every third pixel off the edges is checked
EDGE_LATTICE = 21  # F_21 = 10946 in edge pixels
EDGE_ATOL = 2e-4  # of the brightest pixel (the lattice's own error at an edge is ~ 1/F ~ 1e-4 of the jump)
SMOOTH_RTOL = 5e-5
IGNORED_SHAPE_MIN = 6e-4  # of the brightest: the square footprint at the ideal centre errs by more at the edges (1.0e-3 measured)

_footprint = jax.jit(footprint_radiance, static_argnames=("order",))
_edges = jax.jit(footprint_edges)
_kinks = jax.jit(shadow_kink_in_footprint, static_argnames=("samples", "disk_shadow_sides"))
_centre = jax.jit(pixel_radiance)


@pytest.fixture(scope="module")
def distorted():
    scene, camera = _scene(), _camera()
    lens = lens_distortion(camera, k1=K1, k2=K2)
    xs, ys = (np.asarray(c).ravel() for c in pixel_centers(camera))
    xi, yi, shape = ideal_footprints(lens, jnp.asarray(xs), jnp.asarray(ys))
    model, valid = _footprint(scene, camera, xi, yi, 1.0, 2, None, shape)
    square, _ = _footprint(scene, camera, xi, yi, 1.0, 2, None, None)
    kinks = np.asarray(_kinks(scene, camera, xi, yi, 1.0, None, 3, 64, shape))
    edges = np.asarray(_edges(scene, camera, xi, yi, 1.0, None, shape))
    # every pixel classified by a coarse lattice (undistorted exactly): albedo x visibility edges, shadow kinks
    cx, cy = _fibonacci_lattice(CLASS_LATTICE)
    ux, uy = undistort(lens, jnp.asarray((xs[:, None] + cx).ravel()), jnp.asarray((ys[:, None] + cy).ravel()))
    seen, code = (np.asarray(a).reshape(xs.size, -1) for a in _pixel_state(scene, camera, ux, uy))
    edge = seen.min(axis=1) != seen.max(axis=1)
    mixed = code.min(axis=1) != code.max(axis=1)  # a kink of the shadow crosses the pixel
    # the reference on every SMOOTH_STRIDE-th pixel and every other edge pixel: the lattice's mean over the
    # sensor square, each sample undistorted exactly; edge pixels a finer one (its error ~ 1/F of the jump)
    reference = np.full(xs.size, np.nan)
    for index, lattice in ((np.flatnonzero(~edge)[::SMOOTH_STRIDE], LATTICE), (np.flatnonzero(edge)[::2], EDGE_LATTICE)):
        ox, oy = _fibonacci_lattice(lattice)
        ux, uy = undistort(lens, jnp.asarray((xs[index][:, None] + ox).ravel()), jnp.asarray((ys[index][:, None] + oy).ravel()))
        reference[index] = np.asarray(_centre(scene, camera, ux, uy)[0]).reshape(index.size, -1).mean(axis=1)
    return dict(model=np.asarray(model), valid=np.asarray(valid), square=np.asarray(square), kinks=kinks,
                edges=edges, reference=reference, edge=edge, mixed=mixed, shape=np.asarray(shape))


def test_identity_shape_equals_square_footprints():
    scene, camera = _scene(), _camera()
    x, y = (c.ravel() for c in pixel_centers(camera))
    eye = jnp.broadcast_to(jnp.eye(2), x.shape + (2, 2))
    with_shape, valid_shape = _footprint(scene, camera, x, y, 1.0, 2, None, eye)
    plain, valid = _footprint(scene, camera, x, y, 1.0, 2, None, None)
    np.testing.assert_allclose(with_shape, plain, rtol=1e-13, atol=1e-13 * float(jnp.max(plain)))
    np.testing.assert_array_equal(valid_shape, valid)


def test_shapes_are_the_distortion_jacobian(distorted):
    shape = distorted["shape"]
    det = np.linalg.det(shape)
    # barrel distortion: the ideal footprint grows towards the corners (|d ideal / d sensor| > 1)
    assert det.min() > 1.0 - 1e-12 and det.max() > 1.03


def test_distorted_footprints_match_undistorted_supersampling(distorted):
    d = distorted
    use = d["valid"] & ~d["kinks"] & ~d["mixed"] & np.isfinite(d["reference"])
    peak = np.nanmax(d["reference"])
    # away from the shadow's kinks (the footprint rule's own limit, tests/render/test_footprint.py)
    near_kink = scipy.ndimage.binary_dilation((d["kinks"] | d["mixed"]).reshape(RESOLUTION[::-1]),
                                              iterations=2).ravel()
    smooth = use & ~d["edge"] & ~near_kink
    edge = use & d["edge"]
    assert smooth.sum() > 50 and edge.sum() > 10
    np.testing.assert_allclose(d["model"][smooth], d["reference"][smooth], rtol=SMOOTH_RTOL)
    assert np.max(np.abs(d["model"][use] - d["reference"][use])) < EDGE_ATOL * peak
    # the square footprint at the ideal centre (the shape switched off) misses the edges' coverage
    assert np.max(np.abs(d["square"][edge] - d["reference"][edge])) > IGNORED_SHAPE_MIN * peak


def test_edge_mask_with_shapes_flags_the_mixed_pixels(distorted):
    d = distorted
    found = d["edge"] & d["valid"]
    # every pixel the lattice sees mixed in albedo x visibility is flagged (slivers below the lattice aside)
    assert np.all(d["edges"][found] | ~d["valid"][found])
    assert d["edges"].sum() >= found.sum()


def test_fiducial_mapping_with_shapes_matches_the_camera():
    """Fiducial homography and camera rays give the same footprints when no occluder is in view."""
    import dataclasses

    scene, camera = _scene(), _camera()
    scene = dataclasses.replace(scene, occluders=())
    lens = lens_distortion(camera, k1=K1, k2=K2)
    x, y = (c.ravel() for c in pixel_centers(camera))
    xi, yi, shape = ideal_footprints(lens, x, y)
    h = jnp.linalg.inv(receiver_homography(camera, scene.receiver))
    by_camera, valid_c = _footprint(scene, camera, xi, yi, 1.0, 2, None, shape)
    by_h, valid_h = _footprint(scene, None, xi, yi, 1.0, 2, h, shape)
    both = np.asarray(valid_c & valid_h)
    assert both.mean() > 0.9
    np.testing.assert_allclose(np.asarray(by_h)[both], np.asarray(by_camera)[both], rtol=1e-10)


def test_gradient_through_a_shape_matches_central_differences():
    scene, camera = _scene(), _camera()
    lens = lens_distortion(camera, k1=K1, k2=K2)
    x, y = jnp.asarray([3.0, 20.0, 33.0]), jnp.asarray([4.0, 15.0, 26.0])
    xi, yi, shape = ideal_footprints(lens, x, y)

    def total(size):
        import dataclasses
        s = dataclasses.replace(scene, light=dataclasses.replace(scene.light, size=size))
        return jnp.sum(footprint_radiance(s, camera, xi, yi, 1.0, 2, None, shape)[0])

    size = scene.light.size
    grad = jax.jit(jax.jacfwd(total))(size)  # forward mode: two parameters, a quicker compile
    total = jax.jit(total)
    h = 1e-6
    for k in range(2):
        step = jnp.zeros(2).at[k].set(h)
        fd = (total(size + step) - total(size - step)) / (2 * h)
        np.testing.assert_allclose(grad[k], fd, rtol=1e-6)
