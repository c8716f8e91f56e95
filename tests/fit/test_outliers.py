"""Outlier-robust estimation and the honest goodness of fit (fit/outliers.py, fit/goodness.py).

The captures go through data_synth, DNG files and rawpy (tests/fit/synthetic.py, one fit structure
shared with the other fit tests). Outliers are added to the loaded frames as a real photo has them:
a cosmic ray in one frame, dark-current hot pixels whose excess grows with the exposure time.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest

from fit import fit_capture, load_capture
from fit.goodness import mismatch_limit
from fit.outliers import OUTLIER_SIGMA, OutlierError, outlier_set
from tests.fit.synthetic import PLAN, write

FREE = ("radiance", "size", "albedo")


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    capture = load_capture(write(tmp_path_factory.mktemp("clean") / "capture", seed=3))
    return capture, fit_capture(capture, FREE)


def _moved_by(result, reference) -> dict:
    return {name: np.max(np.abs(result.values[name] - reference.values[name]) / reference.standard_errors[name])
            for name in FREE}


def test_a_clean_capture_loses_no_values_and_has_no_mismatch(clean):
    _, result = clean
    assert result.outliers.count <= 1  # P(|z| > 5) = 5.7e-7 per value
    assert result.model_mismatch is None
    assert result.reduced_chi2 < mismatch_limit(result.dof)


def test_a_single_frame_cosmic_ray_moves_nothing_by_a_tenth_of_sigma(clean):
    capture, reference = clean
    signal = capture.signal.copy()
    signal[1, 30, 40] += 4000.0  # one frame, one pixel: thousands of sigma
    result = fit_capture(dataclasses.replace(capture, signal=signal), FREE)
    assert [1, 30, 40] in result.outliers.summary(result.image_shape)["positions"]
    assert not result.outliers.hot_pixels.reshape(capture.x_px.shape)[30, 40]  # one frame: not a hot pixel
    assert max(_moved_by(result, reference).values()) < 0.1


def test_dark_current_hot_pixels_are_left_out_of_every_frame(clean):
    capture, _ = clean
    rng = np.random.default_rng(7)
    hot = rng.choice(capture.x_px.size, size=12, replace=False)
    rows, columns = np.unravel_index(hot, capture.x_px.shape)
    signal = capture.signal.copy()
    rate = rng.uniform(2e5, 1e6, size=hot.size)  # [DN/s]: 200 to 1000 DN in the 1 ms frame, 8x that in 8 ms
    signal[:, rows, columns] += capture.exposure_s[:, None] * rate[None, :]
    result = fit_capture(dataclasses.replace(capture, signal=signal), FREE)
    found = result.outliers.hot_pixels.reshape(capture.x_px.shape)[rows, columns]
    assert found.all(), f"{found.sum()} of {hot.size} found"
    # Against the clean frames with the same pixels masked (the information they held is lost either way):
    hot_mask = capture.hot.copy()
    hot_mask[rows, columns] = True
    masked = fit_capture(dataclasses.replace(capture, hot=hot_mask), FREE)
    assert max(_moved_by(result, masked).values()) < 0.01
    assert result.outliers.rounds >= 1


def test_the_outlier_set_rule():
    z = np.zeros((3, 4))
    z[0, 1] = 6.0  # one frame: a value outlier only
    z[:2, 2] = -7.0  # two frames: a hot pixel, left out of the third frame too
    mask, hot = outlier_set(z, np.ones_like(z, bool), OUTLIER_SIGMA)
    assert hot.tolist() == [False, False, True, False]
    assert mask[:, 2].all() and mask[0, 1] and mask.sum() == 4


def test_frames_the_model_cannot_explain_are_refused(clean):
    capture, _ = clean
    rng = np.random.default_rng(0)
    shuffled = capture.signal.reshape(len(capture.signal), -1)[:, rng.permutation(capture.x_px.size)]
    with pytest.raises(OutlierError, match="the model does not describe these frames"):
        fit_capture(dataclasses.replace(capture, signal=shuffled.reshape(capture.signal.shape)), FREE)


def test_a_non_lambertian_receiver_gets_the_mismatch_verdict_and_inflated_errors(tmp_path, clean):
    plan = copy.deepcopy(PLAN)
    plan["receiver_cosine_exponent"] = 1.5
    capture = load_capture(write(tmp_path / "capture", seed=3, plan=plan))
    result = fit_capture(capture, FREE)
    verdict = result.model_mismatch
    assert verdict is not None and verdict["reduced_chi2"] > verdict["limit"]
    assert verdict["errors_scaled_by"] == pytest.approx(np.sqrt(result.reduced_chi2))
    exact = fit_capture(capture, FREE, noise_known_exactly=True)
    for name in FREE:
        np.testing.assert_allclose(result.standard_errors[name],
                                   exact.standard_errors[name] * np.sqrt(exact.reduced_chi2), rtol=1e-6)
    assert exact.model_mismatch["errors_scaled_by"] == 1.0
    assert verdict["message"].startswith("MODEL MISMATCH")


def test_a_point_model_that_explains_too_little_is_rejected_not_fatal(clean, monkeypatch):
    """Model selection fits the point model beside the area model; where the point model leaves
    more than half of the values beyond 20 sigma (the default capture: a 0.5 m light 1 m above the
    receiver, near field), its OutlierError rejects that model instead of ending the analysis."""
    from fit import analysis

    capture, area = clean
    real = analysis.fit_capture

    def fitted(capture, free, *args, **kwargs):
        if "intensity" in free:
            raise OutlierError("900 of 1000 values lie beyond 20 sigma of the best fit")
        return real(capture, free, *args, **kwargs)

    monkeypatch.setattr(analysis, "fit_capture", fitted)
    chosen = analysis.analyse(capture, FREE)
    assert chosen.model == "area" and "point model leaves more than half" in chosen.reason
    np.testing.assert_allclose(chosen.result.theta, area.theta, rtol=1e-12)
    rejected = chosen.selection[-1]
    assert rejected["model"] == "point" and rejected["bic"] is None and rejected["k"] == 2 and rejected["rejected"]
