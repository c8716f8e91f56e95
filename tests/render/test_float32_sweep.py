"""float32 on random hard scenes (tests/render/random_scenes.py: sliver lights, lights millimetres
above the receiver, grazing tilts, far points, points under corners and on edge extensions, half
with a blocker): every value and every forward-mode gradient entry finite. The accuracy per regime
is measured by bench/float32_sweep.py (README, Rendering)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tests.render.random_scenes import irradiance_and_jacobian, random_case


def test_float32_values_and_gradients_finite_on_random_hard_scenes():
    rng = np.random.default_rng(11)
    run = jax.jit(irradiance_and_jacobian)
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
