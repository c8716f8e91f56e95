"""Series geometry: the scene with its light moved or tilted, or its receiver tilted.

* ``light_distance`` offset d [m]: the light moves by d away from what it
  faces, along its emitting normal (a point light: along the receiver's
  normal), so d > 0 is farther.
* ``light_tilt`` angle [deg]: the light turns about the axis through its
  centre along the receiver's u axis (made orthogonal to the light's
  normal), right-handed.
* ``receiver_tilt`` angle [deg]: the receiver plane turns about its u axis
  through its origin, right-handed; its patches move with it.

Occluders and the camera stay where they are.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from render.scene import DiskLight, PointLight, PolygonLight, RectLight, Scene


@dataclasses.dataclass(frozen=True)
class Pose:
    """One geometry of a capture.

    Attributes:
        kind: "base" or a series kind ("light_distance", "light_tilt",
            "receiver_tilt").
        value: the series value (offset [m] or angle [deg]); None for base.
        scene: the scene in this geometry.
    """

    kind: str
    value: float | None
    scene: Scene


def rotation_matrix(axis, angle_rad) -> np.ndarray:
    """Right-handed rotation by ``angle_rad`` about the unit ``axis`` (Rodrigues' formula), (3, 3)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    cross = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(angle_rad) * cross + (1.0 - math.cos(angle_rad)) * cross @ cross


def light_normal(scene: Scene) -> np.ndarray:
    """The light's emitting unit normal (a point light: the receiver's normal flipped)."""
    light = scene.light
    if isinstance(light, (RectLight, DiskLight)):
        return np.asarray(light.normal, np.float64)
    if isinstance(light, PolygonLight):
        v = np.asarray(light.vertices, np.float64)
        normal = np.cross(v, np.roll(v, -1, axis=0)).sum(axis=0)  # Newell: twice the vector area
        return normal / np.linalg.norm(normal)
    return -np.asarray(scene.receiver.normal, np.float64)


def light_center(scene: Scene) -> np.ndarray:
    """The light's centre (polygon: vertex centroid; point: its position) [m]."""
    light = scene.light
    if isinstance(light, (RectLight, DiskLight)):
        return np.asarray(light.center, np.float64)
    if isinstance(light, PolygonLight):
        return np.asarray(light.vertices, np.float64).mean(axis=0)
    return np.asarray(light.position, np.float64)


def moved_light(scene: Scene, offset_m: float) -> Scene:
    """The scene with its light moved ``offset_m`` [m] away along its normal."""
    shift = -offset_m * light_normal(scene)
    light = scene.light
    dtype = jnp.asarray(scene.receiver.origin).dtype
    if isinstance(light, (RectLight, DiskLight)):
        light = dataclasses.replace(light, center=jnp.asarray(np.asarray(light.center) + shift, dtype))
    elif isinstance(light, PolygonLight):
        light = dataclasses.replace(light, vertices=jnp.asarray(np.asarray(light.vertices) + shift, dtype))
    else:
        light = dataclasses.replace(light, position=jnp.asarray(np.asarray(light.position) + shift, dtype))
    return dataclasses.replace(scene, light=light)


def tilt_axis(scene: Scene) -> np.ndarray:
    """The light's tilt axis: the receiver's u axis made orthogonal to the light's normal."""
    normal = light_normal(scene)
    axis = np.asarray(scene.receiver.u_axis, np.float64)
    axis = axis - (axis @ normal) * normal
    if np.linalg.norm(axis) < 1e-9:  # receiver u along the light normal: use the receiver's v axis
        axis = np.asarray(scene.receiver.v_axis, np.float64)
        axis = axis - (axis @ normal) * normal
    return axis / np.linalg.norm(axis)


def tilted_light(scene: Scene, angle_deg: float) -> Scene:
    """The scene with its light turned by ``angle_deg`` about :func:`tilt_axis` through its centre.

    Raises:
        ValueError: a point light (isotropic: it has nothing to tilt).
    """
    light = scene.light
    if isinstance(light, PointLight):
        raise ValueError("a point light has no orientation to tilt")
    rotation = rotation_matrix(tilt_axis(scene), math.radians(angle_deg))
    dtype = jnp.asarray(scene.receiver.origin).dtype
    if isinstance(light, RectLight):
        light = dataclasses.replace(light, normal=jnp.asarray(rotation @ np.asarray(light.normal), dtype),
                                    u_axis=jnp.asarray(rotation @ np.asarray(light.u_axis), dtype))
    elif isinstance(light, DiskLight):
        light = dataclasses.replace(light, normal=jnp.asarray(rotation @ np.asarray(light.normal), dtype))
    else:
        center = light_center(scene)
        vertices = (np.asarray(light.vertices) - center) @ rotation.T + center
        light = dataclasses.replace(light, vertices=jnp.asarray(vertices, dtype))
    return dataclasses.replace(scene, light=light)


def tilted_receiver(scene: Scene, angle_deg: float) -> Scene:
    """The scene with its receiver turned by ``angle_deg`` about its u axis through its origin."""
    receiver = scene.receiver
    rotation = rotation_matrix(np.asarray(receiver.u_axis), math.radians(angle_deg))
    normal = jnp.asarray(rotation @ np.asarray(receiver.normal, np.float64), receiver.normal.dtype)
    return dataclasses.replace(scene, receiver=dataclasses.replace(receiver, normal=normal))


SERIES_TRANSFORMS = {"light_distance": moved_light, "light_tilt": tilted_light, "receiver_tilt": tilted_receiver}


def capture_poses(scene: Scene, series) -> list[Pose]:
    """The base pose followed by one pose per value of every series, in order.

    Args:
        scene: the scene as given (the base pose).
        series: sequence of :class:`data_synth.plan.SeriesPlan`.
    """
    poses = [Pose("base", None, scene)]
    for item in series:
        transform = SERIES_TRANSFORMS[item.kind]
        poses += [Pose(item.kind, value, transform(scene, value)) for value in item.values]
    return poses
