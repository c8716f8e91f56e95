"""Synthetic capture directories: DNG frames, ``capture.json`` and ``truth.json``.

:func:`prepare` checks a scene against a plan (the camera sees the receiver,
the fiducials lie in the frame, the light does not block the view) and
builds the camera, the sensor and the poses; :func:`write_capture` renders
each pose once, draws every frame of it through the sensor model with its
own key, and writes the directory atomically: everything goes to a
temporary sibling directory that is renamed into place only when complete.

With ``plan.camera.distortion`` every map from sensor pixels to rays goes
through :func:`render.distortion.undistort` (the renderings, the view checks,
the relative illumination) and every projection into the image through
:func:`render.distortion.distort` (fiducials, marker corners); without it
nothing of this runs and the files are what they always were.

The same scene, plan and seed give byte-identical files. The directory
layout and both JSON formats are documented in ``docs/capture.md``.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from data_synth import markers as markers_module
from data_synth import realistic, spectral
from data_synth.dng import DngMetadata, write_dng
from data_synth.plan import CapturePlan, PlanError
from data_synth.series import Pose, capture_poses, light_center
from data_synth.tiff import write_linear_tiff
from render import raytrace
from render.bayer import cfa_channels
from render.camera import PinholeCamera, look_at, pixel_centers, pixel_to_receiver, project
from render.distortion import LensDistortion, distort, ideal_footprints, lens_distortion, undistort
from render.measurement import pixel_radiance, radial_flat_field, relative_illumination
from render.scene import DiskLight, PointLight, PolygonLight, RectLight, Scene, receiver_points, rect_vertices
from render.sensor import Sensor, mean_electrons, simulate_raw
from formats import fields
from formats.directories import replace_directory
from formats.scene_file import scene_to_dict

FORMAT_VERSION = 1
CAPTURE_FILE = "capture.json"
TRUTH_FILE = "truth.json"
FLAT_FIELD_FILE = "flat_field.npy"
FRAMES_DIR = "frames"
DARK_DIR = "dark"
HOT_PIXEL_STREAM = 1  # seed-sequence word of the hot-pixel draw (frames use jax keys)
DARK_CURRENT_STREAM = 2  # seed-sequence word of the dark-current hot pixels
PRNU_STREAM = 3  # seed-sequence word of the PRNU gain map
HOT_PIXEL_OFFSET = (0.1, 0.5)  # fraction [1] of the black-to-white range a hot pixel adds
DISK_VIEW_SIDES = 64  # sides of the polygon circumscribing a disk light in the view check
SERIES_UNITS = {"base": None, "light_distance": "m", "light_tilt": "deg", "receiver_tilt": "deg"}
UNITS = {  # units of capture.json fields without a unit suffix
    "sensor.responsivity": "e-/(W m^-2 sr^-1 s)",
    "scene": "as in docs/scene.md: m, W/(m^2 sr), W/sr",
}
DEFAULT_UNKNOWN = {RectLight: ("light.radiance", "light.size"), DiskLight: ("light.radiance", "light.radius"),
                   PolygonLight: ("light.radiance",), PointLight: ("light.intensity",)}

Progress = Callable[[int, int, str], None]


@dataclasses.dataclass(frozen=True)
class FramePlan:
    """One frame to write: its pose, exposure time [s] and file name."""

    index: int
    pose: int
    exposure_time_s: float
    file: str


@dataclasses.dataclass(frozen=True)
class Setup:
    """A checked scene + plan, ready to render.

    Attributes:
        scene: the scene at the base pose.
        plan: the plan.
        camera: the pinhole camera.
        sensor: the sensor (responsivity from the spectral data).
        poses: base pose, then the series poses.
        frames: every frame, pose by pose.
        unknown: scene fields written as null in capture.json.
        fiducial_pixels: per pose, the fiducials' pixel positions, shape (F, 2).
        dark_frames: the lens-capped frames (pose -1), numbered after the
            light frames (their noise keys follow the light frames').
        marker_pixels: with the plan's markers, per pose their corners'
            pixel positions (M, 4, 2) [px] in the layout's order; else ().
        marker_corners_visible: per pose, (M, 4) bool: the corner's line of
            sight is clear of the occluders; else ().
        distortion: the lens distortion of the plan's camera, or None (an
            ideal pinhole: every pixel-to-ray map skips it).

    Pixel positions (fiducials, marker corners) are sensor positions: the
    distortion applied to the ideal projection.
    """

    scene: Scene
    plan: CapturePlan
    camera: PinholeCamera
    sensor: Sensor
    poses: tuple[Pose, ...]
    frames: tuple[FramePlan, ...]
    unknown: tuple[str, ...]
    fiducial_pixels: tuple[np.ndarray, ...]
    dark_frames: tuple[FramePlan, ...] = ()
    marker_pixels: tuple[np.ndarray, ...] = ()
    marker_corners_visible: tuple[np.ndarray, ...] = ()
    distortion: LensDistortion | None = None


def build_camera(plan: CapturePlan, dtype=jnp.float64) -> PinholeCamera:
    """The plan's camera as a :class:`render.camera.PinholeCamera`."""
    c = plan.camera
    return look_at(c.position, c.look_at, c.up, c.focal_length_m, c.sensor_size_m, c.resolution, dtype=dtype)


def build_distortion(plan: CapturePlan, camera: PinholeCamera) -> LensDistortion | None:
    """The plan's lens distortion on ``camera``'s intrinsics, or None where the plan has none."""
    if not plan.camera.has_distortion:
        return None
    return lens_distortion(camera, *plan.camera.distortion)


def ideal_pixels(distortion: LensDistortion | None, x, y):
    """Ideal (pinhole) pixel coordinates [px] of sensor pixel coordinates (x, y) [px]: the rays the
    sensor's pixels see; (x, y) themselves without distortion."""
    return (x, y) if distortion is None else undistort(distortion, x, y)


def sensor_pixels(distortion: LensDistortion | None, pixels):
    """Sensor pixel positions (..., 2) [px] of ideal projections ``pixels`` (..., 2) [px]."""
    if distortion is None:
        return pixels
    x, y = distort(distortion, pixels[..., 0], pixels[..., 1])
    return jnp.stack([x, y], axis=-1)


def build_sensor(plan: CapturePlan, dtype=jnp.float64) -> Sensor:
    """The plan's sensor, its responsivity from the camera's spectral sensitivities and the illuminant."""
    s = plan.sensor
    responsivity = spectral.channel_responsivity(s.spectral_sensitivities, s.illuminant, s.f_number,
                                                 plan.camera.pixel_area_m2, s.peak_quantum_efficiency)
    return Sensor(responsivity=jnp.asarray(responsivity, dtype), gain=jnp.asarray(s.gain_e_per_dn, dtype),
                  read_noise=jnp.asarray(s.read_noise_e, dtype), black_level=jnp.asarray(s.black_level_dn, dtype),
                  white_level=jnp.asarray(s.white_level_dn, dtype), bit_depth=s.bit_depth)


def unknown_fields(scene: Scene, plan: CapturePlan) -> tuple[str, ...]:
    """The scene fields the experimenter does not know: the plan's list, checked against the
    light's shape, or by default the light's emission and size and the receiver's albedo."""
    kind = type(scene.light)
    if plan.unknown is None:
        return DEFAULT_UNKNOWN[kind] + ("receiver.albedo",)
    light_keys = set(scene_to_dict(scene)["light"])
    for k, name in enumerate(plan.unknown):
        if name.startswith("light.") and name.split(".", 1)[1] not in light_keys:
            shape = scene_to_dict(scene)["light"]["shape"]
            raise PlanError(f"plan.unknown[{k}] = {fields.show(name)} does not apply to a {shape} light")
    return tuple(plan.unknown)


def prepare(scene: Scene, plan: CapturePlan, dtype=jnp.float64) -> Setup:
    """Check that the plan can photograph the scene, and build the set-up.

    Raises:
        PlanError: a series that does not apply (tilting a point light), a
            camera behind the receiver or not filled by it, fiducials outside
            the frame or hidden by an occluder, the light in the camera's view, unknown fields that
            the light does not have, or markers that overlap a patch, are not darker than the
            receiver or leave the frame, or a flat-field falloff that the distortion drives to <= 0
            at the frame's corners. Nothing is written.
    """
    camera = build_camera(plan, dtype)
    distortion = build_distortion(plan, camera)
    try:
        poses = tuple(capture_poses(scene, plan.series))
    except ValueError as error:
        raise PlanError(f"plan.series.light_tilt: {error}") from None
    _check_flat_field(plan, camera, distortion)
    fiducial_pixels = tuple(_check_view(pose, camera, plan, index, distortion) for index, pose in enumerate(poses))
    marker_pixels, marker_visible = (), ()
    if plan.markers is not None:
        receiver = scene.receiver
        try:
            markers_module.check_on_receiver(plan.markers, receiver.patch_centers, receiver.patch_sizes,
                                             float(receiver.albedo), "plan.markers")
        except ValueError as error:
            raise PlanError(str(error)) from None
        views = [_marker_view(pose, camera, plan, distortion) for pose in poses]
        marker_pixels = tuple(v[0] for v in views)
        marker_visible = tuple(v[1] for v in views)
    frames = []
    for index, pose in enumerate(poses):
        exposures = plan.exposures_s if pose.kind == "base" else _series_of(plan, pose.kind).exposures_s
        for exposure in exposures:
            number = len(frames)
            frames.append(FramePlan(number, index, float(exposure), f"{FRAMES_DIR}/frame_{number:03d}.dng"))
    dark = tuple(FramePlan(len(frames) + k, -1, float(t), f"{DARK_DIR}/dark_{k:03d}.dng")
                 for k, t in enumerate(plan.dark_frames_s))
    return Setup(scene=scene, plan=plan, camera=camera, sensor=build_sensor(plan, dtype), poses=poses,
                 frames=tuple(frames), unknown=unknown_fields(scene, plan), fiducial_pixels=fiducial_pixels,
                 dark_frames=dark, marker_pixels=marker_pixels, marker_corners_visible=marker_visible,
                 distortion=distortion)


def _check_flat_field(plan: CapturePlan, camera: PinholeCamera, distortion: LensDistortion | None) -> None:
    """PlanError where the vignetting map, evaluated at the ideal rays (beyond the ideal frame's corners
    under barrel distortion), is not positive at the frame's corner pixels."""
    falloff = plan.sensor.flat_field_falloff
    if distortion is None or falloff == 0.0:
        return
    nx, ny = camera.resolution
    x, y = ideal_pixels(distortion, jnp.asarray([0.0, nx - 1.0, 0.0, nx - 1.0], camera.position.dtype),
                        jnp.asarray([0.0, 0.0, ny - 1.0, ny - 1.0], camera.position.dtype))
    lowest = float(jnp.min(radial_flat_field(camera, x, y, falloff)))
    if not lowest > 0.0:
        raise PlanError(f"plan.sensor.flat_field_falloff {falloff:g} with plan.camera.distortion leaves a vignetting "
                        f"map of {lowest:.4g} at the frame's corners (the ideal rays reach beyond the pinhole "
                        f"frame's corners); it must stay > 0")


def _series_of(plan: CapturePlan, kind: str):
    return next(s for s in plan.series if s.kind == kind)


def _pose_name(pose: Pose) -> str:
    if pose.kind == "base":
        return "the scene's geometry"
    return f"{pose.kind} {pose.value:g} {SERIES_UNITS[pose.kind]}"


def _check_view(pose: Pose, camera: PinholeCamera, plan: CapturePlan, index: int,
                distortion: LensDistortion | None = None) -> np.ndarray:
    """Raise PlanError unless the camera sees the receiver of ``pose`` across the whole frame (the rays
    of the pixel centres, through the distortion); return the fiducials' sensor pixel positions (F, 2)."""
    receiver = pose.scene.receiver
    where = "" if pose.kind == "base" else f" at {_pose_name(pose)}"
    light_height = float((light_center(pose.scene) - np.asarray(receiver.origin)) @ np.asarray(receiver.normal))
    if not light_height > 0.0:
        field = "light" if pose.kind == "base" else f"plan.series.{pose.kind} value {pose.value:g} {SERIES_UNITS[pose.kind]}"
        raise PlanError(f"{field}: the light's centre is {light_height:.4g} m from the receiver plane along its "
                        f"normal{where}; it must be in front of the receiver (> 0 m)")
    height = float((np.asarray(camera.position) - np.asarray(receiver.origin)) @ np.asarray(receiver.normal))
    if not height > 0.0:
        raise PlanError(f"plan.camera.position {_show(camera.position)} m is on the unlit side of the receiver "
                        f"plane{where} ({height:.4g} m along its normal): the camera does not see the receiver")
    hits, light_blocked = (np.asarray(a) for a in _view_masks(pose.scene, camera, distortion))
    if not hits.any():
        raise PlanError(f"plan.camera does not see the receiver{where}: no pixel ray from "
                        f"{_show(camera.position)} m towards {_show(plan.camera.look_at)} m meets its plane")
    if not hits.all():
        raise PlanError(f"plan.camera: {np.count_nonzero(~hits)} of {hits.size} pixels look above the receiver's "
                        f"horizon{where} (the receiver must fill the frame); aim lower or use a longer focal_length_m")
    if light_blocked.any():
        raise PlanError(f"plan.camera: the light hides the receiver from {np.count_nonzero(light_blocked)} pixels{where}; "
                        f"move the camera so that the light is out of its view")
    st = jnp.asarray(plan.fiducials_st_m, camera.position.dtype)
    pixels, depth = project(camera, receiver_points(receiver, st[:, 0], st[:, 1]))
    pixels, depth = np.asarray(sensor_pixels(distortion, pixels), np.float64), np.asarray(depth)
    world = receiver_points(receiver, st[:, 0], st[:, 1])
    in_view = np.asarray(raytrace.visible(pose.scene.occluders, jnp.broadcast_to(camera.position, world.shape), world))
    nx, ny = camera.resolution
    for k, ((px, py), z) in enumerate(zip(pixels, depth)):
        if not (z > 0.0 and 0.0 <= px <= nx - 1 and 0.0 <= py <= ny - 1):
            raise PlanError(f"plan.fiducials_st_m[{k}] = {_show(plan.fiducials_st_m[k])} m projects to pixel "
                            f"({px:.1f}, {py:.1f}){where}, outside the {nx} x {ny} px frame")
        if not in_view[k]:
            raise PlanError(f"plan.fiducials_st_m[{k}] = {_show(plan.fiducials_st_m[k])} m is hidden from the "
                            f"camera by an occluder{where}")
    return pixels


def _marker_view(pose: Pose, camera: PinholeCamera, plan: CapturePlan,
                 distortion: LensDistortion | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The markers' corner sensor pixels (M, 4, 2) [px] in ``pose`` and whether each is seen (M, 4); PlanError
    unless every marker with its one-cell quiet zone projects into the frame (the receiver plane is
    unbounded: "on the receiver" is "on the part of it the camera sees", and the detector needs the
    quiet zone)."""
    layout = plan.markers
    receiver = pose.scene.receiver
    where = "" if pose.kind == "base" else f" at {_pose_name(pose)}"
    count = len(layout.placements)
    squares = np.concatenate([markers_module.corners_st(layout), markers_module.quiet_zone_st(layout)])
    st = jnp.asarray(squares.reshape(-1, 2), camera.position.dtype)
    world = receiver_points(receiver, st[:, 0], st[:, 1])
    ideal, depth = project(camera, world)
    pixels, depth = (np.asarray(a, np.float64).reshape(2 * count, 4, -1)
                     for a in (sensor_pixels(distortion, ideal), depth))
    nx, ny = camera.resolution
    for m, placement in enumerate(layout.placements):
        for corner in range(4):
            (px, py), z = pixels[count + m, corner], depth[count + m, corner, 0]
            if not (z > 0.0 and 0.0 <= px <= nx - 1 and 0.0 <= py <= ny - 1):
                raise PlanError(f"plan.markers.placements[{m}] (id {placement.id}) at "
                                f"{_show(placement.center_st_m)} m: corner {corner} of its quiet zone projects to "
                                f"pixel ({px:.1f}, {py:.1f}){where}, outside the {nx} x {ny} px frame (a marker "
                                f"and its one-cell white margin must be in view)")
    corners = world[: 4 * count]
    seen = raytrace.visible(pose.scene.occluders, jnp.broadcast_to(camera.position, corners.shape), corners)
    return pixels[:count], np.asarray(seen).reshape(count, 4)


@jax.jit
def _view_masks(scene: Scene, camera: PinholeCamera, distortion: LensDistortion | None = None):
    """(hits, light_blocked), shape (ny, nx): pixel rays (through the distortion) that meet the receiver
    plane in front of the camera, and lines of sight to the receiver that cross the light."""
    x, y = ideal_pixels(distortion, *pixel_centers(camera))
    _, points, hits = pixel_to_receiver(camera, scene.receiver, x, y)
    points = jnp.where(hits[..., None], points, scene.receiver.origin)
    return hits, hits & ~_light_view_clear(scene, camera, points)


def _light_view_clear(scene: Scene, camera: PinholeCamera, points) -> jax.Array:
    """True where the light's surface does not cross the line of sight camera -> receiver point."""
    light = scene.light
    if isinstance(light, PointLight):
        return jnp.ones(points.shape[:-1], bool)
    if isinstance(light, RectLight):
        vertices = rect_vertices(light)
    elif isinstance(light, PolygonLight):
        vertices = light.vertices
    else:  # a polygon circumscribing the disk: errs towards refusing
        vertices = _circumscribed_polygon(light, DISK_VIEW_SIDES)
    origin = raytrace.split_components(jnp.broadcast_to(camera.position, points.shape))
    target = raytrace.split_components(points)
    hits = raytrace.segment_hits_polygon(vertices, origin, target, raytrace.default_t_eps(points.dtype))
    return ~hits


def _circumscribed_polygon(light: DiskLight, sides: int):
    """A regular polygon [m], (sides, 3), whose inscribed circle is the disk."""
    normal = light.normal
    helper = jnp.where(jnp.abs(normal[0]) < 0.9, jnp.array([1.0, 0.0, 0.0], normal.dtype),
                       jnp.array([0.0, 1.0, 0.0], normal.dtype))
    u = jnp.cross(normal, helper)
    u = u / jnp.linalg.norm(u)
    v = jnp.cross(normal, u)
    angles = 2 * np.pi * np.arange(sides) / sides
    radius = light.radius / np.cos(np.pi / sides)
    return light.center + radius * (jnp.asarray(np.cos(angles))[:, None] * u + jnp.asarray(np.sin(angles))[:, None] * v)


def _show(values) -> str:
    return "[" + ", ".join(f"{float(v):.6g}" for v in np.asarray(values).ravel()) + "]"


# --- rendering and writing ---------------------------------------------------------------------


@jax.jit
def _electron_rate(scene: Scene, camera: PinholeCamera, sensor: Sensor, channel, illumination,
                   distortion: LensDistortion | None = None):
    """Mean photo-electrons per second of exposure, every pixel [e-/s], shape (ny, nx) (the ray of each
    pixel centre through the distortion)."""
    x, y = ideal_pixels(distortion, *pixel_centers(camera))
    radiance_seen, _ = pixel_radiance(scene, camera, x, y)
    return mean_electrons(sensor, radiance_seen, 1.0, channel, illumination)


@jax.jit
def _draw(key, sensor: Sensor, electrons):
    return simulate_raw(key, sensor, electrons)


def illumination_map(setup: Setup) -> tuple[np.ndarray, np.ndarray | None]:
    """(relative illumination a, flat-field map F or None) of every pixel, shape (ny, nx).

    Both belong to the pixel's ideal ray: with distortion they are evaluated at the undistorted
    coordinates of the pixel centres, and the cos^4 falloff takes the footprint's area ratio
    det(d ideal / d sensor) (:func:`render.measurement.relative_illumination`)."""
    camera = setup.camera
    if setup.distortion is None:
        (x, y), shape = pixel_centers(camera), None
    else:  # the pixel collects the flux of its footprint in the ideal image (render.measurement.relative_illumination)
        x, y, shape = ideal_footprints(setup.distortion, *pixel_centers(camera))
    falloff = setup.plan.sensor.flat_field_falloff
    flat = np.asarray(radial_flat_field(camera, x, y, falloff)) if falloff > 0.0 else None
    cos4 = setup.plan.sensor.relative_illumination == "cos4"
    a = relative_illumination(camera, x, y, cos4=cos4, flat_field=None if flat is None else jnp.asarray(flat),
                              footprint_shape=shape)
    return np.asarray(a), flat


def hot_pixels(setup: Setup, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices of the hot pixels and the DN each adds (fixed over all frames)."""
    nx, ny = setup.camera.resolution
    count = int(round(setup.plan.hot_pixel_fraction * nx * ny))
    rng = np.random.default_rng(np.random.SeedSequence([seed, HOT_PIXEL_STREAM]))
    index = np.sort(rng.choice(nx * ny, size=count, replace=False))
    span = setup.plan.sensor.white_level_dn - setup.plan.sensor.black_level_dn
    offset = np.round(rng.uniform(*HOT_PIXEL_OFFSET, size=count) * span)
    return index, offset


def dark_current_hot_pixels(setup: Setup, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices of the dark-current hot pixels and their dark current [e-/s].

    round(fraction nx ny) pixels, drawn without repeats from those that are
    not fixed-offset hot pixels; rates log-uniform in the plan's range. Fixed
    over all frames; NumPy ``SeedSequence([seed, 2])``.
    """
    nx, ny = setup.camera.resolution
    plan = setup.plan
    count = int(round(plan.dark_current_hot_pixel_fraction * nx * ny))
    rng = np.random.default_rng(np.random.SeedSequence([seed, DARK_CURRENT_STREAM]))
    free = np.setdiff1d(np.arange(nx * ny), hot_pixels(setup, seed)[0], assume_unique=True)
    index = np.sort(rng.choice(free, size=count, replace=False))
    low, high = np.log(plan.dark_current_hot_pixel_rate_e_per_s)
    return index, np.exp(rng.uniform(low, high, size=count))


def prnu_gain(setup: Setup, seed: int) -> np.ndarray | None:
    """The PRNU gain map max(1 + prnu_rms z, 0) [1], z standard normal, shape (ny, nx); None without PRNU.
    NumPy ``SeedSequence([seed, 3])``."""
    rms = setup.plan.sensor.prnu_rms
    if rms == 0.0:
        return None
    nx, ny = setup.camera.resolution
    rng = np.random.default_rng(np.random.SeedSequence([seed, PRNU_STREAM]))
    return np.maximum(1.0 + rms * rng.standard_normal((ny, nx)), 0.0)


def dark_electrons(setup: Setup, seed: int) -> np.ndarray | None:
    """Dark current [e-/s] of every pixel, shape (ny, nx): the hot pixels' rates, 0 elsewhere; None if none."""
    index, rate = dark_current_hot_pixels(setup, seed)
    if not index.size:
        return None
    nx, ny = setup.camera.resolution
    out = np.zeros(nx * ny)
    out[index] = rate
    return out.reshape(ny, nx)


def pose_electron_rate(setup: Setup, pose: int, seed: int, channel, illumination) -> tuple[np.ndarray, int | None]:
    """Mean photo-electrons per second of one pose [e-/s], (ny, nx), and its edge-pixel count
    (None on the plain centre path), through the plan's rendering path and PSF."""
    plan = setup.plan
    scene = setup.poses[pose].scene
    if plan.rendering.path == "center" and plan.sensor.psf_sigma_px == 0.0 and plan.markers is None:
        rate = _electron_rate(scene, setup.camera, setup.sensor, channel, jnp.asarray(illumination),
                              setup.distortion)
        if plan.receiver_cosine_exponent != 1.0:
            rate = rate * non_lambertian_factor(scene, setup.camera, plan.receiver_cosine_exponent, setup.distortion)
        return np.asarray(rate), None
    markers = None if plan.markers is None else markers_module.marker_raster(plan.markers, setup.camera.position.dtype)
    image = realistic.render_pose(scene, setup.camera, plan.rendering, plan.sensor.psf_sigma_px,
                                  plan.receiver_cosine_exponent, seed, pose, light_center(scene), markers,
                                  setup.distortion)
    rate = mean_electrons(setup.sensor, jnp.asarray(image.radiance), 1.0, channel, jnp.asarray(illumination))
    return np.asarray(rate), (None if plan.rendering.path == "center" else image.edge_pixels)


def frame_key(seed: int, frame_index: int) -> jax.Array:
    """The noise key of one frame: the seed's key folded with the frame number."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), frame_index)


def render_frames(setup: Setup, seed: int, progress: Progress | None = None, illumination=None,
                  edge_pixels: list | None = None):
    """Yield (frame, mosaic uint16 (ny, nx)) for every light frame of the set-up, in order.

    Each frame draws its noise from ``rate t g_prnu + dark t`` mean electrons
    (the pose's light rate, the PRNU gain map, the dark current), then adds
    the fixed-offset hot pixels (clipped at white).

    Args:
        illumination: the set-up's relative illumination map, if the caller has it already.
        edge_pixels: if a list, each pose's edge-pixel count (None on the
            centre path) is appended to it as the pose is rendered.
    """
    nx, ny = setup.camera.resolution
    channel = jnp.asarray(cfa_channels(setup.plan.sensor.cfa_pattern, (ny, nx)))
    if illumination is None:
        illumination, _ = illumination_map(setup)
    gain = prnu_gain(setup, seed)
    dark = dark_electrons(setup, seed)
    rate, rate_pose = None, None
    for frame in setup.frames:
        if frame.pose != rate_pose:
            rate, edges = pose_electron_rate(setup, frame.pose, seed, channel, illumination)
            if gain is not None:
                rate = rate * gain
            if edge_pixels is not None:
                edge_pixels.append(edges)
            rate_pose = frame.pose
        electrons = rate * frame.exposure_time_s
        if dark is not None:
            electrons = electrons + dark * frame.exposure_time_s
        yield frame, _raw_frame(setup, seed, frame, electrons)
        if progress is not None:
            progress(frame.index + 1, len(setup.frames), frame.file)


def render_dark_frames(setup: Setup, seed: int):
    """Yield (frame, mosaic uint16 (ny, nx)) for every dark frame: no light, only the dark current
    (with its shot noise), read noise, quantisation and the fixed-offset hot pixels."""
    nx, ny = setup.camera.resolution
    dark = dark_electrons(setup, seed)
    for frame in setup.dark_frames:
        electrons = np.zeros((ny, nx)) if dark is None else dark * frame.exposure_time_s
        yield frame, _raw_frame(setup, seed, frame, electrons)


def _raw_frame(setup: Setup, seed: int, frame: FramePlan, electrons) -> np.ndarray:
    nx, ny = setup.camera.resolution
    hot_index, hot_offset = hot_pixels(setup, seed)
    raw = np.array(_draw(frame_key(seed, frame.index), setup.sensor, jnp.asarray(electrons))).reshape(-1)
    raw[hot_index] = np.minimum(raw[hot_index] + hot_offset, setup.plan.sensor.white_level_dn)
    return raw.reshape(ny, nx).astype(np.uint16)


def non_lambertian_factor(scene: Scene, camera: PinholeCamera, exponent: float,
                          distortion: LensDistortion | None = None) -> np.ndarray:
    """cos(theta_c)^(exponent - 1) of every pixel's receiver point, theta_c the angle of incidence
    from the light's centre: the plan's deliberately non-Lambertian receiver (1 where the pixel
    misses the receiver or the light is below its horizon), shape (ny, nx). ``distortion``: the
    pixel centres' rays go through it."""
    x, y = ideal_pixels(distortion, *pixel_centers(camera))
    _, points, hits = pixel_to_receiver(camera, scene.receiver, x, y)
    points = np.asarray(points, np.float64)
    to_light = light_center(scene) - points
    cosine = to_light @ np.asarray(scene.receiver.normal, np.float64) / np.linalg.norm(to_light, axis=-1)
    lit = np.asarray(hits) & (cosine > 0.0)
    return np.where(lit, np.where(lit, cosine, 1.0) ** (exponent - 1.0), 1.0)


def dng_metadata(setup: Setup, exposure_time_s: float) -> DngMetadata:
    """The DNG tags of a frame of the set-up (frames differ only in ``exposure_time_s``)."""
    s = setup.plan.sensor
    return DngMetadata(
        cfa_pattern=s.cfa_pattern, black_level=int(s.black_level_dn), white_level=int(s.white_level_dn),
        exposure_time_s=exposure_time_s, iso=s.iso,
        color_matrix1=tuple(float(v) for v in spectral.xyz_to_camera_matrix(s.spectral_sensitivities).ravel()),
        as_shot_neutral=tuple(float(v) for v in spectral.as_shot_neutral(np.asarray(setup.sensor.responsivity))),
        make=s.make, model=s.model, unique_camera_model=f"{s.make} {s.model}",
        calibration_illuminant1=spectral.CALIBRATION_ILLUMINANT_D65,
    )


def write_capture(directory, setup: Setup, seed: int, plan_data: dict | None = None, force: bool = False,
                  progress: Progress | None = None) -> Path:
    """Write the capture directory for a prepared set-up, atomically.

    Args:
        directory: the directory to create. Missing parents are created.
        setup: from :func:`prepare`.
        seed: noise seed (a non-negative integer).
        plan_data: the plan as parsed JSON, copied into truth.json.
        force: replace ``directory`` if it exists.
        progress: called as progress(frames_done, frames_total, file) after
            each frame.

    Returns:
        The directory's path.

    Raises:
        FileExistsError: ``directory`` exists and ``force`` is False.
    """
    target = Path(directory)
    if target.exists() and not force:
        raise FileExistsError(f"output directory exists: {target} (give --force to replace it)")
    created = [p for p in reversed(target.absolute().parents) if not p.exists()]  # outermost first
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.partial-", dir=target.parent))
    os.chmod(staging, 0o777 & ~_umask())  # mkdtemp makes it private; give it a normal directory's mode
    try:
        (staging / FRAMES_DIR).mkdir()
        if setup.dark_frames:
            (staging / DARK_DIR).mkdir()
        illumination, flat = illumination_map(setup)
        metadata = dng_metadata(setup, setup.frames[0].exposure_time_s)
        edge_pixels = []
        frames = render_frames(setup, seed, progress, illumination, edge_pixels)
        for frame, mosaic in itertools.chain(frames, render_dark_frames(setup, seed)):
            frame_metadata = dataclasses.replace(metadata, exposure_time_s=frame.exposure_time_s)
            write_dng(str(staging / frame.file), mosaic, frame_metadata)
            if setup.plan.write_tiff:
                write_linear_tiff(str(staging / _tiff_name(frame)), mosaic)
        if flat is not None:
            np.save(staging / FLAT_FIELD_FILE, flat.astype(np.float32), allow_pickle=False)
        _write_json(staging / CAPTURE_FILE, capture_document(setup, flat is not None))
        _write_json(staging / TRUTH_FILE, truth_document(setup, seed, plan_data, edge_pixels))
        replace_directory(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        for parent in reversed(created):  # the parents this call made, innermost first
            try:
                parent.rmdir()
            except OSError:
                break
        raise
    return target


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _tiff_name(frame: FramePlan) -> str:
    return frame.file[: -len(".dng")] + ".tiff"


def _write_json(path: Path, document: dict) -> None:
    path.write_text(json.dumps(document, indent=2, allow_nan=False) + "\n", encoding="utf-8")


# --- the JSON documents --------------------------------------------------------------------------


def _scene_as_known(scene: Scene, unknown) -> dict:
    data = scene_to_dict(scene)
    for name in unknown:
        section, key = name.split(".", 1)
        data[section][key] = None
    return data


def capture_document(setup: Setup, has_flat_field: bool) -> dict:
    """The capture.json document: what the experimenter knows (no true unknowns, no noise)."""
    plan, camera = setup.plan, setup.plan.camera
    s = plan.sensor
    poses = []
    for index, pose in enumerate(setup.poses):
        fiducials = [{"receiver_st_m": [float(a) for a in st], "pixel_xy": [float(a) for a in xy]}
                     for st, xy in zip(plan.fiducials_st_m, setup.fiducial_pixels[index])]
        poses.append({"index": index, "series": pose.kind, "value": pose.value, "unit": SERIES_UNITS[pose.kind],
                      "scene": _scene_as_known(pose.scene, setup.unknown), "fiducials": fiducials})
    frames = []
    for frame in setup.frames:
        record = {"file": frame.file, "pose": frame.pose, "exposure_time_s": frame.exposure_time_s, "iso": s.iso}
        if plan.write_tiff:
            record["tiff"] = _tiff_name(frame)
        frames.append(record)
    sensor = {
        "cfa_pattern": s.cfa_pattern, "bit_depth": s.bit_depth, "black_level_dn": s.black_level_dn,
        "white_level_dn": s.white_level_dn, "gain_e_per_dn": s.gain_e_per_dn, "read_noise_e": s.read_noise_e,
        "iso": s.iso, "responsivity": [float(k) for k in np.asarray(setup.sensor.responsivity)],
    }
    if s.prnu_rms > 0.0:
        sensor["prnu_rms"] = s.prnu_rms
    optics = {"f_number": s.f_number, "relative_illumination": s.relative_illumination,
              "flat_field": FLAT_FIELD_FILE if has_flat_field else None}
    if s.psf_sigma_px > 0.0:
        optics["psf_sigma_px"] = s.psf_sigma_px
    document = {
        "format_version": FORMAT_VERSION,
        "kind": "shadowfit.capture",
        "description": plan.description,
        "units": UNITS,
        "camera": {
            "model": "pinhole",
            "position_m": camera.position.tolist(), "look_at_m": camera.look_at.tolist(), "up": camera.up.tolist(),
            "focal_length_m": camera.focal_length_m, "sensor_size_m": list(camera.sensor_size_m),
            "resolution_px": list(camera.resolution),
            **({"distortion": camera.distortion_dict} if camera.has_distortion else {}),
        },
        "sensor": sensor,
        "optics": optics,
        "unknown": list(setup.unknown),
        "scene": _scene_as_known(setup.scene, setup.unknown),
        "poses": poses,
        "frames": frames,
    }
    if plan.markers is not None:  # the layout only: the fitter finds the markers in the frames (fit/markers.py)
        document["markers"] = plan.markers.to_dict()
    if setup.dark_frames:
        document["dark_frames"] = [
            {"file": f.file, "exposure_time_s": f.exposure_time_s, "iso": s.iso,
             **({"tiff": _tiff_name(f)} if plan.write_tiff else {})} for f in setup.dark_frames]
    return document


def rendering_record(setup: Setup, edge_pixels: list | None = None) -> dict:
    """truth.json's ``rendering``: the path, its sample counts, the PSF and the stated (measured) error.

    Args:
        edge_pixels: each pose's edge-pixel count, as :func:`render_frames` records it (None: not
            rendered, written as null).
    """
    r = setup.plan.rendering
    record = {"path": r.path, "psf_sigma_px": setup.plan.sensor.psf_sigma_px}
    if r.path == "center":
        record.update(smooth_samples=1, edge_samples=None, edge_pixels=None,
                      stated_error="centre sample: no footprint integration (the fitter's own approximation)")
        return record
    counts = None if edge_pixels is None else [None if c is None else int(c) for c in edge_pixels]
    record.update(smooth_samples=r.smooth_samples, edge_samples=r.edge_samples, edge_pixels=counts,
                  psf_margin_px=realistic.psf_margin(setup.plan.sensor.psf_sigma_px),
                  stated_error=realistic.stated_error(r.smooth_samples, r.edge_samples))
    if r.path == "monte_carlo":
        record.update(monte_carlo_method=r.monte_carlo_method, monte_carlo_samples=r.monte_carlo_samples)
    return record


def truth_document(setup: Setup, seed: int, plan_data: dict | None, edge_pixels: list | None = None) -> dict:
    """The truth.json document: every true parameter of the synthesis.

    ``edge_pixels``: each pose's edge-pixel count from :func:`render_frames` (for ``rendering``).
    """
    s = setup.plan.sensor
    hot_index, hot_offset = hot_pixels(setup, seed)
    dark_index, dark_rate = dark_current_hot_pixels(setup, seed)
    nx, _ = setup.camera.resolution
    poses = [{"index": k, "series": p.kind, "value": p.value, "scene": scene_to_dict(p.scene)}
             for k, p in enumerate(setup.poses)]
    if setup.plan.markers is not None:
        for k, pose in enumerate(poses):
            pose["markers"] = [
                {"id": placement.id, "corners_px": setup.marker_pixels[k][m].tolist(),
                 "corners_visible": [bool(v) for v in setup.marker_corners_visible[k][m]]}
                for m, placement in enumerate(setup.plan.markers.placements)]
    camera = {}
    if setup.distortion is not None:  # only then: plans without distortion write what they always wrote
        d = setup.distortion
        camera = {"camera": {"distortion": setup.plan.camera.distortion_dict,
                             "focal_px": [float(v) for v in np.asarray(d.focal_px)],
                             "principal_point_px": [float(v) for v in np.asarray(d.principal_point_px)]}}
    return {
        "format_version": FORMAT_VERSION,
        "kind": "shadowfit.truth",
        "seed": seed,
        "scene": scene_to_dict(setup.scene),
        "poses": poses,
        **camera,
        "sensor": {**dataclasses.asdict(s), "responsivity": [float(k) for k in np.asarray(setup.sensor.responsivity)],
                   "pixel_area_m2": setup.plan.camera.pixel_area_m2},
        "hot_pixels": {"rows": (hot_index // nx).tolist(), "cols": (hot_index % nx).tolist(),
                       "offset_dn": hot_offset.tolist()},
        "dark_current_hot_pixels": {"rows": (dark_index // nx).tolist(), "cols": (dark_index % nx).tolist(),
                                    "rate_e_per_s": dark_rate.tolist()},
        "dark_frames": [{"file": f.file, "exposure_time_s": f.exposure_time_s} for f in setup.dark_frames],
        "rendering": rendering_record(setup, edge_pixels),
        "plan": plan_data,
    }
