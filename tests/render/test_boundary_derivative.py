"""The rectangle light's size derivative by the boundary integral (render.boundary_derivative).

Checked against independent truth: the closed-form edge integral against
adaptive quadrature (mpmath) and D - sin D against mpmath; the derivative
against central differences of the irradiance and against the clipping
kernel's own derivative (a different algorithm: the blocked contour clipped,
then differentiated through Lambert's formula), with one and two occluders,
boxes, a tilted light and an occluder crossing the light's plane; vmap of
jvp and grad through render.irradiance; the directions the boundary integral
does not cover (the light's centre, an occluder) through the fallback; hard
configurations (sliver lights, lights millimetres above the receiver, points
far along the edges' extensions) finite in float64 and float32.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mpmath
import numpy as np
import pytest

import render
from render import boundary_derivative as bd
from render import examples, shadow
from render import polygon as poly
from render.scene import QuadOccluder, RectLight, Scene, rectangle_corners

RECT_SCENES = sorted(examples.PENUMBRA_SCENES)  # every one has a rectangle light


def random_points(count, half=0.9, seed=0, dtype=jnp.float64):
    xy = np.random.default_rng(seed).uniform(-half, half, (count, 2))
    return jnp.asarray(np.column_stack([xy, np.zeros(count)]), dtype)


def _careful_unit(scene, points, size):
    """E / L through the clipping kernel alone (its own derivative), at the given sides."""
    light = scene.light
    offsets = rectangle_corners(jnp.zeros_like(light.center), light.normal, light.u_axis, size)
    normal = scene.receiver.normal
    free = poly.polygon_irradiance(light.center, offsets, 1.0, points, normal)
    return shadow.subtract_shadows(free, light.center, offsets, offsets, 1.0, points, normal, tuple(scene.occluders),
                                   lean_chunk=0)


def _unit(scene, points, size):
    light = scene.light
    return bd.rect_unit_irradiance(light.center, light.normal, light.u_axis, size, points, scene.receiver.normal,
                                   tuple(scene.occluders))


def _size_jacobian(function, scene, points):
    size = scene.light.size
    return jnp.stack([jax.jvp(lambda s: function(scene, points, s), (size,), (jnp.eye(2, dtype=size.dtype)[i],))[1]
                      for i in range(2)], axis=-1)


_boundary_jacobian = jax.jit(lambda scene, points: _size_jacobian(_unit, scene, points))
_careful_jacobian = jax.jit(lambda scene, points: _size_jacobian(_careful_unit, scene, points))
_careful_value = jax.jit(_careful_unit)


# ------------------------------------------------------------------ the closed forms

@pytest.mark.parametrize("d", [1e-8, 1e-4, 0.1, 0.49, 0.5, 0.51, 1.0, 2.0, 3.1])
def test_d_minus_sin_against_mpmath(d):
    mpmath.mp.dps = 40
    truth = float(mpmath.mpf(d) - mpmath.sin(mpmath.mpf(d)))
    got = float(bd._d_minus_sin(jnp.asarray(d, jnp.float64)))
    assert abs(got - truth) <= 2e-15 * truth


@pytest.mark.parametrize("x, interval", [
    ((0.1, 0.2, 0.0), (0.0, 0.5)),        # beside the edge
    ((0.3, -0.2, 0.0), (0.1, 0.35)),      # a part of it
    ((40.0, 0.0, 0.0), (0.0, 0.5)),       # far along the edge's extension: C and its corrections cancel
    ((0.25, 1e-3, 0.999), (0.0, 0.5)),    # a millimetre from the edge
    ((-3.0, 2.0, -0.5), (0.2, 0.21)),     # a short piece seen from far
])
def test_interval_integral_against_quadrature(x, interval):
    """The closed form against mpmath's adaptive quadrature of g along an edge of the plane z = 1
    (the light faces -z; receiver normal +z)."""
    start, direction = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    light_normal, normal = np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0])
    x = np.asarray(x, float)

    mpmath.mp.dps = 30

    def g(s):
        d = [mpmath.mpf(start[i]) + s * direction[i] - mpmath.mpf(x[i]) for i in range(3)]
        r2 = sum(v * v for v in d)
        return max(d[2], 0) * d[2] / r2**2  # n . d = d_z, -n_L . d = d_z

    foot = min(max(x[0], interval[0]), interval[1])  # where g peaks
    truth = float(mpmath.quad(g, sorted({interval[0], foot, interval[1]})))
    d0 = start - x
    p = d0 @ direction
    perp = d0 - p * direction
    c2 = perp @ perp
    height = -light_normal @ d0
    k_cos, k_sin = height * (normal @ perp) / c2**1.5, height * (normal @ direction) / c2
    args = [jnp.asarray(v, jnp.float64) for v in (interval[0], interval[1], p, np.sqrt(c2), c2, k_cos, k_sin)]
    got = float(bd._interval_integral(*args))
    assert abs(got - truth) <= 1e-12 * abs(truth)


# ------------------------------------------------------------------ the derivative

@pytest.mark.parametrize("name", RECT_SCENES)
def test_size_derivative_against_differences_and_the_clipping_kernel(name):
    """Central differences of the value (to their truncation error), and the clipping kernel's own
    derivative, a different algorithm (clip, then differentiate the contour sum), to rounding."""
    scene = examples.PENUMBRA_SCENES[name]()
    points = random_points(1000, seed=1)
    got = np.asarray(_boundary_jacobian(scene, points))
    assert np.all(np.isfinite(got))
    ref = np.asarray(_careful_jacobian(scene, points))
    assert np.max(np.abs(got - ref)) <= 1e-12 * np.max(np.abs(ref))
    h = 1e-6
    fd = np.stack([(np.asarray(_careful_value(scene, points, scene.light.size + h * e))
                    - np.asarray(_careful_value(scene, points, scene.light.size - h * e))) / (2 * h)
                   for e in np.eye(2)], axis=-1)
    assert np.max(np.abs(got - fd)) <= 1e-7 * np.max(np.abs(fd))


def test_value_unchanged_and_transformations_agree():
    """render.irradiance's value is the clipping kernel's; jacfwd (vmap of jvp) and grad agree; a
    direction the boundary integral does not cover (the light's centre and the occluder moved
    together) goes through the clipping kernel's derivative, checked by central differences."""
    scene = examples.rotated_blocker()
    points = random_points(400, seed=3)

    def e(size, shift=jnp.zeros(3)):
        light = dataclasses.replace(scene.light, size=size, center=scene.light.center + shift)
        occluder = dataclasses.replace(scene.occluders[0], center=scene.occluders[0].center + 0.5 * shift)
        return render.irradiance(dataclasses.replace(scene, light=light, occluders=(occluder,)), points)

    size = scene.light.size
    value = np.asarray(jax.jit(e)(size))
    careful = float(scene.light.radiance) * np.asarray(_careful_value(scene, points, size))
    assert np.max(np.abs(value - careful)) <= 1e-14 * np.max(careful)

    jac = np.asarray(jax.jit(jax.jacfwd(e))(size))
    weights = np.linspace(0.5, 1.5, points.shape[0])
    by_grad = np.asarray(jax.jit(jax.grad(lambda s: jnp.sum(jnp.asarray(weights) * e(s))))(size))
    np.testing.assert_allclose(by_grad, weights @ jac, rtol=1e-12)

    h = 1e-6
    tangent = jnp.asarray([0.3, -0.2, 0.1])
    got = np.asarray(jax.jit(lambda: jax.jvp(lambda w: e(size, w), (jnp.zeros(3),), (tangent,))[1])())
    moved = jax.jit(lambda w: e(size, w))
    fd = (np.asarray(moved(h * tangent)) - np.asarray(moved(-h * tangent))) / (2 * h)
    assert np.max(np.abs(got - fd)) <= 1e-6 * np.max(np.abs(fd))


def _hard_scenes():
    """Sliver lights, lights millimetres above the receiver, far points on the edges' extensions."""
    rng = np.random.default_rng(7)
    scenes = []
    for k in range(24):
        side = 10.0 ** rng.uniform(-5, 1, 2)
        height = 10.0 ** rng.uniform(-3, 2)
        tilt = np.radians(rng.uniform(0, 80))
        n = np.array([0.0, np.sin(tilt), -np.cos(tilt)])
        u = np.array([1.0, 0.0, 0.0])
        light = RectLight(center=jnp.asarray([0.0, 0.0, height]), normal=jnp.asarray(n), u_axis=jnp.asarray(u),
                          size=jnp.asarray(side), radiance=jnp.asarray(1.0))
        occluders = ()
        if k % 2:
            q = 0.5 * height
            occluders = (QuadOccluder(center=jnp.asarray([0.2 * height, 0.1 * height, q]),
                                      normal=jnp.asarray([0.0, 0.0, 1.0]), u_axis=jnp.asarray([1.0, 0.0, 0.0]),
                                      size=jnp.asarray([0.5 * height, 0.4 * height])),)
        scene = Scene(light, examples.default_receiver(jnp.float64), occluders)
        # near corners, on the edges' extensions, and up to 1000 heights away
        corners = np.asarray(rectangle_corners(light.center, light.normal, light.u_axis, light.size))
        spots = [np.array([0.0, 0.0, 0.0])]
        for c in corners:
            for reach in (1e-3, 1.0, 30.0, 1000.0):
                spots.append(np.array([c[0] * (1 + reach), c[1], 0.0]))
                spots.append(np.array([c[0], c[1] * (1 + reach) + reach * height, 0.0]))
        scenes.append((scene, jnp.asarray(np.stack(spots))))
    return scenes


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_hard_configurations_finite(dtype):
    for scene, points in _hard_scenes():
        scene = jax.tree_util.tree_map(lambda a: a.astype(dtype), scene)
        got = np.asarray(_boundary_jacobian(scene, points.astype(dtype)))
        assert np.all(np.isfinite(got)), scene.light.size


def test_hard_configurations_against_the_clipping_kernel():
    worst = 0.0
    for scene, points in _hard_scenes():
        got = np.asarray(_boundary_jacobian(scene, points))
        ref = np.asarray(_careful_jacobian(scene, points))
        scale = np.max(np.abs(ref), axis=0)
        worst = max(worst, float(np.max(np.abs(got - ref) / np.where(scale > 0, scale, 1.0))))
    assert worst <= 1e-9
