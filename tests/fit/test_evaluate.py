"""The pose-by-pose normal equations (fit/evaluate.py) against the materialized Jacobian and finite differences.

A 32 x 24 px capture with a light-distance series (3 poses, 2 to 3 frames each), an occluder and
a reference patch: PoseByPose's residuals, J^T J and J^T r must equal those of the whole-program
residual function and its jacfwd Jacobian (WholeProgram, jaxopt's path), and J^T r must match
float64 central finite differences of the residuals (independent of any derivative code).
"""

from __future__ import annotations

import copy
import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from fit import evaluate, load_capture, model
from fit.evaluate import PoseByPose, gauss_newton_step, spectrum
from fit.fitter import least_squares, measurement_of, observations, scenes_from_capture
from tests.fit.synthetic import PLAN, SCENE, write

FREE = ("radiance", "size", "albedo", "position")


@pytest.fixture(scope="module")
def problems(tmp_path_factory):
    scene = copy.deepcopy(SCENE)
    scene["occluders"] = [{"type": "quad", "center": [0.3, 0.1, 0.25], "normal": [0.0, 0.0, 1.0],
                           "u_axis": [1.0, 0.0, 0.0], "size": [0.25, 0.25]}]
    plan = copy.deepcopy(PLAN)
    plan["camera"].update(sensor_size_m=[32 * 14.4e-6, 24 * 14.4e-6], resolution=[32, 24])
    plan["exposures_s"] = [0.0001, 0.0003]
    plan["fiducials_st_m"] = [[-0.4, -0.3], [0.4, -0.3], [0.1, 0.5], [-0.4, 0.5]]  # clear of the occluder
    plan["series"] = {"light_distance": {"offsets_m": [0.5, 1.0], "exposures_s": [0.0002, 0.0004, 0.0008]}}
    capture = load_capture(write(tmp_path_factory.mktemp("series") / "capture", seed=1, scene=scene, plan=plan))
    scenes = scenes_from_capture(capture)
    layout = model.layout_for(FREE, scenes[0])
    measurement = measurement_of(capture)
    data = observations(capture, scenes, measurement)
    by_pose, _ = least_squares(layout, capture, scenes, data, measurement, "lm")
    whole, _ = least_squares(layout, capture, scenes, data, measurement, "jaxopt-lm")
    theta = np.concatenate([np.log([95.0]), np.log([0.45, 0.55]), [1.2], [0.01, -0.02, 1.03]])
    return capture, by_pose, whole, theta


def test_the_capture_has_several_poses_and_frames_per_pose(problems):
    capture, by_pose, _, _ = problems
    assert isinstance(by_pose, PoseByPose)
    poses, counts = np.unique(capture.pose, return_counts=True)
    assert len(poses) == 3 and counts.max() > 1


def test_normal_equations_equal_the_materialized_jacobians(problems):
    _, by_pose, whole, theta = problems
    normal, gradient, residuals = by_pose.normal_equations(theta)
    reference_normal, reference_gradient, reference_residuals = whole.normal_equations(theta)
    np.testing.assert_allclose(residuals, reference_residuals, rtol=0, atol=1e-10 * np.abs(reference_residuals).max())
    np.testing.assert_allclose(normal, reference_normal, rtol=1e-10, atol=1e-12 * np.abs(reference_normal).max())
    np.testing.assert_allclose(gradient, reference_gradient, rtol=1e-9, atol=1e-11 * np.abs(reference_gradient).max())
    # the primal-only program and the tangent program round alike to a few ulps
    np.testing.assert_allclose(by_pose.residuals(theta), residuals, rtol=0, atol=1e-12 * np.abs(residuals).max())
    np.testing.assert_allclose(by_pose.predicted(theta), whole.predicted(theta), rtol=1e-12, atol=1e-9)


def test_the_gradient_matches_float64_finite_differences(problems):
    _, by_pose, _, theta = problems
    _, gradient, residuals = by_pose.normal_equations(theta)
    columns = []
    for k in range(len(theta)):
        step = np.zeros(len(theta))
        step[k] = 1e-6 * max(1.0, abs(theta[k]))
        columns.append((by_pose.residuals(theta + step) - by_pose.residuals(theta - step)) / (2 * step[k]))
    jacobian = np.stack(columns, axis=1)
    np.testing.assert_allclose(gradient, jacobian.T @ residuals, rtol=1e-5, atol=1e-6 * np.abs(gradient).max())


def test_spectrum_and_gauss_newton_step_agree_with_the_jacobian(problems):
    _, _, whole, theta = problems
    residual_fun, jacobian_fun = whole.residual_fun, whole.jacobian_fun
    jacobian = np.asarray(jacobian_fun(jnp.asarray(theta), *whole.data))
    residuals = np.asarray(residual_fun(jnp.asarray(theta), *whole.data))
    singular, vt = spectrum(jacobian.T @ jacobian)
    _, reference_singular, reference_vt = np.linalg.svd(jacobian, full_matrices=False)
    np.testing.assert_allclose(singular, reference_singular, rtol=1e-6)
    np.testing.assert_allclose(np.abs(vt @ reference_vt.T), np.eye(len(theta)), atol=1e-5)
    step = gauss_newton_step(jacobian.T @ jacobian, jacobian.T @ residuals)
    reference_step, *_ = np.linalg.lstsq(jacobian, residuals, rcond=None)
    np.testing.assert_allclose(step, reference_step, rtol=1e-7, atol=1e-12)


def test_a_float32_model_gives_the_float64_normal_equations_to_float32_rounding(problems):
    capture, by_pose, _, theta = problems
    scenes = scenes_from_capture(capture)
    layout = model.layout_for(FREE, scenes[0])
    measurement = measurement_of(capture)
    data = observations(capture, scenes, measurement)
    single, _ = least_squares(layout, capture, scenes, data, measurement, "lm", dtype=jnp.float32)
    normal, gradient, _ = single.normal_equations(theta)
    reference_normal, reference_gradient, _ = by_pose.normal_equations(theta)
    np.testing.assert_allclose(normal, reference_normal, rtol=2e-3, atol=2e-4 * np.abs(reference_normal).max())
    np.testing.assert_allclose(gradient, reference_gradient, rtol=2e-2, atol=2e-3 * np.abs(reference_gradient).max())


def test_captures_of_other_sizes_and_binnings_reuse_the_compiled_chunk_programs(problems):
    from fit.capture_file import binned
    from fit.evaluate import programs

    capture, by_pose, _, theta = problems
    fresh = dataclasses.replace(by_pose, memo={})  # its own footprint geometry: every program runs here
    fresh.residuals(theta)
    fresh.normal_equations(theta)
    geometry, radiance, tangents = programs(by_pose.layout, by_pose.mapping, by_pose.measurement)
    compiled = (geometry._cache_size(), radiance._cache_size(), tangents._cache_size())
    small = binned(capture, 2)  # 16 x 12 values, 2 px footprints
    scenes = scenes_from_capture(small)
    measurement = measurement_of(small)
    problem, _ = least_squares(by_pose.layout, small, scenes, observations(small, scenes, measurement), measurement)
    assert problem.measurement != by_pose.measurement  # another footprint width ...
    problem.residuals(theta)
    problem.normal_equations(theta)
    assert (geometry._cache_size(), radiance._cache_size(), tangents._cache_size()) == compiled  # ... and none new


def test_a_reweighted_problem_reuses_the_tangents_and_contracts_them_with_its_own_weights(problems):
    """The outlier loop's next round starts where the last ended: its normal equations at that theta
    reuse the radiance tangents (they do not depend on the weights) and equal those of a problem with
    the same weights that renders them anew; another theta renders them again."""
    _, by_pose, _, theta = problems
    base = dataclasses.replace(by_pose, memo={})
    base.normal_equations(theta)
    weight = np.asarray(base.data.weight)
    weight = weight * np.linspace(0.5, 1.5, weight.size).reshape(weight.shape)
    reweighted = base.reweighted(weight)
    calls = []
    program = reweighted._tangents
    reweighted._tangents = lambda *args: calls.append(1) or program(*args)
    normal, gradient, residuals = reweighted.normal_equations(theta)
    assert calls == []
    fresh_normal, fresh_gradient, fresh_residuals = dataclasses.replace(by_pose, memo={}).reweighted(
        weight).normal_equations(theta)
    np.testing.assert_array_equal(residuals, fresh_residuals)
    np.testing.assert_allclose(normal, fresh_normal, rtol=1e-13, atol=1e-15 * np.abs(fresh_normal).max())
    np.testing.assert_allclose(gradient, fresh_gradient, rtol=1e-13, atol=1e-15 * np.abs(fresh_gradient).max())
    unweighted_normal, _, _ = base.normal_equations(theta)
    assert not np.allclose(normal, unweighted_normal, rtol=1e-6)  # the weights did change the contraction
    reweighted.normal_equations(theta + 0.1)  # far beyond CHORD_SIGMA standard errors
    assert len(calls) > 0


def test_normal_equations_near_the_kept_tangents_reuse_them_with_their_own_residuals(problems):
    """Within CHORD_SIGMA standard errors of where the kept tangents were rendered, the normal
    equations render only the radiance (the chord method): the residuals are theta's own, J^T J the
    kept one, close to theta's own; farther away, or with CHORD_SIGMA 0, the tangents are rendered."""
    _, by_pose, _, theta = problems
    base = dataclasses.replace(by_pose, memo={})
    normal, _, _ = base.normal_equations(theta)
    sigma = np.sqrt(np.diag(np.linalg.pinv(normal)))
    calls = []
    program = base._tangents
    base._tangents = lambda *args: calls.append(1) or program(*args)
    signs = np.where(np.arange(theta.size) % 2, 1.0, -1.0)
    near = theta + 0.5 * evaluate.CHORD_SIGMA * sigma * signs
    near_normal, near_gradient, near_residuals = base.normal_equations(near)
    assert calls == []
    exact_normal, exact_gradient, exact_residuals = dataclasses.replace(by_pose, memo={}).normal_equations(near)
    np.testing.assert_allclose(near_residuals, exact_residuals, rtol=0, atol=1e-12 * np.abs(exact_residuals).max())
    np.testing.assert_array_equal(near_normal, normal)  # the kept tangents' J^T J ...
    assert not np.array_equal(near_normal, exact_normal)
    np.testing.assert_allclose(near_normal, exact_normal, rtol=1e-2, atol=1e-3 * np.abs(exact_normal).max())
    np.testing.assert_allclose(near_gradient, exact_gradient, rtol=1e-2, atol=1e-3 * np.abs(exact_gradient).max())
    base.normal_equations(theta + 2.0 * evaluate.CHORD_SIGMA * sigma * signs)
    assert len(calls) > 0
    calls.clear()
    exact = dataclasses.replace(by_pose, memo={})
    exact.normal_equations(theta)
    program_exact = exact._tangents
    exact._tangents = lambda *args: calls.append(1) or program_exact(*args)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(evaluate, "CHORD_SIGMA", 0.0)
        exact.normal_equations(near)
    assert len(calls) > 0


def test_the_problems_footprint_geometry_gives_the_fits_validity_mask(tmp_path):
    """The fit takes which footprints are exact from the footprint geometry its problem keeps
    (fit.fitter.problem_footprint_valid, computed once for both) instead of a pass of its own
    (fit.fitter.footprint_valid): the same mask, with invalid footprints in view (the plate's
    silhouette crosses the patch's border), with a PSF (the padded grid, then the kernel's margin) and
    with fiducials (no occluders, a homography per pose)."""
    import json
    import shutil

    from fit.fitter import footprint_valid, problem_footprint_valid
    from tests.fit import realistic
    from tests.fit.synthetic import write

    scene = realistic.scene()
    scene["occluders"][0]["center"] = [0.1, -0.4, 0.25]  # its silhouette's edge runs across the patch border
    plans = {"camera": realistic.plan(resolution=(32, 24)), "psf": realistic.plan(psf_sigma_px=1.2, resolution=(32, 24))}
    directories = {kind: write(tmp_path / kind, seed=3, scene=scene, plan=plan) for kind, plan in plans.items()}
    mapped = tmp_path / "fiducials"
    shutil.copytree(directories["camera"], mapped)
    document = json.loads((mapped / "capture.json").read_text())
    nx, ny = 32, 24
    corners = [[-0.5, -0.4], [0.5, -0.4], [0.5, 0.8], [-0.5, 0.8]]  # receiver (s, t) [m] -> a made-up projective map
    pixels = [[2.0, 1.0], [nx - 3.0, 2.0], [nx - 1.0, ny - 2.0], [0.5, ny - 1.0]]
    document["camera"].update(pixel_mapping="fiducials", position_m=None, look_at_m=None)
    document["poses"][0]["fiducials"] = [{"receiver_st_m": a, "pixel_xy": b} for a, b in zip(corners, pixels)]
    (mapped / "capture.json").write_text(json.dumps(document))
    directories["fiducials"] = mapped
    invalid = {}
    for kind, directory in directories.items():
        capture = load_capture(directory)
        scenes = scenes_from_capture(capture)
        measurement = measurement_of(capture)
        reference = footprint_valid(capture, scenes, measurement)
        every = np.ones(reference.shape, bool)
        problem, _ = least_squares(model.layout_for(("radiance", "size", "albedo"), scenes[0]), capture, scenes,
                                   observations(capture, scenes, measurement, every), measurement)
        np.testing.assert_array_equal(problem_footprint_valid(capture, problem, measurement), reference, err_msg=kind)
        invalid[kind] = int(np.count_nonzero(~reference))
    assert invalid["camera"] > 0 and invalid["psf"] > invalid["camera"]  # both branches, and the PSF's margin
