"""Dark frames, dark-current hot pixels, the lens PSF and PRNU fields of capture.json (fit.dark, the loader).

One clean synthetic capture (data_synth, through DNG: a reference patch, an
occluder in view and its soft shadow; no hot pixels) is rewritten as NPZ
frames with a camera-wide dark current (with DSNU and its shot noise) and
HOT dark-current hot pixels (excess r t, 10 to 2000 sigma in the longest
exposure), and lens-capped dark frames drawn from the same dark signal.
"""

from __future__ import annotations

import copy
import json
import math
import shutil

import numpy as np
import pytest
import rawpy

from fit import CaptureError, load_capture
from fit.capture_file import binned
from fit.dark import intercept_hot
from fit.model import noise_sigma
from tests.fit.synthetic import PLAN, SCENE, write

EXPOSURES = (0.001, 0.002, 0.004, 0.008)  # s, the synthetic plan's bracket
HOT = 40  # dark-current hot pixels injected
Z_RANGE = (10.0, 2000.0)  # [1]: their excess in the longest exposure, in its noise sigma (log-uniform)
DARK_RATE = 2000.0  # DN/s: the camera-wide mean dark current (16 DN at 8 ms)
DSNU = 0.05  # [1]: its relative pixel-to-pixel spread
BLACK, WHITE, GAIN, READ = 512.0, 16383.0, 1.5, 3.0  # DN, DN, e-/DN, e-: the plan's sensor defaults
RECALL = 0.95
# Without dark frames, on supersampled frames (the default rendering since 2026-12-17): 37 of 40
# measured (39 of 40 on centre-sampled frames); the missed ones lie beside steep edges, where the
# neighbours disagree anyway. The fit's outlier loop (fit/outliers.py) takes what the loader misses.
RECALL_WITHOUT_DARK_FRAMES = 0.9
CLEAN_FALSE_POSITIVES = 4  # at most, of 6144 pixels (2 measured: at a corner of the occluder's silhouette)
OCCLUDER = {"type": "quad", "center": [0.15, 0.2, 0.3], "normal": [0.0, 0.0, 1.0], "u_axis": [1.0, 0.0, 0.0],
            "size": [0.25, 0.25]}  # seen by the camera above its own shadow: a silhouette and a penumbra


@pytest.fixture(scope="module")
def clean_dir(tmp_path_factory):
    scene = copy.deepcopy(SCENE)
    scene["occluders"] = [OCCLUDER]
    plan = copy.deepcopy(PLAN)
    plan["hot_pixel_fraction"] = 0.0
    return write(tmp_path_factory.mktemp("dark") / "clean", seed=5, scene=scene, plan=plan)


@pytest.fixture(scope="module")
def clean(clean_dir):
    """The clean mosaics (F, ny, nx) [raw DN] and capture.json."""
    document = json.loads((clean_dir / "capture.json").read_text())
    mosaics = []
    for record in document["frames"]:
        with rawpy.imread(str(clean_dir / record["file"])) as raw:
            mosaics.append(raw.raw_image.copy().astype(np.float64))
    return np.stack(mosaics), document


@pytest.fixture(scope="module")
def hot_truth(clean):
    """Rows, columns and rates [DN/s] of the injected hot pixels: where the longest frame is below 80 %
    of the white level (so that 10 sigma there means something), no two within 2 px."""
    mosaics, _ = clean
    rng = np.random.default_rng(17)
    longest = mosaics[-1] - BLACK
    ny, nx = longest.shape
    chosen = []
    candidates = np.argwhere(longest < 0.8 * (WHITE - BLACK))
    for j, i in candidates[rng.permutation(len(candidates))]:
        if all(max(abs(j - a), abs(i - b)) > 2 for a, b in chosen):
            chosen.append((j, i))
        if len(chosen) == HOT:
            break
    rows, columns = np.array(chosen).T
    z = np.exp(rng.uniform(*np.log(Z_RANGE), HOT))
    sigma = noise_sigma(longest[rows, columns], _sensor())
    return rows, columns, z * sigma / EXPOSURES[-1]


def _sensor():
    from render.sensor import Sensor

    return Sensor(responsivity=np.ones(3), gain=GAIN, read_noise=READ, black_level=BLACK, white_level=WHITE,
                  bit_depth=14)


def _dark_signal(rng, shape, t, rows, columns, rates):
    """A dark signal drawn at exposure t [s]: mean dark current with DSNU, hot pixels, shot noise [DN]."""
    rate = DARK_RATE * (1.0 + DSNU * np.random.default_rng(99).standard_normal(shape))  # fixed pattern
    rate[rows, columns] += rates
    return rng.poisson(rate * t * GAIN) / GAIN


def _write_capture(directory, clean, hot_truth, hot=True, dark_exposures=None, spikes=()):
    """NPZ capture: the clean frames plus dark signal (and hot pixels), optionally dark frames and
    one-frame spikes ((frame, row, column, DN), ...)."""
    mosaics, document = clean
    document = copy.deepcopy(document)
    rows, columns, rates = hot_truth if hot else (np.array([], int), np.array([], int), np.array([]))
    rng = np.random.default_rng(23)
    (directory / "frames").mkdir(parents=True)
    for k, record in enumerate(document["frames"]):
        raw = mosaics[k] + _dark_signal(rng, mosaics[k].shape, record["exposure_time_s"], rows, columns, rates)
        for frame, j, i, dn in spikes:
            raw[j, i] += dn if frame == k else 0.0
        record["file"] = f"frames/frame_{k:03d}.npz"
        np.savez(directory / record["file"], raw=np.minimum(np.round(raw), WHITE).astype(np.uint16))
    if dark_exposures is not None:
        (directory / "dark").mkdir()
        document["dark_frames"] = []
        for k, t in enumerate(dark_exposures):
            read = rng.normal(0.0, READ / GAIN, mosaics[0].shape)
            raw = np.round(BLACK + _dark_signal(rng, mosaics[0].shape, t, rows, columns, rates) + read)
            name = f"dark/dark_{k:03d}.npz"
            np.savez(directory / name, raw=np.clip(raw, 0, WHITE).astype(np.uint16))
            document["dark_frames"].append({"file": name, "exposure_time_s": t})
    (directory / "capture.json").write_text(json.dumps(document))
    return directory


def _recall(capture, hot_truth):
    rows, columns, _ = hot_truth
    return float(np.mean(capture.hot[rows, columns]))


def _false_positives(capture, hot_truth):
    truth = np.zeros(capture.hot.shape, bool)
    truth[hot_truth[0], hot_truth[1]] = True
    return int(np.sum(capture.hot & ~truth))


def test_dark_current_hot_pixels_found_without_dark_frames(clean, hot_truth, tmp_path):
    capture = load_capture(_write_capture(tmp_path / "c", clean, hot_truth))
    assert capture.dark_offset_dn is None and capture.dark_rate_dn_per_s is None and capture.dark_exposure_s == ()
    assert _recall(capture, hot_truth) >= RECALL_WITHOUT_DARK_FRAMES
    assert _false_positives(capture, hot_truth) <= CLEAN_FALSE_POSITIVES  # 2 measured
    # the intercept test alone, what the loader had: the dark current is invisible to it
    alone = intercept_hot(capture.signal, capture.exposure_s, capture.pose, capture.clipped, capture.sensor)
    assert alone[hot_truth[0], hot_truth[1]].mean() < 0.2
    assert not capture.usable[:, capture.hot].any()


def test_dark_frames_find_hot_pixels_and_their_level_is_subtracted(clean, hot_truth, tmp_path):
    without = load_capture(_write_capture(tmp_path / "without", clean, hot_truth))
    capture = load_capture(_write_capture(tmp_path / "with", clean, hot_truth, dark_exposures=EXPOSURES))
    assert _recall(capture, hot_truth) == 1.0  # 40 of 40
    assert _false_positives(capture, hot_truth) <= CLEAN_FALSE_POSITIVES  # 2 measured (the neighbour test's)
    assert capture.dark_exposure_s == EXPOSURES
    # the line d_0 + r t: the hot pixels' rates to their dark frames' noise, the population's to DSNU
    rows, columns, rates = hot_truth
    slope_error = READ / GAIN * math.sqrt(2.0) / math.sqrt(np.sum((np.array(EXPOSURES) - np.mean(EXPOSURES)) ** 2))
    poisson = np.sqrt(rates * EXPOSURES[-1] * GAIN) / GAIN / EXPOSURES[-1]
    unclipped = rates * EXPOSURES[-1] < 0.8 * (WHITE - BLACK)  # in every dark frame
    assert unclipped.sum() >= HOT // 2
    np.testing.assert_array_less(np.abs(capture.dark_rate_dn_per_s[rows, columns] - rates - DARK_RATE)[unclipped],
                                 (6.0 * (slope_error + poisson) + 4 * DSNU * DARK_RATE)[unclipped])
    # what is subtracted: the per-CFA-site median of d(t), about DARK_RATE t, the same for every pixel
    for f, t in enumerate(EXPOSURES):
        difference = without.signal[f] - capture.signal[f]
        assert np.ptp(difference[::2, ::2]) < 1e-9
        assert abs(np.median(difference) - DARK_RATE * t) < 0.05 * DARK_RATE * t + 1.0
        np.testing.assert_allclose(np.median(capture.dark_signal_dn(t)), np.median(difference), atol=0.5)
    # binned: a block with a hot pixel is masked; the dark maps are summed like the signal
    blocks = binned(capture, 2)
    assert blocks.hot[rows // 2, columns // 2].all() and blocks.hot.sum() <= capture.hot.sum()
    np.testing.assert_allclose(blocks.dark_rate_dn_per_s[0, 0], capture.dark_rate_dn_per_s[:2, :2].sum())
    assert blocks.psf_sigma_px == capture.psf_sigma_px and blocks.dark_exposure_s == EXPOSURES


def test_single_dark_exposure_covers_only_light_frames_of_that_exposure(clean, hot_truth, tmp_path):
    directory = _write_capture(tmp_path / "c", clean, hot_truth, dark_exposures=(0.008, 0.008))
    with pytest.raises(CaptureError, match=r"^capture.json: frames\[0\]: exposure 0.001 s is not covered by "
                                           r"dark_frames \(exposures 0.008 s\): give dark frames at 0.001 s, or "
                                           r"at two or more exposures") as error:
        load_capture(directory)
    assert "\n" not in str(error.value)
    document = json.loads((directory / "capture.json").read_text())
    document["frames"] = document["frames"][3:]  # the 8 ms frame alone
    (directory / "capture.json").write_text(json.dumps(document))
    capture = load_capture(directory)
    assert capture.dark_rate_dn_per_s is None and capture.dark_exposure_s == (0.008,)
    assert _recall(capture, hot_truth) == 1.0 and _false_positives(capture, hot_truth) <= CLEAN_FALSE_POSITIVES
    with pytest.raises(CaptureError, match="exposure 0.004 s is not covered"):
        capture.dark_signal_dn(0.004)
    # two dark exposures, 1 and 2 ms: the line applies up to twice the longest, 4 ms
    directory = _write_capture(tmp_path / "line", clean, hot_truth, dark_exposures=(0.001, 0.002))
    with pytest.raises(CaptureError, match=r"frames\[3\]: exposure 0.008 s is not covered"):
        load_capture(directory)


def test_one_frame_spikes_are_not_hot_pixels(clean, hot_truth, tmp_path):
    # cosmic rays: a few hundred to thousands of DN in one frame each, in every frame of the bracket
    spikes = [(f, 40 + 4 * f, 10 + 6 * k, dn) for f in range(4) for k, dn in enumerate((300.0, 1000.0, 5000.0))]
    capture = load_capture(_write_capture(tmp_path / "c", clean, hot_truth, hot=False, spikes=spikes))
    assert not any(capture.hot[j, i] for _, j, i, _ in spikes)
    assert capture.hot.sum() <= CLEAN_FALSE_POSITIVES


def test_clean_capture_with_edges_and_a_shadow_has_few_false_positives(clean_dir, clean, hot_truth, tmp_path):
    # the DNG capture as written, and with a camera-wide dark current; 2 of 6144 measured for both
    assert load_capture(clean_dir).hot.sum() <= CLEAN_FALSE_POSITIVES
    assert load_capture(_write_capture(tmp_path / "c", clean, hot_truth, hot=False)).hot.sum() <= CLEAN_FALSE_POSITIVES


def test_optics_and_sensor_fields(clean_dir, tmp_path):
    directory = tmp_path / "c"
    shutil.copytree(clean_dir, directory)
    document = json.loads((directory / "capture.json").read_text())
    document["optics"]["psf_sigma_px"] = 0.8
    document["sensor"]["prnu_rms"] = 0.005
    (directory / "capture.json").write_text(json.dumps(document))
    capture = load_capture(directory)
    assert capture.psf_sigma_px == 0.8 and capture.prnu_rms == 0.005
    assert load_capture(clean_dir).psf_sigma_px == 0.0 and load_capture(clean_dir).prnu_rms == 0.0


def _refused(clean_dir, tmp_path, edit, files=None):
    directory = tmp_path / "bad"
    shutil.rmtree(directory, ignore_errors=True)
    shutil.copytree(clean_dir, directory)
    document = json.loads((directory / "capture.json").read_text())
    edit(document)
    for name, array in (files or {}).items():
        (directory / name).parent.mkdir(exist_ok=True)
        np.savez(directory / name, raw=array)
    (directory / "capture.json").write_text(json.dumps(document))
    with pytest.raises(CaptureError) as error:
        load_capture(directory)
    message = str(error.value)
    assert "\n" not in message
    return message


@pytest.mark.parametrize("value, message", [
    (-1, "capture.json: optics.psf_sigma_px must be >= 0 px and <= 8 px (a Gaussian lens PSF wider than 8 px is "
         "a defocused capture or a unit mistake: sigma is in pixels), got -1"),
    (20.0, "optics.psf_sigma_px must be >= 0 px and <= 8 px (a Gaussian lens PSF wider than 8 px"),
    (float("nan"), "optics.psf_sigma_px must be >= 0 px and <= 8 px"),
    ("1", "optics.psf_sigma_px must be >= 0 px and <= 8 px"),
    (True, "optics.psf_sigma_px must be >= 0 px and <= 8 px"),
])
def test_bad_psf_sigma_is_refused(clean_dir, tmp_path, value, message):
    assert message in _refused(clean_dir, tmp_path, lambda d: d["optics"].update(psf_sigma_px=value))


@pytest.mark.parametrize("value", [-0.01, 0.1, 0.5, float("inf"), "0.01"])
def test_bad_prnu_is_refused(clean_dir, tmp_path, value):
    message = _refused(clean_dir, tmp_path, lambda d: d["sensor"].update(prnu_rms=value))
    assert message == (f"capture.json: sensor.prnu_rms must be >= 0 and < 0.1 (a fraction of the signal [1]: "
                       f"0.005 is 0.5 %), got {value!r}")


def test_bad_dark_frames_are_refused(clean_dir, clean, tmp_path):
    mosaics, document = clean
    ny, nx = mosaics.shape[1:]
    dark = np.full((ny, nx), BLACK, np.uint16)

    def records(*entries):
        return lambda d: d.update(dark_frames=list(entries))

    message = _refused(clean_dir, tmp_path, records({"file": "dark/d.npz", "exposure_time_s": 0.001}),
                       {"dark/d.npz": dark[:, :-2]})
    assert message == (f"dark_frames[0] dark/d.npz: {nx - 2} x {ny} px disagrees with capture.json "
                       f"camera.resolution_px {nx} x {ny} px")
    assert _refused(clean_dir, tmp_path, records({"file": "dark/d.npz", "exposure_time_s": -0.001}),
                    {"dark/d.npz": dark}) == "capture.json: dark_frames[0].exposure_time_s must be > 0 s, got -0.001"
    assert _refused(clean_dir, tmp_path, records({"file": "dark/d.npz"}), {"dark/d.npz": dark}) == (
        "dark_frames[0] dark/d.npz: no exposure time: give dark_frames[0].exposure_time_s in capture.json "
        "(the file holds none)")
    # a DNG dark frame whose EXIF exposure (8 ms, a light frame reused) disagrees with its record
    assert _refused(clean_dir, tmp_path, records({"file": document["frames"][3]["file"], "exposure_time_s": 0.004})) \
        == (f"dark_frames[0] {document['frames'][3]['file']}: exposure time 0.008 s in the file disagrees with "
            f"capture.json dark_frames[0].exposure_time_s 0.004 s")
    assert "dark_frames[0].file dark/none.npz not found" in _refused(
        clean_dir, tmp_path, records({"file": "dark/none.npz", "exposure_time_s": 0.001}))
    assert _refused(clean_dir, tmp_path, lambda d: d.update(dark_frames="dark/")) == (
        "capture.json: dark_frames must be a list of {file, exposure_time_s [s]}, got 'dark/'")
