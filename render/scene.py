"""Scene model: lights, receiver and occluders as frozen JAX pytrees.

Every physical quantity is an array field (a pytree leaf) so that
``jax.grad`` can differentiate with respect to it; structural switches are
static. Lengths are in metres, radiance ``L`` in W/(m^2 sr), intensity ``I``
in W/sr, albedo ``rho`` is dimensionless.

Scenes are validated where they are built from user input
(:mod:`formats.scene_file`), not here: JAX re-creates these objects with
tracers inside transformations, so construction must stay check-free.
Edit a scene with :func:`dataclasses.replace`.
"""

from __future__ import annotations

import dataclasses
from typing import Union

import jax
import jax.numpy as jnp

Array = jax.Array


def _pytree(cls):
    """Freeze ``cls`` and register it as a pytree whose fields are all data."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])


@_pytree
class RectLight:
    """One-sided Lambertian rectangle of uniform radiance.

    Attributes:
        center: centre c [m], shape (3,).
        normal: unit normal n_L [1], shape (3,); the light emits into the
            half-space it points to and is black and opaque at the back.
        u_axis: unit vector u along the first side, orthogonal to ``normal``.
        size: side lengths [w, h] [m] along u and v = n_L x u, shape (2,).
        radiance: emitted radiance L [W/(m^2 sr)], scalar.
    """

    center: Array
    normal: Array
    u_axis: Array
    size: Array
    radiance: Array


@_pytree
class DiskLight:
    """One-sided Lambertian disk of uniform radiance.

    Attributes:
        center: centre c [m], shape (3,).
        normal: unit normal n_L [1], shape (3,), the emitting side.
        radius: radius R [m], scalar.
        radiance: emitted radiance L [W/(m^2 sr)], scalar.
    """

    center: Array
    normal: Array
    radius: Array
    radiance: Array


@_pytree
class PolygonLight:
    """One-sided Lambertian convex planar polygon of uniform radiance.

    Attributes:
        vertices: vertex positions [m], shape (K, 3), counter-clockwise about
            the emitting normal (the right-hand rule gives the normal).
        radiance: emitted radiance L [W/(m^2 sr)], scalar.
    """

    vertices: Array
    radiance: Array


@_pytree
class PointLight:
    """Isotropic point light.

    Attributes:
        position: position [m], shape (3,).
        intensity: radiant intensity I [W/sr], scalar.
    """

    position: Array
    intensity: Array


Light = Union[RectLight, DiskLight, PolygonLight, PointLight]


@_pytree
class Receiver:
    """Diffuse (Lambertian) receiver plane.

    Receiver-plane coordinates (s, t) [m] map to world points
    ``origin + s * u_axis + t * v_axis`` with ``v_axis = normal x u_axis``.

    Attributes:
        origin: a point of the plane [m], shape (3,).
        normal: unit normal n [1], shape (3,), the lit side.
        u_axis: unit in-plane axis u, shape (3,).
        albedo: albedo rho [1] of the plane outside the patches, scalar.
        patch_centers: patch centres in (s, t) [m], shape (P, 2).
        patch_sizes: patch side lengths along (u, v) [m], shape (P, 2).
        patch_albedos: patch albedos [1], shape (P,). Later patches cover
            earlier ones where they overlap.
    """

    origin: Array
    normal: Array
    u_axis: Array
    albedo: Array
    patch_centers: Array
    patch_sizes: Array
    patch_albedos: Array

    @property
    def v_axis(self) -> Array:
        """Second in-plane axis v = n x u [1]."""
        return jnp.cross(self.normal, self.u_axis)


@_pytree
class QuadOccluder:
    """Opaque black convex planar quadrilateral (a rectangle).

    Attributes:
        center: centre [m], shape (3,).
        normal: unit normal [1], shape (3,).
        u_axis: unit vector along the first side, orthogonal to ``normal``.
        size: side lengths [w, h] [m] along u and v = normal x u.
    """

    center: Array
    normal: Array
    u_axis: Array
    size: Array


@_pytree
class PolygonOccluder:
    """Opaque black convex planar polygon.

    Attributes:
        vertices: vertex positions [m], shape (M, 3), M >= 3, in order around
            the boundary (either orientation).
    """

    vertices: Array


@_pytree
class BoxOccluder:
    """Opaque black box (a rectangular cuboid) in any orientation.

    Attributes:
        center: centre [m], shape (3,).
        axes: orthonormal, right-handed box axes as rows [1], shape (3, 3).
        size: edge lengths [m] along the three axes, shape (3,).
    """

    center: Array
    axes: Array
    size: Array


Occluder = Union[QuadOccluder, PolygonOccluder, BoxOccluder]


@_pytree
class Scene:
    """A light, a receiver plane and opaque occluders.

    Attributes:
        light: the emitter.
        receiver: the diffuse receiver plane.
        occluders: tuple of occluders (empty for an unoccluded scene).
    """

    light: Light
    receiver: Receiver
    occluders: tuple = ()


def default_receiver(dtype=jnp.float64, albedo=0.8) -> Receiver:
    """The plane z = 0 with normal +z, u along +x and no patches."""
    return Receiver(
        origin=jnp.zeros(3, dtype),
        normal=jnp.array([0.0, 0.0, 1.0], dtype),
        u_axis=jnp.array([1.0, 0.0, 0.0], dtype),
        albedo=jnp.asarray(albedo, dtype),
        patch_centers=jnp.zeros((0, 2), dtype),
        patch_sizes=jnp.zeros((0, 2), dtype),
        patch_albedos=jnp.zeros((0,), dtype),
    )


def rectangle_corners(center: Array, normal: Array, u_axis: Array, size: Array) -> Array:
    """Corners [m], shape (4, 3), of the rectangle centred at ``center`` with
    sides ``size`` [w, h] along u and v = normal x u, counter-clockwise about ``normal``."""
    v_axis = jnp.cross(normal, u_axis)
    half_u = 0.5 * size[0] * u_axis
    half_v = 0.5 * size[1] * v_axis
    return jnp.stack([center - half_u - half_v, center + half_u - half_v,
                      center + half_u + half_v, center - half_u + half_v])


def rect_vertices(light: RectLight) -> Array:
    """Corners of a rectangle light [m], shape (4, 3), counter-clockwise about its normal."""
    return rectangle_corners(light.center, light.normal, light.u_axis, light.size)


def quad_vertices(quad: QuadOccluder) -> Array:
    """Corners of a quad occluder [m], shape (4, 3), counter-clockwise about its normal."""
    return rectangle_corners(quad.center, quad.normal, quad.u_axis, quad.size)


def receiver_points(receiver: Receiver, s: Array, t: Array) -> Array:
    """World points [m] of receiver-plane coordinates (s, t) [m]; shape s.shape + (3,)."""
    return (
        receiver.origin
        + jnp.asarray(s)[..., None] * receiver.u_axis
        + jnp.asarray(t)[..., None] * receiver.v_axis
    )


def albedo_at(receiver: Receiver, points: Array) -> Array:
    """Albedo rho [1] of the receiver at world points [m], shape points.shape[:-1]."""
    rel = points - receiver.origin
    s = rel @ receiver.u_axis
    t = rel @ receiver.v_axis
    rho = jnp.broadcast_to(receiver.albedo, s.shape)
    for k in range(receiver.patch_albedos.shape[0]):
        inside = (jnp.abs(s - receiver.patch_centers[k, 0]) <= 0.5 * receiver.patch_sizes[k, 0]) & (
            jnp.abs(t - receiver.patch_centers[k, 1]) <= 0.5 * receiver.patch_sizes[k, 1]
        )
        rho = jnp.where(inside, receiver.patch_albedos[k], rho)
    return rho


def box_from_corners(min_corner, max_corner) -> BoxOccluder:
    """The axis-aligned box with the given minimum and maximum corners [m]."""
    min_corner = jnp.asarray(min_corner)
    max_corner = jnp.asarray(max_corner)
    return BoxOccluder(center=0.5 * (min_corner + max_corner), axes=jnp.eye(3, dtype=min_corner.dtype),
                       size=max_corner - min_corner)


def box_faces(box: BoxOccluder) -> Array:
    """The six faces of a box [m], shape (6, 4, 3), each counter-clockwise
    about its outward normal; faces 2k and 2k + 1 are the -axis_k and +axis_k faces."""
    faces = []
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3
        half_k = 0.5 * box.size[k] * box.axes[k]
        # Outward normal +axis_k: corners ccw about axis_k use axes i then j.
        plus = rectangle_corners(box.center + half_k, box.axes[k], box.axes[i],
                                 jnp.stack([box.size[i], box.size[j]]))
        minus = rectangle_corners(box.center - half_k, -box.axes[k], box.axes[j],
                                  jnp.stack([box.size[j], box.size[i]]))
        faces += [minus, plus]
    return jnp.stack(faces)


def box_face_normals(box: BoxOccluder) -> Array:
    """Outward unit normals of :func:`box_faces`, shape (6, 3)."""
    return jnp.stack([sign * box.axes[k] for k in range(3) for sign in (-1.0, 1.0)])
