"""The blocked part of a polygon light as a sum over boundary arcs, without clipping.

Seen from a receiver point x, the blocked part of the light is B = S n U:
S the cone of directions to the light, U the union of the occluders' cones.
Every one of these cones is an intersection of half-spaces through x (a
side plane per light edge, per occluder edge). Lambert's contour formula
needs only B's boundary, and that boundary is made of pieces of the cones'
edges:

  * the parts of each light edge that some occluder hides,
  * the parts of each occluder edge that lie inside S and inside no other
    occluder's cone.

Along an edge a -> b, every side plane's condition m . (a + t (b - a)) >= 0
is linear in t, so "inside S", "inside occluder k's cone" are intervals of
t, found by a handful of divisions, and the pieces above follow from
sorting and sweeping those intervals: no polygon is clipped, no vertex list
grows, and overlapping occluders cost one interval each instead of the
2^m - 1 intersection terms of inclusion-exclusion. Each piece contributes
Lambert's edge term between its end directions, oriented so that B's
interior is on its left; the sum is B's irradiance per unit radiance.

A convex occluder's cone is the union of its facing pieces' cones: on a
line it hides the hull of their intervals. The edges that two facing faces
of one box share are counted once per face, in opposite directions, and
cancel, so no silhouette needs to be found.

Like :mod:`render.lean`, this is one fused loop over the points (component
tuples, no reductions over small axes), and a point's result is certified
or NaN. Certified where the light lies wholly above the point's horizon,
every occluder that reaches the point lies wholly in front of the light's
plane, and the edge sum certifies itself (:func:`render.lean.certified_sum`
rules). Elsewhere the caller sends the point through the careful clipping
kernel of :mod:`render.shadow`.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from render import lean
from render import polygon as poly
from render._soa import dot


def _interval(a, d, planes):
    """[lower, upper] of the t where m . (a + t d) >= 0 for every plane m."""
    lower = upper = None
    for m in planes:
        alpha, beta = dot(m, a), dot(m, d)
        rising, falling = beta > 0, beta < 0
        ratio = -alpha / jnp.where(rising | falling, beta, 1.0)
        low = jnp.where(rising, ratio, jnp.where(falling | (alpha >= 0), -jnp.inf, jnp.inf))
        high = jnp.where(falling, ratio, jnp.inf)
        lower = low if lower is None else jnp.maximum(lower, low)
        upper = high if upper is None else jnp.minimum(upper, high)
    return lower, upper


def _hull(intervals):
    """The hull of the non-empty intervals; (inf, inf) where all are empty."""
    lower = upper = None
    for low, high, active in intervals:
        keep = active & (low < high)
        low = jnp.where(keep, low, jnp.inf)
        high = jnp.where(keep, high, -jnp.inf)
        lower = low if lower is None else jnp.minimum(lower, low)
        upper = high if upper is None else jnp.maximum(upper, high)
    return lower, jnp.where(upper > lower, upper, jnp.inf)


def _sorted(intervals):
    """The intervals ordered by their lower ends (odd-even transposition)."""
    items = list(intervals)
    for round_ in range(len(items)):
        for i in range(round_ % 2, len(items) - 1, 2):
            (l0, u0), (l1, u1) = items[i], items[i + 1]
            swap = l1 < l0
            items[i] = (jnp.where(swap, l1, l0), jnp.where(swap, u1, u0))
            items[i + 1] = (jnp.where(swap, l0, l1), jnp.where(swap, u0, u1))
    return items


def _hidden_parts(lower, upper, intervals):
    """The parts of [lower, upper] inside the union of sorted intervals, as (start, end)."""
    parts, cursor = [], lower
    for low, high in intervals:
        parts.append((jnp.maximum(cursor, low), jnp.minimum(jnp.maximum(cursor, high), upper)))
        cursor = jnp.maximum(cursor, high)
    return parts


def _visible_parts(lower, upper, intervals):
    """The parts of [lower, upper] outside the union of sorted intervals, as (start, end)."""
    parts, cursor = [], lower
    for low, high in intervals:
        parts.append((cursor, jnp.minimum(low, upper)))
        cursor = jnp.maximum(cursor, high)
    parts.append((cursor, upper))
    return parts


def blocked_arc_kernel(light_center, offsets, pieces, points_t, normal, reach):
    """Blocked irradiance per unit radiance E_b / L [1], (C,), NaN where not certified.

    Args:
        light_center: (3,) [m]; offsets: (K, 3) light vertices about it,
            counter-clockwise about the emitting normal.
        pieces: :class:`render.shadow.PieceArrays` of the occluders.
        points_t: points (3, C) [m].
        normal: receiver normal (3,).
        reach: (occluders, C) bool, False where an occluder cannot block any
            ray from the point to the light (its pieces are then left out,
            so an unreachable occluder changes no bit of the result).

    Every edge of a kind (the light's, the occluders') is one row of a
    (rows, C) array, so the compiled program grows with the number of
    occluder pieces, not with the number of edges times pieces.
    """
    dtype = points_t.dtype
    light_normal = poly.polygon_normal(offsets)
    light_radius = jnp.max(jnp.sqrt(jnp.sum(offsets * offsets, axis=-1)))
    unit = jnp.maximum(poly._norm(light_center[:, None] - points_t), light_radius)
    k_count = offsets.shape[0]
    # Light vertices relative to the points, (K, C) per component.
    light = tuple(((light_center[c] + offsets[:, c])[:, None] - points_t[c][None]) / unit for c in range(3))
    light_next = tuple(jnp.roll(v, -1, axis=0) for v in light)
    # The light's cone: inside where m_k . p >= 0, m_k = l_k+1 x l_k.
    cone = lean.cross(light_next, light)
    certified = jnp.all(dot(normal, light) > 0, axis=0)

    owner = np.asarray(pieces.owner)
    piece_count, m_count = pieces.vertices.shape[:2]
    occluder_count = int(owner.max()) + 1
    # Piece vertices relative to the points, (P, M, C) per component.
    rel = tuple((pieces.vertices[:, :, c][:, :, None] - points_t[c][None, None]) / unit for c in range(3))
    rel_next = tuple(jnp.roll(v, -1, axis=1) for v in rel)
    facing = -(pieces.normals[:, 0, None] * rel[0][:, 0] + pieces.normals[:, 1, None] * rel[1][:, 0]
               + pieces.normals[:, 2, None] * rel[2][:, 0])  # (P, C)
    sign = jnp.sign(facing)
    weight = jnp.where(pieces.one_sided[:, None], jnp.where(facing > 0, 1.0, 0.0), sign).astype(dtype)
    weight = jnp.where(reach[owner], weight, 0.0)
    active = weight != 0
    # Inside piece i's cone where m . p >= 0, m = -sign (r_j x r_j+1); (P, M, C) per component.
    inward = tuple(-sign[:, None] * c for c in lean.cross(rel, rel_next))
    height = sum(light_normal[c] * (rel[c] - light[c][:1, None]) for c in range(3))  # (P, M, C)
    for k in range(occluder_count):
        in_front = jnp.all(height[owner == k] >= 0, axis=(0, 1))
        certified = certified & (in_front | ~reach[k])

    def hiding(a, d, exclude=None):
        """Each occluder's hidden interval of the lines a + t d (rows, C), sorted;
        ``exclude`` (rows,) the occluder whose interval is left empty on each row."""
        found = []
        for k in range(occluder_count):
            hulls = []
            for i in np.flatnonzero(owner == k):
                planes = [tuple(inward[c][i, j] for c in range(3)) for j in range(m_count)]
                hulls.append(_interval(a, d, planes) + (active[i],))
            low, high = _hull(hulls)
            if exclude is not None:
                own = (exclude == k)[:, None]
                low, high = jnp.where(own, jnp.inf, low), jnp.where(own, jnp.inf, high)
            found.append((low, high))
        return _sorted(found)

    arcs = []  # (a, b, present, sign) over rows: Lambert's term of a -> b, counted sign times

    def add(a, d, parts, sign, present=True):
        for start, end in parts:
            there = present & (end > start)
            t0, t1 = jnp.where(there, start, 0.0), jnp.where(there, end, 0.0)
            arcs.append((tuple(a[c] + t0 * d[c] for c in range(3)), tuple(a[c] + t1 * d[c] for c in range(3)),
                         there, sign))

    # The hidden parts of the light's edges.
    d = tuple(light_next[c] - light[c] for c in range(3))
    zero, one = jnp.zeros_like(light[0]), jnp.ones_like(light[0])
    add(light, d, _hidden_parts(zero, one, hiding(light, d)), 1.0)
    # The occluders' edges inside the light's cone and no other occluder's.
    a = tuple(v.reshape(piece_count * m_count, -1) for v in rel)
    d = tuple(rel_next[c].reshape(piece_count * m_count, -1) - a[c] for c in range(3))
    low, high = _interval(a, d, [tuple(cone[c][k] for c in range(3)) for k in range(k_count)])
    low, high = jnp.maximum(low, 0.0), jnp.minimum(high, 1.0)
    edge_owner = np.repeat(owner, m_count)
    add(a, d, _visible_parts(low, high, hiding(a, d, edge_owner)), jnp.repeat(weight, m_count, axis=0),
        jnp.repeat(active, m_count, axis=0))
    return -0.5 * _signed_certified_sum(arcs, normal, certified)


def _signed_certified_sum(arcs, normal, certified):
    """sum of sign * (Lambert's edge term) over the arcs where certified, else NaN.

    The rules of :func:`render.lean.certified_sum` with its winding test:
    every present arc's term certified, and not a sum that cancels beyond
    ``lean.CANCELLATION_LIMIT`` where the split sum (whole turns of the arcs'
    angles in the tangent plane plus remainders) would be better conditioned.
    """
    total = scale = split_scale = w_sum = 0.0
    for a, b, present, sign in arcs:  # rows of edges: their terms are summed over the rows
        term, ok = lean.edge_term(a, b, normal, poly.SERIES_LIMIT)
        term = jnp.where(present, sign * term, 0.0)
        total = total + jnp.sum(term, axis=0)
        scale = scale + jnp.sum(jnp.abs(term), axis=0)
        certified = certified & jnp.all(ok | ~present, axis=0)
        w = sign * lean.projected_angle(a, b, normal, present)
        w_sum = w_sum + jnp.sum(w, axis=0)
        split_scale = split_scale + jnp.sum(jnp.abs(term - w), axis=0)
    refused = lean.cancels(total, scale) & lean.split_better(w_sum, split_scale, scale, poly.WINDING_TOLERANCE)
    return jnp.where(certified & ~refused, total, jnp.nan)
