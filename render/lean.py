"""Edge sums that certify themselves: the fast path of the contour formula.

Lambert's edge sum over a clipped contour is cheap in flops (one atan2 and
one square root per edge) but the careful form in :mod:`render.polygon`
(small-angle series, power-of-two scaling, the split sum where the edges
cancel, conditionals) compiles on the CPU into dozens of separate loops
over the points, each writing its intermediates to memory: 10 to 20 times
slower than the bare formula. This module holds the bare formula, written
so that XLA fuses a whole clip-and-sum into one loop: every vector is a
tuple of three per-point arrays (no stacking, no reductions over small
axes, no conditionals, one output).

Each edge term (the careful form's general branch and its small-angle
series) also says whether it is exactly the careful one (its end points are
not so short that products underflow), and a sum is certified only where its
terms do not cancel beyond the limit up to which the careful form keeps the
plain sum. A sum that is not certified is returned as NaN; the caller
sends those points (few: edges seen end-on, grazing and degenerate
configurations, slivers) through the careful form, so every value is the careful
form's to rounding. NaN carries no derivative through ``jnp.where``, so
gradients stay finite.

A caller whose fused result has several consumers (the NaN test and the
value) computes it inside a conditional: without that boundary XLA's CPU
fusion splits the loop at every edge's arctan2 and writes each edge's
terms to memory (measured 2x slower on the unoccluded polygon).
"""

from __future__ import annotations

import jax.numpy as jnp

from render._soa import dot  # a . b: works on component tuples as on (3, N) fields

# A plain sum that cancels by more than this factor is refused: there the careful form
# (render.polygon.contour_sum) weighs it against the split sum. One limit for both forms.
CANCELLATION_LIMIT = 50.0
# Coefficients of atan(sqrt u) / sqrt u = sum_k (-u)^k / (2k + 1), as in render.polygon.
SERIES_COEFFS = (1.0, -1.0 / 3, 1.0 / 5, -1.0 / 7, 1.0 / 9, -1.0 / 11)


def cross(a, b):
    """a x b as a component tuple."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def components(field):
    """A field (3, N) as a component tuple."""
    return (field[0], field[1], field[2])


def edge_term(a, b, normal, series_limit):
    """n . (a x b) theta / |a x b| (theta the angle between a and b) and
    whether it is certified.

    The careful form's two branches (:func:`render.polygon.edge_integral`):
    atan2(|a x b|, a . b) / |a x b| in general, and where the angle is small
    (|a x b|^2 < series_limit (a . b)^2, a . b > 0) the series of
    atan(sqrt u) / sqrt u in u = tan^2(theta), whose derivative stays
    accurate. Certified where |a|^2 and |b|^2 (and |a x b|^2 outside the
    series) are far above the underflow threshold, so that the careful
    form's power-of-two scaling would change nothing but rounding.
    """
    c = cross(a, b)
    s = dot(c, c)
    d = dot(a, b)
    tiny = jnp.sqrt(jnp.finfo(s.dtype).tiny)
    series = (d > 0) & (s < series_limit * d * d)
    general = ~series & (s > tiny)
    certified = (series | general) & (dot(a, a) > tiny) & (dot(b, b) > tiny)
    d_series = jnp.where(series, d, 1.0)
    u = jnp.where(series, s / (d_series * d_series), 0.0)
    g = jnp.zeros_like(u)
    for coeff in reversed(SERIES_COEFFS):
        g = coeff + u * g
    root = jnp.sqrt(jnp.where(general, s, 1.0))
    q = jnp.where(series, g / d_series, jnp.arctan2(root, d) / root)
    return jnp.where(certified, dot(c, normal) * q, 0.0), certified


def clip(segments, height):
    """Clip a convex contour, a list of (start, end, present), to height(p) >= 0.

    The same arithmetic as :func:`render.polygon.clip`: each segment cut to
    the kept side, and last the chord from the exit point to the entry point
    (absent where nothing is cut). ``height`` must be affine.
    """
    out = []
    exit_point = entry_point = (0.0, 0.0, 0.0)
    cut = False
    for a, b, present in segments:
        h_a, h_b = height(a), height(b)
        a_in, b_in = h_a >= 0, h_b >= 0
        crosses = a_in != b_in
        t = jnp.where(crosses, h_a / jnp.where(crosses, h_a - h_b, 1.0), 0.0)
        hit = tuple(a[i] + t * (b[i] - a[i]) for i in range(3))
        out.append((tuple(jnp.where(a_in, a[i], hit[i]) for i in range(3)),
                    tuple(jnp.where(b_in, b[i], hit[i]) for i in range(3)), present & (a_in | b_in)))
        exits = present & a_in & ~b_in
        enters = present & ~a_in & b_in
        exit_point = tuple(exit_point[i] + jnp.where(exits, hit[i], 0.0) for i in range(3))
        entry_point = tuple(entry_point[i] + jnp.where(enters, hit[i], 0.0) for i in range(3))
        cut = cut | exits
    zero = jnp.zeros_like(out[0][0][0])
    out.append((tuple(p + zero for p in exit_point), tuple(p + zero for p in entry_point), cut))
    return out


def polygon(vertices, present=True):
    """The closed contour v_0 -> v_1 -> ... -> v_0 of component-tuple vertices."""
    return [(vertices[k], vertices[(k + 1) % len(vertices)], present) for k in range(len(vertices))]


def certified_sum(segments, normal, series_limit, winding_tolerance=None):
    """The plain edge sum over a contour where it is certified, else NaN.

    Certified where every present edge is (:func:`edge_term`) and the terms
    do not cancel by more than ``CANCELLATION_LIMIT`` (sum |T_k| <=
    CANCELLATION_LIMIT |sum T_k|): the rule by which the careful form
    (:func:`render.polygon.contour_sum`) keeps the plain sum and does not try
    its split sum 2 pi w + sum R_k. The plain sum's rounding error is then
    below CANCELLATION_LIMIT eps of the result.

    With ``winding_tolerance`` a sum that cancels more is refused only where
    the split sum would be better conditioned: the W_k (the edges' angles
    projected into the tangent plane) sum to whole turns and 2 pi |w| +
    sum |R_k| < sum |T_k|, R_k estimated as T_k - W_k (the estimate decides
    only which form is better conditioned; where it errs the two are
    conditioned alike). That costs a second arctan2 per edge and refuses
    fewer points: worth it for clipped contours, whose kernels spend their
    time clipping, not for the unoccluded polygon.
    """
    total = scale = split_scale = w_sum = 0.0
    certified = True
    for a, b, present in segments:
        term, ok = edge_term(a, b, normal, series_limit)
        term = jnp.where(present, term, 0.0)
        total = total + term
        scale = scale + jnp.abs(term)
        certified = certified & (ok | ~present)
        if winding_tolerance is not None:
            w = projected_angle(a, b, normal, present)
            w_sum = w_sum + w
            split_scale = split_scale + jnp.abs(term - w)
    refused = cancels(total, scale)
    if winding_tolerance is not None:
        refused = refused & split_better(w_sum, split_scale, scale, winding_tolerance)
    return jnp.where(certified & ~refused, total, jnp.nan)


def projected_angle(a, b, normal, present):
    """W = atan2(n . (a x b), a_p . b_p), a_p . b_p = a . b - (n . a)(n . b): the signed angle of
    the edge a -> b projected into the tangent plane; 0 where absent or where both vanish."""
    y = dot(cross(a, b), normal)
    x = dot(a, b) - dot(a, normal) * dot(b, normal)
    defined = present & ((y != 0) | (x != 0))
    return jnp.where(defined, jnp.arctan2(jnp.where(defined, y, 0.0), jnp.where(defined, x, 1.0)), 0.0)


def split_better(w_sum, split_scale, scale, winding_tolerance):
    """Where the split sum (whole turns of the W plus the sum of |T - W|) is better conditioned
    than the plain sum of scale sum |T|."""
    turns = jnp.round(w_sum / (2 * jnp.pi))
    whole = jnp.abs(w_sum - 2 * jnp.pi * turns) < winding_tolerance
    return whole & (2 * jnp.pi * jnp.abs(turns) + split_scale < scale)


def cancels(total, scale):
    """Where a sum of terms whose magnitudes add to ``scale`` cancels beyond ``CANCELLATION_LIMIT``."""
    return scale > CANCELLATION_LIMIT * jnp.abs(total)
