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
from render.camera import PinholeCamera, look_at, pixel_centers
from render.measurement import relative_illumination
from render.sensor import Sensor

FORMAT_VERSION = 1
CAPTURE_FILE = "capture.json"
SATURATION_MARGIN_DN = 2.0  # DN: values within this of the white level count as clipped
EXPOSURE_RTOL = 1e-4  # [1]: file and capture.json exposure times must agree this well (files hold float32)
HOT_PIXEL_Z = 8.0  # [1]: a dark-signal intercept this many standard errors above 0 marks a hot pixel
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
        camera: the pinhole camera.
        sensor: the sensor (gain, read noise, levels, responsivity).
        channel: colour channel of each pixel (0, 1, 2 = R, G, B), (ny, nx).
        illumination: relative illumination a of each pixel [1], (ny, nx).
        poses: each pose's scene dictionary, unknown fields null.
        unknown: the fields capture.json marks unknown.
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
    channel: np.ndarray
    illumination: np.ndarray
    poses: tuple
    unknown: tuple

    @property
    def usable(self) -> np.ndarray:
        """(F, ny, nx) bool: pixels the fit uses (neither clipped nor hot)."""
        return ~self.clipped & ~self.hot[None]


def load_capture(directory) -> Capture:
    """Read and check a capture directory.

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
    camera = look_at(camera_doc["position_m"], camera_doc["look_at_m"], camera_doc["up"],
                     camera_doc["focal_length_m"], camera_doc["sensor_size_m"], (nx, ny), dtype=jnp.float64)
    hot = hot_pixels(signal, exposure_s, pose, clipped, sensor)
    return Capture(
        directory=directory, document=document, signal=signal, exposure_s=exposure_s, pose=pose,
        clipped=clipped, hot=hot, camera=camera, sensor=sensor, channel=cfa_channels(pattern, (ny, nx)),
        illumination=_illumination(directory, document, camera), poses=tuple(p["scene"] for p in document["poses"]),
        unknown=tuple(document.get("unknown", ())),
    )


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
