"""float32 on random hard scenes (tests/render/random_scenes.py: sliver lights, lights millimetres
above the receiver, grazing tilts, far points, points under corners and on edge extensions, half
with a blocker): every value and every forward-mode gradient entry finite. The accuracy per regime
is measured by bench/float32_sweep.py (README, Rendering)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import render
from tests.render.random_scenes import random_case


def _irradiance_and_jacobian(scene, points):
    def irradiance(size, center, occluder_center):
        light = dataclasses.replace(scene.light, size=size, center=center)
        occluders = tuple(dataclasses.replace(o, center=occluder_center) for o in scene.occluders)
        return render.irradiance(dataclasses.replace(scene, light=light, occluders=occluders), points)

    occluder_center = scene.occluders[0].center if scene.occluders else jnp.zeros(3, points.dtype)
    args = (scene.light.size, scene.light.center, occluder_center)
    return irradiance(*args), jax.jacfwd(irradiance, argnums=(0, 1, 2))(*args)


def test_float32_values_and_gradients_finite_on_random_hard_scenes():
    rng = np.random.default_rng(11)
    run = jax.jit(_irradiance_and_jacobian)
    bad = []
    for k in range(60):
        scene, points, regimes = random_case(rng, occluded=bool(k % 2))
        scene32 = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32), scene)
        value, jacobian = run(scene32, jnp.asarray(points, jnp.float32))
        assert value.dtype == jnp.float32
        leaves = [np.asarray(value)] + [np.asarray(j) for j in jacobian]
        count = sum(int(np.sum(~np.isfinite(leaf))) for leaf in leaves)
        if count:
            bad.append((k, regimes, count))
    assert bad == [], bad
