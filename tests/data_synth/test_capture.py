"""Capture directories end to end: data_synth writes DNGs, rawpy (LibRaw) reads them back.

* Every frame decodes to the mosaic the sensor model drew, with its black and
  white levels, CFA pattern, exposure time and ISO.
* A uniform receiver under a point light: the per-pixel mean over frames
  matches an independent numpy model (E = I cos(theta) / r^2, pinhole rays,
  cos^4 falloff), and the per-pixel variances give the photon transfer curve's
  slope 1/g.
* Fiducials in capture.json reproject to their receiver points within 0.01 px
  through a homography estimated by scikit-image.
* The same seed gives byte-identical directories; a failure leaves nothing.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
import rawpy
import skimage.transform

import data_synth.capture as capture_module
from data_synth.capture import CAPTURE_FILE, TRUTH_FILE, prepare, render_frames, write_capture
from data_synth.plan import PlanError, plan_from_dict
from render.bayer import cfa_channels
from render.camera import pixel_to_receiver
from formats.scene_file import scene_from_dict

NX, NY = 64, 48  # px
PITCH = 4.8e-6  # m
FOCAL = 0.5e-3  # m: the field of view of the default plan's 8 mm lens on 1024 px
INTENSITY = 400.0  # W/sr
ALBEDO = 0.5
LIGHT_HEIGHT = 2.0  # m
EXPOSURES = (0.0005, 0.001)  # s
REPEATS = 24  # frames per exposure in the flat-field capture
Z = 4.5  # tolerance in standard errors


def small_plan(**changes) -> dict:
    plan = {
        "format_version": 1,
        "camera": {"position": [0.0, -2.0, 1.2], "look_at": [0.0, 0.2, 0.0], "up": [0.0, 0.0, 1.0],
                   "focal_length_m": FOCAL, "sensor_size_m": [NX * PITCH, NY * PITCH], "resolution": [NX, NY]},
        "sensor": {"bit_depth": 14, "black_level_dn": 512, "gain_e_per_dn": 1.5, "read_noise_e": 3.0,
                   "relative_illumination": "cos4"},
        "exposures_s": [0.004],
        "fiducials_st_m": [[-0.4, -0.4], [0.4, -0.4], [0.65, 0.6], [-0.4, 0.6]],
    }
    plan.update(changes)
    return plan


POINT_SCENE = {
    "light": {"shape": "point", "position": [0.1, 0.3, LIGHT_HEIGHT], "intensity": INTENSITY},
    "receiver": {"albedo": ALBEDO},
}

SERIES_SCENE = {
    "light": {"shape": "rect", "center": [0.0, 0.0, 1.0], "normal": [0.0, 0.0, -1.0], "u_axis": [1.0, 0.0, 0.0],
              "size": [0.5, 0.5], "radiance": 100.0},
    "receiver": {"albedo": 0.8, "patches": [{"center": [0.0, 0.0], "size": [0.2, 0.2], "albedo": 0.95}]},
    "occluders": [{"type": "quad", "center": [0.3, 0.1, 0.25], "normal": [0.0, 0.0, 1.0],
                   "u_axis": [1.0, 0.0, 0.0], "size": [0.25, 0.25]}],
}

SERIES_PLAN = small_plan(
    exposures_s=[0.002, 0.008],
    series={"light_distance": {"offsets_m": [1.0, 3.0], "exposures_s": [0.016]},
            "light_tilt": {"angles_deg": [30.0]},
            "receiver_tilt": {"angles_deg": [20.0]}},
    hot_pixel_fraction=0.01,
    sensor={"bit_depth": 12, "black_level_dn": 128, "gain_e_per_dn": 6.0, "read_noise_e": 5.0,
            "cfa_pattern": "GRBG", "iso": 400, "flat_field_falloff": 0.2},
    write_tiff=True,
)


def build(scene_dict, plan_dict):
    scene, _ = scene_from_dict(scene_dict)
    return prepare(scene, plan_from_dict(plan_dict))


@pytest.fixture(scope="module")
def flat_capture(tmp_path_factory):
    plan = small_plan(exposures_s=[t for t in EXPOSURES for _ in range(REPEATS)])
    setup = build(POINT_SCENE, plan)
    directory = write_capture(tmp_path_factory.mktemp("flat") / "capture", setup, seed=11, plan_data=plan)
    return directory, setup


@pytest.fixture(scope="module")
def series_capture(tmp_path_factory):
    setup = build(SERIES_SCENE, SERIES_PLAN)
    base = tmp_path_factory.mktemp("series")
    first = write_capture(base / "a", setup, seed=7, plan_data=SERIES_PLAN)
    second = write_capture(base / "b", setup, seed=7, plan_data=SERIES_PLAN)
    other = write_capture(base / "c", setup, seed=8, plan_data=SERIES_PLAN)
    return first, second, other, setup


def read_raw(path: Path):
    with rawpy.imread(str(path)) as raw:
        return {
            "image": raw.raw_image.copy(), "visible": raw.raw_image_visible.copy(),
            "black": list(raw.black_level_per_channel), "white": raw.white_level,
            # raw_pattern indexes color_desc b"RGBG" (the second green is index 3, also "G")
            "pattern": "".join(chr(raw.color_desc[i]) for i in raw.raw_pattern.ravel()),
            "shutter": raw.other.shutter_speed, "iso": raw.other.iso_speed,
        }


# --- round trip through LibRaw ---------------------------------------------------------------------


@pytest.mark.parametrize("which", ["flat", "series"])
def test_every_frame_round_trips_through_rawpy(which, flat_capture, series_capture):
    directory, setup = flat_capture if which == "flat" else (series_capture[0], series_capture[3])
    document = json.loads((directory / CAPTURE_FILE).read_text())
    seed = json.loads((directory / TRUTH_FILE).read_text())["seed"]
    sensor = document["sensor"]
    mosaics = dict((frame.file, m) for frame, m in render_frames(setup, seed))
    assert len(document["frames"]) == len(mosaics) == len(setup.frames)
    for record in document["frames"]:
        decoded = read_raw(directory / record["file"])
        np.testing.assert_array_equal(decoded["image"], mosaics[record["file"]])
        np.testing.assert_array_equal(decoded["visible"], mosaics[record["file"]])
        assert decoded["image"].dtype == np.uint16
        assert decoded["black"] == [sensor["black_level_dn"]] * 4
        assert decoded["white"] == sensor["white_level_dn"]
        assert decoded["pattern"] == sensor["cfa_pattern"]
        assert math.isclose(decoded["shutter"], record["exposure_time_s"], rel_tol=1e-6)
        assert decoded["iso"] == sensor["iso"] == record["iso"]


def test_tiff_copies_equal_the_dngs(series_capture):
    from data_synth.tiff import read_linear_tiff

    directory = series_capture[0]
    for record in json.loads((directory / CAPTURE_FILE).read_text())["frames"]:
        np.testing.assert_array_equal(read_linear_tiff(directory / record["tiff"]),
                                      read_raw(directory / record["file"])["image"])


# --- the noise model through the files ---------------------------------------------------------------


def independent_expected_dn(document, exposure_s):
    """Mean DN of every pixel from the capture.json camera and sensor, in numpy only."""
    cam, sensor = document["camera"], document["sensor"]
    nx, ny = cam["resolution_px"]
    position, target, up = (np.array(cam[k]) for k in ("position_m", "look_at_m", "up"))
    forward = (target - position) / np.linalg.norm(target - position)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    fx = cam["focal_length_m"] * nx / cam["sensor_size_m"][0]
    fy = cam["focal_length_m"] * ny / cam["sensor_size_m"][1]
    i, j = np.meshgrid(np.arange(nx), np.arange(ny))
    xc, yc = (i - (nx - 1) / 2) / fx, (j - (ny - 1) / 2) / fy
    direction = xc[..., None] * right + yc[..., None] * down + forward
    cos_axis = 1.0 / np.linalg.norm(direction, axis=-1)
    hit = position + (-position[2] / direction[..., 2])[..., None] * direction  # receiver z = 0
    to_light = np.array(POINT_SCENE["light"]["position"]) - hit
    r = np.linalg.norm(to_light, axis=-1)
    irradiance = INTENSITY * (to_light[..., 2] / r) / r**2
    radiance = ALBEDO * irradiance / np.pi
    k = np.array(sensor["responsivity"])[cfa_channels(sensor["cfa_pattern"], (ny, nx))]
    electrons = k * radiance * exposure_s * cos_axis**4
    gain = sensor["gain_e_per_dn"]
    return sensor["black_level_dn"] + electrons / gain, electrons


def stacks(directory):
    document = json.loads((directory / CAPTURE_FILE).read_text())
    by_exposure = {}
    for record in document["frames"]:
        by_exposure.setdefault(record["exposure_time_s"], []).append(
            read_raw(directory / record["file"])["image"].astype(np.float64))
    return document, {t: np.stack(frames) for t, frames in by_exposure.items()}


def test_uniform_receiver_gives_expected_dn_within_noise(flat_capture):
    directory, _ = flat_capture
    document, frames = stacks(directory)
    sensor = document["sensor"]
    gain, read = sensor["gain_e_per_dn"], sensor["read_noise_e"]
    for exposure, stack in frames.items():
        expected, electrons = independent_expected_dn(document, exposure)
        assert stack.max() < sensor["white_level_dn"]  # nothing clipped: the model holds everywhere
        sigma = np.sqrt((electrons + read**2) / gain**2 + 1 / 12)
        z = (stack.mean(axis=0) - expected) / (sigma / np.sqrt(len(stack)))
        assert abs(z.mean()) < Z / np.sqrt(z.size), (exposure, z.mean())
        assert abs(z.std() - 1.0) < Z / np.sqrt(2 * z.size), (exposure, z.std())
        assert electrons.min() > 100  # a real signal, not read noise


def test_photon_transfer_curve_from_the_files(flat_capture):
    """Per-pixel (mean, variance) pairs over the repeated frames: slope 1/g within its standard error."""
    directory, _ = flat_capture
    document, frames = stacks(directory)
    sensor = document["sensor"]
    gain, black = sensor["gain_e_per_dn"], sensor["black_level_dn"]
    means, variances = [], []
    for stack in frames.values():
        means.append(stack.mean(axis=0).ravel() - black)
        variances.append(stack.var(axis=0, ddof=1).ravel())
    mean, variance = np.concatenate(means), np.concatenate(variances)
    # Standard error of each sample variance from the model variance: sqrt(2 / (K - 1)) v.
    model = mean / gain + sensor["read_noise_e"] ** 2 / gain**2 + 1 / 12
    weight = 1.0 / (model * np.sqrt(2.0 / (REPEATS - 1)))
    design = np.stack([np.ones_like(mean), mean], axis=1) * weight[:, None]
    (intercept, slope), *_ = np.linalg.lstsq(design, variance * weight, rcond=None)
    slope_error = np.sqrt(np.linalg.inv(design.T @ design)[1, 1])
    assert abs(slope - 1.0 / gain) < Z * slope_error, (slope, 1.0 / gain, slope_error)
    assert slope_error < 0.05 / gain  # the test resolves the gain to a few per cent


# --- geometry --------------------------------------------------------------------------------------


def test_fiducials_reproject_within_hundredth_pixel(series_capture):
    directory, setup = series_capture[0], series_capture[3]
    document = json.loads((directory / CAPTURE_FILE).read_text())
    assert len(document["poses"]) == len(setup.poses) == 5
    for pose, pose_setup in zip(document["poses"], setup.poses):
        st = np.array([f["receiver_st_m"] for f in pose["fiducials"]])
        xy = np.array([f["pixel_xy"] for f in pose["fiducials"]])
        transform = skimage.transform.ProjectiveTransform.from_estimate(st, xy)
        assert transform
        # A fiducial's pixel position maps back onto the receiver point it marks ...
        st_back = transform.inverse(xy)
        np.testing.assert_allclose(st_back, st, atol=1e-9)
        # ... and every receiver point reprojects through the fiducial homography to where the camera
        # model puts it: ray-plane intersection of each pixel centre, within 0.01 px.
        nx, ny = document["camera"]["resolution_px"]
        x, y = np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float))
        st_pixels, _, hits = pixel_to_receiver(setup.camera, pose_setup.scene.receiver, jnp.asarray(x), jnp.asarray(y))
        assert np.all(hits)
        reprojected = transform(np.asarray(st_pixels).reshape(-1, 2))
        error = np.abs(reprojected - np.stack([x.ravel(), y.ravel()], axis=1)).max()
        assert error < 0.01, error


def test_series_poses_move_what_they_say(series_capture):
    directory = series_capture[0]
    truth = json.loads((directory / TRUTH_FILE).read_text())
    base = truth["poses"][0]["scene"]
    kinds = [(p["series"], p["value"]) for p in truth["poses"]]
    assert kinds == [("base", None), ("light_distance", 1.0), ("light_distance", 3.0), ("light_tilt", 30.0),
                     ("receiver_tilt", 20.0)]
    light = base["light"]
    for pose in truth["poses"][1:3]:
        moved = np.array(pose["scene"]["light"]["center"])
        np.testing.assert_allclose(moved, np.array(light["center"]) - pose["value"] * np.array(light["normal"]),
                                   atol=1e-15)
    tilted = np.array(truth["poses"][3]["scene"]["light"]["normal"])
    assert math.isclose(math.degrees(math.acos(-tilted[2])), 30.0, abs_tol=1e-9)  # about the x axis
    assert abs(tilted[0]) < 1e-15
    receiver = np.array(truth["poses"][4]["scene"]["receiver"]["normal"])
    assert math.isclose(math.degrees(math.acos(receiver[2])), 20.0, abs_tol=1e-9)
    # Occluders stay put.
    assert all(p["scene"]["occluders"] == base["occluders"] for p in truth["poses"])


# --- what capture.json and truth.json hold -------------------------------------------------------


def test_capture_json_hides_the_unknowns_and_truth_has_them(series_capture):
    directory = series_capture[0]
    document = json.loads((directory / CAPTURE_FILE).read_text())
    truth = json.loads((directory / TRUTH_FILE).read_text())
    assert document["kind"] == "shadowfit.capture" and truth["kind"] == "shadowfit.truth"
    assert document["unknown"] == ["light.radiance", "light.size", "receiver.albedo"]
    for pose in document["poses"]:
        assert pose["scene"]["light"]["radiance"] is None and pose["scene"]["light"]["size"] is None
        assert pose["scene"]["receiver"]["albedo"] is None
        assert pose["scene"]["receiver"]["patches"][0]["albedo"] == 0.95  # the reference patch is known
    assert truth["scene"]["light"]["radiance"] == 100.0 and truth["scene"]["light"]["size"] == [0.5, 0.5]
    assert truth["scene"]["receiver"]["albedo"] == 0.8
    # Everything but the unknowns agrees between the two.
    known = copy.deepcopy(truth["scene"])
    known["light"]["radiance"] = known["light"]["size"] = known["receiver"]["albedo"] = None
    assert document["scene"] == known
    assert "hot_pixels" not in document and len(truth["hot_pixels"]["rows"]) == round(0.01 * NX * NY)
    assert document["optics"]["flat_field"] == "flat_field.npy"
    flat = np.load(directory / "flat_field.npy")
    assert flat.shape == (NY, NX) and flat.max() <= 1.0 and math.isclose(flat.min(), 0.8, abs_tol=0.02)
    exposures = [f["exposure_time_s"] for f in document["frames"]]
    # Series without their own exposures take the plan's bracket.
    assert exposures == [0.002, 0.008, 0.016, 0.016, 0.002, 0.008, 0.002, 0.008]
    assert [f["pose"] for f in document["frames"]] == [0, 0, 1, 2, 3, 3, 4, 4]


def test_hot_pixels_are_bright_in_every_frame(series_capture):
    directory, setup = series_capture[0], series_capture[3]
    truth = json.loads((directory / TRUTH_FILE).read_text())
    rows, cols = np.array(truth["hot_pixels"]["rows"]), np.array(truth["hot_pixels"]["cols"])
    offsets = np.array(truth["hot_pixels"]["offset_dn"])
    white = truth["sensor"]["white_level_dn"]
    no_hot = dataclasses.replace(setup, plan=dataclasses.replace(setup.plan, hot_pixel_fraction=0.0))
    for (frame, clean), record in zip(render_frames(no_hot, truth["seed"]),
                                      json.loads((directory / CAPTURE_FILE).read_text())["frames"]):
        raw = read_raw(directory / record["file"])["image"].astype(np.int64)
        expected = np.minimum(clean[rows, cols].astype(np.int64) + offsets, white)
        np.testing.assert_array_equal(raw[rows, cols], expected)
        mask = np.ones(raw.shape, bool)
        mask[rows, cols] = False
        np.testing.assert_array_equal(raw[mask], clean[mask])  # the other pixels are untouched


# --- determinism and atomic writes -----------------------------------------------------------------


def test_same_seed_gives_byte_identical_files(series_capture):
    first, second, other, _ = series_capture
    files = sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(second) for p in second.rglob("*") if p.is_file())
    assert len(files) == 2 + 1 + 2 * 8  # capture.json, truth.json, flat field, 8 DNGs + 8 TIFFs
    for name in files:
        assert (first / name).read_bytes() == (second / name).read_bytes(), name
    frame = Path("frames/frame_000.dng")
    assert (first / frame).read_bytes() != (other / frame).read_bytes()


def test_failure_midway_leaves_nothing(tmp_path, monkeypatch):
    setup = build(POINT_SCENE, small_plan(exposures_s=[0.001, 0.002, 0.004]))
    calls = []

    def failing(path, mosaic, metadata):
        calls.append(path)
        if len(calls) == 2:
            raise OSError("disk full (simulated)")
        Path(path).write_bytes(b"partial")

    monkeypatch.setattr(capture_module, "write_dng", failing)
    with pytest.raises(OSError, match="simulated"):
        write_capture(tmp_path / "out", setup, seed=0)
    assert list(tmp_path.iterdir()) == []  # neither the directory nor its staging sibling


def test_existing_directory_is_refused_or_replaced(tmp_path):
    setup = build(POINT_SCENE, small_plan())
    target = tmp_path / "out"
    target.mkdir()
    (target / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="--force"):
        write_capture(target, setup, seed=0)
    assert (target / "keep.txt").read_text() == "mine"
    write_capture(target, setup, seed=0, force=True)
    assert not (target / "keep.txt").exists() and (target / CAPTURE_FILE).exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


# --- checks made before anything is written ------------------------------------------------------


@pytest.mark.parametrize("changes, message", [
    ({"camera": {**small_plan()["camera"], "position": [0.0, -2.0, -1.0]}}, "unlit side of the receiver"),
    ({"camera": {**small_plan()["camera"], "look_at": [0.0, 5.0, 3.0]}}, "does not see the receiver"),
    ({"camera": {**small_plan()["camera"], "look_at": [0.0, 3.0, 0.9]}}, "look above the receiver's horizon"),
    ({"fiducials_st_m": [[5.0, 0.0]]}, r"plan.fiducials_st_m\[0\] = \[5, 0\] m projects to pixel"),
])
def test_views_the_camera_cannot_take_are_refused(changes, message):
    with pytest.raises(PlanError, match=message):
        build(POINT_SCENE, small_plan(**changes))


def test_fiducial_behind_an_occluder_and_light_in_view_are_refused():
    hidden = small_plan(fiducials_st_m=[[0.4, 0.6]])
    with pytest.raises(PlanError, match=r"fiducials_st_m\[0\] = \[0.4, 0.6\] m is hidden from the camera"):
        build(SERIES_SCENE, hidden)
    high = small_plan(camera={**small_plan()["camera"], "position": [0.0, -1.0, 3.0], "look_at": [0.0, 0.6, 0.0]},
                      fiducials_st_m=[])
    with pytest.raises(PlanError, match="the light hides the receiver from"):
        build(SERIES_SCENE, high)


def test_unknown_fields_must_fit_the_light():
    with pytest.raises(PlanError, match="does not apply to a point light"):
        build(POINT_SCENE, small_plan(unknown=["light.size"]))
    setup = build(POINT_SCENE, small_plan())
    assert setup.unknown == ("light.intensity", "receiver.albedo")


def test_embedded_default_plan_photographs_the_default_scene():
    """What `shadowfit synth --default` runs: the checks pass and the frames are as documented."""
    from data_synth.plan import DEFAULT_CAPTURE_SCENE_PATH, load_default_plan
    from formats.scene_file import load_scene

    scene, _ = load_scene(DEFAULT_CAPTURE_SCENE_PATH)
    plan, _ = load_default_plan()
    setup = prepare(scene, plan)
    assert setup.camera.resolution == (1024, 768)
    assert len(setup.frames) == 19 and len(setup.poses) == 12
    assert [s.kind for s in plan.series] == ["light_distance", "light_tilt", "receiver_tilt"]
