"""Photon transfer: the conversion gain and read noise from the light frames themselves (EMVA 1288 style).

A capture without a datasheet still holds what a lab's photon-transfer
measurement needs: several frames of one unchanged scene (a pose) at
different exposure times, or repeated ones. For two frames a, b of one pose
with t_b >= t_a and r = t_b / t_a, every pixel's expected signals obey
E[S_b] = r E[S_a] [DN] (black-subtracted), whatever the scene, the pixel's
own relative gain (PRNU) or its dark current (proportional to t). The
difference

    d = S_b - r S_a        [DN]

therefore has mean 0 and, with the temporal variance of one value
var(S) = S / g + sigma_DN^2 (sigma_DN^2 = (sigma_r / g)^2 + 1/12 DN^2: read
noise and quantisation; EMVA 1288: sigma_y^2 = K^2 sigma_d^2 + sigma_q^2 +
K (mu_y - mu_y,dark), K = 1 / g),

    var(d) = (r + r^2) mu_a / g + (1 + r^2) sigma_DN^2        [DN^2]

with mu_a the pixel's mean signal in frame a. r = 1 (a repeat) is the
classic EMVA two-frame difference. The line

    var(d) = slope (r + r^2) mu_a + intercept (1 + r^2),   slope = 1 / g, intercept = sigma_DN^2

is fitted by weighted least squares over bins of pixels of every pair
(weights (n - 1) / (2 var^2) from the fitted line, iterated); all four CFA
sites together (the gain is the same for every channel, the channels only
widen the range of signal), each site's own gain reported as a check.

Binning. A pair's pixels are binned by an estimate of mu_a whose noise is
independent of that of d: the pose's other frames, t_a sum S_f / sum t_f
over those unclipped at the pixel. Each bin's variance of d is then the mean
of its pixels' variances and the bin's mean of an unbiased estimate of mu_a
(the pair's own) is their mean mu_a, exactly, whatever the scene (the line is
linear in mu_a). Binning by the pair's own values selects on d's noise: by
S_a or S_b alone grossly; by the sum S_a + S_b (for Poisson counts the
pair's sufficient statistic, var(d | N) = r N / g^2 exactly) still where
many pixels share one level (a uniform region, the black of an occluder),
whose bins split that level by its read noise: measured, 4 % too high a
read noise on a chart with a black strip in a pair of repeats. Where a
pose has no other frame (two frames), or a pixel is clipped in all of them,
the median of its 8 same-channel neighbours stands in, and pixels that
differ from it by more than NEIGHBOUR_CUT robust sigma (edges) are left out.

Each bin's variance is sigma-clipped at CLIP_SIGMA of each pixel's own
standard deviation from the line (one spread for the bin, set by its
majority, would clip the noisier pixels of a bin that straddles two levels
of the scene: measured, a 0.65 % gain bias on a chart of uniform patches),
with the Gaussian truncation's known correction. A fixed offset o (a hot
pixel) adds o (1 - r) to d: pixels OFFSET_SIGMA off the line in a pair with
r != 1 are left out of every pair of their pose (in a repeat the offset
cancels in d but not in the pixel's mean). A dark current proportional to t
cancels like light. Pixels clipped in either frame, or whose estimated mean
lies within CLIP_MARGIN_SIGMA standard deviations of the frame's clipping
level (the variance is truncated there), are left out. A first line from
each bin's MAD and Tukey's biweight sets the scales of the first pass.

The exposure ratio r is measured from the data (the ratio of the two
frames' sums over the pixels used) unless ``exposure_ratio="nominal"``:
real shutters miss their nominal times at short exposures, and with the
nominal ratios a 1-2-4-8 ms bracket whose 1 ms frame got 1.1 ms gives a
gain 4.4 % low.

The standard errors are those of the line fit with the correlations that
pairs sharing a frame carry: the fit is linear in the bins' variances, each
the mean of its pixels' squared residuals, so the covariance is the sum over
pixels of the outer products of each pixel's contributions (over every pair
it takes part in), each its squared residual less its own variance from the
line (a bin spanning a range of signal holds pixels of different variances,
which is no noise). With disjoint pairs it is the weighted least-squares
covariance (X^T W X)^-1; with all pairs of a 1-2-4-8 ms bracket that one is
16 to 32 % too small for the gain.

References:
    EMVA Standard 1288, Release 4.0 (2021), European Machine Vision
    Association: the linear camera model (sections 2.1-2.4) and the photon
    transfer method (the variance of the difference of two frames).
    J. R. Janesick, Photon Transfer: DN -> lambda, SPIE Press (2007), ch. 4-5.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from fit import dark as dark_signal

QUANTISATION_VARIANCE = 1.0 / 12.0  # [DN^2]: rounding to whole DN (render.sensor.QUANTISATION_VARIANCE)
CLIP_SIGMA = 4.0  # [1]: a bin's values beyond this many standard deviations of its mean are outliers
CLIP_ITERATIONS = 20  # most rounds of sigma clipping per bin (it converges in 2 to 4)
MAD_TO_SIGMA = 1.4826  # [1]: sigma of a normal distribution per median absolute deviation
CLIP_MARGIN_SIGMA = 6.0  # [1]: a pixel's estimated mean must stay this many sigma below the clipping level
FIRST_PASS_CLIP_MARGIN = 0.1  # [1]: for the first line, the margin as a fraction of the clipping level
PIXELS_PER_BIN = 256  # pixels of a bin (equal-count bins along the estimated mean)
MAX_BINS_PER_PAIR = 200  # bins of one pair at most (larger frames get fuller bins)
MIN_PIXELS_PER_BIN = 32  # fewest pixels a bin needs (its variance has a relative error of sqrt(2 / 31))
MIN_NEIGHBOURS = 3  # usable same-channel neighbours a pixel needs for the neighbours' estimate (a corner has 3)
NEIGHBOUR_CUT = 5.0  # [1]: robust sigmas by which a pixel may differ from its neighbours' estimate
OFFSET_SIGMA = 8.0  # [1]: a pixel this many sigma off in a pair with r != 1 has an offset; left out of the pose
EQUAL_EXPOSURE_RTOL = 1e-6  # [1]: a pair this close to r = 1 is a repeat (a fixed offset cancels in d)
MIN_BINS = 3  # bins the line needs over all pairs (two parameters and one degree of freedom)
START_ITERATIONS = 10  # Tukey biweight reweightings of the first line
TUKEY_C = 4.685  # [1]: Tukey's biweight constant (95 % efficiency at the normal distribution)
MAD_VARIANCE_EFFICIENCY = 0.37  # [1]: efficiency of the MAD's variance against the sample variance (normal)
PASSES = 3  # passes: margins and the measured exposure ratio from the previous pass's line
WEIGHT_ITERATIONS = 6  # reweightings of the line fit (weights from the fitted variance)
MAX_RELATIVE_STDERR = 0.25  # [1]: a gain less certain than this is reported as not separable
PAIR_CHOICES = ("all", "consecutive", "disjoint")
EXPOSURE_RATIO_CHOICES = ("measured", "nominal")
SITE_NAMES = ((0, 0), (0, 1), (1, 0), (1, 1))  # (row, column) parity of the 2 x 2 CFA cell, row by row


class PhotonTransferError(ValueError):
    """The frames cannot give a photon-transfer estimate; the message is one line naming what is missing."""


@dataclasses.dataclass(frozen=True, eq=False)
class PairPoints:
    """The binned photon-transfer points of one pair of frames, for plotting and checks.

    Attributes:
        frames: (a, b), frame indices, t_b >= t_a.
        exposure_ratio: r [1] used in d = S_b - r S_a (measured or nominal).
        nominal_ratio: t_b / t_a [1] from the exposure times.
        mean_dn: (K,) each bin's mean signal mu_a in frame a [DN]: the mean of the pair's own estimate
            (S_a + lambda S_b) / (1 + lambda r), lambda = r var_a / var_b (1 where shot noise dominates).
        variance_dn2: (K,) each bin's variance of d [DN^2] (sigma-clipped, truncation corrected).
        weight: (K,) the line fit's weight of each bin, (n - 1) / (2 var^2) [1/DN^4].
        count: (K,) pixels each bin kept.
        rejected: pixels the bins' sigma clipping left out (outliers; the fixed-offset hot pixels are
            left out before, see ``PhotonTransfer.offset_pixels``).
    """

    frames: tuple
    exposure_ratio: float
    nominal_ratio: float
    mean_dn: np.ndarray
    variance_dn2: np.ndarray
    weight: np.ndarray
    count: np.ndarray
    rejected: int

    @property
    def ptc_mean_dn(self) -> np.ndarray:
        """The bins on the common photon transfer curve: (r + r^2) / (1 + r^2) mu_a [DN] (mu_a for r = 1),
        so that every pair's points lie on var = mean / g + sigma_DN^2."""
        r = self.exposure_ratio
        return (r + r * r) / (1.0 + r * r) * self.mean_dn

    @property
    def ptc_variance_dn2(self) -> np.ndarray:
        """var(d) / (1 + r^2) [DN^2]: half the difference's variance for r = 1 (the single-frame variance)."""
        r = self.exposure_ratio
        return self.variance_dn2 / (1.0 + r * r)


@dataclasses.dataclass(frozen=True, eq=False)
class PhotonTransfer:
    """A photon-transfer estimate of the conversion gain and the read noise.

    Attributes:
        gain_e_per_dn: conversion gain g [e-/DN] (1 / slope).
        gain_stderr_e_per_dn: its standard error [e-/DN].
        read_noise_e: read noise sigma_r [e-] per raw pixel, quantisation (1/12 DN^2) removed;
            0 where the intercept is below the quantisation's share (``read_noise_clamped``).
        read_noise_stderr_e: its standard error [e-]; when clamped, the read noise whose variance is
            one standard error of the intercept (a one-sigma upper bound).
        read_noise_clamped: the intercept was below the quantisation noise and the read noise set to 0.
        read_variance_dn2: the intercept sigma_DN^2 per value [DN^2], read noise plus quantisation
            (of pixels_per_value pixels).
        read_variance_stderr_dn2: its standard error [DN^2].
        covariance: 2 x 2 covariance of (slope [DN/e-], intercept [DN^2]).
        reduced_chi_square: the line fit's chi^2 per degree of freedom (about 1 when the noise is
            linear in the signal; a non-linear sensor or a wrong exposure ratio raises it).
        degrees_of_freedom: bins minus 2.
        pairs: the pairs used, ((a, b), ...), frame indices.
        points: each pair's binned points (:class:`PairPoints`), in the order of ``pairs``.
        pixels_used: distinct pixels that entered at least one pair.
        offset_pixels: pixels left out of every pair of their pose because a pair with r != 1 put
            them OFFSET_SIGMA off the line: an offset that does not scale with the exposure time
            (fixed-offset hot pixels; in a repeat, r = 1, such an offset cancels in d but not in the
            pixel's mean).
        pixels_per_value: raw pixels summed into each value (1 unbinned).
        site_gain_e_per_dn: {site: (gain, stderr)} [e-/DN] of each 2 x 2 CFA site fitted alone (names
            from ``cfa_pattern``, e.g. "R", "G1", "G2", "B"; NaN where a site had too few pixels): a check
            that every channel has the same gain.
    """

    gain_e_per_dn: float
    gain_stderr_e_per_dn: float
    read_noise_e: float
    read_noise_stderr_e: float
    read_noise_clamped: bool
    read_variance_dn2: float
    read_variance_stderr_dn2: float
    covariance: np.ndarray
    reduced_chi_square: float
    degrees_of_freedom: int
    pairs: tuple
    points: tuple
    pixels_used: int
    offset_pixels: int = 0
    pixels_per_value: int = 1
    site_gain_e_per_dn: dict = dataclasses.field(default_factory=dict)

    def summary(self) -> str:
        """One line: the gain and read noise with their standard errors and what they came from."""
        clamped = " (clamped at 0: the intercept is below the quantisation noise)" if self.read_noise_clamped else ""
        return (f"gain {self.gain_e_per_dn:.4g} +- {self.gain_stderr_e_per_dn:.2g} e-/DN, read noise "
                f"{self.read_noise_e:.3g} +- {self.read_noise_stderr_e:.2g} e-{clamped} from {len(self.pairs)} "
                f"pairs of frames, {self.pixels_used} pixels (reduced chi^2 {self.reduced_chi_square:.2f})")

    def as_dict(self) -> dict:
        """The estimate as JSON-ready numbers (units in the keys), without the binned points."""
        return {
            "gain_e_per_dn": self.gain_e_per_dn, "gain_stderr_e_per_dn": self.gain_stderr_e_per_dn,
            "read_noise_e": self.read_noise_e, "read_noise_stderr_e": self.read_noise_stderr_e,
            "read_noise_clamped": self.read_noise_clamped, "read_variance_dn2": self.read_variance_dn2,
            "read_variance_stderr_dn2": self.read_variance_stderr_dn2,
            "reduced_chi_square": self.reduced_chi_square, "degrees_of_freedom": self.degrees_of_freedom,
            "pairs": [list(p) for p in self.pairs], "pixels_used": self.pixels_used,
            "offset_pixels": self.offset_pixels,
            "pixels_per_value": self.pixels_per_value,
            "site_gain_e_per_dn": {k: list(v) for k, v in self.site_gain_e_per_dn.items()},
        }


def estimate_gain(signal_dn, exposure_s, pose, clipped, *, valid=None, cfa_pattern: str | None = None,
                  pairs="all", exposure_ratio: str = "measured", pixels_per_value: int = 1,
                  site_gains: bool = True) -> PhotonTransfer:
    """Estimate the conversion gain g and the read noise sigma_r from frames of unchanged scenes.

    Args:
        signal_dn: (F, ny, nx) black-subtracted light frames S [DN] (the dark level removed, or a dark
            current proportional to t left in: it cancels like light).
        exposure_s: (F,) exposure times t [s], > 0.
        pose: (F,) integer pose of each frame: frames of one pose see the same scene.
        clipped: (F, ny, nx) bool, values at or near the white level. Each frame's clipping level is
            the least signal among its clipped values (per 2 x 2 CFA site).
        valid: optional (ny, nx) bool, the pixels allowed (e.g. not hot); default all.
        cfa_pattern: the 2 x 2 CFA pattern ("RGGB", ...), only to name the sites in
            ``site_gain_e_per_dn``.
        pairs: "all" (every pair of frames of a pose, t_b >= t_a), "consecutive" (each frame with the
            next longer one of its pose), "disjoint" (consecutive pairs without a shared frame: 1-2,
            4-8), or explicit pairs ((a, b), ...) of frame indices of one pose with t_b >= t_a.
        exposure_ratio: "measured" (r from the pair's sums over the pixels used) or "nominal"
            (t_b / t_a).
        pixels_per_value: raw pixels summed into each value (a binned capture's b^2): the intercept
            is pixels_per_value (sigma_r^2 / g^2 + 1/12), the slope stays 1 / g.
        site_gains: also fit each 2 x 2 CFA site alone (``site_gain_e_per_dn``).

    Returns:
        A :class:`PhotonTransfer`.

    Raises:
        PhotonTransferError: malformed arguments; no pose with two frames; too few unclipped pixels;
            a signal range too small to separate the slope from the intercept.
    """
    signal, t, pose, clipped, valid = _checked(signal_dn, exposure_s, pose, clipped, valid)
    if isinstance(pixels_per_value, bool) or not isinstance(pixels_per_value, (int, np.integer)) or pixels_per_value < 1:
        raise PhotonTransferError(f"pixels_per_value must be a whole number >= 1, got {pixels_per_value!r}")
    if exposure_ratio not in EXPOSURE_RATIO_CHOICES:
        raise PhotonTransferError(f"exposure_ratio must be one of {', '.join(EXPOSURE_RATIO_CHOICES)}, "
                                  f"got {exposure_ratio!r}")
    chosen = _pairs(pairs, t, pose)
    levels = _clip_levels(signal, clipped)
    fit = _fit(signal, t, pose, clipped, valid, chosen, levels, exposure_ratio == "measured")
    sites = {}
    if site_gains:
        names = _site_names(cfa_pattern)
        for (row, column), name in zip(SITE_NAMES, names):
            site = np.zeros_like(valid)
            site[row::2, column::2] = True
            try:
                part = _fit(signal, t, pose, clipped, valid & site, chosen, levels, exposure_ratio == "measured")
                sites[name] = (float(part.gain), float(part.gain_stderr))
            except PhotonTransferError:
                sites[name] = (math.nan, math.nan)
    return _result(fit, int(pixels_per_value), sites)


def estimate_from_capture(capture, *, use_hot_mask: bool = True, **options) -> PhotonTransfer:
    """:func:`estimate_gain` on a loaded :class:`fit.capture_file.Capture`.

    Its signal (black- and dark-subtracted), exposures, poses and clipped masks, the CFA pattern of
    capture.json, and its pixels per value (binned captures). The capture's gain and read noise
    are not used, except that with ``use_hot_mask`` its hot-pixel mask (found with them by the
    loader) restricts the pixels; the estimate is robust to hot pixels without it.

    Args:
        capture: the capture.
        use_hot_mask: leave out the capture's hot pixels.
        **options: passed on to :func:`estimate_gain` (pairs, exposure_ratio, site_gains).
    """
    valid = ~np.asarray(capture.hot, bool) if use_hot_mask else None
    pattern = capture.document.get("sensor", {}).get("cfa_pattern") if capture.binning == 1 else None
    return estimate_gain(capture.signal, capture.exposure_s, capture.pose, capture.clipped, valid=valid,
                         cfa_pattern=pattern, pixels_per_value=capture.pixels_per_value, **options)


# --- internals ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class _Fit:
    theta: np.ndarray  # (slope [DN/e-], intercept [DN^2])
    covariance: np.ndarray
    chi_square: float
    dof: int
    points: tuple
    pixels_used: int
    offset_pixels: int

    @property
    def gain(self) -> float:
        return 1.0 / self.theta[0]

    @property
    def gain_stderr(self) -> float:
        return math.sqrt(self.covariance[0, 0]) / self.theta[0] ** 2


def _checked(signal_dn, exposure_s, pose, clipped, valid):
    signal = np.asarray(signal_dn, np.float64)
    if signal.ndim != 3:
        raise PhotonTransferError(f"signal_dn must be (frames, ny, nx) [DN], got shape {signal.shape}")
    frames, ny, nx = signal.shape
    t = np.asarray(exposure_s, np.float64)
    if t.shape != (frames,):
        raise PhotonTransferError(f"exposure_s must hold one time per frame ({frames}) [s], got shape {t.shape}")
    bad = np.flatnonzero(~(np.isfinite(t) & (t > 0.0)))
    if bad.size:
        raise PhotonTransferError(f"exposure_s[{bad[0]}] must be > 0 s, got {t[bad[0]]!r}")
    pose = np.asarray(pose)
    if pose.shape != (frames,) or not np.issubdtype(pose.dtype, np.integer):
        raise PhotonTransferError(f"pose must hold one integer per frame ({frames}), got {pose.dtype} of shape "
                                  f"{pose.shape}")
    clipped = np.asarray(clipped)
    if clipped.shape != signal.shape or clipped.dtype != bool:
        raise PhotonTransferError(f"clipped must be bool of the frames' shape {signal.shape}, got {clipped.dtype} "
                                  f"of shape {clipped.shape}")
    if valid is None:
        valid = np.ones((ny, nx), bool)
    valid = np.asarray(valid)
    if valid.shape != (ny, nx) or valid.dtype != bool:
        raise PhotonTransferError(f"valid must be bool of one frame's shape {(ny, nx)}, got {valid.dtype} of "
                                  f"shape {valid.shape}")
    return signal, t, pose, clipped, valid & np.all(np.isfinite(signal), axis=0)


def _pairs(pairs, t, pose) -> tuple:
    """The pairs (a, b) of frame indices, t_b >= t_a, of one pose each."""
    groups = {}
    for k in np.lexsort((np.arange(len(t)), t)):  # by exposure, ties by index
        groups.setdefault(int(pose[k]), []).append(int(k))
    if isinstance(pairs, str):
        if pairs not in PAIR_CHOICES:
            raise PhotonTransferError(f"pairs must be one of {', '.join(PAIR_CHOICES)} or a list of (a, b) frame "
                                      f"indices, got {pairs!r}")
        out = []
        for frames in groups.values():
            if pairs == "all":
                out += [(a, b) for i, a in enumerate(frames) for b in frames[i + 1:]]
            elif pairs == "consecutive":
                out += list(zip(frames[:-1], frames[1:]))
            else:
                out += list(zip(frames[0:-1:2], frames[1::2]))
        if not out:
            single = ", ".join(str(p) for p in sorted(groups))
            has = "has 1 frame" if len(groups) == 1 else "have 1 frame each"
            raise PhotonTransferError(f"photon transfer needs two frames of one pose (a bracket or a repeat); "
                                      f"pose{'s' if len(groups) > 1 else ''} {single} {has}")
        return tuple(sorted(out))
    try:
        out = [(int(a), int(b)) for a, b in pairs]
    except (TypeError, ValueError):
        raise PhotonTransferError(f"pairs must be a list of (a, b) frame indices, got {pairs!r}") from None
    if not out:
        raise PhotonTransferError("pairs is empty: photon transfer needs at least one pair of frames of one pose")
    for a, b in out:
        for k in (a, b):
            if not 0 <= k < len(t):
                raise PhotonTransferError(f"pairs: frame {k} is not a frame (0 to {len(t) - 1})")
        if a == b:
            raise PhotonTransferError(f"pairs: ({a}, {b}) pairs a frame with itself")
        if pose[a] != pose[b]:
            raise PhotonTransferError(f"pairs: frames {a} and {b} are of poses {pose[a]} and {pose[b]}; a pair "
                                      f"must see one scene")
        if t[b] < t[a]:
            raise PhotonTransferError(f"pairs: ({a}, {b}) must have t_b >= t_a, got {t[a]:g} s and {t[b]:g} s "
                                      f"(give ({b}, {a}))")
    if len(set(out)) != len(out):
        raise PhotonTransferError("pairs: each pair at most once")
    return tuple(out)


def _clip_levels(signal, clipped) -> np.ndarray:
    """(F, ny, nx): each frame's clipping level [DN] per 2 x 2 site, the least signal of its clipped
    values (inf where a site has none in the frame)."""
    levels = np.full(signal.shape, np.inf)
    for row, column in SITE_NAMES:
        s, c = signal[:, row::2, column::2], clipped[:, row::2, column::2]
        least = np.where(c, s, np.inf).min(axis=(1, 2), initial=np.inf)
        levels[:, row::2, column::2] = least[:, None, None]
    return levels


def _site_names(cfa_pattern) -> tuple:
    if cfa_pattern is None:
        return tuple(f"site{row}{column}" for row, column in SITE_NAMES)
    if not (isinstance(cfa_pattern, str) and len(cfa_pattern) == 4):
        raise PhotonTransferError(f"cfa_pattern must name the 2 x 2 cell row by row (e.g. \"RGGB\"), "
                                  f"got {cfa_pattern!r}")
    names, seen = [], {}
    for letter in cfa_pattern:
        seen[letter] = seen.get(letter, 0) + 1
        names.append(letter)
    counts = {letter: 0 for letter in seen}
    for k, letter in enumerate(names):
        if seen[letter] > 1:
            counts[letter] += 1
            names[k] = f"{letter}{counts[letter]}"
    return tuple(names)


def _truncation_factor(k: float) -> float:
    """Variance of a standard normal restricted to |z| < k [1]: 1 - 2 k phi(k) / (2 Phi(k) - 1)."""
    density = math.exp(-0.5 * k * k) / math.sqrt(2.0 * math.pi)
    inside = math.erf(k / math.sqrt(2.0))
    return 1.0 - 2.0 * k * density / inside


TRUNCATION = _truncation_factor(CLIP_SIGMA)  # [1]: 0.99893 at 4 sigma


def _clipped_bin(d, scale):
    """(kept mask, variance [DN^2]) of one bin's differences: iterative CLIP_SIGMA clipping about the
    mean, started from the median, the variance divided by the Gaussian truncation factor (the
    clipping removes a normal population's tails beyond CLIP_SIGMA); NaN with fewer than 2 kept.

    Args:
        d: the bin's differences [DN].
        scale: each one's standard deviation [DN] from the line at its own level. A bin that
            straddles two levels of the scene (the edge of a uniform region) holds pixels of
            different variances: one spread, set by the majority, would clip the noisier ones'
            tails and bias the bin low; the line's per-pixel scale does not.
    """
    centre = np.median(d)
    keep = np.ones(d.shape, bool)
    for iteration in range(CLIP_ITERATIONS):
        new = np.abs(d - centre) < CLIP_SIGMA * scale
        if new.sum() < 2:
            return new, math.nan
        if iteration > 0 and np.array_equal(new, keep):
            break
        keep = new
        centre = d[keep].mean()
    return keep, d[keep].var(ddof=1) / TRUNCATION


def _fit(signal, t, pose, clipped, valid, pairs, levels, measure_ratio) -> _Fit:
    frames, ny, nx = signal.shape
    flat_signal = signal.reshape(frames, -1)
    flat_clipped = clipped.reshape(frames, -1)
    flat_levels = levels.reshape(frames, -1)
    flat_valid = valid.reshape(-1)
    pose = np.unique(pose, return_inverse=True)[1].reshape(-1)  # 0, 1, ...: rows of the offsets
    nominal = {pair: t[pair[1]] / t[pair[0]] for pair in pairs}
    measured = {pair: _median_ratio(flat_signal, flat_clipped, flat_valid, pair, nominal[pair]) for pair in pairs}
    ratios = measured if measure_ratio else nominal
    theta = _start_line(flat_signal, flat_clipped, flat_valid, flat_levels, pairs, ratios)
    for _ in range(PASSES):
        offsets = _offsets(flat_signal, flat_clipped, flat_valid, t, pose, pairs, measured, theta)
        binned, measured = [], dict(measured)
        for pair in pairs:
            a, b = pair
            r = ratios[pair]
            s_a, s_b = flat_signal[a], flat_signal[b]
            own, own_variance = _own_estimate(s_a, s_b, r, theta)
            others = [f for f in np.flatnonzero(pose == pose[a]) if f != a and f != b]
            selector, selector_variance = _other_frames_estimate(flat_signal, flat_clipped, t, a, others, theta)
            usable = flat_valid & ~flat_clipped[a] & ~flat_clipped[b] & ~offsets[pose[a]]
            alone = usable & ~np.isfinite(selector)
            if alone.any():  # no unclipped other frame: the same-channel neighbours' median instead
                near, near_variance = _neighbour_estimate(own, own_variance, ~usable, (ny, nx))
                selector = np.where(alone, near, selector)
                selector_variance = np.where(alone, near_variance, selector_variance)
                usable &= np.isfinite(selector)
                usable &= ~(alone & _unlike_neighbours(own, selector, alone & usable))
            usable &= selector < flat_levels[a] - _margin(flat_levels[a], 1.0, selector_variance, theta)
            usable &= r * selector < flat_levels[b] - _margin(flat_levels[b], r, selector_variance, theta)
            index = np.flatnonzero(usable)
            if index.size < MIN_PIXELS_PER_BIN:
                continue
            bins = _bin_pair(index, s_b - r * s_a, selector, own, _difference_scale(own, r, theta))
            if not bins:
                continue
            kept = np.concatenate([k for k, *_ in bins])
            if s_a[kept].sum() > 0.0:  # the ratio of the sums: unbiased, unlike a ratio of noisy values
                measured[pair] = float(s_b[kept].sum() / s_a[kept].sum())
            binned.append((pair, r, bins, index.size))
        if measure_ratio:
            ratios = measured
        theta, covariance, chi_square, dof, points, used = _line(binned, t, ny * nx)
    return _Fit(theta, covariance, chi_square, dof, points, used, int(np.count_nonzero(offsets.any(axis=0))))


def _median_ratio(flat_signal, flat_clipped, flat_valid, pair, nominal) -> float:
    """A first, robust exposure ratio r of a pair [1]: the median of S_b / S_a over its unclipped
    pixels brighter than the median S_a (hot pixels and a few outliers do not move it; the noise
    biases it by about var(S_a) / S_a^2, 1e-3, which the ratio of the sums then removes); the
    nominal one where too few pixels have signal."""
    a, b = pair
    s_a, s_b = flat_signal[a], flat_signal[b]
    use = flat_valid & ~flat_clipped[a] & ~flat_clipped[b]
    if np.count_nonzero(use) < MIN_PIXELS_PER_BIN:
        return nominal
    bright = use & (s_a > max(np.median(s_a[use]), 0.0))
    if np.count_nonzero(bright) < MIN_PIXELS_PER_BIN:
        return nominal
    return float(np.median(s_b[bright] / s_a[bright]))


def _start_line(flat_signal, flat_clipped, flat_valid, flat_levels, pairs, ratios):
    """A first line (slope [DN/e-], intercept [DN^2]) for the margins, the estimates' weights and
    the clipping scales of the passes: each pair's pixels binned by (S_a + S_b) / (1 + r), well
    below the clipping levels (FIRST_PASS_CLIP_MARGIN), each bin's variance of d from its MAD
    (robust to a minority of outliers), and a line fitted with Tukey's biweight (bins dominated by
    hot pixels, where no normal pixel has their level, are rejected whole).

    Raises:
        PhotonTransferError: too few bins, or no positive slope.
    """
    rows, y, n, noiseless = [], [], [], 0
    for pair in pairs:
        a, b = pair
        r = ratios[pair]
        s_a, s_b = flat_signal[a], flat_signal[b]
        plain, _ = _own_estimate(s_a, s_b, r, None)
        usable = flat_valid & ~flat_clipped[a] & ~flat_clipped[b]
        usable &= plain < (1.0 - FIRST_PASS_CLIP_MARGIN) * flat_levels[a]
        usable &= r * plain < (1.0 - FIRST_PASS_CLIP_MARGIN) * flat_levels[b]
        index = np.flatnonzero(usable)
        if index.size < MIN_PIXELS_PER_BIN:
            continue
        d = s_b - r * s_a
        order = index[np.argsort(plain[index], kind="stable")]
        for members in np.array_split(order, min(MAX_BINS_PER_PAIR, max(1, order.size // PIXELS_PER_BIN))):
            values = d[members]
            spread = MAD_TO_SIGMA * np.median(np.abs(values - np.median(values))) or np.std(values)
            if members.size < MIN_PIXELS_PER_BIN:
                continue
            if not spread > 0.0:
                noiseless += 1
                continue
            rows.append(((r + r * r) * np.median(plain[members]), 1.0 + r * r))
            y.append(spread**2)
            n.append(members.size)
    if noiseless and not y:
        raise PhotonTransferError(f"{noiseless} bins have no temporal noise (a variance of 0 DN^2): are the "
                                  f"frames noise-free or copies of each other?")
    if len(y) < MIN_BINS:
        raise PhotonTransferError(f"too few unclipped pixels for photon transfer: {len(y)} bins of "
                                  f">= {MIN_PIXELS_PER_BIN} pixels with temporal noise in {len(pairs)} pairs "
                                  f"of frames (need {MIN_BINS}); use shorter exposures or more of the frame")
    X, y, n = np.array(rows), np.array(y), np.array(n, np.float64)
    w = 1.0 / y**2  # from the data at first: a bin of hot pixels (a huge variance) weighs little
    theta = None
    for _ in range(START_ITERATIONS):
        normal = X.T @ (w[:, None] * X)
        if not np.all(np.isfinite(normal)) or abs(np.linalg.det(normal)) <= 0.0:
            break
        theta = np.linalg.solve(normal, X.T @ (w * y))
        predicted = np.maximum(X @ theta, 0.1 * y.min())
        sigma = predicted * np.sqrt(2.0 / (MAD_VARIANCE_EFFICIENCY * (n - 1.0)))
        u = (y - predicted) / (TUKEY_C * sigma)
        w = np.where(np.abs(u) < 1.0, (1.0 - u**2) ** 2, 0.0) / sigma**2
    if theta is None or not theta[0] > 0.0:
        raise _not_separable(X)
    return theta


def _difference_scale(own, r, theta):
    """The standard deviation of d = S_b - r S_a [DN] from the line at each pixel's own estimate of mu_a."""
    return np.sqrt(_variance(theta, r * own) + r * r * _variance(theta, own))


def _offsets(flat_signal, flat_clipped, flat_valid, t, pose, pairs, ratios, theta):
    """(poses, pixels) bool: the pixels that a pair of their pose with r != 1 (``ratios``: measured
    ones, so that d has mean 0) puts more than OFFSET_SIGMA standard deviations of the line
    ``theta`` from the median d: an offset that does not scale with t (a fixed-offset hot pixel adds
    o (1 - r) to d, tens of sigma for the offsets of real hot pixels). Left out of every pair of the
    pose, repeats included: there the offset cancels in d but not in the pixel's mean. Found afresh
    in every pass among all unclipped pixels; a normal pixel is not 8 sigma off, so the selection
    on d's own noise is nil. The scale is the line's, not the spread of the pixels at the same level:
    where no normal pixel has the level of a hot pixel's mean, hot pixels are all there is."""
    out = np.zeros((int(pose.max()) + 1, flat_signal.shape[1]), bool)
    for a, b in pairs:
        if abs(t[b] / t[a] - 1.0) <= EQUAL_EXPOSURE_RTOL:
            continue
        r = ratios[(a, b)]
        s_a, s_b = flat_signal[a], flat_signal[b]
        candidates = flat_valid & ~flat_clipped[a] & ~flat_clipped[b]
        if not candidates.any():
            continue
        d = s_b - r * s_a
        own, _ = _own_estimate(s_a, s_b, r, theta)
        centre = np.median(d[candidates])  # a black-level error o adds o (1 - r) to every d
        out[pose[a]] |= candidates & (np.abs(d - centre) > OFFSET_SIGMA * _difference_scale(own, r, theta))
    return out


def _neighbour_estimate(own, own_variance, excluded, shape):
    """Each pixel's estimate of mu_a [DN] from its same-channel neighbours (the median of the pair's
    own estimates of the 8 at distance 2 px, :func:`fit.dark.neighbours`, leaving out the
    ``excluded``; NaN where fewer than MIN_NEIGHBOURS remain) and its variance [DN^2] (the median's,
    pi / (2 n) of one value's). Independent of the pixel's own noise, but not of its scene:
    :func:`_unlike_neighbours` leaves out the pixels it misplaces (at edges)."""
    stack = dark_signal.neighbours(own.reshape(shape), excluded.reshape(shape))
    stack = np.where(np.isinf(stack), np.nan, stack)  # an excluded neighbour does not count
    median = np.nanmedian(np.where(np.all(np.isnan(stack), axis=0), 0.0, stack), axis=0)
    count = (~np.isnan(stack)).sum(axis=0)
    median = np.where(count >= MIN_NEIGHBOURS, median, np.nan).reshape(-1)
    variance = np.pi / (2.0 * np.maximum(count, 1)).reshape(-1) * own_variance
    return median, variance


def _unlike_neighbours(own, near, among) -> np.ndarray:
    """Pixels (of ``among``) whose own estimate differs from their neighbours' by more than
    NEIGHBOUR_CUT robust standard deviations of that difference (the MAD, in equal-count groups
    along ``near``): pixels at an edge of the scene, or hot, that the neighbours' level misplaces.
    The cut is on the pixel's own estimate, whose noise is uncorrelated with that of d."""
    out = np.zeros(own.shape, bool)
    index = np.flatnonzero(among)
    if index.size == 0:
        return out
    order = index[np.argsort(near[index], kind="stable")]
    for members in np.array_split(order, max(1, order.size // PIXELS_PER_BIN)):
        difference = own[members] - near[members]
        centre = np.median(difference)
        spread = MAD_TO_SIGMA * np.median(np.abs(difference - centre))
        out[members] = np.abs(difference - centre) > NEIGHBOUR_CUT * spread
    return out


def _variance(theta, level):
    """The line's variance of one value [DN^2] at mean ``level`` [DN] (negative levels as 0)."""
    return theta[0] * np.maximum(level, 0.0) + max(theta[1], 0.0)


def _other_frames_estimate(flat_signal, flat_clipped, t, a, others, theta):
    """Each pixel's estimate of mu_a [DN] from the pose's other frames, t_a sum S_f / sum t_f over
    those unclipped at the pixel (NaN where none is), and its variance [DN^2] from the line. Its
    noise is independent of the pair's: binning by it selects pixels without regard to d, so each
    bin's variance of d is the mean of its pixels' variances, and the mean of an unbiased estimate
    of mu_a over the bin is their mean mu_a, exactly (the line is linear in mu_a)."""
    size = flat_signal.shape[1]
    if not others:
        return np.full(size, np.nan), np.full(size, np.nan)
    use = ~flat_clipped[others]
    exposure = np.where(use, t[others][:, None], 0.0)
    total = exposure.sum(axis=0)
    summed = np.where(use, flat_signal[others], 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        estimate = np.where(total > 0.0, t[a] * summed / total, np.nan)
        level = np.maximum(np.nan_to_num(estimate), 0.0)
        variance = (theta[0] * level * total / t[a] + max(theta[1], 0.0) * use.sum(axis=0)) * (t[a] / total) ** 2
    return estimate, np.where(total > 0.0, variance, np.nan)


def _own_estimate(s_a, s_b, r, theta):
    """Each pixel's estimate of mu_a [DN] from the pair itself, with noise uncorrelated with that of
    d = S_b - r S_a, and its variance [DN^2] (NaN before a line is fitted):
    (S_a + lambda S_b) / (1 + lambda r) with lambda = r var_a / var_b (Cov(d, S_a + lambda S_b) =
    lambda var_b - r var_a = 0), the variances from the line ``theta`` at the plain estimate
    (S_a + S_b) / (1 + r). Shot noise alone gives lambda = 1 (the pair's sum, the sufficient
    statistic of Poisson counts: given N = S_a + S_b electrons, var(d | N) = r N / g^2 exactly),
    read noise alone lambda = r. It gives each bin's mean mu_a, the level at which the line's scale
    of d is taken, and the neighbours' estimate. It is not the bins' selector: where many pixels
    share one level (a uniform region, the black of an occluder) bins by it would split that level
    by its noise, and with the plain sum and pure read noise each bin's variance of d is then too
    low by up to (1 - r)^2 / (2 (1 + r^2)) of it; with lambda the read noise's share is
    uncorrelated, but each bin's mean is not the mean mu_a of its pixels (they were chosen by their
    noise), a bias of the intercept (:func:`_other_frames_estimate`, :func:`_neighbour_estimate`
    are independent)."""
    plain = (s_a + s_b) / (1.0 + r)
    if theta is None:
        return plain, np.full(plain.shape, np.nan)
    var_a, var_b = _variance(theta, plain), _variance(theta, r * plain)
    lam = np.where(var_b > 0.0, r * var_a / np.where(var_b > 0.0, var_b, 1.0), 1.0)
    return (s_a + lam * s_b) / (1.0 + lam * r), (var_a + lam**2 * var_b) / (1.0 + lam * r) ** 2


def _margin(level, r, selector_variance, theta):
    """How far below the clipping level ``level`` [DN] of a frame of exposure r t_a a pixel's
    estimated mean r mu_a must stay [DN]: CLIP_MARGIN_SIGMA times the frame's noise at that level
    and the estimate's own."""
    finite = np.where(np.isfinite(level), level, 0.0)
    return CLIP_MARGIN_SIGMA * (np.sqrt(_variance(theta, finite)) + r * np.sqrt(np.nan_to_num(selector_variance)))


def _bin_pair(index, d, selector, mean_a, scale):
    """Equal-count bins of the pair's usable pixels along ``selector`` (an estimate of mu_a whose
    noise is independent of that of d), each sigma-clipped (:func:`_clipped_bin`, ``scale`` the
    standard deviation of each d [DN] from the line): per bin (kept pixel indices, their squared
    residuals about the bin's mean of d less their variances from the line, centred over the bin
    [DN^2] (for the covariance), variance of d [DN^2], mean of the pair's own estimate ``mean_a``
    [DN], the number of pixels the clipping rejected)."""
    order = index[np.argsort(selector[index], kind="stable")]
    count = min(MAX_BINS_PER_PAIR, max(1, order.size // PIXELS_PER_BIN))
    out = []
    for members in np.array_split(order, count):
        keep, variance = _clipped_bin(d[members], scale[members])
        if not np.isfinite(variance) or keep.sum() < MIN_PIXELS_PER_BIN:
            continue
        kept = members[keep]
        residual = d[kept] - d[kept].mean()
        # each pixel's share of the bin's variance about its own expected value (the line at its level):
        # a bin's pixels have different variances (a range of signal), which are no noise of the bin
        excess = residual**2 / TRUNCATION - scale[kept] ** 2
        out.append((kept, excess - excess.mean(), variance, float(mean_a[kept].mean()), int((~keep).sum())))
    return out


def _line(binned, t, pixels):
    """Weighted least squares of the bins' variances on ((r + r^2) mu_a, 1 + r^2), reweighted from
    the fitted line; the covariance summed over pixels (pairs that share a frame are correlated)."""
    rows, y, n, owners = [], [], [], []
    for pair, r, bins, _ in binned:
        for kept, excess, variance, mean, *_ in bins:
            rows.append(((r + r * r) * mean, 1.0 + r * r))
            y.append(variance)
            n.append(kept.size)
            owners.append((kept, excess))
    if len(y) < MIN_BINS:
        total = sum(size for *_, size in binned)
        raise PhotonTransferError(f"too few unclipped pixels for photon transfer: {total} pixel pairs usable in "
                                  f"{len(binned)} pairs of frames, {len(y)} bins of >= {MIN_PIXELS_PER_BIN} pixels "
                                  f"(need {MIN_BINS}); use shorter exposures or more of the frame")
    X, y, n = np.array(rows), np.array(y), np.array(n, np.float64)
    if not np.all(y > 0.0):
        raise PhotonTransferError(f"{np.count_nonzero(~(y > 0.0))} of {len(y)} bins have no temporal noise (a "
                                  f"variance of 0 DN^2): are the frames noise-free or copies of each other?")
    predicted = y.copy()
    for _ in range(WEIGHT_ITERATIONS):
        w = (n - 1.0) / (2.0 * predicted**2)  # 1 / var of a normal sample's variance
        normal = X.T @ (w[:, None] * X)
        try:
            inverse = np.linalg.inv(normal)
        except np.linalg.LinAlgError:
            inverse = None
        if inverse is None or not np.all(np.isfinite(inverse)):
            raise _not_separable(X)
        theta = inverse @ (X.T @ (w * y))
        fitted = X @ theta
        if not np.all(fitted > 0.0):
            break
        predicted = fitted
    A = inverse @ (X.T * w)  # (2, K): theta = A y
    influence = np.zeros((pixels, 2))
    used = np.zeros(pixels, bool)
    for k, (kept, excess) in enumerate(owners):
        influence[kept] += np.outer(excess / (n[k] - 1.0), A[:, k])  # a bin holds a pixel once
        used[kept] = True
    covariance = influence.T @ influence
    chi_square = float(np.sum(w * (y - X @ theta) ** 2))
    dof = len(y) - 2
    if not theta[0] > 0.0 or math.sqrt(covariance[0, 0]) > MAX_RELATIVE_STDERR * theta[0]:
        raise _not_separable(X, theta, covariance)
    points, k = [], 0
    for pair, r, bins, _ in binned:
        m = len(bins)
        points.append(PairPoints(frames=pair, exposure_ratio=r, nominal_ratio=float(t[pair[1]] / t[pair[0]]),
                                 mean_dn=np.array([b[3] for b in bins]), variance_dn2=y[k:k + m].copy(),
                                 weight=w[k:k + m].copy(), count=n[k:k + m].astype(int),
                                 rejected=int(sum(b[4] for b in bins))))
        k += m
    return theta, covariance, chi_square, dof, tuple(points), int(np.count_nonzero(used))


def _not_separable(X, theta=None, covariance=None) -> PhotonTransferError:
    low, high = X[:, 0].min(), X[:, 0].max()
    found = ""
    if theta is not None and covariance is not None:
        slope, stderr = theta[0], math.sqrt(max(covariance[0, 0], 0.0))
        found = f"; slope {slope:.3g} +- {stderr:.2g} DN/e-"
    return PhotonTransferError(f"signal range too small to separate the shot-noise slope from the read-noise "
                               f"intercept: (r + r^2) mu_a spans {low:.4g} to {high:.4g} DN over the bins{found}; "
                               f"use a scene with darker and brighter parts, or exposures further apart")


def _result(fit: _Fit, pixels_per_value: int, sites: dict) -> PhotonTransfer:
    slope, intercept = fit.theta
    covariance = fit.covariance
    gain = 1.0 / slope
    gain_stderr = math.sqrt(covariance[0, 0]) / slope**2
    per_pixel = intercept / pixels_per_value - QUANTISATION_VARIANCE  # (sigma_r / g)^2 [DN^2]
    intercept_stderr = math.sqrt(covariance[1, 1])
    clamped = not per_pixel > 0.0
    if clamped:
        read, read_stderr = 0.0, gain * math.sqrt(intercept_stderr / pixels_per_value)
    else:
        read = gain * math.sqrt(per_pixel)
        # sigma_r = sqrt(intercept / b - q) / slope: the gradient in (slope, intercept)
        gradient = np.array([-read / slope, gain / (2.0 * pixels_per_value * math.sqrt(per_pixel))])
        read_stderr = math.sqrt(max(float(gradient @ covariance @ gradient), 0.0))
    return PhotonTransfer(
        gain_e_per_dn=float(gain), gain_stderr_e_per_dn=float(gain_stderr), read_noise_e=float(read),
        read_noise_stderr_e=float(read_stderr), read_noise_clamped=clamped, read_variance_dn2=float(intercept),
        read_variance_stderr_dn2=float(intercept_stderr), covariance=covariance,
        reduced_chi_square=fit.chi_square / fit.dof if fit.dof > 0 else math.nan, degrees_of_freedom=fit.dof,
        pairs=tuple(p.frames for p in fit.points), points=fit.points, pixels_used=fit.pixels_used,
        offset_pixels=fit.offset_pixels,
        pixels_per_value=pixels_per_value, site_gain_e_per_dn=sites)


__all__ = ["PairPoints", "PhotonTransfer", "PhotonTransferError", "estimate_from_capture", "estimate_gain"]
