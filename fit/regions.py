"""Where in a frame the scene's structures are: patch borders, occluder silhouettes, penumbrae.

Used to say where a fit's excess residuals lie (:mod:`fit.goodness`).
Every map is (ny, nx) bool over the capture's values, computed at the
values' centres from each pose's fitted scene, and or'ed over the poses.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from fit.goodness import EDGE_RADIUS_PX, near
from render.camera import pixel_to_receiver
from render.irradiance import irradiance
from render.raytrace import visible
from render.scene import albedo_at, receiver_points

PENUMBRA_RANGE = (0.02, 0.98)  # [1]: E / E_unoccluded between these is penumbra


@jax.jit
def _irradiance_pair(scene, points):
    return irradiance(scene, points), irradiance(dataclasses.replace(scene, occluders=()), points)


def _points(capture, scene, pose):
    receiver = scene.receiver
    if capture.homographies is None:
        x, y, _ = capture.ideal_values()
        _, points, hits = pixel_to_receiver(capture.camera, receiver, jnp.asarray(x), jnp.asarray(y))
        points = jnp.where(hits[..., None], points, receiver.origin)
        origin = jnp.broadcast_to(capture.camera.position, points.shape)
        seen = np.asarray(hits & visible(scene.occluders, origin, points))
        return points, seen
    st = capture.receiver_st()[pose]
    return receiver_points(receiver, jnp.asarray(st[..., 0]), jnp.asarray(st[..., 1])), np.ones(capture.x_px.shape, bool)


def region_maps(capture, scenes) -> dict:
    """name -> (ny, nx) bool: "patch borders" and "occluder silhouettes" (within EDGE_RADIUS_PX of
    a change of what the value's centre sees) and "penumbra" (E between PENUMBRA_RANGE of its
    unoccluded value)."""
    shape = capture.x_px.shape
    borders, silhouettes, penumbra = (np.zeros(shape, bool) for _ in range(3))
    for pose, scene in enumerate(scenes):
        receiver = scene.receiver
        count = receiver.patch_albedos.shape[0]
        points, seen = _points(capture, scene, pose)
        if count:
            labels = dataclasses.replace(receiver, albedo=jnp.asarray(-1.0, receiver.origin.dtype),
                                         patch_albedos=jnp.arange(count, dtype=receiver.origin.dtype))
            borders |= near(np.asarray(albedo_at(labels, points)), EDGE_RADIUS_PX)
        if scene.occluders:
            silhouettes |= near(seen, EDGE_RADIUS_PX)
            shadowed, unoccluded = (np.asarray(e) for e in _irradiance_pair(scene, points))
            ratio = shadowed / np.where(unoccluded > 0, unoccluded, 1.0)
            penumbra |= (ratio > PENUMBRA_RANGE[0]) & (ratio < PENUMBRA_RANGE[1]) & seen
    maps = {"patch borders": borders, "occluder silhouettes": silhouettes, "penumbra": penumbra}
    return {name: m for name, m in maps.items() if m.any()}
