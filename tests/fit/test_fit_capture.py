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
    residual, jacobian, _ = _functions(layout, tuple(int(p) for p in capture.pose), capture.pixel_mapping,
                                       "lm", MAX_ITERATIONS)
    args = (result.observations, scenes, jnp.asarray(model.light_center(scenes[0].light)), capture.camera,
            capture.sensor)
    # MINPACK's Levenberg-Marquardt converges to 1e-12 standard errors here; 'trf' stops (ftol) 1e-6 away.
    reference = scipy.optimize.least_squares(
        lambda t: np.asarray(residual(jnp.asarray(t), *args)), result.theta + 0.01,
        jac=lambda t: np.asarray(jacobian(jnp.asarray(t), *args)), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    # The fit stops where the Gauss-Newton step left gains less than 1e-6 chi^2 (fit.solvers.solve):
    # within 1e-3 standard errors of the optimum, which MINPACK reaches to rounding.
    sigma = np.sqrt(np.diag(result.covariance_theta))
    assert result.solution.newton_decrement <= 1e-6
    assert np.max(np.abs(result.theta - reference.x) / sigma) < 1e-3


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


# --- solvers, float32, binning, fiducial mapping -------------------------------------------------


def _distance_in_sigma(result, reference):
    """max |theta - theta_ref| / sigma_theta (the reference's standard errors)."""
    return float(np.max(np.abs(result.theta - reference.theta) / np.sqrt(np.diag(reference.covariance_theta))))


GEOMETRY_FIXED = ("radiance", "albedo")  # a cheap structure to compile: the light's geometry held at its truth


def _true_geometry(capture, capture_dir):
    """The capture with its scene replaced by the truth's (size and position known)."""
    from fit.capture_file import with_scene

    return with_scene(capture, json.loads((capture_dir / "truth.json").read_text())["scene"])


@pytest.fixture(scope="module")
def fitted_emission(capture_dir, fitted):
    capture = _true_geometry(fitted[0], capture_dir)
    return capture, fit_capture(capture, GEOMETRY_FIXED)


def test_gauss_newton_reaches_the_levenberg_marquardt_optimum(fitted):
    capture, result = fitted
    other = fit_capture(capture, FREE, solver="gn")
    assert other.converged and other.solution.solver == "gn"
    assert _distance_in_sigma(other, result) < 1e-3


def test_lbfgsb_reaches_the_levenberg_marquardt_optimum(fitted_emission):
    # L-BFGS-B compiles jaxopt's whole loop with the reverse-mode derivative inside; with the light's
    # geometry fixed (radiance and albedo free) that derivative is small and compiles in seconds.
    capture, reference = fitted_emission
    assert abs(reference.reduced_chi2 - 1.0) < 0.05  # the fixed geometry is the true one
    other = fit_capture(capture, GEOMETRY_FIXED, solver="lbfgsb")
    assert other.converged and other.solution.solver == "lbfgsb"
    assert _distance_in_sigma(other, reference) < 1e-3


def test_float32_fit_converges_to_the_float64_optimum(fitted_emission):
    capture, reference = fitted_emission
    single = fit_capture(capture, GEOMETRY_FIXED, dtype=jnp.float32)
    assert single.observations.signal.dtype == jnp.float32 and single.data["dtype"] == "float32"
    assert single.converged and single.solution.newton_decrement < 1e-3, single.solution
    assert _distance_in_sigma(single, reference) < 0.05
    for name in GEOMETRY_FIXED:
        np.testing.assert_allclose(single.standard_errors[name], reference.standard_errors[name], rtol=1e-3)


def test_binned_capture_sums_blocks_and_keeps_the_model_exact():
    from fit.capture_file import binned

    rng = np.random.default_rng(0)
    ny, nx, b = 8, 12, 2
    response = rng.uniform(1.0, 3.0, (ny, nx))
    x, y = np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float))
    hot = np.zeros((ny, nx), bool)
    hot[3, 5] = True
    clipped = np.zeros((2, ny, nx), bool)
    clipped[1, 0, 0] = True
    fake = _fake_capture(rng.uniform(0, 100, (2, ny, nx)), clipped, hot, x, y, response)
    out = binned(fake, b)
    assert out.signal.shape == (2, ny // b, nx // b) and out.binning == b and out.pixels_per_value == 4
    np.testing.assert_allclose(out.signal[:, 1, 2], fake.signal[:, 2:4, 4:6].sum(axis=(1, 2)))
    np.testing.assert_allclose(out.response[1, 2], response[2:4, 4:6].sum())
    np.testing.assert_allclose(out.peak_share[1, 2], response[2:4, 4:6].max() / response[2:4, 4:6].sum())
    np.testing.assert_allclose(out.x_px[1, 2], (x[2:4, 4:6] * response[2:4, 4:6]).sum() / response[2:4, 4:6].sum())
    assert out.hot[1, 2] and out.hot.sum() == 1 and out.clipped[1, 0, 0] and out.clipped.sum() == 1
    # A radiance linear in the image coordinates is exact at the response-weighted centre.
    linear = lambda u, v: 2.0 + 0.3 * u - 0.1 * v  # noqa: E731
    np.testing.assert_allclose(out.response * linear(out.x_px, out.y_px),
                               (response * linear(x, y)).reshape(ny // b, b, nx // b, b).sum(axis=(1, 3)))
    for factor in (3, 0, 1.5, 16):
        with pytest.raises(CaptureError, match="binning"):
            binned(fake, factor)
    # Binning a binned capture again is binning the raw pixels by the product (the coarse stage of a fit).
    twice, once = binned(out, 2), binned(fake, 2 * b)
    assert twice.binning == once.binning == 2 * b
    for name in ("signal", "response", "peak_share", "x_px", "y_px", "hot", "clipped"):
        np.testing.assert_allclose(getattr(twice, name), getattr(once, name), rtol=1e-13, err_msg=name)
    for factor in (0, 1, 1.5, True):
        with pytest.raises(CaptureError, match="factor"):
            binned(out, factor)


def _fake_capture(signal, clipped, hot, x, y, response):
    from fit.capture_file import Capture

    return Capture(directory=None, document={}, signal=signal, exposure_s=np.ones(len(signal)),
                   pose=np.zeros(len(signal), int), clipped=clipped, hot=hot, camera=None, sensor=None, x_px=x,
                   y_px=y, response=response, peak_share=np.ones_like(response), poses=(), unknown=())


def test_binned_fit_recovers_the_truth(tmp_path):
    from fit.binning import straddling_blocks
    from tests.fit.synthetic import PLAN

    # The same view in 192 x 128 px binned 2 x 2: the same 96 x 64 values per frame as the other fits
    # (shares their compiled model), each the sum of a Bayer cell.
    plan = json.loads(json.dumps(PLAN))
    plan["camera"].update(resolution=[2 * NX, 2 * NY])
    directory = write(tmp_path / "capture", seed=7, plan=plan)
    capture = load_capture(directory, binning=2)
    assert capture.signal.shape[1:] == (NY, NX)
    edges = straddling_blocks(capture, scenes_from_capture(capture))[0]
    assert 0 < edges.sum() < 0.05 * edges.size  # the reference patch's border, nothing else
    result = fit_capture(capture, FREE)
    assert result.converged and result.data["binning"] == 2
    assert result.used < int(capture.usable.sum())  # the straddling blocks are left out
    true = {"radiance": [100.0], "size": [0.5, 0.5], "albedo": [0.8], "position": [0.0, 0.0, 1.0]}
    for name, values in true.items():
        pull = (result.values[name] - np.array(values)) / result.standard_errors[name]
        assert np.all(np.abs(pull) < Z), (name, pull)
    assert abs(result.chi2 / result.dof - 1.0) < Z * math.sqrt(2.0 / result.dof) + 0.02


def test_fiducial_mapping_gives_the_camera_mapping_fit(capture_dir, fitted_emission, tmp_path):
    mapped = tmp_path / "fiducials"
    shutil.copytree(capture_dir, mapped)
    document = json.loads((mapped / "capture.json").read_text())
    document["camera"].update(pixel_mapping="fiducials", position_m=None, look_at_m=None)
    (mapped / "capture.json").write_text(json.dumps(document))
    by_fiducials = load_capture(mapped)
    assert by_fiducials.pixel_mapping == "fiducials" and by_fiducials.homographies.shape == (1, 3, 3)
    # the mapped points decide the predicted signal
    other = fit_capture(_true_geometry(by_fiducials, capture_dir), GEOMETRY_FIXED)
    assert other.converged and other.data["pixel_mapping"] == "fiducials"
    assert _distance_in_sigma(other, fitted_emission[1]) < 1e-3
    # fewer than four fiducials, or the camera mapping without a camera position: refused
    document["poses"][0]["fiducials"] = document["poses"][0]["fiducials"][:3]
    (mapped / "capture.json").write_text(json.dumps(document))
    with pytest.raises(CaptureError, match=r"poses\[0\].fiducials has 3 points; .* needs at least 4"):
        load_capture(mapped)
    document["camera"]["pixel_mapping"] = "camera"
    (mapped / "capture.json").write_text(json.dumps(document))
    with pytest.raises(CaptureError, match="camera.position_m is required"):
        load_capture(mapped)
    document["camera"]["pixel_mapping"] = "lens"
    (mapped / "capture.json").write_text(json.dumps(document))
    with pytest.raises(CaptureError, match="camera.pixel_mapping must be one of camera, fiducials, got 'lens'"):
        load_capture(mapped)
