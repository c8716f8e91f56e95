"""The fiducial homography's uncertainty: its covariance against Monte Carlo, and its propagation
into the fitted parameters against an actual refit with a moved homography."""

from __future__ import annotations

import dataclasses
import json
import shutil

import jax.numpy as jnp
import numpy as np
import pytest

from fit import evaluate, fit_capture, load_capture
from fit.fitter import least_squares, measurement_of, observations, footprint_valid, scenes_from_capture
from fit.mapping_uncertainty import homography_fit, mapping_covariance
from formats.scene_file import scene_from_dict
from render.camera import look_at, receiver_homography
from tests.fit import realistic
from tests.fit.synthetic import write

CAMERA = dict(position=[0.0, -1.2, 1.4], target=[0.0, 0.2, 0.0], up=[0.0, 0.0, 1.0], focal_length=0.75e-3,
              sensor_size=[4.608e-4, 3.456e-4], resolution=(256, 192))


def _true_pixel_from_receiver():
    camera = look_at(**CAMERA)
    receiver = scene_from_dict(realistic.scene())[0].receiver
    h = np.asarray(receiver_homography(camera, receiver), np.float64)
    return h / h[2, 2]


def _project(h, st):
    q = np.c_[st, np.ones(len(st))] @ h.T
    return q[:, :2] / q[:, 2:]


def _marker_corners():
    centres = [[-0.3, -0.2], [0.04, -0.2], [-0.42, 0.3], [-0.12, 0.3], [-0.5, 0.8], [0.0, 0.8], [0.5, 0.8]]
    half = 0.075
    return np.array([[c[0] + a * half, c[1] + b * half] for c in centres for a, b in ((-1, 1), (1, 1), (1, -1), (-1, -1))])


def test_homography_covariance_matches_monte_carlo():
    # 28 corners with 0.05 px Gaussian noise; where the map extrapolates (the far receiver) its
    # error must be what the covariance predicts.
    h = _true_pixel_from_receiver()
    st = _marker_corners()
    exact = _project(h, st)
    far = np.array([[0.6, 1.0], [-0.7, 0.0], [0.4, 0.2], [0.0, -0.3]])
    rng = np.random.default_rng(3)
    sigma = 0.05
    mapped, predicted = [], []
    for _ in range(300):
        fit = homography_fit(st, exact + rng.normal(0.0, sigma, exact.shape))
        mapped.append(_project(fit.pixel_from_receiver, far))
        predicted.append(fit.covariance)
    mapped = np.array(mapped)
    covariance = np.mean(predicted, axis=0)
    # the predicted spread of the far points: J Sigma_h J^T, J by central differences
    h8 = h.ravel()[:8]
    step = 1e-7 * np.maximum(np.abs(h8), 1e-3)
    jac = np.stack([(_project(np.append(h8 + e, 1).reshape(3, 3), far) - _project(np.append(h8 - e, 1).reshape(3, 3), far))
                    .ravel() / (2 * s) for e, s in ((np.eye(8)[k] * step[k], step[k]) for k in range(8))], axis=1)
    predicted_sd = np.sqrt(np.diag(jac @ covariance @ jac.T))
    measured_sd = mapped.reshape(len(mapped), -1).std(axis=0)
    np.testing.assert_allclose(measured_sd / predicted_sd, 1.0, atol=0.15)


def test_exact_fiducials_carry_no_uncertainty():
    h = _true_pixel_from_receiver()
    st = _marker_corners()
    fit = homography_fit(st, _project(h, st))
    assert not np.any(fit.covariance) and fit.rms_px < 1e-6
    fit = homography_fit(st[:4], _project(h, st[:4]) + 0.1)  # four points: no redundancy
    assert not np.any(fit.covariance)


@pytest.fixture(scope="module")
def fiducial_capture(tmp_path_factory):
    """The realistic 64 x 48 capture mapped by 12 fiducials measured with 0.05 px noise."""
    root = tmp_path_factory.mktemp("mapping")
    directory = write(root / "camera", seed=2, scene=realistic.scene(), plan=realistic.PLANS["supersampled"])
    mapped = root / "fiducials"
    shutil.copytree(directory, mapped)
    document = json.loads((mapped / "capture.json").read_text())
    truth = json.loads((mapped / "truth.json").read_text())
    plan = truth["plan"]["camera"]
    camera = look_at(plan["position"], plan["look_at"], plan["up"], plan["focal_length_m"], plan["sensor_size_m"],
                     tuple(plan["resolution"]))
    h = np.asarray(receiver_homography(camera, scene_from_dict(realistic.scene())[0].receiver), np.float64)
    st = np.array([[s, t] for s in (-0.5, -0.1, 0.3) for t in (-0.4, 0.0, 0.4, 0.8)])
    pixels = _project(h / h[2, 2], st) + np.random.default_rng(7).normal(0.0, 0.05, (len(st), 2))
    document["camera"].update(pixel_mapping="fiducials", position_m=None, look_at_m=None)
    document["poses"][0]["fiducials"] = [{"receiver_st_m": a.tolist(), "pixel_xy": b.tolist()} for a, b in zip(st, pixels)]
    (mapped / "capture.json").write_text(json.dumps(document))
    return load_capture(mapped)


def test_propagated_shift_is_the_linear_response_of_the_optimum(fiducial_capture):
    # The covariance's share is sum_i d_i d_i^T with d_i the optimum's shift for a homography moved
    # along one principal axis of its covariance, from one Gauss-Newton step. Check that step against
    # the optimum of the moved problem solved to convergence (same weights and mask: the linear
    # response; a refit would also move the kink and straddle masks, a discrete effect).
    capture = fiducial_capture
    result = fit_capture(capture, realistic.FREE)
    budget = result.data["fiducial_mapping"]
    assert budget["poses"][0]["contributes"] and budget["poses"][0]["points"] == 12
    for name in realistic.FREE:  # total^2 = statistical^2 + mapping^2
        total = result.standard_errors[name]
        parts = np.hypot(budget["standard_errors_statistical"][name], budget["standard_errors_mapping"][name])
        np.testing.assert_allclose(total, parts, rtol=1e-9)
    scenes = scenes_from_capture(capture)
    measured_by = measurement_of(capture)
    valid = footprint_valid(capture, scenes, measured_by)
    data = observations(capture, scenes, measured_by, valid)
    problem, _ = least_squares(result.layout, capture, scenes, data, measured_by, "lm", 50, jnp.float64, None)
    problem = problem.reweighted(np.asarray(result.observations.weight))
    fiducials = capture.document["poses"][0]["fiducials"]
    fit = homography_fit([f["receiver_st_m"] for f in fiducials], [f["pixel_xy"] for f in fiducials])
    values, vectors = np.linalg.eigh(fit.covariance)
    axis = np.sqrt(values[-1]) * vectors[:, -1]  # the widest axis, one sigma
    pixel_from_receiver = np.linalg.inv(capture.homographies[0])
    pixel_from_receiver = pixel_from_receiver / pixel_from_receiver[2, 2]
    moved = np.linalg.inv(np.append(pixel_from_receiver.ravel()[:8] + axis, 1.0).reshape(3, 3))[None]
    share, _ = mapping_covariance(problem, result.theta, capture.homographies,
                                  [dataclasses.replace(fit, covariance=np.outer(axis, axis))])
    predicted = np.sqrt(np.diag(share))
    theta = np.array(result.theta)
    other = problem.with_homographies(moved)
    for _ in range(5):
        normal, gradient, _ = other.normal_equations(theta)
        theta = theta - evaluate.gauss_newton_step(normal, gradient)
    actual = np.abs(theta - result.theta)
    sigma = np.sqrt(np.diag(result.covariance_theta))
    # measured 2026-12-20: within 2 to 8 % (the one step is first order in the move)
    assert np.all(np.abs(actual - predicted) <= 0.1 * predicted + 1e-3 * sigma), (actual, predicted)
    assert np.any(actual > 0.2 * sigma)  # a shift that matters against the total error
