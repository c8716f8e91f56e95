"""Realistic captures for the recovery tests: data the fit did not generate (no inverse crime).

Every capture is rendered by data_synth's supersampled path (each pixel the average of the
centre-ray radiance over 4 x 4 midpoints, 32 x 32 jittered samples where it holds an edge or a
steep penumbra: an independent, more faithful path than the fit's Gauss-Legendre footprint model),
or by the Monte Carlo irradiance estimator (another code path), with a reference patch whose
border is in view, an occluder whose silhouette and penumbra are in view, dark-current hot pixels
(excess rate x t) beside fixed-offset ones and two dark frames, and a Gaussian PSF on or off.
Shared by tests/fit/test_realistic_recovery.py (the suite) and
tests/fit/test_realistic_ensembles.py (the statistical validation, ``make validate``).
"""

from __future__ import annotations

import copy
import json

import numpy as np

from fit import fit_capture, load_capture
from fit.fitter import cramer_rao_bound
from tests.fit.synthetic import PLAN, SCENE, write

FREE = ("radiance", "size", "albedo")
TRUE = {"radiance": np.array([100.0]), "size": np.array([0.5, 0.5]), "albedo": np.array([0.8])}
NX, NY = 64, 48  # px: a pixel sees about 2 cm of the receiver, the penumbra is about 8 px wide
OCCLUDER = {"type": "quad", "center": [0.3, 0.1, 0.25], "normal": [0.0, 0.0, 1.0], "u_axis": [1.0, 0.0, 0.0],
            "size": [0.25, 0.25]}
PSF_SIGMA_PX = 0.8
MONTE_CARLO = {"path": "monte_carlo", "smooth_samples": 4, "edge_samples": 16, "monte_carlo_method": "sobol",
               "monte_carlo_samples": 256}
MONTE_CARLO_RESOLUTION = (32, 24)  # px: the Monte Carlo path is slow


def scene() -> dict:
    out = copy.deepcopy(SCENE)
    out["occluders"] = [copy.deepcopy(OCCLUDER)]
    return out


def plan(psf_sigma_px=0.0, rendering=None, resolution=(NX, NY)) -> dict:
    out = copy.deepcopy(PLAN)
    nx, ny = resolution
    pitch = 4.8e-6 * 96 / nx  # the field of view of tests/fit/synthetic.py's camera
    out["camera"].update(sensor_size_m=[nx * pitch, ny * pitch], resolution=[nx, ny])
    area = (nx / 96) ** 2  # the pixel area shrinks with the pitch: the exposures follow, so the bracket clips alike
    out["exposures_s"] = [t * area for t in (0.002, 0.004, 0.008)]
    out["fiducials_st_m"] = [[-0.4, -0.3], [0.4, -0.3], [0.1, 0.5], [-0.4, 0.5]]  # clear of the occluder
    out["dark_current_hot_pixel_fraction"] = 0.003
    out["dark_current_hot_pixel_rate_e_per_s"] = [2e5, 2e6]  # 400 to 16 000 e- in the 8 ms frame at 96 px
    # Two dark frames, at the shortest and the longest exposure, as a lab takes them: the loader's dark map finds the
    # dark-current hot pixels too faint for any test on the light frames (those would bias the emission).
    out["dark_frames"] = [out["exposures_s"][0], out["exposures_s"][-1]]
    out.setdefault("sensor", {})["psf_sigma_px"] = psf_sigma_px
    out["rendering"] = rendering or {"path": "supersampled", "smooth_samples": 4, "edge_samples": 32}
    return out


PLANS = {"supersampled": plan(), "psf": plan(psf_sigma_px=PSF_SIGMA_PX),
         "monte_carlo": plan(rendering=MONTE_CARLO, resolution=MONTE_CARLO_RESOLUTION)}


def capture(root, kind: str, seed: int):
    """(loaded capture, its directory) of one seed of a plan of PLANS."""
    directory = write(root / f"{kind}-seed{seed}", seed=seed, scene=scene(), plan=PLANS[kind])
    return load_capture(directory), directory


def pulls(results) -> dict:
    return {name: np.array([(r.values[name] - TRUE[name]) / r.standard_errors[name] for r in results])
            for name in FREE}


def ensemble(root, kind: str, seeds):
    """(captures, fits, Cramer-Rao bounds) over the seeds; each bound is the seed's own (its masks)."""
    captures, results, bounds = [], [], []
    for seed in seeds:
        loaded, directory = capture(root, kind, seed)
        captures.append(loaded)
        results.append(fit_capture(loaded, FREE))
        bounds.append(cramer_rao_bound(loaded, json.loads((directory / "truth.json").read_text()), FREE))
    return captures, results, bounds


def recovery_report(results, bounds) -> dict:
    """name -> (mean pull, pull standard deviation, RMS error / RMS Cramer-Rao bound), per component."""
    report = {}
    for name, values in pulls(results).items():
        errors = np.array([r.values[name] - TRUE[name] for r in results])
        bound = np.sqrt(np.mean(np.array([b[name] for b in bounds]) ** 2, axis=0))
        report[name] = (values.mean(axis=0), values.std(axis=0, ddof=1), np.sqrt(np.mean(errors**2, axis=0)) / bound)
    return report
