"""Monte Carlo estimators of the (occluded) irradiance on the receiver.

The irradiance at a receiver point x with normal n from a one-sided
Lambertian area light of radiance L is

    E(x) = integral over the light of L V(x, y) cos+(theta_x) cos+(theta_y) / r^2 dA_y,

V the hard visibility of the segment x -> y (:mod:`render.raytrace`),
cos+ = max(cos, 0): theta_x measured from n (samples below the receiver's
horizon contribute 0) and theta_y from the light's normal (points behind the
light get 0). These estimators are the reference the exact occluded
estimator is compared against; they are unbiased, and their gradient with
respect to occluder geometry is zero (hard visibility), so they cannot fit
geometry.

Methods (``method`` argument):

* ``"uniform"``: N i.i.d. points uniform on the light's area (pdf 1/A),
  E ~ (A/N) sum_i L V cos+ cos+ / r^2.
* ``"stratified"``: jittered sampling, one uniform point in each cell of a
  k_u x k_v grid over the unit square (k_u k_v = N, see
  :func:`stratification_shape`), mapped to the light as for ``"uniform"``.
* ``"sobol"``: the first N points of the 2D Sobol sequence, shuffled and
  Owen-scrambled by Burley's hash-based nested uniform scramble, with
  independent seeds per receiver point (each point's estimate unbiased,
  errors uncorrelated across points). Best for N a power of two (the
  points are then a scrambled (0, m, 2)-net).
* ``"solid-angle"``: Urena et al.'s area-preserving map onto the spherical
  rectangle a RectLight subtends (pdf 1/Omega), E ~ (Omega/N) sum_i L V cos+(theta_x);
  i.i.d. samples. RectLight only.

Unit-square samples (u, v) in (0, 1)^2 map to the light as follows:

* RectLight: y = c + (u - 1/2) w u_axis + (v - 1/2) h v_axis.
* DiskLight: Shirley and Chiu's concentric map onto the disk in the frame
  of :func:`tangent_frame`.
* PolygonLight: a fan of triangles (v_0, v_k, v_k+1); u selects triangle k
  with probability proportional to its area, is rescaled to (0, 1) within
  that triangle's share, and (u', v) map to the triangle by
  y = (1 - sqrt(u')) v_0 + sqrt(u') (1 - v) v_k + sqrt(u') v v_k+1, so the
  density is 1/A over the polygon and strata of (u, v) stay compact.
* PointLight: no sampling; E = I cos+(theta_x) V / r^2 from one shadow ray
  for every method except "solid-angle" (a ValueError), standard error 0.

Random numbers come only from the explicit ``key``: two Threefry-2x32 keys
are drawn from it (``jax.random.bits``), and sample j of receiver point i
(i its index in the flattened ``points``) uses the counter (i, j), so a
point's samples do not depend on how the work is split into blocks, and the
first n samples for N > n are the samples for N = n (except "stratified",
whose strata depend on N). Unit-interval values are (b + 1/2) 2^-k for
k-bit integers b (k = 32 for float64, 24 for float32), never exactly 0 or 1.

Work is done in blocks of B = min(N, block_elements // P) samples for all P
points at once: full blocks in a ``lax.fori_loop``, then one tail block of
N mod B samples, merging per-point means and sums of squared deviations
(Chan et al.), so memory stays O(block_elements) whatever N. Points and
samples are held in structure-of-arrays form (separate x, y, z arrays).

Accuracy limit: "solid-angle" sums four corner angles minus 2 pi for the
solid angle Omega, which loses about eps * 2 pi / Omega relative; use it
where Omega is not tiny (say > 1e-6 sr in float64, > 1e-2 sr in float32).

References:
    C. Urena, M. Fajardo, A. King, "An Area-Preserving Parametrization for
    Spherical Rectangles", EGSR 2013.
    B. Burley, "Practical Hash-based Owen Scrambling", JCGT 9(4), 2020.
    I. M. Sobol', "On the distribution of points in a cube and the
    approximate evaluation of integrals", 1967.
    P. Shirley, K. Chiu, "A Low Distortion Map Between Disk and Square",
    Journal of Graphics Tools 2(3), 1997.
    T. Duff et al., "Building an Orthonormal Basis, Revisited", JCGT 6(1), 2017.
    J. K. Salmon et al., "Parallel Random Numbers: As Easy as 1, 2, 3",
    SC 2011 (Threefry).
    T. F. Chan, G. H. Golub, R. J. LeVeque, "Updating Formulae and a
    Pairwise Algorithm for Computing Sample Variances", 1979.
"""

from __future__ import annotations

import math
from typing import Tuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.random import threefry_2x32

from render import raytrace
from render.raytrace import Vec3
from render.scene import DiskLight, PointLight, PolygonLight, RectLight, Scene

Array = jax.Array

METHODS = ("uniform", "stratified", "sobol", "solid-angle")
# Methods whose samples are i.i.d., so that the sample variance estimates
# the estimator's variance.
IID_METHODS = ("uniform", "solid-angle")
# (point, sample) pairs evaluated per loop iteration: bounds the memory of
# the per-sample temporaries (~8 MiB per float64 array) whatever N is.
BLOCK_ELEMENTS = 2**20

# The multipliers of the improved Laine-Karras hash of Burley 2020 (Sec. 3).
_LK_MULTIPLIERS = (0x6C50B47C, 0xB82F1E52, 0xC7AFE638, 0x8D22F6E6)
_SEED_DRAW_WORDS = 4  # two Threefry keys drawn from the user key


def _sobol_dimension_1_directions() -> Tuple[int, ...]:
    """32-bit direction numbers V_k of the second Sobol dimension.

    Primitive polynomial x + 1 (degree 1), m_1 = 1, recurrence
    m_k = m_{k-1} XOR 2 m_{k-1}; V_k = m_k 2^(32 - k) for k = 1..32.
    """
    directions = []
    m = 1
    for k in range(1, 33):
        if k > 1:
            m = m ^ (m << 1)
        directions.append((m << (32 - k)) & 0xFFFFFFFF)
    return tuple(directions)


_SOBOL_DIM1 = _sobol_dimension_1_directions()


# ---------------------------------------------------------------------------
# Random bits
# ---------------------------------------------------------------------------


def stream_keys(key) -> Tuple[Array, Array]:
    """Two Threefry key pairs (uint32 (2,)) drawn from a jax.random key:
    one for uniform bits, one for the per-point Sobol scramble seeds."""
    words = jax.random.bits(key, (_SEED_DRAW_WORDS,), jnp.uint32)
    return words[:2], words[2:]


def counter_bits(keypair, point_index, sample_index) -> Tuple[Array, Array]:
    """Two independent uint32 words per (point, sample) counter pair.

    Args:
        keypair: Threefry key, uint32 (2,).
        point_index: uint32 array; sample_index: uint32 array, broadcastable.

    Returns:
        (bits_u, bits_v), uint32 arrays of the broadcast shape.
    """
    point_index, sample_index = jnp.broadcast_arrays(
        jnp.asarray(point_index, jnp.uint32), jnp.asarray(sample_index, jnp.uint32))
    words = threefry_2x32(keypair, jnp.stack([point_index, sample_index]))
    return words[0], words[1]


def unit_interval(bits, dtype) -> Array:
    """uint32 bits -> (b + 1/2) 2^-k in (0, 1), k = min(32, mantissa bits of dtype)."""
    digits = min(32, np.finfo(dtype).nmant + 1)
    top = jnp.right_shift(bits, jnp.uint32(32 - digits)) if digits < 32 else bits
    return (top.astype(dtype) + 0.5) * (2.0 ** -digits)


# ---------------------------------------------------------------------------
# Scrambled Sobol points
# ---------------------------------------------------------------------------


def reverse_bits(x) -> Array:
    """Bit reversal of uint32 values."""
    x = jnp.asarray(x, jnp.uint32)
    for shift, mask in ((1, 0x55555555), (2, 0x33333333), (4, 0x0F0F0F0F), (8, 0x00FF00FF)):
        m = jnp.uint32(mask)
        x = jnp.bitwise_or(jnp.bitwise_and(jnp.right_shift(x, shift), m), jnp.left_shift(jnp.bitwise_and(x, m), shift))
    return jnp.bitwise_or(jnp.right_shift(x, 16), jnp.left_shift(x, 16))


def sobol_2d_bits(index) -> Tuple[Array, Array]:
    """The first two dimensions of the Sobol sequence as 32-bit fractions.

    Args:
        index: sequence index, uint32 array.

    Returns:
        (x_0, x_1) uint32; the points are x / 2^32. Dimension 0 is the
        van der Corput sequence (the bit reversal of the index).
    """
    index = jnp.asarray(index, jnp.uint32)
    second = jnp.zeros_like(index)
    for k, direction in enumerate(_SOBOL_DIM1):
        bit = jnp.bitwise_and(jnp.right_shift(index, k), jnp.uint32(1))
        second = jnp.bitwise_xor(second, bit * jnp.uint32(direction))
    return reverse_bits(index), second


def laine_karras_permutation(x, seed) -> Array:
    """Burley's hash: a permutation of uint32 values in which each output bit
    depends only on the same and lower input bits (and the seed)."""
    x = jnp.asarray(x, jnp.uint32) + jnp.asarray(seed, jnp.uint32)
    for multiplier in _LK_MULTIPLIERS:
        x = jnp.bitwise_xor(x, x * jnp.uint32(multiplier))
    return x


def nested_uniform_scramble(x, seed) -> Array:
    """Owen (nested uniform) scramble of 32-bit fractions x / 2^32 (Burley 2020):
    each output bit depends only on the same and more significant input bits."""
    return reverse_bits(laine_karras_permutation(reverse_bits(x), seed))


def scrambled_sobol_2d(sample_index, seeds) -> Tuple[Array, Array]:
    """Shuffled, Owen-scrambled 2D Sobol points as uint32 fractions.

    Args:
        sample_index: uint32 array of sample indices j.
        seeds: (shuffle_seed, seed_0, seed_1), uint32 arrays broadcastable
            with ``sample_index`` (one triple per receiver point).

    Returns:
        (bits_u, bits_v), uint32; the points are (bits + 1/2) / 2^32 via
        :func:`unit_interval`.
    """
    shuffle_seed, seed_0, seed_1 = seeds
    index = nested_uniform_scramble(sample_index, shuffle_seed)
    x_0, x_1 = sobol_2d_bits(index)
    return nested_uniform_scramble(x_0, seed_0), nested_uniform_scramble(x_1, seed_1)


def sobol_seeds(keypair, point_index) -> Tuple[Array, Array, Array]:
    """Per-point scramble seeds (shuffle, dimension 0, dimension 1), uint32."""
    point_index = jnp.asarray(point_index, jnp.uint32)
    a, b = counter_bits(keypair, point_index, jnp.uint32(0))
    c, _ = counter_bits(keypair, point_index, jnp.uint32(1))
    return c, a, b


def stratification_shape(n_samples: int) -> Tuple[int, int]:
    """Grid (k_u, k_v) of strata for ``n_samples`` jittered samples.

    k_v is the largest divisor of N not above sqrt(N) and k_u = N / k_v >= k_v:
    a square grid when N is a perfect square, the most nearly square
    factorisation otherwise, and N x 1 (strata along u only, still unbiased
    but stratified in one dimension) when N is prime.

    >>> stratification_shape(64), stratification_shape(32), stratification_shape(7)
    ((8, 8), (8, 4), (7, 1))
    """
    k_v = math.isqrt(n_samples)
    while n_samples % k_v:
        k_v -= 1
    return n_samples // k_v, k_v


def unit_square_samples(method: str, key, point_index, sample_index, n_samples: int, dtype) -> Tuple[Array, Array]:
    """Unit-square samples (u, v) in (0, 1)^2 for (point, sample) counters.

    These are exactly the samples :func:`irradiance_mc` uses for receiver
    point i (its index in the flattened points) and sample j.

    Args:
        method: "uniform" or "solid-angle" (i.i.d. uniform), "stratified"
            (jittered k_u x k_v grid, sample j in cell (j mod k_u, j div k_u))
            or "sobol" (scrambled Sobol point j, seeds per point).
        key: jax.random key.
        point_index: uint32 receiver-point indices i, e.g. shape (P, 1).
        sample_index: uint32 sample indices j in [0, n_samples), e.g. (1, S).
        n_samples: the total number N of samples per point (sets the strata).
        dtype: float dtype of the result.

    Returns:
        (u, v), float arrays of the broadcast shape of the indices.
    """
    _check_method(method)
    uniform_key, scramble_key = stream_keys(key)
    seeds = sobol_seeds(scramble_key, point_index) if method == "sobol" else None
    return _unit_square(method, uniform_key, seeds, point_index, sample_index, n_samples, dtype)


def _unit_square(method, uniform_key, seeds, point_index, sample_index, n_samples, dtype):
    sample_index = jnp.asarray(sample_index, jnp.uint32)
    if method == "sobol":
        bits_u, bits_v = scrambled_sobol_2d(sample_index, seeds)
        return unit_interval(bits_u, dtype), unit_interval(bits_v, dtype)
    bits_u, bits_v = counter_bits(uniform_key, point_index, sample_index)
    u = unit_interval(bits_u, dtype)
    v = unit_interval(bits_v, dtype)
    if method == "stratified":
        k_u, k_v = stratification_shape(n_samples)
        u = ((sample_index % jnp.uint32(k_u)).astype(dtype) + u) / k_u
        v = ((sample_index // jnp.uint32(k_u)).astype(dtype) + v) / k_v
    return u, v


# ---------------------------------------------------------------------------
# Light sampling: unit square -> points on the light
# ---------------------------------------------------------------------------


def tangent_frame(normal) -> Tuple[Array, Array]:
    """Unit vectors (e_1, e_2) with (e_1, e_2, normal) orthonormal and
    right-handed, branch-free (Duff et al. 2017)."""
    nx, ny, nz = normal[0], normal[1], normal[2]
    sign = jnp.where(nz >= 0, 1.0, -1.0).astype(normal.dtype)
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    e_1 = jnp.stack([1.0 + sign * nx * nx * a, sign * b, -sign * nx])
    e_2 = jnp.stack([b, sign + ny * ny * a, -ny])
    return e_1, e_2


def concentric_disk(u, v) -> Tuple[Array, Array]:
    """Shirley-Chiu concentric map of (u, v) in (0, 1)^2 onto the unit disk
    (area-preserving up to the factor pi), returning (a, b) with a^2 + b^2 <= 1."""
    a = 2.0 * u - 1.0
    b = 2.0 * v - 1.0
    use_a = jnp.abs(a) > jnp.abs(b)
    radius = jnp.where(use_a, a, b)
    safe_radius = jnp.where(radius != 0, radius, 1.0)
    quarter = 0.25 * jnp.pi
    phi = jnp.where(use_a, quarter * (b / safe_radius), 2.0 * quarter - quarter * (a / safe_radius))
    radius = jnp.where(radius != 0, radius, 0.0)
    return radius * jnp.cos(phi), radius * jnp.sin(phi)


def _affine_point(origin, axis_1, axis_2, s, t) -> Vec3:
    """origin + s axis_1 + t axis_2 as a Vec3 (constant (3,) vectors, array s, t)."""
    return tuple(origin[c] + s * axis_1[c] + t * axis_2[c] for c in range(3))


def _newell_normal(vertices) -> Array:
    """Newell's (unnormalised, |.| = 2 area) normal of a planar polygon (K, 3)."""
    rel = vertices - jnp.mean(vertices, axis=0)
    return jnp.sum(jnp.cross(rel, jnp.roll(rel, -1, axis=0)), axis=0)


def light_normal_and_area(light) -> Tuple[Array, Array]:
    """Emitting unit normal n_L [1] (3,) and area A [m^2] of an area light."""
    if isinstance(light, RectLight):
        return light.normal, light.size[0] * light.size[1]
    if isinstance(light, DiskLight):
        return light.normal, jnp.pi * light.radius * light.radius
    if isinstance(light, PolygonLight):
        newell = _newell_normal(light.vertices)
        twice_area = jnp.sqrt(jnp.sum(newell * newell))
        return newell / jnp.where(twice_area > 0, twice_area, 1.0), 0.5 * twice_area
    raise TypeError(f"not an area light: {type(light).__name__}")


def sample_light(light, u, v) -> Vec3:
    """Points y [m] on an area light from unit-square samples (u, v).

    The map has constant density 1/A over the light (see the module
    docstring for each light type).

    Args:
        light: RectLight, DiskLight or PolygonLight.
        u, v: samples in (0, 1), broadcastable arrays.

    Returns:
        y as a :data:`Vec3` of arrays of the broadcast shape.
    """
    if isinstance(light, RectLight):
        v_axis = jnp.cross(light.normal, light.u_axis)
        return _affine_point(light.center, light.u_axis, v_axis,
                             (u - 0.5) * light.size[0], (v - 0.5) * light.size[1])
    if isinstance(light, DiskLight):
        e_1, e_2 = tangent_frame(light.normal)
        a, b = concentric_disk(u, v)
        return _affine_point(light.center, e_1, e_2, light.radius * a, light.radius * b)
    if isinstance(light, PolygonLight):
        return _sample_polygon_fan(light.vertices, u, v)
    raise TypeError(f"not an area light: {type(light).__name__}")


def _sample_polygon_fan(vertices, u, v) -> Vec3:
    """Area-uniform points on a convex polygon by its triangle fan from vertex 0."""
    apex = vertices[0]
    n_triangles = vertices.shape[0] - 2
    twice_areas = [jnp.linalg.norm(jnp.cross(vertices[k] - apex, vertices[k + 1] - apex))
                   for k in range(1, n_triangles + 1)]
    total = sum(twice_areas)
    total = jnp.where(total > 0, total, 1.0)
    # Triangle k covers u in [lower_k, lower_k + share_k); pick the last
    # triangle whose lower bound u reaches, so rounding of the cumulative
    # sum cannot leave u unassigned.
    lower = jnp.zeros((), vertices.dtype)
    chosen_lower = jnp.zeros_like(u)
    chosen_share = jnp.ones_like(u) * (twice_areas[0] / total)
    b_vertex = [jnp.broadcast_to(vertices[1][c], u.shape) for c in range(3)]
    c_vertex = [jnp.broadcast_to(vertices[2][c], u.shape) for c in range(3)]
    for k in range(1, n_triangles):
        lower = lower + twice_areas[k - 1] / total
        share = twice_areas[k] / total
        take = (u >= lower) & (share > 0)
        chosen_lower = jnp.where(take, lower, chosen_lower)
        chosen_share = jnp.where(take, share, chosen_share)
        b_vertex = [jnp.where(take, vertices[k + 1][c], b_vertex[c]) for c in range(3)]
        c_vertex = [jnp.where(take, vertices[k + 2][c], c_vertex[c]) for c in range(3)]
    safe_share = jnp.where(chosen_share > 0, chosen_share, 1.0)
    u_local = jnp.clip((u - chosen_lower) / safe_share, 0.0, 1.0)
    root = jnp.sqrt(u_local)
    w_b = root * (1.0 - v)
    w_c = root * v
    return tuple(apex[c] + w_b * (b_vertex[c] - apex[c]) + w_c * (c_vertex[c] - apex[c]) for c in range(3))


# ---------------------------------------------------------------------------
# Per-sample estimates (structure of arrays)
# ---------------------------------------------------------------------------


def _area_estimates(scene: Scene, x: Vec3, u, v, t_eps) -> Array:
    """f = A L V cos+(theta_x) cos+(theta_y) / r^2 per sample; E ~ mean(f)."""
    light = scene.light
    normal = scene.receiver.normal
    light_normal, area = light_normal_and_area(light)
    y = sample_light(light, u, v)
    w = tuple(y[c] - x[c] for c in range(3))
    r2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    cos_x = normal[0] * w[0] + normal[1] * w[1] + normal[2] * w[2]  # times r
    cos_y = -(light_normal[0] * w[0] + light_normal[1] * w[1] + light_normal[2] * w[2])  # times r
    lit = (cos_x > 0) & (cos_y > 0) & (r2 > 0)
    if scene.occluders:
        lit = lit & raytrace.segment_visible(scene.occluders, x, y, t_eps)
    safe_r2 = jnp.where(lit, r2, 1.0)
    return jnp.where(lit, (area * light.radiance) * cos_x * cos_y / (safe_r2 * safe_r2), 0.0)


def _point_light_estimate(scene: Scene, x: Vec3, t_eps) -> Array:
    """E = I cos+(theta_x) V / r^2 for a PointLight, one shadow ray per point."""
    light = scene.light
    normal = scene.receiver.normal
    y = tuple(light.position[c] for c in range(3))
    w = tuple(y[c] - x[c] for c in range(3))
    r2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    cos_x = normal[0] * w[0] + normal[1] * w[1] + normal[2] * w[2]
    lit = (cos_x > 0) & (r2 > 0)
    if scene.occluders:
        lit = lit & raytrace.segment_visible(scene.occluders, x, tuple(jnp.broadcast_to(c, r2.shape) for c in y), t_eps)
    safe_r2 = jnp.where(lit, r2, 1.0)
    return jnp.where(lit, light.intensity * cos_x / (safe_r2 * jnp.sqrt(safe_r2)), 0.0)


def _atan2_pos(y, x):
    """atan2(y, x) for y >= 0, defined (0) at y = x = 0."""
    defined = (y != 0) | (x != 0)
    return jnp.where(defined, jnp.arctan2(y, jnp.where(defined, x, 1.0)), 0.0)


def solid_angle_setup(light: RectLight, x: Vec3) -> dict:
    """Per-point quantities of Urena et al.'s spherical-rectangle sampling.

    The light's corner s = c - (w/2) u - (h/2) v and the point's offset
    d = s - x give the local rectangle [x0, x1] x [y0, y1] at height z0 along
    (u, v, n_L); z0 < 0 exactly when x is in front of the light.

    Returns:
        dict of arrays of x's shape: ``x0, x1, y0, y1, z0`` [m] (z0 = -1 m
        where the point is not in front), ``front`` (bool), ``solid_angle``
        Omega [sr] (0 where not in front), ``k`` [rad], ``b0, b1`` [1].
    """
    u_axis = light.u_axis
    v_axis = jnp.cross(light.normal, u_axis)
    corner = light.center - 0.5 * light.size[0] * u_axis - 0.5 * light.size[1] * v_axis
    d = tuple(corner[c] - x[c] for c in range(3))
    x0 = u_axis[0] * d[0] + u_axis[1] * d[1] + u_axis[2] * d[2]
    y0 = v_axis[0] * d[0] + v_axis[1] * d[1] + v_axis[2] * d[2]
    z0 = light.normal[0] * d[0] + light.normal[1] * d[1] + light.normal[2] * d[2]
    front = z0 < 0
    z0 = jnp.where(front, z0, -1.0)
    x1 = x0 + light.size[0]
    y1 = y0 + light.size[1]
    z2 = z0 * z0
    depth = -z0
    # Interior angles at the four corners, atan2(|m_a x m_b|, -m_a . m_b) of
    # the (unnormalised) great-circle normals of adjacent edges.
    g0 = _atan2_pos(depth * jnp.sqrt(x1 * x1 + y0 * y0 + z2), y0 * x1)
    g1 = _atan2_pos(depth * jnp.sqrt(x1 * x1 + y1 * y1 + z2), -x1 * y1)
    g2 = _atan2_pos(depth * jnp.sqrt(x0 * x0 + y1 * y1 + z2), x0 * y1)
    g3 = _atan2_pos(depth * jnp.sqrt(x0 * x0 + y0 * y0 + z2), -x0 * y0)
    two_pi = 2.0 * jnp.pi
    solid_angle = jnp.where(front, jnp.maximum(g0 + g1 + g2 + g3 - two_pi, 0.0), 0.0)
    b0 = -y0 / jnp.sqrt(z2 + y0 * y0)
    b1 = y1 / jnp.sqrt(z2 + y1 * y1)
    k = two_pi - g2 - g3
    return dict(x0=x0, x1=x1, y0=y0, y1=y1, z0=z0, front=front, solid_angle=solid_angle,
                sin_k=jnp.sin(k), cos_k=jnp.cos(k), b0=b0, b1=b1)


def solid_angle_directions(setup: dict, u, v) -> Tuple[Array, Array, Array]:
    """Local offsets (xu, yv, z0) [m] from x to the light sample for (u, v).

    Uniform in solid angle over the spherical rectangle (Urena et al. 2013,
    Sec. 4), with the paper's divisions rewritten or guarded so that no NaN
    or inf arises at the ends of the parameter range.

    Returns:
        (xu, yv, z0): the sample is x + xu u_axis + yv v_axis + z0 n_L.
    """
    x0, x1, y0, y1, z0 = (setup[name] for name in ("x0", "x1", "y0", "y1", "z0"))
    b0, b1 = setup["b0"], setup["b1"]
    # The paper's angle a_u = u Omega + k, by the angle-addition formulas
    # (sin and cos of the smaller argument u Omega are faster on CPU).
    phi = u * setup["solid_angle"]
    sin_phi, cos_phi = jnp.sin(phi), jnp.cos(phi)
    sin_k, cos_k = setup["sin_k"], setup["cos_k"]
    sin_a = sin_k * cos_phi + cos_k * sin_phi
    numerator = (cos_k * cos_phi - sin_k * sin_phi) * b0 - b1  # f_u = numerator / sin_a
    sign = jnp.where(numerator * sin_a > 0, 1.0, -1.0)
    # c_u = sign(f_u) / sqrt(f_u^2 + b0^2), multiplied through by |sin_a|.
    denominator = numerator * numerator + b0 * b0 * sin_a * sin_a
    ok = denominator > 0
    cu = jnp.where(ok, sign * jnp.abs(sin_a) / jnp.sqrt(jnp.where(ok, denominator, 1.0)), 0.0)
    cu = jnp.clip(cu, -1.0, 1.0)
    one_minus = 1.0 - cu * cu
    ok = one_minus > 0
    xu = jnp.where(ok, -cu * z0 / jnp.sqrt(jnp.where(ok, one_minus, 1.0)), jnp.where(cu > 0, x1, x0))
    xu = jnp.clip(xu, x0, x1)
    dist2 = xu * xu + z0 * z0
    dist = jnp.sqrt(dist2)
    h0 = y0 / jnp.sqrt(dist2 + y0 * y0)
    h1 = y1 / jnp.sqrt(dist2 + y1 * y1)
    hv = h0 + v * (h1 - h0)
    one_minus = 1.0 - hv * hv
    ok = one_minus > 0
    yv = jnp.where(ok, hv * dist / jnp.sqrt(jnp.where(ok, one_minus, 1.0)), jnp.where(hv > 0, y1, y0))
    yv = jnp.clip(yv, y0, y1)
    return xu, yv, z0


def _solid_angle_estimates(scene: Scene, x: Vec3, setup: dict, u, v, t_eps) -> Array:
    """f = Omega L V cos+(theta_x) per sample; E ~ mean(f)."""
    light = scene.light
    normal = scene.receiver.normal
    u_axis = light.u_axis
    v_axis = jnp.cross(light.normal, u_axis)
    xu, yv, z0 = solid_angle_directions(setup, u, v)
    w = tuple(xu * u_axis[c] + yv * v_axis[c] + z0 * light.normal[c] for c in range(3))
    r2 = xu * xu + yv * yv + z0 * z0
    cos_x = normal[0] * w[0] + normal[1] * w[1] + normal[2] * w[2]  # times r
    lit = setup["front"] & (cos_x > 0)
    if scene.occluders:
        y = tuple(x[c] + w[c] for c in range(3))
        lit = lit & raytrace.segment_visible(scene.occluders, x, y, t_eps)
    safe_r2 = jnp.where(lit, r2, 1.0)
    return jnp.where(lit, (setup["solid_angle"] * light.radiance) * cos_x / jnp.sqrt(safe_r2), 0.0)


# ---------------------------------------------------------------------------
# Explicit-sample estimators
# ---------------------------------------------------------------------------


def _scene_dtype(scene: Scene, points) -> jnp.dtype:
    dtype = jnp.result_type(points, *jax.tree_util.tree_leaves(scene))
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    return dtype


def _points_soa(points, dtype) -> Vec3:
    return raytrace.split_components(jnp.asarray(points, dtype))


def area_sample_estimates(scene: Scene, points, u, v, t_eps: float | None = None) -> Array:
    """Per-sample area-sampling estimates for given unit-square samples.

    Args:
        scene: scene with a RectLight, DiskLight or PolygonLight.
        points: receiver points x [m], shape (..., 3).
        u, v: samples in (0, 1), shape broadcastable to points.shape[:-1] + (S,).
        t_eps: shadow-ray end margin [1] (see :mod:`render.raytrace`).

    Returns:
        f [W/m^2], shape points.shape[:-1] + (S,), with
        f = A L V cos+(theta_x) cos+(theta_y) / r^2 so that E ~ mean(f, -1).
    """
    dtype = _scene_dtype(scene, points)
    x = tuple(c[..., None] for c in _points_soa(points, dtype))
    return _area_estimates(scene, x, jnp.asarray(u, dtype), jnp.asarray(v, dtype), t_eps)


def solid_angle_sample_estimates(scene: Scene, points, u, v, t_eps: float | None = None) -> Array:
    """Per-sample solid-angle estimates f = Omega L V cos+(theta_x) [W/m^2] for
    given unit-square samples (RectLight only); shapes as in
    :func:`area_sample_estimates`, E ~ mean(f, -1)."""
    _require_rect_for_solid_angle(scene.light)
    dtype = _scene_dtype(scene, points)
    x_flat = _points_soa(points, dtype)
    setup = {key: value[..., None] for key, value in solid_angle_setup(scene.light, x_flat).items()}
    x = tuple(c[..., None] for c in x_flat)
    return _solid_angle_estimates(scene, x, setup, jnp.asarray(u, dtype), jnp.asarray(v, dtype), t_eps)


# ---------------------------------------------------------------------------
# The blocked estimator
# ---------------------------------------------------------------------------


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")


def _require_rect_for_solid_angle(light) -> None:
    if not isinstance(light, RectLight):
        raise ValueError(f"method='solid-angle' samples the solid angle of a RectLight, got a "
                         f"{type(light).__name__}; use 'uniform', 'stratified' or 'sobol'")


def _validate(scene: Scene, method: str, n_samples: int, block_elements: int) -> None:
    _check_method(method)
    if not isinstance(n_samples, (int, np.integer)) or isinstance(n_samples, bool) or n_samples < 1:
        raise ValueError(f"n_samples must be an integer >= 1, got {n_samples!r}")
    if not isinstance(block_elements, (int, np.integer)) or block_elements < 1:
        raise ValueError(f"block_elements must be an integer >= 1, got {block_elements!r}")
    if method == "solid-angle":
        _require_rect_for_solid_angle(scene.light)
    elif not isinstance(scene.light, (RectLight, DiskLight, PolygonLight, PointLight)):
        raise TypeError(f"unknown light type {type(scene.light).__name__}")


def _estimate(scene: Scene, points, method: str, n_samples: int, key, t_eps, block_elements: int):
    """Mean and sample standard error (NaN for non-i.i.d. methods) per point."""
    _validate(scene, method, n_samples, block_elements)
    points = jnp.asarray(points)
    dtype = _scene_dtype(scene, points)
    shape = points.shape[:-1]
    x_flat = _points_soa(points.reshape(-1, 3), dtype)
    n_points = x_flat[0].shape[0]
    if t_eps is None:
        t_eps = raytrace.default_t_eps(dtype)

    if isinstance(scene.light, PointLight):
        e = _point_light_estimate(scene, x_flat, t_eps)
        return e.reshape(shape), jnp.zeros(shape, dtype)

    # Full blocks of `block` samples in a loop, then one static-size tail
    # block: every block is unmasked (a sample mask broadcast over the block
    # makes XLA split the per-sample chain into several fusions that each
    # recompute it; measured 2-3x slower).
    block = max(1, min(n_samples, block_elements // max(n_points, 1)))
    n_full, tail = divmod(n_samples, block)
    x = tuple(c[:, None] for c in x_flat)
    point_index = jnp.arange(n_points, dtype=jnp.uint32)[:, None]
    if method == "solid-angle":
        setup = {name: value[:, None] for name, value in solid_angle_setup(scene.light, x_flat).items()}
    uniform_key, scramble_key = stream_keys(key)
    seeds = sobol_seeds(scramble_key, point_index) if method == "sobol" else None

    def block_stats(first, size: int):
        """(mean, M2) over samples first .. first + size - 1, per point."""
        sample_index = jnp.asarray(first, jnp.uint32) + jnp.arange(size, dtype=jnp.uint32)[None, :]
        u, v = _unit_square(method, uniform_key, seeds, point_index, sample_index, n_samples, dtype)
        if method == "solid-angle":
            f = _solid_angle_estimates(scene, x, setup, u, v, t_eps)
        else:
            f = _area_estimates(scene, x, u, v, t_eps)
        mean = jnp.mean(f, axis=1)
        deviation = f - mean[:, None]
        return mean, jnp.sum(deviation * deviation, axis=1)

    def merge(stats_a, count_a, first, size: int):
        """Chan et al.'s update of (mean, M2) over count_a samples by a block."""
        mean_a, m2_a = stats_a
        mean_b, m2_b = block_stats(first, size)
        count = count_a + size
        delta = mean_b - mean_a
        mean = mean_a + delta * (size / count)
        m2 = m2_a + m2_b + delta * delta * (count_a * size / count)
        return mean, m2

    def loop_body(b, stats):
        count_a = (b * block).astype(dtype)
        return merge(stats, count_a, b * block, block)

    stats = block_stats(0, block)
    if n_full > 1:
        stats = jax.lax.fori_loop(1, n_full, loop_body, stats)
    if tail:
        stats = merge(stats, float(n_full * block), n_full * block, tail)
    mean, m2 = stats
    if method in IID_METHODS and n_samples > 1:
        standard_error = jnp.sqrt(m2 / ((n_samples - 1) * n_samples))
    elif method in IID_METHODS:
        standard_error = jnp.full_like(mean, jnp.inf)
    else:
        standard_error = jnp.full_like(mean, jnp.nan)
    return mean.reshape(shape), standard_error.reshape(shape)


_estimate_jit = jax.jit(_estimate, static_argnames=("method", "n_samples", "t_eps", "block_elements"))


def irradiance_mc(scene: Scene, points, method: str, n_samples: int, key, *, t_eps: float | None = None,
                  block_elements: int = BLOCK_ELEMENTS) -> Array:
    """Monte Carlo irradiance E [W/m^2] at receiver points, with occluders.

    Jitted (through :func:`irradiance_mc_with_error`, which shares the
    compilation); ``method``, ``n_samples``, ``t_eps`` and
    ``block_elements`` are static.

    Args:
        scene: the scene (any light; occluders as in :mod:`render.raytrace`).
        points: receiver points x [m], shape (..., 3), world coordinates; the
            receiver normal is ``scene.receiver.normal``.
        method: "uniform", "stratified", "sobol" or "solid-angle" (see the
            module docstring).
        n_samples: samples N per point (ignored for a PointLight).
        key: jax.random key; the only source of randomness (same key, same
            result).
        t_eps: shadow-ray end margin [1]; None for
            :func:`render.raytrace.default_t_eps` of the dtype.
        block_elements: (point, sample) pairs per loop iteration.

    Returns:
        E [W/m^2], shape points.shape[:-1], in the float dtype of the inputs.

    Raises:
        ValueError: unknown method, n_samples < 1, or "solid-angle" for a
            light other than a RectLight.
    """
    return irradiance_mc_with_error(scene, points, method, n_samples, key, t_eps=t_eps,
                                    block_elements=block_elements)[0]


def irradiance_mc_with_error(scene: Scene, points, method: str, n_samples: int, key, *,
                             t_eps: float | None = None,
                             block_elements: int = BLOCK_ELEMENTS) -> Tuple[Array, Array]:
    """:func:`irradiance_mc` and its standard error from the sample variance.

    Arguments as for :func:`irradiance_mc`.

    Returns:
        (E, standard_error) [W/m^2], each of shape points.shape[:-1].
        standard_error = sqrt(s^2 / N), s^2 the unbiased sample variance of
        the per-sample estimates, for the i.i.d. methods ("uniform",
        "solid-angle"; inf when N = 1); NaN for "stratified" and "sobol",
        whose samples are not independent (the sample variance would
        overstate their error); 0 for a PointLight (deterministic).
    """
    return _estimate_jit(scene, points, method, n_samples, key, t_eps, block_elements)
