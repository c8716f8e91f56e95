"""Coarse to fine (fit-speed issue): a fit first solved on a coarser binning and refined at the
requested one reaches the optimum of the fit without the coarse stage, with the same values left
out; Gauss-Newton refinement falls back to the LM where it does not converge."""

from __future__ import annotations

import numpy as np
import pytest

from fit import fit_capture, load_capture
from fit.capture_file import binned
from fit.fitter import coarse_binning, least_squares, measurement_of, observations, scenes_from_capture
from fit import model
from fit.solvers import solve
from tests.fit import realistic
from tests.fit.synthetic import FREE, write


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return load_capture(write(tmp_path_factory.mktemp("c2f") / "capture", seed=5))


@pytest.fixture(scope="module")
def blocker_capture(tmp_path_factory):
    return realistic.capture(tmp_path_factory.mktemp("c2f-blocker"), "supersampled", 2)[0]


def _agree(direct, refined):
    """The largest |difference| of the optima in standard errors of the direct fit."""
    sigma = np.sqrt(np.diag(direct.covariance_theta))
    return float(np.max(np.abs(refined.theta - direct.theta) / sigma))


def test_coarse_binning_brings_each_frame_within_the_budget(capture):
    assert capture.x_px.size > 6000 and coarse_binning(capture) == 2  # 96 x 64 px: 48 x 32 blocks
    assert coarse_binning(capture, budget=capture.x_px.size) == 1
    assert coarse_binning(capture, budget=100) == 8  # even factors for an unbinned capture: 12 x 8 blocks
    twice = binned(capture, 2)
    assert coarse_binning(twice, budget=200) == 3  # any factor for a binned one: 16 x 10 blocks of 6 px
    for budget in (100, 400, 1000, 5000):
        factor = coarse_binning(capture, budget)
        ny, nx = capture.x_px.shape
        assert (ny // factor) * (nx // factor) <= budget


def test_refined_fit_reaches_the_direct_optimum(capture):
    direct = fit_capture(capture, FREE, coarse=1)
    refined = fit_capture(capture, FREE)  # auto: a 48 x 32 coarse stage
    assert direct.data["coarse_binning"] is None and refined.data["coarse_binning"] == 2
    assert "coarse" in refined.timings_s and "coarse" not in direct.timings_s
    assert direct.converged and refined.converged
    assert refined.used == direct.used
    np.testing.assert_array_equal(refined.outliers.mask, direct.outliers.mask)
    assert _agree(direct, refined) < 1e-3
    # The weights are the noise model at the prediction of the previous optimum (fit.fitter.guarded_weights):
    # the coarse one here, the 20-sigma round's there. They differ by about 1e-4, and chi^2 with them.
    assert abs(refined.chi2 - direct.chi2) < 1e-3 * direct.chi2
    for name in direct.standard_errors:  # the covariance is the full-resolution one
        np.testing.assert_allclose(refined.standard_errors[name], direct.standard_errors[name], rtol=1e-3)


def test_refined_fit_of_a_blocker_capture_reaches_the_direct_optimum(blocker_capture):
    """Penumbra, silhouette, reference patch, dark-current hot pixels and readmitted suspects: the
    coarse stage (binned 2 px, blocks with an edge left out) hands over a start, the full
    resolution decides the masks. Binned 4 px, every block of the 0.95 patch holds its border: the
    coarse fit cannot separate albedo and radiance (an identifiability verdict), so the full fit runs
    alone, as without a coarse stage (handing its optimum over put albedo 0.46, radiance 173, and
    the outlier loop rejected the patch's pixels)."""
    free = realistic.FREE
    direct = fit_capture(blocker_capture, free, coarse=1)
    refined = fit_capture(blocker_capture, free, coarse=2)
    assert refined.data["coarse_binning"] == 2 and refined.converged and direct.converged
    assert refined.used == direct.used
    assert _agree(direct, refined) < 1e-3
    alone = fit_capture(blocker_capture, free, coarse=4)
    assert alone.data["coarse_binning"] is None and "coarse" not in alone.timings_s
    assert alone.used == direct.used and _agree(direct, alone) < 1e-3


def test_gauss_newton_refinement_falls_back_to_the_solver_far_from_the_optimum(capture):
    scenes = scenes_from_capture(capture)
    layout = model.layout_for(FREE, scenes[0])
    measured_by = measurement_of(capture)
    problem, _ = least_squares(layout, capture, scenes, observations(capture, scenes, measured_by), measured_by)
    reference = solve(problem, _start(layout, scenes, problem), "lm")
    far = reference.theta.copy()
    far[layout.slices["size"]] += np.log(3.0)  # three times the size, far outside the quadratic regime
    far[layout.slices["radiance"]] -= np.log(5.0)
    refined = solve(problem, far, "lm", near_optimum=True)
    assert reference.converged and refined.converged
    assert refined.iterations > 0  # the Gauss-Newton steps alone did not converge: the LM ran
    sigma = np.sqrt(np.diag(np.linalg.pinv(reference.normal)))
    assert np.max(np.abs(refined.theta - reference.theta) / sigma) < 1e-3
    # and the normal equations it returns are those at its optimum
    normal, _, residuals = problem.normal_equations(refined.theta)
    np.testing.assert_allclose(refined.normal, normal, rtol=1e-12)
    np.testing.assert_allclose(refined.residuals, residuals, rtol=1e-12, atol=1e-12)


def _start(layout, scenes, problem):
    from fit.fitter import initial_theta

    return initial_theta(layout, scenes, problem)


def test_chord_steps_reach_the_optimum_of_exact_jacobians(blocker_capture, monkeypatch):
    """The last Gauss-Newton steps reuse the tangents kept from a point within CHORD_SIGMA standard
    errors (fit.evaluate.PoseByPose.normal_equations): the optimum, its chi^2 and its standard errors
    are those of a fit that renders the tangents at every theta, and the exact Jacobian's
    Gauss-Newton step left at it gains less than the strict convergence tolerance."""
    from fit import evaluate
    from fit.evaluate import gauss_newton_step
    from fit.solvers import NEWTON_DECREMENT_TOLERANCE

    free = realistic.FREE
    calls = {"tangents": 0, "radiance": 0}
    seen = evaluate.PoseByPose._seen

    def counted(self, theta, p, everything, tangents):
        calls["tangents" if tangents else "radiance"] += self._count == blocker_capture.x_px.size
        return seen(self, theta, p, everything, tangents)

    monkeypatch.setattr(evaluate.PoseByPose, "_seen", counted)
    chord = fit_capture(blocker_capture, free, coarse=2)
    with_chord = dict(calls)
    monkeypatch.setattr(evaluate, "CHORD_SIGMA", 0.0)
    calls.update(tangents=0, radiance=0)
    exact = fit_capture(blocker_capture, free, coarse=2)
    assert chord.converged and exact.converged and chord.used == exact.used
    assert with_chord["tangents"] < calls["tangents"]  # a full-resolution step took the chord
    assert _agree(exact, chord) < 1e-3  # measured 9e-5 (1.4e-2 with CHORD_SIGMA 5)
    assert abs(chord.chi2 - exact.chi2) < 1e-6 * exact.chi2
    for name in exact.standard_errors:  # measured within 6e-5 (1.2e-2 with CHORD_SIGMA 5)
        np.testing.assert_allclose(chord.standard_errors[name], exact.standard_errors[name], rtol=1e-3)
    scenes = scenes_from_capture(blocker_capture)
    layout = model.layout_for(free, scenes[0])
    measured_by = measurement_of(blocker_capture)
    problem, _ = least_squares(layout, blocker_capture, scenes, observations(blocker_capture, scenes, measured_by),
                               measured_by)
    problem = problem.reweighted(np.asarray(chord.observations.weight))  # the chord fit's final weights
    normal, gradient, _ = problem.normal_equations(chord.theta)  # rendered at its optimum (CHORD_SIGMA 0)
    assert float(gradient @ gauss_newton_step(normal, gradient)) < NEWTON_DECREMENT_TOLERANCE
