"""The fused fast path (render.lean) against the careful kernels and independent truth.

The unoccluded polygon and the shadow kernel each run a fused, self-certifying
edge sum first and the careful form only where it does not certify itself.
These tests check, at call sizes where the fast path runs: values equal the
careful path's to rounding (float64 and float32), derivatives (computed by
the careful kernel under differentiation: the fused kernel is forward-only)
agree with central differences and are finite in float32, the shadow agrees with an independent reference (the blocked part of
the light clipped in NumPy, both parts summed by Lambert's formula in mpmath),
and the certification refuses the configurations it cannot vouch for.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mpmath
import numpy as np
import pytest

import render
from render import examples, lean, shadow
from render import polygon as poly
from render.scene import rectangle_corners

from tests.render.reference import polygon_irradiance_mp

GRID = 128  # 16384 points: above shadow.LEAN_MIN_POINTS
assert GRID * GRID >= shadow.LEAN_MIN_POINTS


def grid_points(n=GRID, half=1.0, dtype=jnp.float64):
    s = (np.arange(n) + 0.5) / n * 2 * half - half
    x, y = np.meshgrid(s, s)
    return jnp.asarray(np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=-1), dtype)


def _light_polygon(light):
    if hasattr(light, "size"):
        return light.center, rectangle_corners(jnp.zeros_like(light.center), light.normal, light.u_axis, light.size)
    center = jnp.mean(light.vertices, axis=0)
    return center, light.vertices - center


def _shadowed(scene, points, lean_chunk):
    """E with the fused kernel tried first (lean_chunk > 0) or the careful kernel only (0)."""
    center, offsets = _light_polygon(scene.light)
    normal = scene.receiver.normal
    free = poly.polygon_irradiance(center, offsets, scene.light.radiance, points, normal)
    return shadow.subtract_shadows(free, center, offsets, offsets, scene.light.radiance, points, normal,
                                   scene.occluders, lean_chunk=lean_chunk)


_fast = jax.jit(lambda scene, points: _shadowed(scene, points, shadow.LEAN_CHUNK))
_careful = jax.jit(lambda scene, points: _shadowed(scene, points, 0))


def _jvp(function, scene, tangent, points):
    return jax.jvp(lambda s: function(s, points), (scene,), (tangent,))[1]


_fast_jvp = jax.jit(lambda scene, tangent, points: _jvp(lambda s, p: _shadowed(s, p, shadow.LEAN_CHUNK),
                                                         scene, tangent, points))

SCENES = {
    "rotated": examples.rotated_blocker,
    "overlapping": examples.overlapping_blockers,
    "tilted-box": examples.tilted_box,
    "tilted-light": examples.tilted_light,
    "polygon-light": examples.polygon_light_blocker,
    "crossing": examples.crossing_occluder,
}


def _random_tangent(scene, seed):
    rng = np.random.default_rng(seed)
    leaves, tree = jax.tree_util.tree_flatten(scene)
    return jax.tree_util.tree_unflatten(tree, [jnp.asarray(rng.normal(size=np.shape(x)), x.dtype) for x in leaves])


@pytest.mark.parametrize("name", ["rotated", "overlapping"])
def test_fused_shadow_equals_careful_kernel_and_central_differences(name):
    """float64 on a 16384-point grid: E within 1e-13 of the careful kernel's
    (of the largest E), and a random directional derivative over every scene
    leaf (through the default path's custom jvp) within 1e-6 of float64
    central differences (of the largest)."""
    scene = SCENES[name]()
    points = grid_points()
    fast, careful = np.asarray(_fast(scene, points)), np.asarray(_careful(scene, points))
    assert np.all(np.isfinite(fast))
    assert np.max(np.abs(fast - careful)) <= 1e-13 * np.max(np.abs(careful))
    tangent = _random_tangent(scene, 3)
    derivative = np.asarray(_fast_jvp(scene, tangent, points))
    h = 1e-6
    step = lambda sign: jax.tree_util.tree_map(lambda a, t: a + sign * h * t, scene, tangent)
    difference = (np.asarray(_careful(step(1), points)) - np.asarray(_careful(step(-1), points))) / (2 * h)
    assert np.all(np.isfinite(derivative))
    assert np.max(np.abs(derivative - difference)) <= 1e-6 * np.max(np.abs(difference))


@pytest.mark.parametrize("name", ["tilted-box", "polygon-light", "crossing"])
def test_fused_shadow_equals_careful_kernel_other_scenes(name):
    """Boxes (one-sided pieces), a polygon light, an occluder through the
    light's plane (all refused): E within 1e-13 of the careful kernel's."""
    scene = SCENES[name]()
    points = grid_points()
    fast, careful = np.asarray(_fast(scene, points)), np.asarray(_careful(scene, points))
    assert np.all(np.isfinite(fast))
    assert np.max(np.abs(fast - careful)) <= 1e-13 * np.max(np.abs(careful))


@pytest.mark.parametrize("name", ["rotated"])
def test_fused_shadow_float32_equals_careful_kernel(name):
    """float32: values within 1e-5 of E_free of the careful kernel's, and
    finite directional derivatives."""
    scene = SCENES[name](jnp.float32)
    points = grid_points(dtype=jnp.float32)
    fast, careful = np.asarray(_fast(scene, points)), np.asarray(_careful(scene, points))
    assert fast.dtype == np.float32
    assert np.max(np.abs(fast - careful)) <= 1e-5 * np.max(np.abs(careful))
    assert np.all(np.isfinite(np.asarray(_fast_jvp(scene, _random_tangent(scene, 5), points))))


def _clip_convex(subject, clipper):
    """Sutherland-Hodgman: the convex polygon ``subject`` (2D, ccw) cut to the convex ``clipper`` (ccw)."""
    out = [np.asarray(p, float) for p in subject]
    for k in range(len(clipper)):
        a, b = np.asarray(clipper[k], float), np.asarray(clipper[(k + 1) % len(clipper)], float)
        inside = lambda p: (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]) >= 0
        points, out = out, []
        for i in range(len(points)):
            p, q = points[i], points[(i + 1) % len(points)]
            if inside(p):
                out.append(p)
            if inside(p) != inside(q):
                d, e = q - p, b - a
                t = ((a[0] - p[0]) * e[1] - (a[1] - p[1]) * e[0]) / (d[0] * e[1] - d[1] * e[0])
                out.append(p + t * d)
        if not out:
            return []
    return out


def _reference_shadowed(scene, x):
    """E at x for a horizontal rect light and one horizontal quad blocker: the
    light minus its part behind the blocker's central projection onto the
    light's plane, each by Lambert's formula in mpmath."""
    light, blocker = scene.light, scene.occluders[0]
    height = float(light.center[2])
    light_corners = np.asarray(rectangle_corners(light.center, light.normal, light.u_axis, light.size))
    blocker_corners = np.asarray(rectangle_corners(blocker.center, blocker.normal, blocker.u_axis, blocker.size))
    turn = lambda p: (p[1, 0] - p[0, 0]) * (p[2, 1] - p[1, 1]) - (p[1, 1] - p[0, 1]) * (p[2, 0] - p[1, 0])
    ccw = lambda poly2: poly2 if turn(poly2) > 0 else poly2[::-1]
    scale = (height - x[2]) / (blocker_corners[:, 2] - x[2])
    projected = x[:2] + (blocker_corners[:, :2] - x[:2]) * scale[:, None]
    blocked = _clip_convex(ccw(light_corners[:, :2]), ccw(projected))
    n = np.asarray(scene.receiver.normal)
    radiance = float(light.radiance)
    total = polygon_irradiance_mp(light_corners, x, n, radiance)
    if len(blocked) >= 3:
        # Clockwise seen from below = ccw about the light's downward normal: reverse the ccw-from-above order.
        vertices = np.c_[np.asarray(blocked)[::-1], np.full(len(blocked), height)]
        total -= polygon_irradiance_mp(vertices, x, n, radiance)
    return float(total), float(polygon_irradiance_mp(light_corners, x, n, radiance))


def test_fused_shadow_against_independent_reference():
    """The rotated blocker on a 16384-point grid (fast path): 40 penumbra
    points within 1e-13 of E_free of the NumPy-clipped mpmath reference."""
    scene = examples.rotated_blocker()
    points = grid_points()
    e = np.asarray(_fast(scene, points))
    free = np.asarray(jax.jit(render.irradiance)(dataclasses.replace(scene, occluders=()), points))
    penumbra = np.flatnonzero((e > 0.02 * free) & (e < 0.98 * free))
    chosen = np.random.default_rng(1).choice(penumbra, 40, replace=False)
    with mpmath.workdps(30):
        for i in chosen:
            reference, reference_free = _reference_shadowed(scene, np.asarray(points[i]))
            assert abs(e[i] - reference) <= 1e-13 * reference_free, (i, e[i], reference)


def test_fused_unoccluded_polygon_equals_careful_form_and_mpmath():
    """The fast unoccluded sum against the careful form on points all round a
    tilted light (behind it, grazing, below its horizon, far), and against
    mpmath on a sample of them."""
    scene = examples.tilted_light()
    center, offsets = _light_polygon(scene.light)
    normal = scene.receiver.normal
    rng = np.random.default_rng(2)
    points = jnp.asarray(np.c_[rng.uniform(-3, 3, (20000, 2)), rng.uniform(-0.2, 1.5, 20000)])
    fast = np.asarray(jax.jit(lambda p: poly.polygon_irradiance(center, offsets, scene.light.radiance, p,
                                                                normal))(points))
    light_radius = jnp.max(jnp.sqrt(jnp.sum(offsets * offsets, axis=-1)))
    apex = center[:, None] - points.T
    in_front = np.asarray(lean.dot(tuple(apex), poly.polygon_normal(offsets)) < 0)
    near = np.asarray(light_radius >= poly.FAR_FIELD_RATIO * poly._norm(apex))
    rows = np.flatnonzero(in_front & near)
    careful = scene.light.radiance * np.asarray(jax.jit(
        lambda p: poly._careful_edge_sum(center, offsets, p.T, normal, light_radius))(points[rows]))
    assert np.all(fast[~in_front] == 0)
    assert np.max(np.abs(fast[rows] - careful)) <= 1e-13 * np.max(np.abs(careful))
    corners = np.asarray(center + offsets)
    for i in rng.choice(rows, 25, replace=False):
        reference = float(polygon_irradiance_mp(corners, np.asarray(points[i]), np.asarray(normal),
                                                float(scene.light.radiance)))
        assert abs(fast[i] - reference) <= 1e-13 * np.max(np.abs(careful))


def test_certification_refuses_what_it_cannot_vouch_for():
    """NaN from the fused shadow kernel where the careful kernel must run: an
    occluder crossing the light's plane, points where two occluders' cones
    meet, and blocked slivers whose edge sum cancels beyond the careful
    form's limit where its split sum is better conditioned."""
    points = grid_points(64)

    @jax.jit
    def kernel(scene):
        center, offsets = _light_polygon(scene.light)
        reach = jnp.ones((len(scene.occluders), points.shape[0]), bool)
        return shadow._lean_blocked_kernel(center, offsets, shadow.stack_pieces(scene.occluders), points.T,
                                           scene.receiver.normal, reach)

    fused = lambda scene: np.asarray(kernel(scene))

    assert np.all(np.isnan(fused(examples.crossing_occluder())))
    assert np.all(np.isnan(fused(examples.overlapping_blockers())))
    one = fused(examples.rotated_blocker())
    assert 0 < np.mean(np.isnan(one)) < 0.2
    careful = np.asarray(_careful(examples.rotated_blocker(), points))
    free = np.asarray(jax.jit(render.irradiance)(dataclasses.replace(examples.rotated_blocker(), occluders=()),
                                                 points))
    blocked = free - careful
    refused = np.isnan(one)
    # Only slivers are refused (a broad blocked part does not cancel), mostly those at the rim.
    assert np.all((blocked[refused] > 0) & (blocked[refused] < 0.1 * free[refused]))
    assert np.sum(refused & (blocked < 1e-3 * free)) > 0.3 * refused.sum()
