"""The fitted model: free parameters by name, packed into one vector, through the measurement model.

Parameters (chosen by name, e.g. ``("radiance", "size", "albedo")``):

========== ============================== ========= =========== =========
name       scene field                    unit      transform   size
========== ============================== ========= =========== =========
radiance   light.radiance L               W/(m^2 sr) log        1
size       light.size (rect) [w, h]       m         log         2
radius     light.radius (disk) R          m         log         1
intensity  I = L A of the point model     W/sr      log         1
albedo     receiver.albedo rho            1         logit       1
position   light centre c                 m         none        3
========== ============================== ========= =========== =========

Positive quantities are fitted as logarithms and the albedo as a logit, so
the solver works on an unbounded vector and every step keeps the scene
physical. ``position`` moves the light in every pose by the same offset
(series poses keep their known offsets from the base pose).

The point model (``intensity`` free, no ``size``) is the area light's limit
of vanishing size: the same shape scaled to ``POINT_SIZE_RATIO`` of its
distance to the receiver, with radiance I / A, so that its intensity keeps
the area light's cos(theta_y) emission (a one-sided Lambertian point), which
an isotropic point light would not.

The predicted signal of a value (a pixel, or a binned block) is
response * L * t / gain [DN]: its k_c a (summed over a block) times the
radiance L it sees (:func:`seen_radiance`) times the exposure time.

The residuals are whitened: (measured - predicted) / sigma per value and
frame, sigma^2 the sensor model's variance (the fitter's weights), so that a
tolerance means the same in float32 and float64 and chi^2 = sum r^2.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from render.irradiance import radiance
from render import psf
from render.measurement import FOOTPRINT_ORDER, footprint_radiance, pixel_radiance
from render.scene import DiskLight, PolygonLight, RectLight, Scene
from render.sensor import QUANTISATION_VARIANCE

TRANSFORMS = {"radiance": "log", "size": "log", "radius": "log", "intensity": "log", "albedo": "logit",
              "position": "none"}
UNITS = {"radiance": "W/(m^2 sr)", "size": "m", "radius": "m", "intensity": "W/sr", "albedo": "1",
         "position": "m"}
RENDER_CHUNK = 32768  # values rendered per step of the model (bounds the renderer's memory, not its speed)
POINT_SIZE_RATIO = 1e-3  # [1]: the point model's light size over its distance to the receiver centre


@dataclasses.dataclass(frozen=True)
class ParameterLayout:
    """Where each free parameter sits in the packed vector theta.

    Attributes:
        names: free parameter names, in order.
        slices: name -> slice into theta.
        point: True for the point model (intensity instead of radiance and size).
    """

    names: tuple[str, ...]
    slices: dict
    point: bool = False

    @property
    def size(self) -> int:
        return max((s.stop for s in self.slices.values()), default=0)

    def labels(self) -> list[str]:
        """One label per entry of theta: 'radiance', 'size[0]', 'position[2]', ..."""
        out = []
        for name in self.names:
            width = self.slices[name].stop - self.slices[name].start
            out += [name] if width == 1 else [f"{name}[{k}]" for k in range(width)]
        return out


def parameter_width(name: str, scene: Scene) -> int:
    """Entries a parameter takes for this scene's light."""
    if name == "size":
        if not isinstance(scene.light, RectLight):
            raise ValueError(f"--free size needs a rect light; this scene's light is a "
                             f"{type(scene.light).__name__} (use radius for a disk)")
        return 2
    if name == "radius" and not isinstance(scene.light, DiskLight):
        raise ValueError(f"--free radius needs a disk light; this scene's light is a {type(scene.light).__name__}")
    if name == "position":
        if isinstance(scene.light, PolygonLight):
            raise ValueError("--free position is not supported for polygon lights")
        return 3
    if name not in TRANSFORMS:
        raise ValueError(f"unknown free parameter {name!r}; known: {', '.join(TRANSFORMS)}")
    return 1


def layout_for(names: Sequence[str], scene: Scene) -> ParameterLayout:
    """The packed layout of the named parameters for a scene."""
    names = tuple(dict.fromkeys(names))
    point = "intensity" in names
    if point and ({"radiance", "size", "radius"} & set(names)):
        raise ValueError("intensity (the point model) excludes radiance, size and radius")
    slices, start = {}, 0
    for name in names:
        width = parameter_width(name, scene)
        slices[name] = slice(start, start + width)
        start += width
    return ParameterLayout(names=names, slices=slices, point=point)


def to_theta(name: str, value) -> np.ndarray:
    """A natural value to its fitted coordinate (log, logit or itself)."""
    value = np.asarray(value, np.float64)
    kind = TRANSFORMS[name]
    if kind == "log":
        return np.log(value)
    if kind == "logit":
        return np.log(value) - np.log1p(-value)
    return value


def from_theta(name: str, theta):
    """The inverse of :func:`to_theta` (works on JAX arrays)."""
    kind = TRANSFORMS[name]
    if kind == "log":
        return jnp.exp(theta)
    if kind == "logit":
        return jax.nn.sigmoid(theta)
    return theta


def natural_jacobian(name: str, theta) -> np.ndarray:
    """d(natural value)/d(theta), elementwise (for the delta method)."""
    theta = np.asarray(theta, np.float64)
    kind = TRANSFORMS[name]
    if kind == "log":
        return np.exp(theta)
    if kind == "logit":
        s = 1.0 / (1.0 + np.exp(-theta))
        return s * (1.0 - s)
    return np.ones_like(theta)


def light_center(light):
    if isinstance(light, PolygonLight):
        return jnp.mean(light.vertices, axis=0)
    return light.center


def light_area(light):
    if isinstance(light, RectLight):
        return light.size[0] * light.size[1]
    if isinstance(light, DiskLight):
        return jnp.pi * light.radius**2
    raise ValueError(f"no area for {type(light).__name__}")


def point_scene(scene: Scene, intensity) -> Scene:
    """The point model of an area-light scene: the same light shrunk to POINT_SIZE_RATIO of its distance."""
    light = scene.light
    distance = jnp.abs(jnp.dot(light_center(light) - scene.receiver.origin, scene.receiver.normal))
    if isinstance(light, RectLight):
        aspect = light.size / jnp.sqrt(light.size[0] * light.size[1])
        size = POINT_SIZE_RATIO * distance * aspect
        light = dataclasses.replace(light, size=size, radiance=intensity / (size[0] * size[1]))
    elif isinstance(light, DiskLight):
        radius = POINT_SIZE_RATIO * distance
        light = dataclasses.replace(light, radius=radius, radiance=intensity / (jnp.pi * radius**2))
    else:
        raise ValueError(f"the point model needs a rect or disk light, got {type(light).__name__}")
    return dataclasses.replace(scene, light=light)


def apply(theta, layout: ParameterLayout, scene: Scene, base_center) -> Scene:
    """The scene with the free parameters of ``theta`` set.

    Args:
        theta: packed fitted coordinates.
        layout: their layout.
        scene: one pose's scene with every fixed value in place.
        base_center: the base pose's nominal light centre [m] (position
            offsets are taken relative to it).
    """
    light, receiver = scene.light, scene.receiver
    values = {name: from_theta(name, theta[layout.slices[name]]) for name in layout.names}
    if "radiance" in values:
        light = dataclasses.replace(light, radiance=values["radiance"][0])
    if "size" in values:
        light = dataclasses.replace(light, size=values["size"])
    if "radius" in values:
        light = dataclasses.replace(light, radius=values["radius"][0])
    if "position" in values:
        light = dataclasses.replace(light, center=light.center + (values["position"] - base_center))
    if "albedo" in values:
        receiver = dataclasses.replace(receiver, albedo=values["albedo"][0])
    out = dataclasses.replace(scene, light=light, receiver=receiver)
    if layout.point:
        out = point_scene(out, values["intensity"][0])
    return out


@dataclasses.dataclass(frozen=True)
class Observations:
    """The data of a fit as arrays (a pytree: passed positionally to the solver).

    Attributes:
        signal: black-subtracted DN, (F, N) over the N fitted pixels.
        weight: 1 / sigma [1/DN] where used, 0 where masked, (F, N).
        exposure: exposure times [s], (F,).
        x, y: image coordinates of the N values [px], (N,).
        response: k_c a of each value [e- / (W m^-2 sr^-1 s)], (N,) (summed
            over a binned block).
        receiver_st: with the fiducial mapping, the receiver-plane (s, t) [m]
            each value sees in each pose, (P, N, 2); with the camera mapping
            an empty (0,) array.
        homographies: with the fiducial mapping, each pose's pixel -> (s, t)
            homography (P, 3, 3); else an empty (0,) array.
        psf_x, psf_y: with a PSF, the coordinates [px] of the values' grid
            widened by the kernel radius on every side, flattened; else empty.
        footprint_shape, psf_footprint_shape: with a lens distortion, the
            footprints' shapes d(ideal)/d(sensor) (N, 2, 2) of the values and
            of the PSF's grid (``x``, ``y`` and ``psf_x``, ``psf_y`` are then
            the ideal, undistorted centres: :meth:`fit.capture_file.Capture.ideal_values`);
            else None.
    """

    signal: jax.Array
    weight: jax.Array
    exposure: jax.Array
    x: jax.Array
    y: jax.Array
    response: jax.Array
    receiver_st: jax.Array
    homographies: jax.Array = None
    psf_x: jax.Array = None
    psf_y: jax.Array = None
    footprint_shape: jax.Array = None
    psf_footprint_shape: jax.Array = None


jax.tree_util.register_dataclass(Observations, data_fields=[f.name for f in dataclasses.fields(Observations)],
                                 meta_fields=[])


def noise_sigma(signal, sensor, pixels_per_value: int = 1, prnu_rms: float = 0.0) -> np.ndarray:
    """Standard deviation of each value [DN] from the sensor model at ``signal`` [DN]: shot noise of
    its electrons plus, for each of its ``pixels_per_value`` pixels, read noise and quantisation,
    plus an uncorrected photo-response non-uniformity ``prnu_rms`` [1] carried in the variance,
    (prnu_rms signal)^2 / pixels_per_value (a block's pixels have independent gains)."""
    signal = np.maximum(np.asarray(signal), 0.0)
    gain = float(sensor.gain)
    # variance = s (1 / g + (prnu^2 / n) s) + n (r^2 / g^2 + q), in place: a fit evaluates it on every value
    # of every frame several times
    variance = signal * (float(prnu_rms) ** 2 / pixels_per_value)
    variance += 1.0 / gain
    variance *= signal
    variance += pixels_per_value * (float(sensor.read_noise) ** 2 / gain**2 + QUANTISATION_VARIANCE)
    return np.sqrt(variance, out=variance)


@dataclasses.dataclass(frozen=True)
class Measurement:
    """How a value's radiance is predicted (static: part of a fit's compiled structure).

    Attributes:
        kind: "footprint" (the average over the value's square, :func:`render.measurement.footprint_radiance`:
            Gauss-Legendre nodes for the smooth irradiance, exact coverage of patch borders and occluder
            silhouettes) or "center" (the centre ray only, the model before footprints: kept to show its bias).
        order: Gauss-Legendre nodes per axis of a footprint.
        width_px: footprint width [px]: the binning b (a block is a bigger footprint).
        psf_sigma_px: sigma of the lens's Gaussian PSF [px] (0: none), applied to the footprint-averaged
            image (:func:`render.psf.gaussian_psf`); values within its kernel radius of the frame's
            border are predicted from a rendered margin.
        grid: (ny, nx) of the values' grid (needed to blur).
        chunk: values rendered per step (memory: the renderer's intermediates and forward-mode
            tangents grow with it, not with the frame).
    """

    kind: str = "footprint"
    order: int = FOOTPRINT_ORDER
    width_px: float = 1.0
    psf_sigma_px: float = 0.0
    grid: tuple = ()
    chunk: int = RENDER_CHUNK


def psf_radius_px(sigma_px: float) -> int:
    """The PSF kernel's radius [grid steps] (:func:`render.psf.psf_radius_px`)."""
    return psf.psf_radius_px(sigma_px)


def _chunked(function, x, y, chunk: int, shape=None):
    """function(x, y, shape) over (N,) coordinates (and None or (N, 2, 2) footprint shapes),
    ``chunk`` values per step of a lax.map (padded)."""
    count = x.shape[0]
    if count <= chunk:
        return function(x, y, shape)
    steps = -(-count // chunk)
    pad = steps * chunk - count

    def split(a):
        return jnp.concatenate([a, jnp.broadcast_to(a[-1:], (pad,) + a.shape[1:])]).reshape((steps, chunk) + a.shape[1:])

    pieces = (split(x), split(y)) + (() if shape is None else (split(shape),))
    return jax.lax.map(lambda xs: function(xs[0], xs[1], None if shape is None else xs[2]), pieces).reshape(-1)[:count]


def value_radiance(scene: Scene, camera, x, y, receiver_st, homography, mapping: str, kind: str, order: int,
                   width_px, footprint_shape=None):
    """Radiance [W/(m^2 sr)] each value at (x, y) [px] sees in one pose, (N,), before any PSF.

    Args:
        receiver_st: with the fiducial mapping and the centre model, each value's receiver (s, t) [m],
            (N, 2); else unused.
        homography: with the fiducial mapping and the footprint model, the pose's pixel -> (s, t)
            homography (3, 3); else unused.
        mapping: "camera" or "fiducials"; kind: "footprint" or "center"; order: Gauss-Legendre
            nodes per axis; width_px: the footprint's width [px] (may be traced).
        footprint_shape: None, or the footprints' shapes (N, 2, 2) in the ideal image (a lens
            distortion: :func:`render.measurement.footprint_radiance`); x, y are then ideal centres.
    """
    if kind == "center":
        if mapping == "camera":
            return pixel_radiance(scene, camera, x, y)[0]
        receiver = scene.receiver
        points = receiver.origin + receiver_st[:, :1] * receiver.u_axis + receiver_st[:, 1:] * receiver.v_axis
        return radiance(scene, points)
    return footprint_radiance(scene, camera, x, y, width_px, order, None if mapping == "camera" else homography,
                              footprint_shape)[0]


def seen_radiance(scene: Scene, camera, data: Observations, pose: int, mapping: str,
                  measurement: Measurement = Measurement()):
    """Radiance [W/(m^2 sr)] each value sees in one pose, (N,), with the measurement's PSF.

    "camera": the posed camera's rays (an occluder between the receiver and
    the camera hides it: 0). "fiducials": the receiver point mapped from the
    pixel by the pose's homography, L_out = rho / pi E there (the view is
    taken to be clear: mask pixels an occluder hides).
    """
    st = data.receiver_st[pose] if mapping == "fiducials" and measurement.kind == "center" else None
    homography = data.homographies[pose] if mapping == "fiducials" and measurement.kind == "footprint" else None

    def values(x, y, shape=None, st=st):
        return value_radiance(scene, camera, x, y, st, homography, mapping, measurement.kind, measurement.order,
                              measurement.width_px, shape)

    if measurement.kind == "center":
        return values(data.x, data.y)
    if measurement.psf_sigma_px == 0.0:
        return _chunked(values, data.x, data.y, measurement.chunk, data.footprint_shape)
    margin = psf_radius_px(measurement.psf_sigma_px)
    ny, nx = measurement.grid
    image = _chunked(values, data.psf_x, data.psf_y, measurement.chunk, data.psf_footprint_shape).reshape(
        ny + 2 * margin, nx + 2 * margin)
    return psf.gaussian_psf(image, measurement.psf_sigma_px, margin).reshape(-1)


def predicted_signal(theta, layout, scenes, frame_pose, base_center, camera, data: Observations,
                     mapping: str = "camera", gain=1.0, measurement: Measurement = Measurement()):
    """Predicted black-subtracted DN of every fitted value and frame, (F, N): response L t / gain.
    Each pose is rendered once; its frames differ only in the exposure time."""
    per_pose = {}
    for p in sorted(set(frame_pose)):
        fitted = apply(theta, layout, scenes[p], base_center)
        per_pose[p] = data.response * seen_radiance(fitted, camera, data, p, mapping, measurement) / gain
    return jnp.stack([per_pose[p] * data.exposure[f] for f, p in enumerate(frame_pose)])


def whitened_residuals(theta, layout, scenes, frame_pose, base_center, camera, sensor, data: Observations,
                       mapping: str = "camera", measurement: Measurement = Measurement()):
    """(measured - predicted) / sigma, masked values 0, flattened (F N,)."""
    predicted = predicted_signal(theta, layout, scenes, frame_pose, base_center, camera, data, mapping,
                                 sensor.gain, measurement)
    return ((data.signal - predicted) * data.weight).ravel()
