"""Load a capture directory: capture.json, the frames (DNG through rawpy, TIFF, NPZ) and pixel masks.

The raw values stay raw: per frame, the DN of every pixel, the black level
subtracted per CFA channel (and, with dark frames, the population's median
dark signal at the frame's exposure), with masks for clipped pixels (at or
near the white level) and for hot pixels (a dark signal far above the
population's: :mod:`fit.dark`). No HDR merge: the fitter weights every
unmasked pixel of every frame by the sensor's noise model.

Every problem is a :class:`CaptureError` with a one-line message naming
the file or field, the value and the unit. The formats are documented in
``docs/capture.md``.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import rawpy

from render.bayer import CFA_PATTERNS, cfa_channels
from render.camera import (PinholeCamera, intrinsic_matrix, look_at, pixel_centers, pixel_to_receiver,
                           receiver_homography)
from render.measurement import relative_illumination
from render.sensor import Sensor

from fit import camera_units as camera_units_
from fit import dark as dark_signal
from fit import lens
from fit import lens_uncertainty
from formats.scene_file import scene_from_dict

FORMAT_VERSION = 1
CAPTURE_FILE = "capture.json"
SATURATION_MARGIN_DN = 2.0  # DN: values within this of the white level count as clipped
EXPOSURE_RTOL = 1e-4  # [1]: file and capture.json exposure times must agree this well (files hold float32)
MAX_PSF_SIGMA_PX = 8.0  # px: a Gaussian lens PSF wider than this is a defocused capture or a unit mistake
MAX_PRNU_RMS = 0.1  # [1]: real sensors have 0.003 to 0.015; 10 % is not a calibrated sensor
PIXEL_MAPPINGS = ("camera", "fiducials")
OCCLUDED_VIEW_MARGIN_PX = 2  # px: pixels this close to an occluder's silhouette are left out (fiducial mapping)
MAX_MASK_MARGIN_PX = 50.0  # px: a wider margin around markers is a unit mistake
MIN_FIDUCIALS = 4  # a homography has 8 degrees of freedom, 2 per correspondence
RAW_SUFFIXES = (".dng", ".nef", ".cr2", ".cr3", ".arw", ".raf", ".orf", ".rw2", ".pef", ".srw")


PLACEHOLDER = {"radiance": 1.0, "intensity": 1.0, "albedo": 0.5, "size": [1.0, 1.0], "radius": 1.0}  # values of
# unknown fields in the pose scenes (the fitter's start scan replaces the free ones) [SI]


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
        psf_sigma_px: the lens PSF as a Gaussian of this sigma [px, raw
            pixels, also when binned: the unit of x_px, y_px]; 0 is none.
        prnu_rms: photo-response non-uniformity [1], the rms of the pixels'
            relative gain (of one raw pixel, also when binned: like the read
            noise, it is per pixel; a block of b x b pixels has about
            prnu_rms / b).
        dark_offset_dn: with dark frames, d_0 of each value [DN] (its
            pixels' sum when binned): the intercept of the dark signal
            d(t) = d_0 + r t, or with a single dark exposure the total dark
            signal at that exposure; else None.
        dark_rate_dn_per_s: with dark frames at two or more exposures, r of
            each value [DN/s]; else None.
        dark_exposure_s: the distinct dark-frame exposures [s]; () without.
        suspect: (ny, nx) bool, the part of ``hot`` that only the neighbour test found
            (:func:`fit.dark.neighbour_hot`): a model-free test, which also flags genuine small
            bright structure (a reference patch a few pixels wide is brighter than most of its
            same-channel neighbours). The fitter leaves them out of its first solve and readmits
            those the fitted model explains (:mod:`fit.outliers`); None: none.
        camera_units: with ``sensor.responsivity`` null, the channel balance b_c = k_c / k_G
            measured from the frames (:mod:`fit.camera_units`): ``response`` then holds g b_c a, and
            the fitted radiance is the green channel's C_G = k_G L / g [DN/s]; None with a known
            responsivity.
        excluded: (F, ny, nx) bool, values left out of every use for what they see: the printed
            markers of capture.json's ``markers`` layout (their squares grown by
            ``markers_mask_margin_px``, mapped by each pose's homography); None: none.
        distortion: capture.json's ``camera.distortion`` as a
            :class:`render.distortion.LensDistortion` (NumPy float64), or None: a value at sensor
            coordinates (x_px, y_px) sees the ideal camera's ray through their undistortion
            (:meth:`ideal_values`); the homographies map ideal pixels to the receiver.
        distortion_covariance: capture.json's ``camera.distortion_covariance`` as (names,
            covariance (K, K)), the lens calibration's uncertainty the fit carries into its
            errors (:mod:`fit.lens_uncertainty`); None: the coefficients are taken as exact.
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
    psf_sigma_px: float = 0.0
    prnu_rms: float = 0.0
    dark_offset_dn: np.ndarray | None = None
    dark_rate_dn_per_s: np.ndarray | None = None
    dark_exposure_s: tuple = ()
    suspect: np.ndarray | None = None
    camera_units: camera_units_.ChannelBalance | None = None
    excluded: np.ndarray | None = None
    distortion: object = None
    distortion_covariance: tuple | None = None

    def ideal_values(self, x=None, y=None):
        """(x_i, y_i, shape) of the values (or of sensor coordinates x, y [px]) in the ideal image:
        their undistorted centres [px] and footprint shapes d(ideal)/d(sensor) (..., 2, 2); the
        coordinates themselves and None without a lens distortion (:func:`fit.lens.ideal_footprints`);
        the values' own are computed once per capture."""
        if x is None and y is None:
            return self._ideal_values
        return lens.ideal_footprints(self.distortion, self.x_px if x is None else x, self.y_px if y is None else y)

    @functools.cached_property
    def _ideal_values(self):
        return lens.ideal_footprints(self.distortion, self.x_px, self.y_px)  # a new capture (replace) starts anew

    def pose_scenes(self, fill: dict | None = None) -> tuple:
        """Every pose's :class:`render.scene.Scene` (float64), its unknown (null) fields set from
        ``fill`` ({"receiver.albedo": 0.5, ...}) or else ``PLACEHOLDER``; parsed and validated once
        per capture and fill (capture.json was validated on load; the fitter takes these pytrees)."""
        key = json.dumps(fill or {}, sort_keys=True)
        cache = self._parsed_scenes
        if key not in cache:
            fill = dict(fill or {})
            scenes = []
            for data in self.poses:
                scenes.append(scene_from_dict(_filled(data, self.unknown, fill))[0])
            cache[key] = tuple(scenes)
        return cache[key]

    @functools.cached_property
    def _parsed_scenes(self) -> dict:
        return {}  # a new capture (dataclasses.replace: other poses) starts empty

    def dark_signal_dn(self, exposure_s: float) -> np.ndarray | None:
        """Each value's dark signal d(t) [DN] at ``exposure_s`` [s] from the dark frames (the raw
        dark signal, of which the loader subtracted only the population median); None without
        dark frames.

        Raises:
            CaptureError: the dark frames do not cover ``exposure_s`` (:meth:`fit.dark.DarkSignal.covers`).
        """
        if self.dark_offset_dn is None:
            return None
        dark = dark_signal.DarkSignal(self.dark_offset_dn, self.dark_rate_dn_per_s, self.dark_exposure_s,
                                      np.zeros(self.dark_offset_dn.shape, bool))
        if not dark.covers(exposure_s):
            raise CaptureError(_not_covered(exposure_s, dark))
        return dark.at(exposure_s)

    @property
    def usable(self) -> np.ndarray:
        """(F, ny, nx) bool: values the fit uses (neither clipped nor hot nor excluded)."""
        usable = ~self.clipped & ~self.hot[None]
        return usable if self.excluded is None else usable & ~self.excluded

    @property
    def pixels_per_value(self) -> int:
        return self.binning**2

    def receiver_st(self) -> np.ndarray | None:
        """With "fiducials", the receiver-plane (s, t) [m] each value sees in each pose,
        (P, ny, nx, 2); else None."""
        if self.homographies is None:
            return None
        x, y, _ = self.ideal_values()
        points = np.stack([x, y, np.ones_like(x)], axis=-1)
        mapped = np.einsum("pij,...j->p...i", self.homographies, points)
        return mapped[..., :2] / mapped[..., 2:]


def load_capture(directory, binning: int = 1) -> Capture:
    """Read and check a capture directory.

    Args:
        directory: the capture directory (docs/capture.md).
        binning: 1, or an even b: sum b x b blocks of pixels (:func:`binned`).

    Raises:
        CaptureError: a missing or malformed capture.json, a frame or dark
            frame that cannot be decoded (truncated or corrupted), one whose
            size, CFA pattern, levels or exposure time disagree with
            capture.json, a missing exposure time, light exposures the dark
            frames do not cover, optics.psf_sigma_px or sensor.prnu_rms out
            of range, or a capture in which every pixel is clipped.
    """
    directory = Path(directory)
    document = _document(directory)
    camera_doc, sensor_doc = document["camera"], document["sensor"]
    nx, ny = camera_doc["resolution_px"]
    pattern = sensor_doc["cfa_pattern"]
    if pattern not in CFA_PATTERNS:
        raise CaptureError(f"{CAPTURE_FILE}: sensor.cfa_pattern must be one of {', '.join(CFA_PATTERNS)}, got {pattern!r}")
    white = float(sensor_doc["white_level_dn"])
    psf_sigma = _bounded(document["optics"], "optics", "psf_sigma_px", "px", 0.0, MAX_PSF_SIGMA_PX, True,
                         f" (a Gaussian lens PSF wider than {MAX_PSF_SIGMA_PX:g} px is a defocused capture or "
                         f"a unit mistake: sigma is in pixels)")
    prnu = _bounded(sensor_doc, "sensor", "prnu_rms", "", 0.0, MAX_PRNU_RMS, False,
                    " (a fraction of the signal [1]: 0.005 is 0.5 %)")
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
    dark = _dark_frames(directory, document, (ny, nx), pattern, sensor_doc, white, exposure_s)
    dark_hot = np.zeros((ny, nx), bool)
    if dark is not None:
        dark_hot, levels = dark_signal.dark_frame_hot(dark, exposure_s)
        signal = signal - np.stack([dark_signal.level_for(levels, t) for t in exposure_s])
    responsivity = _responsivity(sensor_doc)
    sensor = Sensor(
        responsivity=jnp.asarray(np.ones(3) if responsivity is None else responsivity, jnp.float64),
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
    try:
        distortion = lens.from_document(camera_doc.get("distortion"), camera)
        distortion_covariance = lens_uncertainty.covariance_from_document(camera_doc.get("distortion_covariance"),
                                                                          camera_doc.get("distortion"))
    except (lens.LensError, lens_uncertainty.LensCovarianceError) as error:
        raise CaptureError(f"{CAPTURE_FILE}: {error}") from None
    offset_hot = dark_signal.intercept_hot(signal, exposure_s, pose, clipped, sensor) | dark_hot
    neighbour_hot = dark_signal.neighbour_hot(signal, exposure_s, clipped, sensor, prnu)
    hot = offset_hot | neighbour_hot
    x, y = (np.asarray(a, np.float64) for a in pixel_centers(camera))
    balance = None
    if responsivity is None:  # camera units: k_c = g b_c, b_c measured (fit/camera_units.py)
        try:
            balance = camera_units_.channel_balance(signal, ~clipped & ~hot[None], pattern, float(sensor.gain))
        except camera_units_.BalanceError as error:
            raise CaptureError(f"{CAPTURE_FILE}: sensor.responsivity is null: {error}") from None
        responsivity = float(sensor.gain) * balance.ratio
        sensor = dataclasses.replace(sensor, responsivity=jnp.asarray(responsivity, jnp.float64))
    response = (np.asarray(responsivity)[cfa_channels(pattern, (ny, nx))]
                * _illumination(directory, document, camera, distortion))
    homographies = _fiducial_homographies(document, distortion) if mapping == "fiducials" else None
    capture = Capture(
        directory=directory, document=document, signal=signal, exposure_s=exposure_s, pose=pose,
        clipped=clipped, hot=hot, camera=camera, sensor=sensor, x_px=x, y_px=y, response=response,
        peak_share=np.ones_like(response), poses=tuple(p["scene"] for p in document["poses"]),
        unknown=tuple(document.get("unknown", ())), pixel_mapping=mapping,
        homographies=homographies,
        psf_sigma_px=psf_sigma, prnu_rms=prnu,
        dark_offset_dn=None if dark is None else dark.offset_dn,
        dark_rate_dn_per_s=None if dark is None else dark.rate_dn_per_s,
        dark_exposure_s=() if dark is None else dark.exposure_s,
        suspect=neighbour_hot & ~offset_hot, camera_units=balance,
        excluded=_excluded(document, pose, (ny, nx), homographies, camera, distortion),
        distortion=distortion, distortion_covariance=distortion_covariance,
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
    x, y, _ = capture.ideal_values()
    for scene in scenes:
        st, _, hits = pixel_to_receiver(capture.camera, scene.receiver, jnp.asarray(x), jnp.asarray(y))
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
    The dark-signal maps are summed like the signal; ``psf_sigma_px`` and
    ``prnu_rms`` stay per raw pixel (see :class:`Capture`).

    A binned capture (binning b) can be binned again: each ``factor`` x ``factor`` block of its
    values becomes one value of binning b x factor (any whole ``factor`` >= 2: its values hold
    whole Bayer cells already), the same as binning the raw frames by b x factor.

    Raises:
        CaptureError: ``factor`` not an even integer >= 2 (an integer >= 2 for a binned capture),
            or larger than the frame.
    """
    ny, nx = capture.signal.shape[1:]
    whole = not isinstance(factor, bool) and isinstance(factor, (int, np.integer)) and factor >= 2
    if capture.binning == 1 and not (whole and factor % 2 == 0):
        raise CaptureError(f"binning must be 1 or an even whole number of pixels (whole 2 x 2 Bayer cells), "
                           f"got {factor!r} px")
    if capture.binning != 1 and not whole:
        raise CaptureError(f"binning a binned capture again needs a whole factor >= 2, got {factor!r}")
    if factor > min(nx, ny):
        raise CaptureError(f"binning {factor} px is larger than the {nx} x {ny} px frame")
    by, bx = ny // factor, nx // factor

    def blocks(array):  # (..., ny, nx) -> (..., by, bx, factor * factor)
        a = np.asarray(array)[..., :by * factor, :bx * factor]
        a = a.reshape(a.shape[:-2] + (by, factor, bx, factor))
        return np.moveaxis(a, -3, -2).reshape(a.shape[:-4] + (by, bx, factor * factor))

    response = blocks(capture.response)  # the values' responses (single pixels' when unbinned)
    block_response = response.sum(axis=-1)
    peak = blocks(capture.peak_share * capture.response).max(axis=-1)  # the brightest single pixel's response
    def centroid(coordinate):  # the response-weighted centre: the colour channels' responses differ
        return (blocks(coordinate) * response).sum(-1) / block_response

    def summed(array):
        return None if array is None else blocks(array).sum(-1)

    return dataclasses.replace(
        capture, signal=blocks(capture.signal).sum(-1), clipped=blocks(capture.clipped).any(-1),
        dark_offset_dn=summed(capture.dark_offset_dn), dark_rate_dn_per_s=summed(capture.dark_rate_dn_per_s),
        hot=blocks(capture.hot).any(-1), x_px=centroid(capture.x_px), y_px=centroid(capture.y_px),
        suspect=None if capture.suspect is None else (
            blocks(capture.hot).any(-1) & ~blocks(capture.hot & ~capture.suspect).any(-1)),
        response=block_response, peak_share=peak / block_response,
        excluded=None if capture.excluded is None else blocks(capture.excluded).any(-1),
        binning=capture.binning * factor)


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


def _excluded(document, frame_pose, shape, homographies, camera, distortion=None) -> np.ndarray | None:
    """(F, ny, nx) bool: pixels that see a printed marker, and with the fiducial mapping those whose
    line of sight an occluder hides (:func:`hidden_by_occluders`); None where there are neither."""
    markers = _marker_pixels(document, frame_pose, shape, homographies, camera, distortion)
    if homographies is None or not any(p["scene"].get("occluders") for p in document["poses"]):
        return markers
    unknown = document.get("unknown", ())
    hidden = np.stack([hidden_by_occluders(homographies[p], camera, _filled(pose_doc["scene"], unknown), shape,
                                           distortion=distortion)
                       for p, pose_doc in enumerate(document["poses"])])[np.asarray(frame_pose)]
    return hidden if markers is None else markers | hidden


def camera_center_from_homography(receiver_from_pixel, camera) -> np.ndarray:
    """The centre of projection in receiver-plane coordinates (s, t, n) [m], n > 0 on the lit side.

    The pixel-from-receiver homography is H ~ K [r1 r2 t] (Zhang 2000, section 2.3: r1, r2 the
    receiver's u and v axes and t its origin in camera coordinates), so with the intrinsics K,
    [r1 r2 t] = K^-1 H / |K^-1 h1| (sign such that the receiver lies in front, t_z > 0), r3 =
    r1 x r2 after orthonormalising (r1, r2), and the camera centre is -R^T t.

    References:
        Z. Zhang, "A flexible new technique for camera calibration", IEEE TPAMI 22 (2000) 1330.
    """
    K = np.asarray(intrinsic_matrix(camera), np.float64)
    H = np.linalg.inv(np.asarray(receiver_from_pixel, np.float64))
    M = np.linalg.solve(K, H)
    M = M / (0.5 * (np.linalg.norm(M[:, 0]) + np.linalg.norm(M[:, 1])))
    if M[2, 2] < 0:
        M = -M
    u, _, vt = np.linalg.svd(M[:, :2], full_matrices=False)
    r12 = u @ vt  # the nearest orthonormal pair
    R = np.column_stack([r12, np.cross(r12[:, 0], r12[:, 1])])
    center = -R.T @ M[:, 2]
    return center if center[2] > 0 else center * np.array([1.0, 1.0, -1.0])


def hidden_by_occluders(receiver_from_pixel, camera, scene_doc, shape, margin_px: int = OCCLUDED_VIEW_MARGIN_PX,
                        distortion=None):
    """(ny, nx) bool: pixels whose line of sight to the receiver point the fiducial homography maps
    them to is blocked by an occluder, seen from the camera centre the homography and the
    intrinsics give (:func:`camera_center_from_homography`), grown by ``margin_px`` pixels (the
    centre's error with approximate intrinsics, and the footprint). With a lens ``distortion``
    the homography maps the pixels' undistorted centres."""
    from scipy.ndimage import binary_dilation
    from render.raytrace import visible

    scene = scene_from_dict(scene_doc)[0]
    receiver = scene.receiver
    s, t, n = camera_center_from_homography(receiver_from_pixel, camera)
    center = np.asarray(receiver.origin) + s * np.asarray(receiver.u_axis) + t * np.asarray(receiver.v_axis) \
        + n * np.asarray(receiver.normal)
    ny, nx = shape
    x, y = np.meshgrid(np.arange(nx, dtype=np.float64), np.arange(ny, dtype=np.float64), indexing="xy")
    x, y, _ = lens.ideal_footprints(distortion, x, y)
    mapped = np.stack([x, y, np.ones_like(x)], axis=-1) @ np.asarray(receiver_from_pixel, np.float64).T
    st = mapped[..., :2] / mapped[..., 2:]
    points = (np.asarray(receiver.origin) + st[..., :1] * np.asarray(receiver.u_axis)
              + st[..., 1:] * np.asarray(receiver.v_axis))
    seen = np.asarray(visible(scene.occluders, jnp.asarray(np.broadcast_to(center, points.shape)),
                              jnp.asarray(points)))
    hidden = ~seen
    return binary_dilation(hidden, iterations=margin_px) if margin_px > 0 and hidden.any() else hidden


def _marker_pixels(document, frame_pose, shape, homographies, camera, distortion=None) -> np.ndarray | None:
    """(F, ny, nx) bool: the pixels that see a printed marker (capture.json ``markers``), or None."""
    layout_doc = document.get("markers")
    if layout_doc is None:
        return None
    from fit import markers  # only captures with markers need OpenCV's dictionaries

    try:
        layout = markers.as_layout(layout_doc)
    except ValueError as error:
        raise CaptureError(f"{CAPTURE_FILE}: {error}") from None
    margin = document.get("markers_mask_margin_px", markers.DEFAULT_MASK_MARGIN_PX)
    if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not 0.0 <= margin <= MAX_MASK_MARGIN_PX:
        raise CaptureError(f"{CAPTURE_FILE}: markers_mask_margin_px must be a number from 0 to "
                           f"{MAX_MASK_MARGIN_PX:g} px, got {margin!r}")
    per_pose = []
    for p, pose_doc in enumerate(document["poses"]):
        if homographies is not None:
            receiver_from_pixel = homographies[p]
        else:
            receiver = scene_from_dict(_filled(pose_doc["scene"], document.get("unknown", ())))[0].receiver
            receiver_from_pixel = np.linalg.inv(np.asarray(receiver_homography(camera, receiver), np.float64))
        per_pose.append(markers.marker_mask(receiver_from_pixel, layout, shape, float(margin), distortion=distortion))
    return np.stack([per_pose[p] for p in frame_pose])


def _filled(scene_doc, unknown, fill: dict | None = None) -> dict:
    """A copy of a pose scene with its unknown (null) fields set from ``fill`` or else ``PLACEHOLDER``."""
    data = copy.deepcopy(scene_doc)
    for name in unknown:
        section, field = name.split(".", 1)
        if data[section].get(field) is None:
            data[section][field] = (fill or {}).get(name, PLACEHOLDER.get(field))
    return data


def _responsivity(sensor_doc) -> np.ndarray | None:
    """sensor.responsivity [e-/(W m^-2 sr^-1 s)], (3,), or None where it is null (camera units)."""
    if "responsivity" not in sensor_doc:
        raise CaptureError(f"{CAPTURE_FILE}: sensor.responsivity is required: k_R, k_G, k_B "
                           f"[e-/(W m^-2 sr^-1 s)], or null for a camera of unknown absolute response")
    value = sensor_doc["responsivity"]
    if value is None:
        return None
    try:
        k = np.array(value, np.float64)
    except (TypeError, ValueError):
        k = None
    if k is None or k.shape != (3,) or not np.all(np.isfinite(k)) or np.any(k <= 0):
        raise CaptureError(f"{CAPTURE_FILE}: sensor.responsivity must be three numbers > 0 "
                           f"e-/(W m^-2 sr^-1 s) (k_R, k_G, k_B), or null for a camera of unknown "
                           f"absolute response (camera units), got {value!r}")
    return k


def _fiducial_homographies(document, distortion=None) -> np.ndarray:
    """Each pose's projective map pixel (x, y) -> receiver (s, t) [m] from its fiducials
    (pixel_xy -> receiver_st_m): scikit-image's normalised DLT, then least squares on the pixel
    residuals (:func:`fit.mapping_uncertainty.homography_fit`), (P, 3, 3). With a lens
    ``distortion`` the fiducials' (sensor) pixels are undistorted first: the map is from the
    ideal image."""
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
        pixel = lens.undistort_pixels(distortion, pixel)
        transform = ProjectiveTransform.from_estimate(pixel, st)
        if not transform:
            raise CaptureError(f"{CAPTURE_FILE}: poses[{p}].fiducials: no projective transform fits them "
                               f"(three or more on one line?)")
        # refined by least squares on the pixel residuals (the DLT minimises an algebraic error)
        from fit.mapping_uncertainty import homography_fit

        refined = homography_fit(st, pixel).pixel_from_receiver
        out.append(np.linalg.inv(refined) / np.linalg.inv(refined)[2, 2])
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


def _read_frame(directory, record, k, shape, pattern, sensor_doc, label="frames"):
    """(raw DN (ny, nx) float64, black level per pixel, exposure from the file or None); ``label``
    names the list in messages ("frames" or "dark_frames")."""
    if not isinstance(record, dict):
        raise CaptureError(f"{CAPTURE_FILE}: {label}[{k}] must be an object with file and exposure_time_s [s], "
                           f"got {record!r}")
    name = record.get("file")
    if not isinstance(name, str):
        raise CaptureError(f"{CAPTURE_FILE}: {label}[{k}].file must be a file name, got {name!r}")
    path = directory / name
    if not path.is_file():
        raise CaptureError(f"{CAPTURE_FILE}: {label}[{k}].file {name} not found in {directory}")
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
            raise CaptureError(f"{label}[{k}] {name}: cannot decode the raw file "
                               f"({type(error).__name__}: {error}); is it truncated or corrupted?") from None
        if cfa != pattern:
            raise CaptureError(f"{label}[{k}] {name}: CFA pattern {cfa} disagrees with {CAPTURE_FILE} "
                               f"sensor.cfa_pattern {pattern}")
        if white != sensor_doc["white_level_dn"]:
            raise CaptureError(f"{label}[{k}] {name}: white level {white} DN disagrees with {CAPTURE_FILE} "
                               f"sensor.white_level_dn {sensor_doc['white_level_dn']} DN")
        black = np.tile(per_channel[index], (shape[0] // 2, shape[1] // 2)) if raw.shape == shape else black
    elif suffix in (".tif", ".tiff"):
        from data_synth.tiff import read_linear_tiff  # tifffile only where TIFF frames are used

        try:
            raw = read_linear_tiff(path)
        except (ValueError, OSError) as error:
            raise CaptureError(f"{label}[{k}] {name}: cannot read the TIFF ({error})") from None
    elif suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as data:
                raw = data["raw"]
        except (OSError, ValueError, KeyError) as error:
            raise CaptureError(f"{label}[{k}] {name}: cannot read array 'raw' from the NPZ ({error})") from None
    else:
        raise CaptureError(f"{label}[{k}] {name}: unknown frame format {suffix!r} "
                           f"(raw files LibRaw reads, .tif/.tiff, .npz)")
    if raw.shape != shape:
        raise CaptureError(f"{label}[{k}] {name}: {raw.shape[1]} x {raw.shape[0]} px disagrees with {CAPTURE_FILE} "
                           f"camera.resolution_px {shape[1]} x {shape[0]} px")
    return raw.astype(np.float64), black, exposure


def _exposure(record, k, file_exposure, label="frames") -> float:
    given = record.get("exposure_time_s")
    if given is None and file_exposure is None:
        raise CaptureError(f"{label}[{k}] {record['file']}: no exposure time: give {label}[{k}].exposure_time_s "
                           f"in {CAPTURE_FILE} (the file holds none)")
    if given is None:
        return file_exposure
    if isinstance(given, bool) or not isinstance(given, (int, float)) or not math.isfinite(given) or given <= 0:
        raise CaptureError(f"{CAPTURE_FILE}: {label}[{k}].exposure_time_s must be > 0 s, got {given!r}")
    if file_exposure is not None and not math.isclose(given, file_exposure, rel_tol=EXPOSURE_RTOL):
        raise CaptureError(f"{label}[{k}] {record['file']}: exposure time {file_exposure:.6g} s in the file "
                           f"disagrees with {CAPTURE_FILE} {label}[{k}].exposure_time_s {given:.6g} s")
    return float(given)


def _bounded(section, section_name, key, unit, low, high, high_inclusive, why) -> float:
    """``section[key]``, a finite number in [low, high] (or [low, high)); absent or null: ``low``."""
    value = section.get(key)
    if value is None:
        return float(low)
    unit_text = f" {unit}" if unit else ""
    bound = f"<= {high:g}{unit_text}" if high_inclusive else f"< {high:g}{unit_text}"
    in_range = (not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
                and value >= low and (value <= high if high_inclusive else value < high))
    if not in_range:
        raise CaptureError(f"{CAPTURE_FILE}: {section_name}.{key} must be >= {low:g}{unit_text} and {bound}"
                           f"{why}, got {value!r}")
    return float(value)


def _dark_frames(directory, document, shape, pattern, sensor_doc, white, light_exposure_s):
    """The dark frames' fitted :class:`fit.dark.DarkSignal`, or None without dark frames.

    Raises:
        CaptureError: a malformed record or frame (as for the light frames), or a light frame
            whose exposure the dark frames do not cover.
    """
    records = document.get("dark_frames")
    if records is None or records == []:
        return None
    if not isinstance(records, list):
        raise CaptureError(f"{CAPTURE_FILE}: dark_frames must be a list of {{file, exposure_time_s [s]}}, "
                           f"got {records!r}")
    frames, exposures, clipped = [], [], []
    for k, record in enumerate(records):
        raw, black, file_exposure = _read_frame(directory, record, k, shape, pattern, sensor_doc, "dark_frames")
        exposures.append(_exposure(record, k, file_exposure, "dark_frames"))
        frames.append(raw - black)
        clipped.append(raw >= white - SATURATION_MARGIN_DN)
    dark = dark_signal.fit_dark_frames(np.stack(frames), np.array(exposures), np.stack(clipped))
    for k, t in enumerate(light_exposure_s):
        if not dark.covers(float(t)):
            raise CaptureError(f"{CAPTURE_FILE}: frames[{k}]: {_not_covered(float(t), dark)}")
    return dark


def _not_covered(exposure_s, dark) -> str:
    given = ", ".join(f"{t:g}" for t in dark.exposure_s)
    return (f"exposure {exposure_s:g} s is not covered by dark_frames (exposures {given} s): give dark frames "
            f"at {exposure_s:g} s, or at two or more exposures (the line d_0 + r t then applies up to "
            f"{dark_signal.DARK_EXTRAPOLATION:g} x the longest)")


def relative_illumination_of(capture: Capture):
    """callable(distortion) -> the cos^4 relative illumination (ny, nx) [1] at the values' centres
    through a lens of that distortion (with its footprints' area ratio; :func:`_illumination`
    without the flat field, which does not depend on the lens); ones where capture.json's
    ``optics.relative_illumination`` is not "cos4"."""
    cos4 = capture.document["optics"].get("relative_illumination", "none") == "cos4"

    def at(distortion) -> np.ndarray:
        if not cos4:
            return np.ones(capture.x_px.shape)
        x, y, shape = lens.ideal_footprints(distortion, capture.x_px, capture.y_px)
        return np.asarray(relative_illumination(capture.camera, jnp.asarray(x), jnp.asarray(y), cos4=True,
                                                footprint_shape=None if shape is None else jnp.asarray(shape)))

    return at


def _illumination(directory, document, camera, distortion=None) -> np.ndarray:
    """Relative illumination a [1] of every pixel: cos^4 (from the intrinsics, of the pixel's ideal
    ray, times its footprint's area ratio with a lens distortion) times the flat field."""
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
    x, y, shape = lens.ideal_footprints(distortion, np.asarray(x), np.asarray(y))
    return np.asarray(relative_illumination(camera, jnp.asarray(x), jnp.asarray(y), cos4=cos4,
                                            footprint_shape=None if shape is None else jnp.asarray(shape),
                                            flat_field=None if flat is None else jnp.asarray(flat)))
