"""Random hard scenes (tests/render/random_scenes.py: sliver lights, lights millimetres above the
receiver, grazing tilts, far points, points under corners and on edge extensions, half with a
blocker): every value and every forward-mode gradient entry finite, in float32 and in float64.
The default run takes 60 scenes per dtype; the long run (``make validate``, marked
``validation``) 10 000 per dtype, 640 000 configurations. The accuracy per regime is measured by
bench/float32_sweep.py (README, Rendering)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.render.random_scenes import irradiance_and_jacobian, random_case


@functools.lru_cache(maxsize=None)
def _run():
    return jax.jit(irradiance_and_jacobian)


def _non_finite_scenes(dtype, scenes: int, seed: int):
    """(scene index, regimes, count of non-finite values and gradient entries) of each scene with any."""
    rng = np.random.default_rng(seed)
    bad = []
    for k in range(scenes):
        scene, points, regimes = random_case(rng, occluded=bool(k % 2))
        scene = jax.tree_util.tree_map(lambda a: a.astype(dtype), scene)
        value, jacobian = _run()(scene, jnp.asarray(points, dtype))
        assert value.dtype == dtype
        leaves = [np.asarray(value)] + [np.asarray(j) for j in jacobian]
        count = sum(int(np.sum(~np.isfinite(leaf))) for leaf in leaves)
        if count:
            bad.append((k, regimes, count))
    return bad


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64], ids=["f32", "f64"])
def test_values_and_gradients_finite_on_random_hard_scenes(dtype):
    assert _non_finite_scenes(dtype, 60, seed=11) == []


@pytest.mark.validation
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64], ids=["f32", "f64"])
def test_values_and_gradients_finite_on_ten_thousand_random_hard_scenes(dtype):
    assert _non_finite_scenes(dtype, 10_000, seed=12) == []
