"""Public rendering API: irradiance and radiance at receiver points."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from render.boundary_derivative import rect_unit_irradiance
from render.disk import disk_irradiance
from render.point import point_irradiance
from render.shadow import occluded_polygon_irradiance, point_light_visibility, subtract_shadows
from render.scene import DiskLight, PointLight, PolygonLight, RectLight, Scene, albedo_at


# Sides of the regular polygon that stands in for a disk light's shadow when that
# approximation is asked for (``disk_shadow_sides``); by default the shadow is exact.
DISK_SHADOW_SIDES = 32
# Sides of the polygon circumscribing a disk light whose cone the exact shadow clips to.
DISK_COVER_SIDES = 4


def irradiance(scene: Scene, points, disk_shadow_sides: int | None = None) -> jnp.ndarray:
    """Irradiance E [W/m^2] on the receiver at world points, with exact shadows.

    Polygonal lights (rectangles, convex polygons) with opaque convex
    occluders are exact (see :mod:`render.shadow`); a point light's hard
    shadow is exact; a disk light's shadow is exact too, its occluded part
    cut to the circle in closed form (:mod:`render.disk_shadow`). A
    rectangle light's derivative in its size alone (as fits take it) is the
    boundary integral of :mod:`render.boundary_derivative`; every other
    derivative is the clipping kernel's.

    Args:
        scene: the scene; its receiver's normal orients every point.
        points: receiver points [m], shape (..., 3), in world coordinates.
        disk_shadow_sides: None (exact disk shadows, the default), or the
            sides of a regular polygon of the disk's area whose shadow is
            subtracted instead (an approximation, for comparison; its error
            is bounded by :func:`disk_shadow_error_bound`). Static under jit.

    Returns:
        E [W/m^2], shape points.shape[:-1], in the dtype of the inputs.
    """
    points = jnp.asarray(points)
    flat = points.reshape(-1, 3)
    normal = scene.receiver.normal
    light = scene.light
    occluders = tuple(scene.occluders)
    if isinstance(light, RectLight):
        e = light.radiance * rect_unit_irradiance(light.center, light.normal, light.u_axis, light.size, flat, normal,
                                                  occluders)
    elif isinstance(light, PolygonLight):
        centroid = jnp.mean(light.vertices, axis=0)
        e = occluded_polygon_irradiance(centroid, light.vertices - centroid, light.radiance, flat, normal, occluders)
    elif isinstance(light, DiskLight):
        e = disk_irradiance(light.center, light.normal, light.radius, light.radiance, flat, normal)
        if occluders and disk_shadow_sides is None:
            _, cover = _disk_polygons(light, DISK_COVER_SIDES)
            e = subtract_shadows(e, light.center, cover, cover, light.radiance, flat, normal, occluders,
                                 disk_radius=light.radius)
        elif occluders:
            inner, outer = _disk_polygons(light, int(disk_shadow_sides))
            e = subtract_shadows(e, light.center, inner, outer, light.radiance, flat, normal, occluders)
    elif isinstance(light, PointLight):
        e = point_irradiance(light.position, light.intensity, flat, normal)
        if occluders:
            e = e * point_light_visibility(light.position, flat, occluders)
    else:
        raise TypeError(f"unknown light type {type(light).__name__}")
    return e.reshape(points.shape[:-1])



def _disk_polygons(light: DiskLight, sides: int):
    """Offsets (sides, 3) of the equal-area regular polygon of a disk light
    and of the circumscribed one (for the umbra test), ccw about its normal."""
    n = light.normal
    helper = jnp.where(jnp.abs(n[0]) < 0.9, jnp.array([1.0, 0.0, 0.0], n.dtype), jnp.array([0.0, 1.0, 0.0], n.dtype))
    e1 = jnp.cross(n, helper)
    e1 = e1 / jnp.sqrt(jnp.sum(e1 * e1))
    e2 = jnp.cross(n, e1)
    phi = 2 * np.pi * np.arange(sides) / sides
    ring = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
    equal_area = light.radius * np.sqrt(2 * np.pi / (sides * np.sin(2 * np.pi / sides)))
    circumscribed = light.radius / np.cos(np.pi / sides)
    dtype = light.radius.dtype
    return (equal_area * ring).astype(dtype), (circumscribed * ring).astype(dtype)


def disk_shadow_error_bound(scene: Scene, points, sides: int = DISK_SHADOW_SIDES) -> jnp.ndarray:
    """Bound [W/m^2] on |E - E_true| of :func:`irradiance` for a disk light with occluders.

    The equal-area polygon of circumradius R_p and the disk differ only
    inside the annulus R_p cos(pi / sides) <= r <= R_p, so the shadow's error
    is at most that annulus's unoccluded irradiance (computed in closed form).
    """
    light = scene.light
    if not isinstance(light, DiskLight):
        raise TypeError("disk_shadow_error_bound needs a DiskLight scene")
    points = jnp.asarray(points)
    flat = points.reshape(-1, 3)
    r_p = light.radius * np.sqrt(2 * np.pi / (sides * np.sin(2 * np.pi / sides)))
    normal = scene.receiver.normal
    outer = disk_irradiance(light.center, light.normal, r_p, light.radiance, flat, normal)
    inner = disk_irradiance(light.center, light.normal, r_p * np.cos(np.pi / sides), light.radiance, flat, normal)
    bound = outer - inner if scene.occluders else jnp.zeros_like(outer)
    return bound.reshape(points.shape[:-1])


def radiance(scene: Scene, points) -> jnp.ndarray:
    """Radiance L_out = rho(x) / pi * E(x) [W/(m^2 sr)] leaving the receiver.

    Args:
        scene: the scene.
        points: receiver points [m], shape (..., 3).

    Returns:
        L_out [W/(m^2 sr)], shape points.shape[:-1].
    """
    points = jnp.asarray(points)
    return radiance_from_irradiance(scene, points, irradiance(scene, points))


def radiance_from_irradiance(scene: Scene, points, irradiance_values) -> jnp.ndarray:
    """L_out = rho(x) / pi * E [W/(m^2 sr)] for irradiance E [W/m^2] already at ``points``.

    Args:
        scene: the scene (its receiver's albedo map is used).
        points: receiver points [m], shape (..., 3).
        irradiance_values: E [W/m^2] at those points, shape points.shape[:-1].
    """
    return albedo_at(scene.receiver, jnp.asarray(points)) / jnp.pi * irradiance_values
