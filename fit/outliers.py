"""Outlier-robust estimation: values the model cannot explain are left out, until the set is stable.

A raw frame holds values no smooth radiometric model describes: hot pixels
(dark current grows with the exposure time, so a constant-intercept test
misses them), cosmic rays, a flickering pixel, a dust speck. Least squares
is dragged by them: in a dark region the sigma at the predicted signal is
the read noise, so one hot pixel can sit at 10^3 sigma.

After the first solve, every value is compared with the prediction in units
of the noise sigma *at the predicted signal* (so a value that fluctuated
low is not up-weighted). Values beyond a threshold are left out and the fit
is repeated from the current optimum; the set is recomputed each round from
the current model (a value can come back) until it no longer changes. The
threshold starts high (``THRESHOLD_SCHEDULE``: the first solve may be
dragged far by gross outliers, and a low threshold on a dragged model would
reject good values, which come back in later rounds but cost solves) and
settles at ``OUTLIER_SIGMA``. The first round always refits: its weights
come from the prediction, not from the measured values.

A pixel left out in ``HOT_PIXEL_FRAMES`` or more frames is a hot pixel by
the model: it is left out of every frame, since its excess in the frames
where it stayed under the threshold still biases the fit. A value left out
in one frame only (a cosmic ray) costs only that value.

With Gaussian noise, P(|z| > 5) = 5.7e-7: a 230 000-value capture loses
0.13 good values on average, which changes no estimate measurably.
"""

from __future__ import annotations

import dataclasses

import numpy as np

OUTLIER_SIGMA = 5.0  # [sigma at the predicted signal]: values beyond this are left out
THRESHOLD_SCHEDULE = (20.0,)  # [sigma]: the first round's threshold, before OUTLIER_SIGMA
MAX_ROUNDS = 8  # rounds at OUTLIER_SIGMA before the set is declared unstable (reported)
HOT_PIXEL_FRAMES = 2  # a pixel left out in this many frames is left out of every frame
MAX_OUTLIER_FRACTION = 0.5  # [1]: beyond this share of the values the data are not the model's: an error
MAX_LISTED = 10_000  # positions listed in RESULT.json (the count is always exact)


class OutlierError(ValueError):
    """More of the values are outliers than the model can be fitted around; the message is one line."""


@dataclasses.dataclass(frozen=True)
class Outliers:
    """The values left out as outliers.

    Attributes:
        mask: (F, N) bool, True where a value is left out as an outlier.
        hot_pixels: (N,) bool, pixels left out of every frame (outliers in
            ``HOT_PIXEL_FRAMES`` or more frames).
        rounds: solves after the first that the loop ran.
        stable: the set stopped changing within ``MAX_ROUNDS``.
        threshold_sigma: the final threshold.
    """

    mask: np.ndarray
    hot_pixels: np.ndarray
    rounds: int
    stable: bool
    threshold_sigma: float = OUTLIER_SIGMA

    @property
    def count(self) -> int:
        return int(np.count_nonzero(self.mask))

    def summary(self, image_shape) -> dict:
        """The RESULT.json ``outliers`` entry: counts, rule and positions [frame, row, column]."""
        frames, values = np.nonzero(self.mask)
        rows, columns = np.unravel_index(values, image_shape)
        hot_rows, hot_columns = np.unravel_index(np.flatnonzero(self.hot_pixels), image_shape)
        return {
            "count": self.count,
            "threshold_sigma": self.threshold_sigma,
            "rule": (f"|measured - predicted| > {self.threshold_sigma:g} sigma at the predicted signal, "
                     f"recomputed each round until the set is stable; a pixel left out in {HOT_PIXEL_FRAMES} or "
                     "more frames is left out of every frame"),
            "rounds": self.rounds,
            "stable": self.stable,
            "hot_pixels": int(np.count_nonzero(self.hot_pixels)),
            "positions": np.stack([frames, rows, columns], axis=1)[:MAX_LISTED].tolist(),
            "hot_pixel_positions": np.stack([hot_rows, hot_columns], axis=1)[:MAX_LISTED].tolist(),
            "listed": int(min(self.count, MAX_LISTED)),
        }


def outlier_set(z: np.ndarray, candidates: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """(value mask, hot-pixel mask) of the candidates whose |z| exceeds ``threshold``.

    Args:
        z: (F, N) whitened residuals at the predicted signal's sigma.
        candidates: (F, N) bool, the values the fit may use.
        threshold: [sigma].
    """
    beyond = candidates & (np.abs(z) > threshold)
    hot = np.count_nonzero(beyond, axis=0) >= HOT_PIXEL_FRAMES
    return beyond | (candidates & hot[None, :]), hot


def reject(candidates: np.ndarray, z_of, refit) -> Outliers:
    """Run the loop.

    Args:
        candidates: (F, N) bool, the values the fit may use (not clipped,
            not flagged hot by the loader, not guarded).
        z_of: callable() -> (F, N) whitened residuals of every value at the
            current optimum, with sigma at the predicted signal.
        refit: callable(mask) that re-solves with the values in ``mask``
            (F, N) left out and the weights at the current prediction,
            updating the current optimum.

    Raises:
        OutlierError: more than ``MAX_OUTLIER_FRACTION`` of the candidates
            are outliers.
    """
    total = int(np.count_nonzero(candidates))
    mask = np.zeros_like(candidates)
    hot = np.zeros(candidates.shape[1], bool)
    rounds, stable = 0, False
    schedule = list(THRESHOLD_SCHEDULE) + [OUTLIER_SIGMA] * MAX_ROUNDS
    for index, threshold in enumerate(schedule):
        new_mask, new_hot = outlier_set(z_of(), candidates, threshold)
        count = int(np.count_nonzero(new_mask))
        if count > MAX_OUTLIER_FRACTION * total:
            raise OutlierError(
                f"{count} of {total} values lie beyond {threshold:g} sigma of the best fit (more than "
                f"{MAX_OUTLIER_FRACTION:.0%}): the model does not describe these frames; check capture.json "
                "(geometry, exposure times, sensor levels and gain) and the frames")
        if index > 0 and np.array_equal(new_mask, mask):  # the first round always refits (it reweights)
            if threshold == OUTLIER_SIGMA:
                stable = True
                break
            continue  # nothing changes at this threshold: go straight to the next one
        mask, hot = new_mask, new_hot
        refit(mask)
        rounds += 1
    return Outliers(mask=mask, hot_pixels=hot, rounds=rounds, stable=stable)
