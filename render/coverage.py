"""Exact area and centroid of a convex polygon clipped to axis-aligned squares.

The footprint model (:func:`render.measurement.footprint_radiance`) needs, per
pixel, how much of the pixel's square a projected patch or occluder covers,
and where the covered part's centroid lies. This module computes both
exactly, for a fixed convex polygon against many squares at once.

Method: the polygon is held as its boundary segments (M of them, plus one
spare slot per clipping line). Sutherland-Hodgman clipping by each of the
square's four half-planes clips every segment to the half-plane and closes
the boundary with a chord from the point where it leaves the half-plane to
the point where it re-enters it (a convex polygon leaves a half-plane at most
once). Every array keeps its fixed size (M + 4 segments) with a ``present``
mask, so the computation vectorises over squares and jits. The area and first
moments then come from Green's theorem over the surviving segments (a, b):

    A = 1/2 sum (a x b),    A c = 1/6 sum (a + b) (a x b),

the shoelace formula and its centroid counterpart, which need no vertex
ordering beyond each segment's own direction. Coordinates are taken
relative to the square's centre first, so the sums do not cancel when the
polygon lies far from the origin.

Gradients with respect to the polygon vertices, the square's centre and its
half-width are exact almost everywhere (they change discontinuously only
where a vertex crosses a square edge); every division is guarded with the
double ``where``, so they are finite, also where the overlap is empty.

References:
    I. E. Sutherland, G. W. Hodgman, "Reentrant polygon clipping",
    Communications of the ACM 17(1), 32-42 (1974).
    B. Braden, "The surveyor's area formula", The College Mathematics
    Journal 17(4), 326-337 (1986) (the shoelace formula and its moments).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array

# The square's four half-planes: (coordinate index, sign); inside where
# half_width - sign * p[index] >= 0 for p relative to the centre.
_SQUARE_SIDES = ((0, 1.0), (1, 1.0), (0, -1.0), (1, -1.0))


def _cross2(a, b):
    """z component of the cross product of 2-D vectors (..., 2)."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _clip(starts, ends, present, index, sign, half_width, slot):
    """Clip boundary segments (..., S, 2) to half_width - sign * p[index] >= 0; the chord goes to ``slot``."""
    h_a = half_width - sign * starts[..., index]
    h_b = half_width - sign * ends[..., index]
    a_in = h_a >= 0
    b_in = h_b >= 0
    crosses = a_in != b_in
    t = jnp.where(crosses, h_a / jnp.where(crosses, h_a - h_b, 1.0), 0.0)[..., None]
    hit = starts + t * (ends - starts)
    exits = present & a_in & ~b_in
    enters = present & ~a_in & b_in
    exit_point = jnp.sum(jnp.where(exits[..., None], hit, 0.0), axis=-2)
    entry_point = jnp.sum(jnp.where(enters[..., None], hit, 0.0), axis=-2)
    starts = jnp.where(a_in[..., None], starts, hit)
    ends = jnp.where(b_in[..., None], ends, hit)
    present = present & (a_in | b_in)
    starts = starts.at[..., slot, :].set(exit_point)
    ends = ends.at[..., slot, :].set(entry_point)
    present = present.at[..., slot].set(jnp.any(exits, axis=-1))
    return starts, ends, present


def polygon_signed_area(polygon_xy) -> Array:
    """Signed area of a polygon (..., M, 2) by the shoelace formula; > 0 counter-clockwise (x right, y up)."""
    polygon_xy = jnp.asarray(polygon_xy)
    rel = polygon_xy - jnp.mean(polygon_xy, axis=-2, keepdims=True)
    return 0.5 * jnp.sum(_cross2(rel, jnp.roll(rel, -1, axis=-2)), axis=-1)


def square_overlap(polygon_xy, center_xy, half_width) -> tuple[Array, Array]:
    """Area and centroid of (convex polygon) ∩ (axis-aligned square), for many squares.

    Args:
        polygon_xy: vertices of a convex polygon, shape (M, 2), M >= 3, in
            order around the boundary (either orientation), in any length
            unit (pixels [px] in :mod:`render.measurement`); or one polygon
            per square, shape (..., M, 2), broadcastable against the
            squares. Repeated vertices and zero-area polygons are allowed
            (zero area).
        center_xy: square centres, shape (..., 2), same unit.
        half_width: half the side of the squares, scalar or shape (...);
            must be >= 0 (not checked).

    Returns:
        (area, centroid): the overlap area [unit^2], shape (...), >= 0 up to
        rounding; and the overlap's centroid, shape (..., 2), which is the
        square's centre where the overlap is empty (area 0).

    A unit square centred on a triangle's right-angle corner holds a quarter
    of the square:

    >>> area, c = square_overlap(jnp.array([[0., 0.], [4., 0.], [0., 4.]]), jnp.array([0., 0.]), 0.5)
    >>> float(area), c.tolist()
    (0.25, [0.25, 0.25])
    """
    polygon_xy = jnp.asarray(polygon_xy)
    center_xy = jnp.asarray(center_xy)
    dtype = jnp.result_type(polygon_xy, center_xy, half_width)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    polygon_xy = polygon_xy.astype(dtype)
    center_xy = center_xy.astype(dtype)
    half_width = jnp.asarray(half_width, dtype)
    batch = jnp.broadcast_shapes(center_xy.shape[:-1], half_width.shape, polygon_xy.shape[:-2])
    center_xy = jnp.broadcast_to(center_xy, batch + (2,))
    half_width = jnp.broadcast_to(half_width, batch)

    count = polygon_xy.shape[-2]
    rel = jnp.broadcast_to(polygon_xy - center_xy[..., None, :], batch + (count, 2))  # (..., M, 2)
    spare = jnp.zeros(batch + (len(_SQUARE_SIDES), 2), dtype)
    starts = jnp.concatenate([rel, spare], axis=-2)
    ends = jnp.concatenate([jnp.roll(rel, -1, axis=-2), spare], axis=-2)
    present = jnp.concatenate([jnp.ones(batch + (count,), bool), jnp.zeros(batch + (len(_SQUARE_SIDES),), bool)],
                              axis=-1)
    hw = half_width[..., None]
    for q, (index, sign) in enumerate(_SQUARE_SIDES):
        starts, ends, present = _clip(starts, ends, present, index, sign, hw, count + q)

    cross = jnp.where(present, _cross2(starts, ends), 0.0)
    orientation = jnp.where(polygon_signed_area(polygon_xy) >= 0, 1.0, -1.0).astype(dtype)
    signed_area = 0.5 * jnp.sum(cross, axis=-1)
    moment = jnp.sum((starts + ends) * cross[..., None], axis=-2) / 6.0
    nonempty = signed_area != 0
    offset = jnp.where(nonempty[..., None], moment / jnp.where(nonempty, signed_area, 1.0)[..., None], 0.0)
    return orientation * signed_area, center_xy + offset
