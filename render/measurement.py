"""The measurement model: what each raw pixel records of a scene.

A pixel at pixel coordinates (x, y) looks along its ray to the receiver
plane. Where the line of sight reaches the receiver it sees the receiver's
outgoing radiance L_out = rho E / pi; where an occluder hides the receiver it
sees the occluder, which is black (radiance 0). The sensor then records

    mu_e = k_c L t a(x, y)

mean photo-electrons (see :mod:`render.sensor`) with the relative
illumination a = cos^4(theta) * F(x, y): the natural falloff of an ideal
lens off the optical axis, times a flat-field map F (1 where absent).

Two pixel models are provided. :func:`pixel_radiance` samples the radiance
along the pixel-centre ray only. :func:`footprint_radiance` averages it over
the pixel's square (the footprint): the smooth irradiance by Gauss-Legendre
nodes and a linear fit, the albedo edges of reference patches and the
silhouettes of occluders by exact polygon coverage (:mod:`render.coverage`).
:func:`shadow_kink_in_footprint` flags the footprints that a kink of the
shadowed irradiance may cross, where that rule is least accurate.

This module is shared by :mod:`data_synth`, which draws noisy frames from it,
and :mod:`fit`, which fits the scene to measured frames through it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

import numpy as np

from render.camera import PinholeCamera, apply_homography, cos4_falloff, pixel_to_receiver, project
from render.coverage import square_overlap
from render.irradiance import DISK_SHADOW_SIDES, _disk_polygons, irradiance, radiance
from render.quadrature import gauss_legendre
from render.raytrace import default_t_eps, polygon_halfspaces, segment_hits, split_components, visible
from render.scene import (BoxOccluder, DiskLight, PointLight, PolygonLight, Receiver, RectLight, Scene,
                          receiver_points, rect_vertices)
from render.shadow import occluder_corners, occluder_pieces
from render.sensor import Sensor, mean_electrons

Array = jax.Array


def pixel_radiance(scene: Scene, camera: PinholeCamera, x, y) -> tuple[Array, Array]:
    """Radiance seen by pixels [W/(m^2 sr)], and where they see the receiver.

    Args:
        scene: the scene (the light itself is assumed out of the view; see
            :func:`data_synth.capture` for the check).
        camera: the camera.
        x, y: pixel coordinates [px], broadcastable arrays.

    Returns:
        (radiance, seen): L_out where the pixel's line of sight reaches the
        receiver unobstructed, else 0; and the boolean ``seen`` mask.
    """
    _, points, hits = pixel_to_receiver(camera, scene.receiver, x, y)
    points = jnp.where(hits[..., None], points, scene.receiver.origin)  # finite stand-in where the ray misses
    origin = jnp.broadcast_to(camera.position, points.shape)
    seen = hits & visible(scene.occluders, origin, points)
    return jnp.where(seen, radiance(scene, points), 0.0), seen


def radial_flat_field(camera: PinholeCamera, x, y, falloff) -> Array:
    """A smooth vignetting map F = 1 - a (r / r_corner)^2 [1].

    Args:
        camera: the camera (its image centre and corner distance).
        x, y: pixel coordinates [px].
        falloff: a [1], 0 <= a < 1: F is 1 at the image centre and 1 - a at
            the corners.
    """
    nx, ny = camera.resolution
    cx, cy = 0.5 * (nx - 1), 0.5 * (ny - 1)
    corner_squared = cx**2 + cy**2
    return 1.0 - falloff * ((x - cx) ** 2 + (y - cy) ** 2) / corner_squared


def relative_illumination(camera: PinholeCamera, x, y, cos4: bool = True, flat_field=None,
                          footprint_shape=None) -> Array:
    """Relative illumination a = cos^4(theta) F [1] of pixels (1 on the optical axis).

    Args:
        camera: the camera.
        x, y: pixel coordinates [px] (with a distorting lens, the pixels' ideal centres).
        cos4: include the cos^4 falloff (static switch).
        flat_field: None, or a map F [1] broadcastable to x (e.g. a measured
            flat field, or :func:`radial_flat_field`).
        footprint_shape: None, or with a distorting lens each pixel's shape
            d(ideal)/d(sensor) (..., 2, 2) (:func:`render.distortion.ideal_footprints`).
            With ``cos4`` the factor is then cos^4(theta) det(shape): a sensor
            pixel collects the flux that the ideal image spreads over det(shape)
            times its area (energy conservation: barrel distortion concentrates
            the periphery's flux, brightening it). A measured flat field holds
            this already; it is not applied without ``cos4``.
    """
    factor = cos4_falloff(camera, x, y) if cos4 else jnp.ones_like(jnp.asarray(x, dtype=camera.position.dtype))
    if cos4 and footprint_shape is not None:
        a = jnp.asarray(footprint_shape)
        factor = factor * (a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0])
    return factor if flat_field is None else factor * flat_field


def expected_electrons(scene: Scene, camera: PinholeCamera, sensor: Sensor, x, y, channel, exposure_time,
                       illumination=1.0) -> Array:
    """Mean photo-electrons mu_e = k_c L t a of pixels [e-].

    Args:
        scene, camera, sensor: the set-up.
        x, y: pixel coordinates [px].
        channel: colour-channel index of each pixel (0, 1, 2 = R, G, B).
        exposure_time: t [s].
        illumination: relative illumination a [1] (see
            :func:`relative_illumination`).
    """
    radiance_seen, _ = pixel_radiance(scene, camera, x, y)
    return mean_electrons(sensor, radiance_seen, exposure_time, channel, illumination)


# ---------------------------------------------------------------- footprint model

# A coverage within this many float epsilons of 0 or of the square's area,
# times (1 + polygon extent / half-width) to cover the rounding of the
# clipped vertices, counts as empty or as full [1].
COVERAGE_ULPS = 64
# Default Gauss-Legendre order per axis of the irradiance nodes of
# footprint_radiance (order^2 nodes per footprint).
FOOTPRINT_ORDER = 2
# Corners of a unit square about its centre, in the order of a boundary walk.
_SQUARE_CORNERS = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


def _float_dtype(*arrays):
    """The floating dtype the arrays promote to (the default float if they are all integers)."""
    dtype = jnp.result_type(*arrays)
    return dtype if jnp.issubdtype(dtype, jnp.floating) else jnp.result_type(float)


def _footprint_centres(caller: str, scene: Scene, camera, x, y, receiver_from_pixel):
    """(dtype, x, y) of footprint centres: the float dtype of the scene, camera (or homography) and
    coordinates, and x, y broadcast together in it. ValueError without a camera or homography."""
    if camera is None and receiver_from_pixel is None:
        raise ValueError(f"{caller}: give a camera or receiver_from_pixel, got neither")
    inputs = [scene.receiver.origin, x, y]
    inputs += [camera.position] if receiver_from_pixel is None else [receiver_from_pixel]
    dtype = _float_dtype(*inputs)
    x, y = jnp.broadcast_arrays(jnp.asarray(x, dtype), jnp.asarray(y, dtype))
    return dtype, x, y


def _shape_matrices(footprint_shape, dtype, shape):
    """(A (N, 2, 2), A^-1 (N, 2, 2)) of broadcast footprint shapes, or (None, None)."""
    if footprint_shape is None:
        return None, None
    a = jnp.broadcast_to(jnp.asarray(footprint_shape, dtype), shape + (2, 2)).reshape(-1, 2, 2)
    det = a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] * a[:, 1, 0]
    inverse = jnp.stack([jnp.stack([a[:, 1, 1], -a[:, 0, 1]], axis=-1),
                         jnp.stack([-a[:, 1, 0], a[:, 0, 0]], axis=-1)], axis=-2) / det[:, None, None]
    return a, inverse


def _footprint_points(center, a, offset_x, offset_y):
    """Image points (x, y) [px] of a footprint's square-frame offsets (N, ...) about its centre
    (N, 2): the centre plus the offsets, mapped by the footprint's shape A (N, 2, 2) if any."""
    extra = (None,) * (jnp.ndim(offset_x) - 1)
    x, y = center[(slice(None), 0) + extra], center[(slice(None), 1) + extra]
    if a is None:
        return x + offset_x, y + offset_y
    a = a[(slice(None),) + extra]
    return (x + a[..., 0, 0] * offset_x + a[..., 0, 1] * offset_y,
            y + a[..., 1, 0] * offset_x + a[..., 1, 1] * offset_y)


def _to_square_frame(vertices_px, center, inverse):
    """Image vertices (V, 2) or (N, V, 2) [px] in each footprint's square frame, (N, V, 2): the
    centre plus A^-1 (v - centre); the vertices themselves without a footprint shape."""
    if inverse is None:
        return vertices_px
    rel = vertices_px - center[:, None, :]
    return center[:, None, :] + jnp.einsum("nij,nvj->nvi", inverse, rel)


def _coverage_tolerance(vertices_px, center, half_width, square_area):
    """Rounding tolerance [px^2], (N,), of a clipped area for vertices (V, 2) or (N, V, 2) against
    squares (N,)."""
    eps = float(np.finfo(square_area.dtype).eps)
    extent = jnp.max(jnp.abs(vertices_px - center[:, None, :]), axis=(-2, -1))
    extent = jax.lax.stop_gradient(jnp.where(jnp.isfinite(extent), extent, 0.0))
    return COVERAGE_ULPS * eps * (1.0 + extent / half_width) * square_area


def _patch_corners(receiver: Receiver) -> Array:
    """Corners (P, 4, 2) [m] of the receiver's patches in (s, t), in boundary order."""
    half = 0.5 * receiver.patch_sizes
    return receiver.patch_centers[:, None, :] + jnp.asarray(_SQUARE_CORNERS, half.dtype) * half[:, None, :]


def _patches_overlap(receiver: Receiver, i: int, j: int) -> Array:
    """Whether patches i and j share interior points (rectangles in (s, t))."""
    gap = jnp.abs(receiver.patch_centers[i] - receiver.patch_centers[j])
    return jnp.all(gap < 0.5 * (receiver.patch_sizes[i] + receiver.patch_sizes[j]))


def _patch_corners_px(receiver: Receiver, camera, h, w_center, count: int):
    """(corners (P, 4, 2) [px], exact (P, N)): the patches' corners in the image, through the camera
    or the inverse of the pixel -> (s, t) homography ``h``, and where a patch projects exactly (every
    corner in front of the camera; with ``h``, on the side of each footprint's centre, whose
    homography w is ``w_center`` (N,)). Corners that cannot be mapped are 0."""
    corners_st = _patch_corners(receiver)  # (P, 4, 2)
    if h is None:
        corners_px, depth = project(camera, receiver_points(receiver, corners_st[..., 0], corners_st[..., 1]))
        finite = jnp.all(depth > 0, axis=-1)
        exact = jnp.broadcast_to(finite[:, None], (finite.shape[0], count))
    else:
        pixel_from_receiver = jnp.linalg.inv(h)
        mapped = corners_st @ pixel_from_receiver[:, :2].T + pixel_from_receiver[:, 2]  # (P, 4, 3)
        w_back = mapped[..., 2]
        finite = jnp.all(w_back != 0, axis=-1)
        corners_px = mapped[..., :2] / jnp.where(w_back != 0, w_back, 1.0)[..., None]
        exact = jnp.all(w_back[:, None, :] * w_center[None, :, None] > 0, axis=-1)  # (P, N)
    return jnp.where(finite[:, None, None], corners_px, 0.0), exact


def _silhouette_coverage(occluder, camera, receiver: Receiver, center, half, inverse=None):
    """(area (N,), moment (N, 2), exact, beyond, vertices (V, 2) [px]) of an occluder's silhouette in
    each square: its camera-facing pieces projected and clipped (:func:`render.coverage.square_overlap`),
    their areas and area-weighted centroids summed; ``exact`` where it projects exactly (every vertex
    in front of the camera and on the camera's side of the receiver), ``beyond`` where it lies wholly
    on the far side (it hides nothing). With ``inverse`` (the footprints' A^-1, N x 2 x 2) the
    vertices, areas and centroids are in each footprint's square frame."""
    camera_side = jnp.dot(receiver.normal, camera.position - receiver.origin)
    side_sign = jnp.where(camera_side >= 0, 1.0, -1.0).astype(center.dtype)
    pieces = occluder_pieces(occluder)
    vertices = jnp.concatenate([piece.vertices for piece in pieces], axis=0)
    vertices_px, depth = project(camera, vertices)
    heights = side_sign * ((vertices - receiver.origin) @ receiver.normal)
    exact = (camera_side != 0) & jnp.all(depth > 0) & jnp.all(heights >= 0)
    beyond = jnp.all(heights < 0)
    area = jnp.zeros(center.shape[:1], center.dtype)
    moment = jnp.zeros_like(center)
    for piece in pieces:
        piece_px, _ = project(camera, piece.vertices)
        piece_px = _to_square_frame(jnp.where(exact, piece_px, 0.0), center, inverse)
        area_p, centroid_p = square_overlap(piece_px, center, half)
        if piece.one_sided:
            facing = jnp.dot(piece.normal, camera.position - piece.vertices[0]) > 0
            area_p = jnp.where(facing, area_p, 0.0)
        area = area + area_p
        moment = moment + area_p[:, None] * centroid_p
    return area, moment, exact, beyond, _to_square_frame(jnp.where(exact, vertices_px, 0.0), center, inverse)


class FootprintGeometry(NamedTuple):
    """The part of the footprint model that depends only on the camera, the receiver's geometry and
    the occluders (:func:`footprint_geometry`), for footprints of shape (...):

    Attributes:
        points: (..., n, n, 3) [m]: the receiver points of the n x n Gauss-Legendre nodes (the
            receiver's origin where a ray misses: a finite stand-in whose weight is 0).
        coefficients: (..., S, n, n) [1/sr]: the weight of node (i, j)'s irradiance per albedo slot,
            slot 0 the receiver's albedo, slot 1 + k patch k's.
        valid: (...) bool: where the exact treatment applies (see :func:`footprint_radiance`).
    """

    points: Array
    coefficients: Array
    valid: Array


def footprint_radiance(scene: Scene, camera: PinholeCamera | None, x, y, width_px=1.0, order: int = FOOTPRINT_ORDER,
                       receiver_from_pixel=None, footprint_shape=None) -> tuple[Array, Array]:
    """Radiance averaged over square pixel footprints [W/(m^2 sr)], and where that average is exact.

    A pixel records the mean, over its square in the image plane, of the
    radiance seen along each ray: L_out = rho E / pi where the ray reaches
    the receiver, 0 where a (black) occluder hides it. The footprint of
    centre (x, y) and width w is [x - w/2, x + w/2] x [y - w/2, y + w/2] [px];
    w = 1 for one pixel, w = b for a b x b binned block centred on (x, y).

    The integrand is split into a smooth factor and discontinuities:

    * the irradiance E (with exact cast shadows, :func:`render.irradiance.irradiance`)
      is evaluated at order x order Gauss-Legendre nodes of the square; their
      weighted mean Ebar is the footprint mean of E (exact for polynomials
      of degree 2 order - 1 per axis), and the weighted least-squares fit of
      a linear function over the nodes gives the in-square gradient g
      [W/m^2/px] (0 for order 1);
    * the albedo map and the occluder silhouettes are piecewise constant
      with polygonal borders in the image: the reference patches
      (rectangles in receiver (s, t), mapped into the image by the
      receiver-to-pixel homography) and the occluders (projected polygons;
      for a box its camera-facing faces, whose projections tile the
      silhouette) are clipped against the square exactly
      (:func:`render.coverage.square_overlap`), giving each region's area a_r
      and centroid c_r.

    With A = w^2 the square's area and c its centre, the average is

        L = (1 / pi) sum_r rho_r (a_r / A) (Ebar + g . (c_r - c))

    over the visible regions r (the region of an occluder contributes 0):
    the linear model of E evaluated at each region's centroid, exact for E
    linear over the footprint and otherwise in error by O(w^2) times the
    second derivatives of E on the partial regions only.

    Accuracy limit: E itself is only piecewise smooth. Where an occluder
    edge runs parallel to a light edge (a square plate under a square
    light), E's gradient jumps across the penumbra's and the umbra's
    borders, and the nodes integrate that kink with an error of order
    (gradient jump) w^2 / order^2: about 4e-3 of the brightest pixel at
    order 2 in the capture scene of tests/render/test_footprint.py, against
    5e-5 of the pixel's value in smooth footprints and 8e-5 of the
    brightest at patch borders and silhouettes. :func:`shadow_kink_in_footprint`
    flags the footprints such a kink may cross, to leave out of a fit.

    The exact treatment covers a footprint in which, after removing what
    is fully covered (a patch covered by a later, full patch; everything
    under a full occluder), at most one of these is partial: one occluder
    silhouette, or any number of patches that do not overlap one another
    in (s, t). Where it does not apply, ``valid`` is False, and the caller
    must leave the footprint out of a fit; ``radiance`` there is the node
    average sum_nodes weight L_out(node) (finite, an estimate only).
    ``valid`` is False where:

    * a ray through a corner or a node of the square misses the receiver
      plane, or meets it behind the camera (or, with
      ``receiver_from_pixel``, the homography's w changes sign over the
      square);
    * an occluder silhouette and a patch border, two occluder silhouettes,
      or two overlapping patches are partial in the same footprint;
    * an occluder or a patch cannot be projected exactly (an occluder
      vertex at or behind the camera's focal plane, an occluder with
      vertices on both sides of the receiver plane; a patch corner behind
      the camera) and the visibility (or patch membership) of the nodes
      disagrees within the footprint. Where the nodes agree, that item is
      taken as fully present or absent (node sampling, not exact). An
      occluder entirely on the far side of the receiver hides nothing; one
      touching the plane from the camera's side (a box standing on it) is
      exact.

    Everything but the irradiance at the nodes is linear in it and in the
    albedos and depends only on the camera, the receiver's geometry and the
    occluders: the function is :func:`footprint_radiance_from` of
    :func:`footprint_geometry`, and a caller that varies only the light or
    the albedos (a fit) can compute the geometry once.

    Args:
        scene: the scene (the light is assumed out of the view, as in
            :func:`pixel_radiance`).
        camera: the camera; may be None when ``receiver_from_pixel`` is given.
        x, y: footprint centres [px], broadcastable arrays (pixel centres,
            or block centres with ``width_px`` = b).
        width_px: footprint width w [px], > 0, scalar or broadcastable to x.
        order: Gauss-Legendre nodes per axis (static Python int >= 1).
        receiver_from_pixel: None (the camera's pose maps pixels to the
            receiver, and occluders hide what they cover), or a homography
            (3, 3) from pixel (x, y, 1) to receiver (s, t, 1) [m] (a pixel
            mapping from fiducials, camera pose unknown): node points come
            from it, patches are mapped into the image by its inverse, and
            occluders are assumed not to hide the receiver anywhere.
        footprint_shape: None (square footprints), or a 2 x 2 matrix A [1] per
            footprint, broadcastable to broadcast(x, y).shape + (2, 2): the
            footprint is then the parallelogram {(x, y) + A q : q in
            [-w/2, w/2]^2} of the image, the square of a distorting lens's
            sensor pixel seen in the ideal image
            (:func:`render.distortion.ideal_footprints`), and the mean is
            over it (uniform in q). Everything above holds in the square
            frame q: nodes are mapped by A, polygons by A^-1, and areas and
            centroids are those of that frame (A maps area fractions and
            centroids affinely); A's determinant must be > 0.

    Returns:
        (radiance, valid): the footprint-mean radiance L [W/(m^2 sr)] and
        the boolean mask of footprints where the exact treatment applies,
        both of shape broadcast(x, y).shape. Differentiable with respect to
        every float of the scene (and the camera, the homography, x, y and
        width_px) almost everywhere.

    Raises:
        ValueError: if ``order`` is not an int >= 1, or if both ``camera``
            and ``receiver_from_pixel`` are None.
    """
    geometry = footprint_geometry(scene, camera, x, y, width_px, order, receiver_from_pixel, footprint_shape,
                                  caller="footprint_radiance")
    return footprint_radiance_from(geometry, scene), geometry.valid


def footprint_geometry(scene: Scene, camera: PinholeCamera | None, x, y, width_px=1.0, order: int = FOOTPRINT_ORDER,
                       receiver_from_pixel=None, footprint_shape=None, caller: str = "footprint_geometry"
                       ) -> FootprintGeometry:
    """Everything :func:`footprint_radiance` computes that does not depend on the light or the
    albedos: the nodes' receiver points, the weights that turn the nodes' irradiance and the
    albedos into the footprint mean, and where it is exact. Arguments as for
    :func:`footprint_radiance` (the scene's light and albedos are not used); the result feeds
    :func:`footprint_radiance_from`. The footprint mean is linear in the node irradiances E_ij
    (the node mean, the linear model at each region's centroid, the fallback node average) and
    in the albedos (each region's albedo is the receiver's or one patch's), so

        L = sum over s, i, j of alpha_s C[s, i, j] E(p_ij),

    alpha = (receiver albedo, patch albedos...), C the coefficients [1/sr]."""
    if not isinstance(order, (int, np.integer)) or isinstance(order, bool) or order < 1:
        raise ValueError(f"{caller}: order must be an int >= 1, got {order!r}")
    receiver = scene.receiver
    dtype, x, y = _footprint_centres(caller, scene, camera, x, y, receiver_from_pixel)
    shape = x.shape
    width = jnp.broadcast_to(jnp.asarray(width_px, dtype), shape).reshape(-1)
    shape_a, shape_inverse = _shape_matrices(footprint_shape, dtype, shape)
    x, y = x.reshape(-1), y.reshape(-1)
    center = jnp.stack([x, y], axis=-1)  # (N, 2)
    half = 0.5 * width
    square_area = width * width

    nodes, node_weights = gauss_legendre(int(order))
    d = jnp.asarray(nodes - 0.5, dtype)  # node offsets / w, (n,)
    weights = jnp.asarray(np.outer(node_weights, node_weights), dtype)  # (n, n), [i along x, j along y]
    offset_x, offset_y = jnp.broadcast_arrays((width[:, None] * d)[:, :, None], (width[:, None] * d)[:, None, :])
    node_x, node_y = _footprint_points(center, shape_a, offset_x, offset_y)  # (N, n, n)
    unit_corners = half[:, None, None] * jnp.asarray(_SQUARE_CORNERS, dtype)  # (N, 4, 2)
    corners = jnp.stack(_footprint_points(center, shape_a, unit_corners[..., 0], unit_corners[..., 1]), axis=-1)

    if receiver_from_pixel is None:
        st, points, hits = pixel_to_receiver(camera, receiver, node_x, node_y)
        _, _, corner_hits = pixel_to_receiver(camera, receiver, corners[..., 0], corners[..., 1])
        in_view = jnp.all(corner_hits, axis=-1) & jnp.all(hits, axis=(-2, -1))
    else:
        h = jnp.asarray(receiver_from_pixel, dtype)
        w_center = h[2, 0] * x + h[2, 1] * y + h[2, 2]
        w_corners = h[2, 0] * corners[..., 0] + h[2, 1] * corners[..., 1] + h[2, 2]
        st = apply_homography(h, jnp.stack([node_x, node_y], axis=-1))
        hits = jnp.all(jnp.isfinite(st), axis=-1)
        in_view = jnp.all(w_corners * w_center[:, None] > 0, axis=-1) & jnp.all(hits, axis=(-2, -1))
        st = jnp.where(hits[..., None], st, 0.0)
        points = receiver_points(receiver, st[..., 0], st[..., 1])
    usable = hits & in_view[:, None, None]
    points = jnp.where(usable[..., None], points, receiver.origin)  # finite stand-in where a ray misses
    st = jnp.where(usable[..., None], st, 0.0)

    # The smooth factor. The footprint mean of E (sum w E over the nodes) and its linear model at
    # a point c (that mean plus the weighted least-squares gradient [W/m^2/px] of E over the nodes
    # times (c - centre)) are both linear in the node values E_ij: they are kept as node weights.
    second_moment = float(np.sum(node_weights * (nodes - 0.5) ** 2))  # of d, times w^2 in px^2
    node_shape = x.shape + weights.shape  # (N, n, n)

    def linear_weights(centroid):
        """(N, n, n): the node weights of the linear model of E at a region's centroid (N, 2) [px]."""
        if second_moment == 0:  # one node: no gradient
            return jnp.broadcast_to(weights, node_shape)
        shift = (centroid - center) / (second_moment * width)[:, None]
        return weights * (1.0 + shift[:, 0, None, None] * d[None, :, None] + shift[:, 1, None, None] * d[None, None, :])

    # Albedos as slots: every albedo below is a one-hot vector over (receiver, patch 0, patch 1, ...),
    # so that the result is linear in the albedos as well as in E.
    patch_count = receiver.patch_albedos.shape[0]
    slots = jnp.eye(patch_count + 1, dtype=dtype)

    # Node quantities: the albedo, the hiding of each occluder, the fallback average.
    rho_nodes = jnp.broadcast_to(slots[0], node_shape + (patch_count + 1,))  # (N, n, n, S)
    inside_nodes = []
    for k in range(patch_count):
        inside = jnp.all(jnp.abs(st - receiver.patch_centers[k]) <= 0.5 * receiver.patch_sizes[k], axis=-1)
        inside_nodes.append(inside)
        rho_nodes = jnp.where(inside[..., None], slots[k + 1], rho_nodes)
    occluders = tuple(scene.occluders) if receiver_from_pixel is None else ()
    hidden_nodes = []
    if occluders:
        origin = jnp.broadcast_to(camera.position, points.shape)
        hidden_nodes = [~visible((occluder,), origin, points) for occluder in occluders]
    seen = usable
    for hidden in hidden_nodes:
        seen = seen & ~hidden
    node_average = (weights * seen)[..., None] * rho_nodes / jnp.pi  # (N, n, n, S)

    # Patches: exact coverage in the image, node membership where a patch cannot be projected.
    full_patch, partial_patch, region_area, region_centroid, fallback_mixed = [], [], [], [], []
    if patch_count:
        corners_px, exact = _patch_corners_px(receiver, camera, None if receiver_from_pixel is None else h,
                                              None if receiver_from_pixel is None else w_center, x.shape[0])
        for k in range(patch_count):
            corners_k = _to_square_frame(corners_px[k], center, shape_inverse)
            area_k, centroid_k = square_overlap(corners_k, center, half)
            tol = _coverage_tolerance(corners_k, center, half, square_area)
            all_in = jnp.all(inside_nodes[k], axis=(-2, -1))
            any_in = jnp.any(inside_nodes[k], axis=(-2, -1))
            full = jnp.where(exact[k], area_k >= square_area - tol, all_in)
            empty = jnp.where(exact[k], area_k <= tol, ~any_in)
            full_patch.append(full)
            partial_patch.append(~full & ~empty)
            region_area.append(jnp.where(exact[k], area_k, jnp.where(all_in, square_area, 0.0)))
            region_centroid.append(jnp.where(exact[k][:, None], centroid_k, center))
            fallback_mixed.append(~exact[k] & ~full & ~empty)

    rho_base = jnp.broadcast_to(slots[0], x.shape + (patch_count + 1,))  # (N, S)
    top = jnp.full(x.shape, -1)
    for k in range(patch_count):
        rho_base = jnp.where(full_patch[k][:, None], slots[k + 1], rho_base)
        top = jnp.where(full_patch[k], k, top)
    patch_term = jnp.zeros(node_shape + (patch_count + 1,), dtype)
    partial_patches = jnp.zeros(x.shape, jnp.int32)
    conflict = jnp.zeros(x.shape, bool)
    relevant = []
    for k in range(patch_count):
        relevant_k = partial_patch[k] & (top < k)
        relevant.append(relevant_k)
        term = ((slots[k + 1] - rho_base) * region_area[k][:, None])[:, None, None, :] \
            * linear_weights(region_centroid[k])[..., None]
        patch_term = patch_term + jnp.where((relevant_k & ~fallback_mixed[k])[:, None, None, None], term, 0.0)
        partial_patches = partial_patches + relevant_k.astype(jnp.int32)
        conflict = conflict | (relevant_k & fallback_mixed[k])
        for i in range(k):
            conflict = conflict | (relevant[i] & relevant_k & _patches_overlap(receiver, i, k))

    # Occluders (camera mapping only): exact silhouettes, node visibility where they cannot be projected.
    hidden_full = jnp.zeros(x.shape, bool)
    partial_occluders = jnp.zeros(x.shape, jnp.int32)
    occluder_term = jnp.zeros_like(patch_term)
    for occluder, hidden in zip(occluders, hidden_nodes):
        area_o, moment_o, exact, beyond, vertices_px = _silhouette_coverage(occluder, camera, receiver, center, half,
                                                                            shape_inverse)
        nonempty = area_o != 0
        centroid_o = jnp.where(nonempty[:, None], moment_o / jnp.where(nonempty, area_o, 1.0)[:, None], center)
        tol = _coverage_tolerance(vertices_px, center, half, square_area)
        all_hidden = jnp.all(hidden, axis=(-2, -1))
        any_hidden = jnp.any(hidden, axis=(-2, -1))
        full = jnp.where(exact, area_o >= square_area - tol, ~beyond & all_hidden)
        partial = exact & ~full & (area_o > tol)
        mixed = ~exact & ~beyond & any_hidden & ~all_hidden
        hidden_full = hidden_full | full
        partial_occluders = partial_occluders + partial.astype(jnp.int32)
        conflict = conflict | mixed
        term = (rho_base * area_o[:, None])[:, None, None, :] * linear_weights(centroid_o)[..., None]
        occluder_term = occluder_term + jnp.where(partial[:, None, None, None], term, 0.0)

    conflict = conflict | (partial_occluders >= 2) | ((partial_occluders >= 1) & (partial_patches >= 1))
    valid = in_view & (hidden_full | ~conflict)
    exact_value = (rho_base[:, None, None, :] * weights[..., None]
                   + (patch_term - occluder_term) / square_area[:, None, None, None]) / jnp.pi
    exact_value = jnp.where(hidden_full[:, None, None, None], 0.0, exact_value)
    coefficients = jnp.where(valid[:, None, None, None], exact_value, node_average)  # (N, n, n, S)
    n = weights.shape[0]
    return FootprintGeometry(points=points.reshape(shape + (n, n, 3)),
                             coefficients=jnp.moveaxis(coefficients, -1, 1).reshape(shape + (patch_count + 1, n, n)),
                             valid=valid.reshape(shape))


def footprint_radiance_from(geometry: FootprintGeometry, scene: Scene) -> Array:
    """The footprint-mean radiance [W/(m^2 sr)] of :func:`footprint_radiance` from its geometry
    (:func:`footprint_geometry`) and the scene's light, occluders and albedos: the irradiance at
    the nodes, weighted by the coefficients and the albedos (receiver, then each patch), of the
    footprints' shape (``geometry.points.shape[:-3]``; ``geometry.valid`` is not used). Only the
    irradiance is rendered: a fit whose free parameters are the light's and the albedos renders
    this per evaluation, the geometry once."""
    receiver = scene.receiver
    e = irradiance(scene, geometry.points)  # (..., n, n)
    albedos = jnp.concatenate([jnp.reshape(receiver.albedo, (1,)), receiver.patch_albedos]).astype(e.dtype)
    weights = jnp.tensordot(geometry.coefficients, albedos, axes=[[-3], [0]])  # (..., n, n)
    return jnp.sum(weights * e, axis=(-2, -1))


# ---------------------------------------------------------------- kinks of the irradiance

# Default sample points per axis of shadow_kink_in_footprint (corners, edge midpoints, centre).
KINK_SAMPLES = 3
# A shadow vertex within this fraction of the width outside a footprint still flags it [1].
KINK_VERTEX_MARGIN = 1e-3


def _shadow_polygon(light, disk_shadow_sides: int):
    """Vertices (K, 3) [m] of the light polygon whose shadows E is made of, and its unit normal.

    A disk light's shadows are those of its equal-area polygon (as in
    :func:`render.irradiance.irradiance`); a point light is one vertex and
    has no normal (None).
    """
    if isinstance(light, RectLight):
        return rect_vertices(light), light.normal
    if isinstance(light, PolygonLight):
        return light.vertices, None
    if isinstance(light, DiskLight):
        inner, _ = _disk_polygons(light, disk_shadow_sides)
        return light.center + inner, light.normal
    if isinstance(light, PointLight):
        return light.position[None, :], None
    raise TypeError(f"unknown light type {type(light).__name__}")


def _occluder_edges(occluder, corners):
    """The edges of an occluder as pairs of rows of ``corners`` (occluder_corners order)."""
    count = corners.shape[0]
    if isinstance(occluder, BoxOccluder):  # corners differing in one sign of itertools.product
        return [(i, j) for i in range(count) for j in range(i + 1, count) if bin(i ^ j).count("1") == 1]
    return [(i, (i + 1) % count) for i in range(count)]


def footprint_edges(scene: Scene, camera: PinholeCamera | None, x, y, width_px=1.0,
                    receiver_from_pixel=None, footprint_shape=None) -> Array:
    """Which square footprints an albedo edge or an occluder silhouette crosses, exactly.

    A footprint holds an edge where a reference patch (a rectangle in receiver (s, t), mapped into
    the image by the camera or by the inverse of ``receiver_from_pixel``) or, with the camera, an
    occluder's projected silhouette covers part of its square but neither none nor all of it
    (:func:`render.coverage.square_overlap`, within the rounding tolerance of
    :func:`footprint_radiance`). Patches or occluders that cannot be projected exactly (a corner at
    or behind the camera) count as crossing no footprint here: :func:`footprint_radiance` marks
    those footprints invalid where its nodes disagree. No irradiance is evaluated.

    Args:
        scene, camera, x, y, width_px, receiver_from_pixel, footprint_shape: as in
            :func:`footprint_radiance`.

    Returns:
        bool, shape broadcast(x, y).shape.
    """
    receiver = scene.receiver
    dtype, x, y = _footprint_centres("footprint_edges", scene, camera, x, y, receiver_from_pixel)
    shape = x.shape
    width = jnp.broadcast_to(jnp.asarray(width_px, dtype), shape).reshape(-1)
    _, shape_inverse = _shape_matrices(footprint_shape, dtype, shape)
    center = jnp.stack([x.reshape(-1), y.reshape(-1)], axis=-1)
    half = 0.5 * width
    square_area = width * width
    crossed = jnp.zeros(center.shape[:1], bool)

    def partial(area, vertices_px, exact):
        tol = _coverage_tolerance(vertices_px, center, half, square_area)
        return exact & (area > tol) & (area < square_area - tol)

    patch_count = receiver.patch_albedos.shape[0]
    if patch_count:
        h = None if receiver_from_pixel is None else jnp.asarray(receiver_from_pixel, dtype)
        w_center = None if h is None else h[2, 0] * center[:, 0] + h[2, 1] * center[:, 1] + h[2, 2]
        corners_px, exact = _patch_corners_px(receiver, camera, h, w_center, center.shape[0])
        for k in range(patch_count):
            corners_k = _to_square_frame(corners_px[k], center, shape_inverse)
            crossed = crossed | partial(square_overlap(corners_k, center, half)[0], corners_k, exact[k])
    if receiver_from_pixel is None:
        for occluder in scene.occluders:
            area, _, exact, _, vertices_px = _silhouette_coverage(occluder, camera, receiver, center, half,
                                                                  shape_inverse)
            crossed = crossed | partial(area, vertices_px, exact)
    return crossed.reshape(shape)


def shadow_kink_in_footprint(scene: Scene, camera: PinholeCamera | None, x, y, width_px=1.0,
                             receiver_from_pixel=None, samples: int = KINK_SAMPLES,
                             disk_shadow_sides: int = DISK_SHADOW_SIDES, footprint_shape=None) -> Array:
    """Where a kink of the shadowed irradiance E may cross square pixel footprints (a mask).

    E is smooth except across the event lines of the soft shadows, where its
    derivatives jump (a gradient jump where an occluder edge is seen
    parallel to a light edge, the penumbra and umbra borders of a plate
    under a square light) and where :func:`footprint_radiance`'s polynomial
    rule is in error to first order in the footprint's width. Every such
    line is a border of one of these convex regions of the receiver plane
    (classified per receiver point x):

    * EV events: for each light vertex v and occluder o, whether o meets
      the segment x -> v (o's shadow cast from v; for a point light, its
      hard shadow, where E itself jumps);
    * VE events: for each occluder vertex q, whether the line from x
      through q, beyond q, meets the light polygon (the light cast through
      q; polygon and rect lights only);
    * EE events between two occluders a != b (their parallel edges): for
      each vertex q of a, whether the line from x through q meets the
      light and, before it, b.

    The (K, 3) light vertices are a rect or polygon light's corners, a disk
    light's equal-area polygon of ``disk_shadow_sides`` sides (whose shadows
    :func:`render.irradiance.irradiance` subtracts), a point light's position.

    A footprint is flagged where the regions' membership is not the same at
    all of its samples x samples points (a grid over the square including
    its corners and edge midpoints), or where a vertex of an EV or VE
    region lies in it (within KINK_VERTEX_MARGIN of the width): the points
    v + t (q - v), t >= 1, where the line from a light vertex v through an
    occluder vertex q meets the receiver plane, and the points where an
    occluder's edges pierce the receiver plane. Since the EV and VE regions
    are convex and the footprint is the convex hull of its corners, a
    region that holds every sample holds the whole footprint; one that meets
    the footprint but holds no sample and has no vertex in it is a sliver
    narrower than the sample spacing w / (samples - 1) along the footprint's
    border (an occluder seen nearly edge-on from a light vertex). That, and
    the EE regions (intersections of two such regions, sampled only), are
    the residual risk of a missed kink.

    Only kinks caused by occluders are flagged: the light's plane crossing
    the receiver's horizon is not. Where a sample ray misses the receiver
    plane (``footprint_radiance`` then marks the footprint invalid) the
    footprint is flagged. A scene without occluders is all False.

    Args:
        scene: the scene.
        camera: the camera; may be None when ``receiver_from_pixel`` is given.
        x, y: footprint centres [px], broadcastable arrays.
        width_px: footprint width w [px], > 0, scalar or broadcastable to x.
        receiver_from_pixel: None (rays from the camera), or a homography
            (3, 3) from pixel (x, y, 1) to receiver (s, t, 1) [m], as in
            :func:`footprint_radiance`.
        samples: sample points per axis (static Python int >= 2).
        disk_shadow_sides: sides of a disk light's shadow polygon (static).
        footprint_shape: None (squares) or the footprints' 2 x 2 shapes A, as in
            :func:`footprint_radiance`: the samples are mapped by A, and a
            vertex is in a footprint where A^-1 maps it into the square.

    Returns:
        Boolean mask, shape broadcast(x, y).shape: True where a kink may
        cross the footprint. No gradient (a mask); jits.

    Raises:
        ValueError: if ``samples`` is not an int >= 2, or if both ``camera``
            and ``receiver_from_pixel`` are None.
    """
    if not isinstance(samples, (int, np.integer)) or isinstance(samples, bool) or samples < 2:
        raise ValueError(f"shadow_kink_in_footprint: samples must be an int >= 2, got {samples!r}")
    receiver = scene.receiver
    dtype, x, y = _footprint_centres("shadow_kink_in_footprint", scene, camera, x, y, receiver_from_pixel)
    shape = x.shape
    occluders = tuple(scene.occluders)
    if not occluders:
        return jnp.zeros(shape, bool)
    width = jnp.broadcast_to(jnp.asarray(width_px, dtype), shape).reshape(-1)
    shape_a, shape_inverse = _shape_matrices(footprint_shape, dtype, shape)
    x, y = x.reshape(-1), y.reshape(-1)
    half = 0.5 * width

    # Sample points, (N, S) with S = samples^2, and their receiver points.
    offsets = np.linspace(-0.5, 0.5, int(samples))
    grid_x, grid_y = (jnp.asarray(g.ravel(), dtype) for g in np.meshgrid(offsets, offsets, indexing="ij"))
    sample_x, sample_y = _footprint_points(jnp.stack([x, y], axis=-1), shape_a, width[:, None] * grid_x,
                                           width[:, None] * grid_y)
    if receiver_from_pixel is None:
        _, points, hits = pixel_to_receiver(camera, receiver, sample_x, sample_y)
        in_view = jnp.all(hits, axis=-1)
    else:
        h = jnp.asarray(receiver_from_pixel, dtype)
        w_center = h[2, 0] * x + h[2, 1] * y + h[2, 2]
        w_samples = h[2, 0] * sample_x + h[2, 1] * sample_y + h[2, 2]
        st = apply_homography(h, jnp.stack([sample_x, sample_y], axis=-1))
        hits = jnp.all(jnp.isfinite(st), axis=-1)
        in_view = jnp.all(hits & (w_samples * w_center[:, None] > 0), axis=-1)
        st = jnp.where(hits[..., None], st, 0.0)
        points = receiver_points(receiver, st[..., 0], st[..., 1])
    points = jnp.where(hits[..., None], points, receiver.origin)
    p = split_components(points)  # Vec3 of (N, S)
    t_eps = default_t_eps(dtype)

    def mixed(bit):
        """Whether a region holds some but not all samples of each footprint, (N,)."""
        return jnp.any(bit, axis=-1) & ~jnp.all(bit, axis=-1)

    light_vertices, light_normal = _shadow_polygon(scene.light, int(disk_shadow_sides))
    flagged = ~in_view

    # EV regions: o meets the segment x -> v. Loops over vertices are scans: one compiled body.
    def ev_step(flag, vertex):
        target = tuple(jnp.broadcast_to(vertex[k], p[k].shape) for k in range(3))
        for occluder in occluders:
            flag = flag | mixed(segment_hits(occluder, p, target, t_eps))
        return flag, None

    flagged, _ = jax.lax.scan(ev_step, flagged, light_vertices)
    corners = [occluder_corners(occluder) for occluder in occluders]
    if not isinstance(scene.light, PointLight):
        # VE regions: the line x -> q meets the light's plane beyond q, inside the light.
        light_normal, light_offset, edge_normals, edge_offsets = polygon_halfspaces(light_vertices, light_normal)
        height_x = light_normal[0] * p[0] + light_normal[1] * p[1] + light_normal[2] * p[2] - light_offset

        for a, corners_a in enumerate(corners):
            def ve_step(flag, q):
                height_q = jnp.dot(light_normal, q) - light_offset
                beyond = (height_x * height_q > 0) & (jnp.abs(height_q) < jnp.abs(height_x))
                t = height_x / jnp.where(beyond, height_x - height_q, 1.0)
                crossing = tuple(p[k] + t * (q[k] - p[k]) for k in range(3))

                def inside_light(hit, edge):
                    m, e = edge
                    return hit & (m[0] * crossing[0] + m[1] * crossing[1] + m[2] * crossing[2] >= e), None

                hit, _ = jax.lax.scan(inside_light, beyond, (edge_normals, edge_offsets))
                flag = flag | mixed(hit)
                # EE regions: b lies on that line in front of the light.
                for b, occluder_b in enumerate(occluders):
                    if b != a:
                        flag = flag | mixed(hit & segment_hits(occluder_b, p, crossing, t_eps))
                return flag, None

            flagged, _ = jax.lax.scan(ve_step, flagged, corners_a)

    # The regions' vertices: v + t (q - v) on the receiver plane for t >= 1, and pierce points.
    height_v = (light_vertices - receiver.origin) @ receiver.normal  # (K,)
    vertex_points = []
    for occluder, corners_o in zip(occluders, corners):
        height_q = (corners_o - receiver.origin) @ receiver.normal  # (V,)
        gap = height_v[:, None] - height_q[None, :]
        onward = ((height_v[:, None] * height_q[None, :] >= 0) & (gap != 0)
                  & (jnp.abs(height_q)[None, :] <= jnp.abs(height_v)[:, None]))
        t = height_v[:, None] / jnp.where(onward, gap, 1.0)
        rays = corners_o[None, :, :] - light_vertices[:, None, :]
        shadow_vertices = light_vertices[:, None, :] + t[..., None] * rays
        vertex_points.append(jnp.where(onward[..., None], shadow_vertices, jnp.nan).reshape(-1, 3))
        for i, j in _occluder_edges(occluder, corners_o):
            pierce = height_q[i] * height_q[j] < 0
            s = height_q[i] / jnp.where(pierce, height_q[i] - height_q[j], 1.0)
            point = corners_o[i] + s * (corners_o[j] - corners_o[i])
            vertex_points.append(jnp.where(pierce, point, jnp.nan)[None, :])
    vertex_points = jnp.concatenate(vertex_points, axis=0)  # (M, 3), NaN where absent
    if receiver_from_pixel is None:
        vertex_px, depth = project(camera, vertex_points)
        vertex_px = jnp.where((depth > 0)[:, None], vertex_px, jnp.nan)
    else:
        rel = vertex_points - receiver.origin
        vertex_st = jnp.stack([rel @ receiver.u_axis, rel @ receiver.v_axis], axis=-1)
        mapped = vertex_st @ jnp.linalg.inv(h)[:, :2].T + jnp.linalg.inv(h)[:, 2]
        same_side = mapped[:, 2][None, :] * w_center[:, None] > 0  # (N, M): not across the horizon
        vertex_px = mapped[:, :2] / jnp.where(mapped[:, 2] != 0, mapped[:, 2], 1.0)[:, None]
    reach = half * (1.0 + KINK_VERTEX_MARGIN)
    center = jnp.stack([x, y], axis=-1)
    vertex_sq = _to_square_frame(vertex_px, center, shape_inverse)  # (M, 2), or (N, M, 2) with a shape
    vertex_sq = jnp.broadcast_to(vertex_sq, (x.shape[0],) + vertex_px.shape)
    inside = (jnp.abs(vertex_sq[..., 0] - x[:, None]) <= reach[:, None]) \
        & (jnp.abs(vertex_sq[..., 1] - y[:, None]) <= reach[:, None])  # NaN compares False
    if receiver_from_pixel is not None:
        inside = inside & same_side
    flagged = flagged | jnp.any(inside, axis=-1)
    return flagged.reshape(shape)
