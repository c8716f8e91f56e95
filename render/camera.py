"""Pinhole camera: projection, pixel rays, receiver-plane homographies, cos^4 falloff.

Conventions:

* World frame: right-handed, lengths in metres [m].
* Camera frame: origin at the centre of projection, x to the right of the
  image, y down the image, z forward along the optical axis. A point in front
  of the camera has camera-frame z (its *depth*) > 0.
* ``world_from_camera`` R is the rotation whose columns are the camera x, y, z
  axes in world coordinates, so a world point p has camera coordinates
  p_c = R^T (p - c), with c the camera ``position``.
* Pixel coordinates (x, y) [px]: x grows along image columns (to the right), y
  along image rows (downwards); the centre of the pixel in row j, column i is
  (x, y) = (i, j) (the scikit-image / OpenCV convention). An image of
  ``resolution`` (nx, ny) covers [-0.5, nx - 0.5] x [-0.5, ny - 0.5] and has
  shape (ny, nx) when stored as an array.
* The principal point is the image centre (cx, cy) = ((nx - 1) / 2, (ny - 1) / 2)
  [px]; the focal lengths in pixels are fx = f nx / w and fy = f ny / h for a
  sensor of size (w, h) [m], so pixels may be non-square.
* Homogeneous pixel coordinates obey (x, y, 1) ~ K p_c with the intrinsic matrix
  K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]].

Every function is pure JAX (it jits, vmaps and differentiates); the float dtype
follows the camera's fields and the other inputs. Point arrays have shape
(..., 3) like the rest of :mod:`render`. Inputs are not validated here (that
happens where cameras are read from files); only :func:`look_at` checks its
arguments, and only when they are concrete.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from render._vector import cross, dot, normalize
from render.scene import Receiver

Array = jax.Array

# Hartley normalisation maps the points' mean distance to their centroid to this [1].
HARTLEY_MEAN_DISTANCE = 2.0 ** 0.5
# look_at rejects |z x up| / |up| below this many float epsilons of the dtype [1].
PARALLEL_EPS_FACTOR = 16.0


@dataclasses.dataclass(frozen=True)
class PinholeCamera:
    """Ideal pinhole camera with the principal point at the image centre.

    Attributes:
        position: centre of projection c [m], shape (3,).
        world_from_camera: rotation R [1], shape (3, 3); its columns are the
            camera x (right), y (down) and z (forward, the optical axis) axes
            in world coordinates.
        focal_length: focal length f [m], scalar (the pinhole-to-sensor distance).
        sensor_size: sensor [width w, height h] [m], shape (2,).
        resolution: static (nx, ny) pixel counts (width, height), Python ints.
    """

    position: Array
    world_from_camera: Array
    focal_length: Array
    sensor_size: Array
    resolution: tuple[int, int]


jax.tree_util.register_dataclass(
    PinholeCamera,
    data_fields=["position", "world_from_camera", "focal_length", "sensor_size"],
    meta_fields=["resolution"],
)


def _float_dtype(*arrays):
    """The floating dtype the arrays promote to (float if they are all integers)."""
    dtype = jnp.result_type(*arrays)
    return dtype if jnp.issubdtype(dtype, jnp.floating) else jnp.result_type(float)


def _is_concrete(*arrays) -> bool:
    """True when none of ``arrays`` is a JAX tracer (so their values can be read)."""
    return not any(isinstance(a, jax.core.Tracer) for a in arrays)


def look_at(position, target, up, focal_length, sensor_size, resolution, dtype=jnp.float64) -> PinholeCamera:
    """A camera at ``position`` whose optical axis points at ``target``.

    The camera axes are z = normalize(target - position), x = normalize(z x up)
    and y = z x x, so that the world direction ``up`` points up in the image
    (image y grows downwards) and (x, y, z) is right-handed.

    Args:
        position: centre of projection c [m], (3,).
        target: a point on the optical axis [m], (3,).
        up: a world direction [1], (3,), nonzero and not parallel to
            target - position; its length does not matter.
        focal_length: focal length f [m], scalar.
        sensor_size: sensor [width w, height h] [m], (2,).
        resolution: (nx, ny) pixel counts, Python ints.
        dtype: float dtype of the camera's fields.

    Returns:
        The :class:`PinholeCamera`.

    Raises:
        ValueError: if ``target`` equals ``position`` or ``up`` is zero or
            parallel to the view direction (within 16 float epsilons of the
            sine of their angle); checked only for concrete, untraced values.

    Looking straight down from 2 m, with +y world up in the image (``+ 0.0``
    only folds -0.0 into 0.0 for printing):

    >>> cam = look_at((0., 0., 2.), (0., 0., 0.), (0., 1., 0.), 0.035, (0.036, 0.024), (320, 240),
    ...               dtype=jnp.float32)
    >>> (cam.world_from_camera + 0.0).tolist()
    [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
    """
    position = jnp.asarray(position, dtype)
    target = jnp.asarray(target, dtype)
    up = jnp.asarray(up, dtype)
    view = target - position
    if _is_concrete(position, target, up):
        side = cross(view, up)
        view_length = float(jnp.linalg.norm(view))
        if view_length == 0.0:
            raise ValueError(f"look_at: target must differ from position, got both {position.tolist()} m")
        tolerance = PARALLEL_EPS_FACTOR * float(jnp.finfo(position.dtype).eps)
        if float(jnp.linalg.norm(side)) <= tolerance * view_length * float(jnp.linalg.norm(up)):
            raise ValueError(
                f"look_at: up must be nonzero and not parallel to target - position, got up={up.tolist()}, "
                f"target - position={view.tolist()} m"
            )
    z_axis = normalize(view)
    x_axis = normalize(cross(z_axis, up))
    y_axis = cross(z_axis, x_axis)
    return PinholeCamera(
        position=position,
        world_from_camera=jnp.stack([x_axis, y_axis, z_axis], axis=-1),
        focal_length=jnp.asarray(focal_length, dtype),
        sensor_size=jnp.asarray(sensor_size, dtype),
        resolution=tuple(int(n) for n in resolution),
    )


def _intrinsics(camera: PinholeCamera):
    """(fx, fy, cx, cy) [px] in the camera's float dtype."""
    dtype = _float_dtype(camera.focal_length, camera.sensor_size)
    nx, ny = camera.resolution
    f = jnp.asarray(camera.focal_length, dtype)
    fx = f * nx / camera.sensor_size[0]
    fy = f * ny / camera.sensor_size[1]
    cx = jnp.asarray(0.5 * (nx - 1), dtype)
    cy = jnp.asarray(0.5 * (ny - 1), dtype)
    return fx, fy, cx, cy


def intrinsic_matrix(camera: PinholeCamera) -> Array:
    """Intrinsic matrix K [px], shape (3, 3).

    K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx = f nx / w, fy = f ny / h
    and (cx, cy) = ((nx - 1) / 2, (ny - 1) / 2), so (x, y, 1) ~ K p_c for a point
    with camera-frame coordinates p_c [m]. The bottom row is dimensionless.

    >>> cam = look_at((0., 0., 2.), (0., 0., 0.), (0., 1., 0.), 0.05, (0.04, 0.025), (360, 241),
    ...               dtype=jnp.float32)
    >>> intrinsic_matrix(cam).tolist()
    [[450.0, 0.0, 179.5], [0.0, 482.0, 120.0], [0.0, 0.0, 1.0]]
    """
    fx, fy, cx, cy = _intrinsics(camera)
    zero = jnp.zeros_like(fx)
    one = jnp.ones_like(fx)
    return jnp.stack([jnp.stack([fx, zero, cx]), jnp.stack([zero, fy, cy]), jnp.stack([zero, zero, one])])


def pixel_centers(camera: PinholeCamera) -> tuple[Array, Array]:
    """Pixel-centre coordinates (x, y) [px], each of shape (ny, nx).

    x[j, i] = i and y[j, i] = j (row j, column i), in the camera's float dtype.
    """
    dtype = _float_dtype(camera.focal_length, camera.sensor_size)
    nx, ny = camera.resolution
    return jnp.meshgrid(jnp.arange(nx, dtype=dtype), jnp.arange(ny, dtype=dtype), indexing="xy")


def _camera_directions(camera: PinholeCamera, x, y) -> Array:
    """Unnormalised camera-frame ray directions ((x - cx)/fx, (y - cy)/fy, 1) [1]."""
    fx, fy, cx, cy = _intrinsics(camera)
    a = (jnp.asarray(x) - cx) / fx
    b = (jnp.asarray(y) - cy) / fy
    a, b = jnp.broadcast_arrays(a, b)
    return jnp.stack([a, b, jnp.ones_like(a)], axis=-1)


def pixel_rays(camera: PinholeCamera, x, y) -> Array:
    """Unit world directions [1] of the rays through pixel coordinates (x, y) [px].

    The camera-frame direction is ((x - cx) / fx, (y - cy) / fy, 1), rotated by R
    and normalised; its length is >= 1 before normalisation, so no guard is needed.

    Args:
        camera: the camera.
        x, y: pixel coordinates [px], broadcastable arrays.

    Returns:
        Unit directions, shape broadcast(x, y).shape + (3,).
    """
    d_camera = _camera_directions(camera, x, y)
    d_camera = d_camera / jnp.sqrt(dot(d_camera, d_camera))[..., None]
    return d_camera @ camera.world_from_camera.T


def project(camera: PinholeCamera, points) -> tuple[Array, Array]:
    """Project world points onto the image.

    Args:
        camera: the camera.
        points: world points p [m], shape (..., 3).

    Returns:
        pixel_xy: (x, y) = (fx X / Z + cx, fy Y / Z + cy) [px], shape (..., 2),
            with (X, Y, Z) = R^T (p - c). Points behind the camera (Z < 0) get
            the mirrored perspective projection, so check ``depth``; points in
            the camera's focal plane (Z == 0) get +inf, with a zero gradient.
        depth: camera-frame Z [m], shape (...); > 0 in front of the camera.
    """
    points_camera = (jnp.asarray(points) - camera.position) @ camera.world_from_camera
    depth = points_camera[..., 2]
    fx, fy, cx, cy = _intrinsics(camera)
    finite = depth != 0
    safe_depth = jnp.where(finite, depth, 1.0)
    x = fx * points_camera[..., 0] / safe_depth + cx
    y = fy * points_camera[..., 1] / safe_depth + cy
    pixel_xy = jnp.where(finite[..., None], jnp.stack([x, y], axis=-1), jnp.inf)
    return pixel_xy, depth


def _ray_plane(camera: PinholeCamera, x, y, plane_origin, plane_normal):
    """Shared ray/plane intersection: (directions, safe distance, parallel mask)."""
    directions = pixel_rays(camera, x, y)
    plane_normal = jnp.asarray(plane_normal)
    denominator = dot(directions, plane_normal)
    numerator = dot(jnp.asarray(plane_origin) - camera.position, plane_normal)
    parallel = denominator == 0
    distance = numerator / jnp.where(parallel, 1.0, denominator)
    return directions, distance, parallel


def intersect_plane(camera: PinholeCamera, x, y, plane_origin, plane_normal) -> tuple[Array, Array]:
    """Intersect the rays through pixels (x, y) with a plane.

    The ray c + t d (d the unit ray of :func:`pixel_rays`) meets the plane
    {p : n . (p - o) = 0} at t = n . (o - c) / (n . d).

    Args:
        camera: the camera.
        x, y: pixel coordinates [px], broadcastable arrays.
        plane_origin: a point o of the plane [m], (3,).
        plane_normal: a normal n of the plane, (3,); its length and sign do not matter.

    Returns:
        points: intersection points c + t d [m], shape broadcast(x, y).shape + (3,);
            +inf in every component where the ray is parallel to the plane.
        distance: signed distance t along the unit ray [m], shape broadcast(x, y).shape;
            negative where the plane is behind the camera, +inf where the ray
            is parallel to the plane (n . d == 0). The division is guarded, so
            gradients stay finite (zero at the parallel rays).
    """
    directions, distance, parallel = _ray_plane(camera, x, y, plane_origin, plane_normal)
    points = camera.position + distance[..., None] * directions
    points = jnp.where(parallel[..., None], jnp.inf, points)
    return points, jnp.where(parallel, jnp.inf, distance)


def pixel_to_receiver(camera: PinholeCamera, receiver: Receiver, x, y) -> tuple[Array, Array, Array]:
    """Where the rays through pixels (x, y) meet the receiver plane.

    Args:
        camera: the camera.
        receiver: the receiver plane (origin o, normal n, axes u and v = n x u).
        x, y: pixel coordinates [px], broadcastable arrays.

    Returns:
        st: receiver-plane coordinates (s, t) = ((p - o) . u, (p - o) . v) [m],
            shape broadcast(x, y).shape + (2,); +inf where the ray is parallel
            to the plane, and the backward extension of the ray where the plane
            is behind the camera (see ``hits``).
        points: the world points p [m], shape broadcast(x, y).shape + (3,), as
            in :func:`intersect_plane`.
        hits: bool, shape broadcast(x, y).shape; True where the ray meets the
            plane in front of the camera (distance > 0). Either side of the
            plane counts.
    """
    directions, distance, parallel = _ray_plane(camera, x, y, receiver.origin, receiver.normal)
    # p - o = (c - o) + t d, computed from the guarded distance so no inf - inf occurs.
    offset = (camera.position - receiver.origin) + distance[..., None] * directions
    st = jnp.stack([dot(offset, receiver.u_axis), dot(offset, receiver.v_axis)], axis=-1)
    st = jnp.where(parallel[..., None], jnp.inf, st)
    points = jnp.where(parallel[..., None], jnp.inf, camera.position + distance[..., None] * directions)
    hits = ~parallel & (distance > 0)
    return st, points, hits


def receiver_homography(camera: PinholeCamera, receiver: Receiver) -> Array:
    """Homography H [mixed units], shape (3, 3), from receiver-plane (s, t) [m] to pixels (x, y) [px].

    A receiver point p = o + s u + t v has camera coordinates
    p_c = R^T (p - c) = R^T [u | v | o - c] (s, t, 1)^T, and (x, y, 1) ~ K p_c, so

        H ~ K R^T [u | v | o - c],

    scaled so that H[2, 2] = 1. H[2, 2] before scaling is the depth of the
    receiver origin, z . (o - c); where it is 0 (the origin lies in the
    camera's focal plane) the unscaled matrix is returned, which is the same
    homography up to scale. Apply it with :func:`apply_homography`. Units:
    rows 0-1 are [px/m] in columns 0-1 and [px] in column 2; row 2 is [1/m] in
    columns 0-1 and [1] in column 2.

    Args:
        camera: the camera.
        receiver: the receiver plane.

    Returns:
        H, with H[2, 2] = 1 unless the receiver origin has zero depth.

    References:
        Hartley, R. and Zisserman, A., Multiple View Geometry in Computer
        Vision, 2nd ed., Cambridge University Press (2004), Sec. 8.1.1
        (the homography between a world plane and its image).
    """
    plane_from_coords = jnp.stack([receiver.u_axis, receiver.v_axis, receiver.origin - camera.position], axis=-1)
    h = intrinsic_matrix(camera) @ camera.world_from_camera.T @ plane_from_coords
    scale = h[2, 2]
    usable = scale != 0
    return h / jnp.where(usable, scale, 1.0)


def apply_homography(homography, xy) -> Array:
    """Apply a homography H (3, 3) to 2-D points ``xy`` (..., 2) and dehomogenise.

    (x', y', w') = H (x, y, 1); returns (x' / w', y' / w'), shape (..., 2).
    Points mapped to the line at infinity (w' == 0) give +inf, with a zero gradient.
    """
    homography = jnp.asarray(homography)
    xy = jnp.asarray(xy)
    mapped = xy @ homography[:, :2].T + homography[:, 2]
    w = mapped[..., 2:]
    finite = w != 0
    return jnp.where(finite, mapped[..., :2] / jnp.where(finite, w, 1.0), jnp.inf)


def _hartley_normalisation(points: Array) -> Array:
    """Similarity T (3, 3) moving the centroid to 0 and the mean distance to sqrt(2)."""
    centroid = jnp.mean(points, axis=0)
    mean_distance = jnp.mean(jnp.sqrt(dot(points - centroid, points - centroid)))
    spread = mean_distance > 0
    scale = jnp.where(spread, HARTLEY_MEAN_DISTANCE / jnp.where(spread, mean_distance, 1.0), 1.0)
    zero = jnp.zeros_like(scale)
    one = jnp.ones_like(scale)
    return jnp.stack([
        jnp.stack([scale, zero, -scale * centroid[0]]),
        jnp.stack([zero, scale, -scale * centroid[1]]),
        jnp.stack([zero, zero, one]),
    ])


def homography_from_correspondences(src, dst) -> Array:
    """Homography H (3, 3) with dst ~ H src, by the normalised direct linear transform.

    Both point sets are normalised (Hartley): translated so that their
    centroid is at the origin and scaled isotropically so that their mean
    distance from it is sqrt(2). Each pair (x, y) -> (x', y') of normalised
    points contributes the two rows

        [-x, -y, -1,  0,  0,  0, x' x, x' y, x']
        [ 0,  0,  0, -x, -y, -1, y' x, y' y, y']

    of A; the normalised homography is the right singular vector of A for its
    smallest singular value (the unit h minimising |A h|, the algebraic error),
    which is then denormalised, H = T_dst^-1 H_n T_src, and scaled to
    H[2, 2] = 1 (left unscaled where H[2, 2] == 0). With exactly four pairs in
    general position the fit is exact. Fewer than four pairs, or
    three collinear points among four, leave H undetermined; that is not
    checked here.

    Args:
        src: source points, shape (N, 2), N >= 4 (e.g. receiver (s, t) [m]).
        dst: destination points, shape (N, 2) (e.g. pixels (x, y) [px]).

    Returns:
        H, shape (3, 3), in the float dtype of the inputs.

    References:
        Hartley, R. I., "In defense of the eight-point algorithm", IEEE Trans.
        Pattern Analysis and Machine Intelligence 19(6), 580-593 (1997).
        Hartley, R. and Zisserman, A., Multiple View Geometry in Computer
        Vision, 2nd ed., Cambridge University Press (2004), Algorithm 4.2.
    """
    dtype = _float_dtype(src, dst)
    src = jnp.asarray(src, dtype)
    dst = jnp.asarray(dst, dtype)
    t_src = _hartley_normalisation(src)
    t_dst = _hartley_normalisation(dst)
    src_n = src @ t_src[:2, :2].T + t_src[:2, 2]
    dst_n = dst @ t_dst[:2, :2].T + t_dst[:2, 2]
    x, y = src_n[:, 0], src_n[:, 1]
    xp, yp = dst_n[:, 0], dst_n[:, 1]
    zero = jnp.zeros_like(x)
    one = jnp.ones_like(x)
    rows_x = jnp.stack([-x, -y, -one, zero, zero, zero, xp * x, xp * y, xp], axis=-1)
    rows_y = jnp.stack([zero, zero, zero, -x, -y, -one, yp * x, yp * y, yp], axis=-1)
    a = jnp.concatenate([rows_x, rows_y], axis=0)
    if a.shape[0] < 9:
        # A zero row changes no |A h| but makes A square, so the reduced SVD
        # (the one JAX differentiates) still returns all nine right singular vectors.
        a = jnp.concatenate([a, jnp.zeros((9 - a.shape[0], 9), dtype)], axis=0)
    _, _, vh = jnp.linalg.svd(a, full_matrices=False)
    h_normalised = vh[-1].reshape(3, 3)
    h = jnp.linalg.solve(t_dst, h_normalised @ t_src)
    scale = h[2, 2]
    usable = scale != 0
    return h / jnp.where(usable, scale, 1.0)


def off_axis_cosine(camera: PinholeCamera, x, y) -> Array:
    """cos(theta) [1] of the angle theta between the ray through (x, y) [px] and the optical axis.

    cos(theta) = 1 / sqrt(1 + ((x - cx) / fx)^2 + ((y - cy) / fy)^2)
               = f / sqrt(f^2 + r^2),
    with r [m] the distance of the image point from the principal point on the
    sensor. Shape broadcast(x, y).shape.
    """
    d_camera = _camera_directions(camera, x, y)
    return 1.0 / jnp.sqrt(dot(d_camera, d_camera))


def cos4_falloff(camera: PinholeCamera, x, y) -> Array:
    """Natural vignetting cos^4(theta) [1] at pixel coordinates (x, y) [px].

    The relative illumination of an ideal, aberration-free thin lens (or
    pinhole) imaging a uniform Lambertian scene: image irradiance falls as
    cos^4 of the off-axis angle theta (one cosine from the oblique aperture,
    one from the oblique image plane, two from the inverse square of the
    longer distance). Real lenses depart from it (mechanical vignetting, pupil
    aberrations); calibrate a flat field if that matters. Shape broadcast(x, y).shape.

    References:
        Slater, P. N., Remote Sensing: Optics and Optical Systems,
        Addison-Wesley (1980), the cosine-fourth law of image irradiance.
        Kingslake, R., Optical System Design, Academic Press (1983),
        relative illumination and the cos^4 law.
    """
    c = off_axis_cosine(camera, x, y)
    c2 = c * c
    return c2 * c2
