"""Fitting through a distorting lens (capture.json camera.distortion), on data the fit did not make.

The capture is rendered by data_synth's supersampled path with a strong barrel distortion
(k1 = -0.2 on the 64 x 48 px realistic camera: the frame corners move by about 1.5 px and their
footprints grow by 7 % in area): every sample of a pixel undistorted exactly and traced, and the
pixel's relative illumination taking the ideal footprint's area ratio. The fit sees each value at
its undistorted centre with the first-order footprint shape (render.measurement.footprint_radiance).
Switched off (camera.distortion removed from capture.json), the same frames fit tens of sigma off.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from fit import CaptureError, fit_capture, load_capture
from tests.fit import realistic
from tests.fit.synthetic import write

K1 = -0.2
SEED = 0
PULL_LIMIT = 3.0
SWITCHED_OFF_MIN_PULL = 10.0  # measured: radiance -31 sigma, size +47 sigma, albedo +8.5 sigma; chi2/dof 2.08
K1_SIGMA = 0.002  # [1]: a calibration's standard error of k1 (the photo example's is 0.0026)
LINEAR_RTOL = 0.1  # the first-order lens share against a refit with k1 moved by one sigma


def _plan():
    plan = realistic.plan()
    plan["camera"]["distortion"] = {"k1": K1}
    return plan


@pytest.fixture(scope="module")
def distorted(tmp_path_factory):
    return write(tmp_path_factory.mktemp("lens") / "capture", seed=SEED, scene=realistic.scene(), plan=_plan())


def _pulls(result):
    return {name: (result.values[name] - realistic.TRUE[name]) / result.standard_errors[name] for name in realistic.FREE}


def test_capture_json_carries_the_distortion(distorted):
    camera = json.loads((distorted / "capture.json").read_text())["camera"]
    assert camera["distortion"] == {"k1": K1, "k2": 0.0, "p1": 0.0, "p2": 0.0, "k3": 0.0}
    capture = load_capture(distorted)
    x, y, shape = capture.ideal_values()
    corner = np.hypot(x[0, 0] - capture.x_px[0, 0], y[0, 0] - capture.y_px[0, 0])
    assert corner > 1.0  # px: the barrel moves the frame's corner pixel inwards on the sensor
    assert np.linalg.det(shape).max() > 1.05


def _with_camera(source, target, **camera):
    shutil.copytree(source, target)
    document = json.loads((target / "capture.json").read_text())
    document["camera"].update(camera)
    (target / "capture.json").write_text(json.dumps(document))
    return target


@pytest.fixture(scope="module")
def calibrated(distorted, tmp_path_factory):
    """The capture with a calibration's uncertainty of k1 in capture.json, and its fit."""
    directory = _with_camera(distorted, tmp_path_factory.mktemp("calibrated") / "capture",
                             distortion_covariance={"coefficients": ["k1"], "covariance": [[K1_SIGMA**2]]})
    return directory, fit_capture(load_capture(directory), realistic.FREE)


def test_fit_through_the_lens_recovers_the_truth(calibrated):
    _, result = calibrated
    for name, pull in _pulls(result).items():
        assert np.all(np.abs(pull) < PULL_LIMIT), (name, pull)
    assert result.reduced_chi2 < 1.02


def test_the_lens_share_of_the_errors_predicts_a_refit(calibrated, tmp_path):
    # One coefficient: the share's square root is the optimum's shift when k1 moves by its sigma.
    # A full refit with k1 + sigma moves the optimum by that much (first order, within 10 %).
    directory, result = calibrated
    budget = result.data["lens_distortion"]
    assert budget["coefficients"] == ["k1"] and budget["directions"] == 1
    moved = _with_camera(directory, tmp_path / "moved", distortion={"k1": K1 + K1_SIGMA})
    refit = fit_capture(load_capture(moved), realistic.FREE, start=result.values)
    for name in ("radiance", "size", "albedo"):
        shift = np.abs(np.asarray(refit.values[name]) - np.asarray(result.values[name]))
        predicted = np.asarray(budget["standard_errors_lens"][name])
        big = predicted > 0.05 * np.asarray(budget["standard_errors_without_lens"][name])  # the shifts that matter
        assert big.any()
        np.testing.assert_allclose(shift[big], predicted[big], rtol=LINEAR_RTOL)
        total = np.hypot(predicted, budget["standard_errors_without_lens"][name])
        np.testing.assert_allclose(result.standard_errors[name], total, rtol=1e-9)


def test_the_same_frames_without_the_lens_fit_far_off(distorted, tmp_path):
    ignored = tmp_path / "no-lens"
    shutil.copytree(distorted, ignored)
    document = json.loads((ignored / "capture.json").read_text())
    del document["camera"]["distortion"]
    (ignored / "capture.json").write_text(json.dumps(document))
    result = fit_capture(load_capture(ignored), realistic.FREE)
    worst = max(float(np.max(np.abs(pull))) for pull in _pulls(result).values())
    assert worst > SWITCHED_OFF_MIN_PULL
    assert result.reduced_chi2 > 1.5


@pytest.mark.parametrize("distortion, message", [
    ({"k1": "a lot"}, "camera.distortion.k1 must be a finite number [1], got 'a lot'"),
    ({"k9": 0.1}, "camera.distortion: unknown key 'k9'"),
    ({"k1": -3.0}, "camera.distortion must be invertible over the frame"),
    ([0.1, 0.0], "camera.distortion must be an object"),
])
def test_a_bad_distortion_is_one_line_naming_the_field(distorted, tmp_path, distortion, message):
    bad = tmp_path / "bad"
    shutil.copytree(distorted, bad)
    document = json.loads((bad / "capture.json").read_text())
    document["camera"]["distortion"] = distortion
    (bad / "capture.json").write_text(json.dumps(document))
    with pytest.raises(CaptureError) as error:
        load_capture(bad)
    assert message in str(error.value) and "\n" not in str(error.value)


@pytest.mark.parametrize("covariance, message", [
    ({"coefficients": ["k1"], "covariance": [[-1e-6]]}, "must be symmetric and positive semi-definite"),
    ({"coefficients": ["k1", "k1"], "covariance": [[1e-6, 0], [0, 1e-6]]}, "coefficients must be distinct names"),
    ({"coefficients": ["k1"], "covariance": [[1e-6, 0.0]]}, "covariance must be a finite 1 x 1 matrix"),
    ({"coefficients": ["k1"]}, "camera.distortion_covariance must be an object"),
])
def test_a_bad_distortion_covariance_is_one_line(distorted, tmp_path, covariance, message):
    bad = _with_camera(distorted, tmp_path / "bad", distortion_covariance=covariance)
    with pytest.raises(CaptureError) as error:
        load_capture(bad)
    assert message in str(error.value) and "\n" not in str(error.value)
