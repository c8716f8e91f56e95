"""The blocked part of a disk light, exactly: a convex contour clipped to a circle, in closed form.

The shadow kernel (:mod:`render.shadow`) clips each occluder piece to the
cone from the receiver point x over a polygon circumscribing the disk, to
the light's plane and to x's horizon: a convex contour of directions. Its
central projection from x onto the light's plane is a convex polygon Q
(segments stay segments), and the light x cannot see through the piece is
Q intersected with the disk D. Its irradiance per unit radiance is the
Lambert contour integral over the boundary of Q n D,

    E_blocked / L = -1/2 oint n . (p x dp) / |p|^2     (p = boundary point - x),

made of the parts of Q's edges inside D (the closed-form edge term of
:func:`render.polygon.edge_integral`) and of arcs of the circle.

The arcs come from a fan decomposition about the disk's centre O: Q n D is
the signed sum over Q's edges a -> b of (triangle O a b) n D, whose boundary
is the radial ray to a, the arc from a's direction to the edge's entry into
D, the edge inside D, the arc from its exit to b's direction, and the ray
back. The rays cancel between neighbouring edges, and with F an
antiderivative of the integrand along the circle the arcs telescope: only
the entry and exit points (or a, b themselves where they lie inside D)
remain, and no arc has to be paired with another or integrated numerically.

Along the circle p(phi) = c + r (cos phi e1 + sin phi e2) - x (e1 x e2 the
light's normal n_L), the integrand is

    f = (alpha + beta cos theta + gamma sin theta) / (A + rho cos theta),   theta = phi - psi,

with A = |c - x|^2 + r^2, rho = 2 r |foot offset|, alpha = r^2 n . n_L. Its
antiderivative is F = kappa theta + G(theta), G periodic:

    int dtheta / (A + rho cos) = (theta + g(theta)) / s,     s = sqrt(A^2 - rho^2),
    g = Theta - theta,  tan(Theta / 2) = k tan(theta / 2),  k = sqrt((A - rho) / (A + rho)),
    int cos / (A + rho cos) = -(theta rho / ((A + s) s) + (A / s) g / rho),
    int sin / (A + rho cos) = -ln(A + rho cos theta) / rho,

each written without cancellation as rho -> 0 (the point under the disk's
axis): g / rho = 2 z atan(rho z) / (rho z) with z = -2 sin theta / ((A + rho)
(k + 1)((1 + cos theta) + k (1 - cos theta))), a smooth periodic function, and
the logarithm's difference as log1p. With w the winding number of Q's
boundary about O and sigma_i the angle each edge's part inside D subtends at
O, the arcs sum to kappa (2 pi w - sum sigma_i) + sum (G(entry_i) - G(exit_i)).
Everything is closed form: exact to rounding, and differentiable.

References:
    Lambert's contour formula as in :mod:`render.polygon`; the antiderivative
    of 1 / (A + rho cos theta) by the half-angle substitution.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from render.polygon import edge_integral
from render._soa import cross, dot

# Below this |z| the series of atan(z)/z and log1p(z)/z are used (error < z^6).
_SERIES_LIMIT = 1e-4


def _atan_ratio(z):
    """atan(z) / z, 1 at z = 0."""
    small = jnp.abs(z) < _SERIES_LIMIT
    safe = jnp.where(small, 1.0, z)
    z2 = z * z
    return jnp.where(small, 1.0 - z2 / 3.0 + z2 * z2 / 5.0, jnp.arctan(safe) / safe)


def _log1p_ratio(z):
    """log1p(z) / z, 1 at z = 0 (z > -1)."""
    small = jnp.abs(z) < _SERIES_LIMIT
    safe = jnp.where(small, 1.0, z)
    return jnp.where(small, 1.0 - z / 2.0 + z * z / 3.0 - z * z * z / 4.0, jnp.log1p(safe) / safe)


def blocked_disk_value(starts, ends, present, arc_slots, center, light_normal, e1, radius, normal):
    """Contour integral over the boundary of (projected contour) n disk, (C,) [1].

    Args:
        starts, ends: a convex contour of directions from each point x, (S, 3, C),
            each a point relative to x in any length unit (the one of ``center``).
        present: (S, C) bool.
        arc_slots: the slots (static sequence of ints) whose segments may cross the
            disk; the others lie outside it (on the circumscribed polygon's cone).
        center: the disk's centre relative to x, (3, C), in that unit.
        light_normal: the disk's emitting normal n_L (3,).
        e1: a unit vector in the disk's plane (3,).
        radius: the disk's radius in that unit, (C,).
        normal: receiver normal (3,).

    Returns:
        oint n . (p x dp) / |p|^2 over the boundary of Q n D, oriented as the
        contour is (multiply by -1/2 for E / L of a counter-clockwise one).
    """
    dtype = starts.dtype
    e2 = jnp.cross(light_normal, e1)
    height = -dot(light_normal, center)  # eta = n_L . (x - c) > 0 for x in front

    def project(p):
        """Central projection from x onto the light's plane, (S, 3, C) -> (u, v) about the centre."""
        toward = -dot(light_normal, jnp.moveaxis(p, 1, 0))
        ok = toward > 0
        scale = jnp.where(ok, height / jnp.where(ok, toward, 1.0), 0.0)
        q = jnp.moveaxis(p, 1, 0) * scale  # (3, S, C)
        rel = q - center[:, None, :]
        return dot(e1, rel), dot(e2, rel), ok

    au, av, a_ok = project(starts)
    bu, bv, b_ok = project(ends)
    here = present & a_ok & b_ok

    # Winding number of Q about the disk's centre: every present edge turns the same way.
    turn = au * bv - av * bu
    positive = jnp.all(~here | (turn >= 0), axis=0) & jnp.any(here & (turn > 0), axis=0)
    negative = jnp.all(~here | (turn <= 0), axis=0) & jnp.any(here & (turn < 0), axis=0)
    winding = jnp.where(positive, 1.0, jnp.where(negative, -1.0, 0.0)).astype(dtype)

    slots = np.asarray(list(arc_slots), np.int32)
    au, av, bu, bv, here = au[slots], av[slots], bu[slots], bv[slots], here[slots]
    # The part of each edge inside the disk: a + t (b - a), t in [t0, t1].
    du, dv = bu - au, bv - av
    dd = du * du + dv * dv
    ad = au * du + av * dv
    excess = au * au + av * av - radius * radius
    disc = ad * ad - dd * excess
    hit = here & (disc > 0) & (dd > 0)
    root = jnp.sqrt(jnp.where(hit, disc, 1.0))
    dd_safe = jnp.where(hit, dd, 1.0)
    t0 = jnp.clip((-ad - root) / dd_safe, 0.0, 1.0)
    t1 = jnp.clip((-ad + root) / dd_safe, 0.0, 1.0)
    hit = hit & (t0 < t1)
    p0u, p0v = au + t0 * du, av + t0 * dv
    p1u, p1v = au + t1 * du, av + t1 * dv

    # Straight parts, as 3D points relative to x.
    def lifted(u, v):
        return center[:, None, :] + u[None] * e1[:, None, None] + v[None] * e2[:, None, None]

    straight = jnp.sum(jnp.where(hit, edge_integral(lifted(p0u, p0v), lifted(p1u, p1v), normal), 0.0), axis=0)

    # The circle about theta = phi - psi, psi the direction of the centre seen from x's foot.
    foot_u, foot_v = -dot(e1, center), -dot(e2, center)
    foot = jnp.sqrt(foot_u * foot_u + foot_v * foot_v)
    on_axis = foot == 0
    foot_safe = jnp.where(on_axis, 1.0, foot)
    cos_psi = jnp.where(on_axis, 1.0, -foot_u / foot_safe)
    sin_psi = jnp.where(on_axis, 0.0, -foot_v / foot_safe)
    rho = 2.0 * radius * foot
    a_minus = (foot - radius) ** 2 + height * height  # A - rho = min |p|^2 on the circle
    a_plus = (foot + radius) ** 2 + height * height
    big_a = 0.5 * (a_minus + a_plus)
    k = jnp.sqrt(a_minus / a_plus)
    s = jnp.sqrt(a_minus * a_plus)

    # Numerator alpha + r [P1 cos phi + P2 sin phi] in the theta frame.
    p1 = dot(normal, cross(center, jnp.broadcast_to(e2[:, None], center.shape)))
    p2 = -dot(normal, cross(center, jnp.broadcast_to(e1[:, None], center.shape)))
    alpha = radius * radius * jnp.dot(normal, light_normal)
    beta = radius * (p1 * cos_psi + p2 * sin_psi)
    gamma = radius * (-p1 * sin_psi + p2 * cos_psi)
    kappa = alpha / s - beta * rho / ((big_a + s) * s)

    def angle_terms(u, v):
        """(cos theta, sin theta, g / rho) at the circle point in the direction (u, v)."""
        length = jnp.sqrt(u * u + v * v)
        length = jnp.where(length > 0, length, 1.0)
        cu, cv = u / length, v / length
        cos_t = cu * cos_psi + cv * sin_psi
        sin_t = cv * cos_psi - cu * sin_psi
        z = -2.0 * sin_t / (a_plus * (k + 1.0) * ((1.0 + cos_t) + k * (1.0 - cos_t)))
        return cos_t, sin_t, 2.0 * z * _atan_ratio(rho * z), cu, cv

    cos0, _, g0, c0u, c0v = angle_terms(p0u, p0v)
    cos1, _, g1, c1u, c1v = angle_terms(p1u, p1v)
    sweep = jnp.arctan2(c0u * c1v - c0v * c1u, c0u * c1u + c0v * c1v)  # sigma_i, |sigma| < pi
    d1 = big_a + rho * cos1
    ratio = (cos0 - cos1) / d1
    delta_g = (g0 - g1) * (alpha * rho - beta * big_a) / s - gamma * ratio * _log1p_ratio(rho * ratio)
    sweeps = jnp.sum(jnp.where(hit, sweep, 0.0), axis=0)
    arcs = kappa * (2.0 * jnp.pi * winding - sweeps) + jnp.sum(jnp.where(hit, delta_g, 0.0), axis=0)
    return straight + arcs


__all__ = ["blocked_disk_value"]
