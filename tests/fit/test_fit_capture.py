"""Fitting a synthetic capture written through DNG (issue 5, first part).

One capture of a rect light with a reference patch (so albedo and radiance
separate), fitted for radiance, size, albedo and the light's position: the estimates lie within
4.5 standard errors of the truth, chi^2 agrees with its degrees of freedom,
the hot pixels are found, and the optimum agrees with
scipy.optimize.least_squares on the same residuals.
"""

from __future__ import annotations

import json
import math
import shutil

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

from fit import CaptureError, fit_capture, load_capture, result_document
from fit.fitter import _functions, scenes_from_capture
from fit import model
from fit.solvers import MAX_ITERATIONS
from tests.fit.synthetic import FREE, NX, NY, write

Z = 4.5


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory):
    return write(tmp_path_factory.mktemp("fit") / "capture", seed=3)


@pytest.fixture(scope="module")
def fitted(capture_dir):
    capture = load_capture(capture_dir)
    return capture, fit_capture(capture, FREE)


def test_recovers_radiance_size_albedo_within_their_errors(capture_dir, fitted):
    capture, result = fitted
    truth = json.loads((capture_dir / "truth.json").read_text())
    assert result.converged and result.solution.newton_decrement < 1e-6
    true = {"radiance": [100.0], "size": [0.5, 0.5], "albedo": [0.8], "position": [0.0, 0.0, 1.0]}
    for name, values in true.items():
        pull = (result.values[name] - np.array(values)) / result.standard_errors[name]
        assert np.all(np.abs(pull) < Z), (name, result.values[name], result.standard_errors[name])
        # and the errors are small enough to mean something
        assert np.all(result.standard_errors[name] < 0.02 * np.maximum(np.array(values), 1.0)), name
    assert abs(result.chi2 / result.dof - 1.0) < Z * math.sqrt(2.0 / result.dof) + 0.02
    document = result_document(result, str(capture_dir), truth)
    assert document["converged"] and document["parameters"]["size"]["unit"] == "m"
    assert document["parameters"]["radiance"]["true"] == 100.0
    intensity = document["derived"]["intensity"]
    assert abs(intensity["value"] - 25.0) < Z * intensity["standard_error"]


def test_hot_pixels_found_and_masked(capture_dir, fitted):
    capture, _ = fitted
    truth = json.loads((capture_dir / "truth.json").read_text())["hot_pixels"]
    found = set(zip(*np.nonzero(capture.hot)))
    assert found == set(zip(truth["rows"], truth["cols"]))
    assert not capture.usable[:, capture.hot].any()


def test_jaxopt_optimum_agrees_with_scipy_least_squares(fitted):
    capture, result = fitted
    scenes = scenes_from_capture(capture)
    layout = result.layout
    residual, jacobian, _ = _functions(layout, tuple(int(p) for p in capture.pose), "lm", MAX_ITERATIONS)
    args = (result.observations, scenes, jnp.asarray(model.light_center(scenes[0].light)), capture.camera,
            capture.sensor)
    reference = scipy.optimize.least_squares(
        lambda t: np.asarray(residual(jnp.asarray(t), *args)), result.theta + 0.01,
        jac=lambda t: np.asarray(jacobian(jnp.asarray(t), *args)), method="trf", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    # 1e-8 relative; the light's x and y, about 4e-5 m from 0 with standard errors of about 1e-3 m,
    # to 1e-10 m absolute (1e-7 standard errors)
    np.testing.assert_allclose(result.theta, reference.x, rtol=1e-8, atol=1e-10)


def test_broken_captures_are_refused(capture_dir, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(capture_dir, broken)
    frame = broken / "frames" / "frame_001.dng"
    frame.write_bytes(frame.read_bytes()[:5000])
    with pytest.raises(CaptureError, match=r"frames\[1\] frames/frame_001.dng: cannot decode the raw file"):
        load_capture(broken)
    disagree = tmp_path / "disagree"
    shutil.copytree(capture_dir, disagree)
    document = json.loads((disagree / "capture.json").read_text())
    document["frames"][2]["exposure_time_s"] = 0.003
    (disagree / "capture.json").write_text(json.dumps(document))
    with pytest.raises(CaptureError, match=r"exposure time 0.004 s in the file disagrees with capture.json"):
        load_capture(disagree)
    document["frames"][2]["exposure_time_s"] = 0.004
    document["camera"]["resolution_px"] = [NX + 2, NY]
    (disagree / "capture.json").write_text(json.dumps(document))
    with pytest.raises(CaptureError, match="disagrees with capture.json camera.resolution_px"):
        load_capture(disagree)
    with pytest.raises(CaptureError, match="no capture.json"):
        load_capture(tmp_path)


def test_noise_scaled_by_reduced_chi2_when_not_known(fitted):
    capture, result = fitted
    scaled = fit_capture(capture, FREE, noise_known=False)
    for name in result.values:
        np.testing.assert_allclose(scaled.standard_errors[name],
                                   result.standard_errors[name] * math.sqrt(result.reduced_chi2), rtol=1e-9)
