"""The boundary-arc kernel (render.arc_shadow) against the clipping kernel and independent truth.

The arc kernel finds the blocked part's boundary from intervals along the
edges, without clipping a polygon and without inclusion-exclusion. It is
checked against the careful clipping kernel of render.shadow (a different
algorithm) on every penumbra scene, against an independent reference for
overlapping blockers (the occluders projected onto the light's plane in
NumPy, their union by inclusion-exclusion of 2D polygon clips, every part
summed by Lambert's formula in mpmath), with three occluders of two kinds,
for the bit-identity of an unreachable occluder, and through
render.irradiance with the kernel on and off.
"""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import mpmath
import numpy as np
import pytest

import render
from render import arc_shadow, examples, shadow
from render.scene import QuadOccluder, box_from_corners, rectangle_corners

from tests.render.reference import _ccw, _clip_convex_2d, polygon_irradiance_mp


def _points(count, half=0.9, seed=0):
    xy = np.random.default_rng(seed).uniform(-half, half, (count, 2))
    return jnp.asarray(np.column_stack([xy, np.zeros(count)]))


def _kernels(scene, points):
    """(arc kernel, careful clipping kernel) blocked E / L at the points, every occluder reaching."""
    light = scene.light
    offsets = rectangle_corners(jnp.zeros(3), light.normal, light.u_axis, light.size)
    pieces = shadow.stack_pieces(scene.occluders)
    reach = jnp.ones((len(scene.occluders), points.shape[0]), bool)
    args = (light.center, offsets, pieces, points.T, scene.receiver.normal, reach)
    arc = jax.jit(lambda p: arc_shadow.blocked_arc_kernel(*args[:3], p.T, *args[4:]))(points)
    careful = jax.jit(lambda p: shadow._blocked_kernel(*args[:3], p.T, *args[4:]))(points)
    return np.asarray(arc), np.asarray(careful)


@pytest.mark.parametrize("name", ["square", "rotated", "overlapping", "tilted-box", "tilted-light"])
def test_arc_kernel_equals_clipping_kernel(name):
    scene = examples.PENUMBRA_SCENES[name]()
    arc, careful = _kernels(scene, _points(2000))
    certified = ~np.isnan(arc)
    # It vouches for most points, overlaps included (the refused ones go to the clipping kernel).
    assert certified.mean() > 0.85, certified.mean()
    assert np.max(np.abs(arc[certified] - careful[certified])) <= 1e-13 * np.max(np.abs(careful))
    assert np.any(careful[certified] > 0.01 * np.max(careful))  # penumbra points were compared, not only zeros


def test_arc_kernel_refuses_an_occluder_crossing_the_light_plane():
    scene = examples.PENUMBRA_SCENES["crossing"]()
    arc, careful = _kernels(scene, _points(500))
    assert np.all(np.isnan(arc))


def _blocked_reference(scene, x):
    """Blocked E / L at x: the occluders (quads strictly between x and a horizontal
    light) projected from x onto the light's plane, the union of the projections
    within the light by inclusion-exclusion of 2D clips, Lambert's formula in mpmath."""
    light = scene.light
    height = float(light.center[2])
    corners = np.asarray(rectangle_corners(light.center, light.normal, light.u_axis, light.size))
    light_2d = _ccw(corners[:, :2])
    projected = []
    for blocker in scene.occluders:
        v = np.asarray(rectangle_corners(blocker.center, blocker.normal, blocker.u_axis, blocker.size))
        scale = (height - x[2]) / (v[:, 2] - x[2])
        projected.append(_ccw(x[:2] + (v[:, :2] - x[:2]) * scale[:, None]))
    n = np.asarray(scene.receiver.normal)
    total, meets = mpmath.mpf(0), False
    for size in range(1, len(projected) + 1):
        for subset in itertools.combinations(projected, size):
            polygon = light_2d
            for other in subset:
                if len(polygon):
                    polygon = _clip_convex_2d(polygon, other)
            if len(polygon) >= 3:
                # ccw seen from above is clockwise about the light's downward normal: reversed.
                vertices = np.c_[polygon[::-1], np.full(len(polygon), height)]
                total += (1 if size % 2 else -1) * polygon_irradiance_mp(vertices, x, n, 1.0)
                meets = meets or size > 1
    return float(total), float(polygon_irradiance_mp(corners, x, n, 1.0)), meets


def _three_quads():
    base = examples.overlapping_blockers()
    z = jnp.array([0.0, 0.0, 1.0])
    third = QuadOccluder(center=jnp.array([0.0, -0.1, 0.42]), normal=z, u_axis=jnp.array([0.6, 0.8, 0.0]),
                         size=jnp.array([0.22, 0.3]))
    return dataclasses.replace(base, occluders=base.occluders + (third,))


@pytest.mark.parametrize("make", [examples.overlapping_blockers, _three_quads], ids=["two", "three"])
def test_overlapping_quads_against_independent_reference(make):
    scene = make()
    points = _points(3000, half=0.7, seed=4)
    arc, careful = _kernels(scene, points)
    certified = ~np.isnan(arc)
    # Points whose blocked part is partial and where at least two projections overlap the light.
    chosen = np.flatnonzero(certified & (arc > 0.02 * np.nanmax(arc)))
    chosen = np.random.default_rng(2).choice(chosen, 30, replace=False)
    overlaps = 0
    with mpmath.workdps(20):
        for i in chosen:
            reference, free, meets = _blocked_reference(scene, np.asarray(points[i]))
            assert abs(arc[i] - reference) <= 1e-13 * free, (i, arc[i], reference)
            overlaps += meets
    assert overlaps >= 5  # points where the projections overlap were among them


def test_three_occluders_with_a_box_equal_the_clipping_kernel():
    scene = _three_quads()
    box = box_from_corners(jnp.array([-0.2, -0.25, 0.2]), jnp.array([0.05, -0.05, 0.35]))
    scene = dataclasses.replace(scene, occluders=scene.occluders + (box,))
    arc, careful = _kernels(scene, _points(3000, half=0.8, seed=5))
    certified = ~np.isnan(arc)
    assert certified.mean() > 0.8
    assert np.max(np.abs(arc[certified] - careful[certified])) <= 1e-13 * np.max(np.abs(careful))


def test_unreachable_occluder_changes_no_bit():
    scene = examples.overlapping_blockers()
    points = _points(2000)
    light = scene.light
    offsets = rectangle_corners(jnp.zeros(3), light.normal, light.u_axis, light.size)
    aside = box_from_corners(jnp.array([4.0, 4.0, 0.1]), jnp.array([4.5, 4.4, 0.5]))
    reach = jnp.ones((2, points.shape[0]), bool)
    base = arc_shadow.blocked_arc_kernel(light.center, offsets, shadow.stack_pieces(scene.occluders), points.T,
                                         scene.receiver.normal, reach)
    more = arc_shadow.blocked_arc_kernel(light.center, offsets, shadow.stack_pieces(scene.occluders + (aside,)),
                                         points.T, scene.receiver.normal,
                                         jnp.concatenate([reach, jnp.zeros((1, points.shape[0]), bool)]))
    np.testing.assert_array_equal(np.asarray(base), np.asarray(more))


def test_irradiance_with_and_without_the_arc_kernel(monkeypatch):
    """Through render.irradiance (the fused path: enough points), where two cones meet."""
    scene = examples.overlapping_blockers()
    s = (np.arange(128) + 0.5) / 128 * 2 - 1
    x, y = np.meshgrid(s, s)
    points = jnp.asarray(np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=-1))
    assert points.shape[0] >= shadow.LEAN_MIN_POINTS
    with_arcs = np.asarray(jax.jit(render.irradiance)(scene, points))
    monkeypatch.setattr(shadow, "ARC_KERNEL", False)
    jax.clear_caches()  # the traced program read the flag
    without = np.asarray(jax.jit(render.irradiance)(scene, points))
    assert np.max(np.abs(with_arcs - without)) <= 1e-13 * np.max(without)
    free = np.asarray(jax.jit(render.irradiance)(dataclasses.replace(scene, occluders=()), points))
    assert np.any((with_arcs > 0.05 * free) & (with_arcs < 0.95 * free))
