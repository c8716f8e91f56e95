"""Printed ArUco markers in capture plans: the layout format, its checks, and how they are rendered.

* The corner convention (corner 0 = (-h, +h) ... turned counter-clockwise by
  ``rotation_deg``), and the bitmaps are what OpenCV decodes.
* Every malformed layout is a one-line PlanError naming the field.
* Rendering: the black cells get ``black_albedo`` with the exact area average
  (a pixel's radiance against 1 - (1 - rho_b / rho) x its black coverage from
  a dense grid), and every pixel a marker edge crosses is an edge pixel.
* capture.json gets the layout (not the scene: the fitter does not know the
  markers); truth.json gets every pose's true corners in pixels.
  (The fit side, detection from rendered frames: tests/fit/test_markers.py.)
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from data_synth import markers
from data_synth.capture import capture_document, prepare, truth_document
from data_synth.plan import PlanError, RenderingPlan, plan_from_dict
from data_synth.realistic import render_pose
from formats.scene_file import scene_from_dict
from render.camera import pixel_to_receiver, project
from render.scene import receiver_points

SCENE = {
    "light": {"shape": "rect", "center": [0.0, 0.0, 1.2], "normal": [0.0, 0.0, -1.0], "u_axis": [1.0, 0.0, 0.0],
              "size": [0.4, 0.4], "radiance": 100.0},
    "receiver": {"albedo": 0.8, "patches": [{"center": [0.0, 0.0], "size": [0.15, 0.15], "albedo": 0.95}]},
}
LAYOUT = {"dictionary": "DICT_4X4_50", "side_m": 0.12, "black_albedo": 0.04,
          "placements": [{"id": 0, "center_st_m": [-0.3, -0.2], "rotation_deg": 0.0},
                         {"id": 7, "center_st_m": [0.3, -0.2], "rotation_deg": 90.0},
                         {"id": 3, "center_st_m": [0.0, 0.22], "rotation_deg": 37.0}]}
NX, NY = 128, 96  # px
PITCH = 38.4e-6  # m: 256 x 192 px of the tests' 19.2 um pixels, halved


def plan(**changes) -> dict:
    data = {"camera": {"position": [0.0, -0.7, 1.5], "look_at": [0.0, 0.0, 0.0], "focal_length_m": 0.008,
                       "sensor_size_m": [NX * PITCH, NY * PITCH], "resolution": [NX, NY]},
            "exposures_s": [0.0005], "markers": copy.deepcopy(LAYOUT)}
    data.update(changes)
    return data


def layout_with(**changes) -> dict:
    layout = copy.deepcopy(LAYOUT)
    layout.update(changes)
    return layout


def placement(k, **changes) -> dict:
    layout = copy.deepcopy(LAYOUT)
    layout["placements"][k].update(changes)
    return layout


def build(plan_dict, scene_dict=SCENE):
    scene, _ = scene_from_dict(scene_dict)
    return prepare(scene, plan_from_dict(plan_dict))


# --- the layout and its convention ----------------------------------------------------------------


def test_corner_convention_and_rotation():
    """Corner 0 = (-h, +h), 1 = (+h, +h), 2 = (+h, -h), 3 = (-h, -h); the turn is counter-clockwise (s towards t)."""
    layout = markers.layout_from_dict(LAYOUT)
    h = 0.06
    corners = markers.corners_st(layout)
    np.testing.assert_allclose(corners[0], [[-0.3 - h, -0.2 + h], [-0.3 + h, -0.2 + h], [-0.3 + h, -0.2 - h],
                                            [-0.3 - h, -0.2 - h]], atol=1e-15)
    # 90 deg: the marker's top-left corner goes to the bottom-left, its "up" (+b) points along -s
    np.testing.assert_allclose(corners[1], [[0.3 - h, -0.2 - h], [0.3 - h, -0.2 + h], [0.3 + h, -0.2 + h],
                                            [0.3 + h, -0.2 - h]], atol=1e-15)
    angle = np.radians(37.0)
    up = corners[2][0] - corners[2][3]  # corner 3 -> corner 0 is the marker's +b
    np.testing.assert_allclose(up / np.linalg.norm(up), [-np.sin(angle), np.cos(angle)], atol=1e-15)
    assert layout.cells_per_side == 6 and layout.cell_m == pytest.approx(0.02)
    assert markers.layout_from_dict(layout.to_dict()) == layout


def test_bitmaps_are_what_opencv_decodes():
    """The bitmap (True = black, row 0 at +b) drawn as an image decodes to its id with corner 0 at the top-left."""
    import cv2

    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50),
                                       cv2.aruco.DetectorParameters())
    for marker_id in (0, 7, 3, 49):
        black = markers.marker_bitmap("DICT_4X4_50", marker_id)
        assert black.shape == (6, 6) and black[0].all() and black[-1].all() and black[:, 0].all()
        image = np.full((100, 100), 255, np.uint8)
        image[20:80, 20:80] = np.where(np.kron(black, np.ones((10, 10), bool)), 0, 255)
        corners, ids, _ = detector.detectMarkers(image)
        assert ids.ravel().tolist() == [marker_id]
        np.testing.assert_allclose(corners[0].reshape(4, 2), [[19.5, 19.5], [79.5, 19.5], [79.5, 79.5], [19.5, 79.5]],
                                   atol=0.6)


@pytest.mark.parametrize("layout, message", [
    (layout_with(dictionary="DICT_4X4_51"), 'plan.markers.dictionary must be the name of an OpenCV predefined ArUco '
                                            'dictionary (cv2.aruco.DICT_*, e.g. DICT_4X4_50'),
    (layout_with(side_m=0), "plan.markers.side_m must be > 0 m, got 0"),
    (layout_with(black_albedo=1.0), "plan.markers.black_albedo must be in [0, 1), got 1.0"),
    (layout_with(placements=[]), "plan.markers.placements must list at least one marker, got []"),
    (layout_with(colour="black"), 'plan.markers: unknown key "colour"'),
    (placement(1, id=0), "plan.markers.placements[1].id 0 repeats plan.markers.placements[0].id: ids must be unique"),
    (placement(2, id=50), "plan.markers.placements[2].id must be an integer from 0 to 49 (DICT_4X4_50 holds 50 "
                          "markers), got 50"),
    (placement(2, id=True), "plan.markers.placements[2].id must be an integer from 0 to 49"),
    (placement(0, center_st_m=[0.1]), "plan.markers.placements[0].center_st_m must be a list of 2 numbers in m"),
    (placement(1, rotation_deg="90"), "plan.markers.placements[1].rotation_deg must be a number in deg"),
    (placement(1, center_st_m=[-0.3 + 0.13, -0.2]), "plan.markers.placements[1] (id 7) at [-0.17, -0.2] m overlaps "
                                                    "plan.markers.placements[0] (id 0) or its quiet zone: markers "
                                                    "must be at least one cell (0.02 m) apart"),
])
def test_malformed_layouts_are_one_line_plan_errors(layout, message):
    with pytest.raises(PlanError) as caught:
        plan_from_dict(plan(markers=layout))
    assert message in str(caught.value) and "\n" not in str(caught.value)


@pytest.mark.parametrize("layout, scene_change, message", [
    (placement(2, center_st_m=[0.0, 0.15]), None,
     "plan.markers.placements[2] (id 3) at [0, 0.15] m overlaps receiver.patches[0] or comes within one cell "
     "(0.02 m) of it: markers are printed on the bare receiver"),
    (placement(1, center_st_m=[0.62, -0.2]), None,
     "plan.markers.placements[1] (id 7) at [0.62, -0.2] m: corner "),
    (layout_with(black_albedo=0.5), {"albedo": 0.4},
     "plan.markers.black_albedo must be < the receiver's albedo 0.4 (the markers' white), got 0.5"),
])
def test_markers_the_scene_cannot_hold_are_refused(layout, scene_change, message):
    scene = copy.deepcopy(SCENE)
    if scene_change:
        scene["receiver"].update(scene_change)
    with pytest.raises(PlanError) as caught:
        build(plan(markers=layout), scene)
    assert message in str(caught.value) and "\n" not in str(caught.value)


def test_marker_out_of_view_in_a_series_pose_names_the_pose():
    data = plan(markers=placement(0, center_st_m=[0.3, 0.33]), series={"receiver_tilt": {"angles_deg": [-40.0, 40.0]}})
    with pytest.raises(PlanError) as caught:
        build(data)
    assert str(caught.value).startswith("plan.markers.placements[0] (id 0) at [0.3, 0.33] m: corner 0 of its quiet "
                                        "zone projects to pixel (93.1, -5.8) at receiver_tilt 40 deg, outside the "
                                        "128 x 96 px frame (a marker and its one-cell white margin must be in view)")


# --- rendering ------------------------------------------------------------------------------------


@pytest.mark.parametrize("path", ["supersampled", "center"])
def test_black_cells_have_the_black_albedo_with_exact_area_averages(path):
    """L with markers / L without = 1 - (1 - rho_b / rho) c, c the pixel's exact black coverage (each black
    cell projected into the image and clipped to the pixel squares); every pixel an edge crosses is an edge
    pixel (supersampled path); the centre path sees black exactly where the pixel centre is."""
    setup = build(plan())
    pose = setup.poses[0]
    rendering = RenderingPlan(path=path, smooth_samples=2, edge_samples=32)
    layout = setup.plan.markers
    raster = markers.marker_raster(layout)
    plain = render_pose(pose.scene, setup.camera, rendering)
    printed = render_pose(pose.scene, setup.camera, rendering, markers=raster)
    ratio = printed.radiance / plain.radiance
    contrast = 1.0 - layout.black_albedo / 0.8
    ny, nx = ratio.shape
    if path == "center":
        x, y = np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float))
        centre_st, _, _ = pixel_to_receiver(setup.camera, pose.scene.receiver, x, y)
        black = np.asarray(markers.black_at(raster, centre_st))
        assert black.sum() > 300
        np.testing.assert_allclose(ratio, np.where(black, 1.0 - contrast, 1.0), rtol=1e-12)
        return
    coverage = black_coverage(setup, layout, (ny, nx))
    inside = coverage > 1.0 - 1e-12
    straddling = (coverage > 1e-12) & ~inside
    assert inside.sum() > 300 and straddling.sum() > 300
    # the jitter's error: about 0.5 E^-1.5 = 0.3 % of the contrast per edge pixel (docs/capture.md)
    np.testing.assert_allclose(ratio, 1.0 - contrast * coverage, atol=0.01 * contrast)
    # inside: exact, but for the edge pixels among them (E x E jittered points, not the plain render's S x S)
    np.testing.assert_allclose(ratio[inside], 1.0 - contrast, rtol=1e-5)
    crossed = (coverage > 0.01) & (coverage < 0.99)  # a sliver's corner may slip between the samples (docs)
    assert printed.edges[crossed].all()


def black_coverage(setup, layout, shape) -> np.ndarray:
    """Each pixel's exact black fraction (ny, nx): every black cell's square, its corners projected by the
    camera (a homography keeps it a convex quadrilateral), clipped to the pixel squares (Sutherland-Hodgman)."""
    coverage = np.zeros(shape)
    receiver = setup.poses[0].scene.receiver
    cell = layout.cell_m
    h = 0.5 * layout.side_m
    for p in layout.placements:
        angle = np.radians(p.rotation_deg)
        turn = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        for row, column in zip(*np.nonzero(markers.marker_bitmap(layout.dictionary, p.id))):
            a0, b1 = -h + column * cell, h - row * cell
            ab = np.array([[a0, b1 - cell], [a0 + cell, b1 - cell], [a0 + cell, b1], [a0, b1]])
            st = np.asarray(p.center_st_m) + ab @ turn.T
            quad, _ = project(setup.camera, receiver_points(receiver, st[:, 0], st[:, 1]))
            quad = np.asarray(quad)
            low, high = np.floor(quad.min(axis=0) + 0.5).astype(int), np.floor(quad.max(axis=0) + 0.5).astype(int)
            for j in range(low[1], high[1] + 1):
                for i in range(low[0], high[0] + 1):
                    coverage[j, i] += _clipped_area(quad, i - 0.5, i + 0.5, j - 0.5, j + 0.5)
    return coverage


def _clipped_area(polygon, x0, x1, y0, y1) -> float:
    for axis, bound, keep_below in ((0, x0, False), (0, x1, True), (1, y0, False), (1, y1, True)):
        inside = (polygon[:, axis] <= bound) if keep_below else (polygon[:, axis] >= bound)
        clipped = []
        for k in range(len(polygon)):
            p, q = polygon[k], polygon[(k + 1) % len(polygon)]
            p_in, q_in = inside[k], inside[(k + 1) % len(polygon)]
            if p_in:
                clipped.append(p)
            if p_in != q_in:
                clipped.append(p + (q - p) * (bound - p[axis]) / (q[axis] - p[axis]))
        if len(clipped) < 3:
            return 0.0
        polygon = np.array(clipped)
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


# --- capture.json and truth.json ----------------------------------------------------------------------


def test_capture_json_has_the_layout_and_truth_the_corners():
    occluded = copy.deepcopy(SCENE)
    # a small quad between the camera and marker 0's corner 0 (s, t) = (-0.36, -0.14)
    corner = np.array([-0.36, -0.14, 0.0])
    camera = np.array([0.0, -0.7, 1.5])
    blocker = corner + 0.2 * (camera - corner)
    occluded["occluders"] = [{"type": "quad", "center": blocker.tolist(), "normal": [0.0, 0.0, 1.0],
                              "u_axis": [1.0, 0.0, 0.0], "size": [0.01, 0.01]}]
    data = plan(series={"receiver_tilt": {"angles_deg": [10.0]}})
    setup = build(data, occluded)
    document = capture_document(setup, False)
    assert document["markers"] == markers.layout_from_dict(LAYOUT).to_dict()
    assert len(document["scene"]["receiver"]["patches"]) == 1  # the fitter does not know the markers
    truth = truth_document(setup, 0, data)
    layout = setup.plan.markers
    for pose, record in zip(setup.poses, truth["poses"]):
        st = markers.corners_st(layout).reshape(-1, 2)
        pixels, _ = project(setup.camera, receiver_points(pose.scene.receiver, st[:, 0], st[:, 1]))
        assert [m["id"] for m in record["markers"]] == [0, 7, 3]
        np.testing.assert_allclose([m["corners_px"] for m in record["markers"]],
                                   np.asarray(pixels).reshape(3, 4, 2), atol=1e-9)
    base, tilted = truth["poses"]
    assert base["markers"][0]["corners_visible"] == [False, True, True, True]
    assert all(all(m["corners_visible"]) for m in tilted["markers"][1:])
    moved = np.subtract([m["corners_px"] for m in tilted["markers"]], [m["corners_px"] for m in base["markers"]])
    assert np.abs(moved).max() > 1.0  # the markers turn with the receiver


def test_plans_without_markers_write_no_marker_keys():
    data = plan()
    del data["markers"]
    setup = build(data)
    assert setup.marker_pixels == () and "markers" not in capture_document(setup, False)
    assert all("markers" not in pose for pose in truth_document(setup, 0, data)["poses"])
