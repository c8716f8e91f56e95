"""Law checks on series captures: the inverse-square law and Lambert's cosine law.

What is measured, per pose, is rho E [W/m^2] (albedo times irradiance, i.e.
pi L_out) at one receiver point, the *target*: by default where the base
pose's light axis meets the receiver. Around it the receiver radiance
L = DN g / (k_c a t) of every usable value within a small radius (of every
frame of the pose) is fitted by a weighted quadratic surface in (s, t); its
constant term is the value at the target, free of the surface's curvature,
with its standard error from the sensor's noise model (a second pass
weights by the first pass's prediction, not the noisy values). Where the
light's size is known or fitted and the quadratic's bias on the exact
model's noise-free shape exceeds QUADRATIC_BIAS_SIGMA of its standard
error, the exact shape scaled by one fitted factor is used instead.

* **Inverse square** (a ``light_distance`` series with the base pose): the
  exact finite-source model, rho E = A E_1(d; k) with E_1 the renderer's
  irradiance per unit radiance of the light (its size k times the known or
  nominal size, fitted when capture.json marks it unknown), is fitted by
  least squares; the deviation from the point-source law
  delta(d) = 1 - E d^2 / (I cos theta_x cos theta_y) follows from it, and
  the distance beyond which delta < 1 % (compare the five-times rule: for a
  disk delta = (R/d)^2 / (1 + (R/d)^2), below 1 % beyond d = R sqrt(99),
  i.e. 4.97 diameters). On the *far-field* poses, those whose predicted
  delta is below FAR_FIELD_SIGMA of their own standard error, rho E = c d^-n
  is fitted (log-linear weighted least squares): n should be 2. Every pose
  is compared with the inverse square law scaled on the far field; a pull
  beyond 3 standard errors is a detected deviation, which the finite-source
  model should predict.
* **Cosine** (each ``receiver_tilt`` or ``light_tilt`` series with the base
  pose): rho E = E_0 cos^m(theta) is fitted (theta the angle of incidence at
  the target, or of emission at the light), and compared with the same fit
  of the exact model (m_physics: 1 for a tilted receiver while the whole
  light stays above its horizon, the light vector's cosine law; below 1 for
  a tilted light in the near field). The light's size comes from
  capture.json, the distance series, or, for a light tilt with neither, the
  tilt series itself (:func:`tilt_size_fit`): then the pull is the
  likelihood-ratio pull of a Lambertian emitter against one with a free
  cosine exponent mu, and the check is *inconclusive* where the data depart
  from the point-source law (|m - 1| > 3 sigma_m) but the size is not
  determined independently of mu (3 sigma(m_physics) > |m - 1|).

A violation is flagged when data and physics disagree by more than
VIOLATION_SIGMA standard errors: n against 2, m against m_physics, or the
chi^2 of the exact model's fit beyond its 3-sigma quantile (e.g. a
non-Lambertian receiver or uncorrected vignetting).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
import scipy.stats

import render
from fit import model
from fit.camera_units import CAMERA_IRRADIANCE_UNIT
from fit.capture_file import Capture, CaptureError, receiver_coordinates
from fit.fitter import scenes_from_capture
from render.raytrace import visible
from render.scene import DiskLight, PointLight, PolygonLight, RectLight

FORMAT_VERSION = 1
KIND = "shadowfit.laws"
DEVIATION_LIMIT = 0.01  # [1]: the inverse-square law "holds" where the finite source deviates less than this
FIVE_TIMES_RULE = 5.0  # [1]: the rule of thumb, distance = 5 x the light's largest dimension
FAR_FIELD_SIGMA = 0.5  # [standard errors]: far field = finite-source deviation below this fraction of the error
VIOLATION_SIGMA = 3.0  # [standard errors]
VIOLATION_P = 2.0 * scipy.stats.norm.sf(VIOLATION_SIGMA)  # two-sided 3-sigma tail, 0.0027
REGION_FRACTION = 0.1  # [1]: default region radius over the light's distance to the target
PATCH_MARGIN = 0.9  # [1]: the region stays within this fraction of the distance to a patch border
MIN_REGION_VALUES = 12  # a quadratic surface has 6 coefficients
SHAPE_CHUNK = 64  # receiver points per call of the exact shape's renderer
QUADRATIC_BIAS_SIGMA = 0.1  # [standard errors]: a larger bias of the quadratic on the exact shape: use the shape
SIZE_RESOLVED_LIMIT = 0.3  # [1]: a fitted size with a larger relative error is unresolved (point limit)
SIZE_RANGE = (1e-3, 10.0)  # [1]: bounds of a tilt series' size fit, the light's largest dimension over its distance
SIZE_GRID = 25  # log-spaced start points of a tilt series' size fit over SIZE_RANGE
DERIVATIVE_STEP = 1e-4  # [1]: central-difference step in the log of the size factor
CURVE_POINTS = 200
SERIES_KINDS = ("light_distance", "light_tilt", "receiver_tilt")


class LawsError(CaptureError):
    """A capture the law checks cannot use; the message is one line."""


@dataclasses.dataclass(frozen=True)
class PoseValue:
    """rho E at the target in one pose.

    Attributes:
        pose: index into capture.json's poses.
        series: "base" or the series kind.
        series_value: the series value (offset [m] or angle [deg]), None for the base pose.
        value: rho E [W/m^2].
        standard_error: its standard error [W/m^2].
        values: usable values fitted around the target.
        reduced_chi2: of the fitted surface (about 1 where it describes the data).
        method: "quadratic" (the local quadratic surface's constant term) or "exact_shape" (the exact
            model's shape over the region scaled by one fitted factor).
        quadratic_bias: the quadratic's bias on the exact model's noise-free shape, in standard
            errors (None where the exact shape was not available: the size unknown).
    """

    pose: int
    series: str
    series_value: float | None
    value: float
    standard_error: float
    values: int
    reduced_chi2: float
    method: str = "quadratic"
    quadratic_bias: float | None = None


# --- the value at the target --------------------------------------------------------------------


def target_st(scene) -> np.ndarray:
    """Receiver (s, t) [m] where the light's axis (its centre along its normal; a point light: the
    receiver's normal) meets the receiver plane."""
    receiver = scene.receiver
    origin, normal = np.asarray(receiver.origin, np.float64), np.asarray(receiver.normal, np.float64)
    center = np.asarray(model.light_center(scene.light), np.float64)
    axis = light_axis(scene)
    along = np.dot(axis, normal)
    if abs(along) < 1e-9:
        raise LawsError("the light's axis is parallel to the receiver: give the target point (--target S,T)")
    foot = center + (np.dot(origin - center, normal) / along) * axis
    u = np.asarray(receiver.u_axis, np.float64)
    return np.array([np.dot(foot - origin, u), np.dot(foot - origin, np.cross(normal, u))])


def light_axis(scene) -> np.ndarray:
    """The light's emitting unit normal (a point light: the receiver's normal reversed)."""
    light = scene.light
    if isinstance(light, (RectLight, DiskLight)):
        return np.asarray(light.normal, np.float64)
    if isinstance(light, PolygonLight):
        v = np.asarray(light.vertices, np.float64)
        normal = np.cross(v, np.roll(v, -1, axis=0)).sum(axis=0)
        return normal / np.linalg.norm(normal)
    return -np.asarray(scene.receiver.normal, np.float64)


def region_radius(scene, st) -> float:
    """A default radius [m] around ``st``: REGION_FRACTION of the light's distance, kept inside the
    albedo region (patch or background) that holds ``st``."""
    distance = float(np.linalg.norm(np.asarray(model.light_center(scene.light)) - world_point(scene, st)))
    radius = REGION_FRACTION * distance
    receiver = scene.receiver
    for center, size in zip(np.asarray(receiver.patch_centers).reshape(-1, 2),
                            np.asarray(receiver.patch_sizes).reshape(-1, 2)):
        offset = np.abs(np.asarray(st) - center) - 0.5 * size  # < 0 on both axes: inside
        border = -offset.max() if np.all(offset < 0) else float(np.linalg.norm(np.maximum(offset, 0.0)))
        radius = min(radius, PATCH_MARGIN * border)
    return radius


def albedo_at(scene, st) -> float:
    """The receiver's albedo at ``st`` (the last patch holding it, else the background)."""
    receiver = scene.receiver
    albedo = float(receiver.albedo)
    for center, size, patch_albedo in zip(np.asarray(receiver.patch_centers).reshape(-1, 2),
                                          np.asarray(receiver.patch_sizes).reshape(-1, 2),
                                          np.asarray(receiver.patch_albedos).reshape(-1)):
        if np.all(np.abs(np.asarray(st) - center) < 0.5 * size):
            albedo = float(patch_albedo)
    return albedo


def world_point(scene, st) -> np.ndarray:
    """The world point [m] of receiver coordinates ``st`` (..., 2), shape (..., 3)."""
    receiver = scene.receiver
    origin, normal = np.asarray(receiver.origin, np.float64), np.asarray(receiver.normal, np.float64)
    u = np.asarray(receiver.u_axis, np.float64)
    st = np.asarray(st, np.float64)
    return origin + st[..., :1] * u + st[..., 1:] * np.cross(normal, u)


def quadratic_design(offset) -> np.ndarray:
    """The quadratic surface's design matrix, (N, 6): 1, ds, dt, ds^2, ds dt, dt^2 of ``offset`` (N, 2)
    [1] (receiver offsets from the target over the region's radius); its value at the target is the
    first coefficient."""
    ds, dt = offset[:, 0], offset[:, 1]
    return np.stack([np.ones_like(ds), ds, dt, ds * ds, ds * dt, dt * dt], axis=1)


QUADRATIC_TARGET = np.eye(6)[0]  # the quadratic's value at the target (offset 0)


def region_fit(design, target_row, radiance, sigma_of) -> tuple[float, float, float, np.ndarray]:
    """Weighted least squares radiance = design @ c in two passes, the second weighted by the first
    pass's prediction (not the noisy values: no Neyman bias).

    Args:
        design: (N, P) the model's columns at the values.
        target_row: (P,) the model's row at the target: the value there is target_row @ c.
        radiance: (N,) measured radiance L [W/(m^2 sr)].
        sigma_of: maps a predicted (or measured) radiance (N,) to its standard deviation (N,).

    Returns:
        (L at the target, its standard error, chi^2, the final pass's sigma (N,)).
    """
    sigma = sigma_of(radiance)
    for _ in range(2):
        weighted = design / sigma[:, None]
        coefficients, *_ = np.linalg.lstsq(weighted, radiance / sigma, rcond=None)
        prediction = design @ coefficients
        final_sigma, sigma = sigma, sigma_of(prediction)
    covariance = np.linalg.inv(weighted.T @ weighted)
    chi2 = float(np.sum(((radiance - prediction) / final_sigma) ** 2))
    return (float(target_row @ coefficients), float(np.sqrt(target_row @ covariance @ target_row)), chi2,
            final_sigma)


def quadratic_bias(offset, shape, shape_target, sigma) -> float:
    """The relative bias [1] of the quadratic surface's value at the target on the noise-free
    ``shape`` (N,) (the exact model at the values, ``shape_target`` at the target), weighted by
    ``sigma`` (N,) as the measurement is."""
    design = quadratic_design(offset) / sigma[:, None]
    coefficients, *_ = np.linalg.lstsq(design, shape / sigma, rcond=None)
    return float(coefficients[0] / shape_target - 1.0)


@dataclasses.dataclass(frozen=True)
class Region:
    """The usable values of one pose within the region around the target.

    Attributes:
        offset: (N, 2) [1] receiver offsets from the target over the region's radius.
        st: (N, 2) [m] receiver coordinates.
        signal: (N,) black-subtracted signal [DN].
        scale: (N,) radiance per DN [W/(m^2 sr DN)]: g / (k_c a t).
        sensor: the capture's sensor (its noise model).
        pixels_per_value: pixels binned into each value.
    """

    offset: np.ndarray
    st: np.ndarray
    signal: np.ndarray
    scale: np.ndarray
    sensor: object
    pixels_per_value: int

    def sigma_of(self, radiance):
        """The standard deviation [W/(m^2 sr)] of values whose mean radiance is ``radiance`` (N,)."""
        return model.noise_sigma(radiance / self.scale, self.sensor, self.pixels_per_value) * self.scale


def region_values(capture: Capture, pose: int, st, target, radius: float, seen) -> Region:
    """The usable values of every frame of ``pose`` whose receiver point lies within ``radius`` [m] of
    ``target`` (s, t) [m]; ``st``: (ny, nx, 2) [m] every value's receiver point (NaN where none),
    ``seen``: (ny, nx) bool, values whose view of the receiver is clear."""
    offset = (st - np.asarray(target)) / radius
    near = seen & np.all(np.isfinite(offset), axis=-1) & (np.sum(offset**2, axis=-1) <= 1.0)
    gain = float(capture.sensor.gain)
    offsets, points, signal, scale = [], [], [], []
    for f in np.flatnonzero(capture.pose == pose):
        keep = near & capture.usable[f]
        offsets.append(offset[keep])
        points.append(st[keep])
        signal.append(capture.signal[f][keep])
        scale.append(gain / (capture.response[keep] * capture.exposure_s[f]))  # radiance per DN
    region = Region(np.concatenate(offsets), np.concatenate(points), np.concatenate(signal), np.concatenate(scale),
                    capture.sensor, capture.pixels_per_value)
    if len(region.signal) < MIN_REGION_VALUES:
        raise LawsError(f"pose {pose}: {len(region.signal)} usable values within {radius:.3g} m of the target "
                        f"(s, t) = ({target[0]:.3g}, {target[1]:.3g}) m; {MIN_REGION_VALUES} needed")
    return region


def local_value(region: Region, radiance, target, shape=None,
                method: str | None = None) -> tuple[float, float, float, str, float | None]:
    """The receiver radiance at ``target`` from the region's values ``radiance`` (N,) [W/(m^2 sr)]:
    (L [W/(m^2 sr)], standard error, reduced chi^2, method, the quadratic's predicted bias [standard
    errors] or None).

    The quadratic surface is used unless the exact model's shape is given and the quadratic's bias on
    it exceeds QUADRATIC_BIAS_SIGMA of its standard error: then the exact shape, scaled by one fitted
    factor (method "exact_shape").

    Args:
        region: from :func:`region_values`.
        radiance: the values' radiance (the measured one, or any other of the same points).
        target: (s, t) [m] of the target.
        shape: None, or a function mapping receiver (s, t) [m] (N, 2) to the exact model's irradiance
            there (N,) (any unit: only its shape matters), e.g. :func:`exact_shape`.
        method: "quadratic" or "exact_shape" to force one (the latter needs ``shape``); None: the rule.
    """
    design = quadratic_design(region.offset)
    value, error, chi2, sigma = region_fit(design, QUADRATIC_TARGET, radiance, region.sigma_of)
    chosen, bias_sigma, dof = "quadratic", None, len(radiance) - design.shape[1]
    if shape is not None:
        exact = np.asarray(shape(np.concatenate([np.asarray(target, np.float64)[None], region.st])), np.float64)
        exact_target, exact = exact[0], exact[1:]
        bias_sigma = quadratic_bias(region.offset, exact, exact_target, sigma) * value / error
        if method == "exact_shape" or (method is None and abs(bias_sigma) > QUADRATIC_BIAS_SIGMA):
            chosen, dof = "exact_shape", len(radiance) - 1
            value, error, chi2, _ = region_fit(exact[:, None], np.array([exact_target]), radiance, region.sigma_of)
    return value, error, chi2 / max(dof, 1), chosen, bias_sigma


def pose_value(capture: Capture, pose: int, st, target, radius: float, seen,
               shape=None) -> tuple[float, float, int, float, str, float | None]:
    """rho E at ``target`` from the frames of ``pose`` (see :func:`region_values` and
    :func:`local_value`): (rho E [W/m^2], standard error [W/m^2], values used, reduced chi^2, method,
    the quadratic's predicted bias [standard errors] or None)."""
    region = region_values(capture, pose, st, target, radius, seen)
    value, error, reduced, method, bias = local_value(region, region.signal * region.scale, target, shape)
    return math.pi * value, math.pi * error, len(region.signal), reduced, method, bias


def measure(capture: Capture, target=None, radius_m: float | None = None,
            scenes=None, factor: float | None = None) -> tuple[list[PoseValue], dict]:
    """rho E at the target in every pose of the capture (``scenes``: each pose's scene, default
    :func:`fit.fitter.scenes_from_capture`; ``factor``: the light's size factor for the exact
    model's shape (see :func:`pose_value`), None: the quadratic surface only).

    Returns:
        (values, target): one :class:`PoseValue` per pose, and the target's
        description {"receiver_st_m", "radius_m", "albedo"} (albedo None
        where capture.json leaves it unknown).
    """
    scenes = scenes_from_capture(capture) if scenes is None else scenes
    base = scenes[0]
    st0 = target_st(base) if target is None else np.asarray(target, np.float64)
    radius = region_radius(base, st0) if radius_m is None else float(radius_m)
    if not radius > 0:
        raise LawsError(f"the target region's radius must be > 0 m, got {radius:.3g} m (the target lies on a "
                        f"patch border: give --target S,T inside a patch or the background)")
    coordinates = receiver_coordinates(capture, scenes)
    values = []
    for p, (scene, document) in enumerate(zip(scenes, capture.document["poses"])):
        seen = _clear_view(capture, scene, coordinates[p])
        shape = None if factor is None else exact_shape(scene, factor)
        value, error, count, reduced, method, bias = pose_value(capture, p, coordinates[p], st0, radius, seen, shape)
        values.append(PoseValue(p, document.get("series", "base"), document.get("value"), value, error, count,
                                reduced, method, bias))
    unknown_albedo = "receiver.albedo" in capture.unknown and not _in_known_patch(capture, st0)
    albedo = None if unknown_albedo else albedo_at(base, st0)
    return values, {"receiver_st_m": st0.tolist(), "radius_m": radius, "albedo": albedo}


def exact_shape(scene, factor: float):
    """The function mapping receiver (s, t) [m] (N, 2) to E [W/m^2] per unit radiance of the light
    (size times ``factor``) there, occluders included (the exact model's shape over a region)."""
    unit = scaled_light(scene, factor)

    def shape(st):
        points = world_point(scene, st)
        padded = -(-len(points) // SHAPE_CHUNK) * SHAPE_CHUNK  # fixed-size chunks: one compilation
        points = np.concatenate([points, np.repeat(points[:1], padded - len(points), axis=0)])
        return np.concatenate([np.asarray(_irradiance_points(unit, jnp.asarray(chunk)))
                               for chunk in np.split(points, padded // SHAPE_CHUNK)])[:len(st)]

    return shape


@jax.jit
def _irradiance_points(scene, points):
    return render.irradiance(scene, points)


def _in_known_patch(capture, st) -> bool:
    patches = capture.poses[0]["receiver"].get("patches") or []
    return any(patch.get("albedo") is not None and np.all(np.abs(np.asarray(st) - patch["center"])
                                                          < 0.5 * np.asarray(patch["size"])) for patch in patches)


def _clear_view(capture: Capture, scene, st) -> np.ndarray:
    """Values whose line of sight to the receiver no occluder blocks (camera mapping; with the
    fiducial mapping the view is taken to be clear, as in the fit)."""
    finite = np.all(np.isfinite(st), axis=-1)
    if capture.pixel_mapping != "camera" or not scene.occluders:
        return finite
    points = world_point(scene, np.where(finite[..., None], st, 0.0).reshape(-1, 2))
    clear = np.asarray(_visible(tuple(scene.occluders), capture.camera.position, jnp.asarray(points)))
    return finite & clear.reshape(finite.shape)


@jax.jit
def _visible(occluders, origin, points):
    return visible(occluders, jnp.broadcast_to(origin, points.shape), points)


# --- the exact finite-source model --------------------------------------------------------------


def scaled_light(scene, factor: float):
    """The scene with its light's size times ``factor`` (rect size, disk radius, polygon about its
    centroid) and unit radiance (a point light: unit intensity)."""
    light = scene.light
    if isinstance(light, RectLight):
        light = dataclasses.replace(light, size=light.size * factor, radiance=jnp.ones_like(light.radiance))
    elif isinstance(light, DiskLight):
        light = dataclasses.replace(light, radius=light.radius * factor, radiance=jnp.ones_like(light.radiance))
    elif isinstance(light, PolygonLight):
        center = light.vertices.mean(axis=0)
        light = dataclasses.replace(light, vertices=center + factor * (light.vertices - center),
                                    radiance=jnp.ones_like(light.radiance))
    else:
        light = dataclasses.replace(light, intensity=jnp.ones_like(light.intensity))
    return dataclasses.replace(scene, light=light)


def light_area(scene) -> float:
    """The light's area [m^2] (a point light: 1, its intensity is the unit)."""
    light = scene.light
    if isinstance(light, RectLight):
        return float(np.prod(np.asarray(light.size)))
    if isinstance(light, DiskLight):
        return math.pi * float(light.radius) ** 2
    if isinstance(light, PolygonLight):
        v = np.asarray(light.vertices, np.float64)
        return 0.5 * float(np.linalg.norm(np.cross(v, np.roll(v, -1, axis=0)).sum(axis=0)))
    return 1.0


def largest_dimension(scene) -> float:
    """The light's largest dimension [m]: a rect's diagonal, a disk's diameter, a polygon's widest
    vertex pair; 0 for a point light."""
    light = scene.light
    if isinstance(light, RectLight):
        return float(np.linalg.norm(np.asarray(light.size)))
    if isinstance(light, DiskLight):
        return 2.0 * float(light.radius)
    if isinstance(light, PolygonLight):
        v = np.asarray(light.vertices, np.float64)
        return float(np.max(np.linalg.norm(v[:, None] - v[None], axis=-1)))
    return 0.0


def geometry(scene, point) -> tuple[float, float, float]:
    """(distance r [m], cos theta_x at the receiver, cos theta_y at the light) from the light's centre
    to ``point`` (a point light: cos theta_y = 1, it is isotropic)."""
    center = np.asarray(model.light_center(scene.light), np.float64)
    offset = center - point
    r = float(np.linalg.norm(offset))
    cos_x = float(np.dot(offset, np.asarray(scene.receiver.normal, np.float64)) / r)
    cos_y = 1.0 if isinstance(scene.light, PointLight) else float(np.dot(-offset, light_axis(scene)) / r)
    return r, cos_x, cos_y


def unit_irradiance(scene, point, factor: float) -> float:
    """E [W/m^2] at ``point`` per unit radiance of the light (size times ``factor``)."""
    points = jnp.broadcast_to(jnp.asarray(point), (SHAPE_CHUNK, 3))  # the exact shape's compilation
    return float(_irradiance_points(scaled_light(scene, factor), points)[0])


def point_limit(scene, point, factor: float) -> float:
    """The point-source law I cos theta_x cos theta_y / r^2 [W/m^2] per unit radiance (I = A)."""
    r, cos_x, cos_y = geometry(scene, point)
    return light_area(scaled_light(scene, factor)) * max(cos_x, 0.0) * max(cos_y, 0.0) / r**2


def deviation(scene, point, factor: float) -> float:
    """delta = 1 - E / (I cos theta_x cos theta_y / r^2): the finite source's departure from the
    point-source law at ``point`` (0 for a point light)."""
    if isinstance(scene.light, PointLight):
        return 0.0
    return 1.0 - unit_irradiance(scene, point, factor) / point_limit(scene, point, factor)


def unoccluded(scene):
    return dataclasses.replace(scene, occluders=())


def axis_scene(scene, point, distance: float):
    """The unoccluded scene with its light's centre ``distance`` [m] from ``point`` along the light's
    axis through ``point`` (facing it)."""
    center = np.asarray(point) - distance * light_axis(scene)
    light = scene.light
    dtype = jnp.asarray(model.light_center(light)).dtype
    if isinstance(light, (RectLight, DiskLight)):
        light = dataclasses.replace(light, center=jnp.asarray(center, dtype))
    elif isinstance(light, PolygonLight):
        vertices = np.asarray(light.vertices) - np.asarray(light.vertices).mean(axis=0) + center
        light = dataclasses.replace(light, vertices=jnp.asarray(vertices, dtype))
    else:
        light = dataclasses.replace(light, position=jnp.asarray(center, dtype))
    return unoccluded(dataclasses.replace(scene, light=light))


def distance_for_deviation(scene, point, factor: float, limit: float = DEVIATION_LIMIT) -> float | None:
    """The distance [m] along the light's axis beyond which the unoccluded finite source departs from
    the inverse-square law by less than ``limit`` (None for a point light)."""
    if isinstance(scene.light, PointLight):
        return None
    size = largest_dimension(scaled_light(scene, factor))

    def excess(log_distance):
        return deviation(axis_scene(scene, point, math.exp(log_distance)), point, factor) - limit

    low, high = math.log(1e-2 * size), math.log(1e4 * size)
    return math.exp(scipy.optimize.brentq(excess, low, high, xtol=1e-10))


# --- fits ---------------------------------------------------------------------------------------


def weighted_line(x, y, sigma) -> tuple[np.ndarray, np.ndarray, float]:
    """Weighted least squares y = a + b x: ((a, b), their covariance, chi^2)."""
    design = np.stack([np.ones_like(x), x], axis=1) / sigma[:, None]
    coefficients, *_ = np.linalg.lstsq(design, y / sigma, rcond=None)
    covariance = np.linalg.inv(design.T @ design)
    chi2 = float(np.sum(((y - coefficients[0] - coefficients[1] * x) / sigma) ** 2))
    return coefficients, covariance, chi2


def linear_scale(values, sigma, shape) -> float:
    """The weighted least-squares c of values = c shape."""
    w = 1.0 / sigma**2
    return float(np.sum(w * values * shape) / np.sum(w * shape * shape))


def finite_source_fit(scenes, points, values, sigma, fit_size: bool) -> dict:
    """Fit rho E = A E_1(factor) over poses: A (rho L) linearly, the size factor by least squares in its
    log (when ``fit_size``). Returns factor, its standard error, A, the model values and chi^2."""
    def model_values(factor):
        return np.array([unit_irradiance(s, x, factor) for s, x in zip(scenes, points)])

    def residuals(log_factor):
        shape = model_values(math.exp(log_factor[0]))
        return (values - linear_scale(values, sigma, shape) * shape) / sigma

    factor, factor_error = 1.0, 0.0
    if fit_size and not isinstance(scenes[0].light, PointLight):
        solution = scipy.optimize.least_squares(residuals, [0.0], x_scale=[0.1], diff_step=1e-4, xtol=1e-12,
                                                ftol=1e-12, gtol=1e-12)
        factor = math.exp(solution.x[0])
        jac = solution.jac  # profile Jacobian: the scale re-solved at each step
        factor_error = factor * math.sqrt(1.0 / max(float(jac[:, 0] @ jac[:, 0]), 1e-300))
    shape = model_values(factor)
    scale = linear_scale(values, sigma, shape)
    predicted = scale * shape
    return {"factor": factor, "factor_error": factor_error, "scale": scale, "predicted": predicted,
            "chi2": float(np.sum(((values - predicted) / sigma) ** 2))}


def _light_size_entry(scene, factor, factor_error) -> dict:
    light = scaled_light(scene, factor).light
    if isinstance(light, RectLight):
        size = np.asarray(light.size, np.float64)
        return {"shape": "rect", "size_m": size.tolist(), "size_standard_error_m": (size * factor_error / factor).tolist()}
    if isinstance(light, DiskLight):
        return {"shape": "disk", "radius_m": float(light.radius),
                "radius_standard_error_m": float(light.radius) * factor_error / factor}
    if isinstance(light, PolygonLight):
        return {"shape": "polygon", "scale": factor}
    return {"shape": "point"}


def inverse_square_check(scenes, points, poses, values, sigma, fit_size: bool) -> tuple[dict, float, float]:
    """The inverse-square check of a distance series (see the module docstring): its LAWS.json entry,
    and the fitted size factor with its standard error (for the cosine checks' exact model)."""
    source = finite_source_fit(scenes, points, values, sigma, fit_size)
    factor = source["factor"]
    resolved = not fit_size or source["factor_error"] <= SIZE_RESOLVED_LIMIT * factor
    base, target = scenes[0], points[0]
    distances = np.array([geometry(s, x)[0] for s, x in zip(scenes, points)])
    limit = np.array([point_limit(s, x, factor) for s, x in zip(scenes, points)])
    deviations = np.array([deviation(unoccluded(s), x, factor) for s, x in zip(scenes, points)])
    relative_error = sigma / values
    far = deviations < FAR_FIELD_SIGMA * relative_error
    power_law = None
    if len(np.unique(np.round(distances[far], 9))) >= 2:
        (a, b), covariance, chi2 = weighted_line(np.log(distances[far]), np.log(values[far]), relative_error[far])
        n, n_error = -b, float(np.sqrt(covariance[1, 1]))
        power_law = {"n": n, "standard_error": n_error, "pull": (n - 2.0) / n_error, "frames": int(far.sum()),
                     "chi2": chi2, "dof": int(far.sum()) - 2, "log_c": float(a)}
        inverse_square_scale = linear_scale(values[far], sigma[far], limit[far])
    else:
        inverse_square_scale = linear_scale(values, sigma, limit)
    pull_inverse_square = (values - inverse_square_scale * limit) / sigma
    pull_finite = (values - source["predicted"]) / sigma
    dof = len(values) - (2 if fit_size else 1)
    p_value = float(scipy.stats.chi2.sf(source["chi2"], max(dof, 1)))
    d_limit = distance_for_deviation(base, target, factor) if resolved else None
    dimension = largest_dimension(scaled_light(base, factor))
    problems = []
    if power_law is not None and abs(power_law["pull"]) > VIOLATION_SIGMA:
        problems.append(f"the far-field exponent n = {power_law['n']:.4f} +- {power_law['standard_error']:.2g} "
                        f"differs from 2 by {abs(power_law['pull']):.1f} standard errors")
    if dof > 0 and p_value < VIOLATION_P:
        worst = int(np.argmax(np.abs(pull_finite)))
        problems.append(f"the data depart from the exact finite-source model (chi^2 = {source['chi2']:.1f} for "
                        f"{dof} degrees of freedom; worst at {distances[worst]:.3g} m, "
                        f"{pull_finite[worst]:+.1f} standard errors)")
    detected = np.abs(pull_inverse_square) > VIOLATION_SIGMA
    if problems:
        verdict = "Inverse-square check FAILED: " + "; ".join(problems) + "."
    elif power_law is None:
        verdict = ("No pose lies in the far field (where the finite size is invisible at this precision): "
                   "n was not fitted; move the light farther than "
                   f"{d_limit:.3g} m." if d_limit else "No far-field poses: n was not fitted.")
    else:
        near = distances[detected]
        verdict = (f"The inverse-square law holds in the far field (n = {power_law['n']:.4f} +- "
                   f"{power_law['standard_error']:.2g}); "
                   + (f"the near-field deviation is detected at {', '.join(f'{d:.3g}' for d in sorted(near))} m, "
                      f"as the finite-source model predicts." if near.size else "no pose shows a deviation."))
    grid = np.geomspace(max(0.5 * distances.min(), 1e-6), 2.0 * distances.max(), CURVE_POINTS)
    curve_scene = [axis_scene(base, target, d) for d in grid]
    finite_curve = [source["scale"] * unit_irradiance(s, target, factor) for s in curve_scene]
    limit_curve = [source["scale"] * point_limit(s, target, factor) for s in curve_scene]
    points_out = []
    for k, p in enumerate(poses):
        points_out.append({"pose": p, "distance_m": float(distances[k]), "value": float(values[k]),
                           "standard_error": float(sigma[k]), "far_field": bool(far[k]),
                           "finite_source_deviation": float(deviations[k]),
                           "pull_inverse_square": float(pull_inverse_square[k]),
                           "pull_finite_source": float(pull_finite[k]), "deviation_detected": bool(detected[k])})
    curves = {"distance_m": grid.tolist(), "finite_source": finite_curve, "inverse_square": limit_curve}
    if power_law is not None:
        curves["power_law"] = np.exp(power_law["log_c"] - power_law["n"] * np.log(grid)).tolist()
    finite = {**_light_size_entry(base, factor, source["factor_error"]), "size_fitted": bool(fit_size),
              "size_resolved": bool(resolved), "rho_L_W_per_m2_sr": source["scale"],
              "intensity_times_albedo_W_per_sr": source["scale"] * light_area(scaled_light(base, factor)),
              "chi2": source["chi2"], "dof": dof, "p_value": p_value}
    check = {"points": points_out, "power_law": power_law, "finite_source": finite, "curves": curves,
             "distance_1_percent_m": d_limit, "largest_dimension_m": dimension,
             "five_times_rule_m": FIVE_TIMES_RULE * dimension if dimension > 0 else None,
             "violation": bool(problems), "verdict": verdict}
    return check, factor, source["factor_error"]


def tilt_size_fit(scenes, points, values, sigma, cosines) -> dict:
    """The light's size factor k from a light-tilt series itself (the base pose first), fitted twice in
    logs (weights the values' relative errors), k within SIZE_RANGE:

    * Lambertian: log rho E = a + log E_1(theta; k), a and k free;
    * free emitter: log rho E = a + log E_1(theta; k) + (mu - 1) log cos theta, a, k and the
      emitter's cosine exponent mu free (a Lambertian emitter: mu = 1).

    Returns:
        {"factor": k of the Lambertian fit, "chi2_lambertian", "factor_free", "chi2_free", "mu",
        "mu_error", "log_factor_error" (k's standard error in its log, the free fit's: the size's
        uncertainty when the emitter's law is not presumed), "correlation" (of log k and mu there)}.
    """
    log_values, relative_error = np.log(values), sigma / values
    log_cosines = np.log(cosines)
    distance = geometry(scenes[0], points[0])[0]
    dimension = largest_dimension(scenes[0])
    bounds = np.log(np.asarray(SIZE_RANGE) * distance / dimension)
    cache = {}

    def log_curve(log_factor):
        if log_factor not in cache:
            cache[log_factor] = np.log([unit_irradiance(s, x, math.exp(log_factor)) for s, x in zip(scenes, points)])
        return cache[log_factor]

    def chi2_lambertian(log_factor):
        residual = log_values - log_curve(log_factor)
        w = 1.0 / relative_error**2
        return float(np.sum(w * (residual - np.sum(w * residual) / np.sum(w)) ** 2))

    def chi2_free(log_factor):
        return weighted_line(log_cosines, log_values - log_curve(log_factor), relative_error)[2]

    grid = np.linspace(*bounds, SIZE_GRID)

    def minimum(chi2, start=None):
        """The global minimum of chi2 over the grid (``start`` None), or the local one reached by
        descending the grid from the point nearest ``start``; refined between its grid neighbours."""
        values_on_grid = np.array([chi2(g) for g in grid])
        if start is None:
            best = int(np.argmin(values_on_grid))
        else:
            best = int(np.argmin(np.abs(grid - start)))
            while True:
                neighbours = [k for k in (best - 1, best + 1) if 0 <= k < SIZE_GRID]
                step = min(neighbours, key=lambda k: values_on_grid[k])
                if values_on_grid[step] >= values_on_grid[best]:
                    break
                best = step
        low, high = grid[max(best - 1, 0)], grid[min(best + 1, SIZE_GRID - 1)]
        solution = scipy.optimize.minimize_scalar(chi2, bounds=(low, high), method="bounded",
                                                  options={"xatol": 1e-7})
        if solution.fun < values_on_grid[best]:
            return float(solution.x), float(solution.fun)
        return float(grid[best]), float(values_on_grid[best])

    log_factor, chi2_0 = minimum(chi2_lambertian)
    result = {"factor": math.exp(log_factor), "chi2_lambertian": chi2_0}
    if len(values) < 3:  # the free emitter fits any two poses exactly: nothing separates k from mu
        return {**result, "factor_free": None, "chi2_free": 0.0, "mu": None, "mu_error": math.inf,
                "log_factor_error": math.inf, "correlation": None}
    log_free, chi2_1 = minimum(chi2_free, start=log_factor)  # the Lambertian fit's basin
    (_, slope), _, _ = weighted_line(log_cosines, log_values - log_curve(log_free), relative_error)
    derivative = (log_curve(log_free + DERIVATIVE_STEP) - log_curve(log_free - DERIVATIVE_STEP)) / (2 * DERIVATIVE_STEP)
    jacobian = np.stack([np.ones_like(log_values), log_cosines, derivative], axis=1) / relative_error[:, None]
    try:
        covariance = np.linalg.inv(jacobian.T @ jacobian)
    except np.linalg.LinAlgError:  # an exact size-exponent degeneracy
        covariance = np.full((3, 3), np.inf)
    mu_error, log_factor_error = float(np.sqrt(covariance[1, 1])), float(np.sqrt(covariance[2, 2]))
    correlation = (float(covariance[1, 2] / (mu_error * log_factor_error))
                   if np.isfinite(mu_error * log_factor_error) else None)
    return {**result, "factor_free": math.exp(log_free), "chi2_free": min(chi2_1, chi2_0), "mu": float(1.0 + slope),
            "mu_error": mu_error, "log_factor_error": log_factor_error, "correlation": correlation}


def cosine_check(kind: str, scenes, points, poses, values, sigma, factor: float | None,
                 factor_error: float = 0.0, size_source: str | None = None) -> dict:
    """The cosine-law check of one tilt series (``kind`` "receiver_tilt" or "light_tilt") with the base
    pose first (see docs/laws.md).

    Args:
        factor: the light's size factor for the exact model; None: the size is unknown: a light tilt
            fits it from the series itself (:func:`tilt_size_fit`, size_source "tilt_series"), a
            receiver tilt takes the point-source limit (its m_physics is 1 whatever the size).
        factor_error: the factor's standard error (propagated into m_physics).
        size_source: where ``factor`` comes from, "capture" or "distance_series" (written to
            LAWS.json); default "capture" with a factor.
    """
    which = 1 if kind == "receiver_tilt" else 2
    cosines = np.array([geometry(s, x)[which] for s, x in zip(scenes, points)])
    if np.any(cosines <= 0):
        raise LawsError(f"{kind}: the light is behind the receiver or faces away at some pose: no cosine law")
    angles = np.degrees(np.arccos(np.clip(cosines, -1.0, 1.0)))
    if len(np.unique(np.round(angles, 6))) < 2:
        raise LawsError(f"{kind}: every pose has the same angle {angles[0]:.3g} deg: no cosine law to fit")
    relative_error = sigma / values
    (a, m), covariance, chi2 = weighted_line(np.log(cosines), np.log(values), relative_error)
    m_error = float(np.sqrt(covariance[1, 1]))
    def exact_values(k):
        return np.array([unit_irradiance(s, x, k) if k is not None else point_limit(s, x, 1.0)
                         for s, x in zip(scenes, points)])

    def physics_exponent(curve):
        return float(weighted_line(np.log(cosines), np.log(curve), relative_error)[0][1])

    tilt_fit = None
    if factor is None and kind == "light_tilt":
        size_source = "tilt_series"
        tilt_fit = tilt_size_fit(scenes, points, values, sigma, cosines)
        factor = tilt_fit["factor"]
    elif factor is None:
        size_source = "none"
    else:
        size_source = size_source or "capture"
    exact = exact_values(factor)
    m_physics = physics_exponent(exact)
    m_physics_error = 0.0  # from the size's uncertainty (the near-field exact curve depends on it)
    if tilt_fit is not None:
        slope = (physics_exponent(exact_values(factor * math.exp(DERIVATIVE_STEP)))
                 - physics_exponent(exact_values(factor * math.exp(-DERIVATIVE_STEP)))) / (2 * DERIVATIVE_STEP)
        m_physics_error = abs(slope) * tilt_fit["log_factor_error"] if slope != 0 else 0.0
        factor_error = factor * tilt_fit["log_factor_error"]
    elif factor is not None and factor_error > 0:
        m_physics_error = abs(physics_exponent(exact_values(factor + factor_error)) - m_physics)
    physics_scale = linear_scale(values, sigma, exact)
    lambert_scale = linear_scale(values, sigma, cosines)
    pull_physics = (values - physics_scale * exact) / sigma
    pull_lambert = (values - lambert_scale * cosines) / sigma
    physics_chi2 = float(np.sum(pull_physics**2))
    dof = len(values) - (2 if tilt_fit is not None else 1)
    p_value = float(scipy.stats.chi2.sf(physics_chi2, max(dof, 1)))
    if tilt_fit is not None:  # m and m_physics come from the same data: the likelihood-ratio pull of mu = 1
        direction = math.copysign(1.0, (tilt_fit["mu"] if tilt_fit["mu"] is not None else m) - 1.0)
        pull = direction * math.sqrt(max(tilt_fit["chi2_lambertian"] - tilt_fit["chi2_free"], 0.0))
    else:
        pull = (m - m_physics) / math.hypot(m_error, m_physics_error)
    problems = []
    if abs(pull) > VIOLATION_SIGMA:
        problems.append(f"the exponent m = {m:.4f} +- {m_error:.2g} differs from the physics' "
                        f"{m_physics:.4f} +- {m_physics_error:.2g} by {abs(pull):.1f} standard errors"
                        + (" (no Lambertian light of any size explains it)" if tilt_fit is not None else ""))
    if dof > 0 and p_value < VIOLATION_P:
        problems.append(f"the data depart from the exact model (chi^2 = {physics_chi2:.1f} for {dof} degrees "
                        f"of freedom)")
    departure = abs(m - 1.0)
    inconclusive = (not problems and tilt_fit is not None and departure > VIOLATION_SIGMA * m_error
                    and m_physics_error * VIOLATION_SIGMA > departure)
    what = "receiver (angle of incidence)" if kind == "receiver_tilt" else "light (angle of emission)"
    size = _size_text(scenes[0], factor, factor_error)
    if problems:
        outcome = "violation"
        hint = (" (a non-Lambertian receiver, or uncorrected vignetting?)" if kind == "receiver_tilt"
                else " (a non-Lambertian emitter?)")
        verdict = f"Cosine law FAILED for the tilted {what}: " + "; ".join(problems) + hint + "."
    elif inconclusive:
        outcome = "inconclusive"
        verdict = (f"Cosine law inconclusive for the tilted {what}: m = {m:.4f} +- {m_error:.2g} departs from "
                   f"the point-source 1 by {departure / m_error:.1f} standard errors, as a Lambertian light of "
                   f"the size fitted to this series ({size}: physics {m_physics:.4f} +- {m_physics_error:.2g}) "
                   f"would, but the series cannot tell that near-field effect from a non-Lambertian emitter "
                   f"(the size's uncertainty, with the emitter's exponent free, spans more than a third of "
                   f"|m - 1|): give the light's size in capture.json or add a light_distance series.")
    else:
        outcome = "pass"
        verdict = (f"Lambert's cosine law holds for the tilted {what}: m = {m:.4f} +- {m_error:.2g} "
                   f"(physics {m_physics:.4f} +- {m_physics_error:.2g}"
                   + (f", light size {size} fitted to this series" if tilt_fit is not None else "") + ").")
    grid = np.linspace(0.0, float(angles.max()) * 1.05, CURVE_POINTS)
    e0 = math.exp(a)
    order = np.argsort(angles)
    points_out = [{"pose": p, "angle_deg": float(angles[k]), "value": float(values[k]),
                   "standard_error": float(sigma[k]), "physics": float(physics_scale * exact[k]),
                   "deviation_from_lambert": float(values[k] / (lambert_scale * cosines[k]) - 1.0),
                   "pull_lambert": float(pull_lambert[k]), "pull_physics": float(pull_physics[k])}
                  for k, p in enumerate(poses)]
    emitter = None
    if tilt_fit is not None:
        emitter = {"mu": tilt_fit["mu"], "standard_error": tilt_fit["mu_error"],
                   "size_correlation": tilt_fit["correlation"], "chi2_lambertian": tilt_fit["chi2_lambertian"],
                   "chi2_free": tilt_fit["chi2_free"]}
    return {"series": kind, "points": points_out, "m": float(m), "standard_error": m_error,
            "m_physics": float(m_physics), "m_physics_standard_error": m_physics_error, "pull": float(pull), "chi2": chi2, "physics_chi2": physics_chi2,
            "dof": dof, "p_value": p_value,
            "curves": {"angle_deg": grid.tolist(), "lambert": (lambert_scale * np.cos(np.radians(grid))).tolist(),
                       "cosine_power": (e0 * np.cos(np.radians(grid)) ** m).tolist(),
                       "physics_angle_deg": angles[order].tolist(),
                       "physics": (physics_scale * exact[order]).tolist()},
            "size_source": size_source,
            "light_size": None if factor is None else _light_size_entry(scenes[0], factor, factor_error),
            "emitter_exponent": emitter,
            "violation": bool(problems), "outcome": outcome, "verdict": verdict}


def _size_text(scene, factor, factor_error) -> str:
    if factor is None:
        return "unknown"
    entry = _light_size_entry(scene, factor, factor_error)
    if entry["shape"] == "rect":
        return "{:.3g} x {:.3g} m +- {:.2g}".format(*entry["size_m"], entry["size_standard_error_m"][0])
    if entry["shape"] == "disk":
        return f"radius {entry['radius_m']:.3g} +- {entry['radius_standard_error_m']:.2g} m"
    return f"scale {factor:.3g} +- {factor_error:.2g}"


def check_laws(capture: Capture, target=None, radius_m: float | None = None, progress=None) -> dict:
    """The law checks of a capture with series poses: the LAWS.json document (docs/laws.md) without
    its provenance.

    Raises:
        LawsError: no series in the capture, or a target region without enough usable values.
    """
    say = progress or (lambda message: None)
    kinds = [p.get("series", "base") for p in capture.document["poses"]]
    present = [k for k in SERIES_KINDS if k in kinds]
    if not present:
        raise LawsError(f"{capture.directory}: no light_distance, light_tilt or receiver_tilt series in "
                        f"capture.json's poses: nothing to check")
    say(f"measuring rho E at the target in {len(kinds)} poses")
    scenes = scenes_from_capture(capture)
    fit_size = any(name in capture.unknown for name in ("light.size", "light.radius"))
    values, target_entry = measure(capture, target, radius_m, scenes, factor=None if fit_size else 1.0)
    st = np.asarray(target_entry["receiver_st_m"])
    points = [world_point(s, st) for s in scenes]

    def series(kind):
        index = [0] + [p for p, k in enumerate(kinds) if k == kind]
        return (index, [scenes[p] for p in index], [points[p] for p in index],
                np.array([values[p].value for p in index]), np.array([values[p].standard_error for p in index]))

    if fit_size:  # the size from the quadratic's values, then every value again with the exact shape
        shape_factor = _shape_factor(present, series)
        if shape_factor is not None:
            say("measuring rho E again with the exact model's shape at the fitted size")
            values, _ = measure(capture, st, target_entry["radius_m"], scenes, factor=shape_factor)

    document = {"format_version": FORMAT_VERSION, "kind": KIND, "capture": str(capture.directory),
                "quantity": "rho_E", "unit": "W/m^2" if capture.camera_units is None else CAMERA_IRRADIANCE_UNIT,
                "target": target_entry,
                "poses": [dataclasses.asdict(v) for v in values], "inverse_square": None, "cosine": []}
    factor, factor_error, size_source = (None if fit_size else 1.0), 0.0, "capture"
    if "light_distance" in present:
        say("inverse-square check: fitting the exact finite-source model")
        index, s, x, v, e = series("light_distance")
        check, fitted, fitted_error = inverse_square_check(s, x, index, v, e, fit_size)
        check["outcome"] = "violation" if check["violation"] else "pass"
        document["inverse_square"] = check
        if fit_size and check["finite_source"]["size_resolved"]:
            factor, factor_error, size_source = fitted, fitted_error, "distance_series"
    for kind in ("receiver_tilt", "light_tilt"):
        if kind in present:
            say(f"cosine check: {kind}")
            index, s, x, v, e = series(kind)
            document["cosine"].append(cosine_check(kind, s, x, index, v, e, factor, factor_error, size_source))
    checks = ([document["inverse_square"]] if document["inverse_square"] else []) + document["cosine"]
    document["violations"] = [c["verdict"] for c in checks if c["violation"]]
    document["inconclusive"] = [c["verdict"] for c in checks if c["outcome"] == "inconclusive"]
    return document


def _shape_factor(present, series) -> float | None:
    """The light's size factor for the exact shape when capture.json leaves the size unknown: from the
    distance series (when it resolves the size), else from a light-tilt series (Lambertian fit);
    None without either."""
    if "light_distance" in present:
        _, s, x, v, e = series("light_distance")
        source = finite_source_fit(s, x, v, e, fit_size=True)
        if source["factor_error"] <= SIZE_RESOLVED_LIMIT * source["factor"]:
            return source["factor"]
    if "light_tilt" in present:
        _, s, x, v, e = series("light_tilt")
        cosines = np.array([geometry(scene, point)[2] for scene, point in zip(s, x)])
        if np.all(cosines > 0):
            return tilt_size_fit(s, x, v, e, cosines)["factor"]
    return None
