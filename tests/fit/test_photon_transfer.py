"""Photon transfer (fit.photon_transfer): the conversion gain and read noise from the light frames.

* A capture directory written by data_synth (a reference patch, an occluder's silhouette and soft
  shadow in view, PRNU 1 %, fixed-offset and dark-current hot pixels, a 1-2-4-8 ms bracket,
  128 x 96 px) and loaded back: the gain within 2 % of the truth (the issue's requirement) and
  within 3 standard errors, the read noise within 3 standard errors; binned 2 x 2 likewise.
* PRNU: a single-frame spatial-variance estimate is biased by PRNU 1 % (by far more than 2 %), the
  pair differences are not; without PRNU both agree (the bias is PRNU's).
* Pulls of the gain and the read noise over 20 noise seeds have mean ~0 and spread ~1 (the
  standard errors are right, also with pairs that share a frame).
* Fixed-offset hot pixels (2 % of the frame) leave the estimate where it is without them, in a
  bracket and in repeats; a 10 % shutter error is caught by the measured exposure ratio.
* One-line errors for what is missing.

Frames other than the data_synth capture are drawn by the project's sensor model
(render.sensor.simulate_raw: Poisson shot noise, Gaussian read noise, rounding, clipping) from a
test chart: a black strip, a smooth gradient, uniform patches at several levels, one clipping in
the longest exposure.
"""

from __future__ import annotations

import copy
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fit import load_capture
from fit.capture_file import binned
from fit.photon_transfer import (
    QUANTISATION_VARIANCE,
    PhotonTransferError,
    estimate_from_capture,
    estimate_gain,
)
from render.sensor import QUANTISATION_VARIANCE as SENSOR_QUANTISATION_VARIANCE
from render.sensor import Sensor, simulate_raw
from tests.fit.synthetic import PLAN, SCENE, write

GAIN, READ, BLACK, WHITE = 1.5, 3.0, 512.0, 16383.0  # e-/DN, e-, DN, DN: the plans' sensor defaults
NY, NX = 96, 128  # px
EXPOSURES_MS = (1.0, 2.0, 4.0, 8.0)  # ms
PRNU = 0.01  # [1]
HOT_OFFSET = (0.1, 0.5)  # fraction of white - black a fixed-offset hot pixel adds (as data_synth)
SEEDS = 20
Z = 3.0  # tolerance in standard errors


def _chart() -> np.ndarray:
    """Mean photo-electrons per millisecond of exposure [e-/ms], (NY, NX): a black strip (an occluder),
    a smooth gradient, and a row of uniform patches (one brighter than the 8 ms frame's white level)."""
    y, x = np.mgrid[0:NY, 0:NX]
    rate = 150.0 + 1800.0 * (x / NX) ** 2
    levels = (25.0, 300.0, 700.0, 1300.0, 4000.0)
    for k, level in enumerate(levels):
        patch = (y >= 60) & (y < 88) & (x >= 10 + 23 * k) & (x < 30 + 23 * k)
        rate = np.where(patch, level, rate)
    return np.where(x < 6, 0.0, rate)


def _patches() -> list:
    """The chart's uniform patches, each shrunk by 2 px (no edge pixels), as boolean masks."""
    y, x = np.mgrid[0:NY, 0:NX]
    return [(y >= 62) & (y < 86) & (x >= 12 + 23 * k) & (x < 28 + 23 * k) for k in range(5)]


SENSOR = Sensor(responsivity=jnp.ones(3), gain=jnp.asarray(GAIN), read_noise=jnp.asarray(READ),
                black_level=jnp.asarray(BLACK), white_level=jnp.asarray(WHITE), bit_depth=14)
_draw = jax.jit(simulate_raw)


def _frames(seed, exposures_ms=EXPOSURES_MS, prnu=PRNU, hot_fraction=0.0, actual_ms=None, rate=None):
    """(signal [DN], exposure [s], pose, clipped) of one pose photographed through the sensor model.

    ``actual_ms``: the exposures the shutter really gave (default the nominal ones)."""
    rng = np.random.default_rng([seed, 7])
    rate = _chart() if rate is None else rate
    if prnu:
        rate = rate * np.maximum(1.0 + prnu * rng.standard_normal(rate.shape), 0.0)
    hot = rng.choice(NY * NX, int(round(hot_fraction * NY * NX)), replace=False)
    offset = np.round(rng.uniform(*HOT_OFFSET, hot.size) * (WHITE - BLACK))
    raws = []
    for k, t in enumerate(exposures_ms if actual_ms is None else actual_ms):
        raw = np.array(_draw(jax.random.fold_in(jax.random.PRNGKey(seed), k), SENSOR, jnp.asarray(rate * t)))
        flat = raw.reshape(-1)
        flat[hot] = np.minimum(flat[hot] + offset, WHITE)
        raws.append(raw)
    raw = np.stack(raws)
    return (raw - BLACK, np.asarray(exposures_ms) * 1e-3, np.zeros(len(exposures_ms), int),
            raw >= WHITE - 2.0)


# --- the data_synth capture ----------------------------------------------------------------------

CAPTURE_OCCLUDER = {"type": "quad", "center": [0.15, 0.2, 0.3], "normal": [0.0, 0.0, 1.0],
                    "u_axis": [1.0, 0.0, 0.0], "size": [0.25, 0.25]}  # its silhouette and soft shadow in view


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """A data_synth capture of 128 x 96 px (the field of view of tests/fit/synthetic.py's camera),
    f/3 so that the 1-2-4-8 ms bracket exposes like the 96 px plan's at f/4 (the 8 ms frame clips
    the reference patch), PRNU 1 %, 0.2 % fixed-offset and 0.3 % dark-current hot pixels, loaded
    with fit.capture_file.load_capture."""
    scene = copy.deepcopy(SCENE)
    scene["occluders"] = [CAPTURE_OCCLUDER]
    plan = copy.deepcopy(PLAN)
    pitch = 4.8e-6 * 96 / NX
    plan["camera"].update(sensor_size_m=[NX * pitch, NY * pitch], resolution=[NX, NY])
    plan["exposures_s"] = [t * 1e-3 for t in EXPOSURES_MS]
    plan["sensor"] = {"prnu_rms": PRNU, "f_number": 3.0, "gain_e_per_dn": GAIN, "read_noise_e": READ}
    plan["hot_pixel_fraction"] = 0.002
    plan["dark_current_hot_pixel_fraction"] = 0.003
    plan["dark_current_hot_pixel_rate_e_per_s"] = [2e5, 2e6]  # 200 to 2000 e- at 1 ms: far above the noise
    plan["rendering"] = {"path": "supersampled", "smooth_samples": 2, "edge_samples": 16}
    directory = write(tmp_path_factory.mktemp("photon_transfer") / "capture", seed=0, scene=scene, plan=plan)
    return load_capture(directory)


def test_gain_from_a_synthetic_capture_within_two_percent(capture):
    assert capture.clipped[-1].any() and not capture.clipped[0].any()  # the bracket reaches the white level
    result = estimate_from_capture(capture)
    error = result.gain_e_per_dn - GAIN
    assert abs(error) < 0.02 * GAIN  # the requirement
    assert abs(error) < Z * result.gain_stderr_e_per_dn
    assert result.gain_stderr_e_per_dn < 0.01 * GAIN  # so that 2 % is a real test (measured 0.8 %)
    # read noise: measured 3.0 +- 0.26 e- here (the capture has few dark pixels: the occluder's silhouette)
    assert abs(result.read_noise_e - READ) < Z * result.read_noise_stderr_e
    assert result.read_noise_stderr_e < 0.12 * READ
    assert len(result.pairs) == 6 and result.pixels_used > 0.95 * NX * NY
    assert 0.7 < result.reduced_chi_square < 1.4
    for gain, stderr in result.site_gain_e_per_dn.values():  # every CFA channel has the one gain
        assert abs(gain - GAIN) < Z * stderr
    assert set(result.site_gain_e_per_dn) == {"R", "G1", "G2", "B"}


def test_capture_without_the_hot_pixel_mask(capture):
    """The loader's hot mask was found with the capture's gain; without it the estimate is the same."""
    masked = estimate_from_capture(capture, site_gains=False)
    unmasked = estimate_from_capture(capture, use_hot_mask=False, site_gains=False)
    assert abs(unmasked.gain_e_per_dn - masked.gain_e_per_dn) < 0.3 * masked.gain_stderr_e_per_dn
    assert abs(unmasked.read_noise_e - masked.read_noise_e) < 0.3 * masked.read_noise_stderr_e
    assert unmasked.offset_pixels > 0  # the fixed-offset hot pixels, found by the pairs themselves


def test_binned_capture(capture):
    """A 2 x 2 binned value is the sum of 4 pixels: the slope stays 1 / g, the intercept is 4 sigma_DN^2."""
    result = estimate_from_capture(binned(capture, 2), site_gains=False)
    assert result.pixels_per_value == 4
    assert abs(result.gain_e_per_dn - GAIN) < Z * result.gain_stderr_e_per_dn
    assert abs(result.read_noise_e - READ) < Z * result.read_noise_stderr_e


# --- the effects the method handles ----------------------------------------------------------------


def _single_frame_gain(signal, exposure_s, clipped):
    """The naive estimate: each uniform patch's spatial variance in one frame against its mean, a
    least-squares line over patches and frames, gain = 1 / slope [e-/DN]. PRNU adds (p S)^2."""
    means, variances = [], []
    for f in range(len(exposure_s)):
        for patch in _patches():
            values = signal[f][patch & ~clipped[f]]
            if values.size > 100:
                means.append(values.mean())
                variances.append(values.var(ddof=1))
    slope, _ = np.polyfit(means, variances, 1)
    return 1.0 / slope


def test_prnu_biases_a_single_frame_estimate_but_not_the_pairs():
    with_prnu = _frames(seed=3)
    without = _frames(seed=3, prnu=0.0)
    naive, naive_clean = _single_frame_gain(*with_prnu[:2], with_prnu[3]), _single_frame_gain(*without[:2], without[3])
    result = estimate_gain(*with_prnu, site_gains=False)
    assert abs(naive_clean - GAIN) < 0.03 * GAIN  # without PRNU the naive estimate is fine ...
    assert naive < 0.8 * GAIN  # ... with 1 % it is low by more than 20 % (measured: 0.66 e-/DN, naive 1.51 without)
    assert abs(result.gain_e_per_dn - GAIN) < Z * result.gain_stderr_e_per_dn  # the pairs cancel it
    assert abs(result.gain_e_per_dn - GAIN) < 0.02 * GAIN


def test_pulls_over_noise_seeds():
    gains, read = [], []
    for seed in range(SEEDS):
        result = estimate_gain(*_frames(seed), site_gains=False)
        gains.append((result.gain_e_per_dn - GAIN) / result.gain_stderr_e_per_dn)
        read.append((result.read_noise_e - READ) / result.read_noise_stderr_e)
    for pulls in (np.array(gains), np.array(read)):
        assert abs(pulls.mean()) < Z / math.sqrt(SEEDS)
        assert 0.6 < pulls.std(ddof=1) < 1.5


@pytest.mark.parametrize("exposures_ms", [EXPOSURES_MS, (2.0, 2.0, 4.0, 4.0)], ids=["bracket", "repeats"])
def test_fixed_offset_hot_pixels_do_not_bias(exposures_ms):
    """2 % hot pixels with offsets of 0.1 to 0.5 of the range; no valid mask. In a pair with r != 1 they
    are far off the line; in a repeat the offset cancels in d but not in the pixel's mean, so the pose's
    other pairs must find them."""
    clean = estimate_gain(*_frames(5, exposures_ms), site_gains=False)
    hot = estimate_gain(*_frames(5, exposures_ms, hot_fraction=0.02), site_gains=False)
    assert abs(hot.gain_e_per_dn - clean.gain_e_per_dn) < 0.5 * clean.gain_stderr_e_per_dn
    assert abs(hot.read_noise_e - clean.read_noise_e) < 0.5 * clean.read_noise_stderr_e
    assert hot.offset_pixels >= 0.85 * 0.02 * NX * NY  # the rest are clipped in some frame


def test_measured_exposure_ratio_catches_a_shutter_error():
    """The 1 ms frame really got 1.1 ms (short exposures are where shutters miss): with the nominal
    ratios the gain is low by 4.4 % (measured over 10 seeds, spread 0.2 %), with the measured ones right."""
    frames = _frames(8, actual_ms=(1.1, 2.0, 4.0, 8.0))
    measured = estimate_gain(*frames, site_gains=False)
    nominal = estimate_gain(*frames, exposure_ratio="nominal", site_gains=False)
    assert abs(measured.gain_e_per_dn - GAIN) < Z * measured.gain_stderr_e_per_dn
    assert nominal.gain_e_per_dn - measured.gain_e_per_dn < -0.03 * GAIN
    ratios = {p.frames: p.exposure_ratio for p in measured.points}
    assert ratios[(0, 1)] == pytest.approx(2.0 / 1.1, rel=1e-3)
    assert {p.frames: p.exposure_ratio for p in nominal.points}[(0, 1)] == 2.0


def test_a_repeat_pair_alone():
    """The classic EMVA two-frame difference (r = 1), the only pair."""
    result = estimate_gain(*_frames(11, (4.0, 4.0)), site_gains=False)
    assert result.pairs == ((0, 1),)
    assert abs(result.gain_e_per_dn - GAIN) < Z * result.gain_stderr_e_per_dn
    assert abs(result.read_noise_e - READ) < Z * result.read_noise_stderr_e
    points = result.points[0]
    assert points.exposure_ratio == pytest.approx(1.0, abs=1e-3)
    np.testing.assert_allclose(points.ptc_variance_dn2, points.variance_dn2 / (1 + points.exposure_ratio**2))


def test_points_lie_on_the_common_photon_transfer_curve():
    result = estimate_gain(*_frames(12), site_gains=False)
    intercept = (READ / GAIN) ** 2 + QUANTISATION_VARIANCE
    for points in result.points:
        expected = points.ptc_mean_dn / GAIN + intercept
        sigma = points.ptc_variance_dn2 * np.sqrt(2.0 / (points.count - 1))
        assert np.mean((points.ptc_variance_dn2 - expected) / sigma) == pytest.approx(0.0, abs=Z / math.sqrt(
            len(points.count)))


def test_pairs_options_and_float32():
    frames = _frames(13)
    assert estimate_gain(*frames, pairs="consecutive", site_gains=False).pairs == ((0, 1), (1, 2), (2, 3))
    assert estimate_gain(*frames, pairs="disjoint", site_gains=False).pairs == ((0, 1), (2, 3))
    assert estimate_gain(*frames, pairs=[(0, 3)], site_gains=False).pairs == ((0, 3),)
    single = estimate_gain(frames[0].astype(np.float32), *frames[1:], site_gains=False)
    double = estimate_gain(*frames, site_gains=False)
    assert single.gain_e_per_dn == pytest.approx(double.gain_e_per_dn, rel=1e-9)


def test_nan_values_and_pose_labels():
    """Non-finite values leave their pixel out; poses are labels (any integers), and two poses' pairs
    are fitted together."""
    signal, t, pose, clipped = _frames(14)
    reference = estimate_gain(signal, t, pose, clipped, site_gains=False)
    holed = signal.copy()
    holed[1, 10:20, 40:50] = np.nan
    result = estimate_gain(holed, t, pose, clipped, site_gains=False)
    assert result.pixels_used == reference.pixels_used - 100
    assert abs(result.gain_e_per_dn - reference.gain_e_per_dn) < 0.3 * reference.gain_stderr_e_per_dn
    other = _frames(15, (2.0, 2.0, 4.0))
    both = estimate_gain(np.concatenate([signal, other[0]]), np.concatenate([t, other[1]]),
                         np.array([7, 7, 7, 7, -2, -2, -2]), np.concatenate([clipped, other[3]]), site_gains=False)
    assert both.pairs == ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3), (4, 5), (4, 6), (5, 6))
    assert abs(both.gain_e_per_dn - GAIN) < Z * both.gain_stderr_e_per_dn
    assert both.gain_stderr_e_per_dn < reference.gain_stderr_e_per_dn


def test_quantisation_variance_is_the_sensor_models():
    assert QUANTISATION_VARIANCE == SENSOR_QUANTISATION_VARIANCE


# --- errors ------------------------------------------------------------------------------------------


def test_one_frame_per_pose_is_refused():
    signal, t, pose, clipped = _frames(0)
    with pytest.raises(PhotonTransferError, match=r"^photon transfer needs two frames of one pose \(a bracket or a "
                                                  r"repeat\); pose 0 has 1 frame$"):
        estimate_gain(signal[:1], t[:1], pose[:1], clipped[:1])
    with pytest.raises(PhotonTransferError, match=r"poses 0, 1, 2, 3 have 1 frame each$"):
        estimate_gain(signal, t, np.arange(4), clipped)


def test_too_few_unclipped_pixels():
    signal, t, pose, clipped = _frames(0)
    clipped = np.ones_like(clipped)
    clipped[:, :2, :2] = False
    with pytest.raises(PhotonTransferError, match=r"^too few unclipped pixels for photon transfer"):
        estimate_gain(signal, t, pose, clipped)


def test_signal_range_too_small():
    """A uniform scene in repeats (r = 1 only): slope and intercept are one number."""
    frames = _frames(0, (2.0, 2.0), prnu=0.0, rate=np.full((NY, NX), 700.0))
    with pytest.raises(PhotonTransferError, match=r"^signal range too small to separate the shot-noise slope "
                                                  r"from the read-noise intercept"):
        estimate_gain(*frames)


def test_noise_free_frames():
    signal = np.stack([_chart() * t / GAIN for t in EXPOSURES_MS])
    with pytest.raises(PhotonTransferError, match=r"no temporal noise"):
        estimate_gain(signal, np.asarray(EXPOSURES_MS) * 1e-3, np.zeros(4, int), np.zeros(signal.shape, bool))


@pytest.mark.parametrize("change, message", [
    (lambda a: {**a, "signal_dn": a["signal_dn"][0]}, r"^signal_dn must be \(frames, ny, nx\) \[DN\]"),
    (lambda a: {**a, "exposure_s": a["exposure_s"][:3]}, r"^exposure_s must hold one time per frame \(4\)"),
    (lambda a: {**a, "exposure_s": np.array([1e-3, 0.0, 4e-3, 8e-3])}, r"^exposure_s\[1\] must be > 0 s, got 0"),
    (lambda a: {**a, "pose": np.zeros(4)}, r"^pose must hold one integer per frame"),
    (lambda a: {**a, "clipped": a["clipped"].astype(int)}, r"^clipped must be bool"),
    (lambda a: {**a, "valid": np.ones((2, 2), bool)}, r"^valid must be bool of one frame's shape"),
    (lambda a: {**a, "pairs": "every"}, r"^pairs must be one of all, consecutive, disjoint"),
    (lambda a: {**a, "pairs": [(3, 0)]}, r"^pairs: \(3, 0\) must have t_b >= t_a"),
    (lambda a: {**a, "pairs": [(0, 0)]}, r"pairs a frame with itself$"),
    (lambda a: {**a, "pairs": [(0, 9)]}, r"^pairs: frame 9 is not a frame \(0 to 3\)$"),
    (lambda a: {**a, "pose": np.array([0, 0, 1, 1]), "pairs": [(1, 2)]}, r"are of poses 0 and 1"),
    (lambda a: {**a, "exposure_ratio": "exif"}, r"^exposure_ratio must be one of measured, nominal"),
    (lambda a: {**a, "pixels_per_value": 0}, r"^pixels_per_value must be a whole number >= 1"),
    (lambda a: {**a, "cfa_pattern": "RGB"}, r"^cfa_pattern must name the 2 x 2 cell"),
])
def test_bad_arguments(change, message):
    signal, t, pose, clipped = _frames(0)
    arguments = change({"signal_dn": signal, "exposure_s": t, "pose": pose, "clipped": clipped})
    with pytest.raises(PhotonTransferError, match=message):
        estimate_gain(**arguments)
