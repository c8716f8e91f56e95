"""Photo-response non-uniformity (PRNU) from the frames of a capture, without a flat field.

A pixel's mean signal is (1 + p_i) k a L t / g: p_i is its fixed relative gain error, with rms
``prnu_rms``. Photon transfer (:mod:`fit.photon_transfer`) cancels it on purpose; the fitter's
weights need it (the variance of a bright value grows by (prnu_rms S)^2). Here it is measured
from the scene itself, where the scene is smooth:

1. Per pose, the frames' mean signal rate M_i = mean_f S_fi / t_f [DN/s] over the pixels
   unclipped in every frame of the pose, and its temporal noise variance v_i from the sensor
   model (gain and read noise, e.g. photon transfer's).
2. The rate the pixel would have without PRNU is interpolated from its same-channel neighbours
   (the Bayer pitch is 2 px): R_i = 2 mean(4 neighbours at distance 2) - mean(4 at distance
   2 sqrt 2), exact for a quadratic image (the distance-2 mean is R + lap R, the diagonal one
   R + 2 lap R).
3. z_i = M_i / R_i - 1 then has variance (1 + 1.25) (p^2 + v_i / R_i^2): the pixel's own PRNU
   and noise plus the interpolation's (weights 2/4 on four pixels, -1/4 on four: 1.25 times
   one pixel's). p^2 follows by maximum likelihood over the pixels, z_i ~ N(0, 2.25 (p^2 +
   v_i / R_i^2)), with values beyond 5 sigma of the model left out (hot pixels, the occasional
   edge) and the fit repeated.

Only smooth, well-exposed regions count (the 3 x 3 Bayer cells around a pixel within 2 % of
each other, and of their noise, as for the channel balance, :func:`fit.camera_units.channel_balance`,
there with 10 %). The standard error is a jackknife over tiles of the frame.

Measured: on 10 simulated 256 x 192 brackets (a smooth scene, Poisson and read noise, 0.5 % PRNU)
the estimate is 1.5 +- 0.8 % low on average (-0.50 standard errors), its scatter 0.82 of the stated error;
on the photo example (data_synth's supersampled rendering) 0.00516 +- 0.00018 against 0.005.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from fit.camera_units import TILES, smooth_regions
from render.sensor import QUANTISATION_VARIANCE

MAD_TO_SIGMA = 1.4826  # [1]: the normal distribution's sigma over its median absolute deviation
CLIP_SIGMA = 5.0  # [1]: values beyond this many model sigmas are left out of the likelihood
CLIP_ROUNDS = 3
INTERPOLATION_VARIANCE = 1.25  # [1]: the same-channel interpolation's noise over one pixel's
SMOOTH_TOLERANCE = 0.02  # [1]: the 3 x 3 Bayer cells around a pixel agree within this (and their noise): a scene's
# own structure between neighbours would count as PRNU (on the photo example: 0.10 -> +11 %, 0.02 -> +3 %)
MIN_SIGNAL_E = 2000.0  # e-: a pixel enters where its pose's mean signal holds this many electrons
MIN_PIXELS = 500  # pixels the estimate needs


class PRNUError(ValueError):
    """The frames cannot give the PRNU; one line."""


@dataclasses.dataclass(frozen=True)
class PRNUEstimate:
    """prnu_rms [1] with its standard error, from ``pixels`` pixels of ``poses`` poses."""

    prnu_rms: float
    standard_error: float
    pixels: int
    poses: int

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _shifted(array, dj, di, margin):
    ny, nx = array.shape[-2:]
    return array[..., margin + dj:ny - margin + dj, margin + di:nx - margin + di]


def _maximum_likelihood(z, noise) -> float:
    """p^2 of z_i ~ N(0, c (p^2 + n_i)), c = 1 + INTERPOLATION_VARIANCE, by maximum likelihood, with
    values beyond CLIP_SIGMA of the current model left out (hot pixels, edges) and refitted.

    A robust spread of the pooled z (its MAD) is no substitute: the n_i differ from pixel to
    pixel, and the MAD of such a scale mixture is below its standard deviation (measured: 12 %
    low on the photo example)."""
    c = 1.0 + INTERPOLATION_VARIANCE
    spread = MAD_TO_SIGMA * np.median(np.abs(z - np.median(z)))
    p2 = max(spread**2 / c - float(np.median(noise)), 0.0)
    for _ in range(CLIP_ROUNDS):
        keep = z**2 < CLIP_SIGMA**2 * c * (p2 + noise)
        zk, nk = z[keep], noise[keep]

        def score(q):  # d log-likelihood / d p^2, decreasing in q
            variance = c * (q + nk)
            return float(np.sum(zk**2 / variance**2 - 1.0 / variance))

        if score(0.0) <= 0.0:
            p2 = 0.0
            continue
        low, high = 0.0, max(4.0 * p2, 1e-8)
        while score(high) > 0.0:
            high *= 4.0
        for _ in range(60):
            middle = 0.5 * (low + high)
            low, high = (middle, high) if score(middle) > 0.0 else (low, middle)
        p2 = 0.5 * (low + high)
    return p2


def estimate_prnu(signal_dn, exposure_s, pose, clipped, gain_e_per_dn: float, read_noise_e: float,
                  valid=None) -> PRNUEstimate:
    """prnu_rms from black-subtracted frames (F, ny, nx) [DN] of single raw pixels.

    Args:
        signal_dn: (F, ny, nx) black- (and dark-) subtracted values [DN].
        exposure_s: (F,) exposure times [s].
        pose: (F,) pose of each frame (frames of one pose see one scene).
        clipped: (F, ny, nx) bool.
        gain_e_per_dn, read_noise_e: the sensor's g [e-/DN] and sigma_r [e-] (photon transfer's).
        valid: optional (ny, nx) bool of pixels allowed (not hot, not a marker).

    Raises:
        PRNUError: fewer than MIN_PIXELS smooth, well-exposed pixels.
    """
    signal = np.asarray(signal_dn, np.float64)
    exposure = np.asarray(exposure_s, np.float64)
    pose = np.asarray(pose)
    clipped = np.asarray(clipped, bool)
    frames, ny, nx = signal.shape
    allowed = np.ones((ny, nx), bool) if valid is None else np.asarray(valid, bool)
    read_dn2 = (read_noise_e / gain_e_per_dn) ** 2 + QUANTISATION_VARIANCE
    margin = 2
    rows, cols = np.meshgrid(np.arange(margin, ny - margin), np.arange(margin, nx - margin), indexing="ij")
    tile = (rows * TILES // ny) * TILES + (cols * TILES // nx)
    z_all, noise_all, tile_all = [], [], []
    poses_used = 0
    for p in np.unique(pose):
        members = np.flatnonzero(pose == p)
        ok = allowed & ~clipped[members].any(axis=0)
        rate = np.mean(signal[members] / exposure[members, None, None], axis=0)  # M [DN/s]
        # v = var(M) = mean_f (S_f / g + read) / t_f^2 / n_f
        variance = np.sum((np.maximum(signal[members], 0.0) / gain_e_per_dn + read_dn2)
                          / exposure[members, None, None] ** 2, axis=0) / len(members) ** 2
        near = [(0, 2), (0, -2), (2, 0), (-2, 0)]
        diagonal = [(2, 2), (2, -2), (-2, 2), (-2, -2)]
        interpolated = (2.0 * np.mean([_shifted(rate, *o, margin) for o in near], axis=0)
                        - np.mean([_shifted(rate, *o, margin) for o in diagonal], axis=0))
        neighbours_ok = np.all([_shifted(ok, *o, margin) for o in near + diagonal], axis=0)
        centre, centre_ok = _shifted(rate, 0, 0, margin), _shifted(ok, 0, 0, margin)
        exposure_mean = float(np.mean(exposure[members]))
        smooth = smooth_regions(rate, gain_e_per_dn * exposure_mean * len(members), SMOOTH_TOLERANCE)
        bright = centre * exposure_mean * gain_e_per_dn > MIN_SIGNAL_E
        select = centre_ok & neighbours_ok & _shifted(smooth, 0, 0, margin) & bright & (interpolated > 0)
        if not select.any():
            continue
        poses_used += 1
        z_all.append(centre[select] / interpolated[select] - 1.0)
        noise_all.append(_shifted(variance, 0, 0, margin)[select] / interpolated[select] ** 2)
        tile_all.append(tile[select])
    count = int(sum(len(z) for z in z_all))
    if count < MIN_PIXELS:
        raise PRNUError(f"the PRNU needs at least {MIN_PIXELS} smooth pixels above {MIN_SIGNAL_E:.0f} e- "
                        f"unclipped in every frame of their pose; the frames have {count}")
    z, noise, tiles = np.concatenate(z_all), np.concatenate(noise_all), np.concatenate(tile_all)

    def value(keep):
        return _maximum_likelihood(z[keep], noise[keep])

    squared = value(np.ones(z.size, bool))
    filled = np.unique(tiles)
    leave_out = np.array([value(tiles != k) for k in filled])
    n = filled.size
    squared_error = math.sqrt((n - 1) / n * np.sum((leave_out - leave_out.mean()) ** 2)) if n >= 2 else math.nan
    prnu = math.sqrt(max(squared, 0.0))
    # d sqrt(x) = dx / (2 sqrt(x)); at 0 the one-sigma bound sqrt(error) instead
    error = squared_error / (2.0 * prnu) if prnu > math.sqrt(max(squared_error, 0.0)) else math.sqrt(max(squared_error, 0.0))
    return PRNUEstimate(prnu_rms=prnu, standard_error=error, pixels=count, poses=poses_used)
