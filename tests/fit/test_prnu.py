"""PRNU from the frames' smooth regions (fit/prnu.py) against simulated brackets of known PRNU."""

from __future__ import annotations

import numpy as np
import pytest

from fit.prnu import PRNUError, estimate_prnu

NY, NX = 192, 256
GAIN, READ = 1.5, 3.0  # e-/DN, e-
EXPOSURES = np.array([1.0, 2.0, 4.0]) * 1e-2  # s


def _bracket(seed, prnu_rms):
    """Frames (3, NY, NX) [DN] of a smooth scene with Poisson, read noise and a PRNU map; the map's rms."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:NY, 0:NX]
    rate_e = 6000.0 / 4e-2 * (1.0 + 0.5 * np.cos(xx / 60.0) * np.sin(yy / 45.0))  # e-/s
    gain_map = 1.0 + prnu_rms * rng.standard_normal((NY, NX))
    frames = np.stack([np.round((rng.poisson(rate_e * gain_map * t) + rng.normal(0.0, READ, (NY, NX))) / GAIN)
                       for t in EXPOSURES])
    return frames, float(np.std(gain_map))


def test_prnu_of_simulated_brackets_within_its_error():
    pulls, ratios = [], []
    for seed in range(8):
        frames, true = _bracket(seed, 0.005)
        estimate = estimate_prnu(frames, EXPOSURES, np.zeros(3, int), frames > 16000, GAIN, READ)
        pulls.append((estimate.prnu_rms - true) / estimate.standard_error)
        ratios.append(estimate.prnu_rms / true)
    assert abs(np.mean(ratios) - 1.0) < 0.04, ratios
    assert abs(np.mean(pulls)) < 1.5 and 0.4 < np.std(pulls) < 1.6, pulls


def test_a_sensor_without_prnu_gives_nearly_none():
    frames, _ = _bracket(3, 0.0)
    estimate = estimate_prnu(frames, EXPOSURES, np.zeros(3, int), frames > 16000, GAIN, READ)
    assert estimate.prnu_rms < 3.0 * estimate.standard_error + 1e-4, estimate


def test_a_wrong_gain_biases_it():
    # the temporal noise is subtracted with the sensor model: a gain 20 % too high leaves shot noise in
    frames, true = _bracket(4, 0.005)
    right = estimate_prnu(frames, EXPOSURES, np.zeros(3, int), frames > 16000, GAIN, READ).prnu_rms
    wrong = estimate_prnu(frames, EXPOSURES, np.zeros(3, int), frames > 16000, 1.2 * GAIN, READ).prnu_rms
    assert wrong > right * 1.2 and abs(right / true - 1.0) < 0.1


def test_dark_frames_are_one_line():
    frames, _ = _bracket(0, 0.005)
    with pytest.raises(PRNUError, match="needs at least 500 smooth pixels") as error:
        estimate_prnu(frames * 1e-3, EXPOSURES, np.zeros(3, int), frames > 16000, GAIN, READ)
    assert "\n" not in str(error.value)
