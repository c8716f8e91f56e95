"""Lens calibration from a marker board (fit.lens_calibration), against independent truth.

The truth is OpenCV's own projection: a 5 x 4 board of 0.04 m markers (4 corners each, 80
points) seen from tilted poses by a 640 x 480 camera (f = 500 px, principal point at the image
centre) through ``cv2.projectPoints`` with k1 = -0.12, k2 = 0.03, plus Gaussian corner noise
(0.02 and 0.1 px). So:

* f, k1, k2 come back within 3 standard errors; over 30 seeds the pulls have a spread in
  [0.6, 1.6] (the stated errors are the scatter's), for 6 views and for one tilted view;
* the covariance computed here has OpenCV's standard errors on its diagonal;
* k1 = k2 = 0 comes back as 0; the held coefficients are exactly 0;
* model "none" on distorted data leaves a reprojection rms far above the noise (and is refused at
  the 1 px threshold, naming the worst view);
* :func:`render.distortion.distort` of the result reproduces ``cv2.projectPoints`` (one pixel
  convention);
* bad inputs are one-line LensCalibrationErrors;
* :func:`board_views` on Bayer mosaics of the board rendered with ``cv2.warpPerspective`` pairs
  each detected corner with its layout corner, and drops a frame with too few markers.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fit import lens_calibration as lc
from formats.marker_layout import corners_st, layout_from_dict, marker_bitmap

cv2 = pytest.importorskip("cv2")

NX, NY = 640, 480  # px
FOCAL = 500.0  # px
K1, K2 = -0.12, 0.03  # [1]
MARKER_SIDE = 0.04  # m
PITCH = 0.06  # m between marker centres
COLUMNS, ROWS = 5, 4
DISTANCE = 0.34  # m: the board fills most of the frame
# (tilt about x, tilt about y, turn about z) [deg]: every corner stays inside the frame
POSES_DEG = ((30, 0, 0), (-25, 15, 5), (0, 35, -5), (5, -30, 10), (20, 20, 0), (-20, -20, 15),
             (35, -10, 0), (-10, 30, -10), (15, -25, 8), (-30, 5, 0))
SEEDS = 30


def board_st() -> np.ndarray:
    """Marker corners (s, t) [m], (80, 2), in the layout's corner order."""
    h = 0.5 * MARKER_SIDE
    corners = []
    for j in range(ROWS):
        for i in range(COLUMNS):
            c = np.array([(i - (COLUMNS - 1) / 2) * PITCH, (j - (ROWS - 1) / 2) * PITCH])
            corners += [c + [-h, h], c + [h, h], c + [h, -h], c + [-h, -h]]
    return np.array(corners)


FACING = np.diag([1.0, -1.0, -1.0])  # camera_from_board of a board facing the camera: s right, t up (image y down)


def pose(tilts_deg, distance=DISTANCE):
    """(rvec, tvec) of the board tilted about the camera's x and y axes and turned about its normal."""
    ax, ay, az = np.radians(tilts_deg)
    rotation = (cv2.Rodrigues(np.array([ax, 0.0, 0.0]))[0] @ cv2.Rodrigues(np.array([0.0, ay, 0.0]))[0]
                @ cv2.Rodrigues(np.array([0.0, 0.0, az]))[0] @ FACING)
    return cv2.Rodrigues(rotation)[0].ravel(), np.array([0.0, 0.0, distance])


def camera_matrix(focal=FOCAL, nx=NX, ny=NY) -> np.ndarray:
    return np.array([[focal, 0.0, (nx - 1) / 2], [0.0, focal, (ny - 1) / 2], [0.0, 0.0, 1.0]])


def make_views(n, noise_px, seed, coefficients=(K1, K2, 0.0, 0.0, 0.0), poses=POSES_DEG):
    rng = np.random.default_rng(seed)
    st = board_st()
    views = []
    for k, tilts in enumerate(poses[:n]):
        rvec, tvec = pose(tilts)
        px = cv2.projectPoints(np.column_stack([st, np.zeros(len(st))]), rvec, tvec, camera_matrix(),
                               np.asarray(coefficients, np.float64))[0].reshape(-1, 2)
        views.append((st, px + rng.normal(0.0, noise_px, px.shape), f"view {k}"))
    return views


def test_poses_stay_inside_the_frame():
    for _, px, label in make_views(len(POSES_DEG), 0.0, 0):
        assert px.min() > 0.0 and px[:, 0].max() < NX - 1 and px[:, 1].max() < NY - 1, label


@pytest.mark.parametrize("noise_px", [0.02, 0.1])
def test_recovers_focal_and_coefficients_within_three_standard_errors(noise_px):
    result = lc.calibrate_lens(make_views(6, noise_px, 1), (NX, NY))
    assert abs(result.focal_px[1] - FOCAL) < 3 * result.focal_standard_error_px[1]
    assert abs(result.k1 - K1) < 3 * result.coefficient_standard_errors[0]
    assert abs(result.k2 - K2) < 3 * result.coefficient_standard_errors[1]
    assert result.focal_px[0] == result.focal_px[1]
    assert result.principal_point_px == ((NX - 1) / 2, (NY - 1) / 2)
    assert result.p1 == result.p2 == result.k3 == 0.0
    assert result.coefficient_standard_errors[2:] == (0.0, 0.0, 0.0)
    assert result.rms_px == pytest.approx(math.sqrt(2) * noise_px, rel=0.2)  # |e| of 2D Gaussian noise
    assert result.views == 6 and result.points == 6 * 80 and len(result.view_rms_px) == 6


@pytest.mark.parametrize("n_views, model", [(6, "radial2"), (1, "radial2"), (6, "radial3"),
                                            (3, "radial2_tangential")])
def test_pulls_over_seeds_have_unit_spread(n_views, model):
    """The stated standard errors are the scatter: (estimate - truth) / error has a spread in [0.6, 1.6]."""
    truth = {"f": FOCAL, "k1": K1, "k2": K2, "p1": 0.0, "p2": 0.0, "k3": 0.0}
    pulls = {name: [] for name in ("f",) + lc.MODELS[model]}
    for seed in range(SEEDS):
        result = lc.calibrate_lens(make_views(n_views, 0.1, 100 + seed), (NX, NY), model=model)
        values = dict(zip(lc.COEFFICIENTS, zip(result.coefficients, result.coefficient_standard_errors)))
        values["f"] = (result.focal_px[1], result.focal_standard_error_px[1])
        for name in pulls:
            value, error = values[name]
            pulls[name].append((value - truth[name]) / error)
    for name, values in pulls.items():
        assert 0.6 <= np.std(values) <= 1.6, (name, np.std(values))
        assert abs(np.mean(values)) < 3.0 / math.sqrt(SEEDS) + 0.2, (name, np.mean(values))


def test_covariance_diagonal_is_opencvs_standard_errors():
    result = lc.calibrate_lens(make_views(4, 0.1, 2), (NX, NY), model="radial2_tangential")
    assert result.free_parameters == ("f", "k1", "k2", "p1", "p2")
    stated = [result.focal_standard_error_px[1], *result.coefficient_standard_errors[:4]]
    np.testing.assert_allclose(np.sqrt(np.diag(result.covariance)), stated, rtol=0.02)
    np.testing.assert_allclose(result.covariance, result.covariance.T, rtol=1e-9)


def test_zero_distortion_is_recovered_as_zero():
    result = lc.calibrate_lens(make_views(6, 0.02, 3, coefficients=(0.0,) * 5), (NX, NY))
    assert abs(result.k1) < 3 * result.coefficient_standard_errors[0]
    assert abs(result.k2) < 3 * result.coefficient_standard_errors[1]
    assert abs(result.k1) < 1e-3 and abs(result.k2) < 3e-3
    assert abs(result.focal_px[1] - FOCAL) < 3 * result.focal_standard_error_px[1]


def test_model_none_on_distorted_data_leaves_a_large_rms():
    views = make_views(6, 0.02, 4)
    held = lc.calibrate_lens(views, (NX, NY), model="none", max_rms_px=math.inf)
    free = lc.calibrate_lens(views, (NX, NY), model="radial2")
    assert held.coefficients == (0.0,) * 5 and held.free_parameters == ("f",)
    assert held.rms_px > 1.0 > 0.05 > free.rms_px  # the distortion's pixels, against the noise's
    with pytest.raises(lc.LensCalibrationError, match=r"^view \d: reprojection rms .* exceeds 1 px") as caught:
        lc.calibrate_lens(views, (NX, NY), model="none")
    worst = held.view_labels[int(np.argmax(held.view_rms_px))]
    assert str(caught.value).startswith(worst + ":") and "\n" not in str(caught.value)


def test_radial1_holds_the_other_coefficients_at_zero():
    result = lc.calibrate_lens(make_views(3, 0.02, 5, coefficients=(K1, 0.0, 0.0, 0.0, 0.0)), (NX, NY),
                               model="radial1")
    assert (result.k2, result.p1, result.p2, result.k3) == (0.0, 0.0, 0.0, 0.0)
    assert abs(result.k1 - K1) < 3 * result.coefficient_standard_errors[0]
    assert "CALIB_FIX_K2" in result.flag_names and "CALIB_ZERO_TANGENT_DIST" in result.flag_names


def test_free_principal_point_and_aspect():
    result = lc.calibrate_lens(make_views(6, 0.02, 6), (NX, NY), fix_principal_point=False, square_pixels=False)
    assert result.free_parameters == ("fx", "fy", "cx", "cy", "k1", "k2")
    for value, truth, error in zip(result.focal_px + result.principal_point_px,
                                   (FOCAL, FOCAL, (NX - 1) / 2, (NY - 1) / 2),
                                   result.focal_standard_error_px + result.principal_point_standard_error_px):
        assert 0.0 < error and abs(value - truth) < 3 * error


def test_render_distortion_reproduces_opencv_projection():
    """distort(ideal pinhole pixel) with the result's coefficients == cv2.projectPoints with them."""
    coefficients = (K1, K2, 2e-3, -1.5e-3, 0.0)
    result = lc.calibrate_lens(make_views(6, 0.02, 7, coefficients=coefficients), (NX, NY),
                               model="radial2_tangential")
    from render.distortion import distort

    st = board_st()
    points = np.column_stack([st, np.zeros(len(st))])
    rvec, tvec = pose((20, -15, 5))
    k = result.camera_matrix()
    ideal = cv2.projectPoints(points, rvec, tvec, k, np.zeros(5))[0].reshape(-1, 2)
    expected = cv2.projectPoints(points, rvec, tvec, k, np.asarray(result.coefficients))[0].reshape(-1, 2)
    x, y = distort(result.lens_distortion(np.float64), ideal[:, 0], ideal[:, 1])
    np.testing.assert_allclose(np.column_stack([x, y]), expected, atol=1e-9)
    assert np.max(np.abs(expected - ideal)) > 5.0  # the distortion is not negligible here
    assert abs(result.p1 - 2e-3) < 3 * result.coefficient_standard_errors[2]


def test_as_dict_is_json():
    result = lc.calibrate_lens(make_views(3, 0.1, 8), (NX, NY))
    document = json.loads(json.dumps(result.as_dict()))
    assert document["model"] == "radial2" and document["coefficients"]["k1"] == result.k1
    assert document["view_rms_px"]["view 0"] == result.view_rms_px[0]
    assert np.array(document["covariance"]).shape == (3, 3)


def test_one_tilted_view_determines_radial2_but_not_radial3():
    views = make_views(1, 0.1, 9)
    result = lc.calibrate_lens(views, (NX, NY))
    assert abs(result.focal_px[1] - FOCAL) < 3 * result.focal_standard_error_px[1]
    assert abs(result.k1 - K1) < 3 * result.coefficient_standard_errors[0]
    with pytest.raises(lc.LensCalibrationError, match=r"^views: 1 view\(s\) \(view 0\) do not determine model 'radial3'"):
        lc.calibrate_lens(views, (NX, NY), model="radial3")


def test_a_view_facing_the_camera_does_not_determine_f():
    views = make_views(1, 0.02, 10, poses=((0, 0, 10),))
    with pytest.raises(lc.LensCalibrationError, match=r"^views: the 1 view\(s\) do not determine f, k1, k2"):
        lc.calibrate_lens(views, (NX, NY))


def one_line(call, pattern):
    with pytest.raises(lc.LensCalibrationError, match=pattern) as caught:
        call()
    assert "\n" not in str(caught.value)
    assert isinstance(caught.value, ValueError)


def test_bad_inputs_are_one_line_errors():
    good = make_views(2, 0.02, 11)
    st, px, _ = good[0]
    one_line(lambda: lc.calibrate_lens([], (NX, NY)), r"^views: none given")
    one_line(lambda: lc.calibrate_lens([(st[:3], px[:3], "few")], (NX, NY)), r"^few: 3 points; a view needs at least 4")
    one_line(lambda: lc.calibrate_lens([(st[:4], px[:4], "four")], (NX, NY)),
             r"^views: 4 points give 8 coordinates for 9 free parameters")
    one_line(lambda: lc.calibrate_lens([(st, px[:-1], "short")], (NX, NY)), r"^short: object_st and image_px must")
    bad = px.copy()
    bad[3, 0] = np.nan
    one_line(lambda: lc.calibrate_lens([(st, bad, "nan")], (NX, NY)), r"^nan: object_st \[m\] and image_px \[px\] must be finite")
    one_line(lambda: lc.calibrate_lens(good, (NX, NY), model="fisheye"), r"^model must be one of none, radial1")
    one_line(lambda: lc.calibrate_lens(good, (NX, 0)), r"^image_size must be two positive integers")
    one_line(lambda: lc.calibrate_lens(good, (NX, NY), initial_focal_px=-3.0), r"^initial_focal_px must be a finite f > 0 px")
    shuffled = good[1][1][np.random.default_rng(0).permutation(len(st))]
    one_line(lambda: lc.calibrate_lens([good[0], (st, shuffled, "shuffled")], (NX, NY)),
             r"^(shuffled: reprojection rms|views: the calibration is not finite|views: cv2)")


def test_initial_focal_from_homographies():
    views = make_views(3, 0.02, 12)
    assert lc.initial_focal(views, (NX, NY), ((NX - 1) / 2, (NY - 1) / 2)) == pytest.approx(FOCAL, rel=0.1)
    facing = make_views(1, 0.0, 12, coefficients=(0.0,) * 5, poses=((0, 0, 0),))
    assert lc.initial_focal(facing, (NX, NY), ((NX - 1) / 2, (NY - 1) / 2)) == lc.FALLBACK_FOCAL_PER_WIDTH * NX


# --- board_views on rendered mosaics ----------------------------------------------------------------

MOSAIC_NX, MOSAIC_NY, MOSAIC_FOCAL = 320, 240, 250.0  # px
SUPERSAMPLING = 4  # fine pixels per pixel side
TEXELS_PER_CELL = 12
BLACK_DN, WHITE_DN, SIGNAL_DN = 512, 16383, 6000.0
SITE_GAINS = np.array([[0.8, 1.0], [1.05, 1.3]])  # RGGB sites on the grey board
LAYOUT = {"dictionary": "DICT_4X4_50", "side_m": MARKER_SIDE, "black_albedo": 0.04,
          "placements": [{"id": j * COLUMNS + i, "center_st_m": [(i - 2) * PITCH, (j - 1.5) * PITCH], "rotation_deg": 0.0}
                         for j in range(ROWS) for i in range(COLUMNS)]}


def board_texture(layout):
    """Albedo texture of the board (rows from +t down) and texture -> (s, t) [m] as a 3 x 3 matrix."""
    texel = layout.cell_m / TEXELS_PER_CELL
    half_s, half_t = 0.5 * COLUMNS * PITCH, 0.5 * ROWS * PITCH
    nu, nv = int(round(2 * half_s / texel)), int(round(2 * half_t / texel))
    texture = np.ones((nv, nu), np.float32)
    for placement in layout.placements:
        cells = marker_bitmap(layout.dictionary, placement.id)
        block = np.where(np.kron(cells, np.ones((TEXELS_PER_CELL, TEXELS_PER_CELL))), layout.black_albedo, 1.0)
        s0 = placement.center_st_m[0] - 0.5 * layout.side_m
        t0 = placement.center_st_m[1] + 0.5 * layout.side_m
        u0, v0 = int(round((s0 + half_s) / texel)), int(round((half_t - t0) / texel))
        texture[v0:v0 + block.shape[0], u0:u0 + block.shape[1]] = block
    # texel (u, v)'s centre is (s, t) = (-half_s + (u + 1/2) texel, half_t - (v + 1/2) texel)
    st_from_texture = np.array([[texel, 0.0, -half_s + 0.5 * texel], [0.0, -texel, half_t - 0.5 * texel],
                                [0.0, 0.0, 1.0]])
    return texture, st_from_texture


def render_mosaic(layout, tilts_deg, covered_ids=()):
    """A RGGB mosaic [DN] of the board in a pose (pinhole, no distortion) and its pixel <- (s, t) homography."""
    texture, st_from_texture = board_texture(layout)
    rvec, tvec = pose(tilts_deg)
    rotation = cv2.Rodrigues(rvec)[0]
    pixel_from_st = camera_matrix(MOSAIC_FOCAL, MOSAIC_NX, MOSAIC_NY) @ np.column_stack(
        [rotation[:, 0], rotation[:, 1], tvec])
    ss = SUPERSAMPLING
    fine_from_pixel = np.array([[ss, 0.0, (ss - 1) / 2], [0.0, ss, (ss - 1) / 2], [0.0, 0.0, 1.0]])
    fine = cv2.warpPerspective(texture, fine_from_pixel @ pixel_from_st @ st_from_texture,
                               (MOSAIC_NX * ss, MOSAIC_NY * ss), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=1.0)
    albedo = fine.reshape(MOSAIC_NY, ss, MOSAIC_NX, ss).mean(axis=(1, 3)).astype(np.float64)
    mosaic = BLACK_DN + SIGNAL_DN * albedo * np.tile(SITE_GAINS, (MOSAIC_NY // 2, MOSAIC_NX // 2))
    for marker_id in covered_ids:  # a grey card over the marker
        corners = np.array([pixel_from_st @ np.append(c, 1.0) for c in corners_st(layout)[marker_id]])
        corners = corners[:, :2] / corners[:, 2:]
        x0, y0 = np.floor(corners.min(axis=0)).astype(int) - 3
        x1, y1 = np.ceil(corners.max(axis=0)).astype(int) + 4
        mosaic[max(y0, 0):y1, max(x0, 0):x1] = BLACK_DN + 0.5 * SIGNAL_DN
    return np.rint(mosaic).astype(np.uint16), pixel_from_st


@pytest.fixture(scope="module")
def rendered():
    layout = layout_from_dict(LAYOUT)
    frames, truths = [], []
    for n, tilts in enumerate(((25, 0, 0), (0, -30, 10), (-20, 20, 5))):
        mosaic, pixel_from_st = render_mosaic(layout, tilts)
        frames.append((mosaic, BLACK_DN, WHITE_DN, "RGGB", f"frame_{n}.dng"))
        truths.append(pixel_from_st)
    covered, _ = render_mosaic(layout, (10, 10, 0), covered_ids=range(17))
    frames.append((covered, BLACK_DN, WHITE_DN, "RGGB", "covered.dng"))
    return layout, frames, truths


def test_board_views_pair_detected_corners_with_the_layout(rendered):
    layout, frames, truths = rendered
    views, dropped = lc.board_views(frames, layout)
    assert [label for _, _, label in views] == ["frame_0.dng", "frame_1.dng", "frame_2.dng"]
    assert dropped == [("covered.dng", "3 of 20 markers found (ids 17, 18, 19); a view needs at least 4")]
    for (st, px, label), pixel_from_st in zip(views, truths):
        assert st.shape == px.shape and len(st) % 4 == 0 and len(st) >= 4 * 18, (label, st.shape)
        mapped = np.column_stack([st, np.ones(len(st))]) @ pixel_from_st.T
        errors = np.linalg.norm(mapped[:, :2] / mapped[:, 2:] - px, axis=1)
        assert errors.max() < 0.1, (label, errors.max())
    result = lc.calibrate_lens(views, (MOSAIC_NX, MOSAIC_NY))
    assert result.rms_px < 0.1
    assert abs(result.focal_px[1] - MOSAIC_FOCAL) < 0.01 * MOSAIC_FOCAL
    assert abs(result.k1) < 0.02 and abs(result.k2) < 0.05


def test_board_views_with_no_usable_frame_is_an_error(rendered):
    layout, frames, _ = rendered
    with pytest.raises(lc.LensCalibrationError,
                       match=r"^board_views: no frame gives a view of the board \(covered.dng: 3 of 20 markers found"):
        lc.board_views(frames[-1:], layout)
