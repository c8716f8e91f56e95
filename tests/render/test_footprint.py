"""The footprint-integrated measurement model (render.coverage, render.measurement, render.psf).

Truth is never the model itself:

* coverage: closed cases (square inside / outside, half-plane cuts, a
  triangle's corner), dense point sampling with matplotlib's point-in-polygon
  test, orientation invariance, gradients against float64 central differences;
* footprint radiance: the mean of the centre sampler ``pixel_radiance`` over
  a Fibonacci lattice of 4181 points per pixel (a rank-1 lattice: every row
  and column of the pixel holds one point per 1/4181 of its width, so an
  axis-aligned edge is resolved to 1/4181 and a linear function exactly),
  on the realistic capture scene (0.5 m light 1 m up, a 0.2 m patch of 0.95
  on 0.8, a 0.25 m black plate 0.25 m up) seen by a 40 x 30 px camera whose
  view holds the patch borders, the plate's silhouette and its penumbra.
  Pixels are sorted independently of the model, from a 16 x 16 grid of
  centre samples each: "edge" (the albedo or the visibility changes inside
  the pixel), "kink" (the combinatorial state of the soft shadow changes:
  which light corners a receiver point sees, which plate corners it sees in
  front of the light; E has gradient jumps there) and "smooth" (neither).
* exact mixtures at a straight patch border, through both pixel mappings;
* gaussian_psf against scipy.ndimage and closed forms.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage
from matplotlib.path import Path

from render.camera import look_at, pixel_centers, pixel_to_receiver, receiver_homography
from render.coverage import polygon_signed_area, square_overlap
from render.measurement import (footprint_edges, footprint_geometry, footprint_radiance, footprint_radiance_from,
                                pixel_radiance, shadow_kink_in_footprint)
from render.psf import gaussian_kernel, gaussian_psf, psf_radius_px
from render.raytrace import segment_hits_polygon, split_components, visible
from render.scene import (
    PointLight,
    QuadOccluder,
    Receiver,
    RectLight,
    Scene,
    albedo_at,
    default_receiver,
    quad_vertices,
    rect_vertices,
)

# The capture camera of data_synth's default plan, aimed between the patch and the shadow.
CAMERA_POSITION = (0.0, -2.0, 1.2)  # m
CAMERA_TARGET = (0.2, 0.15, 0.0)  # m
UP = (0.0, 0.0, 1.0)
FOCAL_LENGTH = 0.08  # m
SENSOR_SIZE = (0.036, 0.027)  # m
RESOLUTION = (40, 30)  # px: about 3 cm per pixel on the receiver

LATTICE_INDEX = 19  # F_19 = 4181 reference samples per pixel
EDGE_LATTICE_INDEX = 21  # F_21 = 10946 in edge pixels (the lattice's error at an edge is ~ 1/F)
REFERENCE_CHUNK = 32768  # centre samples per call of the reference (one compiled shape)
CLASS_GRID = 16  # centre samples per axis that sort the pixels
INVALID_CHECK_GRID = 128  # finer, to see the slivers of the invalid footprints
SMOOTH_SAMPLE = 30  # smooth pixels checked against the reference
KINK_STRIDE = 4  # every fourth kink pixel is checked
EDGE_STRIDE = 2  # every other edge pixel is checked

# Bounds, relative to the pixel's truth (smooth) or to the brightest pixel (edge, kink).
# A full-well pixel of 30 000 e- has a shot-noise sigma of 1/sqrt(30000) = 5.8e-3;
# 0.01 of it is 5.8e-5.
SMOOTH_RTOL = 5e-5  # measured 4.3e-5 at order 2 (curved penumbra), 2.7e-5 at order 3
EDGE_ATOL = 2e-4  # measured 4.4e-5 against a 17711-point lattice; the 4181-point one adds ~1e-4
KINK_ATOL = 6e-3  # measured 4.5e-3 at order 2: E's gradient jumps are integrated by the nodes only
FLOAT32_ATOL = 1e-5
# Measured on the pixels the kink mask leaves: 8.0e-5 (checked pixels), 8.9e-5 (pixels next to flagged ones),
# both edge pixels limited by the 4181-point lattice; 1.6e-5 over all 150 of the latter against 28657 points.
UNFLAGGED_ATOL = 2e-4
KINK_FLAGGED_MAX = 0.12  # measured 0.092 of the 1200 pixels (110; the test's classification finds 105)
AT_RISK_SAMPLE = 7  # unflagged pixels next to flagged ones checked against the reference (one chunk)

_footprint = jax.jit(footprint_radiance, static_argnames=("order",))
_centre = jax.jit(pixel_radiance)
_kink = jax.jit(shadow_kink_in_footprint, static_argnames=("samples",))


def _scene(dtype=jnp.float64, occluder_center=(0.3, 0.1, 0.25)) -> Scene:
    a = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    light = RectLight(center=a([0.0, 0.0, 1.0]), normal=a([0.0, 0.0, -1.0]), u_axis=a([1.0, 0.0, 0.0]),
                      size=a([0.5, 0.5]), radiance=a(100.0))
    receiver = Receiver(origin=a([0.0, 0.0, 0.0]), normal=a([0.0, 0.0, 1.0]), u_axis=a([1.0, 0.0, 0.0]),
                        albedo=a(0.8), patch_centers=a([[0.0, 0.0]]), patch_sizes=a([[0.2, 0.2]]),
                        patch_albedos=a([0.95]))
    plate = QuadOccluder(center=a(occluder_center), normal=a([0.0, 0.0, 1.0]), u_axis=a([1.0, 0.0, 0.0]),
                         size=a([0.25, 0.25]))
    return Scene(light=light, receiver=receiver, occluders=(plate,))


def _camera(dtype=jnp.float64):
    return look_at(CAMERA_POSITION, CAMERA_TARGET, UP, FOCAL_LENGTH, SENSOR_SIZE, RESOLUTION, dtype)


def _fibonacci_lattice(index):
    """The shifted Fibonacci lattice of F_index points in the unit square centred at 0."""
    f = [1, 1]
    while len(f) < index:
        f.append(f[-1] + f[-2])
    n, g = f[-1], f[-2]
    i = np.arange(n)
    return (i + 0.5) / n - 0.5, ((i * g) % n + 0.5) / n - 0.5


@jax.jit
def _pixel_state(scene, camera, x, y):
    """Seen albedo (rho * visibility) and an integer code of the soft shadow's combinatorial state."""
    _, points, hits = pixel_to_receiver(camera, scene.receiver, x, y)
    origin = jnp.broadcast_to(camera.position, points.shape)
    seen_albedo = jnp.where(hits & visible(scene.occluders, origin, points), albedo_at(scene.receiver, points), 0.0)
    light_corners = rect_vertices(scene.light)
    bits = [visible(scene.occluders, points, jnp.broadcast_to(v, points.shape)) for v in light_corners]
    for occluder in scene.occluders:
        for v in quad_vertices(occluder):
            beyond = points + 10.0 * (v - points)
            bits.append(segment_hits_polygon(light_corners, split_components(points), split_components(beyond), 1e-9))
    code = sum(b.astype(jnp.int32) << k for k, b in enumerate(bits))
    return seen_albedo, code


@pytest.fixture(scope="module")
def truth():
    """The model, centre sampling and the lattice reference on the capture scene's pixels."""
    scene, camera = _scene(), _camera()
    x, y = (np.asarray(c).ravel() for c in pixel_centers(camera))
    o = (np.arange(CLASS_GRID) + 0.5) / CLASS_GRID - 0.5
    seen, code = _pixel_state(scene, camera, jnp.asarray(x[:, None, None] + o[:, None] + 0 * o),
                              jnp.asarray(y[:, None, None] + 0 * o[:, None] + o))
    seen = np.asarray(seen).reshape(x.size, -1)
    code = np.asarray(code).reshape(x.size, -1)
    edge = seen.min(axis=1) != seen.max(axis=1)
    kink = (code.min(axis=1) != code.max(axis=1)) & ~edge
    smooth = ~edge & ~kink
    model, valid = _footprint(scene, camera, jnp.asarray(x), jnp.asarray(y))
    model = np.asarray(model)
    # Smooth pixels: half spread over the image, half the most curved (where the footprint mean
    # departs most from the centre value, ~ w^2 / 24 times the Laplacian).
    smooth_index = np.flatnonzero(smooth)
    spread = smooth_index[:: max(1, smooth.sum() // (SMOOTH_SAMPLE // 2))][: SMOOTH_SAMPLE // 2]
    padding = REFERENCE_CHUNK - x.size  # the reference's compiled shape, for the centre image too
    centre_image = np.asarray(_centre(scene, camera, jnp.asarray(np.pad(x, (0, padding), mode="edge")),
                                      jnp.asarray(np.pad(y, (0, padding), mode="edge")))[0])[:x.size]
    curvature = np.abs(model - centre_image)
    curved = smooth_index[np.argsort(curvature[smooth_index] / np.maximum(model[smooth_index], 1e-3 * model.max()))]
    curved = [k for k in curved[::-1] if k not in spread][: SMOOTH_SAMPLE // 2]
    chosen = np.concatenate([np.flatnonzero(edge)[::EDGE_STRIDE], np.flatnonzero(kink)[::KINK_STRIDE], spread, curved])
    # All samples (the lattices, then the pixel centres) in chunks of one shape: one compilation.
    coarse, fine = _fibonacci_lattice(LATTICE_INDEX), _fibonacci_lattice(EDGE_LATTICE_INDEX)
    sx, sy, owner = [], [], []
    for k, index in enumerate(chosen):
        ox, oy = fine if edge[index] else coarse
        sx.append(x[index] + ox)
        sy.append(y[index] + oy)
        owner.append(np.full(ox.size, k))
    sx, sy, owner = (np.concatenate(a) for a in (sx, sy, owner))
    sx, sy = np.concatenate([sx, x[chosen]]), np.concatenate([sy, y[chosen]])
    padded = -(-sx.size // REFERENCE_CHUNK) * REFERENCE_CHUNK
    sx, sy = np.pad(sx, (0, padded - sx.size), mode="edge"), np.pad(sy, (0, padded - sy.size), mode="edge")
    samples = np.concatenate([np.asarray(_centre(scene, camera, jnp.asarray(sx[i:i + REFERENCE_CHUNK]),
                                                 jnp.asarray(sy[i:i + REFERENCE_CHUNK]))[0])
                              for i in range(0, padded, REFERENCE_CHUNK)])
    reference = np.bincount(owner, samples[:owner.size]) / np.bincount(owner)
    centre = samples[owner.size:owner.size + chosen.size]
    return dict(x=x, y=y, chosen=chosen, reference=reference, edge=edge[chosen], kink=kink[chosen],
                smooth=smooth[chosen], model=model, valid=np.asarray(valid), centre=centre,
                counts=(int(edge.sum()), int(kink.sum()), int(smooth.sum())), kink_mask=kink)


# ---------------------------------------------------------------- coverage

_overlap = jax.jit(square_overlap)
TRIANGLE = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]])
_ANGLES = np.linspace(0.3, 5.9, 6)  # rad
HEXAGON = np.stack([1.3 * np.cos(_ANGLES) + 0.2, 1.1 * np.sin(_ANGLES) - 0.1], axis=-1)  # convex, ccw


def test_square_overlap_closed_cases():
    big = np.array([[-10.0, -10.0], [10.0, -10.0], [10.0, 10.0], [-10.0, 10.0]])
    centers = jnp.array([[0.3, -0.2], [30.0, 0.0], [10.0, 2.0], [-3.0, 10.25]])
    area, centroid = _overlap(jnp.asarray(big), centers, 0.5)
    # Inside; outside; cut in half by x = 10; a quarter-height strip y in [9.75, 10].
    np.testing.assert_allclose(area, [1.0, 0.0, 0.5, 0.25], atol=1e-14)
    np.testing.assert_allclose(centroid, [[0.3, -0.2], [30.0, 0.0], [9.75, 2.0], [-3.0, 9.875]], atol=1e-14)
    # The triangle's right-angle corner and its hypotenuse x + y = 4 through a square's centre.
    area, centroid = _overlap(jnp.asarray(TRIANGLE), jnp.array([[0.0, 0.0], [2.0, 2.0]]), 0.5)
    np.testing.assert_allclose(area, [0.25, 0.5], atol=1e-14)
    np.testing.assert_allclose(centroid[0], [0.25, 0.25], atol=1e-14)
    np.testing.assert_allclose(centroid[1], [2.0 - 1.0 / 6.0, 2.0 - 1.0 / 6.0], atol=1e-14)


def test_square_overlap_matches_dense_sampling_and_ignores_orientation():
    centers = np.array([[0.7, -0.4], [0.0, 0.0], [1.3, 0.9], [-1.0, 0.2]])
    half_width = np.array([0.6, 2.0, 0.3, 0.45])
    area, centroid = _overlap(jnp.asarray(HEXAGON), jnp.asarray(centers), jnp.asarray(half_width))
    reverse = _overlap(jnp.asarray(HEXAGON[::-1]), jnp.asarray(centers), jnp.asarray(half_width))
    np.testing.assert_allclose(reverse[0], area, atol=1e-14)
    np.testing.assert_allclose(reverse[1], centroid, atol=1e-14)
    n = 1000
    g = (np.arange(n) + 0.5) / n - 0.5
    inside_path = Path(HEXAGON)
    for k in range(len(centers)):
        side = 2 * half_width[k]
        px, py = np.meshgrid(centers[k, 0] + side * g, centers[k, 1] + side * g)
        points = np.stack([px.ravel(), py.ravel()], axis=-1)
        inside = inside_path.contains_points(points)
        # Midpoint sampling of an indicator: errors of order (perimeter / n) * (side / n).
        assert float(area[k]) == pytest.approx(inside.mean() * side**2, abs=4 * side**2 / n)
        if inside.any():
            np.testing.assert_allclose(centroid[k], points[inside].mean(axis=0), atol=4 * side / n)


def test_square_overlap_gradient_matches_central_differences():
    center = jnp.array([0.9, 0.6])
    def objective(vertices, half_width):
        area, centroid = square_overlap(vertices, center, half_width)
        return area + 0.7 * centroid[0] - 0.3 * centroid[1]
    grad_v, grad_h = jax.jit(jax.grad(objective, argnums=(0, 1)))(jnp.asarray(HEXAGON), 0.4)
    objective = jax.jit(objective)
    step = 1e-6
    fd = np.zeros_like(HEXAGON)
    for index in np.ndindex(HEXAGON.shape):
        plus, minus = HEXAGON.copy(), HEXAGON.copy()
        plus[index] += step
        minus[index] -= step
        fd[index] = (objective(jnp.asarray(plus), 0.4) - objective(jnp.asarray(minus), 0.4)) / (2 * step)
    np.testing.assert_allclose(grad_v, fd, atol=1e-8)
    fd_h = (objective(jnp.asarray(HEXAGON), 0.4 + step) - objective(jnp.asarray(HEXAGON), 0.4 - step)) / (2 * step)
    assert float(grad_h) == pytest.approx(float(fd_h), abs=1e-8)
    # An empty overlap has a finite (zero) gradient.
    far = jax.grad(lambda v: square_overlap(v, jnp.array([40.0, 0.0]), 0.5)[0] + square_overlap(
        v, jnp.array([40.0, 0.0]), 0.5)[1].sum())(jnp.asarray(HEXAGON))
    assert np.all(np.asarray(far) == 0.0)


def test_square_overlap_float32_and_signed_area():
    area, centroid = _overlap(jnp.asarray(TRIANGLE, jnp.float32), jnp.array([[0.0, 0.0], [2.0, 2.0]], jnp.float32),
                              jnp.float32(0.5))
    assert area.dtype == centroid.dtype == jnp.float32
    np.testing.assert_allclose(area, [0.25, 0.5], atol=1e-6)
    assert float(polygon_signed_area(TRIANGLE)) == 8.0 and float(polygon_signed_area(TRIANGLE[::-1])) == -8.0


# ---------------------------------------------------------------- footprint radiance, capture scene


def test_pixel_classes_and_invalid_fraction(truth):
    edge, kink, smooth = truth["counts"]
    assert edge >= 30 and kink >= 30 and smooth >= 600  # borders, silhouette and penumbra are all in view
    invalid_fraction = 1.0 - truth["valid"].mean()
    assert invalid_fraction == 0.0  # nothing in this view overlaps a patch border and a silhouette


def test_smooth_pixels_match_supersampling(truth):
    chosen, reference = truth["chosen"], truth["reference"]
    model = truth["model"][chosen]
    smooth = truth["smooth"]
    floor = 0.01 * reference.max()  # the umbra's pixels are exactly 0 in both
    error = np.abs(model - reference)[smooth] / np.maximum(reference[smooth], floor)
    assert error.max() < SMOOTH_RTOL
    assert np.all(truth["valid"][chosen])
    # Centre sampling misses the h^2 / 24 Laplacian term by far more.
    centre_error = np.abs(truth["centre"] - reference)[smooth] / np.maximum(reference[smooth], floor)
    assert centre_error.max() > 20 * SMOOTH_RTOL


def test_edge_pixels_are_exact_mixtures_where_centre_sampling_fails(truth):
    chosen, reference = truth["chosen"], truth["reference"]
    edge = truth["edge"]
    scale = reference.max()
    error = np.abs(truth["model"][chosen] - reference)[edge] / scale
    centre_error = np.abs(truth["centre"] - reference)[edge] / scale
    assert error.max() < EDGE_ATOL
    assert np.median(centre_error) > 50 * EDGE_ATOL


def test_footprint_edges_flag_the_pixels_that_centre_samples_find_mixed(truth):
    """footprint_edges (exact coverage of the patch and the plate's silhouette) against the
    independent 16 x 16 grid of centre samples per pixel of the fixture: every pixel whose samples
    see two albedos or the plate and the receiver is flagged; a flagged pixel the samples find
    uniform is one whose edge cuts off less than the samples resolve (a corner clip)."""
    scene, camera = _scene(), _camera()
    x, y = truth["x"], truth["y"]
    o = (np.arange(CLASS_GRID) + 0.5) / CLASS_GRID - 0.5
    seen, _ = _pixel_state(scene, camera, jnp.asarray(x[:, None, None] + o[:, None] + 0 * o),
                           jnp.asarray(y[:, None, None] + 0 * o[:, None] + o))
    seen = np.asarray(seen).reshape(x.size, -1)
    mixed = seen.min(axis=1) != seen.max(axis=1)
    flagged = np.asarray(jax.jit(footprint_edges)(scene, camera, jnp.asarray(x), jnp.asarray(y), 1.0))
    assert mixed.sum() > 20 and np.all(flagged[mixed])
    assert np.count_nonzero(flagged & ~mixed) <= 0.2 * mixed.sum()
    without = dataclasses.replace(scene, occluders=(),
                                  receiver=dataclasses.replace(scene.receiver, patch_albedos=jnp.zeros(0),
                                                               patch_centers=jnp.zeros((0, 2)),
                                                               patch_sizes=jnp.zeros((0, 2))))
    assert not np.any(np.asarray(footprint_edges(without, camera, jnp.asarray(x), jnp.asarray(y), 1.0)))


def test_kink_pixels_known_limitation(truth):
    """E's gradient jumps (penumbra and umbra borders of parallel light and plate edges) are
    integrated by the Gauss-Legendre nodes: the error is O(jump * w^2 / order^2), larger than
    elsewhere, yet several times below centre sampling's."""
    chosen, reference = truth["chosen"], truth["reference"]
    kink = truth["kink"]
    scale = reference.max()
    error = np.abs(truth["model"][chosen] - reference)[kink] / scale
    centre_error = np.abs(truth["centre"] - reference)[kink] / scale
    assert error.max() < KINK_ATOL
    assert centre_error.max() > 3 * error.max()


def test_kink_mask_flags_every_kink_pixel(truth):
    """Recall 1 against the test's own classification (16 x 16 centre samples), few pixels flagged;
    the homography mapping and float32 give the same mask."""
    scene, camera = _scene(), _camera()
    x, y = jnp.asarray(truth["x"]), jnp.asarray(truth["y"])
    flagged = np.asarray(_kink(scene, camera, x, y))
    assert flagged.shape == truth["x"].shape and flagged.dtype == bool
    assert np.all(flagged[truth["kink_mask"]])
    assert flagged.mean() < KINK_FLAGGED_MAX
    pixel_from_receiver = receiver_homography(camera, scene.receiver)
    by_homography = _kink(scene, None, x, y, receiver_from_pixel=jnp.linalg.inv(pixel_from_receiver))
    np.testing.assert_array_equal(np.asarray(by_homography), flagged)
    single = _kink(_scene(jnp.float32), _camera(jnp.float32), x.astype(jnp.float32), y.astype(jnp.float32))
    np.testing.assert_array_equal(np.asarray(single), flagged)


def test_unflagged_pixels_match_supersampling(truth):
    """Leaving out the flagged footprints removes the kink error: the checked pixels that are not
    flagged, and unflagged pixels next to flagged ones (the most at risk), meet the edge bound."""
    scene, camera = _scene(), _camera()
    x, y = truth["x"], truth["y"]
    flagged = np.asarray(_kink(scene, camera, jnp.asarray(x), jnp.asarray(y)))
    chosen, reference = truth["chosen"], truth["reference"]
    scale = reference.max()
    keep = truth["valid"][chosen] & ~flagged[chosen]
    assert keep.sum() >= 50 and np.all(flagged[chosen][truth["kink"]])
    assert np.abs(truth["model"][chosen] - reference)[keep].max() < UNFLAGGED_ATOL * scale
    # Unflagged pixels with a flagged 8-neighbour, spread along the shadow's borders.
    ny, nx = RESOLUTION[1], RESOLUTION[0]
    grid = np.zeros((ny + 2, nx + 2), bool)
    grid[np.round(y).astype(int) + 1, np.round(x).astype(int) + 1] = flagged
    near = np.zeros_like(grid)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            near |= np.roll(np.roll(grid, dy, axis=0), dx, axis=1)
    near = near[np.round(y).astype(int) + 1, np.round(x).astype(int) + 1] & ~flagged
    at_risk = np.flatnonzero(near)
    at_risk = at_risk[np.linspace(0, at_risk.size - 1, AT_RISK_SAMPLE).astype(int)]
    ox, oy = _fibonacci_lattice(LATTICE_INDEX)
    sx = np.pad((x[at_risk, None] + ox).ravel(), (0, REFERENCE_CHUNK - at_risk.size * ox.size), mode="edge")
    sy = np.pad((y[at_risk, None] + oy).ravel(), (0, REFERENCE_CHUNK - at_risk.size * oy.size), mode="edge")
    samples = np.asarray(_centre(scene, camera, jnp.asarray(sx), jnp.asarray(sy))[0])
    lattice_mean = samples[:at_risk.size * ox.size].reshape(at_risk.size, -1).mean(axis=1)
    assert np.all(truth["valid"][at_risk])
    assert np.abs(truth["model"][at_risk] - lattice_mean).max() < UNFLAGGED_ATOL * scale


def test_kink_mask_without_reachable_occluders(truth):
    scene, camera = _scene(), _camera()
    x, y = jnp.asarray(truth["x"]), jnp.asarray(truth["y"])
    assert not np.any(np.asarray(_kink(dataclasses.replace(scene, occluders=()), camera, x, y)))
    # Above the (downward-facing) light: it casts no shadow, and no event line reaches the receiver.
    behind = _scene(occluder_center=(0.3, 0.1, 1.5))
    assert not np.any(np.asarray(_kink(behind, camera, x, y)))
    # Far to the side: its shadow lies outside the view.
    aside = _scene(occluder_center=(3.0, 0.1, 0.25))
    assert not np.any(np.asarray(_kink(aside, camera, x, y)))


def test_kink_mask_point_light_flags_the_hard_shadow_border(truth):
    scene = dataclasses.replace(_scene(), light=PointLight(position=jnp.array([0.0, 0.0, 1.0]),
                                                           intensity=jnp.asarray(10.0)))
    camera = _camera()
    x, y = truth["x"], truth["y"]
    flagged = np.asarray(_kink(scene, camera, jnp.asarray(x), jnp.asarray(y)))
    o = (np.arange(CLASS_GRID) + 0.5) / CLASS_GRID - 0.5
    _, points, _ = pixel_to_receiver(camera, scene.receiver, jnp.asarray(x[:, None, None] + o[:, None] + 0 * o),
                                     jnp.asarray(y[:, None, None] + 0 * o[:, None] + o))
    lit = np.asarray(visible(scene.occluders, points, jnp.broadcast_to(scene.light.position, points.shape)))
    border = lit.reshape(x.size, -1).min(axis=1) != lit.reshape(x.size, -1).max(axis=1)
    assert border.sum() >= 20 and np.all(flagged[border]) and flagged.mean() < 2 * border.mean()


def test_kink_mask_raises_on_bad_arguments():
    with pytest.raises(ValueError, match="samples must be an int >= 2"):
        shadow_kink_in_footprint(_scene(), _camera(), 1.0, 1.0, samples=1)
    with pytest.raises(ValueError, match="give a camera or receiver_from_pixel"):
        shadow_kink_in_footprint(_scene(), None, 1.0, 1.0)


def test_float32_agrees_with_float64(truth):
    scene, camera = _scene(jnp.float32), _camera(jnp.float32)
    x, y = (jnp.asarray(truth[k], jnp.float32) for k in ("x", "y"))
    model, valid = _footprint(scene, camera, x, y)
    assert model.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(valid), truth["valid"])
    np.testing.assert_allclose(np.asarray(model), truth["model"], rtol=0, atol=FLOAT32_ATOL * truth["model"].max())


def test_silhouette_over_patch_border_is_marked_invalid(truth):
    """The plate moved so that its silhouette crosses the patch's border: only footprints that hold
    both a partial silhouette and a partial patch are invalid, and they get the finite node average."""
    scene = _scene(occluder_center=(-0.05, -0.45, 0.25))
    camera = _camera()
    x, y = jnp.asarray(truth["x"]), jnp.asarray(truth["y"])
    model, valid = _footprint(scene, camera, x, y)
    invalid = ~np.asarray(valid)
    assert 0 < invalid.sum() <= 10 and np.all(np.isfinite(np.asarray(model)))
    o = (np.arange(INVALID_CHECK_GRID) + 0.5) / INVALID_CHECK_GRID - 0.5
    xs, ys = truth["x"][invalid], truth["y"][invalid]
    _, points, _ = pixel_to_receiver(camera, scene.receiver, jnp.asarray(xs[:, None, None] + o[:, None] + 0 * o),
                                     jnp.asarray(ys[:, None, None] + 0 * o[:, None] + o))
    hidden = ~np.asarray(visible(scene.occluders, jnp.broadcast_to(camera.position, points.shape), points))
    rho = np.asarray(albedo_at(scene.receiver, points))
    for k in range(invalid.sum()):
        assert 0 < hidden[k].mean() < 1 and rho[k].min() != rho[k].max()


def test_gradients_match_central_differences(truth):
    """Derivatives of a weighted sum over edge, kink and smooth pixels against float64
    central differences, for the light's radiance and size, the albedos and the plate's centre."""
    scene, camera = _scene(), _camera()
    x, y = jnp.asarray(truth["x"]), jnp.asarray(truth["y"])
    chosen = truth["chosen"]
    weights = np.zeros(x.size)
    spread = lambda a, n: a[np.linspace(0, a.size - 1, n).astype(int)]  # noqa: E731
    picks = np.concatenate([spread(chosen[truth["edge"]], 8), spread(chosen[truth["kink"]], 4),
                            spread(chosen[truth["smooth"]], 4)])
    weights[picks] = np.linspace(1.0, 2.0, picks.size)
    weights = jnp.asarray(weights)

    def objective(s):
        return jnp.sum(weights * _footprint(s, camera, x, y)[0])

    # Forward mode, as the fitter's jacfwd: one compiled JVP, one tangent per parameter.
    derivative = jax.jit(lambda s, tangent: jax.jvp(objective, (s,), (tangent,))[1])
    zero = jax.tree_util.tree_map(jnp.zeros_like, scene)
    cases = {
        "light.radiance": (lambda s, d: dataclasses.replace(s, light=dataclasses.replace(
            s.light, radiance=s.light.radiance + d)), 1e-3),
        "light.size[0]": (lambda s, d: dataclasses.replace(s, light=dataclasses.replace(
            s.light, size=s.light.size.at[0].add(d))), 1e-6),
        "receiver.albedo": (lambda s, d: dataclasses.replace(s, receiver=dataclasses.replace(
            s.receiver, albedo=s.receiver.albedo + d)), 1e-6),
        "receiver.patch_albedos[0]": (lambda s, d: dataclasses.replace(s, receiver=dataclasses.replace(
            s.receiver, patch_albedos=s.receiver.patch_albedos.at[0].add(d))), 1e-6),
        "receiver.patch_centers[0, 1]": (lambda s, d: dataclasses.replace(s, receiver=dataclasses.replace(
            s.receiver, patch_centers=s.receiver.patch_centers.at[0, 1].add(d))), 1e-7),
        "occluder.center[0]": (lambda s, d: dataclasses.replace(s, occluders=(dataclasses.replace(
            s.occluders[0], center=s.occluders[0].center.at[0].add(d)),)), 1e-7),
        "occluder.center[2]": (lambda s, d: dataclasses.replace(s, occluders=(dataclasses.replace(
            s.occluders[0], center=s.occluders[0].center.at[2].add(d)),)), 1e-7),
    }
    for name, (shift, step) in cases.items():
        fd = (float(objective(shift(scene, step))) - float(objective(shift(scene, -step)))) / (2 * step)
        ad = float(derivative(scene, shift(zero, 1.0)))
        assert ad == pytest.approx(fd, rel=1e-5, abs=1e-6), name
        assert fd != 0.0, name


# ---------------------------------------------------------------- straight edges, both pixel mappings

WIDE_LIGHT_SIZE = 200.0  # m: a light so large that E varies by < 1e-12 relative across a pixel
PIXEL_PITCH = 0.01  # m per px of the fiducial mapping


def test_geometry_depends_on_neither_the_light_nor_the_albedos():
    """footprint_geometry, which a fit computes once per pose, is the same for another light (size,
    position, radiance) and other albedos, and footprint_radiance_from it then gives that scene's
    footprint_radiance, in penumbra, at patch borders and at silhouettes alike (the plate placed so
    that its silhouette crosses the patch's border: valid and invalid footprints both occur)."""
    scene, camera = _scene(occluder_center=(-0.05, -0.45, 0.25)), _camera()
    x, y = (jnp.asarray(np.asarray(c).ravel()) for c in pixel_centers(camera))
    other = dataclasses.replace(
        scene, light=dataclasses.replace(scene.light, size=jnp.asarray([0.3, 0.7]), radiance=jnp.asarray(40.0),
                                         center=jnp.asarray([0.05, -0.1, 1.2])),
        receiver=dataclasses.replace(scene.receiver, albedo=jnp.asarray(0.35), patch_albedos=jnp.asarray([0.6])))
    geometry = jax.jit(footprint_geometry)(scene, camera, x, y)
    for name, a, b in zip(geometry._fields, geometry, jax.jit(footprint_geometry)(other, camera, x, y)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
    expected, valid = _footprint(other, camera, x, y)
    np.testing.assert_array_equal(np.asarray(geometry.valid), np.asarray(valid))
    assert 0 < np.count_nonzero(~np.asarray(valid)) < valid.size  # both branches are exercised
    from_geometry = jax.jit(footprint_radiance_from)(geometry, other)
    np.testing.assert_allclose(np.asarray(from_geometry), np.asarray(expected), rtol=0,
                               atol=1e-14 * float(jnp.max(expected)))
    # and it is linear in the albedos: the receiver's and the patch's parts add up
    parts = [jax.jit(footprint_radiance_from)(geometry, dataclasses.replace(other, receiver=dataclasses.replace(
        other.receiver, albedo=jnp.asarray(rho), patch_albedos=jnp.asarray([patch])))) for rho, patch in
        ((0.35, 0.0), (0.0, 0.6))]
    np.testing.assert_allclose(np.asarray(parts[0] + parts[1]), np.asarray(expected), rtol=0,
                               atol=1e-14 * float(jnp.max(expected)))


def _flat_scene(patch_s_min, patch_albedo=0.3, albedo=0.9):
    """A 200 m light 1 m above a receiver with one patch whose left border is at s = patch_s_min [m]."""
    light = RectLight(center=jnp.array([0.0, 0.0, 1.0]), normal=jnp.array([0.0, 0.0, -1.0]),
                      u_axis=jnp.array([1.0, 0.0, 0.0]), size=jnp.array([WIDE_LIGHT_SIZE, WIDE_LIGHT_SIZE]),
                      radiance=jnp.asarray(10.0))
    receiver = dataclasses.replace(default_receiver(albedo=albedo),
                                   patch_centers=jnp.array([[patch_s_min + 0.5, 0.0]]),
                                   patch_sizes=jnp.array([[1.0, 1.0]]), patch_albedos=jnp.array([patch_albedo]))
    return Scene(light=light, receiver=receiver)


def test_straight_border_gives_the_exact_mixture_with_fiducial_mapping():
    # Pixel (x, y) -> receiver (s, t) = (PIXEL_PITCH (x - 20), PIXEL_PITCH (y - 15)).
    h = jnp.array([[PIXEL_PITCH, 0.0, -20 * PIXEL_PITCH], [0.0, PIXEL_PITCH, -15 * PIXEL_PITCH], [0.0, 0.0, 1.0]])
    fraction = np.array([0.0, 0.1, 0.37, 0.5, 0.93, 1.0])  # of the pixel right of the border
    x = 19.5 + fraction  # pixel centres; the border is at x = 20 (s = 0)
    radiance, valid = _footprint(_flat_scene(0.0), None, jnp.asarray(x), jnp.zeros_like(jnp.asarray(x)) + 15.0,
                                 receiver_from_pixel=h)
    e = 10.0 * np.pi  # a 200 m light: E = pi L to within 1e-4
    expected = (fraction * 0.3 + (1 - fraction) * 0.9) * e / np.pi
    assert np.all(np.asarray(valid))
    np.testing.assert_allclose(radiance / radiance[0] * expected[0], expected, rtol=1e-12)
    # A 2 x 2 binned footprint centred on the border holds half of each.
    binned, _ = _footprint(_flat_scene(0.0), None, jnp.array([20.0]), jnp.array([15.0]), width_px=2.0,
                           receiver_from_pixel=h)
    assert float(binned[0] / radiance[0]) == pytest.approx(0.6 / 0.9, rel=1e-12)


def test_straight_border_gives_the_exact_mixture_looking_down():
    # Straight down from 2 m: pixels map affinely onto the receiver, 36 mm / 40 px / 0.05 m * 2 m per px.
    camera = look_at((0.0, 0.0, 2.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 0.05, (0.036, 0.027), (40, 30))
    pitch = 0.036 / 40 / 0.05 * 2.0  # m per px
    fraction = 0.37
    # Border s_min at the image x of pixel 20's left edge plus (1 - fraction): pixel 20 holds `fraction` of patch.
    s_min = (20 + 0.5 - fraction - 19.5) * pitch
    radiance, valid = _footprint(_flat_scene(s_min), camera, jnp.array([20.0, 25.0, 10.0]), jnp.array([14.5] * 3))
    assert np.all(np.asarray(valid))
    # Pixel 25 is all patch, pixel 10 all background; E is uniform to 1e-9 over these pixels.
    mixture = fraction * radiance[1] + (1 - fraction) * radiance[2]
    assert float(radiance[0]) == pytest.approx(float(mixture), rel=1e-8)


def test_footprint_raises_on_bad_arguments():
    with pytest.raises(ValueError, match="order must be an int >= 1"):
        footprint_radiance(_flat_scene(0.0), _camera(), 1.0, 1.0, order=0)
    with pytest.raises(ValueError, match="give a camera or receiver_from_pixel"):
        footprint_radiance(_flat_scene(0.0), None, 1.0, 1.0)


# ---------------------------------------------------------------- gaussian PSF


def test_psf_radius():
    assert [psf_radius_px(s) for s in (0.0, 0.25, 0.7, 1.0, 2.6)] == [0, 1, 3, 4, 11]
    with pytest.raises(ValueError, match="sigma_px must be a finite value >= 0 px"):
        psf_radius_px(-1.0)


def test_gaussian_psf_delta_ramp_identity_and_scipy():
    sigma = 1.3
    r = psf_radius_px(sigma)
    delta = np.zeros((2 * r + 1 + 2 * r, 2 * r + 1 + 2 * r))
    delta[2 * r, 2 * r] = 1.0
    blurred = np.asarray(gaussian_psf(delta, sigma, r))
    taps = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    np.testing.assert_allclose(blurred, np.outer(taps, taps) / taps.sum() ** 2, atol=1e-15)
    assert blurred.sum() == pytest.approx(1.0, abs=1e-14)
    yy, xx = np.mgrid[0:40, 0:50]
    ramp = 0.3 * xx - 0.7 * yy + 2.0
    np.testing.assert_allclose(gaussian_psf(ramp, sigma, r), ramp[r:-r, r:-r], atol=1e-12)
    np.testing.assert_array_equal(gaussian_psf(ramp, 0.0, r), ramp[r:-r, r:-r])
    image = np.random.default_rng(3).uniform(size=(2, 30, 36))
    ours = np.asarray(gaussian_psf(image, sigma, r))
    scipy_result = np.stack([scipy.ndimage.gaussian_filter(im, sigma, radius=r, mode="constant") for im in image])
    np.testing.assert_allclose(ours, scipy_result[:, r:-r, r:-r], atol=1e-12)
    with pytest.raises(ValueError, match="too small for a margin"):
        gaussian_psf(np.zeros((4, 4)), 1.0, 2)


def test_gaussian_psf_gradient_in_sigma_and_float32():
    image = jnp.asarray(np.random.default_rng(4).uniform(size=(20, 20)))
    f = jax.jit(lambda s: jnp.sum(gaussian_psf(image, s, 5) ** 2))
    step = 1e-6
    fd = (f(1.1 + step) - f(1.1 - step)) / (2 * step)
    grad = jax.jit(jax.grad(f))
    assert float(grad(1.1)) == pytest.approx(float(fd), rel=1e-7)
    assert np.isfinite(float(grad(0.0)))
    assert gaussian_psf(image.astype(jnp.float32), jnp.float32(1.0), 4).dtype == jnp.float32
    assert float(jnp.sum(gaussian_kernel(0.8, 4))) == pytest.approx(1.0, abs=1e-15)
