"""Printed ArUco markers found in rendered raw frames: corners, homography, outliers, masks.

One synthetic capture (module fixture, 256 x 192 px RGGB, 8 markers of
DICT_4X4_50 at rotations 0, 90, 37, 180, -90, 15, 0 and 60 deg, 24 to 33 px
wide; hot pixels, PRNU, a two-exposure base pose and a receiver-tilt pose)
is written through ``data_synth.capture.write_capture`` and read back with
rawpy. truth.json holds the true corners, so:

* every marker is found with its id, its corners in the layout's order (the
  identity is the only one of the square's 8 symmetries that fits: a mirrored
  or turned convention fails), within 0.1 px of the truth;
* the homography from them maps the layout's receiver corners within 0.1 px
  of the true corners (the issue's figure);
* the line refinement beats cv2.cornerSubPix and OpenCV's own sub-pixel corners;
* a marker covered or blurred is left out and the rest still give the
  homography; a displaced detection is rejected by the residual test; fewer
  than 4 markers is a one-line MarkerError naming the frame;
* the mask holds every pixel a black cell touches and hardly anything else.

``python tests/fit/test_markers.py`` prints the accuracy table of docs/markers.md.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import rawpy
import scipy.ndimage

from data_synth import markers as printed
from data_synth.capture import prepare, write_capture
from data_synth.plan import plan_from_dict
from fit import markers
from formats.scene_file import scene_from_dict
from render.camera import project
from render.scene import receiver_points

NX, NY = 256, 192  # px
PITCH = 19.2e-6  # m: the default plan's field of view (1024 px of 4.8 um) at a quarter of the pixels
ROTATIONS_DEG = (0.0, 90.0, 37.0, 180.0, -90.0, 15.0, 0.0, 60.0)
CENTERS_ST_M = ((-0.38, -0.25), (-0.13, -0.25), (0.13, -0.25), (0.38, -0.25),
                (-0.38, 0.22), (-0.16, 0.22), (0.16, 0.22), (0.38, 0.22))
LAYOUT = {"dictionary": "DICT_4X4_50", "side_m": 0.12, "black_albedo": 0.04,
          "placements": [{"id": k, "center_st_m": list(c), "rotation_deg": r}
                         for k, (c, r) in enumerate(zip(CENTERS_ST_M, ROTATIONS_DEG))]}
SCENE = {
    "light": {"shape": "rect", "center": [0.0, 0.0, 1.2], "normal": [0.0, 0.0, -1.0], "u_axis": [1.0, 0.0, 0.0],
              "size": [0.4, 0.4], "radiance": 100.0},
    "receiver": {"albedo": 0.8, "patches": [{"center": [0.0, 0.0], "size": [0.15, 0.15], "albedo": 0.95}]},
}
PLAN = {
    "description": "fit/markers tests: 8 ArUco markers on the receiver",
    "camera": {"position": [0.0, -0.7, 1.5], "look_at": [0.0, 0.0, 0.0], "focal_length_m": 0.008,
               "sensor_size_m": [NX * PITCH, NY * PITCH], "resolution": [NX, NY]},
    "sensor": {"prnu_rms": 0.005},
    "exposures_s": [0.0002, 0.0005],  # the brighter frame's white is about 2/3 of full scale
    "series": {"receiver_tilt": {"angles_deg": [15.0], "exposures_s": [0.0005]}},
    "hot_pixel_fraction": 0.001,
    "rendering": {"path": "supersampled", "smooth_samples": 2, "edge_samples": 32},
    "markers": LAYOUT,
}
CORNER_TOLERANCE_PX = 0.1  # px: the figure, for the corners and the homography's reprojection
SYMMETRIES = [np.roll(np.arange(4), -k) for k in range(4)] + [np.roll(np.arange(4)[::-1], -k) for k in range(4)]


def write(directory: Path, force: bool = False):
    scene, _ = scene_from_dict(SCENE)
    setup = prepare(scene, plan_from_dict(PLAN))
    return write_capture(directory, setup, seed=5, plan_data=PLAN, force=force), setup


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    directory, setup = write(tmp_path_factory.mktemp("markers") / "capture")
    document = json.loads((directory / "capture.json").read_text())
    truth = json.loads((directory / "truth.json").read_text())
    frames = []
    for frame in document["frames"]:
        with rawpy.imread(str(directory / frame["file"])) as raw:
            frames.append(raw.raw_image.copy())
    return {"document": document, "truth": truth, "frames": frames, "setup": setup}


def sensor(capture):
    s = capture["document"]["sensor"]
    return s["black_level_dn"], s["cfa_pattern"], s["white_level_dn"]


def detect(capture, n, mosaic=None, **options):
    black, pattern, white = sensor(capture)
    frame = capture["frames"][n] if mosaic is None else mosaic
    return markers.detect_markers(frame, black, pattern, capture["document"]["markers"], white, **options)


def true_corners(capture, n) -> dict:
    pose = capture["document"]["frames"][n]["pose"]
    return {m["id"]: np.asarray(m["corners_px"]) for m in capture["truth"]["poses"][pose]["markers"]}


def reprojection_of_truth(capture, n, fit) -> np.ndarray:
    """|H^-1(layout corner) - true corner| [px] of every marker of the layout, (M, 4)."""
    truth = true_corners(capture, n)
    layout = markers.as_layout(capture["document"]["markers"])
    mapped = [markers._apply(fit.pixel_from_receiver, st) for st in printed.corners_st(layout)]
    return np.stack([np.linalg.norm(m - truth[i], axis=1) for m, i in zip(mapped, layout.ids)])


def corner_errors(detections, truth) -> np.ndarray:
    return np.stack([np.linalg.norm(d.corners_px - truth[d.id], axis=1) for d in detections])


def frame_label(capture, n) -> str:
    return capture["document"]["frames"][n]["file"]


def covered(capture, n, ids, how="cover"):
    """Frame n with the markers ``ids`` painted over with the white around them, or blurred (per CFA site)."""
    mosaic = capture["frames"][n].astype(np.float64)
    truth = true_corners(capture, n)
    for marker_id in ids:
        corners = truth[marker_id]
        low = np.floor(corners.min(axis=0)).astype(int) - 3
        high = np.ceil(corners.max(axis=0)).astype(int) + 4
        low -= low % 2  # whole Bayer cells
        high += high % 2
        block = mosaic[low[1]:high[1], low[0]:high[0]]
        for a in range(2):
            for b in range(2):
                site = block[a::2, b::2]
                if how == "cover":
                    ring = np.concatenate([site[0], site[-1], site[:, 0], site[:, -1]])
                    site[...] = np.median(ring)
                else:
                    site[...] = scipy.ndimage.gaussian_filter(site, 2.0, mode="nearest")  # 4 px in the image
    return mosaic


# --- accuracy ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [0, 1, 2])
def test_corners_and_homography_within_a_tenth_of_a_pixel(capture, n):
    detections = detect(capture, n)
    assert [d.id for d in detections] == list(range(8))
    errors = corner_errors(detections, true_corners(capture, n))
    assert errors.max() < CORNER_TOLERANCE_PX and math.sqrt(np.mean(errors**2)) < 0.05
    fit = markers.marker_homography(detections, capture["document"]["markers"], frame_label(capture, n))
    assert fit.ids == tuple(range(8)) and fit.rejected_ids == () and fit.missing_ids == ()
    assert fit.rms_px < 0.05 and fit.max_px < CORNER_TOLERANCE_PX
    assert reprojection_of_truth(capture, n, fit).max() < CORNER_TOLERANCE_PX
    product = fit.receiver_from_pixel @ fit.pixel_from_receiver  # both scaled to H[2, 2] = 1
    np.testing.assert_allclose(product / product[2, 2], np.eye(3), atol=1e-9)
    assert all(3.9 < d.cell_px < 5.5 for d in detections)  # the borders are 4.0 to 5.2 px wide here


def test_ids_and_corner_order_fit_no_other_symmetry(capture):
    """Only the identity of the square's 8 corner permutations (4 turns, 4 mirrors) puts the detected
    corners on the true ones: a convention turned or mirrored by the renderer or the truth fails here."""
    for n in (0, 2):
        truth = true_corners(capture, n)
        for d in detect(capture, n):
            fits = [np.linalg.norm(d.corners_px[order] - truth[d.id], axis=1).max() for order in SYMMETRIES]
            assert fits[0] < CORNER_TOLERANCE_PX and min(fits[1:]) > 5.0, (d.id, fits)
    # seen from the lit side (s right, t up), an unturned marker's corner 0 is its top-left
    d = next(d for d in detect(capture, 0) if d.id == 0)
    top_left, top_right, bottom_right, bottom_left = d.corners_px
    assert top_left[0] < top_right[0] and top_left[1] < bottom_left[1] and bottom_right[1] > top_right[1]


def test_line_refinement_beats_the_alternatives(capture):
    """Measured on the example: the line fits against cv2.cornerSubPix and OpenCV's CORNER_REFINE_SUBPIX."""
    rms = {}
    for refinement in markers.REFINEMENTS:
        errors = np.concatenate([corner_errors(detect(capture, n, refinement=refinement), true_corners(capture, n))
                                 for n in (0, 1)])
        rms[refinement] = math.sqrt(np.mean(errors**2))
    assert rms["lines"] < 0.05 and rms["lines"] < 0.25 * min(rms["cornersubpix"], rms["opencv"]), rms


def test_pose_frames_combined(capture):
    black, pattern, white = sensor(capture)
    fit, detections = markers.pose_markers(capture["frames"][:2], [0.0002, 0.0005], black, white, pattern,
                                           capture["document"]["markers"], "pose 0")
    assert len(detections) == 8 and fit.frame == "pose 0"
    assert reprojection_of_truth(capture, 0, fit).max() < CORNER_TOLERANCE_PX


def test_combine_frames_drops_clipped_values():
    long = np.array([[1000.0, 4095.0], [4095.0, 600.0]])
    short = np.array([[550.0, 2000.0], [4095.0, 4095.0]])
    combined = markers.combine_frames([long, short], [0.01, 0.001], 500.0, 4095.0)
    # (500 + 50) / 0.011 s at 0.01 s; only the short frame; clipped in both; only the long one
    np.testing.assert_allclose(combined, [[500.0 + 550.0 / 0.011 * 0.01, 500.0 + 1500.0 / 0.001 * 0.01],
                                          [4095.0, 600.0]])


def test_cfa_gains_are_the_channel_responsivities(capture):
    """A grey scene: the four sites' gains are k_R, k_G, k_G, k_B over their mean (RGGB), within 0.5 %."""
    black, _, white = sensor(capture)
    gains = markers.cfa_gains(capture["frames"][1], black, white)
    k_r, k_g, k_b = capture["document"]["sensor"]["responsivity"]
    expected = np.array([[k_r, k_g], [k_g, k_b]])
    np.testing.assert_allclose(gains, expected / expected.mean(), rtol=5e-3)


# --- missing, blurred and wrong markers ---------------------------------------------------------------


@pytest.mark.parametrize("how", ["cover", "blur"])
def test_a_covered_or_blurred_marker_leaves_the_rest(capture, how):
    mosaic = covered(capture, 1, [2], how)
    detections = detect(capture, 1, mosaic)
    fit = markers.marker_homography(detections, capture["document"]["markers"], frame_label(capture, 1))
    assert len(fit.ids) >= 7 and set(fit.ids) >= {0, 1, 3, 4, 5, 6, 7}
    if how == "cover":
        assert fit.missing_ids == (2,) and 2 not in fit.ids
    assert fit.max_px < 0.5 and reprojection_of_truth(capture, 1, fit).max() < CORNER_TOLERANCE_PX


def test_a_displaced_detection_is_rejected(capture):
    detections = detect(capture, 1)
    shifted = [markers.Detection(d.id, d.corners_px + ([1.5, -1.0] if d.id == 5 else 0.0), d.edge_rms_px,
                                 d.detector_corners_px, d.cell_px) for d in detections]
    fit = markers.marker_homography(shifted, capture["document"]["markers"], frame_label(capture, 1))
    assert fit.rejected_ids == (5,) and 5 not in fit.ids and fit.missing_ids == ()
    assert reprojection_of_truth(capture, 1, fit).max() < CORNER_TOLERANCE_PX


def test_fewer_than_four_markers_is_one_line_naming_the_frame(capture):
    detections = detect(capture, 1, covered(capture, 1, [1, 3, 4, 6, 7]))
    assert [d.id for d in detections] == [0, 2, 5]
    with pytest.raises(markers.MarkerError) as caught:
        markers.marker_homography(detections, capture["document"]["markers"], frame_label(capture, 1))
    assert str(caught.value) == ("frames/frame_001.dng: 3 of 8 markers found (ids 0, 2, 5); a homography needs "
                                 "at least 4 markers")
    assert isinstance(caught.value, ValueError)


def test_ids_outside_the_layout_are_ignored(capture):
    layout = dict(LAYOUT, placements=LAYOUT["placements"][:6])
    black, pattern, white = sensor(capture)
    detections = markers.detect_markers(capture["frames"][1], black, pattern, layout, white)
    assert [d.id for d in detections] == [0, 1, 2, 3, 4, 5]


# --- mask ---------------------------------------------------------------------------------------------


def test_mask_holds_every_pixel_a_black_cell_touches_and_little_else(capture):
    n = 1
    fit = markers.marker_homography(detect(capture, n), capture["document"]["markers"], frame_label(capture, n))
    layout = markers.as_layout(capture["document"]["markers"])
    tight = markers.marker_mask(fit.receiver_from_pixel, layout, (NY, NX), margin_px=0.0)
    wide = markers.marker_mask(fit.receiver_from_pixel, layout, (NY, NX))
    # the homography's error is 0.01 to 0.03 px (above): touches that deep are the ones it must tell apart
    black, _ = touched(capture["setup"], layout, reach_px=0.5 - 0.05)
    _, square = touched(capture["setup"], layout, reach_px=0.5 + 0.05)
    assert black.sum() > 3000
    assert not np.any(black & ~tight)  # every pixel a black cell touches is masked
    assert not np.any(tight & ~square)  # and only those a marker square touches
    ring = wide & ~tight
    side = np.sqrt(tight.sum() / 8)  # px, about
    assert np.all(wide >= tight) and 0.8 < ring.sum() / (8 * 4 * side) < 1.6  # a ring of about 1 px


def touched(setup, layout, reach_px):
    """(pixels a black cell touches, pixels a marker square touches), (ny, nx), exactly: each black cell's
    square (and each marker's) projected by the true camera, a convex quadrilateral, tested for overlap with
    every pixel's square grown to +-reach_px by separating axes."""
    receiver = setup.poses[0].scene.receiver
    h, cell = 0.5 * layout.side_m, layout.cell_m
    black = np.zeros((NY, NX), bool)
    square = np.zeros((NY, NX), bool)
    for p in layout.placements:
        angle = np.radians(p.rotation_deg)
        turn = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        cells = [(-h + c * cell, h - (r + 1) * cell, cell)
                 for r, c in zip(*np.nonzero(printed.marker_bitmap(layout.dictionary, p.id)))]
        for target, pieces in ((black, cells), (square, [(-h, -h, 2 * h)])):
            for a0, b0, size in pieces:
                ab = np.array([[a0, b0], [a0 + size, b0], [a0 + size, b0 + size], [a0, b0 + size]])
                st = np.asarray(p.center_st_m) + ab @ turn.T
                quad, _ = project(setup.camera, receiver_points(receiver, st[:, 0], st[:, 1]))
                quad = np.asarray(quad)
                low = np.floor(quad.min(axis=0) - reach_px + 0.5).astype(int)
                high = np.ceil(quad.max(axis=0) + reach_px - 0.5).astype(int)
                for j in range(max(low[1], 0), min(high[1], NY - 1) + 1):
                    for i in range(max(low[0], 0), min(high[0], NX - 1) + 1):
                        pixel = np.array([[i - reach_px, j - reach_px], [i + reach_px, j - reach_px],
                                          [i + reach_px, j + reach_px], [i - reach_px, j + reach_px]])
                        target[j, i] |= _overlap(quad, pixel)
    return black, square


def _overlap(first, second) -> bool:
    for polygon in (first, second):
        edges = np.roll(polygon, -1, axis=0) - polygon
        for normal in np.stack([-edges[:, 1], edges[:, 0]], axis=1):
            a, b = first @ normal, second @ normal
            if a.max() <= b.min() or b.max() <= a.min():
                return False
    return True


def test_mask_refuses_a_negative_margin():
    with pytest.raises(ValueError, match="margin_px must be >= 0 px, got -1"):
        markers.marker_mask(np.eye(3), LAYOUT, (NY, NX), margin_px=-1.0)


# --- the accuracy table of docs/markers.md ------------------------------------------------------------


def measure(directory: Path) -> None:
    """Print, per frame and refinement, the corners' and the homography's errors against truth.json."""
    import jax

    jax.config.update("jax_enable_x64", True)
    _, setup = write(directory, force=True)
    document = json.loads((directory / "capture.json").read_text())
    truth = json.loads((directory / "truth.json").read_text())
    frames = []
    for frame in document["frames"]:
        with rawpy.imread(str(directory / frame["file"])) as raw:
            frames.append(raw.raw_image.copy())
    data = {"document": document, "truth": truth, "frames": frames, "setup": setup}
    print("frame                 refinement    corners rms / max [px]   homography vs truth rms / max [px]")
    for n in range(len(frames)):
        for refinement in markers.REFINEMENTS:
            detections = detect(data, n, refinement=refinement)
            errors = corner_errors(detections, true_corners(data, n))
            fit = markers.marker_homography(detections, document["markers"], frame_label(data, n))
            mapped = reprojection_of_truth(data, n, fit)
            print(f"{frame_label(data, n)}  {refinement:12s}  {math.sqrt(np.mean(errors**2)):.4f} / "
                  f"{errors.max():.4f}          {math.sqrt(np.mean(mapped**2)):.4f} / {mapped.max():.4f}"
                  f"   (rejected {list(fit.rejected_ids)})")


if __name__ == "__main__":
    measure(Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/shadowfit-markers-example"))
