"""Exact shadows of disk lights (render.disk_shadow) against an independent polar quadrature,
limits, the old polygon approximation's bound, and float64 finite differences."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

import render
from render import examples
from render.scene import DiskLight, QuadOccluder
from render.shadow import occluder_corners
from tests.render import reference

exact = jax.jit(render.irradiance)


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def tilted_disk_scene():
    """A disk light tilted 25 degrees, off-centre, over a rotated rectangular blocker."""
    base = examples.disk_light_blocker()
    light = DiskLight(center=jnp.array([0.1, -0.05, 1.1]), normal=jnp.asarray(_unit([0.3, 0.2, -1.0])),
                      radius=jnp.asarray(0.25), radiance=jnp.asarray(50.0))
    blocker = QuadOccluder(center=jnp.array([0.0, 0.05, 0.55]), normal=jnp.asarray(_unit([0.1, 0.0, 1.0])),
                           u_axis=jnp.asarray(_unit([np.cos(0.4), np.sin(0.4), -0.1 * np.cos(0.4)])),
                           size=jnp.array([0.35, 0.2]))
    return dataclasses.replace(base, light=light, occluders=(blocker,))


def two_blocker_disk_scene():
    """A disk light over two overlapping blockers at different heights (inclusion-exclusion)."""
    base = examples.disk_light_blocker()
    z = jnp.array([0.0, 0.0, 1.0])
    first = QuadOccluder(center=jnp.array([0.05, 0.0, 0.55]), normal=z, u_axis=jnp.array([np.cos(0.3), np.sin(0.3), 0.0]),
                         size=jnp.array([0.3, 0.25]))
    second = QuadOccluder(center=jnp.array([-0.1, 0.08, 0.3]), normal=z, u_axis=jnp.array([1.0, 0.0, 0.0]),
                          size=jnp.array([0.25, 0.2]))
    return dataclasses.replace(base, occluders=(first, second))


SCENES = {"example": examples.disk_light_blocker, "tilted": tilted_disk_scene, "two blockers": two_blocker_disk_scene}


def penumbra(scene, count, seed=0):
    """Receiver points (count, 3) where 0.05 E_free < E < 0.99 E_free, and E, E_free there.

    Spread evenly over the sorted E / E_free, so that deep and light penumbra
    are both sampled whatever the last bits of E (a random draw from the
    penumbra changed with them).
    """
    rng = np.random.default_rng(seed)
    candidates = jnp.asarray(np.c_[rng.uniform(-1.0, 1.0, (20000, 2)), np.zeros(20000)])
    e = np.asarray(exact(scene, candidates))
    free = np.asarray(exact(dataclasses.replace(scene, occluders=()), candidates))
    inside = np.flatnonzero((e > 0.05 * free) & (e < 0.99 * free))
    inside = inside[np.argsort(e[inside] / free[inside])]
    chosen = inside[np.round(np.linspace(0, inside.size - 1, count)).astype(int)]
    return np.asarray(candidates)[chosen], e[chosen], free[chosen]


@pytest.mark.parametrize("name", sorted(SCENES))
def test_exact_disk_shadow_against_polar_quadrature(name):
    """E = E_free - L * (blocked part) agrees with the polar quadrature of the projected occluders
    to 1e-12 of E on penumbra points, deep penumbra included. Order 320: at order 160 the
    quadrature is 1e-9 off at some points (measured at (-0.473, 0.225) of the tilted scene, where
    orders 320, 640 and 1280 and the renderer agree to 2e-15)."""
    scene = SCENES[name]()
    points, e, free = penumbra(scene, 100 if name == "example" else 60)
    light = scene.light
    corners = [np.asarray(occluder_corners(o)) for o in scene.occluders]
    blocked = np.array([float(light.radiance) * reference.disk_blocked_polar(
        light.center, light.normal, float(light.radius), corners, x, [0.0, 0.0, 1.0], order=320) for x in points])
    error = np.abs((free - e) - blocked) / e
    assert np.min(e / free) < 0.2 and np.max(e / free) > 0.9  # deep and light penumbra both sampled
    assert np.max(error) <= 1e-12, (np.max(error), points[np.argmax(error)])


def test_the_reference_sees_a_wrong_radius():
    """The comparison can fail: a disk 1e-9 larger in the reference is detected."""
    scene = examples.disk_light_blocker()
    points, e, free = penumbra(scene, 10, seed=4)
    light = scene.light
    corners = [np.asarray(occluder_corners(o)) for o in scene.occluders]
    blocked = np.array([float(light.radiance) * reference.disk_blocked_polar(
        light.center, light.normal, float(light.radius) * (1 + 1e-9), corners, x, [0.0, 0.0, 1.0]) for x in points])
    assert np.max(np.abs((free - e) - blocked) / e) > 1e-11


def test_limits_umbra_and_out_of_reach():
    """A blocker far wider than the disk, just under it: exactly 0 beneath; one far aside:
    exactly the unoccluded closed form."""
    base = examples.disk_light_blocker()
    z = jnp.array([0.0, 0.0, 1.0])
    wide = QuadOccluder(center=jnp.array([0.0, 0.0, 0.9]), normal=z, u_axis=jnp.array([1.0, 0.0, 0.0]),
                        size=jnp.array([2.0, 2.0]))
    aside = QuadOccluder(center=jnp.array([5.0, 5.0, 0.5]), normal=z, u_axis=jnp.array([1.0, 0.0, 0.0]),
                         size=jnp.array([0.3, 0.3]))
    points = jnp.asarray(np.c_[np.random.default_rng(2).uniform(-0.3, 0.3, (64, 2)), np.zeros(64)])
    assert np.all(np.asarray(exact(dataclasses.replace(base, occluders=(wide,)), points)) == 0.0)
    free = np.asarray(exact(dataclasses.replace(base, occluders=()), points))
    assert np.array_equal(np.asarray(exact(dataclasses.replace(base, occluders=(aside,)), points)), free)


def test_covering_blocker_without_covering_the_cover_polygon():
    """A blocker that hides the whole disk but not the square around it (the umbra test's
    polygon): the kernel's own full-cover case gives 0 to rounding."""
    base = examples.disk_light_blocker()
    r = float(base.light.radius)
    # At height 0.9 from a point at the origin, a square of half-side 1.2 r * 0.9 hides a disk
    # of radius r at height 1 but not the corners of its circumscribed square (r sqrt 2).
    blocker = QuadOccluder(center=jnp.array([0.0, 0.0, 0.9]), normal=jnp.array([0.0, 0.0, 1.0]),
                           u_axis=jnp.array([1.0, 0.0, 0.0]), size=jnp.array([2.4 * r * 0.9] * 2))
    scene = dataclasses.replace(base, occluders=(blocker,))
    point = jnp.zeros((1, 3))
    free = float(exact(dataclasses.replace(base, occluders=()), point)[0])
    assert abs(float(exact(scene, point)[0])) <= 1e-13 * free


def test_polygon_approximation_within_its_bound():
    """The equal-area 32-gon, now asked for explicitly, stays within disk_shadow_error_bound of
    the exact shadow, and the bound is below 2 % of E_free."""
    scene = examples.disk_light_blocker()
    points, e, free = penumbra(scene, 200, seed=1)
    approx = np.asarray(jax.jit(functools.partial(render.irradiance, disk_shadow_sides=32))(scene, jnp.asarray(points)))
    bound = np.asarray(render.disk_shadow_error_bound(scene, jnp.asarray(points), 32))
    assert np.all(np.abs(approx - e) <= bound)
    assert np.all(bound < 0.02 * free)
    assert np.max(np.abs(approx - e) / free) > 1e-7  # the approximation is not the exact path


def test_gradients_against_finite_differences():
    """d E / d (radius, light centre, blocker centre) at penumbra points against float64 central
    differences."""
    scene = tilted_disk_scene()
    points, _, _ = penumbra(scene, 6, seed=5)
    points = jnp.asarray(points)

    def energy(params):
        radius, center, blocker_center = params
        light = dataclasses.replace(scene.light, radius=radius, center=center)
        blocker = dataclasses.replace(scene.occluders[0], center=blocker_center)
        return render.irradiance(dataclasses.replace(scene, light=light, occluders=(blocker,)), points)

    params = (scene.light.radius, scene.light.center, scene.occluders[0].center)
    jac = jax.jit(jax.jacfwd(energy))(params)
    flat, unflatten = jax.flatten_util.ravel_pytree(params)
    analytic = np.concatenate([np.asarray(j).reshape(points.shape[0], -1) for j in jac], axis=1)
    fn = jax.jit(lambda f: energy(unflatten(f)))
    h = 1e-6
    for k in range(flat.shape[0]):
        step = jnp.zeros_like(flat).at[k].set(h)
        numeric = (np.asarray(fn(flat + step)) - np.asarray(fn(flat - step))) / (2 * h)
        scale = np.max(np.abs(numeric)) + 1e-3 * float(np.max(np.asarray(fn(flat))))
        assert np.all(np.isfinite(analytic[:, k]))
        np.testing.assert_allclose(analytic[:, k], numeric, rtol=0, atol=2e-6 * scale, err_msg=f"parameter {k}")


def test_float32_values_and_gradients():
    """In float32 the exact disk shadow stays float32, within 1e-4 of float64 on penumbra points
    (relative to E_free), with finite gradients."""
    scene = examples.disk_light_blocker()
    points, e, free = penumbra(scene, 50, seed=6)
    scene32 = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32), scene)
    e32 = exact(scene32, jnp.asarray(points, jnp.float32))
    assert e32.dtype == jnp.float32
    assert np.max(np.abs(np.asarray(e32, np.float64) - e) / free) < 1e-4
    def total(radius, center):
        light = dataclasses.replace(scene32.light, radius=radius, center=center)
        return jnp.sum(render.irradiance(dataclasses.replace(scene32, light=light), jnp.asarray(points, jnp.float32)))

    leaves = jax.jit(jax.grad(total, argnums=(0, 1)))(scene32.light.radius, scene32.light.center)
    assert all(leaf.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(leaf))) for leaf in leaves)
