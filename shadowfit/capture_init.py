"""``shadowfit capture init``: a capture directory from a folder of RAW photos and a SETUP.json.

What the photographer measured with a tape is in SETUP.json (:mod:`formats.setup_file`); what
the camera knows is in the files (exposure, ISO, f-number, focal length, make and model, size,
CFA pattern, levels: :mod:`formats.raw_metadata`); the rest is measured from the frames:

* the pixel-to-receiver homography of every pose from its printed ArUco markers
  (:func:`fit.markers.pose_markers`: detected, never typed), written as the pose's fiducials
  (every used marker corner: its detected pixel position and its receiver-plane coordinates) with
  ``camera.pixel_mapping: "fiducials"``; the markers' own pixels are left out of the fit by the
  loader (capture.json ``markers``);
* the conversion gain and read noise by photon transfer where SETUP.json does not give them
  (:func:`fit.photon_transfer.estimate_gain`: pairs of frames of one pose);
* the intrinsics for the cos^4 falloff and the occluded-view mask: the focal length in pixels
  from the markers' homographies (:mod:`fit.intrinsics`, Zhang's constraints) where they
  determine it to 1 %, else from the EXIF focal length and focal-plane resolution (or
  SETUP.json's camera section); both are recorded;
* the lens distortion (SETUP.json ``lens``): calibrated from photos of a printed marker board
  (:func:`fit.lens_calibration.calibrate_lens`, OpenCV's calibrateCamera), whose focal length
  in pixels is then the one used, or given as coefficients; written as ``camera.distortion``,
  and the detected marker corners are undistorted before each pose's homography;
* the PRNU from the frames' smooth regions (:mod:`fit.prnu`) where SETUP.json does not give it;
* the responsivity stays null unless SETUP.json gives it: the fit then reports the emission in
  camera units (:mod:`fit.camera_units`).

Nothing is written unless everything checks: the directory is built beside the target and
renamed into place. Every problem is an :class:`InitError` (or a SetupError / RawFileError /
MarkerError) with a one-line message naming the file or field.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from formats.marker_layout import corners_st
from formats.raw_metadata import RawFileError, read_raw_mosaic
from formats.setup_file import DISTORTION_KEYS, SERIES_UNITS, load_setup
from render.bayer import CFA_PATTERNS

MARKERS_FOCAL_RTOL = 0.01  # [1]: the markers' focal length is used where its standard error is below this share
NOMINAL_PITCH_M = 1e-6  # m: the pixel pitch written where no file or setup gives one (only f / pitch is used)
PHOTON_TRANSFER_CROP_PX = 1024  # px: photon transfer uses at most the central 1024 x 1024 px (1 M pixels per frame;
# bench/photon_transfer.py: 0.18 % gain scatter at 512 x 384 and 3.8 s; a whole 24 MP bracket would take minutes and GBs)
EXPOSURE_RTOL = 1e-3  # [1]: a file's exposure and SETUP.json's must agree this well (1/3 s vs 0.333 s passes)
SATURATION_MARGIN_DN = 2.0  # DN: as fit.capture_file
FORMAT_VERSION = 1


class InitError(ValueError):
    """The photos and the setup cannot make a capture; the message is one line."""


def init_capture(photos, setup_path, output, force: bool = False, say=None) -> dict:
    """Write a capture directory at ``output`` from RAW ``photos`` and ``setup_path`` (SETUP.json).

    Args:
        photos: paths of the RAW files (light and dark frames), in any order: SETUP.json's
            ``poses[p].photos`` and ``dark_photos`` name them (by file name).
        setup_path: the SETUP.json.
        output: the capture directory to write (must not exist unless ``force``).
        force: replace ``output`` if it exists.
        say: optional callable(str) for progress lines.

    Returns:
        The capture.json document written.
    """
    say = say or (lambda message: None)
    output = Path(output)
    if output.exists() and not force:
        raise InitError(f"-o/--output {output} exists (give --force to replace it)")
    setup = load_setup(setup_path)
    by_name = _photos_by_name(photos)
    wanted = ([name for pose in setup.poses for name in pose.photos] + list(setup.dark_photos)
              + list(setup.lens.get("calibration_photos", ())))
    for name in wanted:
        if name not in by_name:
            raise InitError(f"{setup_path}: photo {name} is not among the {len(by_name)} photos given")
    extra = sorted(set(by_name) - set(wanted))
    if extra:
        raise InitError(f"{by_name[extra[0]]}: not in {setup_path} (list it under a pose's photos or dark_photos)")
    frames, first = [], None
    for pose in setup.poses:
        for k, name in enumerate(pose.photos):
            mosaic, meta = read_raw_mosaic(by_name[name])
            first = _consistent(meta, first, by_name[name])
            if pose.exposures_s is not None:
                stated = pose.exposures_s[k]
                if abs(meta.exposure_time_s - stated) > EXPOSURE_RTOL * stated:
                    raise InitError(f"{by_name[name]}: exposure {meta.exposure_time} s = {meta.exposure_time_s:.6g} s "
                                    f"in the file disagrees with {setup_path} poses[{pose.index}].exposures_s[{k}] = "
                                    f"{stated:g} s")
            frames.append((pose.index, name, mosaic, meta))
    darks = []
    for name in setup.dark_photos:
        mosaic, meta = read_raw_mosaic(by_name[name])
        first = _consistent(meta, first, by_name[name])
        darks.append((name, mosaic, meta))
    say(f"read {len(frames)} frames in {len(setup.poses)} poses and {len(darks)} dark frames: "
        f"{first.make} {first.model}, {first.width_px} x {first.height_px} px, {first.cfa_pattern}")
    black = float(np.mean(first.black_level_dn))
    white = float(first.white_level_dn)
    camera, intrinsics = _intrinsics(setup, first, setup_path)
    psf = float(setup.optics.get("psf_sigma_px", 0.0))
    calibration, coefficients = None, setup.lens.get("distortion")
    if "calibration_photos" in setup.lens:
        calibration = _calibrate_lens(setup, by_name, first, camera, psf, say)
        camera, intrinsics = _calibrated_intrinsics(camera, intrinsics, calibration, first)
        coefficients = dict(zip(DISTORTION_KEYS, calibration.coefficients))
    from fit.markers import as_layout, pose_markers  # OpenCV only here

    layout = as_layout(setup.markers)
    detected = []
    for pose in setup.poses:
        members = [f for f in frames if f[0] == pose.index]
        label = ", ".join(f"{by_name[f[1]]}" for f in members)
        _, detections = pose_markers([f[2] for f in members], [f[3].exposure_time_s for f in members], black,
                                     white, first.cfa_pattern, layout, label, psf_sigma_px=psf)
        detected.append((pose, label, detections))
    # Known coefficients are normalised by the focal length, which the markers may refine: a second pass.
    passes = 2 if coefficients is not None and calibration is None else 1
    for step in range(passes):
        distortion = _distortion(camera, coefficients, (first.width_px, first.height_px))
        poses_doc, marker_report = _pose_fiducials(detected, layout, distortion, say if step == passes - 1 else None)
        camera, intrinsics = _markers_focal(camera, intrinsics, poses_doc, first, say, distortion,
                                            keep_focal=calibration is not None)
    if coefficients is not None and any(coefficients.values()):
        camera = {**camera, "distortion": dict(coefficients)}
        if calibration is not None:  # its uncertainty, which the fit carries into its errors (fit/lens_uncertainty.py)
            names = [n for n in calibration.free_parameters if n in DISTORTION_KEYS]
            index = [calibration.free_parameters.index(n) for n in names]
            if names:
                camera["distortion_covariance"] = {
                    "coefficients": names, "covariance": np.asarray(calibration.covariance)[np.ix_(index, index)].tolist()}
    gain, read_noise, noise_source = _noise(setup, frames, white, black)
    if noise_source != "setup":
        say(f"photon transfer: {noise_source.summary()}")
    prnu, prnu_source = _prnu(setup, frames, white, black, gain, read_noise, say)
    sensor = {"cfa_pattern": first.cfa_pattern, "bit_depth": int(math.ceil(math.log2(white + 1))),
              "black_level_dn": black, "white_level_dn": white, "gain_e_per_dn": gain, "read_noise_e": read_noise,
              "iso": first.iso, "responsivity": setup.sensor.get("responsivity")}
    if prnu > 0.0:
        sensor["prnu_rms"] = prnu
    optics = {"f_number": first.f_number, "relative_illumination": setup.optics.get("relative_illumination", "cos4"),
              "flat_field": None}
    if psf > 0.0:
        optics["psf_sigma_px"] = psf
    document = {
        "format_version": FORMAT_VERSION, "kind": "shadowfit.capture", "description": setup.description,
        "units": {"sensor.responsivity": "e-/(W m^-2 sr^-1 s)", "scene": "as in docs/scene.md: m, W/(m^2 sr), W/sr"},
        "camera": camera, "sensor": sensor, "optics": optics, "unknown": list(setup.unknown), "scene": setup.scene,
        "markers": setup.markers, "poses": poses_doc,
        "frames": [{"file": f"frames/{name}", "pose": p, "exposure_time_s": meta.exposure_time_s, "iso": meta.iso}
                   for p, name, _, meta in frames],
        "capture_init": {
            "camera": {"make": first.make, "model": first.model, "lens": first.lens_model},
            "intrinsics": intrinsics, "markers": marker_report,
            "lens": _lens_record(setup, calibration),
            "noise": ({"source": "setup"} if noise_source == "setup"
                      else {"source": "photon_transfer", **noise_source.as_dict()}),
            "responsivity": "setup" if setup.sensor.get("responsivity") is not None else "null: camera units",
            "prnu": prnu_source,
            "photos": {name: {"datetime_original": meta.datetime_original, "exposure_time": str(meta.exposure_time)}
                       for _, name, _, meta in frames},
        },
    }
    if darks:
        document["dark_frames"] = [{"file": f"dark/{name}", "exposure_time_s": meta.exposure_time_s, "iso": meta.iso}
                                   for name, _, meta in darks]
    _write(output, document, [(by_name[name], f"frames/{name}") for _, name, _, _ in frames]
           + [(by_name[name], f"dark/{name}") for name, _, _ in darks], force)
    return document


def _photos_by_name(photos) -> dict:
    out = {}
    for path in photos:
        path = Path(path)
        if path.name in out:
            raise InitError(f"{path}: two photos named {path.name} ({out[path.name]} too)")
        if not path.is_file():
            raise RawFileError(f"{path}: no such file")
        out[path.name] = path
    if not out:
        raise InitError("no photos given")
    return out


def _consistent(meta, first, path):
    if meta.cfa_pattern not in CFA_PATTERNS:
        raise InitError(f"{path}: CFA pattern {meta.cfa_pattern} is not a 2 x 2 Bayer pattern "
                        f"({', '.join(CFA_PATTERNS)})")
    if len(set(meta.black_level_dn)) != 1:
        raise InitError(f"{path}: black levels differ per CFA site ({', '.join(map(str, meta.black_level_dn))} DN); "
                        f"capture.json holds one black level")
    if first is None:
        return meta
    for field, unit in (("make", ""), ("model", ""), ("width_px", " px"), ("height_px", " px"), ("cfa_pattern", ""),
                        ("black_level_dn", " DN"), ("white_level_dn", " DN")):
        if getattr(meta, field) != getattr(first, field):
            raise InitError(f"{path}: {field} {getattr(meta, field)}{unit} differs from {first.path}'s "
                            f"{getattr(first, field)}{unit} (one camera and one mode per capture)")
    return first


def _intrinsics(setup, meta, setup_path) -> tuple[dict | None, dict]:
    """The camera section from SETUP.json or the EXIF; (None, {...}) where neither gives both the
    focal length and the sensor size (the markers must then give the focal length in pixels)."""
    focal = setup.camera.get("focal_length_m", meta.focal_length_m)
    focal_source = "setup" if "focal_length_m" in setup.camera else "exif"
    size = setup.camera.get("sensor_size_m")
    size_source = "setup"
    if size is None:
        size = meta.sensor_size_m()
        size_source = "exif focal-plane resolution"
    if focal is None or size is None:
        return None, {"focal_length_source": None, "sensor_size_source": None, "fx_px": None,
                      "principal_point_px": [(meta.width_px - 1) / 2, (meta.height_px - 1) / 2],
                      "use": "the cos^4 falloff and the occluded-view mask only"}
    camera = {"model": "pinhole", "pixel_mapping": "fiducials", "position_m": None, "look_at_m": None, "up": None,
              "focal_length_m": float(focal), "sensor_size_m": [float(v) for v in size],
              "resolution_px": [meta.width_px, meta.height_px]}
    fx = float(focal) * meta.width_px / float(size[0])
    return camera, {"focal_length_m": float(focal), "focal_length_source": focal_source,
                    "sensor_size_m": [float(v) for v in size], "sensor_size_source": size_source,
                    "fx_px": fx, "principal_point_px": [(meta.width_px - 1) / 2, (meta.height_px - 1) / 2],
                    "use": "the cos^4 falloff and the occluded-view mask only: the markers' homography maps "
                           "pixels to the receiver"}


def _calibrate_lens(setup, by_name, first, camera, psf, say):
    """The :class:`fit.lens_calibration.LensCalibration` from SETUP.json's lens.calibration_photos."""
    from fit.lens_calibration import LensCalibrationError, board_views, calibrate_lens

    photos = setup.lens["calibration_photos"]
    frames = []
    for name in photos:
        mosaic, meta = read_raw_mosaic(by_name[name])
        _consistent(meta, first, by_name[name])
        frames.append((mosaic, float(np.mean(meta.black_level_dn)), float(meta.white_level_dn), meta.cfa_pattern,
                       str(by_name[name])))
    nx, ny = first.width_px, first.height_px
    guess = None if camera is None else camera["focal_length_m"] * nx / camera["sensor_size_m"][0]
    try:
        views = board_views(frames, setup.lens["board"], psf_sigma_px=psf)
        calibration = calibrate_lens(views.views, (nx, ny), model=setup.lens["model"], initial_focal_px=guess)
    except LensCalibrationError as error:
        raise InitError(f"setup.lens: {error}") from None
    for label, reason in views.dropped:
        say(f"lens calibration: {label} left out: {reason}")
    errors = dict(zip(DISTORTION_KEYS, calibration.coefficient_standard_errors))
    shown = ", ".join(f"{key} = {value:.4g} +- {errors[key]:.2g}" for key, value in
                      zip(DISTORTION_KEYS, calibration.coefficients) if errors[key] > 0)
    say(f"lens calibration ({calibration.model}, {calibration.views} photos, {calibration.points} corners): "
        f"f = {calibration.focal_px[0]:.5g} +- {calibration.focal_standard_error_px[0]:.2g} px"
        f"{', ' + shown if shown else ''}; reprojection rms {calibration.rms_px:.3f} px")
    return calibration


def _calibrated_intrinsics(camera, intrinsics, calibration, meta):
    """The camera section with the calibration's focal length [px] (square pixels), and its record."""
    nx, ny = meta.width_px, meta.height_px
    fx = float(calibration.focal_px[0])
    if camera is None:  # no EXIF intrinsics: a nominal pitch; only f / pitch matters
        camera = {"model": "pinhole", "pixel_mapping": "fiducials", "position_m": None, "look_at_m": None, "up": None,
                  "focal_length_m": fx * NOMINAL_PITCH_M, "sensor_size_m": [nx * NOMINAL_PITCH_M, ny * NOMINAL_PITCH_M],
                  "resolution_px": [nx, ny]}
        intrinsics.update(sensor_size_source="nominal 1 um pitch (only f / pitch is used)")
    else:
        width = camera["sensor_size_m"][0]
        camera = {**camera, "focal_length_m": fx * width / nx, "sensor_size_m": [width, width * ny / nx]}
    intrinsics.update(focal_length_source=f"lens calibration ({calibration.views} photos of the board)",
                      fx_px=fx, calibration_focal_px={"value": fx,
                                                       "standard_error": float(calibration.focal_standard_error_px[0])})
    return camera, intrinsics


def _distortion(camera, coefficients, resolution):
    """The :class:`render.distortion.LensDistortion` of the coefficients on the camera section's
    intrinsics (None without coefficients or without intrinsics yet)."""
    if coefficients is None or camera is None:
        return None
    from fit import lens
    from fit.capture_file import _camera  # the loader's stand-in camera of the fiducial mapping: its intrinsics

    try:
        return lens.from_document(coefficients, _camera(camera, "fiducials", resolution), "setup.lens.distortion")
    except lens.LensError as error:
        raise InitError(str(error)) from None


def _pose_fiducials(detected, layout, distortion, say):
    """(poses_doc, marker_report): each pose's fiducials (the detected corners, sensor pixels) and its
    marker homography's report, fitted on the undistorted corners."""
    from fit.markers import marker_homography

    poses_doc, marker_report = [], []
    st_of = dict(zip(layout.ids, corners_st(layout)))
    for pose, label, detections in detected:
        fit = marker_homography(detections, layout, label, distortion)
        by_id = {d.id: d for d in detections}
        fiducials = [{"receiver_st_m": [float(v) for v in st_of[i][c]],
                      "pixel_xy": [float(v) for v in by_id[i].corners_px[c]], "marker": int(i), "corner": c}
                     for i in fit.ids for c in range(4)]
        poses_doc.append({"index": pose.index, "series": pose.series, "value": pose.value,
                          "unit": SERIES_UNITS[pose.series], "scene": pose.scene, "fiducials": fiducials})
        marker_report.append({"pose": pose.index, "markers_used": list(fit.ids), "missing": list(fit.missing_ids),
                              "rejected": list(fit.rejected_ids), "reprojection_rms_px": fit.rms_px,
                              "reprojection_max_px": fit.max_px})
        if say is not None:
            say(f"pose {pose.index}: {len(fit.ids)} of {len(layout.ids)} markers, reprojection rms {fit.rms_px:.3f} px, "
                f"max {fit.max_px:.3f} px")
    return poses_doc, marker_report


def _lens_record(setup, calibration) -> dict:
    """capture_init.lens: where the distortion came from."""
    if calibration is not None:
        return {"source": "calibration_photos", "photos": list(setup.lens["calibration_photos"]),
                "calibration": calibration.as_dict()}
    if "distortion" in setup.lens:
        return {"source": "setup", "distortion": setup.lens["distortion"]}
    return {"source": "none: an ideal pinhole (no distortion modelled)"}


def _markers_focal(camera, intrinsics, poses_doc, meta, say, distortion=None, keep_focal: bool = False):
    """The focal length [px] the markers' homographies give (:mod:`fit.intrinsics`), used where it is
    determined to MARKERS_FOCAL_RTOL (else the EXIF's or SETUP.json's), both recorded; with
    ``keep_focal`` (a lens calibration's) only recorded. With a lens ``distortion`` the corners
    are undistorted first."""
    from fit import lens
    from fit.intrinsics import IntrinsicsError, focal_from_homographies
    from fit.mapping_uncertainty import homography_fit

    nx, ny = meta.width_px, meta.height_px
    fits = [homography_fit([f["receiver_st_m"] for f in pose["fiducials"]],
                           lens.undistort_pixels(distortion, [f["pixel_xy"] for f in pose["fiducials"]]))
            for pose in poses_doc]
    try:
        estimate = focal_from_homographies([f.pixel_from_receiver for f in fits], ((nx - 1) / 2, (ny - 1) / 2),
                                           [f.covariance for f in fits], (nx, ny))
    except IntrinsicsError as error:
        if camera is None:
            raise InitError(str(error)) from None
        intrinsics["markers_focal_px"] = None
        say(f"intrinsics: {error}; keeping the {intrinsics['focal_length_source']} focal length")
        return camera, intrinsics
    intrinsics["markers_focal_px"] = {"value": estimate.focal_px, "standard_error": estimate.standard_error_px}
    if keep_focal:
        say(f"intrinsics: f = {intrinsics['fx_px']:.5g} px ({intrinsics['focal_length_source']}); markers "
            f"{estimate.focal_px:.5g} +- {estimate.standard_error_px:.2g} px")
        return camera, intrinsics
    determined = estimate.standard_error_px < MARKERS_FOCAL_RTOL * estimate.focal_px
    if camera is None and not determined:
        raise InitError(f"the markers give the focal length only to {estimate.standard_error_px:.3g} px of "
                        f"{estimate.focal_px:.4g} px and the files give none: give camera.focal_length_m and "
                        f"camera.sensor_size_m in SETUP.json")
    if camera is None:  # no EXIF intrinsics: a nominal 1 um pitch; only f / pitch matters
        pitch = NOMINAL_PITCH_M
        camera = {"model": "pinhole", "pixel_mapping": "fiducials", "position_m": None, "look_at_m": None, "up": None,
                  "focal_length_m": estimate.focal_px * pitch, "sensor_size_m": [nx * pitch, ny * pitch],
                  "resolution_px": [nx, ny]}
        intrinsics.update(focal_length_source="markers", sensor_size_source="nominal 1 um pitch (only f / pitch is used)")
    elif determined:
        exif_px = intrinsics["fx_px"]
        if abs(exif_px - estimate.focal_px) > max(3.0 * estimate.standard_error_px, 0.02 * estimate.focal_px):
            say(f"intrinsics: the markers give f = {estimate.focal_px:.5g} +- {estimate.standard_error_px:.2g} px, "
                f"the {intrinsics['focal_length_source']} focal length and sensor size {exif_px:.5g} px; using the "
                f"markers'")
        camera = {**camera, "focal_length_m": estimate.focal_px * camera["sensor_size_m"][0] / nx,
                  "sensor_size_m": [camera["sensor_size_m"][0], camera["sensor_size_m"][0] * ny / nx]}
        intrinsics["focal_length_source"] = "markers (Zhang's constraints on the homographies; square pixels)"
    intrinsics["fx_px"] = camera["focal_length_m"] * nx / camera["sensor_size_m"][0]
    say(f"intrinsics: f = {intrinsics['fx_px']:.5g} px ({intrinsics['focal_length_source']}); markers "
        f"{estimate.focal_px:.5g} +- {estimate.standard_error_px:.2g} px")
    return camera, intrinsics


def _noise(setup, frames, white, black):
    if "gain_e_per_dn" in setup.sensor:
        return float(setup.sensor["gain_e_per_dn"]), float(setup.sensor["read_noise_e"]), "setup"
    from fit.photon_transfer import PhotonTransferError, estimate_gain

    ny, nx = frames[0][2].shape
    crop_y, crop_x = (max(0, (n - PHOTON_TRANSFER_CROP_PX) // 4 * 2) for n in (ny, nx))  # even: whole CFA cells
    window = (slice(crop_y, crop_y + min(ny, PHOTON_TRANSFER_CROP_PX)),
              slice(crop_x, crop_x + min(nx, PHOTON_TRANSFER_CROP_PX)))
    raw = np.stack([f[2][window] for f in frames]).astype(np.float64)
    try:
        estimate = estimate_gain(raw - black, np.array([f[3].exposure_time_s for f in frames]),
                                 np.array([f[0] for f in frames]), raw >= white - SATURATION_MARGIN_DN,
                                 cfa_pattern=frames[0][3].cfa_pattern)
    except PhotonTransferError as error:
        raise InitError(f"photon transfer: {error}; or give sensor.gain_e_per_dn and read_noise_e in SETUP.json") from None
    return float(estimate.gain_e_per_dn), float(estimate.read_noise_e), estimate


def _prnu(setup, frames, white, black, gain, read_noise, say) -> tuple[float, dict]:
    """prnu_rms [1]: SETUP.json's, else measured from the frames' smooth regions (:mod:`fit.prnu`)."""
    if "prnu_rms" in setup.sensor:
        return float(setup.sensor["prnu_rms"]), {"source": "setup"}
    from fit.prnu import PRNUError, estimate_prnu

    raw = np.stack([f[2] for f in frames]).astype(np.float64)
    try:
        estimate = estimate_prnu(raw - black, np.array([f[3].exposure_time_s for f in frames]),
                                 np.array([f[0] for f in frames]), raw >= white - SATURATION_MARGIN_DN, gain,
                                 read_noise)
    except PRNUError as error:
        say(f"PRNU: {error}; taken as 0 (give sensor.prnu_rms in SETUP.json if you know it)")
        return 0.0, {"source": "none", "reason": str(error)}
    say(f"PRNU: {estimate.prnu_rms:.4g} +- {estimate.standard_error:.2g} from {estimate.pixels} pixels "
        f"of smooth regions")
    return estimate.prnu_rms, {"source": "frames", **estimate.as_dict()}


def _write(output: Path, document: dict, files, force: bool) -> None:
    """Build the directory beside ``output`` and rename it into place (nothing half-written)."""
    output.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{output.name}.", dir=output.parent))
    try:
        for source, relative in files:
            target = staging / relative
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)
        (staging / "capture.json").write_text(json.dumps(document, indent=2) + "\n", encoding="utf-8")
        if output.exists() and force:
            shutil.rmtree(output)
        os.replace(staging, output)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
