"""Synthetic recovery over noise seeds: pulls and the Cramer-Rao bound (robustness: test_robustness.py).

Every capture goes through data_synth and DNG files and is read back with
rawpy, as a user's photos would be.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from fit import fit_capture, load_capture
from fit.fitter import cramer_rao_bound
from tests.fit.synthetic import FREE, write

SEEDS = range(20)
TRUE = {"radiance": np.array([100.0]), "size": np.array([0.5, 0.5]), "albedo": np.array([0.8]),
        "position": np.array([0.0, 0.0, 1.0])}
Z = 4.5  # tolerance in standard errors of the statistic tested


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    """Fits of 20 captures that differ only in their noise seed, and the Cramer-Rao bound."""
    base = tmp_path_factory.mktemp("seeds")
    fits = []
    for seed in SEEDS:
        capture = load_capture(write(base / f"seed{seed}", seed=seed))
        fits.append(fit_capture(capture, FREE))
        if seed == 0:
            truth = json.loads((base / "seed0" / "truth.json").read_text())
            bound = cramer_rao_bound(capture, truth, FREE)
    return fits, bound


def test_every_fit_converges(seeds):
    fits, _ = seeds
    assert all(f.converged for f in fits)
    assert max(f.solution.iterations for f in fits) < 50


def test_pulls_are_standard_normal(seeds):
    fits, _ = seeds
    pulls = {name: np.array([(f.values[name] - TRUE[name]) / f.standard_errors[name] for f in fits])
             for name in TRUE}
    count = len(fits)
    for name, p in pulls.items():  # (seeds, entries) per parameter
        for k in range(p.shape[1]):
            assert abs(p[:, k].mean()) < Z / np.sqrt(count), (name, k, p[:, k].mean())
            assert abs(p[:, k].std(ddof=1) - 1.0) < Z / np.sqrt(2 * (count - 1)), (name, k, p[:, k].std(ddof=1))
    pooled = np.concatenate([p.ravel() for p in pulls.values()])
    assert abs(pooled.mean()) < Z / np.sqrt(pooled.size)
    assert abs(pooled.std(ddof=1) - 1.0) < Z / np.sqrt(2 * (pooled.size - 1))


def test_rms_error_within_1_2_of_the_cramer_rao_bound(seeds):
    fits, bound = seeds
    ratios = []
    for name in TRUE:
        errors = np.array([f.values[name] - TRUE[name] for f in fits])
        ratio = np.sqrt(np.mean(errors**2, axis=0)) / bound[name]
        ratios.append(ratio)
        assert np.all(ratio < 1.2 * (1 + Z / np.sqrt(2 * len(fits)))), (name, ratio)
    pooled = np.sqrt(np.mean(np.concatenate(ratios) ** 2))  # over 7 entries x 20 seeds
    assert pooled < 1.2, pooled
    # The reported errors are the bound (the noise model is exact): within 10 %.
    for name in TRUE:
        np.testing.assert_allclose(fits[0].standard_errors[name], bound[name], rtol=0.1)
