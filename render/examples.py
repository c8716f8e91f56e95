"""Named example scenes with soft shadows, shared by tests, benchmarks and docs.

All share the receiver z = 0 (normal +z, albedo 0.8) and, unless stated,
a 0.5 m x 0.5 m rectangle light of radiance 100 W/(m^2 sr) centred 1 m
above the origin, facing down.
"""

from __future__ import annotations

import numpy as np
import jax.numpy as jnp

from render.scene import (
    BoxOccluder,
    DiskLight,
    PolygonLight,
    PolygonOccluder,
    QuadOccluder,
    RectLight,
    Scene,
    default_receiver,
)


def _v(values, dtype):
    return jnp.asarray(np.asarray(values, np.float64), dtype)


def _rotation_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotation_x(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _light(dtype, normal=(0.0, 0.0, -1.0), u_axis=(1.0, 0.0, 0.0)):
    return RectLight(center=_v([0.0, 0.0, 1.0], dtype), normal=_v(normal, dtype), u_axis=_v(u_axis, dtype),
                     size=_v([0.5, 0.5], dtype), radiance=_v(100.0, dtype))


def _quad(center, size, angle, dtype, normal=(0.0, 0.0, 1.0)):
    return QuadOccluder(center=_v(center, dtype), normal=_v(normal, dtype),
                        u_axis=_v(_rotation_z(angle) @ [1.0, 0.0, 0.0], dtype), size=_v(size, dtype))


def square_blocker(dtype=jnp.float64) -> Scene:
    """A 0.3 m square blocker at z = 0.5 m: umbra and penumbra."""
    return Scene(_light(dtype), default_receiver(dtype), (_quad([0.0, 0.0, 0.5], [0.3, 0.3], 0.0, dtype),))


def rotated_blocker(dtype=jnp.float64) -> Scene:
    """The square blocker rotated 30 degrees about the vertical (edges not
    aligned with the light's, which would flatter quasi-Monte Carlo)."""
    return Scene(_light(dtype), default_receiver(dtype),
                 (_quad([0.05, -0.02, 0.5], [0.3, 0.3], np.radians(30.0), dtype),))


def overlapping_blockers(dtype=jnp.float64) -> Scene:
    """Two overlapping blockers at different heights, one rotated 20 degrees."""
    return Scene(_light(dtype), default_receiver(dtype),
                 (_quad([0.05, 0.0, 0.55], [0.3, 0.25], np.radians(20.0), dtype),
                  _quad([-0.1, 0.08, 0.3], [0.25, 0.2], 0.0, dtype)))


def tilted_box(dtype=jnp.float64) -> Scene:
    """A box rotated 25 degrees about x and 35 about z: no face parallel to the light."""
    axes = (_rotation_z(np.radians(35.0)) @ _rotation_x(np.radians(25.0))).T  # rows = box axes
    return Scene(_light(dtype), default_receiver(dtype),
                 (BoxOccluder(center=_v([0.1, 0.0, 0.45], dtype), axes=_v(axes, dtype),
                              size=_v([0.25, 0.15, 0.1], dtype)),))


def tilted_light(dtype=jnp.float64) -> Scene:
    """The light tilted 35 degrees about x, over a rotated blocker."""
    tilt = _rotation_x(np.radians(35.0))
    light = _light(dtype, normal=tilt @ [0.0, 0.0, -1.0], u_axis=tilt @ [1.0, 0.0, 0.0])
    return Scene(light, default_receiver(dtype), (_quad([0.0, 0.1, 0.45], [0.25, 0.3], np.radians(15.0), dtype),))


def crossing_occluder(dtype=jnp.float64) -> Scene:
    """A vertical wall from below the receiver (z = -0.1 m) to above the light
    (z = 1.3 m): it crosses the light's plane and the receivers' horizon."""
    wall = QuadOccluder(center=_v([0.3, 0.0, 0.6], dtype), normal=_v([1.0, 0.0, 0.0], dtype),
                        u_axis=_v([0.0, 1.0, 0.0], dtype), size=_v([0.6, 1.4], dtype))
    return Scene(_light(dtype), default_receiver(dtype), (wall,))


def polygon_light_blocker(dtype=jnp.float64) -> Scene:
    """A hexagonal light over a triangular polygon occluder."""
    phi = np.radians(np.arange(6) * 60.0)
    vertices = np.stack([0.3 * np.cos(phi), -0.3 * np.sin(phi), np.ones(6)], axis=-1)  # ccw about -z
    triangle = [[-0.15, -0.1, 0.5], [0.2, -0.05, 0.45], [0.0, 0.2, 0.5]]
    return Scene(PolygonLight(vertices=_v(vertices, dtype), radiance=_v(100.0, dtype)), default_receiver(dtype),
                 (PolygonOccluder(vertices=_v(triangle, dtype)),))


def disk_light_blocker(dtype=jnp.float64) -> Scene:
    """A disk light of radius 0.3 m over a rotated square blocker."""
    light = DiskLight(center=_v([0.0, 0.0, 1.0], dtype), normal=_v([0.0, 0.0, -1.0], dtype),
                      radius=_v(0.3, dtype), radiance=_v(100.0, dtype))
    return Scene(light, default_receiver(dtype), (_quad([0.05, 0.0, 0.5], [0.3, 0.3], np.radians(30.0), dtype),))


PENUMBRA_SCENES = {
    "square": square_blocker,
    "rotated": rotated_blocker,
    "overlapping": overlapping_blockers,
    "tilted-box": tilted_box,
    "tilted-light": tilted_light,
    "crossing": crossing_occluder,
}
"""The six occluded scenes the exact estimator is checked against Monte Carlo on."""
