"""Exact irradiance with opaque convex occluders: soft shadows without noise.

Seen from a receiver point x, an opaque convex polygon blocks the set of
directions of its own cone (the cone from x over the polygon). The light
x sees is the light's cone minus the union of the occluders' cones, cut to
the part between x and the light's plane. Every piece is a convex cone over
a planar contour, and Lambert's edge formula needs only the directions of
the contour's vertices, not their depths: so an occluder polygon clipped by

  * the light's plane (only the part in front of the light can block),
  * the planes through x and each light edge, and x's tangent plane

is exactly the contour of the blocked part of the light. Its irradiance is
subtracted from the closed-form unoccluded value. A box is the union of its
faces that face x; their cones tile the box's cone without overlap. Several
occluders are combined by inclusion-exclusion over the occluders: the cone
of an intersection is one piece's clipped contour clipped again by the
planes of the other pieces (their edge planes and the chord where the light
plane cut them). Every array has a fixed size, so all of this jits, vmaps
and differentiates; the penumbra's dependence on the light's size and
position and on the occluders' geometry flows through the clipped vertices.

Work follows what each point sees. Cheap tests on every point find the
occluders that can reach it (bounding cones that overlap the light's) and
the points in umbra (every ray to a light vertex hits one convex occluder:
the result is exactly 0). Only the remaining points are gathered, in
chunks, into the clipping kernel; the kernel skips the pieces and the
intersections that no point of the chunk can see. For a polygon light a
fused kernel (:mod:`render.lean`, one piece clipped by the light's cone in
one loop over the points) runs first and certifies each point's result;
the careful kernel runs only on the points it refuses (occluders crossing
the light's plane or the horizon, edge sums the careful kernel would
split). Points where two occluders' cones can meet go to the boundary-arc
kernel (:mod:`render.arc_shadow`: the blocked part's boundary from
intervals along the edges, no inclusion-exclusion), and to the careful
kernel only where it refuses them. A scene without
occluders runs the unoccluded renderer alone, and a point that no occluder
reaches gets exactly the unoccluded value.

In the careful kernel the union of more than one occluder costs 2^m - 1
intersection terms for m occluders that overlap as seen from some point of
a chunk.
"""

from __future__ import annotations

import functools
import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from render import lean
from render.arc_shadow import blocked_arc_kernel
from render import polygon as poly
from render import raytrace
from render.disk_shadow import blocked_disk_value
from render._compact import compacted_map
from render._soa import cross, dot
from render.scene import BoxOccluder, PolygonOccluder, QuadOccluder, box_face_normals, box_faces, quad_vertices

# Points per chunk of the careful clipping kernel.
CHUNK = 512
# Points per chunk of the fused clipping kernel (render.lean), tried first:
# large, so that XLA spreads each loop over the CPU's threads.
LEAN_CHUNK = 32768
# Points per chunk of the boundary-arc kernel (render.arc_shadow), run where two
# occluders' cones can meet; False leaves those points to the careful kernel.
ARC_CHUNK = 8192
ARC_KERNEL = True
# The fused kernel is compiled only for calls with at least this many
# points (it adds seconds of compilation, which small calls do not repay).
LEAN_MIN_POINTS = 8192
# ... and only for lights of at most this many vertices: its loops are unrolled over the light's
# cone planes: compiling it for a 24-gon at 9216 points passed 10 GB, for a disk's 32-gon at
# 262144 points (bench/irradiance_throughput.py) the process was killed for memory.
LEAN_MAX_LIGHT_VERTICES = 8
# A chord from the light-plane cut that subtends less than this angle [rad]
# is not used as a clipping plane (its plane would be rounding noise); the
# region it would cut off is smaller than its angle.
CHORD_ANGLE_MIN = 1e-10
# Added to the reach test's angular bound [rad] against rounding.
REACH_MARGIN = 1e-6


class Piece(NamedTuple):
    """One convex planar part of an occluder, in world coordinates.

    Attributes:
        vertices: (M, 3) [m], counter-clockwise about ``normal``.
        normal: unit normal (3,) [1].
        one_sided: True for a box face, which blocks only from the side its
            outward ``normal`` points to (the back faces are hidden behind
            the front ones).
    """

    vertices: jax.Array
    normal: jax.Array
    one_sided: bool


class Bounds(NamedTuple):
    """Bounding sphere of an occluder: centre (3,) [m], radius [m]."""

    center: jax.Array
    radius: jax.Array


def occluder_pieces(occluder) -> list[Piece]:
    """The convex pieces whose cones tile the occluder's cone."""
    if isinstance(occluder, QuadOccluder):
        return [Piece(quad_vertices(occluder), occluder.normal, False)]
    if isinstance(occluder, PolygonOccluder):
        return [Piece(occluder.vertices, poly.polygon_normal(occluder.vertices), False)]
    if isinstance(occluder, BoxOccluder):
        faces, normals = box_faces(occluder), box_face_normals(occluder)
        return [Piece(faces[k], normals[k], True) for k in range(6)]
    raise TypeError(f"unknown occluder type {type(occluder).__name__}")


def occluder_bounds(occluder) -> Bounds:
    """A sphere containing the occluder."""
    if isinstance(occluder, QuadOccluder):
        return Bounds(occluder.center, 0.5 * jnp.sqrt(jnp.sum(occluder.size**2)))
    if isinstance(occluder, PolygonOccluder):
        centroid = jnp.mean(occluder.vertices, axis=0)
        return Bounds(centroid, jnp.max(jnp.sqrt(jnp.sum((occluder.vertices - centroid) ** 2, axis=-1))))
    if isinstance(occluder, BoxOccluder):
        return Bounds(occluder.center, 0.5 * jnp.sqrt(jnp.sum(occluder.size**2)))
    raise TypeError(f"unknown occluder type {type(occluder).__name__}")


# --- per-point classification (every point, cheap) --------------------------------


def _half_angle(radius, distance):
    """Half-angle [rad] of the cone from a point over a sphere; pi where inside."""
    inside = distance <= radius
    ratio = jnp.where(inside, 0.0, radius / jnp.where(inside, 1.0, distance))
    return jnp.where(inside, jnp.pi, jnp.arcsin(ratio))


def reaches(bounds: Bounds, light_center, light_radius, light_normal, points_t, normal):
    """Whether the occluder can block any ray from each point to the light, (N,).

    Conservative: True unless the bounding cones of the occluder and of the
    light do not overlap, or the occluder lies wholly behind the light's
    plane or below the point's horizon.
    """
    to_light = light_center[:, None] - points_t
    to_occluder = bounds.center[:, None] - points_t
    d_light, d_occluder = poly._norm(to_light), poly._norm(to_occluder)
    between = poly.safe_arctan2(poly._norm(cross(to_light, to_occluder)), dot(to_light, to_occluder))
    overlap = between <= _half_angle(light_radius, d_light) + _half_angle(bounds.radius, d_occluder) + REACH_MARGIN
    in_front_of_light = dot(light_normal, bounds.center - light_center) > -bounds.radius
    above_horizon = dot(normal, to_occluder) > -bounds.radius
    return overlap & in_front_of_light & above_horizon


def occluder_corners(occluder):
    """The occluder's vertices [m], (V, 3) (a box's 8 corners)."""
    if isinstance(occluder, BoxOccluder):
        signs = np.array(list(itertools.product((-0.5, 0.5), repeat=3)))  # (8, 3)
        return occluder.center + (signs * occluder.size) @ occluder.axes
    (piece,) = occluder_pieces(occluder)
    return piece.vertices


def reaches_projected(corners, light_center, offsets, light_normal, points_t):
    """Whether the occluder's central projection from each point onto the
    light's plane can overlap the light, (N,).

    The projection of the occluder's part in front of the light lies in the
    convex hull of its projected corners (a central projection keeps convex
    hulls while every corner is on the point's side of the plane through it
    parallel to the light); its bounding box is compared with the light's.
    Conservative: True where a corner is not on that side, unless no corner
    is in front of the light's plane or none is nearer to it than the point.
    """
    e1 = offsets[1] - offsets[0]
    e1 = e1 / jnp.sqrt(jnp.sum(e1 * e1))
    e2 = jnp.cross(light_normal, e1)
    light_u, light_v = offsets @ e1, offsets @ e2
    margin = 1e-6 * jnp.max(jnp.sqrt(jnp.sum(offsets * offsets, axis=-1)))
    rel = points_t - light_center[:, None]  # x - c, (3, N)
    s_x = dot(light_normal, rel)
    valid = jnp.asarray(True)
    some_in_front = some_nearer = jnp.asarray(False)
    lo_u = lo_v = jnp.inf
    hi_u = hi_v = -jnp.inf
    for q in corners:
        d = q[:, None] - points_t
        s_q = dot(light_normal, q - light_center)
        gap = s_x - s_q
        ok = gap > 1e-9 * jnp.abs(s_x)
        valid = valid & ok
        some_in_front = some_in_front | (s_q >= 0)
        some_nearer = some_nearer | ok
        t = s_x / jnp.where(ok, gap, 1.0)
        proj = rel + t * d
        u, v = dot(e1, proj), dot(e2, proj)
        lo_u, hi_u = jnp.minimum(lo_u, u), jnp.maximum(hi_u, u)
        lo_v, hi_v = jnp.minimum(lo_v, v), jnp.maximum(hi_v, v)
    overlap = ((lo_u <= jnp.max(light_u) + margin) & (hi_u >= jnp.min(light_u) - margin)
               & (lo_v <= jnp.max(light_v) + margin) & (hi_v >= jnp.min(light_v) - margin))
    # Wholly behind the light's plane, or wholly at or beyond the point's
    # level: nothing of it lies between the point and the light.
    return some_in_front & some_nearer & (~valid | overlap)


def segment_blocked(occluder, points_t, targets):
    """Whether the occluder meets the segment from each point x to x + target,
    (N,); the shadow-ray test of :mod:`render.raytrace`, with no end margin."""
    origin = tuple(points_t)
    end = tuple(points_t + targets)
    return raytrace.segment_hits(occluder, origin, end, 0.0)


def covers(occluder, light_vertices, points_t):
    """Whether the convex occluder hides every light vertex from each point,
    hence (by convexity) the whole light: the point is in umbra. (N,)."""
    hidden = jnp.asarray(True)
    for vertex in light_vertices:
        hidden = hidden & segment_blocked(occluder, points_t, vertex[:, None] - points_t)
    return hidden


# --- the clipping kernel (points that need it, in chunks) -------------------------
#
# A contour is held as arrays over a fixed number S of segment slots:
# starts and ends (S, 3, C), present (S, C), for a chunk of C points. Each
# slot is a contiguous (3, C) block (fast element-wise code, see
# render._soa), and clipping scans over the planes so that the compiled
# program does not grow with their number. A plane is a height
# h(p) = m . p + b, kept where h >= 0, with m (3, C) and b (C,).


class PieceArrays(NamedTuple):
    """All pieces of all occluders, padded to M vertices.

    Attributes:
        vertices: (P, M, 3) [m]; a piece with fewer vertices repeats its last.
        normals: (P, 3) unit normals, vertices ccw about them.
        one_sided: (P,) bool, True for box faces.
        edges: (P, M) bool, False for the padding edges.
        owner: (P,) int, the occluder each piece belongs to (NumPy, static).
    """

    vertices: jax.Array
    normals: jax.Array
    one_sided: jax.Array
    edges: jax.Array
    owner: object


def stack_pieces(occluders) -> PieceArrays:
    """The pieces of every occluder as padded arrays."""
    pieces, owner = [], []
    for k, occluder in enumerate(occluders):
        for piece in occluder_pieces(occluder):
            pieces.append(piece)
            owner.append(k)
    m = max(p.vertices.shape[0] for p in pieces)
    vertices, edges = [], []
    for p in pieces:
        count = p.vertices.shape[0]
        pad = jnp.repeat(p.vertices[-1:], m - count, axis=0)
        vertices.append(jnp.concatenate([p.vertices, pad], axis=0))
        edges.append(np.arange(m) < count - 1)
        edges[-1][m - 1] = True  # the closing edge, last vertex (or its copy) -> first
    return PieceArrays(jnp.stack(vertices), jnp.stack([p.normal for p in pieces]),
                       jnp.asarray([p.one_sided for p in pieces]), jnp.asarray(np.stack(edges)),
                       np.asarray(owner))


def _height(m, b, p):
    """m . p + b for a plane (m (3, C), b (C,)) and points p (..., 3, C)."""
    return m[0] * p[..., 0, :] + m[1] * p[..., 1, :] + m[2] * p[..., 2, :] + b


def _clip_arrays(contour, m, b, slot):
    """Clip a contour (starts, ends, present) to m . p + b >= 0; the chord goes to ``slot``."""
    starts, ends, present = contour
    h_a, h_b = _height(m, b, starts), _height(m, b, ends)
    a_in, b_in = h_a >= 0, h_b >= 0
    crosses = a_in != b_in
    t = jnp.where(crosses, h_a / jnp.where(crosses, h_a - h_b, 1.0), 0.0)[:, None]
    hit = starts + t * (ends - starts)
    exits = present & a_in & ~b_in
    enters = present & ~a_in & b_in
    exit_point = jnp.sum(jnp.where(exits[:, None], hit, 0.0), axis=0)
    entry_point = jnp.sum(jnp.where(enters[:, None], hit, 0.0), axis=0)
    starts = jnp.where(a_in[:, None], starts, hit)
    ends = jnp.where(b_in[:, None], ends, hit)
    present = present & (a_in | b_in)
    starts = jax.lax.dynamic_update_index_in_dim(starts, exit_point, slot, 0)
    ends = jax.lax.dynamic_update_index_in_dim(ends, entry_point, slot, 0)
    present = jax.lax.dynamic_update_index_in_dim(present, jnp.any(exits, axis=0), slot, 0)
    return starts, ends, present


# Up to this many planes are clipped in unrolled code (fast); more (a disk's
# polygon) in a scan, so that the compiled program stays small.
UNROLL_PLANES = 8


def _clip_all(contour, planes_m, planes_b, first_slot):
    """Clip by planes (Q, 3, C), (Q, C) in turn; chords into slots first_slot + q."""
    count = planes_m.shape[0]
    if count <= UNROLL_PLANES:
        for q in range(count):
            contour = _clip_arrays(contour, planes_m[q], planes_b[q], first_slot + q)
        return contour

    def step(carry, plane):
        q, m, b = plane
        return _clip_arrays(carry, m, b, first_slot + q), None

    contour, _ = jax.lax.scan(step, contour, (jnp.arange(count), planes_m, planes_b))
    return contour


def _contour_value(contour, normal):
    """Edge sum of an array contour (S slots), in its better conditioned form.

    Summed as one array expression over the slots: faster here than slot by
    slot, and the compiled program stays small.
    """
    starts, ends, present = contour
    segments = poly.Segments((jnp.moveaxis(starts, 0, 1),), (jnp.moveaxis(ends, 0, 1),), (present,))
    return poly.contour_sum_stacked(segments, normal)


def _blocked_kernel(light_center, offsets, pieces: PieceArrays, points_t, normal, reach, disk_radius=None):
    """Edge sum over the union of the blocked cones, as E / L [1], (C,).

    Args:
        light_center: (3,) [m]; offsets: (K, 3) light vertices about it.
        pieces: the occluders' pieces (:func:`stack_pieces`).
        points_t: chunk of points (3, C) [m].
        normal: receiver normal (3,).
        reach: (occluders, C) masks from :func:`reaches`.
        disk_radius: None for a polygon light; for a disk light of this
            radius [m] (centre ``light_center``), ``offsets`` is a polygon
            circumscribing it, and each clipped contour is cut to the disk
            exactly (:func:`render.disk_shadow.blocked_disk_value`).
    """
    dtype = points_t.dtype
    light_normal = poly.polygon_normal(offsets)
    light_radius = jnp.max(jnp.sqrt(jnp.sum(offsets * offsets, axis=-1)))
    apex = light_center[:, None] - points_t
    unit = jnp.maximum(poly._norm(apex), light_radius)
    light = ((light_center + offsets)[:, :, None] - points_t[None]) / unit  # (K, 3, C)
    k_count, m_count = offsets.shape[0], pieces.vertices.shape[1]
    occluder_count = reach.shape[0]
    slots = m_count + k_count + 2  # a single piece's contour; intersections append (M + 1) each
    zeros = jnp.zeros(points_t.shape[1:], dtype)

    # Cone of the light cut to the horizon: inside where -(l_k x l_k+1) . p >= 0, n . p >= 0.
    cone_m = jnp.concatenate([-cross(jnp.moveaxis(light, 1, 0), jnp.moveaxis(jnp.roll(light, -1, 0), 1, 0)).swapaxes(0, 1),
                              jnp.broadcast_to(normal[None, :, None], (1, 3) + zeros.shape).astype(dtype)])
    cone_b = jnp.zeros((k_count + 1,) + zeros.shape, dtype)
    plane_m_light = jnp.broadcast_to(light_normal[:, None], (3,) + zeros.shape).astype(dtype)
    plane_b_light = -dot(light_normal, light[0])

    def clip_piece(vertices, piece_normal, one_sided, edges):
        rel = (vertices[:, :, None] - points_t[None]) / unit  # (M, 3, C)
        facing = -dot(piece_normal, rel[0])
        sign = jnp.sign(facing)
        weight = jnp.where(one_sided, jnp.where(facing > 0, 1.0, 0.0), sign).astype(dtype)
        nxt = jnp.roll(rel, -1, axis=0)
        edge_m = cross(jnp.moveaxis(rel, 1, 0), jnp.moveaxis(nxt, 1, 0)).swapaxes(0, 1)  # (M, 3, C)
        active = edges[:, None]
        own_m = jnp.where(active[:, None], -sign * edge_m, 0.0)
        own_b = jnp.where(active, 0.0, 1.0) + zeros
        pad = jnp.zeros((slots - m_count, 3) + zeros.shape, dtype)
        contour = (jnp.concatenate([rel, pad]), jnp.concatenate([nxt, pad]),
                   jnp.concatenate([jnp.broadcast_to(active, (m_count,) + zeros.shape),
                                    jnp.zeros((slots - m_count,) + zeros.shape, bool)]))
        contour = _clip_arrays(contour, plane_m_light, plane_b_light, m_count)
        exit_point, entry_point, cut = contour[0][m_count], contour[1][m_count], contour[2][m_count]
        chord = cross(exit_point, entry_point)
        chord_ok = cut & (dot(chord, chord) > CHORD_ANGLE_MIN**2 * dot(exit_point, exit_point)
                          * dot(entry_point, entry_point))
        own_m = jnp.concatenate([own_m, jnp.where(chord_ok, -sign * chord, 0.0)[None]])
        own_b = jnp.concatenate([own_b, jnp.where(chord_ok, 0.0, 1.0)[None]])
        contour = _clip_all(contour, cone_m, cone_b, m_count + 1)
        return contour, weight, own_m, own_b

    first_free = m_count + k_count + 2
    owner = pieces.owner
    if disk_radius is not None:
        e1 = offsets[0] / jnp.sqrt(jnp.sum(offsets[0] * offsets[0]))
        disk_center, disk_radius_rel = apex / unit, disk_radius / unit

    def contour_value(contour, extra):
        """The edge sum of a clipped contour (``extra`` slots appended by intersections)."""
        if disk_radius is None:
            return _contour_value(contour, normal)
        # Only the piece's own edges, the light-plane chord, the horizon chord and the chords of
        # other pieces can cross the disk; the chords of the circumscribed polygon's cone cannot.
        arc_slots = list(range(m_count + 1)) + [first_free - 1] + list(range(first_free, first_free + extra))
        return blocked_disk_value(*contour, arc_slots, disk_center, light_normal, e1, disk_radius_rel, normal)

    def clip_occluders(members):
        """Clipped pieces of the given occluders, stacked, and each piece's
        position in the stack by occluder."""
        mine = np.concatenate([np.flatnonzero(owner == i) for i in members])
        clipped = jax.vmap(clip_piece)(pieces.vertices[mine], pieces.normals[mine], pieces.one_sided[mine],
                                       pieces.edges[mine])
        local = {i: np.flatnonzero(owner[mine] == i) for i in members}
        return clipped, local

    def subset_value(subset):
        """Sum over one piece per occluder of the subset of the edge sum of
        the intersection of their blocked cones, as E / L."""
        (contours, weights, own_m, own_b), local = clip_occluders(subset)
        combos = np.array(list(itertools.product(*(local[i] for i in subset))), np.int32)
        extra = (len(subset) - 1) * (m_count + 1)

        def term(combo):
            head = combo[0]
            contour = tuple(a[head] for a in contours)
            weight = weights[head]
            if extra:
                contour = tuple(jnp.concatenate([a, jnp.zeros((extra,) + a.shape[1:], a.dtype)]) for a in contour)
            for depth in range(1, len(subset)):
                other = combo[depth]
                weight = weight * jnp.abs(weights[other])
                contour = _clip_all(contour, own_m[other], own_b[other], first_free + (depth - 1) * (m_count + 1))
            return -0.5 * weight * contour_value(contour, extra)

        if len(combos) == 1:
            return term(jnp.asarray(combos[0]))

        def one(combo):
            return jax.lax.cond(jnp.any(jnp.all(weights[combo] != 0, axis=0)), term, lambda c: zeros, combo)

        return jnp.sum(jax.lax.map(one, jnp.asarray(combos)), axis=0)

    # Inclusion-exclusion over the occluders; a subset that no point of the
    # chunk sees whole (some member out of reach) costs nothing.
    total = zeros
    for size in range(1, occluder_count + 1):
        for subset in itertools.combinations(range(occluder_count), size):
            seen = jnp.any(jnp.all(reach[np.array(subset)], axis=0))
            sign = 1.0 if size % 2 else -1.0
            total = total + sign * jax.lax.cond(seen, lambda subset=subset: subset_value(subset), lambda: zeros)
    return total


def _lean_blocked_kernel(light_center, offsets, pieces: PieceArrays, points_t, normal, reach):
    """:func:`_blocked_kernel` of a polygon light with fused loops
    (:mod:`render.lean`), NaN where it does not certify itself.

    Certified where the pieces lie wholly in front of the light's plane and
    above the point's horizon (those clips are then void: a piece is
    clipped by the light's cone alone), no two occluders' cones meet (an
    intersection's fused loop compiles into a far larger program: there the
    boundary-arc kernel runs, then the careful one), and every edge sum
    certifies itself. Elsewhere NaN: the caller sends those points on. One
    piece's term is compiled once and looped over (the compiled program does
    not grow with the number of pieces).
    """
    dtype = points_t.dtype
    light_normal = poly.polygon_normal(offsets)
    light_radius = jnp.max(jnp.sqrt(jnp.sum(offsets * offsets, axis=-1)))
    unit = jnp.maximum(poly._norm(light_center[:, None] - points_t), light_radius)
    light = [lean.components(((light_center + offsets[k])[:, None] - points_t) / unit)
             for k in range(offsets.shape[0])]
    cone = [lean.cross(light[(k + 1) % len(light)], light[k]) for k in range(len(light))]  # -(l_k x l_k+1)
    zeros = jnp.zeros(points_t.shape[1:], dtype)
    m_count = pieces.vertices.shape[1]

    def setup(i):
        """Piece i's vertices relative to the points, its weight, whether its clips are void."""
        rel = [lean.components((pieces.vertices[i, j][:, None] - points_t) / unit) for j in range(m_count)]
        void = jnp.asarray(True)
        for v in rel:
            void = void & (lean.dot(light_normal, tuple(v[c] - light[0][c] for c in range(3))) >= 0)
            void = void & (lean.dot(normal, v) >= 0)
        facing = -lean.dot(pieces.normals[i], rel[0])
        sign = jnp.sign(facing)
        weight = jnp.where(pieces.one_sided[i], jnp.where(facing > 0, 1.0, 0.0), sign).astype(dtype)
        return rel, weight, void

    def clipped(rel):
        # Padding vertices repeat the last one: their edges are points, and add nothing.
        contour = lean.polygon(rel)
        for m in cone:
            contour = lean.clip(contour, lambda p, m=m: lean.dot(m, p))
        return contour

    def value(contour, weight, void):
        total = lean.certified_sum(contour, normal, poly.SERIES_LIMIT, poly.WINDING_TOLERANCE)
        return jnp.where(void, jnp.where(weight != 0, -0.5 * weight * total, 0.0), jnp.nan)

    def single(i):
        rel, weight, void = setup(i)
        return jax.lax.cond(jnp.any(weight != 0), lambda: value(clipped(rel), weight, void), lambda: zeros)

    def summed(function, items):
        items = jnp.asarray(np.asarray(items, np.int32))
        if items.shape[0] == 1:
            return function(items[0])
        return jnp.sum(jax.lax.map(function, items), axis=0)

    owner = pieces.owner
    total = zeros
    for size in range(1, reach.shape[0] + 1):
        for subset in itertools.combinations(range(reach.shape[0]), size):
            seen_by = jnp.all(reach[np.array(subset)], axis=0)
            if size == 1:
                term = lambda subset=subset: summed(single, np.flatnonzero(owner == subset[0]))
            else:  # two cones meet: render.arc_shadow, then the careful kernel (see _fused_first)
                term = lambda seen_by=seen_by: jnp.where(seen_by, jnp.nan, 0.0).astype(dtype)
            total = total + jax.lax.cond(jnp.any(seen_by), term, lambda: zeros)
    return total


def _careful_blocked(owner, chunk, center, offsets, arrays, points, normal, reach, need):
    """The careful kernel's blocked part of a polygon light at the points where ``need`` (else 0)."""
    pieces = PieceArrays(*arrays, np.asarray(owner))
    return compacted_map(need, lambda rows: _blocked_kernel(center, offsets, pieces, points[rows].T, normal,
                                                            reach[:, rows]), chunk, points.dtype)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2))
def _fused_first(owner, chunk, lean_chunk, center, offsets, arrays, points, normal, reach, need):
    """:func:`_careful_blocked`, computed by the fused kernel first, then where two occluders'
    cones can meet by the boundary-arc kernel (:mod:`render.arc_shadow`, if ``ARC_KERNEL``), and
    by the careful kernel only at the points both refuse; the same values to rounding.

    Differentiated (jvp, vmap of jvp, grad), the careful kernel computes values and derivatives
    at every needed point: the fused kernel is a forward-only acceleration. Its own tangents ran
    100 to 1000 times slower than the careful kernel's (measured: 13 s against 0.04 s for one
    directional derivative at 8281 points of the rotated-blocker scene), and its compilation
    doubled that of every differentiated program.
    """
    pieces = PieceArrays(*arrays, np.asarray(owner))
    fast = compacted_map(need, lambda rows: _lean_blocked_kernel(center, offsets, pieces, points[rows].T, normal,
                                                                 reach[:, rows]), lean_chunk, points.dtype)
    redo = need & jnp.isnan(fast)
    if ARC_KERNEL and reach.shape[0] > 1:
        # Where two occluders' cones can meet, the boundary-arc kernel (no inclusion-exclusion).
        meet = redo & (jnp.sum(reach, axis=0) > 1)
        arcs = compacted_map(meet, lambda rows: blocked_arc_kernel(center, offsets, pieces, points[rows].T, normal,
                                                                   reach[:, rows]), ARC_CHUNK, points.dtype)
        fast = jnp.where(meet, arcs, fast)
        redo = need & jnp.isnan(fast)
    careful = _careful_blocked(owner, chunk, center, offsets, arrays, points, normal, reach, redo)
    return jnp.where(redo, careful, fast)


@_fused_first.defjvp
def _fused_first_jvp(owner, chunk, lean_chunk, primals, tangents):
    return jax.jvp(functools.partial(_careful_blocked, owner, chunk), primals, tangents)


def occluded_polygon_irradiance(center, offsets, radiance, points, normal, occluders, chunk=CHUNK, cull=True):
    """Irradiance E [W/m^2] from a uniform convex polygon light with opaque occluders.

    Args:
        center: a point inside the light, e.g. its centroid [m], (3,).
        offsets: vertices relative to ``center`` [m], (K, 3),
            counter-clockwise about the emitting normal.
        radiance: emitted radiance L [W/(m^2 sr)], scalar.
        points: receiver points [m], (N, 3).
        normal: receiver normal n [1], (3,).
        occluders: sequence of QuadOccluder, PolygonOccluder, BoxOccluder.
        chunk: points per chunk of the clipping kernel.
        cull: see :func:`subtract_shadows`.

    Returns:
        E [W/m^2], (N,): exactly 0 where one occluder hides the whole light,
        exactly the unoccluded value where no occluder can reach a point,
        and never negative.
    """
    free = poly.polygon_irradiance(center, offsets, radiance, points, normal)
    return subtract_shadows(free, center, offsets, offsets, radiance, points, normal, occluders, chunk, cull)


def subtract_shadows(free, center, offsets, cover_offsets, radiance, points, normal, occluders, chunk=CHUNK,
                     cull=True, disk_radius=None, lean_chunk=LEAN_CHUNK):
    """E = free - (irradiance of the blocked part of the polygon ``offsets``).

    Args:
        free: unoccluded irradiance [W/m^2] of the light, (N,).
        center, offsets: the light polygon whose blocked part is subtracted.
        cover_offsets: a polygon containing the light (its vertices are the
            umbra test's rays); equal to ``offsets`` for a polygon light.
        radiance, points, normal, occluders, chunk: as in
            :func:`occluded_polygon_irradiance`.
        cull: skip the points and occluders that need no clipping (the
            default); False sends every point in front of the light through
            the clipping kernel with every occluder (for benchmarks: the
            result is the same up to rounding, and exactly 0 in umbra).
        disk_radius: None for a polygon light; the radius [m] of a disk
            light centred on ``center``, whose shadow is then exact; pass
            ``offsets`` = ``cover_offsets`` = a polygon circumscribing it.
        lean_chunk: points per chunk of the fused kernel
            (:func:`_lean_blocked_kernel`), tried first for a polygon light;
            0 sends every point through the careful kernel (for tests and
            benchmarks: the results agree to rounding), as do calls with
            fewer than ``LEAN_MIN_POINTS`` points and lights of more than
            ``LEAN_MAX_LIGHT_VERTICES`` vertices.
    """
    if not occluders:
        return free
    light_normal = poly.polygon_normal(offsets)
    light_radius = jnp.max(jnp.sqrt(jnp.sum(cover_offsets * cover_offsets, axis=-1)))
    points_t = points.T
    in_front = dot(center[:, None] - points_t, light_normal) < 0
    cover_vertices = [center + cover_offsets[k] for k in range(cover_offsets.shape[0])]
    reach = [reaches(occluder_bounds(o), center, light_radius, light_normal, points_t, normal)
             & reaches_projected(occluder_corners(o), center, cover_offsets, light_normal, points_t)
             for o in occluders]
    umbra = jnp.zeros(points.shape[:1], bool)
    for o in occluders:
        umbra = umbra | covers(o, cover_vertices, points_t)
    umbra = umbra & in_front
    any_reach = reach[0]
    for r in reach[1:]:
        any_reach = any_reach | r
    need = in_front & any_reach & ~umbra
    if not cull:
        reach = [in_front for _ in occluders]
        need = in_front & ~umbra
    pieces = stack_pieces(occluders)
    reach = jnp.stack(reach)

    def kernel(rows):
        return _blocked_kernel(center, offsets, pieces, points[rows].T, normal, reach[:, rows], disk_radius)

    use_lean = (disk_radius is None and lean_chunk and points.shape[0] >= LEAN_MIN_POINTS
                and offsets.shape[0] <= LEAN_MAX_LIGHT_VERTICES)
    if use_lean:
        arrays = (pieces.vertices, pieces.normals, pieces.one_sided, pieces.edges)
        blocked = _fused_first(tuple(int(k) for k in pieces.owner), chunk, lean_chunk,
                               center, offsets, arrays, points, normal, reach, need)
    else:
        blocked = compacted_map(need, kernel, chunk, points.dtype)
    return jnp.where(umbra, 0.0, jnp.maximum(free - radiance * blocked, 0.0))


def point_light_visibility(position, points, occluders):
    """1 where no occluder meets the segment from each point to the point
    light, else 0; (N,). Exact hard shadows of a point light."""
    points_t = points.T
    targets = position[:, None] - points_t
    blocked = jnp.zeros(points.shape[:1], bool)
    for o in occluders:
        blocked = blocked | segment_blocked(o, points_t, targets)
    return jnp.where(blocked, 0.0, 1.0).astype(points.dtype)


__all__ = ["occluded_polygon_irradiance", "subtract_shadows", "point_light_visibility", "occluder_pieces", "occluder_bounds",
           "reaches", "covers", "segment_blocked", "CHUNK"]
