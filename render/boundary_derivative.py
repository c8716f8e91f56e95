"""A polygon light's irradiance differentiated by moving its edges: exact, with shadows, cheap.

With the receiver point x, the occluders and the light's plane held fixed,
E(x) / L = integral over the light A of V(x, y) g(x, y) dA_y, with
g = max(cos theta_x, 0) cos theta_y / r^2 and V the visibility. Moving the
light's edges in its plane changes only the domain, so by Reynolds' transport
theorem

    d(E / L) = sum over edges k of integral along edge k of V g (u . nu_k) ds,

u the edges' velocity and nu_k their outward normal in the plane. For the
motions a fit makes (a rectangle's side lengths, an in-plane shift) u . nu_k
is constant along each edge, and what remains is J_k, the integral of g over
the part of edge k that x sees. Along an edge, y(s) = P + s t, every
condition is linear in s: the horizon n . (y - x) >= 0, and for each convex
occluder piece the planes through x and its edges and "y beyond the piece's
plane". A convex occluder so hides one interval of the edge (the hull of its
facing pieces' intervals), several occluders by inclusion-exclusion over
those intervals, and on each interval g integrates in closed form. With
s' = s + p (p the foot of the perpendicular from x, c its length, h the
height of x in front of the light's plane) and s' = c tan(phi),

    integral of g ds = (h / c^3) (n . d_perp) C + (h / c^2) (n . t) S,
    C = integral of cos^2 phi dphi = (D - sin D) / 2 + sin D cos^2(sigma),
    S = integral of sin phi cos phi dphi = sin D sin(2 sigma) / 2,

D = phi_2 - phi_1 and sigma = (phi_1 + phi_2) / 2, every factor written
without cancellation (D - sin D by its series for small D; cos^2(sigma)
from the interval's ends directly). No clipping, no polygon: a handful of
arithmetic per edge, occluder piece and point, where differentiating the
clipped contour costs hundreds.

Where x is not strictly in front of the light, or a piece is seen edge-on,
the terms vanish, as the irradiance's derivative does.
"""

from __future__ import annotations

import functools
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

from render import polygon as poly
from render import shadow
from render._soa import dot
from render.lean import cross
from render.scene import rectangle_corners

# D - sin D by its series below this D [rad] (relative error below 1e-15 there).
SERIES_BELOW = 0.5
SERIES_COEFFS = tuple((-1.0) ** j / math.factorial(2 * j + 3) for j in range(7))


def _d_minus_sin(d):
    """D - sin D for D in [0, pi], without the cancellation at small D."""
    small = d < SERIES_BELOW
    u = jnp.where(small, d * d, 0.0)
    # D^3 (1/3! - u/5! + u^2/7! - ...), seven terms
    poly = jnp.zeros_like(d)
    for coeff in reversed(SERIES_COEFFS):
        poly = coeff + u * poly
    return jnp.where(small, d * u * poly, d - jnp.sin(d))


def _interval_integral(s1, s2, p, c, c2, k_cos, k_sin):
    """Integral of g over s in [s1, s2] of one edge (0 where s2 <= s1); (N,)."""
    length = s2 - s1
    seen = length > 0
    length = jnp.where(seen, length, 0.0)
    a, b = s1 + p, s2 + p
    r1, r2 = jnp.sqrt(a * a + c2), jnp.sqrt(b * b + c2)
    rr = r1 * r2
    sin_d = c * length / rr
    d = jnp.arctan2(c * length, c2 + a * b)
    ab = a * b
    # 1 + cos(phi_1 + phi_2) = (r1 r2 + c^2 - a b) / (r1 r2), without cancellation for a b > 0
    positive = ab > 0
    excess = jnp.where(positive, c2 * (a * a + b * b + c2) / jnp.where(positive, rr + ab, 1.0), rr - ab)
    cos2_sigma = 0.5 * (excess + c2) / rr
    cos_part = 0.5 * _d_minus_sin(d) + sin_d * cos2_sigma
    sin_part = 0.5 * sin_d * (c * (a + b) / rr)
    return jnp.where(seen, k_cos * cos_part + k_sin * sin_part, 0.0)


def _vector(v):
    """A vector (3,) or field (3, N) as a component tuple."""
    return (v[0], v[1], v[2])


def _limits(lo, hi, empty, alpha, beta):
    """Intersect s-intervals [lo, hi] with alpha + beta s >= 0."""
    rising, falling = beta > 0, beta < 0
    root = -alpha / jnp.where(rising | falling, beta, 1.0)
    lo = jnp.where(rising, jnp.maximum(lo, root), lo)
    hi = jnp.where(falling, jnp.minimum(hi, root), hi)
    return lo, hi, empty | (~rising & ~falling & (alpha < 0))


def edge_integrals(corners, points, normal, pieces=None):
    """J_k: the integral of g = max(cos theta_x, 0) cos theta_y / r^2 over the part of each edge
    of a convex polygon light that each point sees; (K, N) [1/m].

    Args:
        corners: the light's vertices [m], (K, 3), counter-clockwise about its emitting normal;
            edge k runs from corner k to corner k + 1.
        points: receiver points [m], (N, 3).
        normal: receiver normal (3,).
        pieces: None (no occluders), or :class:`render.shadow.PieceArrays` of the occluders.
    """
    dtype = points.dtype
    x = _vector(points.T)
    k_count = corners.shape[0]
    light_normal = jnp.cross(corners[1] - corners[0], corners[2] - corners[1])
    light_normal = _vector(light_normal / jnp.sqrt(jnp.sum(light_normal * light_normal)))
    n = _vector(normal)
    occluders = [] if pieces is None else sorted(set(int(o) for o in pieces.owner))
    faces = []  # per occluder piece: its normal, facing sign, whether it hides anything, its side planes
    for f in range(0 if pieces is None else pieces.vertices.shape[0]):
        rel = [tuple(pieces.vertices[f, j, i] - x[i] for i in range(3)) for j in range(pieces.vertices.shape[1])]
        m = _vector(pieces.normals[f])
        facing = -dot(m, rel[0])
        sign = jnp.sign(facing)
        counts = jnp.where(pieces.one_sided[f], facing > 0, sign != 0)
        sign = jnp.where(pieces.one_sided[f], 1.0, sign).astype(dtype)
        # padding vertices repeat the last one: their side planes are exactly 0, no constraint
        sides = [cross(rel[j], rel[(j + 1) % len(rel)]) for j in range(len(rel))]
        faces.append((m, sign, counts, sides))
    out = []
    for k in range(k_count):
        start, end = corners[k], corners[(k + 1) % k_count]
        edge = end - start
        length = jnp.sqrt(jnp.sum(edge * edge))
        t = _vector(edge / length)
        d0 = tuple(start[i] - x[i] for i in range(3))
        p = dot(d0, t)
        perp = tuple(d0[i] - p * t[i] for i in range(3))
        c2 = dot(perp, perp)
        height = -dot(light_normal, d0)
        front = (height > 0) & (c2 > 0)
        c2 = jnp.where(front, c2, 1.0)
        c = jnp.sqrt(c2)
        k_cos = jnp.where(front, height * dot(n, perp) / (c2 * c), 0.0)
        k_sin = jnp.where(front, height * dot(n, t) / c2, 0.0)
        zero = jnp.zeros_like(p)
        # the edge above the horizon
        lo, hi, empty = _limits(zero, jnp.broadcast_to(length, p.shape).astype(dtype), ~front,
                                dot(n, d0), dot(n, t) + zero)
        hi = jnp.where(empty, lo, hi)
        # each occluder's hidden interval: the hull of its facing pieces' intervals
        hidden = []
        for o in occluders:
            o_lo = jnp.full_like(p, jnp.inf)
            o_hi = jnp.full_like(p, -jnp.inf)
            for f in np.flatnonzero(np.asarray(pieces.owner) == o):
                m, sign, counts, sides = faces[f]
                f_lo, f_hi, f_empty = jnp.full_like(p, -jnp.inf), jnp.full_like(p, jnp.inf), ~counts
                for side in sides:  # inside the piece's cone from x
                    f_lo, f_hi, f_empty = _limits(f_lo, f_hi, f_empty, -sign * dot(side, d0), -sign * dot(side, t))
                # beyond the piece's plane, seen from x
                beyond = -sign * dot(m, _vector(start - pieces.vertices[f, 0]))
                f_lo, f_hi, f_empty = _limits(f_lo, f_hi, f_empty, beyond, -sign * dot(m, t) + zero)
                use = ~f_empty & (f_hi > f_lo)
                o_lo = jnp.where(use, jnp.minimum(o_lo, f_lo), o_lo)
                o_hi = jnp.where(use, jnp.maximum(o_hi, f_hi), o_hi)
            hidden.append((o_lo, o_hi))
        total = jnp.zeros_like(p)
        for size in range(len(hidden) + 1):
            for subset in itertools.combinations(range(len(hidden)), size):
                a, b = lo, hi
                for i in subset:
                    a = jnp.maximum(a, hidden[i][0])
                    b = jnp.minimum(b, hidden[i][1])
                a = jnp.clip(a, lo, hi)
                b = jnp.clip(b, lo, hi)
                term = _interval_integral(a, b, p, c, c2, k_cos, k_sin)
                total = total + term if size % 2 == 0 else total - term
        out.append(total)
    return jnp.stack(out)


def rect_size_derivative(center, light_normal, u_axis, size, points, normal, pieces=None):
    """d(E / L) / d(w, h) of a rectangle light [1/m], (N, 2): each side's two edges move
    outward at half its rate (see the module's docstring)."""
    corners = rectangle_corners(center, light_normal, u_axis, size)
    j = edge_integrals(corners, points, normal, pieces)
    # corners ccw from (-u, -v): edges 0 and 2 run along u (they move with h), 1 and 3 along v (with w)
    return 0.5 * jnp.stack([j[1] + j[3], j[0] + j[2]], axis=-1)


def _rect_unit(center, light_normal, u_axis, size, points, normal, occluders):
    offsets = rectangle_corners(jnp.zeros_like(center), light_normal, u_axis, size)
    if not occluders:
        return poly.polygon_irradiance(center, offsets, 1.0, points, normal)
    return shadow.occluded_polygon_irradiance(center, offsets, 1.0, points, normal, occluders)


@jax.custom_jvp
def rect_unit_irradiance(center, light_normal, u_axis, size, points, normal, occluders):
    """E / L [1] of a rectangle light (unit radiance) with opaque occluders, (N,).

    The value is :func:`render.shadow.occluded_polygon_irradiance`'s. Differentiated where only the
    light's ``size`` varies (the fits' geometry), the derivative is :func:`rect_size_derivative`'s
    boundary integral, exact and a few arithmetic per edge; in every other direction (the light's
    centre, orientation, the points, the receiver's normal, the occluders) it is the clipping
    kernel's own derivative.

    Args:
        center: the light's centre [m], (3,); light_normal, u_axis: its unit normal and first side's
            direction; size: its sides [w, h] [m], (2,).
        points: receiver points [m], (N, 3); normal: the receiver's normal (3,).
        occluders: tuple of occluders (QuadOccluder, PolygonOccluder, BoxOccluder), possibly empty.
    """
    return _rect_unit(center, light_normal, u_axis, size, points, normal, occluders)


def _is_zero(tree) -> bool:
    return all(isinstance(leaf, SymbolicZero)
               for leaf in jax.tree_util.tree_leaves(tree, is_leaf=lambda t: isinstance(t, SymbolicZero)))


def _instantiated(primal, tangent):
    if not isinstance(tangent, SymbolicZero):
        return tangent
    primal = jnp.asarray(primal)
    if jnp.issubdtype(primal.dtype, jnp.inexact):
        return jnp.zeros_like(primal)
    return np.zeros(primal.shape, jax.dtypes.float0)


@functools.partial(rect_unit_irradiance.defjvp, symbolic_zeros=True)
def _rect_unit_jvp(primals, tangents):
    center, light_normal, u_axis, size, points, normal, occluders = primals
    if _is_zero(tangents[:3] + tangents[4:]):
        value = _rect_unit(*primals)
        if isinstance(tangents[3], SymbolicZero):
            return value, jnp.zeros_like(value)
        pieces = shadow.stack_pieces(occluders) if occluders else None
        derivative = rect_size_derivative(center, light_normal, u_axis, size, points, normal, pieces)
        return value, derivative[:, 0] * tangents[3][0] + derivative[:, 1] * tangents[3][1]
    tangents = jax.tree_util.tree_map(_instantiated, primals, tangents,
                                      is_leaf=lambda t: isinstance(t, SymbolicZero))
    return jax.jvp(_rect_unit, primals, tangents)


__all__ = ["edge_integrals", "rect_size_derivative", "rect_unit_irradiance"]
