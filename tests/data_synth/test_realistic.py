"""The realistic rendering path and sensor (data_synth.realistic, data_synth.capture).

* A pixel straddling a reference patch's border, and one half covered by
  the occluder's silhouette, hold the area-weighted mixture computed
  independently from the edge's projected line (clipping the pixel square),
  to the stated error; the centre sample does not.
* The PSF equals a direct 2-D convolution of a wider camera's image.
* The Monte Carlo path agrees with the exact one to its sampling error.
* Dark-current hot pixels grow with exposure time (excess ratio = time
  ratio); dark frames are written, listed and hold no light.
* truth.json records the path; bad plan values are one-line PlanErrors; the
  same seed gives byte-identical files.
"""

from __future__ import annotations

import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest
import rawpy

from data_synth import realistic
from data_synth.capture import CAPTURE_FILE, TRUTH_FILE, build_camera, prepare, render_dark_frames, write_capture
from data_synth.plan import DEFAULT_CAPTURE_SCENE_PATH, PlanError, RenderingPlan, load_plan, plan_from_dict
from data_synth.series import light_center
from render.camera import pixel_to_receiver, project
from render.irradiance import irradiance
from render.scene import albedo_at
from formats.scene_file import load_scene, scene_from_dict

DEMO_PLAN = "data_synth/data/demo_plan.json"
SUPERSAMPLED = RenderingPlan(path="supersampled", smooth_samples=4, edge_samples=32)
NX, NY = 32, 24  # px: the small camera of the capture tests
PITCH = 4.8e-6  # m
FOCAL = 0.25e-3  # m: the demo's field of view on 32 px


def small_plan(**changes) -> dict:
    plan = {
        "camera": {"position": [0.0, -2.0, 1.2], "look_at": [0.0, 0.2, 0.0], "focal_length_m": FOCAL,
                   "sensor_size_m": [NX * PITCH, NY * PITCH], "resolution": [NX, NY]},
        "sensor": {"read_noise_e": 3.0, "gain_e_per_dn": 1.5, "black_level_dn": 512},
        "exposures_s": [0.002, 0.008],
        "rendering": {"path": "supersampled", "smooth_samples": 2, "edge_samples": 8},
    }
    plan.update(changes)
    return plan


@pytest.fixture(scope="module")
def default_scene():
    scene, _ = load_scene(DEFAULT_CAPTURE_SCENE_PATH, jnp.float64)
    return scene


@pytest.fixture(scope="module")
def demo_render(default_scene):
    """The default scene's base pose through the demo camera (128 x 96 px), supersampled S = 4, E = 32."""
    plan, _ = load_plan(DEMO_PLAN)
    camera = build_camera(plan)
    image = realistic.render_pose(default_scene, camera, SUPERSAMPLED, 0.0, 1.0, 0, 0, light_center(default_scene))
    center = realistic.render_pose(default_scene, camera, RenderingPlan(path="center"), 0.0, 1.0, 0, 0)
    return camera, image, center.radiance


# --- an independent mixture: clip the pixel square by the projected edge ----------------------------


def clip_half_plane(polygon: np.ndarray, a: np.ndarray, b: np.ndarray, keep_left: bool) -> np.ndarray:
    """The part of a convex polygon (K, 2) on one side of the line a -> b (Sutherland-Hodgman)."""
    def side(p):
        s = (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
        return s if keep_left else -s
    out = []
    for k in range(len(polygon)):
        p, q = polygon[k], polygon[(k + 1) % len(polygon)]
        sp, sq = side(p), side(q)
        if sp >= 0:
            out.append(p)
        if sp * sq < 0:
            out.append(p + (q - p) * sp / (sp - sq))
    return np.array(out)


def area_and_centroid(polygon: np.ndarray):
    x, y = polygon[:, 0], polygon[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = 0.5 * cross.sum()
    return abs(area), np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6.0 * area)


def square(i: int, j: int) -> np.ndarray:
    return np.array([[i - 0.5, j - 0.5], [i + 0.5, j - 0.5], [i + 0.5, j + 0.5], [i - 0.5, j + 0.5]])


def receiver_radiance(scene, camera, xy, albedo=None):
    """rho / pi E at the receiver point seen through pixel coordinates xy (no occlusion test)."""
    _, points, _ = pixel_to_receiver(camera, scene.receiver, jnp.asarray(xy[0]), jnp.asarray(xy[1]))
    rho = albedo_at(scene.receiver, points) if albedo is None else albedo
    return float(rho * irradiance(scene, points[None])[0] / np.pi)


def projected(camera, points) -> np.ndarray:
    pixels, _ = project(camera, jnp.asarray(points))
    return np.asarray(pixels, np.float64)


def straddling_pixel(camera, start, end, side_point):
    """The pixel that the image of the world segment start -> end splits most evenly, and its two parts:
    (i, j, part on the side of side_point, the other part)."""
    a, b = projected(camera, [start, end])
    c = projected(camera, [side_point])[0]
    left = ((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])) > 0
    best = None
    for f in np.linspace(0.05, 0.95, 181):
        i, j = (int(round(v)) for v in a + f * (b - a))
        near = clip_half_plane(square(i, j), a, b, left)
        share = area_and_centroid(near)[0] if len(near) >= 3 else 0.0
        if best is None or abs(share - 0.5) < abs(best[0] - 0.5):
            best = (share, i, j, near, clip_half_plane(square(i, j), a, b, not left))
    assert 0.2 < best[0] < 0.8, best[0]
    return best[1:]


def tolerance(image) -> float:
    """The stated largest error of an edge pixel, in radiance units."""
    return realistic.STATED_ERROR["edge_samples_32"]["max"] * float(image.radiance.max())


def test_pixel_on_a_patch_border_holds_the_area_weighted_mixture(default_scene, demo_render):
    camera, image, center = demo_render
    receiver = default_scene.receiver
    # the patch's near border t = -0.1 m (the patch is 0.2 m wide at the origin), away from its corners
    i, j, patch_part, bare_part = straddling_pixel(camera, [-0.06, -0.1, 0.0], [0.06, -0.1, 0.0], [0.0, 0.0, 0.0])
    (area_patch, c_patch), (area_bare, c_bare) = area_and_centroid(patch_part), area_and_centroid(bare_part)
    assert abs(area_patch + area_bare - 1.0) < 1e-12
    truth = (area_patch * receiver_radiance(default_scene, camera, c_patch, receiver.patch_albedos[0])
             + area_bare * receiver_radiance(default_scene, camera, c_bare, receiver.albedo))
    assert image.edges[j, i]
    assert abs(image.radiance[j, i] - truth) <= tolerance(image)
    assert abs(center[j, i] - truth) > tolerance(image)  # the centre sample is off by more
    assert abs(image.radiance[j, i] - truth) < 0.2 * abs(center[j, i] - truth)


def test_pixel_half_covered_by_the_occluder_silhouette(default_scene, demo_render):
    camera, image, center = demo_render
    # the plate's left edge x = 0.175 m at z = 0.25 m; receiver points behind it are seen past the edge
    i, j, _, open_part = straddling_pixel(camera, [0.175, 0.0, 0.25], [0.175, 0.2, 0.25], [0.3, 0.1, 0.25])
    area_open, c_open = area_and_centroid(open_part)
    truth = area_open * receiver_radiance(default_scene, camera, c_open)  # the plate is black
    assert image.edges[j, i]
    assert abs(image.radiance[j, i] - truth) <= tolerance(image)
    assert abs(center[j, i] - truth) > 10 * tolerance(image)


def test_smooth_pixels_match_a_dense_sampling(default_scene, demo_render):
    """Away from edges the S x S midpoints agree with 64 x 64 midpoints to the stated smooth error."""
    camera, image, _ = demo_render
    rows, cols = np.nonzero(~image.edges)
    pick = np.random.default_rng(0).choice(rows.size, 8, replace=False)
    offsets = (np.arange(64) + 0.5) / 64 - 0.5
    for j, i in zip(rows[pick], cols[pick]):
        x, y = np.meshgrid(i + offsets, j + offsets)
        dense, _ = realistic.sample_radiance(default_scene, camera, jnp.asarray(x.ravel()), jnp.asarray(y.ravel()),
                                             jnp.zeros(3), None)
        error = abs(image.radiance[j, i] - float(np.mean(dense))) / image.radiance.max()
        assert error <= realistic.STATED_ERROR["smooth_samples_4"]["max"], (j, i, error)


def test_psf_equals_a_direct_convolution_of_a_wider_view(default_scene):
    sigma = 1.3  # px
    plan = plan_from_dict(small_plan())
    camera = build_camera(plan)
    blurred = realistic.render_pose(default_scene, camera, RenderingPlan(path="center"), sigma).radiance
    margin = realistic.psf_margin(sigma)
    wide = dataclasses.replace(plan.camera, resolution=(NX + 2 * margin, NY + 2 * margin),
                               sensor_size_m=((NX + 2 * margin) * PITCH, (NY + 2 * margin) * PITCH))
    sharp = realistic.render_pose(default_scene, build_camera(dataclasses.replace(plan, camera=wide)),
                                  RenderingPlan(path="center")).radiance  # pixel (i + margin, j + margin) = (i, j)
    radius = int(realistic.PSF_TRUNCATE * sigma + 0.5)
    offsets = np.arange(-radius, radius + 1)
    weights = np.exp(-0.5 * (offsets / sigma) ** 2)
    kernel = np.outer(weights, weights) / weights.sum() ** 2
    direct = np.zeros((NY, NX))
    for dj in offsets:
        for di in offsets:
            direct += kernel[dj + radius, di + radius] * sharp[margin + dj:margin + dj + NY, margin + di:margin + di + NX]
    np.testing.assert_allclose(blurred, direct, rtol=1e-12, atol=1e-12 * sharp.max())
    assert np.abs(blurred - sharp[margin:-margin, margin:-margin]).max() > 0.01 * sharp.max()


def test_monte_carlo_path_agrees_with_the_exact_irradiance(default_scene):
    camera = build_camera(plan_from_dict(small_plan()))
    exact = realistic.render_pose(default_scene, camera, RenderingPlan(path="supersampled", smooth_samples=1,
                                                                      edge_samples=4), seed=3)
    mc = realistic.render_pose(default_scene, camera, RenderingPlan(path="monte_carlo", smooth_samples=1, edge_samples=4,
                                                                   monte_carlo_method="sobol",
                                                                   monte_carlo_samples=256), seed=3)
    scale = exact.radiance.max()
    error = np.abs(mc.radiance - exact.radiance) / scale
    assert error.mean() < 2e-3 and error.max() < 2e-2
    assert error.max() > 0.0  # a different estimator indeed


# --- sensor: dark current, dark frames, PRNU --------------------------------------------------------------

DARK_SCENE = {
    "light": {"shape": "rect", "center": [0.0, 0.0, 1.0], "normal": [0.0, 0.0, -1.0], "u_axis": [1.0, 0.0, 0.0],
              "size": [0.5, 0.5], "radiance": 100.0},
    "receiver": {"albedo": 0.8, "patches": [{"center": [0.0, 0.0], "size": [0.2, 0.2], "albedo": 0.95}]},
    "occluders": [{"type": "quad", "center": [0.3, 0.1, 0.25], "normal": [0.0, 0.0, 1.0],
                   "u_axis": [1.0, 0.0, 0.0], "size": [0.25, 0.25]}],
}
DARK_PLAN = small_plan(
    exposures_s=[5e-6], hot_pixel_fraction=0.02, dark_current_hot_pixel_fraction=0.05,
    dark_current_hot_pixel_rate_e_per_s=[5e4, 2e5], dark_frames=[0.004, 0.016],
    sensor={"read_noise_e": 3.0, "gain_e_per_dn": 1.5, "black_level_dn": 512, "prnu_rms": 0.01,
            "psf_sigma_px": 0.7},
)


@pytest.fixture(scope="module")
def dark_capture(tmp_path_factory):
    scene, _ = scene_from_dict(DARK_SCENE)
    setup = prepare(scene, plan_from_dict(DARK_PLAN))
    base = tmp_path_factory.mktemp("dark")
    first = write_capture(base / "a", setup, seed=5, plan_data=DARK_PLAN)
    second = write_capture(base / "b", setup, seed=5, plan_data=DARK_PLAN)
    return first, second, setup


def read_mosaic(path) -> np.ndarray:
    with rawpy.imread(str(path)) as raw:
        return raw.raw_image.copy().astype(np.float64)


def test_dark_frames_are_written_listed_and_hold_no_light(dark_capture):
    directory, _, setup = dark_capture
    capture = json.loads((directory / CAPTURE_FILE).read_text())
    assert capture["dark_frames"] == [{"file": "dark/dark_000.dng", "exposure_time_s": 0.004, "iso": 100},
                                      {"file": "dark/dark_001.dng", "exposure_time_s": 0.016, "iso": 100}]
    truth = json.loads((directory / TRUTH_FILE).read_text())
    hot = np.zeros((NY, NX), bool)
    for kind in ("hot_pixels", "dark_current_hot_pixels"):
        hot[truth[kind]["rows"], truth[kind]["cols"]] = True
    for record in capture["dark_frames"]:
        mosaic = read_mosaic(directory / record["file"])
        cold = mosaic[~hot] - 512.0
        # only read noise: mean 0, sd sigma_r / g = 2 DN (the light frames' signal is hundreds of DN)
        assert abs(cold.mean()) < 5 * 2.0 / np.sqrt(cold.size) + 0.1 and 1.6 < cold.std() < 2.4


def test_dark_current_grows_with_exposure_and_fixed_offsets_do_not(dark_capture):
    directory, _, setup = dark_capture
    truth = json.loads((directory / TRUTH_FILE).read_text())
    frames = {f.exposure_time_s: read_mosaic(directory / f.file) for f in setup.dark_frames}
    dark = truth["dark_current_hot_pixels"]
    rows, cols, rate = np.array(dark["rows"]), np.array(dark["cols"]), np.array(dark["rate_e_per_s"])
    assert rows.size == round(0.05 * NX * NY) and rate.min() >= 5e4 and rate.max() <= 2e5
    excess = {t: frame[rows, cols] - 512.0 for t, frame in frames.items()}
    for t, values in excess.items():  # each pixel: rate t / g within 5 sigma of its shot and read noise
        sigma = np.sqrt(rate * t + 3.0**2) / 1.5
        assert np.all(np.abs(values - rate * t / 1.5) < 5 * sigma)
    ratio = excess[0.016].sum() / excess[0.004].sum()
    assert abs(ratio - 4.0) < 0.05 * 4.0
    fixed = truth["hot_pixels"]
    r, c, offset = np.array(fixed["rows"]), np.array(fixed["cols"]), np.array(fixed["offset_dn"])
    assert not set(zip(r, c)) & set(zip(rows, cols))
    for frame in frames.values():
        assert np.all(np.abs(frame[r, c] - 512.0 - offset) < 5 * 2.0)


def test_capture_and_truth_describe_the_realism(dark_capture):
    directory, _, setup = dark_capture
    capture = json.loads((directory / CAPTURE_FILE).read_text())
    truth = json.loads((directory / TRUTH_FILE).read_text())
    assert capture["sensor"]["prnu_rms"] == 0.01 and capture["optics"]["psf_sigma_px"] == 0.7
    rendering = truth["rendering"]
    assert rendering["path"] == "supersampled" and rendering["smooth_samples"] == 2
    assert rendering["edge_samples"] == 8 and rendering["psf_sigma_px"] == 0.7 and rendering["psf_margin_px"] == 3
    assert len(rendering["edge_pixels"]) == len(setup.poses) and rendering["edge_pixels"][0] > 0
    assert set(rendering["stated_error"]) >= {"smooth_max", "edge_rms", "edge_max", "scale"}
    assert truth["dark_frames"] == [{"file": "dark/dark_000.dng", "exposure_time_s": 0.004},
                                    {"file": "dark/dark_001.dng", "exposure_time_s": 0.016}]


def test_default_plans_are_realistic_and_the_centre_path_stays_available():
    for path in ("data_synth/data/default_plan.json", DEMO_PLAN):
        plan, _ = load_plan(path)
        assert plan.rendering.path == "supersampled" and plan.dark_frames_s
        assert plan.dark_current_hot_pixel_fraction > 0 and plan.hot_pixel_fraction > 0
    plan = plan_from_dict(small_plan(rendering={"path": "center"}))
    assert plan.rendering.path == "center"
    # A plan without rendering is realistic too (since 2026-12-17; it used the centre path before).
    assert plan_from_dict({k: v for k, v in small_plan().items() if k != "rendering"}).rendering.path == "supersampled"


def test_same_seed_gives_byte_identical_files(dark_capture):
    first, second, _ = dark_capture
    names = sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file())
    assert names == sorted(p.relative_to(second) for p in second.rglob("*") if p.is_file())
    assert any(str(n).startswith("dark/") for n in names)
    for name in names:
        assert (first / name).read_bytes() == (second / name).read_bytes(), name


def test_prnu_gain_map_has_the_planned_spread(dark_capture):
    from data_synth.capture import prnu_gain

    _, _, setup = dark_capture
    gain = prnu_gain(setup, 5)
    assert gain.shape == (NY, NX) and abs(gain.mean() - 1.0) < 5 * 0.01 / np.sqrt(gain.size)
    assert abs(gain.std() / 0.01 - 1.0) < 0.1
    assert prnu_gain(dataclasses.replace(setup, plan=plan_from_dict(small_plan())), 5) is None


def test_dark_frame_without_dark_current_is_only_read_noise(default_scene):
    setup = prepare(default_scene, plan_from_dict(small_plan(rendering={"path": "center"}, dark_frames=[0.01])))
    (frame, mosaic), = render_dark_frames(setup, 0)
    assert frame.file == "dark/dark_000.dng" and frame.index == len(setup.frames)
    assert abs(mosaic.astype(float).mean() - 512.0) < 0.5


# --- refusals ---------------------------------------------------------------------------------------------

BAD = {
    "negative psf": ({"sensor": {"psf_sigma_px": -1.0}}, "plan.sensor.psf_sigma_px must be in [0, 8] px, got -1.0 px"),
    "S < 1": ({"rendering": {"path": "supersampled", "smooth_samples": 0}},
              "plan.rendering.smooth_samples must be an integer from 1 to 64 samples per side, got 0"),
    "E < 1": ({"rendering": {"edge_samples": 0}}, "plan.rendering.edge_samples must be an integer from 1 to 256"),
    "unknown path": ({"rendering": {"path": "raytraced"}},
                     "plan.rendering.path must be one of center, supersampled, monte_carlo, got \"raytraced\""),
    "MC on a big camera": ({"camera": {"position": [0.0, -2.0, 1.2], "look_at": [0.0, 0.2, 0.0], "focal_length_m": 0.008,
                                       "sensor_size_m": [0.0049152, 0.0036864], "resolution": [1024, 768]},
                            "rendering": {"path": "monte_carlo"}},
                           "plan.rendering.path \"monte_carlo\" is limited to 12288 px (it is slow), got 1024 x 768 = "
                           "786432 px"),
    "negative rate": ({"dark_current_hot_pixel_rate_e_per_s": [-5.0, 10.0]},
                      "plan.dark_current_hot_pixel_rate_e_per_s[0] must be > 0 e-/s, got -5.0"),
    "rates reversed": ({"dark_current_hot_pixel_rate_e_per_s": [10.0, 5.0]}, "low <= high"),
    "dark fraction": ({"dark_current_hot_pixel_fraction": 1.0}, "plan.dark_current_hot_pixel_fraction must be in [0, 1"),
    "dark frame time": ({"dark_frames": [0.01, 0.0]}, "plan.dark_frames[1] must be > 0 s, got 0.0"),
    "negative prnu": ({"sensor": {"prnu_rms": -0.01}}, "plan.sensor.prnu_rms must be in [0, 0.5]"),
    "MC method": ({"rendering": {"monte_carlo_method": "solid-angle"}},
                  "plan.rendering.monte_carlo_method must be one of sobol, stratified, uniform"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_realism_values_are_one_line_plan_errors(case):
    changes, message = BAD[case]
    with pytest.raises(PlanError) as error:
        plan_from_dict(small_plan(**changes))
    assert message in str(error.value) and "\n" not in str(error.value)
