"""Recovery on realistic data the fit did not generate: the systematic error, deterministically.

The captures of tests/fit/realistic.py (supersampled footprints, a PSF, Monte Carlo irradiance;
reference patch border, occluder silhouette and penumbra in view; hot pixels and dark frames) are
fitted with their noise removed (each value its expected DN from the same rendering: an Asimov data
set). The fit's error there is its bias against the synthesis path, in standard errors; it must be
below NOISE_FREE_BIAS_LIMIT for every parameter. The same data fitted with the centre-sampled model
(the fit before footprints) are off by more than 3 standard errors: the test fails if footprint
integration were turned off. The statistical part (pull means and spreads over 60 noise seeds, the
Cramer-Rao bound, false alarms) is tests/fit/test_realistic_ensembles.py (``make validate``).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from fit import fit_capture
from fit.fitter import fitted_mask, kink_free, measurement_of, unsuspected
from tests.fit import realistic
from tests.fit.synthetic import noise_free

# [standard errors]: the largest bias the fit may have against the synthesis path. Measured 2026-12-17
# (seed 0's rendering): at most 0.10 supersampled, 0.12 with the PSF, 0.18 Monte Carlo (its sampling
# error of one rendering); the recovery criterion allows a mean pull of 0.3.
NOISE_FREE_BIAS_LIMIT = 0.2


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    root = tmp_path_factory.mktemp("realistic")
    out = {}
    for kind in realistic.PLANS:
        loaded, directory = realistic.capture(root, kind, seed=0)
        out[kind] = (loaded, noise_free(loaded, seed=0, scene=realistic.scene(), plan=realistic.PLANS[kind]),
                     directory)
    return out


@pytest.mark.parametrize("kind", list(realistic.PLANS))
def test_the_fit_of_noise_free_realistic_data_is_unbiased(captures, kind):
    _, clean, _ = captures[kind]
    result = fit_capture(clean, realistic.FREE, noise_known_exactly=True)
    assert result.converged and result.model_mismatch is None
    bias = {name: ((result.values[name] - realistic.TRUE[name]) / result.standard_errors[name]).round(3).tolist()
            for name in realistic.FREE}
    assert all(np.all(np.abs(v) < NOISE_FREE_BIAS_LIMIT) for v in bias.values()), bias


def test_the_centre_sampled_model_is_biased_on_the_same_data(captures):
    _, clean, _ = captures["supersampled"]
    result = fit_capture(clean, realistic.FREE, measurement="center", noise_known_exactly=True)
    bias = {name: (result.values[name] - realistic.TRUE[name]) / result.standard_errors[name]
            for name in realistic.FREE}
    assert max(float(np.max(np.abs(v))) for v in bias.values()) > 3.0, bias


def test_a_psf_capture_fitted_without_its_psf_gets_the_mismatch_verdict(captures):
    noisy, _, _ = captures["psf"]
    assert noisy.psf_sigma_px == pytest.approx(realistic.PSF_SIGMA_PX)
    assert fit_capture(noisy, realistic.FREE).model_mismatch is None
    wrong = fit_capture(dataclasses.replace(noisy, psf_sigma_px=0.0), realistic.FREE)
    assert wrong.model_mismatch is not None and wrong.reduced_chi2 > wrong.model_mismatch["limit"]


def test_neighbour_suspects_the_model_explains_are_readmitted(captures):
    """At 32 x 24 px the 0.95 reference patch is a few pixels wide, brighter than most of its
    same-channel neighbours: the loader's neighbour test flags its pixels. The fit readmits every
    suspect that is no hot pixel (it was masked only in the first solve) and keeps the strong hot
    pixels out."""
    noisy, _, directory = captures["monte_carlo"]
    truth = json.loads((directory / "truth.json").read_text())
    true_hot = np.zeros(noisy.hot.shape, bool)
    for entry in ("hot_pixels", "dark_current_hot_pixels"):
        true_hot[truth[entry]["rows"], truth[entry]["cols"]] = True
    suspects = noisy.suspect & ~true_hot
    assert suspects.sum() >= 3, "the capture should exercise the readmission"
    result = fit_capture(noisy, realistic.FREE)
    used = (np.asarray(result.observations.weight) > 0).reshape(noisy.signal.shape).any(axis=0)
    # what the fit may use at all: unclipped, an exact footprint, no shadow kink (at the fitted scene)
    measurement = measurement_of(noisy)
    allowed = (fitted_mask(unsuspected(noisy), result.scenes, measurement)
               & kink_free(noisy, result.scenes, measurement).reshape(noisy.signal.shape)).any(axis=0)
    assert (suspects & allowed).sum() >= 3
    assert used[suspects & allowed].all()
    assert not result.outliers.hot_pixels.reshape(noisy.hot.shape)[suspects].any()
    strong = [(r, c) for r, c, rate in zip(truth["dark_current_hot_pixels"]["rows"],
                                           truth["dark_current_hot_pixels"]["cols"],
                                           truth["dark_current_hot_pixels"]["rate_e_per_s"]) if rate > 5e5]
    assert not any(used[r, c] for r, c in strong)
