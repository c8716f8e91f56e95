"""Exact occluded irradiance (render.shadow) against independent truth.

Truth here is Monte Carlo with hard shadow rays (render.montecarlo, its own
visibility code in render.raytrace), float64 central finite differences,
and the closed-form unoccluded irradiance in limits (no occluder in reach,
umbra). The Monte Carlo estimators themselves are checked against mpmath
closed forms in test_montecarlo.py.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render
from render import examples
from render.montecarlo import irradiance_mc
from render.scene import PolygonOccluder, QuadOccluder, RectLight, Scene, box_from_corners

# Every evaluation is padded to PADDED points (with points far out on the
# receiver, which no occluder reaches) so that one compilation per scene
# structure serves all tests.
PADDED = 4096
_exact = jax.jit(render.irradiance)
_directional = jax.jit(lambda scene, tangent, points: jax.jvp(lambda s: render.irradiance(s, points),
                                                              (scene,), (tangent,))[1])


def _padded(scene, points):
    points = jnp.asarray(points)
    far = scene.receiver.origin + 1e3 * (scene.receiver.u_axis + scene.receiver.v_axis)
    count = points.shape[0]
    assert count <= PADDED
    filler = jnp.broadcast_to(far.astype(points.dtype), (PADDED - count, 3))
    return jnp.concatenate([points, filler]), count


def exact(scene, points):
    padded, count = _padded(scene, points)
    return _exact(scene, padded)[:count]


def directional(scene, tangent, points):
    """Forward-mode derivative of E at points along a tangent scene."""
    padded, count = _padded(scene, points)
    return _directional(scene, tangent, padded)[:count]


def f64(values):
    """A strongly typed float64 array (weakly typed scalars would compile anew)."""
    return jnp.asarray(np.asarray(values, np.float64))


def unoccluded(scene):
    return dataclasses.replace(scene, occluders=())


def penumbra_points(scene, count=10, seed=0):
    """Receiver points where 0.02 E_free < E < 0.98 E_free (in the penumbra)."""
    rng = np.random.default_rng(seed)
    candidates = np.c_[rng.uniform(-0.8, 0.8, (PADDED, 2)), np.zeros(PADDED)]
    e = np.asarray(exact(scene, jnp.asarray(candidates)))
    free = np.asarray(exact(unoccluded(scene), jnp.asarray(candidates)))
    inside = np.flatnonzero((e > 0.02 * free) & (e < 0.98 * free))
    assert inside.size >= count, "scene has too few penumbra points"
    return jnp.asarray(candidates[rng.choice(inside, count, replace=False)])


SCENES = dict(examples.PENUMBRA_SCENES, polygon=examples.polygon_light_blocker)


@pytest.mark.parametrize("name", list(SCENES))
def test_exact_agrees_with_stratified_monte_carlo(name):
    """Within the 4-sigma band of 32 independent stratified runs (4096 samples)."""
    scene = SCENES[name]()
    points = penumbra_points(scene, 12)
    e = np.asarray(exact(scene, points))
    runs = np.stack([np.asarray(irradiance_mc(scene, points, "stratified", 4096, jax.random.key(seed)))
                     for seed in range(32)])
    mean, sigma = runs.mean(axis=0), runs.std(axis=0, ddof=1) / np.sqrt(len(runs))
    assert np.all(sigma > 0)
    assert np.all(np.abs(e - mean) <= 4 * sigma), np.max(np.abs(e - mean) / sigma)


def test_disk_light_shadow_against_monte_carlo():
    """A disk's exact shadow (render.disk_shadow) agrees with stratified Monte Carlo within 4
    sigma on penumbra points (its polygon approximation: tests/render/test_disk_shadow.py)."""
    scene = examples.disk_light_blocker()
    points = penumbra_points(scene, 6)
    e = np.asarray(exact(scene, points))
    runs = np.stack([np.asarray(irradiance_mc(scene, points, "stratified", 4096, jax.random.key(seed)))
                     for seed in range(32)])
    mean, sigma = runs.mean(axis=0), runs.std(axis=0, ddof=1) / np.sqrt(len(runs))
    assert np.all(sigma > 0)
    assert np.all(np.abs(e - mean) <= 4 * sigma), np.max(np.abs(e - mean) / sigma)


# --- Monte Carlo on the penumbra, against the exact estimator -------------------------

METHODS = ("uniform", "stratified", "sobol", "solid-angle")


@pytest.fixture(scope="module")
def rotated_penumbra():
    scene = examples.rotated_blocker()
    points = penumbra_points(scene, 8, seed=3)
    return scene, points, np.asarray(exact(scene, points))


@pytest.mark.parametrize("method", METHODS)
def test_monte_carlo_unbiased_on_penumbra(method, rotated_penumbra):
    scene, points, truth = rotated_penumbra
    runs = np.stack([np.asarray(irradiance_mc(scene, points, method, 64, jax.random.key(100 + s)))
                     for s in range(64)])
    standard_error = runs.std(axis=0, ddof=1) / np.sqrt(len(runs))
    assert np.all(np.abs(runs.mean(axis=0) - truth) <= 4 * standard_error)


def rms_slope(scene, points, truth, method, sizes, seeds=16):
    errors = []
    for n in sizes:
        runs = np.stack([np.asarray(irradiance_mc(scene, points, method, n, jax.random.key(1000 + s)))
                         for s in range(seeds)])
        errors.append(np.sqrt(np.mean(((runs - truth) / truth) ** 2)))
    return np.polyfit(np.log(sizes), np.log(errors), 1)[0]


@pytest.mark.parametrize("method, low, high", [("uniform", -0.6, -0.4), ("stratified", -1.0, -0.65),
                                               ("sobol", -1.0, -0.65), ("solid-angle", -0.6, -0.4)])
def test_monte_carlo_convergence_rate_on_penumbra(method, low, high, rotated_penumbra):
    """RMS relative error against N: slope ~ -0.5 for i.i.d. samples, at most
    -0.65 for stratified and Sobol (the visibility edge caps them near -0.75)."""
    scene, points, truth = rotated_penumbra
    slope = rms_slope(scene, points, truth, method, [16, 64, 256, 1024, 4096])
    assert low <= slope <= high, slope


# --- gradients ---------------------------------------------------------------------


def _with(scene, path, value):
    """Scene with the leaf at ``path`` (e.g. ("light", "size")) replaced."""
    if len(path) == 1:
        return dataclasses.replace(scene, **{path[0]: value})
    head, *rest = path
    if head == "occluders":
        index, *rest = rest
        occluders = list(scene.occluders)
        occluders[index] = _with_obj(occluders[index], rest, value)
        return dataclasses.replace(scene, occluders=tuple(occluders))
    return dataclasses.replace(scene, **{head: _with_obj(getattr(scene, head), rest, value)})


def _with_obj(obj, path, value):
    return dataclasses.replace(obj, **{path[0]: value})


def _get(scene, path):
    obj = scene
    for key in path:
        obj = obj[key] if isinstance(key, int) else getattr(obj, key)
    return obj


GRADIENT_CASES = [
    ("rotated", ("light", "size")),
    ("rotated", ("light", "center")),
    ("rotated", ("occluders", 0, "center")),
    ("rotated", ("occluders", 0, "size")),
    ("overlapping", ("light", "size")),
    ("overlapping", ("occluders", 1, "center")),
    ("overlapping", ("occluders", 0, "size")),
    ("tilted-box", ("occluders", 0, "center")),
    ("tilted-box", ("occluders", 0, "size")),
    ("tilted-light", ("light", "center")),
]


def _tangent(scene, path, direction):
    """A tangent scene: zero everywhere except ``direction`` at ``path``."""
    zero = jax.tree_util.tree_map(jnp.zeros_like, scene)
    return _with(zero, path, jnp.asarray(direction, _get(scene, path).dtype))


@pytest.mark.parametrize("name, path", GRADIENT_CASES, ids=[f"{n}-{'.'.join(map(str, p))}" for n, p in GRADIENT_CASES])
def test_gradient_matches_central_differences(name, path):
    """d E / d parameter, every component, at penumbra points against float64
    central differences: scale-aware relative error <= 1e-6."""
    scene = SCENES[name]()
    points = penumbra_points(scene, 4, seed=7)
    value = np.asarray(_get(scene, path), np.float64)
    h = 1e-6
    derivatives, differences = [], []
    for k in range(value.size):
        step = np.zeros(value.size)
        step[k] = 1.0
        step = step.reshape(value.shape)
        derivatives.append(np.asarray(directional(scene, _tangent(scene, path, step), points)))
        up = np.asarray(exact(_with(scene, path, jnp.asarray(value + h * step)), points))
        down = np.asarray(exact(_with(scene, path, jnp.asarray(value - h * step)), points))
        differences.append((up - down) / (2 * h))
    derivatives, differences = np.array(derivatives), np.array(differences)
    scale = np.max(np.abs(derivatives)) + np.max(np.abs(differences))
    assert scale > 0
    assert np.all(np.abs(derivatives - differences) <= 1e-6 * scale), (derivatives, differences)


def test_reverse_mode_gradient_matches_central_differences(rotated_penumbra):
    """jax.grad (what a fitter calls) of sum E over penumbra points, with
    respect to the occluder's centre and the light's size."""
    scene, points, _ = rotated_penumbra

    def total(occluder_center, light_size):
        occluder = dataclasses.replace(scene.occluders[0], center=occluder_center)
        light = dataclasses.replace(scene.light, size=light_size)
        return jnp.sum(render.irradiance(Scene(light, scene.receiver, (occluder,)), points))

    args = (scene.occluders[0].center, scene.light.size)
    grads = jax.jit(jax.grad(total, argnums=(0, 1)))(*args)
    f = jax.jit(total)
    h = 1e-6
    for which, grad in enumerate(grads):
        for k in range(grad.shape[0]):
            up = [np.asarray(a, np.float64).copy() for a in args]
            down = [np.asarray(a, np.float64).copy() for a in args]
            up[which][k] += h
            down[which][k] -= h
            fd = (float(f(*map(jnp.asarray, up))) - float(f(*map(jnp.asarray, down)))) / (2 * h)
            scale = np.max(np.abs(np.asarray(grad))) + abs(fd)
            assert abs(float(grad[k]) - fd) <= 1e-6 * scale, (which, k, float(grad[k]), fd)


def test_hard_visibility_monte_carlo_has_zero_geometry_gradient(rotated_penumbra):
    """The occluder-position derivative of hard-visibility Monte Carlo is
    exactly 0 at penumbra points, where the exact one is not: the fitter must
    not use Monte Carlo for geometry."""
    scene, points, _ = rotated_penumbra
    path = ("occluders", 0, "center")
    value = _get(scene, path)
    mc = jax.grad(lambda v: jnp.sum(irradiance_mc(_with(scene, path, v), points, "stratified", 256,
                                                  jax.random.key(0))))(value)
    assert np.all(np.asarray(mc) == 0)
    for k in range(3):
        step = np.eye(3)[k]
        true = np.asarray(directional(scene, _tangent(scene, path, step), points))
        if k < 2:  # sideways motion moves the penumbra
            assert np.max(np.abs(true)) > 1.0


# --- limits and model selection ----------------------------------------------------


def grid(n=24, half=0.9):
    s = (np.arange(n) + 0.5) / n * 2 * half - half
    x, y = np.meshgrid(s, s)
    return jnp.asarray(np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=-1))


def test_occluder_out_of_reach_changes_nothing():
    """Occluders behind the light, far to the side or below the receiver
    give exactly the unoccluded result, bit for bit."""
    base = examples.square_blocker()
    z = f64([0.0, 0.0, 1.0])
    behind = QuadOccluder(center=f64([0.0, 0.0, 1.5]), normal=z, u_axis=f64([1.0, 0, 0]), size=f64([2.0, 2.0]))
    aside = box_from_corners(f64([3.0, 3.0, 0.2]), f64([3.5, 3.4, 0.6]))
    below = QuadOccluder(center=f64([0.0, 0.0, -0.5]), normal=z, u_axis=f64([1.0, 0, 0]), size=f64([2.0, 2.0]))
    points = grid()
    free = np.asarray(exact(unoccluded(base), points))
    for unreachable in ((behind, aside), (below, aside)):
        scene = dataclasses.replace(base, occluders=unreachable)
        np.testing.assert_array_equal(np.asarray(exact(scene, points)), free)
    # With a real blocker, a far one changes nothing either.
    with_blocker = dataclasses.replace(base, occluders=base.occluders + (aside,))
    np.testing.assert_array_equal(np.asarray(exact(with_blocker, points)), np.asarray(exact(base, points)))


def test_umbra_is_exactly_zero_and_full_light_exactly_free():
    scene = examples.square_blocker()
    points = grid(40, 1.0)
    e = np.asarray(exact(scene, points))
    free = np.asarray(exact(unoccluded(scene), points))
    xy = np.asarray(points)[:, :2]
    # Umbra: |x|, |y| < 0.05 m (blocker 0.3 m at half height, light 0.5 m).
    umbra = np.all(np.abs(xy) < 0.045, axis=1)
    assert umbra.any() and np.all(e[umbra] == 0.0)
    # Fully lit: outside the 0.55 m half-width shadow.
    lit = np.any(np.abs(xy) > 0.56, axis=1)
    np.testing.assert_array_equal(e[lit], free[lit])
    assert np.all(e >= 0) and np.all(e <= free)


def test_scale_invariance_and_translation():
    """Scaling every length by s leaves E unchanged; translating everything too."""
    scene = examples.overlapping_blockers()
    points = penumbra_points(scene, 8)
    e = np.asarray(exact(scene, points))
    s, shift = 3.7, f64([0.3, -1.2, 0.7])

    def move(obj):
        fields = {}
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if f.name in ("center", "origin", "position"):
                v = s * v + shift
            elif f.name in ("size", "radius"):
                v = s * v
            fields[f.name] = v
        return dataclasses.replace(obj, **fields)

    moved = Scene(move(scene.light), move(scene.receiver), tuple(move(o) for o in scene.occluders))
    np.testing.assert_allclose(np.asarray(exact(moved, s * points + shift)), e, rtol=1e-10)


# --- hard cases: finite values and gradients ------------------------------------------



LIGHT = RectLight(center=f64([0.0, 0.0, 1.0]), normal=f64([0.0, 0.0, -1.0]),
                  u_axis=f64([1.0, 0.0, 0.0]), size=f64([0.5, 0.5]), radiance=f64(100.0))
Z = f64([0.0, 0.0, 1.0])
X_AXIS = f64([1.0, 0.0, 0.0])


def _hard_cases():
    receiver = render.default_receiver()
    cases = {}
    # Occluder edge x = 0.125 at z = 0.5 lies on the line from x = (0, y, 0)
    # to the light vertex (0.25, 0.25, 1): the plane through them.
    edge = QuadOccluder(center=f64([0.125 - 0.15, 0.125 - 0.15, 0.5]), normal=Z, u_axis=X_AXIS,
                        size=f64([0.3, 0.3]))
    cases["edge-through-vertex-ray"] = (Scene(LIGHT, receiver, (edge,)),
                                        f64([[0.0, 0.0, 0.0], [0.0, 0.1, 0.0], [0.1, 0.0, 0.0]]))
    # A vertical wall standing on the receiver; points on its foot and beside it.
    wall = QuadOccluder(center=f64([0.2, 0.0, 0.25]), normal=X_AXIS, u_axis=f64([0.0, 1.0, 0.0]),
                        size=f64([0.6, 0.5]))
    cases["touches-receiver"] = (Scene(LIGHT, receiver, (wall,)),
                                 f64([[0.2, 0.0, 0.0], [0.2, 0.3, 0.0], [0.2 + 1e-9, 0.0, 0.0],
                                            [0.2 - 1e-9, 0.1, 0.0], [0.5, 0.0, 0.0]]))
    # Coplanar with the light, covering half of it.
    coplanar = QuadOccluder(center=f64([0.125, 0.0, 1.0]), normal=Z, u_axis=X_AXIS,
                            size=f64([0.25, 0.5]))
    cases["coplanar-with-light"] = (Scene(LIGHT, receiver, (coplanar,)),
                                    f64([[0.0, 0.0, 0.0], [0.3, 0.2, 0.0], [-0.4, 0.1, 0.0]]))
    # Projection covers the whole light: umbra.
    cover = QuadOccluder(center=f64([0.0, 0.0, 0.6]), normal=Z, u_axis=X_AXIS, size=f64([0.6, 0.6]))
    cases["umbra"] = (Scene(LIGHT, receiver, (cover,)), f64([[0.0, 0.0, 0.0], [0.05, -0.02, 0.0]]))
    # Receiver points on occluders: a quad lying on the receiver, a box resting on it.
    floor = QuadOccluder(center=f64([0.0, 0.0, 0.0]), normal=Z, u_axis=X_AXIS, size=f64([0.4, 0.4]))
    box = box_from_corners(f64([-0.1, -0.1, 0.0]), f64([0.1, 0.1, 0.2]))
    on_points = f64([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.15, 0.15, 0.0], [0.1, 0.1, 0.0], [0.3, 0.0, 0.0]])
    cases["point-on-flat-occluder"] = (Scene(LIGHT, receiver, (floor,)), on_points)
    cases["point-on-box"] = (Scene(LIGHT, receiver, (box,)), on_points)
    # A polygon occluder whose vertex sits on a receiver point.
    tri = PolygonOccluder(vertices=f64([[0.3, 0.0, 0.0], [0.0, 0.2, 0.5], [-0.1, -0.2, 0.4]]))
    cases["vertex-on-point"] = (Scene(LIGHT, receiver, (tri,)), f64([[0.3, 0.0, 0.0], [0.0, 0.0, 0.0]]))
    return cases


HARD = _hard_cases()


@pytest.mark.parametrize("name", list(HARD))
def test_hard_cases_finite_values_and_gradients(name):
    scene, points = HARD[name]
    e = np.asarray(exact(scene, points))
    free = np.asarray(exact(unoccluded(scene), points))
    assert np.all(np.isfinite(e)) and np.all(e >= 0) and np.all(e <= free * (1 + 1e-12))

    rng = np.random.default_rng(0)
    for _ in range(2):
        # A random tangent over every leaf: a finite directional derivative
        # means no partial derivative is NaN or inf.
        leaves, tree = jax.tree_util.tree_flatten(scene)
        tangent = jax.tree_util.tree_unflatten(tree, [jnp.asarray(rng.normal(size=np.shape(x)), x.dtype)
                                                      for x in leaves])
        assert np.all(np.isfinite(np.asarray(directional(scene, tangent, points))))
    if name == "umbra":
        assert np.all(e == 0.0)
    if name == "coplanar-with-light":
        # The occluder in the light's plane hides the half of the light it covers.
        half = Scene(dataclasses.replace(LIGHT, center=f64([-0.125, 0.0, 1.0]), size=f64([0.25, 0.5])),
                     scene.receiver)
        np.testing.assert_allclose(e, np.asarray(exact(half, points)), rtol=1e-12)


def test_float32_finite_and_close_to_float64():
    scene64 = examples.overlapping_blockers(jnp.float64)
    scene32 = examples.overlapping_blockers(jnp.float32)
    points = penumbra_points(scene64, 8)
    e64 = np.asarray(exact(scene64, points))
    e32 = np.asarray(exact(scene32, points.astype(jnp.float32)))
    assert e32.dtype == np.float32
    free = np.asarray(exact(unoccluded(scene64), points))
    assert np.all(np.abs(e32 - e64) <= 1e-4 * free)


def test_many_sided_polygon_light_shadow_on_a_large_call():
    """A 24-sided polygon light over a blocker, in one call of more than LEAN_MIN_POINTS points:
    the fused kernel is not compiled for such a light (compiling its unrolled program for this
    call passed 10 GB and was stopped), and the values equal those of small calls (careful
    kernel) to rounding, with the umbra exactly 0."""
    from render import shadow
    from render.scene import PolygonLight

    sides = 24
    assert sides > shadow.LEAN_MAX_LIGHT_VERTICES
    angle = -2 * np.pi * np.arange(sides) / sides  # counter-clockwise about the downward normal
    vertices = np.stack([0.25 * np.cos(angle), 0.25 * np.sin(angle), np.full(sides, 1.0)], axis=1)
    base = examples.square_blocker()
    scene = dataclasses.replace(base, light=PolygonLight(vertices=f64(vertices), radiance=f64(50.0)))
    points = grid(96, 0.8)  # 9216 points
    assert points.shape[0] >= shadow.LEAN_MIN_POINTS
    large = np.asarray(_exact(scene, points))
    small = np.concatenate([np.asarray(exact(scene, points[k:k + 1024])) for k in range(0, points.shape[0], 1024)])
    np.testing.assert_allclose(large, small, rtol=0.0, atol=1e-13 * np.max(small))
    free = np.asarray(_exact(unoccluded(scene), points))
    assert np.any(large == 0.0) and np.any((large > 0) & (large < 0.99 * free)) and np.all(large <= free)
