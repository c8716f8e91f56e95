"""Independent high-precision references for the irradiance kernel (helpers, not tests).

Everything here is computed with :mod:`mpmath` from the exact binary values
of the float inputs (``mpmath.mpf(float(x))`` is exact for float32 and
float64), so a reference describes the very scene the renderer was given,
rounding of the inputs included.

Irradiance E [W/m^2] at a receiver point x with unit normal n from a
one-sided Lambertian emitter of radiance L [W/(m^2 sr)] is

    E(x) = integral over the light of L max(cos theta_x, 0) cos theta_y / r^2 dA,

with cos theta_x = n.(y - x)/r, cos theta_y = n_L.(x - y)/r and r = |y - x|;
E = 0 unless x lies strictly in front of the light's plane (n_L.(x - y) > 0).
For a configuration factor F from a differential planar element, E = pi L F.

Three references, each independent of the others:

* closed forms from Howell's catalogue (:func:`howell_parallel_rect_corner`,
  :func:`howell_perpendicular_rect`, :func:`howell_coaxial_disk`,
  :func:`howell_offaxis_parallel_disk`);
* Lambert's edge formula for polygons with exact clipping to the receiver's
  tangent half-space (:func:`polygon_irradiance_mp`);
* direct quadrature of the area integral (:func:`polygon_area_quadrature_mp`,
  :func:`disk_area_quadrature_mp`) and, for disks, a polar integral whose
  radial part is done in closed form (:func:`disk_irradiance_mp`).

The second half of the module holds scene builders shared by the test files
and :func:`reference_irradiance`, which dispatches a ``render.scene.Scene`` to
the right reference.

References:
    J. R. Howell, *A Catalog of Radiation Heat Transfer Configuration
    Factors*, 3rd ed., University of Texas at Austin (thermalradiation.net),
    Section B, "Factors from differential elements to finite areas".
    J. H. Lambert, *Photometria* (1760); the edge formula in vector form as
    used here appears e.g. in J. Arvo, "Applications of irradiance tensors to
    the simulation of non-Lambertian phenomena", SIGGRAPH 1995.
"""

from __future__ import annotations

import functools
import itertools
import math

import jax
import jax.numpy as jnp
import mpmath
import numpy as np
from mpmath import mp, mpf

from render.scene import (
    DiskLight,
    PointLight,
    PolygonLight,
    Receiver,
    RectLight,
    Scene,
)

DPS = 40  # decimal digits for closed forms and the edge formula
QUAD_DPS = 30  # decimal digits for quadratures (mpmath.quad is slow at high precision)


# ---------------------------------------------------------------------------
# exact conversion and 3-vector arithmetic on tuples of mpf
# ---------------------------------------------------------------------------


def mp_scalar(value) -> mpf:
    """The exact mpf of a float32/float64 scalar (array of shape () allowed)."""
    return mpf(float(np.asarray(value, dtype=np.float64)))


def mp_vector(value) -> tuple:
    """The exact mpf 3-vector of a float array of shape (3,)."""
    a = np.asarray(value, dtype=np.float64).reshape(3)
    return tuple(mpf(float(c)) for c in a)


def _add(a, b):
    return tuple(p + q for p, q in zip(a, b))


def _sub(a, b):
    return tuple(p - q for p, q in zip(a, b))


def _scale(s, a):
    return tuple(s * p for p in a)


def _dot(a, b):
    return mpmath.fsum(p * q for p, q in zip(a, b))


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _norm(a):
    return mpmath.sqrt(_dot(a, a))


def _unit(a):
    return _scale(1 / _norm(a), a)


def _as_mp_vertices(vertices) -> list:
    """Polygon vertices as mp 3-tuples: a list of mp 3-tuples is taken as is
    (keeps rectangle corners computed in mp exact), a float array (K, 3) is
    converted exactly."""
    if isinstance(vertices, (list, tuple)) and vertices and isinstance(vertices[0], tuple) \
            and isinstance(vertices[0][0], mpf):
        return list(vertices)
    return [mp_vector(v) for v in np.asarray(vertices, dtype=np.float64).reshape(-1, 3)]


def _newell_normal(vertices):
    """Area-weighted normal (twice the vector area) of a planar polygon, right-hand rule."""
    total = (mpf(0), mpf(0), mpf(0))
    for i in range(len(vertices)):
        total = _add(total, _cross(vertices[i], vertices[(i + 1) % len(vertices)]))
    return total


def _any_perpendicular_unit(m):
    """A unit vector orthogonal to the unit vector m."""
    trial = (mpf(1), mpf(0), mpf(0)) if abs(m[0]) < mpf("0.9") else (mpf(0), mpf(1), mpf(0))
    return _unit(_cross(m, trial))


# ---------------------------------------------------------------------------
# Howell's closed forms (configuration factors F; E = pi L F)
# ---------------------------------------------------------------------------


def howell_parallel_rect_corner(X, Y, dps: int = DPS) -> mpf:
    """Configuration factor from a planar element to a parallel rectangle whose
    corner lies on the element's normal.

    Geometry: the element at the origin with normal +z; the rectangle
    [0, a] x [0, b] in the plane z = c, facing the element. X = a/c, Y = b/c.

        F = 1/(2 pi) [ X/sqrt(1+X^2) atan(Y/sqrt(1+X^2))
                       + Y/sqrt(1+Y^2) atan(X/sqrt(1+Y^2)) ]

    References:
        Howell's catalogue, Section B, case "differential planar element to
        parallel rectangle; normal to element passes through corner of
        rectangle" (B-3 in the online numbering as we recall it; identify the
        case by its description, catalogue numbers differ between editions).
        Derived independently from Lambert's edge formula; the test suite checks
        it against :func:`polygon_irradiance_mp` and area quadrature.
    """
    with mp.workdps(dps):
        X, Y = mpf(X), mpf(Y)
        sx, sy = mpmath.sqrt(1 + X * X), mpmath.sqrt(1 + Y * Y)
        return (X / sx * mpmath.atan(Y / sx) + Y / sy * mpmath.atan(X / sy)) / (2 * mpmath.pi)


def howell_perpendicular_rect(X, Y, dps: int = DPS) -> mpf:
    """Configuration factor from a planar element to a rectangle in a plane at
    90 degrees to the element's plane, one side of the rectangle lying on the
    line where the two planes meet and the element lying on the normal to that
    line through one corner of the rectangle.

    Geometry: the element at the origin with normal +z; the rectangle in the
    plane y = c, spanning x in [0, b] and z in [0, a], facing the element
    (normal -y). Its side of length b lies on the intersection line y = c,
    z = 0 and the foot of the perpendicular from the element to that line is
    the corner (0, c, 0). X = a/b (height over shared-line side),
    Y = c/b (distance over shared-line side):

        F = 1/(2 pi) [ atan(1/Y) - Y/sqrt(X^2+Y^2) atan(1/sqrt(X^2+Y^2)) ]

    References:
        Howell's catalogue, B-8 ("differential planar element to plane
        rectangle; planes containing dA1 and A2 intersect at angle Phi; element
        lies on normal to line of intersection between planes with origin at
        one corner of rectangle") at Phi = 90 degrees, with the catalogue's
        A = a/b, C = c/b. The formula above is also the 90-degree case of
        Hamilton and Morgan (1952); the test suite checks it against the edge
        formula and area quadrature.
    """
    with mp.workdps(dps):
        X, Y = mpf(X), mpf(Y)
        s = mpmath.sqrt(X * X + Y * Y)
        return (mpmath.atan(1 / Y) - Y / s * mpmath.atan(1 / s)) / (2 * mpmath.pi)


def howell_coaxial_disk(R, dps: int = DPS) -> mpf:
    """Configuration factor from a planar element to a parallel coaxial disk.

    Geometry: the element on the disk's axis at distance h, both planes
    parallel; R = r/h (disk radius over distance).

        F = R^2 / (1 + R^2)

    References:
        Howell's catalogue, B-13 (element on the disk's axis, tilted by theta)
        at theta = 0; also the coaxial limit of the off-axis case.
    """
    with mp.workdps(dps):
        R = mpf(R)
        return R * R / (1 + R * R)


def howell_offaxis_parallel_disk(H, R, dps: int = DPS) -> mpf:
    """Configuration factor from a planar element to a parallel disk whose axis
    is displaced from the element.

    Geometry: the element at the origin with normal +z; the disk of radius r
    in the plane z = h, facing the element, centred at lateral distance a
    from the element's normal. H = h/a, R = r/a, Z = 1 + H^2 + R^2:

        F = 1/2 [ 1 - (Z - 2 R^2) / sqrt(Z^2 - 4 R^2) ]

    (In lengths: F = 1/2 [1 - (h^2 + a^2 - r^2)/sqrt((h^2 + a^2 + r^2)^2 - 4 a^2 r^2)];
    for a -> 0 it tends to r^2/(r^2 + h^2), the coaxial case.)

    References:
        Howell's catalogue, Section B, case "differential planar element to
        parallel disk, element displaced from the disk's axis" (number not
        verified here); Siegel and Howell, *Thermal Radiation Heat Transfer*,
        Appendix C. Checked in the test suite against :func:`disk_irradiance_mp`
        and :func:`disk_area_quadrature_mp`.
    """
    with mp.workdps(dps):
        H, R = mpf(H), mpf(R)
        Z = 1 + H * H + R * R
        return (1 - (Z - 2 * R * R) / mpmath.sqrt(Z * Z - 4 * R * R)) / 2


# ---------------------------------------------------------------------------
# polygons: Lambert's edge formula with exact horizon clipping
# ---------------------------------------------------------------------------


def _clip_to_halfspace(points, n):
    """Sutherland-Hodgman clip of a convex polygon (points relative to x) to n.p >= 0."""
    out = []
    count = len(points)
    for i in range(count):
        a, b = points[i], points[(i + 1) % count]
        da, db = _dot(n, a), _dot(n, b)
        if da >= 0:
            out.append(a)
        if (da >= 0) != (db >= 0):
            t = da / (da - db)
            out.append(_add(a, _scale(t, _sub(b, a))))
    return out


def _polygon_setup(vertices, x, n):
    """Exact mp inputs; None when x is not strictly in front of the light, else
    (clipped polygon relative to x, unit receiver normal, unit light normal)."""
    verts = _as_mp_vertices(vertices)
    x, n = mp_vector(x), _unit(mp_vector(n))
    light_normal = _unit(_newell_normal(verts))
    if _dot(light_normal, _sub(x, verts[0])) <= 0:
        return None
    relative = [_sub(v, x) for v in verts]
    return _clip_to_halfspace(relative, n), n, light_normal


def polygon_edge_terms_mp(vertices, x, n, L, dps: int = DPS) -> list:
    """Edge terms of Lambert's formula, E = sum of the returned terms [W/m^2].

    With a_i the vertices of the polygon clipped to the receiver's tangent
    half-space n.(y - x) >= 0, taken relative to x, and counter-clockwise about
    the emitting normal, term i is

        -L/2 Theta_i n.(a_i x a_{i+1}) / |a_i x a_{i+1}|,
        Theta_i = atan2(|a_i x a_{i+1}|, a_i . a_{i+1}),

    the minus sign making E >= 0 for that winding. No terms (E = 0) when x is
    not strictly in front of the light's plane (one-sided emitter) or nothing
    of the light is above the horizon.

    Args:
        vertices: convex planar polygon [m], shape (K, 3), counter-clockwise
            about the emitting normal.
        x: receiver point [m], shape (3,).
        n: receiver normal [1], shape (3,) (normalised here).
        L: radiance [W/(m^2 sr)].
        dps: working precision in decimal digits.
    """
    with mp.workdps(dps):
        setup = _polygon_setup(vertices, x, n)
        if setup is None:
            return []
        clipped, n, _ = setup
        if len(clipped) < 3:
            return []
        L = mp_scalar(L)
        terms = []
        for i in range(len(clipped)):
            a, b = clipped[i], clipped[(i + 1) % len(clipped)]
            c = _cross(a, b)
            cn = _norm(c)
            if cn == 0:  # repeated vertex from clipping at a vertex on the horizon
                continue
            theta = mpmath.atan2(cn, _dot(a, b))
            terms.append(-L / 2 * theta * _dot(n, c) / cn)
        return terms


def polygon_irradiance_mp(vertices, x, n, L, dps: int = DPS) -> mpf:
    """Irradiance E [W/m^2] at x from a one-sided Lambertian convex polygon,
    by Lambert's edge formula with exact clipping (see :func:`polygon_edge_terms_mp`)."""
    with mp.workdps(dps):
        return mpmath.fsum(polygon_edge_terms_mp(vertices, x, n, L, dps))


def polygon_abs_term_sum_mp(vertices, x, n, L, dps: int = DPS) -> mpf:
    """L/2 sum_i |Theta_i n.g_i| [W/m^2]: the scale of the cancellation in the
    edge formula, used to bound the absolute error of a floating-point
    evaluation where E itself is much smaller (points near the light's plane)."""
    with mp.workdps(dps):
        return mpmath.fsum(abs(t) for t in polygon_edge_terms_mp(vertices, x, n, L, dps))


def polygon_area_quadrature_mp(vertices, x, n, L, dps: int = QUAD_DPS) -> mpf:
    """Irradiance E [W/m^2] by direct 2D quadrature of the area integral.

    The polygon, clipped to the horizon as in the edge formula (the clipping
    is checked separately against a closed form), is fanned into triangles;
    each triangle (p0, p1, p2) is mapped from the unit square by
    y = p0 + s (p1 - p0) + s t (p2 - p1) (Jacobian s |(p1 - p0) x (p2 - p1)|)
    and integrated with tanh-sinh quadrature. Independent of the edge formula;
    slow (seconds per call) and only accurate when x is not close to the light.
    """
    with mp.workdps(dps):
        setup = _polygon_setup(vertices, x, n)
        if setup is None:
            return mpf(0)
        clipped, n, light_normal = setup
        if len(clipped) < 3:
            return mpf(0)

        def integrand(d):
            r2 = _dot(d, d)
            return _dot(n, d) * (-_dot(light_normal, d)) / (r2 * r2)

        total = mpf(0)
        p0 = clipped[0]
        for i in range(1, len(clipped) - 1):
            e1 = _sub(clipped[i], p0)
            e2 = _sub(clipped[i + 1], clipped[i])
            jac = _norm(_cross(e1, e2))
            if jac == 0:
                continue

            def f(s, t, e1=e1, e2=e2, jac=jac):
                d = _add(p0, _add(_scale(s, e1), _scale(s * t, e2)))
                return integrand(d) * s * jac

            total += mpmath.quad(f, [0, 1], [0, 1])
        return mp_scalar(L) * total


# ---------------------------------------------------------------------------
# disks
# ---------------------------------------------------------------------------


def _disk_frame(center, normal, x, n):
    """Geometry shared by the disk references (all mp, normals normalised)."""
    c, m = mp_vector(center), _unit(mp_vector(normal))
    x, n = mp_vector(x), _unit(mp_vector(n))
    h = _dot(m, _sub(x, c))  # height of x in front of the disk plane
    return c, m, x, n, h


def _wrap(angle):
    two_pi = 2 * mpmath.pi
    return angle - two_pi * mpmath.floor(angle / two_pi)


def _horizon_circle_angles(c, e1, e2, offset, radius, k, A, B):
    """Angles about the origin of the frame (c + offset) of the points where the
    line A s + B t + k = 0 (in-plane coordinates about c) meets the circle of
    ``radius`` about c."""
    q = A * A + B * B
    if q == 0:
        return []
    dist2 = k * k / q
    if dist2 >= radius * radius:
        return []
    half = mpmath.sqrt((radius * radius - dist2) / q)
    s0, t0 = -k * A / q, -k * B / q
    out = []
    for sign in (1, -1):
        s, t = s0 - sign * B * half, t0 + sign * A * half
        out.append(mpmath.atan2(t - offset[1], s - offset[0]))
    return out


def disk_irradiance_mp(center, normal, radius, x, n, L, dps: int = QUAD_DPS, error: bool = False):
    """Irradiance E [W/m^2] at x from a one-sided Lambertian disk.

    Polar coordinates (rho, phi) about p, the foot of x on the disk plane
    (x = p + h m, h > 0). With d(phi) the in-plane direction, alpha = n.d and
    beta = n.m, n.(y - x) = rho alpha - h beta and the integrand is

        L h rho (rho alpha - h beta) / (rho^2 + h^2)^2,

    which integrates over rho in closed form:
    int rho^2/(rho^2+h^2)^2 = atan(rho/h)/(2h) - rho/(2(rho^2+h^2)) and
    int rho/(rho^2+h^2)^2 = -1/(2(rho^2+h^2)). The rho range is the chord of
    the disk along d, cut exactly by the horizon (rho alpha >= h beta); the
    remaining integral over phi is done by tanh-sinh quadrature, split at the
    tangent directions, at the directions where the horizon line meets the
    rim, where alpha changes sign, and toward and away from the centre, so
    every piece is smooth inside. Since the peak of the integrand near x is
    integrated analytically, this stays accurate for heights far below the
    disk radius and for points near the rim.

    Args:
        center: disk centre [m], shape (3,).
        normal: emitting normal [1], shape (3,) (normalised here).
        radius: R [m].
        x: receiver point [m], shape (3,).
        n: receiver normal [1], shape (3,) (normalised here).
        L: radiance [W/(m^2 sr)].
        dps: working precision.
        error: also return mpmath's error estimate (absolute, W/m^2).

    Returns:
        E, or (E, error estimate) when ``error``.
    """
    with mp.workdps(dps):
        c, m, x, n, h = _disk_frame(center, normal, x, n)
        R, L = mp_scalar(radius), mp_scalar(L)
        if h <= 0:
            return (mpf(0), mpf(0)) if error else mpf(0)
        eps_off = _norm(_sub(_sub(x, _scale(h, m)), c))
        # Digits lost to cancellation, added to the working precision: for a
        # light far smaller than its distance (rho << h) the two parts of the
        # rho^2 antiderivative agree to about 2 log10(h/rho) digits, and for a
        # foot point far outside the disk (offset >> R) the chord ends agree to
        # log10(offset/R) digits, the antiderivatives at them to twice that.
        lost = 2 * max(0, int(mpmath.ceil(mpmath.log10(h / (eps_off + R)))))
        lost += 2 * max(0, int(mpmath.ceil(mpmath.log10(eps_off / R)))) if eps_off > 0 else 0
    with mp.workdps(dps + lost):
        c, m, x, n, h = _disk_frame(center, normal, x, n)
        R, L = mp_scalar(radius), mp_scalar(L)
        p = _sub(x, _scale(h, m))
        e = _sub(p, c)
        eps_off = _norm(e)
        e1 = _scale(1 / eps_off, e) if eps_off > 0 else _any_perpendicular_unit(m)
        e2 = _cross(m, e1)
        A, B = _dot(n, e1), _dot(n, e2)
        hb = h * _dot(n, m)
        h2 = h * h

        if eps_off < R:
            lo_phi, hi_phi = mpf(0), 2 * mpmath.pi
            half_width = None
        else:
            half_width = mpmath.asin(R / eps_off)
            lo_phi, hi_phi = mpmath.pi - half_width, mpmath.pi + half_width

        def chord(phi):
            cphi, sphi = mpmath.cos(phi), mpmath.sin(phi)
            disc = R * R - eps_off * eps_off * sphi * sphi
            root = mpmath.sqrt(disc) if disc > 0 else mpf(0)
            if half_width is None:
                return mpf(0), -eps_off * cphi + root
            return max(mpf(0), -eps_off * cphi - root), -eps_off * cphi + root

        def inner(phi):
            lo, hi = chord(phi)
            alpha = A * mpmath.cos(phi) + B * mpmath.sin(phi)
            if alpha > 0:
                lo = max(lo, hb / alpha)
            elif alpha < 0:
                hi = min(hi, hb / alpha)
            elif hb > 0:
                return mpf(0)
            if hi <= lo:
                return mpf(0)
            i2 = (mpmath.atan(hi / h) - mpmath.atan(lo / h)) / (2 * h) - (
                hi / (2 * (hi * hi + h2)) - lo / (2 * (lo * lo + h2))
            )
            i1 = (hi * hi - lo * lo) / (2 * (lo * lo + h2) * (hi * hi + h2))
            return L * h * (alpha * i2 - hb * i1)

        cuts = [mpf(0), mpmath.pi]
        if A != 0 or B != 0:
            cuts += [mpmath.atan2(A, -B), mpmath.atan2(-A, B)]
        k = _dot(n, _sub(c, x))
        cuts += _horizon_circle_angles(c, e1, e2, (eps_off, mpf(0)), R, k, A, B)
        points = sorted({_wrap(a) for a in cuts} | {lo_phi, hi_phi})
        points = [a for a in points if lo_phi <= a <= hi_phi]
        total, err = mpmath.quad(inner, points, error=True, maxdegree=10)
    with mp.workdps(dps):
        return (+total, +err) if error else +total


def disk_area_quadrature_mp(center, normal, radius, x, n, L, dps: int = QUAD_DPS) -> mpf:
    """Irradiance E [W/m^2] from a disk by nested quadrature in polar
    coordinates about the disk centre, integrand L max(cos theta_x, 0)
    cos theta_y / r^2 rho, the horizon cut applied exactly on each ray
    (n.(y - x) is linear in rho) and the angular range split where the
    horizon meets the rim. Formula-free, but slow and only reliable when x
    is not close to the disk; used to check :func:`disk_irradiance_mp`."""
    with mp.workdps(dps):
        c, m, x, n, h = _disk_frame(center, normal, x, n)
        R, L = mp_scalar(radius), mp_scalar(L)
        if h <= 0:
            return mpf(0)
        e1 = _any_perpendicular_unit(m)
        e2 = _cross(m, e1)
        A, B = _dot(n, e1), _dot(n, e2)
        k = _dot(n, _sub(c, x))  # n.(y - x) = k + rho alpha

        def inner(phi):
            d = _add(_scale(mpmath.cos(phi), e1), _scale(mpmath.sin(phi), e2))
            alpha = _dot(n, d)
            lo, hi = mpf(0), R
            if alpha > 0:
                lo = max(lo, -k / alpha)
            elif alpha < 0:
                hi = min(hi, -k / alpha)
            elif k < 0:
                return mpf(0)
            if hi <= lo:
                return mpf(0)

            def f(rho):
                v = _sub(_add(c, _scale(rho, d)), x)
                r2 = _dot(v, v)
                return (k + rho * alpha) * h / (r2 * r2) * rho

            return mpmath.quad(f, [lo, hi])

        cuts = [mpf(0), 2 * mpmath.pi]
        cuts += [_wrap(a) for a in _horizon_circle_angles(c, e1, e2, (mpf(0), mpf(0)), R, k, A, B)]
        if A != 0 or B != 0:
            cuts += [_wrap(mpmath.atan2(A, -B)), _wrap(mpmath.atan2(-A, B))]
        return L * mpmath.quad(inner, sorted(set(cuts)))


def point_irradiance_mp(position, intensity, x, n, dps: int = DPS) -> mpf:
    """E = I max(cos theta, 0)/r^2 [W/m^2] from an isotropic point light of intensity I [W/sr]."""
    with mp.workdps(dps):
        d = _sub(mp_vector(position), mp_vector(x))
        r = _norm(d)
        cos_theta = _dot(_unit(mp_vector(n)), d) / r
        return mp_scalar(intensity) * max(cos_theta, mpf(0)) / (r * r)


def rect_corners_mp(center, normal, u_axis, size, dps: int = DPS) -> list:
    """Corners (mp 3-tuples) of the rectangle, as in ``render.scene.rectangle_corners``."""
    with mp.workdps(dps):
        c, n, u = mp_vector(center), mp_vector(normal), mp_vector(u_axis)
        w, h = (mp_scalar(s) for s in np.asarray(size, dtype=np.float64))
        v = _cross(n, u)
        hu, hv = _scale(w / 2, u), _scale(h / 2, v)
        return [
            _sub(_sub(c, hu), hv),
            _sub(_add(c, hu), hv),
            _add(_add(c, hu), hv),
            _add(_sub(c, hu), hv),
        ]


# ---------------------------------------------------------------------------
# scene builders and dispatch (shared by the test files)
# ---------------------------------------------------------------------------


def rotation_matrix(axis, angle_rad) -> np.ndarray:
    """Rotation matrix [1], float64 (3, 3), by ``angle_rad`` about ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle_rad) * K + (1.0 - math.cos(angle_rad)) * (K @ K)


def tilted(vector, axis, angle_deg) -> np.ndarray:
    """``vector`` rotated by ``angle_deg`` degrees about ``axis`` (float64)."""
    return rotation_matrix(axis, math.radians(angle_deg)) @ np.asarray(vector, dtype=np.float64)


def _arr(value, dtype):
    return jnp.asarray(np.asarray(value, dtype=np.float64), dtype=dtype)


def make_receiver(dtype, normal=(0.0, 0.0, 1.0), u_axis=None, origin=(0.0, 0.0, 0.0), albedo=0.8,
                  patch_centers=None, patch_sizes=None, patch_albedos=None) -> Receiver:
    """A receiver plane; ``u_axis`` defaults to a unit vector orthogonal to ``normal``."""
    normal = np.asarray(normal, dtype=np.float64)
    if u_axis is None:
        trial = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u_axis = trial - normal * (trial @ normal) / (normal @ normal)
        u_axis = u_axis / np.linalg.norm(u_axis)
    return Receiver(
        origin=_arr(origin, dtype),
        normal=_arr(normal, dtype),
        u_axis=_arr(u_axis, dtype),
        albedo=_arr(albedo, dtype),
        patch_centers=_arr(np.zeros((0, 2)) if patch_centers is None else patch_centers, dtype),
        patch_sizes=_arr(np.zeros((0, 2)) if patch_sizes is None else patch_sizes, dtype),
        patch_albedos=_arr(np.zeros((0,)) if patch_albedos is None else patch_albedos, dtype),
    )


def make_rect(dtype, center, normal, u_axis, size, radiance=1.0) -> RectLight:
    return RectLight(center=_arr(center, dtype), normal=_arr(normal, dtype), u_axis=_arr(u_axis, dtype),
                     size=_arr(size, dtype), radiance=_arr(radiance, dtype))


def make_disk(dtype, center, normal, radius, radiance=1.0) -> DiskLight:
    return DiskLight(center=_arr(center, dtype), normal=_arr(normal, dtype), radius=_arr(radius, dtype),
                     radiance=_arr(radiance, dtype))


def make_polygon(dtype, vertices, radiance=1.0) -> PolygonLight:
    return PolygonLight(vertices=_arr(vertices, dtype), radiance=_arr(radiance, dtype))


def make_point(dtype, position, intensity=1.0) -> PointLight:
    return PointLight(position=_arr(position, dtype), intensity=_arr(intensity, dtype))


def make_scene(light, receiver) -> Scene:
    return Scene(light=light, receiver=receiver)


def scene_polygon_mp(light) -> list:
    """Vertices (mp 3-tuples) of a RectLight or PolygonLight, exact for its dtype."""
    if isinstance(light, RectLight):
        return rect_corners_mp(light.center, light.normal, light.u_axis, light.size)
    return _as_mp_vertices(light.vertices)


def reference_irradiance(scene: Scene, points, method: str = "formula") -> list:
    """mp references E [W/m^2], one per point (points shape (P, 3) or (3,)), for
    the exact values held by ``scene`` and ``points`` (whatever their dtype).

    ``method``: "formula" (edge formula for polygons, semi-analytic integral for
    disks) or "quadrature" (area quadrature; slow, ordinary geometry only)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    light, n = scene.light, scene.receiver.normal
    out = []
    for x in pts:
        if isinstance(light, (RectLight, PolygonLight)):
            fn = polygon_irradiance_mp if method == "formula" else polygon_area_quadrature_mp
            out.append(fn(scene_polygon_mp(light), x, n, light.radiance))
        elif isinstance(light, DiskLight):
            fn = disk_irradiance_mp if method == "formula" else disk_area_quadrature_mp
            out.append(fn(light.center, light.normal, light.radius, x, n, light.radiance))
        elif isinstance(light, PointLight):
            out.append(point_irradiance_mp(light.position, light.intensity, x, n))
        else:
            raise TypeError(f"no reference for light type {type(light).__name__}")
    return out


def reference_abs_term_sum(scene: Scene, x) -> mpf:
    """L/2 sum |edge terms| (:func:`polygon_abs_term_sum_mp`) for a polygon-like light at x."""
    light = scene.light
    return polygon_abs_term_sum_mp(scene_polygon_mp(light), x, scene.receiver.normal, light.radiance)


# ---------------------------------------------------------------------------
# the renderer, jitted once per process (shared compile cache for all tests)
# ---------------------------------------------------------------------------


@functools.lru_cache(maxsize=None)
def jitted_irradiance():
    """jax.jit(render.irradiance); imported lazily so reference self-tests run without it."""
    import render

    return jax.jit(render.irradiance)


@functools.lru_cache(maxsize=None)
def jitted_radiance():
    import render

    return jax.jit(render.radiance)


@functools.lru_cache(maxsize=None)
def jitted_irradiance_and_scene_grad():
    """jit of (scene, points) -> (E(scene, points), grad of sum(E) w.r.t. every scene leaf):
    values and gradients from one compilation per light type and dtype."""
    import render

    def total(scene, points):
        e = render.irradiance(scene, points)
        return jnp.sum(e), e

    def value_and_grad(scene, points):
        (_, e), grads = jax.value_and_grad(total, has_aux=True)(scene, points)
        return e, grads

    return jax.jit(value_and_grad)




def check_relative(got, expected, rtol: float, label: str = "") -> None:
    """Assert |got - expected| <= rtol |expected| point by point (exactly 0 where
    the reference is 0), comparing in mp; the message lists every failure with
    expected, got and relative error."""
    got = np.asarray(got, dtype=np.float64).reshape(-1)
    lines = []
    with mp.workdps(DPS):
        for i, (g, e) in enumerate(zip(got, expected)):
            if not np.isfinite(g):
                lines.append(f"point {i}: expected {float(e)!r}, got {g!r} (not finite)")
            elif e == 0:
                if g != 0:
                    lines.append(f"point {i}: expected exactly 0, got {g!r}")
            else:
                rel = float(abs(mpf(float(g)) - e) / abs(e))
                if not rel <= rtol:
                    lines.append(f"point {i}: expected {float(e)!r}, got {g!r}, relative error {rel:.3e} > {rtol:.0e}")
    if len(got) != len(expected):
        lines.append(f"{len(got)} values for {len(expected)} references")
    if lines:
        raise AssertionError((label + ": " if label else "") + "; ".join(lines))


def check_absolute(got, expected, atol, label: str = "") -> None:
    """Assert |got - expected| <= atol point by point (atol a list of mp or floats)."""
    got = np.asarray(got, dtype=np.float64).reshape(-1)
    lines = []
    with mp.workdps(DPS):
        for i, (g, e, a) in enumerate(zip(got, expected, atol)):
            err = abs(mpf(float(g)) - e) if np.isfinite(g) else mpf("inf")
            if not err <= a:
                rel = float(err / abs(e)) if e != 0 else float("inf")
                lines.append(f"point {i}: expected {float(e)!r}, got {g!r}, absolute error {float(err):.3e} "
                             f"> bound {float(a):.3e} (relative error {rel:.3e})")
    if lines:
        raise AssertionError((label + ": " if label else "") + "; ".join(lines))


def assert_all_finite(tree, label: str = "") -> None:
    """Assert every array leaf of a pytree is finite; name the offending leaves."""
    bad = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        arr = np.asarray(leaf)
        if arr.size and not np.all(np.isfinite(arr)):
            bad.append(f"{jax.tree_util.keystr(path)} = {arr.tolist()}")
    if bad:
        raise AssertionError((label + ": " if label else "") + "non-finite gradient leaves: " + "; ".join(bad))


# ---------------------------------------------------------------------------
# disk light behind a convex occluder: the blocked part by polar quadrature
# ---------------------------------------------------------------------------


def _clip_convex_2d(subject, clip):
    """Sutherland-Hodgman: convex polygon ``subject`` (V, 2) cut to convex ccw ``clip`` (W, 2)."""
    out = list(subject)
    for a, b in zip(clip, np.roll(clip, -1, axis=0)):
        e = b - a
        inside = lambda p: e[0] * (p[1] - a[1]) - e[1] * (p[0] - a[0]) >= 0  # noqa: E731
        points, out = out, []
        for k, p in enumerate(points):
            q = points[(k + 1) % len(points)]
            if inside(p):
                out.append(p)
            if inside(p) != inside(q):
                hp = e[0] * (p[1] - a[1]) - e[1] * (p[0] - a[0])
                hq = e[0] * (q[1] - a[1]) - e[1] * (q[0] - a[0])
                out.append(p + (hp / (hp - hq)) * (q - p))
        if len(out) < 3:
            return np.zeros((0, 2))
    return np.array(out)


def _ccw(polygon):
    area = 0.5 * np.sum(polygon[:, 0] * np.roll(polygon[:, 1], -1) - polygon[:, 1] * np.roll(polygon[:, 0], -1))
    return polygon[::-1] if area < 0 else polygon


def disk_blocked_polar(center, light_normal, radius, occluders, x, normal, order: int = 160) -> float:
    """E / L [1] of the part of a disk light that convex planar occluders hide from x (float64).

    Independent of the renderer's contour integrals: each occluder's corners
    (``occluders``: a list of (V, 3) vertex arrays) are projected from x onto the
    light's plane (every corner must lie strictly between x and that plane); the
    union of the projections is taken by inclusion-exclusion over their
    intersections (convex polygons clipped in the plane), and the area integral of
    max(cos theta_x, 0) cos theta_y / r^2 over each (polygon) n disk is done in
    polar coordinates about the disk's centre: in the angle between breakpoints
    (the polygon's corners and its edges' crossings with the circle), where the
    radial limits are smooth, and in the radius between the limits, each by
    Gauss-Legendre of ``order`` nodes.
    """
    c = np.asarray(center, np.float64)
    n_l = np.asarray(light_normal, np.float64)
    x = np.asarray(x, np.float64)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n_l[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n_l, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n_l, e1)
    projected = []
    for vertices in occluders:
        polygon = []
        for v in np.asarray(vertices, np.float64):
            d = v - x
            t = np.dot(n_l, c - x) / np.dot(n_l, d)
            if not 0.0 < t:
                raise ValueError("an occluder corner is not between the point and the light's plane")
            q = x + t * d - c
            polygon.append((np.dot(e1, q), np.dot(e2, q)))
        projected.append(_ccw(np.array(polygon)))
    total = 0.0
    for size in range(1, len(projected) + 1):
        for subset in itertools.combinations(range(len(projected)), size):
            polygon = projected[subset[0]]
            for other in subset[1:]:
                if len(polygon):
                    polygon = _clip_convex_2d(polygon, projected[other])
            if len(polygon):
                total += (1.0 if size % 2 else -1.0) * _disk_polygon_polar(c, e1, e2, n_l, radius, polygon, x,
                                                                        np.asarray(normal, np.float64), order)
    return total


def _disk_polygon_polar(c, e1, e2, n_l, radius, polygon, x, n, order):
    """The polar quadrature of :func:`disk_blocked_polar` for one ccw polygon (V, 2) in the plane."""
    starts, ends = polygon, np.roll(polygon, -1, axis=0)
    breaks = list(np.arctan2(polygon[:, 1], polygon[:, 0]))
    for a, b in zip(starts, ends):
        d = b - a
        qa, qb, qc = d @ d, 2 * a @ d, a @ a - radius * radius
        disc = qb * qb - 4 * qa * qc
        if disc > 0:
            for t in ((-qb - math.sqrt(disc)) / (2 * qa), (-qb + math.sqrt(disc)) / (2 * qa)):
                if 0.0 <= t <= 1.0:
                    p = a + t * d
                    breaks.append(math.atan2(p[1], p[0]))
    breaks = np.sort(np.mod(np.array(breaks), 2 * np.pi))
    breaks = np.concatenate([breaks, [breaks[0] + 2 * np.pi]])
    nodes, weights = np.polynomial.legendre.leggauss(order)
    total = 0.0
    for lo, hi in zip(breaks[:-1], breaks[1:]):
        if hi - lo <= 0:
            continue
        phi = 0.5 * (hi + lo) + 0.5 * (hi - lo) * nodes
        u = np.stack([np.cos(phi), np.sin(phi)], axis=-1)  # (order, 2)
        rho_lo, rho_hi = np.zeros(order), np.full(order, float(radius))
        for a, b in zip(starts, ends):
            e = b - a
            eu = e[0] * u[:, 1] - e[1] * u[:, 0]  # cross(e, u)
            ea = e[0] * a[1] - e[1] * a[0]  # cross(e, a)
            with np.errstate(divide="ignore", invalid="ignore"):
                limit = ea / eu
            rho_lo = np.where(eu > 0, np.maximum(rho_lo, limit), rho_lo)
            rho_hi = np.where(eu < 0, np.minimum(rho_hi, limit), rho_hi)
            rho_hi = np.where((eu == 0) & (ea > 0), -1.0, rho_hi)
        span = np.maximum(rho_hi - rho_lo, 0.0)  # (order,) radial extent at each angle node
        rho = 0.5 * (rho_hi + rho_lo)[:, None] + 0.5 * span[:, None] * nodes[None, :]  # (angle, radius)
        y = c + rho[..., None] * (u[:, None, 0, None] * e1 + u[:, None, 1, None] * e2)
        d = y - x
        r2 = np.sum(d * d, axis=-1)
        f = np.maximum(d @ n, 0.0) * (-(d @ n_l)) / (r2 * r2)
        inner = 0.5 * span * np.sum(weights * f * rho, axis=-1)
        total += 0.5 * (hi - lo) * np.sum(weights * inner)
    return total
