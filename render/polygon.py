"""Irradiance from a uniform one-sided Lambertian convex polygon, unoccluded.

The exact value comes from Lambert's edge (contour) formula applied to the
light polygon clipped to the receiver point's tangent half-space:

    E(x) = -(L / 2) * sum_k  n . (a_k x b_k) * theta_k / |a_k x b_k|,

where a_k, b_k are the end points of boundary edge k relative to x,
theta_k = atan2(|a_k x b_k|, a_k . b_k) the angle the edge subtends, and n
the receiver normal (the minus sign is for vertices counter-clockwise about
the emitting normal). theta/|a x b| is evaluated without acos and without
normalising a near-zero cross product: by its Taylor series in
u = tan^2(theta) for small angles, by atan2 otherwise.

Where the light is small against its distance the edge terms, each of order
(size / distance), cancel to a result of order (size / distance)^2, and the
contour formula loses relative accuracy. There the integrand is smooth over
the light and a fixed cubature of the polygon is accurate to far below the
rounding error of the contour sum; this far-field branch is used when the
light's radius is below ``FAR_FIELD_RATIO`` times its distance. Where the
whole light is above a point's horizon (nearly every far point) the nodes
are the same for every point, one fused loop over the points per node; the
few points whose horizon cuts the light are gathered and their clipped
polygon is fanned.

The edge sum runs first in one fused loop over the points
(:mod:`render.lean`) where the whole light is above the horizon; the
careful form (series, power-of-two scaling, split sum) runs on the points
that loop does not certify, gathered into chunks.

References:
    J. H. Lambert, Photometria (1760); J. Arvo, "Applications of Irradiance
    Tensors to the Simulation of Non-Lambertian Phenomena", SIGGRAPH 1995
    (the contour form of the polygon's irradiance).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from render import lean, quadrature
from render._compact import compacted_map
from render._soa import along, cross, dot
from render._vector import safe_arctan2

# Below this u = tan^2(theta) the series of atan(sqrt(u))/sqrt(u) is summed
# (6 terms; the first omitted term is < u^6/13 ~ 8e-20 relative).
SERIES_LIMIT = 1e-3
# Far-field branch when (light radius about its centroid) / (distance from
# the centroid) is below this ratio; there the degree-9 cubature below errs
# by O(ratio^10) (measured: < 1e-15 relative at ratio 0.07, 3e-13 at 0.14),
# while the contour sum loses about eps / ratio to cancellation.
FAR_FIELD_RATIO = 0.1
# Points per direction of the conical product rule on each fan triangle.
FAR_FIELD_ORDER = 5
# Points per chunk of the careful edge sum, for the points the fast one does not certify.
CAREFUL_CHUNK = 1024
_FAR_BARY, _FAR_WEIGHTS = quadrature.triangle_conical_product(FAR_FIELD_ORDER)


def _power_of_two_scaled(a, b):
    """(a, b) times the power of two that brings their largest component into [0.5, 1).

    The edge terms depend only on the directions of a and b, so the scaling changes
    nothing but the range: exact (no rounding) for normal numbers, with a gradient
    that is exactly the unscaled one (the factor is locally constant), and products
    such as (a . b)^2 of a tiny segment no longer underflow in float32 (whose
    tangents would divide by that zero).
    """
    largest = jnp.maximum(jnp.max(jnp.abs(a), axis=0), jnp.max(jnp.abs(b), axis=0))
    _, exponent = jnp.frexp(jnp.where(largest > 0, largest, 1.0))
    factor = jnp.ldexp(jnp.ones_like(largest), -exponent)
    return a * factor, b * factor


def edge_integral(a, b, normal):
    """Contour integral of n . (v x dv) / |v|^2 along the segment a -> b.

    Args:
        a: start of the segment relative to the receiver point [m], (3, ...).
        b: end of the segment relative to the receiver point [m], (3, ...).
        normal: receiver normal n [1], (3,).

    Returns:
        n . (a x b) * theta / |a x b| [1], shape (...); 0 for a degenerate
        segment and for a segment through the receiver point.
    """
    a, b = _power_of_two_scaled(a, b)
    c = cross(a, b)
    s = dot(c, c)  # |a x b|^2 = |a|^2 |b|^2 sin^2(theta)
    d = dot(a, b)  # |a| |b| cos(theta)
    nc = dot(c, normal)

    series = (d > 0) & (s < SERIES_LIMIT * d * d)
    d_series = jnp.where(series, d, 1.0)
    u = jnp.where(series, s / (d_series * d_series), 0.0)
    q_series = _atan_ratio_series(u) / d_series

    general = (~series) & (s > 0)
    root = jnp.sqrt(jnp.where(general, s, 1.0))
    q_general = jnp.arctan2(root, d) / root

    q = jnp.where(series, q_series, jnp.where(general, q_general, 0.0))
    return nc * q


def edge_split(a, b, normal):
    """The edge integral split as W + R, W the angle of the projected edge.

    W = atan2(n . (a x b), a_p . b_p) is the signed angle the edge subtends
    in the receiver's tangent plane (a_p, b_p: a, b projected onto it), so
    the W of a closed contour sum to 2 pi times its winding number about x.
    R = n.(a x b) theta / |a x b| - W is computed without forming that
    difference: with s = |a x b|^2, s_p = (n . (a x b))^2, s_t = s - s_p,
    d = a . b, d_p = a_p . b_p and theta - theta_p = atan2(N, M),

        N = d_p s_t / (sqrt(s) + sqrt(s_p)) - sqrt(s_p) (n . a)(n . b),
        M = d d_p + sqrt(s s_p),
        R = (n.(a x b) atan2(N, M) - W s_t / (sqrt(s) + sqrt(s_p))) / sqrt(s).

    Where the light is seen at grazing elevation the edge integrals are
    O(1) but sum to a small result; the W sum is then replaced by its exact
    value 2 pi w and only the small R terms are summed.

    Args:
        a: start of the segment relative to the receiver point [m], (3, ...).
        b: end of the segment relative to the receiver point [m], (3, ...).
        normal: receiver normal n [1], (3,).

    Returns:
        (W, R) [1], each of shape (...).
    """
    a, b = _power_of_two_scaled(a, b)
    za = dot(a, normal)
    zb = dot(b, normal)
    a_p = a - along(za, normal)
    b_p = b - along(zb, normal)
    c = cross(a, b)
    cz = dot(c, normal)
    c_t = c - along(cz, normal)
    s_t = dot(c_t, c_t)
    d_p = dot(a_p, b_p)
    d = d_p + za * zb
    s_p = cz * cz
    s = s_p + s_t
    w = safe_arctan2(cz, d_p)

    # General case: the angle-difference form.
    ok = s > 0
    root = jnp.sqrt(jnp.where(ok, s, 1.0))
    root_p = jnp.abs(cz)
    num = d_p * s_t / (root + root_p) - root_p * za * zb
    den = d * d_p + root * root_p
    r_general = jnp.where(ok, (cz * safe_arctan2(num, den) - w * s_t / (root + root_p)) / root, 0.0)

    # Small 3D angle: theta / |a x b| = g(u) / d with u = tan^2(theta) and
    # g(u) = atan(sqrt u) / sqrt u = sum_k (-u)^k / (2k + 1).
    small = (d > 0) & (s < SERIES_LIMIT * d * d)
    d_safe = jnp.where(small, d, 1.0)
    u = jnp.where(small, s / (d_safe * d_safe), 0.0)
    r_small_3d = cz * _atan_ratio_series(u) / d_safe - w

    # Both angles small: g(u) / d - g(u_p) / d_p by the divided difference
    # of the series, u - u_p = (s_t d_p^2 - s_p (n.a)(n.b)(d + d_p)) / (d d_p)^2.
    both = small & (d_p > 0) & (s_p < SERIES_LIMIT * d_p * d_p)
    dp_safe = jnp.where(both, d_p, 1.0)
    u_p = jnp.where(both, s_p / (dp_safe * dp_safe), 0.0)
    du = (s_t * dp_safe * dp_safe - s_p * za * zb * (d_safe + dp_safe)) / (d_safe * dp_safe) ** 2
    r_both = cz * (
        du * _atan_ratio_divided_difference(u, u_p) / d_safe
        - _atan_ratio_series(u_p) * za * zb / (d_safe * dp_safe)
    )
    r = jnp.where(both, r_both, jnp.where(small, r_small_3d, r_general))
    return w, r


_SERIES_COEFFS = lean.SERIES_COEFFS


def _atan_ratio_series(u):
    """atan(sqrt u) / sqrt u for 0 <= u < SERIES_LIMIT (truncation < u^6 / 13)."""
    total = jnp.zeros_like(u)
    for coeff in reversed(_SERIES_COEFFS):
        total = coeff + u * total
    return total


def _atan_ratio_divided_difference(u, v):
    """(g(u) - g(v)) / (u - v) for the series g above, also at u = v."""
    total = jnp.zeros_like(u)
    power_sum = jnp.ones_like(u)  # sum_{j<k} u^j v^(k-1-j), k = 1
    v_power = v
    for coeff in _SERIES_COEFFS[1:]:
        total = total + coeff * power_sum
        power_sum = u * power_sum + v_power
        v_power = v_power * v
    return total


# The split form is evaluated where the plain edge sum cancels by more than
# this factor (its relative rounding error would exceed ~1e-14 in float64);
# the fused sums of render.lean refuse the same points.
CANCELLATION_LIMIT = lean.CANCELLATION_LIMIT
# |sum W - 2 pi w| below this [rad] means the receiver point's foot is not
# on the projected boundary, so the W sum is exactly 2 pi w.
WINDING_TOLERANCE = 1e-3


class Segments(NamedTuple):
    """A closed contour as a fixed number of directed segments.

    Component-first fields (see :mod:`render._soa`): ``starts[k]`` and
    ``ends[k]`` have shape (3, N) (or broadcast to it), ``present[k]`` shape
    (N,) or (). Absent segments hold arbitrary finite values and must be
    masked by every consumer: with fused multiply-add, a x a need not round
    to 0. Clipping a convex contour adds one segment (the closing chord), so
    the size stays static under jit and vmap.
    """

    starts: tuple
    ends: tuple
    present: tuple


def polygon_segments(vertices) -> Segments:
    """The contour v_0 -> v_1 -> ... -> v_0 of a sequence of vertex fields (3, ...)."""
    vertices = tuple(vertices)
    ends = vertices[1:] + vertices[:1]
    return Segments(vertices, ends, tuple(jnp.asarray(True) for _ in vertices))


def clip(segments: Segments, height) -> Segments:
    """Clip a convex contour to the half-space height(p) >= 0.

    Args:
        segments: the contour.
        height: function of a point field (3, N) returning a signed height
            (N,); kept where >= 0. It must be affine in p.

    Returns:
        The clipped contour: every segment cut to the kept side (absent if
        wholly outside), plus last the chord from the exit point to the entry
        point along the plane (absent when nothing is cut).
    """
    starts, ends, present = [], [], []
    exit_point = entry_point = 0.0
    cut = jnp.asarray(False)
    for a, b, here in zip(*segments):
        h_a, h_b = height(a), height(b)
        a_in, b_in = h_a >= 0, h_b >= 0
        crosses = a_in != b_in
        t = jnp.where(crosses, h_a / jnp.where(crosses, h_a - h_b, 1.0), 0.0)
        hit = a + t * (b - a)
        starts.append(jnp.where(a_in, a, hit))
        ends.append(jnp.where(b_in, b, hit))
        present.append(here & (a_in | b_in))
        exits = here & a_in & ~b_in
        exit_point = exit_point + jnp.where(exits, hit, 0.0)
        entry_point = entry_point + jnp.where(here & ~a_in & b_in, hit, 0.0)
        cut = cut | exits
    zero = jnp.zeros_like(starts[0])
    starts.append(exit_point + zero)
    ends.append(entry_point + zero)
    present.append(cut)
    return Segments(tuple(starts), tuple(ends), tuple(present))


def clip_stacked(starts, ends, present, height):
    """:func:`clip` of a stacked contour: fields (3, S, N), present (S, N) -> S + 1 slots.

    One array expression over the slots instead of S unrolled ones (a smaller
    program to compile); the closing chord is appended as the last slot.
    """
    h_a, h_b = height(starts), height(ends)
    a_in, b_in = h_a >= 0, h_b >= 0
    crosses = a_in != b_in
    t = jnp.where(crosses, h_a / jnp.where(crosses, h_a - h_b, 1.0), 0.0)
    hit = starts + t * (ends - starts)
    exits = present & a_in & ~b_in
    enters = present & ~a_in & b_in
    exit_point = jnp.sum(jnp.where(exits, hit, 0.0), axis=1, keepdims=True)
    entry_point = jnp.sum(jnp.where(enters, hit, 0.0), axis=1, keepdims=True)
    starts = jnp.concatenate([jnp.where(a_in, starts, hit), exit_point], axis=1)
    ends = jnp.concatenate([jnp.where(b_in, ends, hit), entry_point], axis=1)
    present = jnp.concatenate([present & (a_in | b_in), jnp.any(exits, axis=0, keepdims=True)], axis=0)
    return starts, ends, present


def horizon(normal, base=0.0):
    """Height above the receiver's tangent plane, base + n . p, for :func:`clip`."""
    return lambda p: base + dot(normal, p)


def plain_sum(segments: Segments, normal):
    """sum_k T_k over a contour, and sum_k |T_k| (its rounding scale)."""
    total = scale = 0.0
    for a, b, here in zip(*segments):
        term = jnp.where(here, edge_integral(a, b, normal), 0.0)
        total = total + term
        scale = scale + jnp.abs(term)
    return total, scale


def split_sum(segments: Segments, normal):
    """2 pi w + sum_k R_k over a contour, its rounding scale, and whether the
    W sum is a whole number w of turns (else the split is void)."""
    w_sum = r_sum = r_scale = 0.0
    for a, b, here in zip(*segments):
        w, r = edge_split(a, b, normal)
        r = jnp.where(here, r, 0.0)
        w_sum = w_sum + jnp.where(here, w, 0.0)
        r_sum = r_sum + r
        r_scale = r_scale + jnp.abs(r)
    turns = jnp.round(w_sum / (2 * jnp.pi))
    whole = jnp.abs(w_sum - 2 * jnp.pi * turns) < WINDING_TOLERANCE
    return 2 * jnp.pi * turns + r_sum, 2 * jnp.pi * jnp.abs(turns) + r_scale, whole


def contour_sum(segments: Segments, normal):
    """Edge-integral sum of a contour in its better conditioned form.

    Plain: sum_k T_k. Split: 2 pi w + sum_k R_k. Each sum's rounding error is
    about eps times the sum of its terms' magnitudes; where the plain sum
    cancels by more than ``CANCELLATION_LIMIT`` the split is evaluated too
    (for the whole batch, only if any point needs it) and the one with the
    smaller magnitude ratio is returned.

    Args:
        segments: the contour, relative to each receiver point, in any length
            unit (the sum is scale-invariant), fields of shape (3, N).
        normal: receiver normal [1], (3,).

    Returns:
        The sum [1], (N,).
    """
    plain, plain_scale = plain_sum(segments, normal)
    ill = plain_scale > CANCELLATION_LIMIT * jnp.abs(plain)

    def with_split():
        split, split_scale, whole = split_sum(segments, normal)
        better = whole & (split_scale * jnp.abs(plain) < plain_scale * jnp.abs(split))
        return jnp.where(better, split, plain)

    return jax.lax.cond(jnp.any(ill), with_split, lambda: plain)


def contour_sum_stacked(segments: Segments, normal):
    """:func:`contour_sum` of one stacked slot: fields (3, S, N), present (S, N),
    summed over the S axis (one array expression instead of S unrolled ones)."""
    (a,), (b,), (here,) = segments
    plain_terms = jnp.where(here, edge_integral(a, b, normal), 0.0)
    plain = jnp.sum(plain_terms, axis=0)
    plain_scale = jnp.sum(jnp.abs(plain_terms), axis=0)
    ill = plain_scale > CANCELLATION_LIMIT * jnp.abs(plain)

    def with_split():
        w, r = edge_split(a, b, normal)
        r = jnp.where(here, r, 0.0)
        w_sum = jnp.sum(jnp.where(here, w, 0.0), axis=0)
        turns = jnp.round(w_sum / (2 * jnp.pi))
        whole = jnp.abs(w_sum - 2 * jnp.pi * turns) < WINDING_TOLERANCE
        split = 2 * jnp.pi * turns + jnp.sum(r, axis=0)
        split_scale = 2 * jnp.pi * jnp.abs(turns) + jnp.sum(jnp.abs(r), axis=0)
        better = whole & (split_scale * jnp.abs(plain) < plain_scale * jnp.abs(split))
        return jnp.where(better, split, plain)

    return jax.lax.cond(jnp.any(ill), with_split, lambda: plain)


def _cubature(offsets, apex, normal, light_normal):
    """Integral of cos(theta_x) cos(theta_y) / r^2 over the clipped polygon [1].

    Signed fan of triangles (centre, start_k, end_k) over the clipped
    boundary, each integrated with a degree-9 conical product rule. The
    vertices stay offsets from the light's centre (3, K, 1) and ``apex`` is
    the centre relative to each point (3, N), so a small light keeps its
    shape. All triangles and quadrature points are one array expression
    (this runs on chunks of the few points whose horizon cuts the light).
    """
    starts = jnp.broadcast_to(offsets, offsets.shape[:2] + apex.shape[1:])
    ends = jnp.roll(starts, -1, axis=1)
    present = jnp.ones(starts.shape[1:], bool)
    starts, ends, present = clip_stacked(starts, ends, present, horizon(normal, dot(normal, apex)[None]))
    area = jnp.where(present, 0.5 * dot(cross(starts, ends), light_normal), 0.0)  # (S, N)
    bary = jnp.asarray(_FAR_BARY, apex.dtype)  # (Q, 3)
    weights = jnp.asarray(_FAR_WEIGHTS, apex.dtype)  # (Q,)
    # Quadrature points relative to x, (3, Q, S, N).
    pts = (apex[:, None, None, :] + bary[None, :, 1, None, None] * starts[:, None]
           + bary[None, :, 2, None, None] * ends[:, None])
    f = _integrand(pts, normal, light_normal)
    return jnp.sum(area * jnp.sum(weights[:, None, None] * f, axis=0), axis=0)


def _integrand(pts, normal, light_normal):
    """cos(theta_x) cos(theta_y) / r^2 at light points ``pts`` relative to x, fields (3, ...)."""
    r2 = dot(pts, pts)
    return dot(pts, normal) * (-dot(pts, light_normal)) / (r2 * r2)


def _whole_cubature(offsets, apex, inverse, normal, light_normal):
    """:func:`_cubature` of the whole (unclipped) polygon, for points that see all of it above
    their horizon: the same fan and rule, whose nodes are then the same for every point.

    Args:
        offsets: vertices relative to the light's centre [m], (K, 3).
        apex: the centre relative to each point, in units of the point's distance, (3, N).
        inverse: 1 / that unit [1/m], (N,).
    """
    bary = jnp.asarray(_FAR_BARY, apex.dtype)  # (Q, 3)
    weights = jnp.asarray(_FAR_WEIGHTS, apex.dtype)  # (Q,)
    ends = jnp.roll(offsets, -1, axis=0)
    area = 0.5 * jnp.cross(offsets, ends) @ light_normal  # (K,)
    nodes = (bary[:, None, 1, None] * offsets[None] + bary[:, None, 2, None] * ends[None]).reshape(-1, 3).T  # (3, QK)
    node_weights = (weights[:, None] * area[None]).reshape(-1)  # (QK,)

    def node(m, total):  # one node for every point: a fused loop over the points, nothing (QK, N) is held
        return total + node_weights[m] * _integrand(apex + nodes[:, m, None] * inverse, normal, light_normal)

    total = jax.lax.fori_loop(0, nodes.shape[1], node, jnp.zeros(apex.shape[1:], apex.dtype))
    return total * (inverse * inverse)  # the areas in units of the point's distance


def _far_field(offsets, apex_far, unit_far, use_far, normal, light_normal):
    """The far-field cubature of every point where ``use_far`` (0 elsewhere), (N,).

    Where the whole light is above a point's horizon (nearly every far point) the fan of the
    unclipped polygon is integrated (:func:`_whole_cubature`); the points whose horizon cuts the
    light are gathered and clipped (:func:`_cubature`).
    """
    inverse = 1.0 / unit_far
    apex = apex_far * inverse
    whole = jnp.all(dot(normal, apex_far)[None] + (offsets @ normal)[:, None] >= 0, axis=0)  # every vertex

    def clipped(rows):
        return _cubature(offsets.T[:, :, None] * inverse[rows], apex[:, rows], normal, light_normal)

    cut = compacted_map(use_far & ~whole, clipped, CAREFUL_CHUNK, apex.dtype)
    return jnp.where(whole, _whole_cubature(offsets, apex, inverse, normal, light_normal), cut)


def polygon_normal(vertices):
    """Unit normal of a planar polygon by Newell's method; (K, 3) -> (3,)."""
    total = jnp.sum(jnp.cross(vertices, jnp.roll(vertices, -1, axis=0)), axis=0)
    length = jnp.sqrt(jnp.sum(total * total))
    return total / jnp.where(length > 0, length, 1.0)


def _norm(v):
    """|v| of a field (3, ...), with a finite gradient at 0."""
    sq = dot(v, v)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def relative_vertices(center, offsets, points_t, in_front, stand_in):
    """Light vertices relative to each point, (K,) fields (3, N), with stand-ins
    where a point is not in front. Near the light they are differences of
    positions (exact for nearby points, Sterbenz)."""
    vertices = []
    for k in range(offsets.shape[0]):
        rel = (center + offsets[k])[:, None] - points_t
        vertices.append(jnp.where(in_front, rel, (offsets[k] - stand_in)[:, None]))
    return vertices


def _careful_edge_sum(center, offsets, points_t, normal, light_radius):
    """-1/2 times the careful edge sum (E / L) of the light clipped to the
    horizon, for points (3, C) all strictly in front of the light."""
    unit = jnp.maximum(_norm(center[:, None] - points_t), light_radius)
    vertices = jnp.stack([(center + offsets[k])[:, None] - points_t for k in range(offsets.shape[0])], axis=1) / unit
    present = jnp.ones(vertices.shape[1:], bool)
    starts, ends, present = clip_stacked(vertices, jnp.roll(vertices, -1, axis=1), present, horizon(normal))
    return -0.5 * contour_sum_stacked(Segments((starts,), (ends,), (present,)), normal)


def polygon_irradiance(center, offsets, radiance, points, normal):
    """Irradiance E [W/m^2] from a uniform convex polygon light, unoccluded.

    Args:
        center: a point inside the light, e.g. its centroid [m], (3,).
        offsets: vertices relative to ``center`` [m], (K, 3),
            counter-clockwise about the emitting normal.
        radiance: emitted radiance L [W/(m^2 sr)], scalar.
        points: receiver points [m], (N, 3).
        normal: receiver normal n [1], (3,).

    Returns:
        E [W/m^2], (N,). Exactly 0 where a point is not strictly in front of
        the light's plane or sees none of the light above its horizon.
    """
    light_normal = polygon_normal(offsets)
    light_radius = jnp.max(jnp.sqrt(jnp.sum(offsets * offsets, axis=-1)))

    points_t = points.T  # (3, N), see render._soa
    apex = center[:, None] - points_t
    in_front = dot(apex, light_normal) < 0
    far = light_radius < FAR_FIELD_RATIO * _norm(apex)

    # Points not in front get a stand-in point in front so that no branch
    # can produce NaN (which would leak into gradients through the where).
    # The cubature is evaluated only where it is used, elsewhere on a
    # stand-in far in front (near points would overflow 1/r^4).
    stand_in = light_radius * light_normal
    apex = jnp.where(in_front, apex, -stand_in[:, None])
    use_far = far & in_front
    apex_far = jnp.where(use_far, apex, -(2.0 / FAR_FIELD_RATIO) * stand_in[:, None])

    # Both estimates are invariant under a common scaling of all lengths:
    # evaluate them in units of each point's distance to the light, so that
    # nothing underflows or overflows (float32 at micrometre scales).
    unit = jnp.maximum(_norm(apex), light_radius)
    unit_far = _norm(apex_far)
    # The edge sum in one fused loop where it certifies itself (render.lean);
    # the careful form, on the compacted remainder, elsewhere.
    near = in_front & ~far

    def fused():
        vertices = [lean.components(v / unit) for v in relative_vertices(center, offsets, points_t, in_front, stand_in)]
        # Only where the whole light is above the horizon: no clipping, a smaller loop.
        above = functools.reduce(jnp.logical_and, [lean.dot(v, normal) > 0 for v in vertices])
        fast = lean.certified_sum(lean.polygon(vertices), normal, SERIES_LIMIT)
        return jnp.where(above, fast, jnp.nan)

    # The conditional also keeps the fused loop whole: its result has several consumers, and
    # without a boundary XLA splits the loop at every edge's arctan2 (measured 2x slower).
    fast = jax.lax.cond(jnp.any(near), fused, lambda: jnp.full(points.shape[:1], jnp.nan, points.dtype))
    uncertified = jnp.isnan(fast)
    need = uncertified & near

    def careful(rows):
        return _careful_edge_sum(center, offsets, points_t[:, rows], normal, light_radius)

    slow = compacted_map(need, careful, CAREFUL_CHUNK, points.dtype)
    exact = jnp.where(need, slow, -0.5 * jnp.where(uncertified, 0.0, fast))
    cubed = jax.lax.cond(
        jnp.any(use_far),
        lambda: _far_field(offsets, apex_far, unit_far, use_far, normal, light_normal),
        lambda: jnp.zeros(points.shape[:1], points.dtype),
    )
    factor = jnp.where(far, cubed, exact)
    return jnp.where(in_front, radiance * factor, 0.0)
