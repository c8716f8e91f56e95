"""Hard shadow-ray visibility of segments against opaque occluders.

A segment runs from an origin x (a receiver point) to a target y (a point
on the light); it is blocked when an occluder meets the *open* segment
p(t) = x + t (y - x), t in (t_eps, 1 - t_eps). The relative margin t_eps
(:func:`default_t_eps`) keeps an occluder that touches the receiver point
(t = 0) or lies in the light's plane (t = 1) from blocking through rounding.

Points are passed in structure-of-arrays form, a :data:`Vec3` tuple
(x, y, z) of broadcastable arrays [m]: on CPU the component-wise sums run
several times faster than the same arithmetic on (..., 3) arrays with a
minor axis of 3 (see :func:`visible` for the (..., 3) convenience form).
Arrays that only depend on the origin (shape (P, 1) against (P, S)
targets) are evaluated once per origin by broadcasting.

Conventions:

* Occluders are closed sets: a segment through a polygon's edge or vertex,
  or one that touches a box's face, edge or corner, is blocked.
* A segment parallel to a polygon's plane never hits the polygon (a
  zero-thickness occluder seen edge-on blocks nothing), also when it lies
  in that plane. A segment parallel to a box's slab (a zero direction
  component in the box frame) is inside that slab for all t, or for none.
* No division by a possibly zero quantity reaches the result: the polygon
  test is division-free and the slab test divides only by components
  larger than the dtype's smallest normal number; parallel cases are
  decided by the double-``where``. The result is a boolean array and has
  no gradient (hard visibility: its derivative with respect to the
  geometry is zero almost everywhere).

References:
    T. L. Kay, J. T. Kajiya, "Ray Tracing Complex Scenes", SIGGRAPH 1986
    (the slab method); M. E. Newell's normal of a planar polygon.
"""

from __future__ import annotations

from typing import Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from render._vector import cross, normalize
from render.scene import BoxOccluder, PolygonOccluder, QuadOccluder, quad_vertices

Array = jax.Array
Vec3 = Tuple[Array, Array, Array]

# Hits with t <= t_eps or t >= 1 - t_eps are ignored; t_eps is this many
# machine epsilons of the dtype (float64: 2.3e-13, float32: 1.2e-4). The
# parameter t of a plane crossing is rounded by about eps * |coordinates| /
# |height of the origin above the plane|, so this margin absorbs rounding
# for geometry whose coordinates are up to ~1000 times the height of the
# receiver point above an occluder (or of the occluder above the light).
T_EPS_ULPS = 1024


def default_t_eps(dtype) -> float:
    """The default relative margin t_eps [1] for segments in ``dtype``.

    >>> import numpy as np
    >>> default_t_eps(np.float64), default_t_eps(np.float32)
    (2.2737367544323206e-13, 0.0001220703125)
    """
    return float(T_EPS_ULPS * np.finfo(dtype).eps)


def split_components(points) -> Vec3:
    """(..., 3) points [m] as a :data:`Vec3` of three (...) arrays."""
    points = jnp.asarray(points)
    return points[..., 0], points[..., 1], points[..., 2]


def _dot_const(vector, p: Vec3) -> Array:
    """vector . p for a constant (3,) vector and a :data:`Vec3` p."""
    return vector[0] * p[0] + vector[1] * p[1] + vector[2] * p[2]


def polygon_halfspaces(vertices, normal=None):
    """The affine functionals of a convex planar polygon.

    Args:
        vertices: corners [m], shape (M, 3), in order around the boundary.
        normal: the polygon's unit normal [1], (3,); if None, the unit
            Newell normal of ``vertices`` (either orientation).

    Returns:
        (normal, offset, edge_normals, edge_offsets): the plane is
        normal . p = offset [m]; a point of the plane is inside the polygon
        where edge_normals[k] . p >= edge_offsets[k] for every k, with
        edge_normals (M, 3) the in-plane unit normals pointing inward.
        Degenerate edges (zero length) give a zero row, no constraint.
    """
    vertices = jnp.asarray(vertices)
    centroid = jnp.mean(vertices, axis=0)
    rel = vertices - centroid
    nxt = jnp.roll(rel, -1, axis=0)
    if normal is None:
        normal = normalize(jnp.sum(cross(rel, nxt), axis=0))
    edges = nxt - rel
    # normal x edge points inward for corners counter-clockwise about normal.
    edge_normals = normalize(cross(jnp.broadcast_to(normal, edges.shape), edges))
    edge_offsets = jnp.sum(edge_normals * vertices, axis=-1)
    offset = jnp.dot(normal, centroid)
    return normal, offset, edge_normals, edge_offsets


def segment_hits_polygon(vertices, origin: Vec3, target: Vec3, t_eps: float, normal=None) -> Array:
    """Whether the open segment origin -> target meets a convex polygon.

    With signed heights h0 = n . x - c and h1 = n . y - c of the end points
    above the polygon's plane, the segment crosses the plane strictly inside
    (t_eps, 1 - t_eps) when h0 and h1 have opposite signs and
    |h0|, |h1| > t_eps (|h0| + |h1|); the crossing point is
    p = (|h1| x + |h0| y) / (|h0| + |h1|), so each edge test
    m_k . p >= e_k is evaluated, without division, as
    |h1| (m_k . x - e_k) + |h0| (m_k . y - e_k) >= 0.

    Args:
        vertices: polygon corners [m], shape (M, 3), convex and planar.
        origin: segment start x [m], :data:`Vec3`.
        target: segment end y [m], :data:`Vec3`, broadcastable with origin.
        t_eps: relative margin at both ends [1].
        normal: the polygon's unit normal [1] if known (see
            :func:`polygon_halfspaces`).

    Returns:
        Boolean array, the broadcast shape of origin and target.
    """
    normal, offset, edge_normals, edge_offsets = polygon_halfspaces(vertices, normal)
    h0 = _dot_const(normal, origin) - offset
    h1 = _dot_const(normal, target) - offset
    a0 = jnp.abs(h0)
    a1 = jnp.abs(h1)
    margin = t_eps * (a0 + a1)
    hit = ((h0 > 0) != (h1 > 0)) & (a0 > margin) & (a1 > margin)
    for k in range(edge_normals.shape[0]):
        g0 = _dot_const(edge_normals[k], origin) - edge_offsets[k]
        g1 = _dot_const(edge_normals[k], target) - edge_offsets[k]
        hit = hit & (a1 * g0 + a0 * g1 >= 0)
    return hit


def segment_hits_box(box: BoxOccluder, origin: Vec3, target: Vec3, t_eps: float) -> Array:
    """Whether the open segment origin -> target meets a closed oriented box.

    Both end points are taken to the box frame (centre at 0, axes the box's
    rows); per axis k the segment lies within the slab |p_k| <= size_k / 2
    for t in an interval, and the box is met where the intersection
    [t_near, t_far] of the three intervals meets (t_eps, 1 - t_eps).

    Args:
        box: the occluder.
        origin: segment start x [m], :data:`Vec3`.
        target: segment end y [m], :data:`Vec3`, broadcastable with origin.
        t_eps: relative margin at both ends [1].

    Returns:
        Boolean array, the broadcast shape of origin and target.
    """
    t_near = None
    t_far = None
    for k in range(3):
        axis = box.axes[k]
        centre_k = jnp.dot(axis, box.center)
        half = 0.5 * box.size[k]
        o_k = _dot_const(axis, origin) - centre_k
        delta = _dot_const(axis, target) - centre_k - o_k
        dtype = delta.dtype
        parallel = jnp.abs(delta) < np.finfo(dtype).tiny
        inv = 1.0 / jnp.where(parallel, 1.0, delta)
        t_a = (-half - o_k) * inv
        t_b = (half - o_k) * inv
        inside_slab = jnp.abs(o_k) <= half
        lo = jnp.where(parallel, jnp.where(inside_slab, -jnp.inf, jnp.inf), jnp.minimum(t_a, t_b))
        hi = jnp.where(parallel, jnp.where(inside_slab, jnp.inf, -jnp.inf), jnp.maximum(t_a, t_b))
        t_near = lo if t_near is None else jnp.maximum(t_near, lo)
        t_far = hi if t_far is None else jnp.minimum(t_far, hi)
    return (t_near <= t_far) & (t_near < 1.0 - t_eps) & (t_far > t_eps)


def segment_hits(occluder, origin: Vec3, target: Vec3, t_eps: float) -> Array:
    """Whether the open segment meets one occluder (quad, polygon or box)."""
    if isinstance(occluder, QuadOccluder):
        return segment_hits_polygon(quad_vertices(occluder), origin, target, t_eps, normal=occluder.normal)
    if isinstance(occluder, PolygonOccluder):
        return segment_hits_polygon(occluder.vertices, origin, target, t_eps)
    if isinstance(occluder, BoxOccluder):
        return segment_hits_box(occluder, origin, target, t_eps)
    raise TypeError(f"unknown occluder type {type(occluder).__name__}")


def _resolve_t_eps(t_eps, *arrays) -> float:
    if t_eps is not None:
        return float(t_eps)
    dtype = jnp.result_type(*arrays)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    return default_t_eps(dtype)


def segment_visible(occluders: Sequence, origin: Vec3, target: Vec3, t_eps: float | None = None) -> Array:
    """True where no occluder meets the open segment origin -> target.

    Args:
        occluders: sequence of occluders (``Scene.occluders``).
        origin: segment starts x [m], :data:`Vec3` of broadcastable arrays.
        target: segment ends y [m], :data:`Vec3`, broadcastable with origin.
        t_eps: relative end margin [1]; None for :func:`default_t_eps` of
            the coordinates' dtype.

    Returns:
        Boolean array V, the broadcast shape of all components.
    """
    t_eps = _resolve_t_eps(t_eps, *origin, *target)
    shape = jnp.broadcast_shapes(*(jnp.shape(c) for c in (*origin, *target)))
    blocked = jnp.zeros(shape, dtype=bool)
    for occluder in occluders:
        blocked = blocked | segment_hits(occluder, origin, target, t_eps)
    return ~blocked


def visible(occluders: Sequence, origins, targets, t_eps: float | None = None) -> Array:
    """:func:`segment_visible` for (..., 3) arrays of origins and targets [m].

    Returns:
        Boolean V, shape broadcast(origins.shape, targets.shape)[:-1].
    """
    return segment_visible(occluders, split_components(origins), split_components(targets), t_eps)
