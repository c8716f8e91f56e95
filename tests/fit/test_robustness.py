"""Robustness to the start, hot pixels and clipping; degenerate data (no reference patch, far field).

Every capture goes through data_synth and DNG files and is read back with
rawpy, as a user's photos would be. (Split from test_recovery.py so that
the two run in parallel test processes.)
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest

from fit import fit_capture, load_capture
from fit.analysis import analyse
from tests.fit.synthetic import FREE, PLAN, SCENE, write

TRUE = {"radiance": np.array([100.0]), "size": np.array([0.5, 0.5]), "albedo": np.array([0.8]),
        "position": np.array([0.0, 0.0, 1.0])}
Z = 4.5  # tolerance in standard errors of the statistic tested


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    directory = write(tmp_path_factory.mktemp("reference") / "capture", seed=5)
    capture = load_capture(directory)
    return capture, fit_capture(capture, FREE)


def test_starts_off_by_0_3_to_3_reach_the_same_optimum(reference):
    capture, best = reference
    # Multi-start around the truth: 19 random starts with every parameter off by a factor in [0.3, 3]
    # (the albedo's odds likewise, the light's height by up to 3^(1/4)), plus the truth itself.
    result = fit_capture(capture, FREE, start=TRUE, starts=20, seed=11)
    assert result.starts["count"] == 20
    assert result.starts["reached_optimum"] >= 0.95 * 20, result.starts
    # The kept optimum, reweighted, is the single-start fit's.
    assert result.converged
    for name in TRUE:
        np.testing.assert_array_less(np.abs(result.values[name] - best.values[name]), 1e-3 * best.standard_errors[name])


def test_random_starts_span_the_stated_factors(reference):
    capture, best = reference
    from fit.fitter import random_starts, scenes_from_capture

    scene = scenes_from_capture(capture)[0]
    starts = np.array(random_starts(best.layout, scene, best.theta, 400, seed=3))
    radiance = starts[:, best.layout.slices["radiance"]] - best.theta[best.layout.slices["radiance"]]
    assert np.all(np.abs(radiance) <= np.log(3.0)) and np.ptp(radiance) > 0.9 * 2 * np.log(3.0)
    height = starts[:, best.layout.slices["position"]][:, 2] / best.theta[best.layout.slices["position"]][2]
    assert np.all((height >= 3.0**-0.25 - 1e-12) & (height <= 3.0**0.25 + 1e-12))
    np.testing.assert_allclose(starts[:, best.layout.slices["position"]][:, :2],
                               np.broadcast_to(best.theta[best.layout.slices["position"]][:2], (400, 2)))


def test_hot_pixels_and_clipping_bias_nothing_beyond_one_sigma(reference, tmp_path):
    capture, masked = reference
    assert capture.hot.sum() > 0 and capture.clipped.any()
    clean = load_capture(write(tmp_path / "clean", seed=5, plan={**PLAN, "hot_pixel_fraction": 0.0}))
    unmasked_clip = dataclasses.replace(clean, clipped=np.zeros_like(clean.clipped))  # clipped values kept
    unmasked_hot = dataclasses.replace(capture, hot=np.zeros_like(capture.hot))
    reference_fit = fit_capture(clean, FREE)
    for name in TRUE:
        shift = np.abs(masked.values[name] - reference_fit.values[name]) / reference_fit.standard_errors[name]
        assert np.all(shift < 1.0), (name, shift)
    # Values predicted near the white level are left out after the first solve, so that even with the
    # clipping mask switched off the clipped values cannot pull the fit (censoring guard).
    unclipped = fit_capture(unmasked_clip, FREE)
    assert unclipped.used < int(unmasked_clip.usable.sum())  # the guard left values out
    for name in TRUE:
        shift = np.abs(unclipped.values[name] - reference_fit.values[name]) / reference_fit.standard_errors[name]
        assert np.all(shift < 0.2), (name, shift)
    # Without the loader's hot-pixel mask the fit's outlier loop finds them (fixed offsets of 10 % to 50 %
    # of the range stand out by hundreds of sigma) and leaves them out of every frame.
    hot_kept = fit_capture(unmasked_hot, FREE)
    found = hot_kept.outliers.hot_pixels.reshape(capture.hot.shape)
    assert found[capture.hot].mean() >= 0.9, (int(found[capture.hot].sum()), int(capture.hot.sum()))
    for name in TRUE:
        shift = np.abs(hot_kept.values[name] - masked.values[name]) / masked.standard_errors[name]
        assert np.all(shift < 0.2), (name, shift)


def test_without_a_reference_patch_in_view_the_product_is_fitted(tmp_path):
    scene = copy.deepcopy(SCENE)
    scene["receiver"]["patches"][0]["center"] = [6.0, 6.0]  # out of the camera's view
    directory = write(tmp_path / "capture", seed=2, scene=scene)
    analysis = analyse(load_capture(directory), ("radiance", "size", "albedo"), select_model=False)
    assert any(v.kind == "product" for v in analysis.verdicts)
    product = analysis.combinations["albedo_x_radiance"]
    assert abs(product["value"] - 80.0) < Z * product["standard_error"], product
    assert product["standard_error"] < 0.01 * 80.0
    assert set(analysis.unidentified) == {"albedo", "radiance"} and analysis.fixed == {"albedo": 0.5}
    assert analysis.result.converged


def test_far_field_data_choose_the_point_model_and_recover_the_intensity(tmp_path):
    size, height = 0.02, 3.0  # m: the light subtends 0.4 degrees
    scene = copy.deepcopy(SCENE)
    scene["light"].update(center=[0.0, 0.0, height], size=[size, size], radiance=100.0 * (0.5 / size) ** 2 * 9.0)
    directory = write(tmp_path / "capture", seed=4, scene=scene)
    analysis = analyse(load_capture(directory), ("radiance", "size", "albedo"))
    assert analysis.model == "point", analysis.reason
    assert "size is not resolved" in analysis.reason
    intensity = scene["light"]["radiance"] * size * size
    fitted, error = analysis.result.values["intensity"][0], analysis.result.standard_errors["intensity"][0]
    assert abs(fitted - intensity) < Z * error, (fitted, intensity, error)
    assert error < 0.01 * intensity
    assert [row["model"] for row in analysis.selection] == ["area", "point"]
