"""Random hard scenes for float32 sweeps (helpers, not tests): bench/float32_sweep.py and
tests/render/test_float32_sweep.py draw them the same way."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import render

from render.scene import QuadOccluder, RectLight, Scene, default_receiver


def _rotation(axis, angle):
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def random_case(rng, occluded: bool):
    """(scene (float64), points (64, 3), regime labels) of one hard random configuration."""
    side = 10 ** rng.uniform(-5, 2, 2)
    height = 10 ** rng.uniform(-4, 3)
    tilt = np.radians(rng.uniform(0, 89.9))
    normal = _rotation([1.0, 0.3, 0.0], tilt) @ np.array([0.0, 0.0, -1.0])
    u = np.cross(normal, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    center = np.array([rng.uniform(-1, 1) * height, rng.uniform(-1, 1) * height, height])
    light = RectLight(center=jnp.asarray(center), normal=jnp.asarray(normal), u_axis=jnp.asarray(u),
                      size=jnp.asarray(side), radiance=jnp.asarray(10.0))
    occluders = ()
    if occluded:
        where = center * rng.uniform(0.2, 0.8)
        where[2] = height * rng.uniform(0.1, 0.9)
        occluders = (QuadOccluder(center=jnp.asarray(where), normal=jnp.array([0.0, 0.0, 1.0]),
                                  u_axis=jnp.array([1.0, 0.0, 0.0]), size=jnp.asarray(side * rng.uniform(0.3, 2, 2))),)
    scale = max(height, side.max())
    kind = int(rng.integers(0, 5))
    points = np.c_[rng.uniform(-3, 3, (64, 2)) * scale + center[:2] * (kind == 0), np.zeros(64)]
    if kind == 2:
        points[:, :2] *= 100
    corners = np.array([center + a * side[0] / 2 * u + b * side[1] / 2 * v for a in (-1, 1) for b in (-1, 1)])
    if kind == 3:
        pick = corners[rng.integers(0, 4, 64)]
        points = np.c_[pick[:, :2] + rng.normal(size=(64, 2)) * 10 ** rng.uniform(-9, -3, (64, 1)) * scale, np.zeros(64)]
    if kind == 4:
        a, b = corners[rng.integers(0, 4, 64)], corners[rng.integers(0, 4, 64)]
        points = np.c_[a[:, :2] + rng.uniform(-1000, 1000, (64, 1)) * (b[:, :2] - a[:, :2]), np.zeros(64)]
    regimes = []
    if side.min() < 1e-3 * side.max():
        regimes.append("sliver light (sides 1:1000 or more)")
    if height < 1e-2 * max(side.max(), 1e-2):
        regimes.append("light near the receiver (height < 1e-2 of its size)")
    if np.degrees(tilt) > 80:
        regimes.append("grazing tilt (> 80 deg)")
    if kind == 2:
        regimes.append("far field (up to 300 sizes away)")
    if occluded:
        regimes.append("occluded (a quad blocker)")
    return Scene(light, default_receiver(jnp.float64), occluders), points, regimes


def irradiance_and_jacobian(scene, points):
    """(E, (dE/dsize, dE/dcenter, dE/d occluder centre)) at the points, forward mode as the fits take it."""
    def irradiance(size, center, occluder_center):
        light = dataclasses.replace(scene.light, size=size, center=center)
        occluders = tuple(dataclasses.replace(o, center=occluder_center) for o in scene.occluders)
        return render.irradiance(dataclasses.replace(scene, light=light, occluders=occluders), points)

    occluder_center = scene.occluders[0].center if scene.occluders else jnp.zeros(3, points.dtype)
    args = (scene.light.size, scene.light.center, occluder_center)
    return irradiance(*args), jax.jacfwd(irradiance, argnums=(0, 1, 2))(*args)
