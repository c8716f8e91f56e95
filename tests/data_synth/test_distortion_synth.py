"""Lens distortion in data_synth: the plan field, frames unchanged without it, marker corners where
the distorted camera puts them, and the calibration photos.

The independent truth: the printed markers' corners are found in the rendered raw frame by
``fit.markers.detect_markers`` (OpenCV's detector, sub-pixel line refinement) and compared with
``render.distortion.distort(project(corner))`` computed here from the plan, not taken from the
synthesis: they agree to a few hundredths of a pixel, and miss the undistorted projection by
more than a pixel at the frame's edge (the test fails when the rendering ignores the distortion).
"""

from __future__ import annotations

import copy
import json

import jax.numpy as jnp
import numpy as np
import pytest

from data_synth import calibration_photos
from data_synth.capture import build_camera, capture_document, prepare, render_frames, truth_document
from data_synth.plan import PlanError, plan_from_dict
from fit import markers
from formats import marker_layout
from formats.raw_metadata import read_raw_mosaic
from formats.scene_file import scene_from_dict
from render.camera import project
from render.distortion import distort, lens_distortion
from render.scene import receiver_points
from tests.fit.test_markers import CENTERS_ST_M, LAYOUT, SCENE  # the marker sheet and scene of the marker tests

NX, NY = 256, 192  # px
PITCH = 19.2e-6  # m: as tests/fit/test_markers.py
K1 = -0.1  # [1]: barrel; about 2 px at the frame's corners of this camera (f = 417 px)
PLAN = {
    "camera": {"position": [0.0, -0.7, 1.5], "look_at": [0.0, 0.0, 0.0], "focal_length_m": 0.008,
               "sensor_size_m": [NX * PITCH, NY * PITCH], "resolution": [NX, NY]},
    "sensor": {"prnu_rms": 0.005},
    "exposures_s": [0.0005],
    "hot_pixel_fraction": 0.001,
    "rendering": {"path": "supersampled", "smooth_samples": 2, "edge_samples": 32},
    "markers": LAYOUT,
}
CORNER_TOLERANCE_PX = 0.05  # px: detected corners against distort(project(corner)), rms
CORNER_MAX_PX = 0.1  # px: the largest single corner error (tests/fit/test_markers.py's figure)
UNDISTORTED_MISS_PX = 0.5  # px: the ideal projection misses the detected corners by more at the frame's edge
# The default board (5 x 4 markers of 0.04 m) gives this small camera cells of 2.1 to 3.2 px, below what the
# line refinement needs (docs/markers.md; one corner measured 0.53 px off at 45 deg): 4 x 3 markers of 0.07 m
# give 3 to 5 px.
BOARD = {"columns": 4, "rows": 3, "side_m": 0.07, "pitch_m": 0.09}


def plan_with(distortion=None, **changes) -> dict:
    data = copy.deepcopy(PLAN)
    if distortion is not None:
        data["camera"]["distortion"] = distortion
    data.update(changes)
    return data


def render(plan_dict, seed=3):
    setup = prepare(scene_from_dict(copy.deepcopy(SCENE))[0], plan_from_dict(plan_dict))
    return setup, [mosaic for _, mosaic in render_frames(setup, seed)]


@pytest.fixture(scope="module")
def distorted():
    return render(plan_with({"k1": K1}))


# --- (a) the plan field --------------------------------------------------------------------------


@pytest.mark.parametrize("distortion, message", [
    ({"k1": "0.1"}, "plan.camera.distortion.k1 must be a number, got \"0.1\""),
    ({"k2": float("nan")}, "plan.camera.distortion.k2 must be finite"),
    ({"p1": float("inf")}, "plan.camera.distortion.p1 must be finite"),
    ({"k3": True}, "plan.camera.distortion.k3 must be a number"),
    ({"k4": 0.1}, "plan.camera.distortion: unknown key \"k4\""),
    ([0.1], "plan.camera.distortion must be"),
    ({"k1": -2.0}, "plan.camera.distortion must be invertible over the frame"),
    ({"k1": -3.0, "k2": 3.969}, "plan.camera.distortion must be invertible over the frame: it is not monotonic"),
])
def test_bad_distortion_is_a_one_line_plan_error(distortion, message):
    with pytest.raises(PlanError) as error:
        plan_from_dict(plan_with(distortion))
    assert message in str(error.value) and "\n" not in str(error.value)


def test_distortion_defaults_and_order():
    assert plan_from_dict(PLAN).camera.distortion == (0.0,) * 5
    assert not plan_from_dict(PLAN).camera.has_distortion
    camera = plan_from_dict(plan_with({"k1": -0.1, "p2": 1e-3, "k3": 0.01})).camera
    assert camera.distortion == (-0.1, 0.0, 0.0, 1e-3, 0.01)  # OpenCV's order k1, k2, p1, p2, k3
    assert camera.distortion_dict == {"k1": -0.1, "k2": 0.0, "p1": 0.0, "p2": 1e-3, "k3": 0.01}


# --- (b) without distortion nothing changes -------------------------------------------------------


@pytest.mark.parametrize("markers_printed", [True, False])  # the footprint path, and the plain centre path
def test_zero_distortion_renders_the_plan_without_the_field(markers_printed):
    changes = {"rendering": {"path": "center"}}
    if not markers_printed:
        changes["markers"] = None
    plain_dict, zero_dict = plan_with(**changes), plan_with({"k1": 0.0}, **changes)
    for data in (plain_dict, zero_dict):
        if data["markers"] is None:
            del data["markers"]
    plain, plain_frames = render(plain_dict)
    zero, zero_frames = render(zero_dict)
    assert zero.distortion is None
    np.testing.assert_array_equal(zero_frames[0], plain_frames[0])
    assert capture_document(zero, False) == capture_document(plain, False)
    assert "distortion" not in capture_document(plain, False)["camera"]
    assert "camera" not in truth_document(plain, 3, None)


# --- (c) the markers are where the distorted camera puts them --------------------------------------


def expected_corners(plan_dict, distortion=True) -> np.ndarray:
    """distort(project(corner)) (M, 4, 2) [px] from the plan, computed here."""
    plan = plan_from_dict(plan_dict)
    camera = build_camera(plan)
    receiver = scene_from_dict(copy.deepcopy(SCENE))[0].receiver
    st = jnp.asarray(marker_layout.corners_st(plan.markers).reshape(-1, 2))
    pixels, _ = project(camera, receiver_points(receiver, st[:, 0], st[:, 1]))
    if distortion:
        x, y = distort(lens_distortion(camera, *plan.camera.distortion), pixels[:, 0], pixels[:, 1])
        pixels = jnp.stack([x, y], axis=-1)
    return np.asarray(pixels).reshape(-1, 4, 2)


def test_detected_corners_are_at_the_distorted_projection(distorted):
    setup, frames = distorted
    s = setup.plan.sensor
    found = markers.detect_markers(frames[0], s.black_level_dn, s.cfa_pattern, LAYOUT, s.white_level_dn)
    assert [d.id for d in found] == list(range(len(CENTERS_ST_M)))
    detected = np.stack([d.corners_px for d in found])
    truth = expected_corners(plan_with({"k1": K1}))
    errors = np.linalg.norm(detected - truth, axis=-1)
    assert np.sqrt(np.mean(errors**2)) < CORNER_TOLERANCE_PX and errors.max() < CORNER_MAX_PX
    np.testing.assert_allclose(setup.marker_pixels[0], truth, atol=1e-9)  # truth.json's corners are these
    ideal = expected_corners(plan_with({"k1": K1}), distortion=False)
    miss = np.linalg.norm(detected - ideal, axis=-1)
    assert miss.max() > UNDISTORTED_MISS_PX


def test_capture_and_truth_record_the_distortion(distorted):
    setup, _ = distorted
    assert capture_document(setup, False)["camera"]["distortion"] == {"k1": K1, "k2": 0.0, "p1": 0.0, "p2": 0.0,
                                                                     "k3": 0.0}
    truth = truth_document(setup, 3, None)["camera"]
    assert truth["distortion"]["k1"] == K1
    assert truth["principal_point_px"] == [(NX - 1) / 2, (NY - 1) / 2]
    json.dumps(truth, allow_nan=False)


# --- (d) calibration photos ------------------------------------------------------------------------


def test_calibration_photos_are_dngs_with_the_board_found(tmp_path):
    data = plan_with({"k1": K1})
    del data["markers"]  # the board brings its own
    plan = plan_from_dict(data)
    views = calibration_photos.DEFAULT_VIEWS[1:4]  # tilts 35, 45 and 30 deg towards +t, -s, -t
    layout = calibration_photos.calibration_board_layout(**BOARD)
    photos = calibration_photos.write_calibration_photos(tmp_path / "calibration", plan, layout, views, seed=1)
    assert len(photos.files) == len(views) and len(layout.placements) == 12
    assert len(calibration_photos.calibration_board_layout().placements) == 20
    s = plan.sensor
    for name, pose, view in zip(photos.files, photos.poses, views):
        mosaic, meta = read_raw_mosaic(tmp_path / "calibration" / name)
        assert mosaic.shape == (NY, NX) and set(meta.black_level_dn) == {s.black_level_dn}
        found = markers.detect_markers(mosaic, s.black_level_dn, s.cfa_pattern, layout, s.white_level_dn)
        assert [d.id for d in found] == list(layout.ids)
        errors = np.linalg.norm(np.stack([d.corners_px for d in found]) - pose.corners_px, axis=-1)
        assert np.sqrt(np.mean(errors**2)) < CORNER_TOLERANCE_PX and errors.max() < CORNER_MAX_PX
        normal = pose.rotation[:, 2]  # the board's normal in camera coordinates, towards the camera
        assert np.degrees(np.arccos(-normal @ pose.translation_m / np.linalg.norm(pose.translation_m))) == (
            pytest.approx(view.tilt_deg, abs=1e-9))
