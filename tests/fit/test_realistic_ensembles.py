"""Recovery on realistic data the fit did not generate: the statistics over noise seeds (``make validate``).

Over SEEDS noise seeds of each capture of tests/fit/realistic.py (supersampled footprints; the
same with a PSF, on other seeds; the Monte Carlo path on a 32 x 24 px capture), every fitted
parameter's pulls (estimate - true) / standard error must have a mean within 0.3 and a standard
deviation within 0.8 to 1.25, and the RMS error must be within 1.2 times the RMS of the seeds' own
Cramer-Rao bounds (each seed's masks differ: its hot pixels, its outliers).

Why 60 seeds and not 20: the mean of n unbiased pulls scatters by 1 / sqrt(n). With 20 seeds that
is 0.22, so an unbiased fit fails "within 0.3" for one of four parameters about half the time;
seeds 0-19 of the supersampled capture gave a radiance mean pull of +0.40, seeds 0-59 +0.09 +- 0.14
(measured 2026-12-17). With 60 the scatter is 0.13 and the test can tell a bias of 0.3 from none.

These fits take about 15 minutes on a 2-core CPU, so they are marked ``validation``: deselected
from the suite (``make test``), run by ``make validate`` (CI runs both).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.fit import realistic

SEEDS = range(60)
PSF_SEEDS = range(100, 160)  # other noise than the supersampled capture's, so the two checks are independent
PULL_MEAN_LIMIT = 0.3
PULL_STD_RANGE = (0.8, 1.25)
CRB_RATIO_LIMIT = 1.2

pytestmark = pytest.mark.validation


def _check(results, bounds):
    assert all(r.converged for r in results)
    report = realistic.recovery_report(results, bounds)
    printable = {name: [np.round(v, 3).tolist() for v in entry] for name, entry in report.items()}
    print("recovery (mean pull, pull std, RMS error / RMS CRB):", printable)
    for name, (mean, std, ratio) in report.items():
        assert np.all(np.abs(mean) < PULL_MEAN_LIMIT), (name, printable)
        assert np.all((std > PULL_STD_RANGE[0]) & (std < PULL_STD_RANGE[1])), (name, printable)
        assert np.all(ratio < CRB_RATIO_LIMIT), (name, printable)


@pytest.fixture(scope="module")
def supersampled(tmp_path_factory):
    return realistic.ensemble(tmp_path_factory.mktemp("supersampled"), "supersampled", SEEDS)


@pytest.mark.xdist_group("supersampled")
def test_footprint_fit_recovers_supersampled_captures(supersampled):
    _, results, bounds = supersampled
    _check(results, bounds)


@pytest.mark.xdist_group("supersampled")
def test_no_false_mismatch_alarm_and_no_hot_pixel_reaches_the_fit(supersampled):
    captures, results, _ = supersampled
    # The realistic frames are described: no false model_mismatch alarm over the seeds (with Gaussian
    # noise and about 1e4 degrees of freedom the limit 1 + 5 sqrt(2 / dof) is crossed with probability 3e-7).
    alarms = sum(r.model_mismatch is not None for r in results)
    print(f"false model_mismatch alarms: {alarms} of {len(results)} fits")
    assert alarms == 0
    # The dark-current hot pixels do not reach the fit: the dark frames, the loader's tests or the outlier loop.
    for capture, result in zip(captures, results):
        truth = json.loads((capture.directory / "truth.json").read_text())["dark_current_hot_pixels"]
        used = np.asarray(result.observations.weight).reshape(capture.signal.shape) > 0
        strong = [(r, c) for r, c, rate in zip(truth["rows"], truth["cols"], truth["rate_e_per_s"]) if rate > 5e5]
        assert not any(used[:, r, c].any() for r, c in strong)


@pytest.mark.xdist_group("psf")
def test_footprint_fit_with_a_known_psf_recovers_the_truth(tmp_path_factory):
    _, results, bounds = realistic.ensemble(tmp_path_factory.mktemp("psf"), "psf", PSF_SEEDS)
    _check(results, bounds)


@pytest.mark.xdist_group("monte_carlo")
def test_footprint_fit_recovers_monte_carlo_rendered_captures(tmp_path_factory):
    _, results, bounds = realistic.ensemble(tmp_path_factory.mktemp("mc"), "monte_carlo", SEEDS)
    _check(results, bounds)
