"""Load a capture directory: capture.json, the frames (DNG through rawpy, TIFF, NPZ) and pixel masks.

The raw values stay raw: per frame, the DN of every pixel, the black level
subtracted per CFA channel, with masks for clipped pixels (at or near the
white level) and for hot pixels (a signal that does not scale with the
exposure time). No HDR merge: the fitter weights every unmasked pixel of
every frame by the sensor's noise model.

Every problem is a :class:`CaptureError` with a one-line message naming
the file or field, the value and the unit. The formats are documented in
``docs/capture.md``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import rawpy

from render.bayer import CFA_PATTERNS, cfa_channels
from render.camera import PinholeCamera, look_at, pixel_centers, pixel_to_receiver
from render.measurement import relative_illumination
from render.sensor import Sensor

FORMAT_VERSION = 1
CAPTURE_FILE = "capture.json"
SATURATION_MARGIN_DN = 2.0  # DN: values within this of the white level count as clipped
EXPOSURE_RTOL = 1e-4  # [1]: file and capture.json exposure times must agree this well (files hold float32)
HOT_PIXEL_Z = 8.0  # [1]: a dark-signal intercept this many standard errors above 0 marks a hot pixel
PIXEL_MAPPINGS = ("camera", "fiducials")
MIN_FIDUCIALS = 4  # a homography has 8 degrees of freedom, 2 per correspondence
RAW_SUFFIXES = (".dng", ".nef", ".cr2", ".cr3", ".arw", ".raf", ".orf", ".rw2", ".pef", ".srw")


class CaptureError(ValueError):
    """A capture directory is malformed or disagrees with its frames; the message is one line."""


@dataclasses.dataclass(frozen=True)
class Capture:
    """A loaded capture.

    Attributes:
        directory: where it was read from.
        document: the parsed capture.json.
        signal: raw values minus the black level [DN], float64 (F, ny, nx).
        exposure_s: exposure time of each frame [s], (F,).
        pose: pose index of each frame, (F,).
        clipped: (F, ny, nx) bool, at or near the white level.
        hot: (ny, nx) bool, hot pixels (masked in every frame).
        camera: the pinhole camera (with pixel_mapping "fiducials" only its
            intrinsics are known and used, for the cos^4 falloff).
        sensor: the sensor (gain, read noise, levels, responsivity).
        x_px, y_px: image coordinates of each value [px], (ny, nx): the pixel
            centres, or the centres of the binned blocks.
        response: k_c a of each value, summed over its block
            [e- / (W m^-2 sr^-1 s)]: the mean signal is response * L * t / gain
            [DN] for the radiance L seen at (x_px, y_px).
        peak_share: the largest single pixel's share of ``response`` in each
            block [1] (1 unbinned), for the clipping guard.
        poses: each pose's scene dictionary, unknown fields null.
        unknown: the fields capture.json marks unknown.
        binning: b, each value the sum of a b x b block of raw pixels (1: none).
        pixel_mapping: "camera" (rays of the posed camera) or "fiducials"
            (a homography per pose from the fiducial correspondences).
        homographies: with "fiducials", each pose's 3 x 3 projective map from
            pixel (x, y) to receiver-plane (s, t) [m], (P, 3, 3); else None.
    """

    directory: Path
    document: dict
    signal: np.ndarray
    exposure_s: np.ndarray
    pose: np.ndarray
    clipped: np.ndarray
    hot: np.ndarray
    camera: PinholeCamera
    sensor: Sensor
    x_px: np.ndarray
    y_px: np.ndarray
    response: np.ndarray
    peak_share: np.ndarray
    poses: tuple
    unknown: tuple
    binning: int = 1
    pixel_mapping: str = "camera"
    homographies: np.ndarray | None = None

    @property
    def usable(self) -> np.ndarray:
        """(F, ny, nx) bool: values the fit uses (neither clipped nor hot)."""
        return ~self.clipped & ~self.hot[None]

    @property
    def pixels_per_value(self) -> int:
        return self.binning**2

    def receiver_st(self) -> np.ndarray | None:
        """With "fiducials", the receiver-plane (s, t) [m] each value sees in each pose,
        (P, ny, nx, 2); else None."""
        if self.homographies is None:
            return None
        points = np.stack([self.x_px, self.y_px, np.ones_like(self.x_px)], axis=-1)
        mapped = np.einsum("pij,...j->p...i", self.homographies, points)
        return mapped[..., :2] / mapped[..., 2:]


def load_capture(directory, binning: int = 1) -> Capture:
    """Read and check a capture directory.

    Args:
        directory: the capture directory (docs/capture.md).
        binning: 1, or an even b: sum b x b blocks of pixels (:func:`binned`).

    Raises:
        CaptureError: a missing or malformed capture.json, a frame that
            cannot be decoded (truncated or corrupted), a frame whose size,
            CFA pattern, levels or exposure time disagree with capture.json,
            a missing exposure time, or a capture in which every pixel is
            clipped.
    """
    directory = Path(directory)
    document = _document(directory)
    camera_doc, sensor_doc = document["camera"], document["sensor"]
    nx, ny = camera_doc["resolution_px"]
    pattern = sensor_doc["cfa_pattern"]
    if pattern not in CFA_PATTERNS:
        raise CaptureError(f"{CAPTURE_FILE}: sensor.cfa_pattern must be one of {', '.join(CFA_PATTERNS)}, got {pattern!r}")
    white = float(sensor_doc["white_level_dn"])
    frames, exposures, poses, clipped = [], [], [], []
    for k, record in enumerate(document["frames"]):
        raw, black, file_exposure = _read_frame(directory, record, k, (ny, nx), pattern, sensor_doc)
        exposure = _exposure(record, k, file_exposure)
        pose = record.get("pose", 0)
        if not isinstance(pose, int) or not 0 <= pose < len(document["poses"]):
            raise CaptureError(f"{CAPTURE_FILE}: frames[{k}].pose must be an index into poses "
                               f"(0 to {len(document['poses']) - 1}), got {pose!r}")
        frames.append(raw - black)
        clipped.append(raw >= white - SATURATION_MARGIN_DN)
        exposures.append(exposure)
        poses.append(pose)
    if not frames:
        raise CaptureError(f"{CAPTURE_FILE}: frames is empty: a capture needs at least one frame")
    signal, clipped = np.stack(frames), np.stack(clipped)
    if clipped.all():
        raise CaptureError(f"{directory}: every pixel of every frame is clipped at the white level {white:g} DN: "
                           f"shorten the exposures")
    exposure_s, pose = np.array(exposures), np.array(poses)
    sensor = Sensor(
        responsivity=jnp.asarray(sensor_doc["responsivity"], jnp.float64),
        gain=jnp.asarray(sensor_doc["gain_e_per_dn"], jnp.float64),
        read_noise=jnp.asarray(sensor_doc["read_noise_e"], jnp.float64),
        black_level=jnp.asarray(sensor_doc["black_level_dn"], jnp.float64),
        white_level=jnp.asarray(white, jnp.float64), bit_depth=int(sensor_doc["bit_depth"]),
    )
    mapping = camera_doc.get("pixel_mapping", "camera")
    if mapping not in PIXEL_MAPPINGS:
        raise CaptureError(f"{CAPTURE_FILE}: camera.pixel_mapping must be one of {', '.join(PIXEL_MAPPINGS)}, "
                           f"got {mapping!r}")
    camera = _camera(camera_doc, mapping, (nx, ny))
    hot = hot_pixels(signal, exposure_s, pose, clipped, sensor)
    x, y = (np.asarray(a, np.float64) for a in pixel_centers(camera))
    response = (np.asarray(sensor.responsivity)[cfa_channels(pattern, (ny, nx))]
                * _illumination(directory, document, camera))
    capture = Capture(
        directory=directory, document=document, signal=signal, exposure_s=exposure_s, pose=pose,
        clipped=clipped, hot=hot, camera=camera, sensor=sensor, x_px=x, y_px=y, response=response,
        peak_share=np.ones_like(response), poses=tuple(p["scene"] for p in document["poses"]),
        unknown=tuple(document.get("unknown", ())), pixel_mapping=mapping,
        homographies=_fiducial_homographies(document) if mapping == "fiducials" else None,
    )
    return capture if binning == 1 else binned(capture, binning)


def with_scene(capture: Capture, scene: dict) -> Capture:
    """The capture with its one pose's scene replaced by ``scene`` (a scene dictionary,
    docs/scene.md; every field known).

    Raises:
        CaptureError: the capture has more than one pose (each pose's geometry is its own).
    """
    if len(capture.poses) != 1:
        raise CaptureError(f"--scene replaces the scene of a capture with one pose; this one has "
                           f"{len(capture.poses)} poses (give each in capture.json)")
    return dataclasses.replace(capture, poses=(scene,), unknown=())


def select_poses(capture: Capture, poses) -> Capture:
    """The capture with only the frames of the given poses, the poses renumbered in the given order.

    The hot-pixel mask stays the one found from every frame.

    Raises:
        CaptureError: an index that is not a pose of the capture, or a pose without frames.
    """
    poses = [int(p) for p in poses]
    count = len(capture.poses)
    for p in poses:
        if not 0 <= p < count:
            raise CaptureError(f"pose {p} is not in the capture (poses 0 to {count - 1})")
    if len(set(poses)) != len(poses):
        raise CaptureError(f"poses {poses}: each pose at most once")
    keep = np.flatnonzero(np.isin(capture.pose, poses))
    empty = [p for p in poses if not np.any(capture.pose == p)]
    if empty:
        raise CaptureError(f"pose {empty[0]} has no frames")
    renumber = {p: k for k, p in enumerate(poses)}
    return dataclasses.replace(
        capture, signal=capture.signal[keep], exposure_s=capture.exposure_s[keep],
        pose=np.array([renumber[int(p)] for p in capture.pose[keep]]), clipped=capture.clipped[keep],
        poses=tuple(capture.poses[p] for p in poses),
        homographies=None if capture.homographies is None else capture.homographies[poses])


def receiver_coordinates(capture: Capture, scenes) -> np.ndarray:
    """The receiver-plane (s, t) [m] each value sees in each pose, (P, ny, nx, 2), NaN where its ray
    misses the receiver plane; from the homographies ("fiducials") or the posed camera's rays
    ("camera") to each pose's receiver (``scenes``: each pose's :class:`render.scene.Scene`)."""
    if capture.homographies is not None:
        return capture.receiver_st()
    out = []
    for scene in scenes:
        st, _, hits = pixel_to_receiver(capture.camera, scene.receiver, jnp.asarray(capture.x_px),
                                        jnp.asarray(capture.y_px))
        out.append(np.where(np.asarray(hits)[..., None], np.asarray(st, np.float64), np.nan))
    return np.stack(out)


def binned(capture: Capture, factor: int) -> Capture:
    """The capture with each ``factor`` x ``factor`` block of pixels summed into one value.

    Every block holds whole 2 x 2 CFA cells (``factor`` even), so each value
    mixes the colour channels in the same proportion; its response is the sum
    of its pixels' k_c a, and the model evaluates the radiance at the
    block's response-weighted centre (the colour channels' k_c differ, so
    this is not the geometric centre), where the error is second order in
    the block size (the radiance's curvature over the block). A block with
    any clipped or hot pixel is left out; :mod:`fit.binning` finds blocks with
    an edge inside. Rows and columns beyond the last whole block are dropped.

    Raises:
        CaptureError: ``factor`` not an even integer >= 2, or larger than the frame.
    """
    ny, nx = capture.signal.shape[1:]
    if capture.binning != 1:
        raise CaptureError(f"the capture is already binned ({capture.binning} px); bin the unbinned capture")
    if isinstance(factor, bool) or not isinstance(factor, (int, np.integer)) or factor < 2 or factor % 2:
        raise CaptureError(f"binning must be 1 or an even whole number of pixels (whole 2 x 2 Bayer cells), "
                           f"got {factor!r} px")
    if factor > min(nx, ny):
        raise CaptureError(f"binning {factor} px is larger than the {nx} x {ny} px frame")
    by, bx = ny // factor, nx // factor

    def blocks(array):  # (..., ny, nx) -> (..., by, bx, factor * factor)
        a = np.asarray(array)[..., :by * factor, :bx * factor]
        a = a.reshape(a.shape[:-2] + (by, factor, bx, factor))
        return np.moveaxis(a, -3, -2).reshape(a.shape[:-4] + (by, bx, factor * factor))

    response = blocks(capture.response)  # single pixels' responses (the capture is unbinned)
    block_response = response.sum(axis=-1)
    def centroid(coordinate):  # the response-weighted centre: the colour channels' responses differ
        return (blocks(coordinate) * response).sum(-1) / block_response

    return dataclasses.replace(
        capture, signal=blocks(capture.signal).sum(-1), clipped=blocks(capture.clipped).any(-1),
        hot=blocks(capture.hot).any(-1), x_px=centroid(capture.x_px), y_px=centroid(capture.y_px),
        response=block_response, peak_share=response.max(axis=-1) / block_response,
        binning=factor)


def _camera(camera_doc, mapping, resolution) -> PinholeCamera:
    """The posed pinhole camera; with fiducials, one with the given intrinsics in a stand-in pose
    (only its intrinsics are used)."""
    intrinsics = (camera_doc["focal_length_m"], camera_doc["sensor_size_m"], resolution)
    if mapping == "fiducials":
        return look_at([0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], *intrinsics, dtype=jnp.float64)
    for key in ("position_m", "look_at_m"):
        if camera_doc.get(key) is None:
            raise CaptureError(f"{CAPTURE_FILE}: camera.{key} is required with camera.pixel_mapping \"camera\" "
                               f"(or give fiducials and set camera.pixel_mapping to \"fiducials\")")
    return look_at(camera_doc["position_m"], camera_doc["look_at_m"], camera_doc.get("up") or [0.0, 0.0, 1.0],
                   *intrinsics, dtype=jnp.float64)


def _fiducial_homographies(document) -> np.ndarray:
    """Each pose's projective map pixel (x, y) -> receiver (s, t) [m] from its fiducials
    (pixel_xy -> receiver_st_m), estimated by scikit-image, (P, 3, 3)."""
    from skimage.transform import ProjectiveTransform  # only captures mapped by fiducials need it

    out = []
    for p, pose in enumerate(document["poses"]):
        fiducials = pose.get("fiducials") or []
        if len(fiducials) < MIN_FIDUCIALS:
            raise CaptureError(f"{CAPTURE_FILE}: poses[{p}].fiducials has {len(fiducials)} points; "
                               f"camera.pixel_mapping \"fiducials\" needs at least {MIN_FIDUCIALS} per pose")
        try:
            pixel = np.array([f["pixel_xy"] for f in fiducials], np.float64)
            st = np.array([f["receiver_st_m"] for f in fiducials], np.float64)
        except (KeyError, TypeError, ValueError):
            raise CaptureError(f"{CAPTURE_FILE}: poses[{p}].fiducials: each needs pixel_xy [px] and "
                               f"receiver_st_m [m], two numbers each") from None
        if pixel.shape != (len(fiducials), 2) or st.shape != pixel.shape or not np.all(np.isfinite(pixel + st)):
            raise CaptureError(f"{CAPTURE_FILE}: poses[{p}].fiducials: each needs pixel_xy [px] and "
                               f"receiver_st_m [m], two finite numbers each")
        transform = ProjectiveTransform.from_estimate(pixel, st)
        if not transform:
            raise CaptureError(f"{CAPTURE_FILE}: poses[{p}].fiducials: no projective transform fits them "
                               f"(three or more on one line?)")
        out.append(np.asarray(transform.params, np.float64))
    return np.stack(out)


def _document(directory: Path) -> dict:
    path = directory / CAPTURE_FILE
    if not directory.is_dir():
        raise CaptureError(f"capture directory not found: {directory}")
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CaptureError(f"{directory}: no {CAPTURE_FILE} (not a capture directory)") from None
    except (OSError, UnicodeDecodeError) as error:
        raise CaptureError(f"cannot read {path}: {error}") from None
    except json.JSONDecodeError as error:
        raise CaptureError(f"{path}: invalid JSON at line {error.lineno}, column {error.colno}: {error.msg}") from None
    if not isinstance(document, dict) or document.get("kind") != "shadowfit.capture":
        raise CaptureError(f"{path}: kind must be \"shadowfit.capture\", got {document.get('kind') if isinstance(document, dict) else document!r}")
    if document.get("format_version") != FORMAT_VERSION:
        raise CaptureError(f"{path}: format_version must be {FORMAT_VERSION}, got {document.get('format_version')!r}")
    for key in ("camera", "sensor", "optics", "poses", "frames"):
        if key not in document:
            raise CaptureError(f"{path}: {key} is required")
    return document


def _read_frame(directory, record, k, shape, pattern, sensor_doc):
    """(raw DN (ny, nx) float64, black level per pixel, exposure from the file or None)."""
    name = record.get("file")
    if not isinstance(name, str):
        raise CaptureError(f"{CAPTURE_FILE}: frames[{k}].file must be a file name, got {name!r}")
    path = directory / name
    if not path.is_file():
        raise CaptureError(f"{CAPTURE_FILE}: frames[{k}].file {name} not found in {directory}")
    suffix = path.suffix.lower()
    black = np.full(shape, float(sensor_doc["black_level_dn"]))
    exposure = None
    if suffix in RAW_SUFFIXES:
        try:
            with rawpy.imread(str(path)) as raw_file:
                raw = raw_file.raw_image_visible.copy()
                per_channel = np.asarray(raw_file.black_level_per_channel, float)
                cfa = "".join(chr(raw_file.color_desc[i]) for i in raw_file.raw_pattern.ravel())
                white = raw_file.white_level
                exposure = float(raw_file.other.shutter_speed) or None
                index = raw_file.raw_pattern  # (2, 2) indices into black_level_per_channel
        except rawpy.LibRawError as error:
            raise CaptureError(f"frames[{k}] {name}: cannot decode the raw file "
                               f"({type(error).__name__}: {error}); is it truncated or corrupted?") from None
        if cfa != pattern:
            raise CaptureError(f"frames[{k}] {name}: CFA pattern {cfa} disagrees with {CAPTURE_FILE} "
                               f"sensor.cfa_pattern {pattern}")
        if white != sensor_doc["white_level_dn"]:
            raise CaptureError(f"frames[{k}] {name}: white level {white} DN disagrees with {CAPTURE_FILE} "
                               f"sensor.white_level_dn {sensor_doc['white_level_dn']} DN")
        black = np.tile(per_channel[index], (shape[0] // 2, shape[1] // 2)) if raw.shape == shape else black
    elif suffix in (".tif", ".tiff"):
        from data_synth.tiff import read_linear_tiff  # tifffile only where TIFF frames are used

        try:
            raw = read_linear_tiff(path)
        except (ValueError, OSError) as error:
            raise CaptureError(f"frames[{k}] {name}: cannot read the TIFF ({error})") from None
    elif suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as data:
                raw = data["raw"]
        except (OSError, ValueError, KeyError) as error:
            raise CaptureError(f"frames[{k}] {name}: cannot read array 'raw' from the NPZ ({error})") from None
    else:
        raise CaptureError(f"frames[{k}] {name}: unknown frame format {suffix!r} "
                           f"(raw files LibRaw reads, .tif/.tiff, .npz)")
    if raw.shape != shape:
        raise CaptureError(f"frames[{k}] {name}: {raw.shape[1]} x {raw.shape[0]} px disagrees with {CAPTURE_FILE} "
                           f"camera.resolution_px {shape[1]} x {shape[0]} px")
    return raw.astype(np.float64), black, exposure


def _exposure(record, k, file_exposure) -> float:
    given = record.get("exposure_time_s")
    if given is None and file_exposure is None:
        raise CaptureError(f"frames[{k}] {record['file']}: no exposure time: give frames[{k}].exposure_time_s "
                           f"in {CAPTURE_FILE} (the file holds none)")
    if given is None:
        return file_exposure
    if isinstance(given, bool) or not isinstance(given, (int, float)) or not math.isfinite(given) or given <= 0:
        raise CaptureError(f"{CAPTURE_FILE}: frames[{k}].exposure_time_s must be > 0 s, got {given!r}")
    if file_exposure is not None and not math.isclose(given, file_exposure, rel_tol=EXPOSURE_RTOL):
        raise CaptureError(f"frames[{k}] {record['file']}: exposure time {file_exposure:.6g} s in the file disagrees "
                           f"with {CAPTURE_FILE} frames[{k}].exposure_time_s {given:.6g} s")
    return float(given)


def _illumination(directory, document, camera) -> np.ndarray:
    """Relative illumination a [1] of every pixel: cos^4 (from the intrinsics) times the flat field."""
    optics = document["optics"]
    x, y = pixel_centers(camera)
    flat = None
    if optics.get("flat_field"):
        try:
            flat = np.load(directory / optics["flat_field"], allow_pickle=False).astype(np.float64)
        except (OSError, ValueError) as error:
            raise CaptureError(f"{CAPTURE_FILE}: optics.flat_field {optics['flat_field']}: cannot read ({error})") from None
        if flat.shape != x.shape:
            raise CaptureError(f"{CAPTURE_FILE}: optics.flat_field has shape {flat.shape}, the frames {x.shape}")
    cos4 = optics.get("relative_illumination", "none") == "cos4"
    return np.asarray(relative_illumination(camera, x, y, cos4=cos4,
                                            flat_field=None if flat is None else jnp.asarray(flat)))


def hot_pixels(signal, exposure_s, pose, clipped, sensor: Sensor) -> np.ndarray:
    """Pixels with a dark signal: the intercept of DN against exposure time is far above 0.

    Per pose with at least two distinct unclipped exposures, each pixel's
    signal is fitted as a + b t by least squares; a hot pixel's extra charge
    does not scale with t, so a / sigma_a > HOT_PIXEL_Z marks it (sigma_a
    from the noise model at the pixel's mean signal). Poses with one
    exposure add nothing.

    Returns:
        (ny, nx) bool.
    """
    hot = np.zeros(signal.shape[1:], bool)
    gain, read = float(sensor.gain), float(sensor.read_noise)
    for p in np.unique(pose):
        frames = np.flatnonzero(pose == p)
        t = exposure_s[frames]
        if len(np.unique(t)) < 2:
            continue
        usable = ~clipped[frames]
        weights = usable.astype(float)
        count = weights.sum(axis=0)
        t_mean = (weights * t[:, None, None]).sum(axis=0) / np.maximum(count, 1)
        d = signal[frames]
        d_mean = (weights * d).sum(axis=0) / np.maximum(count, 1)
        dt = (t[:, None, None] - t_mean) * weights
        sxx = (dt * (t[:, None, None] - t_mean)).sum(axis=0)
        slope = (dt * (d - d_mean)).sum(axis=0) / np.where(sxx > 0, sxx, 1.0)
        intercept = d_mean - slope * t_mean
        variance = (np.maximum(d_mean, 0.0) * gain + read**2) / gain**2 + 1.0 / 12.0
        t2_mean = (weights * t[:, None, None] ** 2).sum(axis=0) / np.maximum(count, 1)
        sigma = np.sqrt(variance * t2_mean / np.where(sxx > 0, sxx, np.inf))
        enough = (count >= 2) & (sxx > 0)
        hot |= enough & (intercept > HOT_PIXEL_Z * sigma)
    return hot
