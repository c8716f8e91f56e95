"""The far-field branch of the polygon kernel (light radius below FAR_FIELD_RATIO of its distance)
against Lambert's edge formula in mpmath: the fan of the whole polygon with the same nodes for
every point where the light is wholly above the point's horizon, and the clipped fan, gathered,
where the horizon cuts the light; both in one call, with near points beside them; and the
forward-mode gradient against central differences of the mpmath reference."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mpmath import mp, mpf

from render import polygon
from tests.render import reference as ref

RTOL = 1e-12  # the renderer's float64 accuracy (README, Rendering)


def _tilted_rect(dtype):
    """A 0.3 m x 0.2 m light 1 m up, tilted 20 degrees about x, facing down: radius 0.18 m."""
    normal = ref.tilted((0.0, 0.0, -1.0), (1.0, 0.0, 0.0), 20.0)
    return ref.make_rect(dtype, (0.05, -0.02, 1.0), normal, (1.0, 0.0, 0.0), (0.3, 0.2), 7.0)


def _pentagon(dtype):
    """A convex pentagon 1 m up, counter-clockwise about its downward emitting normal."""
    angles = -np.linspace(0.0, 2.0 * np.pi, 5, endpoint=False) + 0.3
    radii = np.array([0.1, 0.14, 0.12, 0.09, 0.13])
    vertices = np.stack([radii * np.cos(angles), radii * np.sin(angles), np.full(5, 1.0)], axis=1)
    return ref.make_polygon(dtype, vertices, 3.0)


LIGHTS = {"tilted-rect": _tilted_rect, "pentagon": _pentagon}


def _radius_and_center(light):
    corners = np.array([[float(c) for c in v] for v in ref.scene_polygon_mp(light)])
    center = corners.mean(axis=0)
    return float(np.max(np.linalg.norm(corners - center, axis=1))), center, corners


def _far_points_on_floor(light, rng, count):
    """Points on the floor z = 0 at 1.2 to 1000 times the far-field distance from the light."""
    radius, center, _ = _radius_and_center(light)
    distance = radius / polygon.FAR_FIELD_RATIO * np.exp(rng.uniform(np.log(1.2), np.log(1000.0), count))
    lateral = np.sqrt(np.maximum(distance**2 - center[2] ** 2, 0.0))
    angle = rng.uniform(0.0, 2.0 * np.pi, count)
    return np.stack([center[0] + lateral * np.cos(angle), center[1] + lateral * np.sin(angle), np.zeros(count)], 1)


def _cut_points(light, rng, count):
    """Points on a vertical wall x = x0 whose horizon (the plane x = x0) passes through the light,
    far from it (y from 2 to 100 far-field distances away, on the side the light faces), below it."""
    radius, center, corners = _radius_and_center(light)
    side = 1.0 if np.cross(corners[1] - corners[0], corners[2] - corners[1])[1] >= 0 else -1.0
    x0 = rng.uniform(corners[:, 0].min() + 0.2 * radius, corners[:, 0].max() - 0.2 * radius, count)
    y = center[1] + side * radius / polygon.FAR_FIELD_RATIO * np.exp(rng.uniform(np.log(2.0), np.log(100.0), count))
    z = rng.uniform(-1.0, 0.5, count)
    return np.stack([x0, y, z], axis=1)


def _render(scene, points):
    return np.asarray(ref.jitted_irradiance()(scene, jnp.asarray(points, scene.receiver.normal.dtype)))


@pytest.mark.parametrize("name", list(LIGHTS))
def test_far_points_wholly_above_the_horizon_match_the_edge_formula(name):
    dtype = jnp.float64
    light = LIGHTS[name](dtype)
    scene = ref.make_scene(light, ref.make_receiver(dtype))
    points = _far_points_on_floor(light, np.random.default_rng(1), 24)
    radius, center, corners = _radius_and_center(light)
    assert np.all(radius < polygon.FAR_FIELD_RATIO * np.linalg.norm(points - center, axis=1))  # the far branch
    assert np.all(corners[:, 2] > points[:, 2, None])  # every vertex above the floor's horizon
    ref.check_relative(_render(scene, points), ref.reference_irradiance(scene, points), RTOL, f"{name} far, whole")


@pytest.mark.parametrize("name", list(LIGHTS))
def test_far_points_whose_horizon_cuts_the_light_match_the_edge_formula(name):
    dtype = jnp.float64
    light = LIGHTS[name](dtype)
    scene = ref.make_scene(light, ref.make_receiver(dtype, normal=(1.0, 0.0, 0.0)))
    points = _cut_points(light, np.random.default_rng(2), 16)
    radius, center, corners = _radius_and_center(light)
    assert np.all(radius < polygon.FAR_FIELD_RATIO * np.linalg.norm(points - center, axis=1))
    above = corners[None, :, 0] > points[:, None, 0]
    assert np.all(above.any(axis=1) & ~above.all(axis=1))  # the horizon cuts the light at every point
    expected = ref.reference_irradiance(scene, points)
    assert all(e > 0 for e in expected)
    ref.check_relative(_render(scene, points), expected, RTOL, f"{name} far, cut by the horizon")


def test_near_far_and_cut_points_in_one_call_match_each_alone():
    """One call gathers the cut points into chunks while the rest take the whole fan or the edge
    sum: every value equals the reference and the value the point gets alone."""
    dtype = jnp.float64
    light = _tilted_rect(dtype)
    wall = (np.sqrt(0.5), 0.0, np.sqrt(0.5))  # a tilted receiver: some far points see the whole light, some part of it
    scene = ref.make_scene(light, ref.make_receiver(dtype, normal=wall))
    rng = np.random.default_rng(3)
    points = np.concatenate([_cut_points(light, rng, 6), _far_points_on_floor(light, rng, 6),
                             rng.uniform([-0.5, -0.5, 0.0], [0.5, 0.5, 0.6], (6, 3))])
    points = points[rng.permutation(len(points))]
    got = _render(scene, points)
    ref.check_relative(got, ref.reference_irradiance(scene, points), RTOL, "mixed call")
    alone = np.array([_render(scene, p[None])[0] for p in points])
    np.testing.assert_allclose(got, alone, rtol=1e-14, atol=0.0)


def test_far_field_gradient_matches_central_differences_of_the_reference():
    """d E / d (light centre, size, receiver point) at far points, wholly above and cut, forward
    mode, against central differences of the 40-digit edge formula (step 1e-5 m), to 1e-8 of
    E / d (d the point's distance to the light; the differences' own error is about (1e-5 / d)^2)."""
    dtype = jnp.float64
    light = _tilted_rect(dtype)
    _, center, _ = _radius_and_center(light)
    rng = np.random.default_rng(4)
    step = 1e-5
    for normal, points in (((0.0, 0.0, 1.0), _far_points_on_floor(light, rng, 3)),
                           ((1.0, 0.0, 0.0), _cut_points(light, rng, 3))):
        receiver = ref.make_receiver(dtype, normal=normal)

        def irradiance(values):
            moved = dataclasses.replace(light, center=values[0:3], size=values[3:5])
            return ref.jitted_irradiance()(ref.make_scene(moved, receiver), values[5:8][None])[0]

        def reference(values):
            moved = ref.make_rect(dtype, values[0:3], light.normal, light.u_axis, values[3:5], float(light.radiance))
            return ref.reference_irradiance(ref.make_scene(moved, receiver), values[5:8][None])[0]

        for x in points:
            values = np.concatenate([np.asarray(light.center), np.asarray(light.size), x])
            gradient = np.asarray(jax.jacfwd(irradiance)(jnp.asarray(values)))
            with mp.workdps(ref.DPS):
                scale = abs(reference(values)) / np.linalg.norm(x - center)
                for k in range(values.size):
                    plus, minus = values.copy(), values.copy()
                    plus[k] += step
                    minus[k] -= step
                    slope = (reference(plus) - reference(minus)) / (2 * step)
                    assert abs(mpf(float(gradient[k])) - slope) <= 1e-8 * scale, (normal, x, k, gradient[k], slope)


def test_far_field_float32_values_finite_and_close_to_float64():
    """float32 on the same far points: finite values and tangents, within 1e-5 of float64."""
    for normal, make_points in (((0.0, 0.0, 1.0), _far_points_on_floor), ((1.0, 0.0, 0.0), _cut_points)):
        for dtype in (jnp.float32, jnp.float64):
            light = _tilted_rect(dtype)
            scene = ref.make_scene(light, ref.make_receiver(dtype, normal=normal))
            points = make_points(_tilted_rect(jnp.float64), np.random.default_rng(5), 32).astype(np.float32)
            value, tangent = jax.jvp(lambda c: ref.jitted_irradiance()(
                scene.__class__(light=light.__class__(center=c, normal=light.normal, u_axis=light.u_axis,
                                                      size=light.size, radiance=light.radiance),
                                receiver=scene.receiver), jnp.asarray(points, dtype)),
                (light.center,), (jnp.ones(3, dtype),))
            assert np.all(np.isfinite(np.asarray(value))) and np.all(np.isfinite(np.asarray(tangent)))
            if dtype == jnp.float32:
                single = np.asarray(value, np.float64)
            else:
                np.testing.assert_allclose(single, np.asarray(value), rtol=1e-5, atol=0.0)
