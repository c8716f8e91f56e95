"""Monte Carlo irradiance (render.montecarlo) and shadow rays (render.raytrace)
against independent truth.

* Unoccluded scenes: every method's mean over N_SEEDS keys lies within
  SE_BOUND standard errors of the closed form (the standard error estimated
  from the spread over the keys).
* Occluded truth: occluders 1e-9 m in front of a rectangle light, parallel
  to it, cover part of it (one along an axis-aligned edge, one along an edge
  rotated about the light's normal, which flatters no sampler); the truth is
  the closed-form irradiance of the uncovered convex polygon (relative error
  ~1e-9 from the offset). Unbiasedness as above; RMS error against N with
  log-log slopes ~-1/2 for i.i.d. sampling and <= -0.65 for stratified and
  Sobol (the integrand is discontinuous: ~-3/4 expected).
* Shadow rays: degenerate geometry (grazing, edges, vertices, end points on
  occluders, axis-parallel directions) and random segments against
  brute-force references in numpy.
* Hard visibility has an exactly zero gradient with respect to occluder
  position, while the true derivative is not zero.

The closed forms are the mpmath references of ``tests/render/reference.py``
(edge formula for polygons, semi-analytic integral for disks), the values
``render.irradiance`` is held to 1e-12 against in the other test files; they
are used here because compiling ``render.irradiance`` costs 1-4 s per light
type and this file must stay fast. Estimates over keys come from a Python
loop over one compiled estimator (vmapping over typed keys compiles slower).
Seeds are fixed, so every test is deterministic.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render
from render import montecarlo, raytrace
from render.scene import (BoxOccluder, PolygonLight, PolygonOccluder, QuadOccluder, Scene, box_from_corners,
                          quad_vertices)
from tests.render import reference as ref

N_SEEDS = 64
SE_BOUND = 4.0  # standard errors
LIGHT_PLANE_OFFSET = 1e-9  # m, occluders in front of the light
RADIANCE = 3.0  # W/(m^2 sr)
DOWN = (0.0, 0.0, -1.0)
UP = (0.0, 0.0, 1.0)
X_AXIS = (1.0, 0.0, 0.0)
Y_AXIS = (0.0, 1.0, 0.0)
F64 = jnp.float64
AREA_METHODS = ("uniform", "stratified", "sobol")


def _keys(seed: int, n: int = N_SEEDS):
    return jax.random.split(jax.random.key(seed), n)


def _over_keys(scene, points, keys, method, n_samples):
    """irradiance_mc for each key, shape (len(keys),) + points.shape[:-1]."""
    return np.stack([np.asarray(montecarlo.irradiance_mc(scene, points, method, n_samples, key)) for key in keys])


def _truth(scene, points):
    """The mp closed form (see the module docstring) as float64, shape (P,)."""
    return np.array([float(e) for e in ref.reference_irradiance(scene, np.asarray(points))])


def _check_unbiased(estimates, truth, label):
    """|mean - truth| <= SE_BOUND * SE at every point, SE from the spread over keys."""
    estimates = np.asarray(estimates)
    truth = np.asarray(truth)
    mean = estimates.mean(axis=0)
    se = estimates.std(axis=0, ddof=1) / math.sqrt(estimates.shape[0])
    bound = SE_BOUND * se + 1e-12 * np.abs(truth).max()
    bad = np.abs(mean - truth) > bound
    assert not bad.any(), (f"{label}: mean {mean[bad]} vs truth {truth[bad]}, "
                           f"{(np.abs(mean - truth) / np.maximum(se, 1e-300))[bad]} standard errors")


# ---------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------


def _pentagon(center, normal, radius):
    """Regular pentagon counter-clockwise about ``normal``, (5, 3)."""
    normal = np.asarray(normal, float)
    e1 = np.cross(normal, [0.0, 1.0, 0.0] if abs(normal[1]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    angles = 2 * np.pi * np.arange(5) / 5 + 0.3
    return np.asarray(center) + radius * (np.cos(angles)[:, None] * e1 + np.sin(angles)[:, None] * e2)


def _unoccluded_scenes():
    receiver = ref.make_receiver(F64)
    floor = np.array([[0.0, 0.0, 0.0], [0.35, -0.2, 0.0], [-0.6, 0.4, 0.0], [1.5, 0.8, 0.0], [0.1, 0.05, 0.0]])
    # Lights crossing the receiver plane: part of each lies below the
    # horizon of the points in front of it; the last point is behind it.
    straddling_points = np.array([[0.0, 0.05, 0.0], [0.0, 0.3, 0.0], [0.2, 0.6, 0.0], [-0.3, 1.0, 0.0],
                                  [0.1, -0.5, 0.0]])
    tilt = ref.tilted(DOWN, X_AXIS, 70.0)  # faces +y, a little down
    return {
        "rect": (ref.make_rect(F64, (0.1, -0.05, 1.0), DOWN, X_AXIS, (0.6, 0.4), RADIANCE), floor),
        "tilted-rect-straddling": (ref.make_rect(F64, (0.0, 0.0, 0.15), tilt, X_AXIS, (0.5, 0.6), RADIANCE),
                                   straddling_points),
        "disk": (ref.make_disk(F64, (0.1, 0.0, 0.8), ref.tilted(DOWN, X_AXIS, 30.0), 0.3, RADIANCE), floor),
        "disk-straddling": (ref.make_disk(F64, (0.0, 0.0, 0.1), tilt, 0.3, RADIANCE), straddling_points),
        "polygon": (ref.make_polygon(F64, _pentagon((0.0, 0.1, 0.9), ref.tilted(DOWN, Y_AXIS, 25.0), 0.35),
                                     RADIANCE), floor),
    }, receiver


UNOCCLUDED_CASES = [(name, method) for name in ("rect", "tilted-rect-straddling", "disk", "disk-straddling", "polygon")
                    for method in AREA_METHODS + (("solid-angle",) if "rect" in name else ())]


def _clip(polygon, normal, offset):
    """Sutherland-Hodgman: the part of a 2D convex polygon with normal . p <= offset."""
    out = []
    n = len(polygon)
    for k in range(n):
        a, b = polygon[k], polygon[(k + 1) % n]
        da, db = normal @ a - offset, normal @ b - offset
        if da <= 0:
            out.append(a)
        if (da < 0 < db) or (db < 0 < da):
            out.append(a + (b - a) * (da / (da - db)))
    return np.array(out)


class LightPlaneCase:
    """A 1 m x 0.8 m light at z = 1 m facing down, partly covered by occluders
    1e-9 m below it: a quad over x >= EDGE_X (axis-aligned edge) and a polygon
    below a line through LINE_POINT at LINE_ANGLE_DEG to the x axis."""

    EDGE_X = 0.3  # m
    LINE_POINT = np.array([0.0, -0.15])  # m
    LINE_ANGLE_DEG = 20.0
    SIZE = (1.0, 0.8)  # m
    HEIGHT = 1.0  # m
    POINTS = np.array([[0.0, 0.0, 0.0], [0.3, -0.1, 0.0], [-0.4, 0.3, 0.0], [0.6, 0.5, 0.0], [-0.2, -0.6, 0.0]])

    def __init__(self, edge_shift=0.0, with_polygon=True):
        z = self.HEIGHT - LIGHT_PLANE_OFFSET
        self.light = ref.make_rect(F64, (0.0, 0.0, self.HEIGHT), DOWN, X_AXIS, self.SIZE, RADIANCE)
        edge = self.EDGE_X + edge_shift
        quad = QuadOccluder(center=jnp.array([edge + 1.0, 0.0, z]), normal=jnp.array(UP), u_axis=jnp.array(X_AXIS),
                            size=jnp.array([2.0, 3.0]))
        direction = np.array([math.cos(math.radians(self.LINE_ANGLE_DEG)), math.sin(math.radians(self.LINE_ANGLE_DEG))])
        outward = np.array([-direction[1], direction[0]])  # the uncovered side
        p0 = self.LINE_POINT
        corners = np.array([p0 - 3 * direction, p0 + 3 * direction, p0 + 3 * direction - 3 * outward,
                            p0 - 3 * direction - 3 * outward])
        polygon = PolygonOccluder(vertices=jnp.asarray(np.column_stack([corners, np.full(4, z)])))
        self.occluders = (quad, polygon) if with_polygon else (quad,)
        # The uncovered part of the light, clipped in 2D, lifted to z = 1 m and
        # ordered counter-clockwise about the emitting normal -z.
        w, h = self.SIZE
        rect = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
        uncovered = _clip(rect, np.array([1.0, 0.0]), edge)
        if with_polygon:
            uncovered = _clip(uncovered, -outward, -outward @ p0)
        self.uncovered = np.column_stack([uncovered, np.full(len(uncovered), self.HEIGHT)])[::-1]
        self.receiver = ref.make_receiver(F64)

    def scene(self):
        return Scene(self.light, self.receiver, self.occluders)

    def truth(self):
        light = PolygonLight(vertices=jnp.asarray(self.uncovered), radiance=jnp.asarray(RADIANCE))
        return _truth(Scene(light, self.receiver), self.POINTS)


# ---------------------------------------------------------------------------
# Unbiasedness
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("name, method", UNOCCLUDED_CASES, ids=[f"{n}-{m}" for n, m in UNOCCLUDED_CASES])
def test_unoccluded_mean_matches_closed_form(name, method):
    scenes, receiver = _unoccluded_scenes()
    light, points = scenes[name]
    scene = Scene(light, receiver)
    truth = _truth(scene, points)
    estimates = _over_keys(scene, jnp.asarray(points), _keys(1), method, 64)
    assert estimates.dtype == F64
    assert np.all(np.isfinite(estimates))
    _check_unbiased(estimates, truth, f"{name}/{method}")


def test_straddling_scenes_straddle():
    """The 'straddling' lights really cross the receiver plane (and the last
    point really is behind the light, with E = 0)."""
    scenes, receiver = _unoccluded_scenes()
    light, points = scenes["tilted-rect-straddling"]
    corners = np.asarray(render.rect_vertices(light))
    assert corners[:, 2].min() < 0 < corners[:, 2].max()
    truth = _truth(Scene(light, receiver), points)
    assert truth[-1] == 0 and np.all(truth[:-1] > 0)


def test_light_plane_truth_is_consistent():
    """The clipped polygon is what the occluders leave: its area is the
    light's minus the covered parts (computed independently by sampling)."""
    case = LightPlaneCase()
    poly = case.uncovered[:, :2]
    area = 0.5 * abs(np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1]))
    rng = np.random.default_rng(0)
    w, h = case.SIZE
    samples = rng.uniform([-w / 2, -h / 2], [w / 2, h / 2], size=(200_000, 2))
    x, y = samples.T
    d = np.array([math.cos(math.radians(case.LINE_ANGLE_DEG)), math.sin(math.radians(case.LINE_ANGLE_DEG))])
    outward = np.array([-d[1], d[0]])
    free = (x <= case.EDGE_X) & ((samples - case.LINE_POINT) @ outward >= 0)
    assert abs(free.mean() * w * h - area) < 4 * math.sqrt(area / (w * h) * (1 - area / (w * h)) / len(x)) * w * h
    assert 0.2 * w * h < area < 0.8 * w * h


@pytest.mark.parametrize("method", montecarlo.METHODS)
def test_occluded_mean_matches_uncovered_polygon(method):
    case = LightPlaneCase()
    estimates = _over_keys(case.scene(), jnp.asarray(case.POINTS), _keys(2), method, 256)
    _check_unbiased(estimates, case.truth(), f"light-plane/{method}")


# ---------------------------------------------------------------------------
# Convergence
# ---------------------------------------------------------------------------

CONVERGENCE_N = (16, 64, 256, 1024, 4096)
CONVERGENCE_SEEDS = 48


@functools.partial(jax.jit, static_argnames=("method",))
def _estimates_by_n(scene, points, key, method):
    """Estimates for each N in CONVERGENCE_N, shape (len(CONVERGENCE_N), P), from
    the explicit-sample API (the samples irradiance_mc uses for that key).
    Except for "stratified" (strata depend on N), the first n samples for
    N = n are the first n of the largest N, so one sample set serves all N."""
    point_index = jnp.arange(points.shape[0], dtype=jnp.uint32)[:, None]
    estimator = (montecarlo.solid_angle_sample_estimates if method == "solid-angle"
                 else montecarlo.area_sample_estimates)

    def samples(n):
        sample_index = jnp.arange(n, dtype=jnp.uint32)[None, :]
        u, v = montecarlo.unit_square_samples(method, key, point_index, sample_index, n, points.dtype)
        return estimator(scene, points, u, v)

    if method == "stratified":
        return jnp.stack([jnp.mean(samples(n), axis=-1) for n in CONVERGENCE_N])
    largest = samples(CONVERGENCE_N[-1])
    return jnp.stack([jnp.mean(largest[:, :n], axis=-1) for n in CONVERGENCE_N])


def _slope(rms):
    return float(np.polyfit(np.log(CONVERGENCE_N), np.log(np.asarray(rms)), 1)[0])


@functools.lru_cache(maxsize=None)
def _convergence(method):
    """Mean over points of the RMS (over keys) relative error, for each N."""
    case = LightPlaneCase()
    scene, points, truth = case.scene(), jnp.asarray(case.POINTS), case.truth()
    estimates = np.stack([np.asarray(_estimates_by_n(scene, points, key, method))
                          for key in _keys(3, CONVERGENCE_SEEDS)])
    relative = (estimates - truth) / truth
    return np.mean(np.sqrt(np.mean(relative**2, axis=0)), axis=-1)


@pytest.mark.parametrize("method, low, high", [("uniform", -0.6, -0.4), ("solid-angle", -0.6, -0.4),
                                               ("stratified", -1.1, -0.65), ("sobol", -1.1, -0.65)])
def test_convergence_rate(method, low, high):
    rms = _convergence(method)
    slope = _slope(rms)
    assert low <= slope <= high, f"{method}: RMS relative error {rms} against N {CONVERGENCE_N}, slope {slope:.3f}"


def test_solid_angle_at_least_as_good_as_uniform():
    uniform, solid_angle = _convergence("uniform"), _convergence("solid-angle")
    assert np.all(solid_angle <= 1.05 * uniform), f"solid-angle {solid_angle} vs uniform {uniform}"


# ---------------------------------------------------------------------------
# The estimator's plumbing: samples, keys, blocks, errors
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["uniform", "sobol"])
def test_same_key_same_result_and_blocks_do_not_matter(method):
    case = LightPlaneCase()
    scene, points = case.scene(), jnp.asarray(case.POINTS)
    a = montecarlo.irradiance_mc(scene, points, method, 256, jax.random.key(5))
    b = montecarlo.irradiance_mc(scene, points, method, 256, jax.random.key(5))
    c = montecarlo.irradiance_mc(scene, points, method, 256, jax.random.key(6))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.all(np.asarray(a) != np.asarray(c))
    # 5 points x 15 samples per block: 17 full blocks and a tail of 1 sample.
    blocked = montecarlo.irradiance_mc(scene, points, method, 256, jax.random.key(5), block_elements=75)
    np.testing.assert_allclose(np.asarray(blocked), np.asarray(a), rtol=1e-13, atol=0)


def test_explicit_samples_reproduce_irradiance_mc():
    case = LightPlaneCase()
    scene, points = case.scene(), jnp.asarray(case.POINTS)
    key = jax.random.key(9)

    @jax.jit
    def explicit(scene, points, key):
        u, v = montecarlo.unit_square_samples("stratified", key, jnp.arange(5, dtype=jnp.uint32)[:, None],
                                              jnp.arange(256, dtype=jnp.uint32)[None, :], 256, F64)
        return jnp.mean(montecarlo.area_sample_estimates(scene, points, u, v), axis=-1)

    expected = np.asarray(explicit(scene, points, key))
    got = np.asarray(montecarlo.irradiance_mc(scene, points, "stratified", 256, key))
    np.testing.assert_allclose(got, expected, rtol=1e-13, atol=0)


def test_standard_error_matches_spread():
    """The reported standard error of the i.i.d. methods agrees with the
    spread of estimates over keys; the correlated methods report NaN."""
    case = LightPlaneCase()
    scene, points = case.scene(), jnp.asarray(case.POINTS)
    keys = _keys(4, 32)
    pairs = [montecarlo.irradiance_mc_with_error(scene, points, "uniform", 256, key) for key in keys]
    estimates, errors = (np.stack([np.asarray(pair[k]) for pair in pairs]) for k in (0, 1))
    spread = estimates.std(axis=0, ddof=1)
    ratio = errors.mean(axis=0) / spread
    # 32 keys: the spread itself is uncertain by ~1/sqrt(62) = 13%.
    assert np.all((ratio > 0.6) & (ratio < 1.5)), ratio
    _, nan_error = montecarlo.irradiance_mc_with_error(scene, points, "sobol", 256, keys[0])
    assert np.all(np.isnan(np.asarray(nan_error)))


def test_sobol_points_are_nets_and_strata_are_filled():
    """The first 2^m (scrambled) Sobol points put one point in every
    elementary interval of area 2^-m; jittered samples one in every stratum."""
    m = 8
    index = jnp.arange(2**m, dtype=jnp.uint32)
    plain = [np.asarray(b, np.float64) / 2**32 for b in jax.jit(montecarlo.sobol_2d_bits)(index)]
    seeds = tuple(jnp.uint32(s) for s in (0x1234567, 0x89ABCDE, 0xF0F0F0F))
    scrambled = [np.asarray(montecarlo.unit_interval(b, F64))
                 for b in jax.jit(montecarlo.scrambled_sobol_2d)(index, seeds)]
    for u, v in (plain, scrambled):
        for k in range(m + 1):
            cell = np.floor(u * 2**k).astype(int) * 2 ** (m - k) + np.floor(v * 2 ** (m - k)).astype(int)
            assert np.bincount(cell, minlength=2**m).tolist() == [1] * 2**m, f"k = {k}"
    u, v = (np.asarray(a) for a in montecarlo.unit_square_samples(
        "stratified", jax.random.key(0), jnp.zeros((1, 1), jnp.uint32), jnp.arange(24, dtype=jnp.uint32)[None], 24,
        F64))
    k_u, k_v = montecarlo.stratification_shape(24)
    assert (k_u, k_v) == (6, 4)
    cells = np.floor(u * k_u).astype(int) + k_u * np.floor(v * k_v).astype(int)
    assert sorted(cells.ravel().tolist()) == list(range(24))


def test_float32_inputs_give_float32_estimates():
    scenes, _ = _unoccluded_scenes()
    light64, points = scenes["rect"]
    light = ref.make_rect(jnp.float32, (0.1, -0.05, 1.0), DOWN, X_AXIS, (0.6, 0.4), RADIANCE)
    scene = Scene(light, ref.make_receiver(jnp.float32))
    e, se = montecarlo.irradiance_mc_with_error(scene, jnp.asarray(points, jnp.float32), "uniform", 4096,
                                                 jax.random.key(0))
    assert e.dtype == jnp.float32 and se.dtype == jnp.float32
    truth = _truth(Scene(light64, ref.make_receiver(F64)), points)
    assert np.all(np.abs(np.asarray(e, np.float64) - truth) <= SE_BOUND * np.asarray(se) + 1e-5 * truth)


def test_point_light_is_one_shadow_ray():
    light = ref.make_point(F64, (0.2, 0.0, 1.0), intensity=5.0)
    receiver = ref.make_receiver(F64)
    points = jnp.array([[0.19, 0.01, 0.0], [1.0, 0.5, 0.0], [0.21, 0.0, 0.0]])
    blocker = QuadOccluder(center=jnp.array([0.2, 0.0, 0.5]), normal=jnp.array(UP), u_axis=jnp.array(X_AXIS),
                           size=jnp.array([0.1, 0.1]))
    open_e, se = montecarlo.irradiance_mc_with_error(Scene(light, receiver), points, "sobol", 8, jax.random.key(0))
    np.testing.assert_allclose(np.asarray(open_e), _truth(Scene(light, receiver), points), rtol=1e-15)
    assert np.all(np.asarray(se) == 0)
    shadowed = np.asarray(montecarlo.irradiance_mc(Scene(light, receiver, (blocker,)), points, "uniform", 8,
                                                   jax.random.key(0)))
    assert shadowed[0] == 0 and shadowed[2] == 0 and shadowed[1] == np.asarray(open_e)[1]


def test_bad_arguments_raise():
    scenes, receiver = _unoccluded_scenes()
    rect = Scene(scenes["rect"][0], receiver)
    disk = Scene(scenes["disk"][0], receiver)
    points = jnp.zeros((1, 3))
    with pytest.raises(ValueError, match="method must be one of"):
        montecarlo.irradiance_mc(rect, points, "importance", 16, jax.random.key(0))
    with pytest.raises(ValueError, match="solid-angle.*DiskLight"):
        montecarlo.irradiance_mc(disk, points, "solid-angle", 16, jax.random.key(0))
    with pytest.raises(ValueError, match="n_samples must be an integer >= 1"):
        montecarlo.irradiance_mc(rect, points, "uniform", 0, jax.random.key(0))


# ---------------------------------------------------------------------------
# Gradients: hard visibility cannot fit geometry
# ---------------------------------------------------------------------------


def test_gradient_wrt_occluder_position_is_exactly_zero():
    case = LightPlaneCase(with_polygon=False)
    points = jnp.asarray(case.POINTS)

    def total(scene):
        return jnp.sum(montecarlo.irradiance_mc(scene, points, "stratified", 256, jax.random.key(0)))

    grads = jax.grad(total)(case.scene())
    quad_grad = np.asarray(grads.occluders[0].center)
    assert np.all(quad_grad == 0), quad_grad
    assert np.all(np.isfinite(np.asarray(grads.light.center))) and np.any(np.asarray(grads.light.center) != 0)
    # The true derivative of E with respect to the edge's x position, by a
    # central difference of the closed form of the uncovered part, is not 0.
    step = 1e-4  # m
    derivative = (LightPlaneCase(step, with_polygon=False).truth()
                  - LightPlaneCase(-step, with_polygon=False).truth()) / (2 * step)  # W/m^3
    assert np.all(derivative > 0.05 * case.truth()), derivative


# ---------------------------------------------------------------------------
# Shadow rays
# ---------------------------------------------------------------------------

_visible = jax.jit(raytrace.visible)
UNIT_QUAD = QuadOccluder(center=jnp.array([0.0, 0.0, 0.5]), normal=jnp.array(UP), u_axis=jnp.array(X_AXIS),
                         size=jnp.array([2.0, 2.0]))


def _segments(*pairs):
    origins, targets = zip(*pairs)
    return jnp.array(origins, F64), jnp.array(targets, F64)


def test_quad_degenerate_segments():
    """Coordinates are exact in binary, so each case is decided exactly."""
    cases = {
        "through the middle": (((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)), False),
        "through an edge (closed)": (((1.0, 0.0, 0.0), (1.0, 0.0, 1.0)), False),
        "through a vertex (closed)": (((1.0, 1.0, 0.0), (1.0, 1.0, 1.0)), False),
        "just outside an edge": (((1.0 + 2**-30, 0.0, 0.0), (1.0 + 2**-30, 0.0, 1.0)), True),
        "grazing: in the quad's plane": (((-3.0, 0.0, 0.5), (3.0, 0.25, 0.5)), True),
        "parallel just below the plane": (((-3.0, 0.0, 0.5 - 2**-40), (3.0, 0.0, 0.5 - 2**-40)), True),
        "ends on the quad (occluder in the light plane)": (((0.0, 0.0, 0.0), (0.25, 0.0, 0.5)), True),
        "starts on the quad (receiver point on it)": (((0.25, 0.0, 0.5), (0.0, 0.0, 2.0)), True),
        "crosses just before its end": (((0.0, 0.0, 0.0), (0.0, 0.0, 0.5 + 1e-9)), False),
        "zero length": (((0.0, 0.0, 0.5), (0.0, 0.0, 0.5)), True),
        "misses beside": (((3.0, 0.0, 0.0), (3.0, 0.0, 1.0)), True),
    }
    origins, targets = _segments(*(pair for pair, _ in cases.values()))
    got = np.asarray(_visible((UNIT_QUAD,), origins, targets))
    assert got.dtype == bool
    expected = np.array([value for _, value in cases.values()])
    wrong = [name for name, g, e in zip(cases, got, expected) if g != e]
    assert not wrong, wrong


def test_box_degenerate_segments():
    box = box_from_corners(jnp.array([-1.0, -1.0, -1.0]), jnp.array([1.0, 1.0, 1.0]))
    cases = {
        "along x through the box (zero y, z components)": (((-3.0, 0.0, 0.0), (3.0, 0.0, 0.0)), False),
        "along x outside": (((-3.0, 1.5, 0.0), (3.0, 1.5, 0.0)), True),
        "along x skimming a face (closed box)": (((-3.0, 1.0, 0.0), (3.0, 1.0, 0.0)), False),
        "along z through an edge line": (((1.0, 1.0, -3.0), (1.0, 1.0, 3.0)), False),
        "starts on the top face, leaves": (((0.0, 0.0, 1.0), (0.0, 0.0, 5.0)), True),
        "starts on the top face, enters": (((0.0, 0.0, 1.0), (0.0, 0.0, -5.0)), False),
        "ends on the bottom face": (((0.0, 0.0, -5.0), (0.0, 0.0, -1.0)), True),
        "starts inside": (((0.0, 0.0, 0.0), (0.0, 0.0, 5.0)), False),
        "tiny direction component": (((-3.0, 0.5, 0.0), (3.0, 0.5 + 1e-300, 0.0)), False),
        "zero length outside": (((3.0, 0.0, 0.0), (3.0, 0.0, 0.0)), True),
        "zero length inside (the point is in the solid)": (((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), False),
    }
    origins, targets = _segments(*(pair for pair, _ in cases.values()))
    got = np.asarray(_visible((box,), origins, targets))
    expected = np.array([value for _, value in cases.values()])
    wrong = [name for name, g, e in zip(cases, got, expected) if g != e]
    assert not wrong, wrong


def _random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _random_segments(rng, n, spread):
    origins = rng.uniform(-spread, spread, size=(n, 3))
    targets = rng.uniform(-spread, spread, size=(n, 3))
    snap = rng.uniform(size=n) < 0.3  # some segments parallel to a world axis
    axis = rng.integers(0, 3, size=n)
    for i in np.nonzero(snap)[0]:
        keep = targets[i, axis[i]]
        targets[i] = origins[i]
        targets[i, axis[i]] = keep
    return origins, targets


def test_box_against_brute_force():
    """Random oriented and axis-aligned boxes and random segments (30% of
    them along a world axis): the slab test agrees with dense sampling of
    the segment against the box's closed half-spaces wherever the sampling
    decides (the box's signed distance is 1-Lipschitz, so samples all
    farther than half the spacing from it prove a miss)."""
    rng = np.random.default_rng(11)
    n_segments, n_steps = 400, 4001
    decided = 0
    for trial in range(6):
        axes = np.eye(3) if trial < 2 else _random_rotation(rng)
        center = rng.uniform(-0.5, 0.5, size=3)
        size = rng.uniform(0.3, 1.5, size=3)
        box = BoxOccluder(center=jnp.asarray(center), axes=jnp.asarray(axes), size=jnp.asarray(size))
        origins, targets = _random_segments(rng, n_segments, 2.0)
        got = np.asarray(_visible((box,), jnp.asarray(origins), jnp.asarray(targets)))
        t = np.linspace(0.0, 1.0, n_steps)[1:-1]
        along = origins[:, None, :] + t[None, :, None] * (targets - origins)[:, None, :]
        local = (along - center) @ axes.T
        distance = np.max(np.abs(local) - 0.5 * size, axis=-1)  # <= 0 inside
        spacing = np.linalg.norm(targets - origins, axis=-1) / (n_steps - 1)
        hit = np.min(distance, axis=1) < 0
        miss = np.min(distance, axis=1) > 0.5 * spacing + 1e-12
        decided += np.sum(hit | miss)
        assert np.all(~got[hit]) and np.all(got[miss]), f"trial {trial}"
    assert decided > 0.95 * 6 * n_segments


def test_polygons_against_numpy_reference():
    """Random quads and convex polygons (both orientations) against a
    direct plane-intersection in numpy, away from edges and end points."""
    rng = np.random.default_rng(12)
    occluders, references = [], []
    for trial in range(6):
        frame = _random_rotation(rng)
        center = rng.uniform(-0.5, 0.5, size=3)
        if trial < 3:
            w, h = rng.uniform(0.5, 1.5, size=2)
            quad = QuadOccluder(center=jnp.asarray(center), normal=jnp.asarray(frame[2]),
                                u_axis=jnp.asarray(frame[0]), size=jnp.array([w, h]))
            occluders.append(quad)
            references.append(np.asarray(quad_vertices(quad)))
        else:
            angles = np.sort(rng.uniform(0, 2 * np.pi, size=6))
            radius = rng.uniform(0.4, 1.0)
            corners = center + radius * (np.cos(angles)[:, None] * frame[0] + np.sin(angles)[:, None] * frame[1])
            if trial == 5:
                corners = corners[::-1]
            occluders.append(PolygonOccluder(vertices=jnp.asarray(corners)))
            references.append(corners)
    origins, targets = _random_segments(rng, 3000, 2.0)
    for occluder, corners in zip(occluders, references):
        got = np.asarray(_visible((occluder,), jnp.asarray(origins), jnp.asarray(targets)))
        normal = np.cross(corners[1] - corners[0], corners[2] - corners[0])
        normal /= np.linalg.norm(normal)
        direction = targets - origins
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((corners[0] - origins) @ normal) / (direction @ normal)
        p = origins + t[:, None] * direction
        # signed distances to the edge lines, positive inside
        edge_distance = np.full(len(t), np.inf)
        for k in range(len(corners)):
            a, b = corners[k], corners[(k + 1) % len(corners)]
            inward = np.cross(normal, b - a)
            inward /= np.linalg.norm(inward)
            edge_distance = np.minimum(edge_distance, (p - a) @ inward)
        edge_distance *= np.sign(np.sum(np.cross(corners - corners.mean(0), np.roll(corners, -1, 0) - corners.mean(0))
                                        @ normal))
        clear = np.isfinite(t) & (np.abs(edge_distance) > 1e-9) & (np.abs(t) > 1e-9) & (np.abs(t - 1) > 1e-9)
        blocked = (t > 0) & (t < 1) & (edge_distance > 0)
        assert np.sum(clear) > 0.99 * len(t)
        assert np.any(blocked & clear) and np.any(~blocked & clear)
        np.testing.assert_array_equal(got[clear], ~blocked[clear])


def test_visibility_is_finite_and_has_zero_gradient():
    """The shadow ray code under jax.grad: a scalar built from visibility has
    a zero (never NaN) gradient, also at grazing and parallel segments."""
    box = box_from_corners(jnp.array([-1.0, -1.0, -1.0]), jnp.array([1.0, 1.0, 1.0]))
    origins, targets = _segments(((-3.0, 1.0, 0.0), (3.0, 1.0, 0.0)), ((-3.0, 0.0, 0.5), (3.0, 0.25, 0.5)),
                                 ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), ((1.0, 1.0, 0.0), (1.0, 1.0, 1.0)))

    def score(occluders, origins, targets):
        return jnp.sum(jnp.where(raytrace.visible(occluders, origins, targets), origins[:, 0] ** 2, 1.0))

    grads = jax.jit(jax.grad(score, argnums=(0, 1, 2)))((UNIT_QUAD, box), origins, targets)
    ref.assert_all_finite(grads, "visibility gradient")
    occluder_grads = jax.tree_util.tree_leaves(grads[0])
    assert all(np.all(np.asarray(g) == 0) for g in occluder_grads)
