"""Dark signal and hot pixels: dark frames fitted per pixel, and hot pixels found without them.

A pixel's dark signal is d(t) = d_0 + mu_I t [DN] (EMVA 1288: an offset and
a dark current that grows with the exposure time t). Real hot pixels are
mostly dark current (a large mu_I): their excess grows with t like light
does, so a test for a constant intercept alone misses them. Three tests,
each on black-subtracted values [DN]:

- :func:`fit_dark_frames` / :func:`dark_frame_hot`: with dark frames (lens
  capped, same exposures), d(t) per pixel by least squares, and a pixel is
  hot where d(t) at a light frame's exposure is above the population's
  median by more than ``DARK_HOT_K`` robust sigmas (from the MAD).
- :func:`neighbour_hot`: without dark frames, each pixel against the median
  of its 8 same-channel neighbours (distance 2 px in a Bayer mosaic), frame
  by frame; its excess over the bracket must be significant, follow
  c + r t with c, r >= 0, and agree with that in every frame.
- :func:`intercept_hot`: a constant dark offset, from each pixel's own
  signal against t.

References:
    EMVA Standard 1288, release 4.0 (2021): dark signal, dark current, DSNU.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from fit.model import noise_sigma

MAD_TO_SIGMA = 1.4826  # [1]: sigma of a normal distribution per median absolute deviation
DARK_SPREAD_FLOOR = 0.1  # DN: the least robust spread used (a noiseless population has a MAD of 0)
DARK_HOT_K = 5.0  # [1]: robust sigmas above the population's median dark signal that mark a hot pixel
DARK_EXTRAPOLATION = 2.0  # [1]: a dark line fitted over >= 2 exposures applies up to this x the longest one
EXPOSURE_RTOL = 1e-4  # [1]: a light and a dark exposure this close are the same exposure
HOT_PIXEL_Z = 8.0  # [1]: the intercept test's threshold, in standard errors of the intercept
NEIGHBOUR_Z = 8.0  # [1]: sqrt of the chi^2 improvement of the excess model c + r t that marks a hot pixel
CONSISTENCY_Z = 5.0  # [1]: every frame's excess must agree with the model within this many sigma ...
CONSISTENCY_RTOL = 0.1  # [1]: ... plus this fraction of the modelled excess (PRNU, dark-current non-linearity)
PEAK_Z = 3.0  # [1]: the margin, in sigma, by which a hot pixel stands above its neighbours (see below)
MAX_BRIGHT_NEIGHBOURS = 2  # neighbours a hot pixel may fail to exceed by PEAK_Z (a 90-degree corner has 3)
MIN_NEIGHBOURS = 3  # same-channel neighbours in the frame a value needs to take part (a frame corner has 3)
MIN_FRAMES = 2  # frames a pixel needs: one frame cannot tell a hot pixel from a cosmic ray
MIN_LINE_FRAMES = 3  # frames the intercept test needs: a line through two frames fits a one-frame spike too
LONE_CLIPPED_NEIGHBOURS = 2  # a clipped pixel with at most this many clipped neighbours is clipped alone
# Same-channel neighbours in a Bayer mosaic: distance 2 px along the rows, columns and diagonals;
# entries k and 7 - k are opposite (the 4 lines through the pixel).
NEIGHBOUR_OFFSETS = ((-2, -2), (-2, 0), (-2, 2), (0, -2), (0, 2), (2, -2), (2, 0), (2, 2))
# Variance of the median of the 8 neighbours per sigma^2 of one: pi / (2 n), the large-n value.
MEDIAN_VARIANCE = math.pi / (2 * len(NEIGHBOUR_OFFSETS))


@dataclasses.dataclass(frozen=True)
class DarkSignal:
    """The dark signal of every pixel, fitted to dark frames.

    Attributes:
        offset_dn: (ny, nx) [DN] above the black level: d_0, the intercept of
            the line, with two or more distinct dark exposures; with one, the
            mean total dark signal at that exposure (it then applies only to
            light frames of that exposure).
        rate_dn_per_s: (ny, nx) [DN/s], mu_I / g, the slope of the line; None
            with one distinct dark exposure.
        exposure_s: the distinct dark exposures [s], ascending.
        saturated: (ny, nx) bool, clipped in at least one dark frame.
    """

    offset_dn: np.ndarray
    rate_dn_per_s: np.ndarray | None
    exposure_s: tuple
    saturated: np.ndarray

    def covers(self, exposure_s: float) -> bool:
        """Whether the dark signal at ``exposure_s`` [s] is known: it equals a dark exposure
        (within EXPOSURE_RTOL), or a line was fitted and ``exposure_s`` is at most
        DARK_EXTRAPOLATION times the longest dark exposure."""
        if any(math.isclose(exposure_s, t, rel_tol=EXPOSURE_RTOL) for t in self.exposure_s):
            return True
        return self.rate_dn_per_s is not None and exposure_s <= DARK_EXTRAPOLATION * max(self.exposure_s)

    def at(self, exposure_s: float) -> np.ndarray:
        """(ny, nx) dark signal d(t) [DN] at ``exposure_s`` [s] (see :meth:`covers`).

        Raises:
            ValueError: the exposure is not covered.
        """
        if not self.covers(exposure_s):
            raise ValueError(f"the dark frames do not cover an exposure of {exposure_s:g} s")
        if self.rate_dn_per_s is None:
            return self.offset_dn
        return self.offset_dn + self.rate_dn_per_s * exposure_s


def fit_dark_frames(signal, exposure_s, clipped) -> DarkSignal:
    """Fit d(t) = d_0 + r t per pixel by ordinary least squares over the dark frames.

    Every dark frame has about the same variance (read noise; the dark
    current's shot noise is small), so the frames are weighted equally.
    With one distinct exposure only the mean at that exposure is known.

    Args:
        signal: (D, ny, nx) dark frames minus the black level [DN].
        exposure_s: (D,) their exposure times t [s].
        clipped: (D, ny, nx) bool, at or near the white level.
    """
    signal = np.asarray(signal, np.float64)
    t = np.asarray(exposure_s, np.float64)
    distinct = _distinct(t)
    saturated = np.asarray(clipped).any(axis=0)
    if len(distinct) == 1:
        return DarkSignal(signal.mean(axis=0), None, distinct, saturated)
    dt = t - t.mean()
    rate = np.tensordot(dt, signal, axes=1) / np.sum(dt**2)
    offset = signal.mean(axis=0) - rate * t.mean()
    return DarkSignal(offset, rate, distinct, saturated)


def dark_frame_hot(dark: DarkSignal, light_exposure_s, cfa_shape=(2, 2)):
    """Hot pixels from the dark frames, and the population's dark level at each light exposure.

    At each distinct light exposure t, per CFA site (the pixels at one
    position of the 2 x 2 cell, so that per-channel black-level errors do not
    widen the population), the level is the median of d(t) over the site's
    pixels and the spread s = MAD_TO_SIGMA x the median absolute deviation
    (the read noise of the dark estimate plus the DSNU; at least
    DARK_SPREAD_FLOOR). A pixel is hot where d(t) > level + DARK_HOT_K s at
    any light exposure, or where it is clipped in a dark frame.

    Args:
        dark: the fitted dark signal (it must cover every light exposure).
        light_exposure_s: the light frames' exposure times [s].
        cfa_shape: the CFA cell (rows, columns).

    Returns:
        (hot (ny, nx) bool, level: {exposure: (ny, nx) population level [DN]}).
    """
    hot = dark.saturated.copy()
    levels = {}
    cy, cx = cfa_shape
    for t in _distinct(np.asarray(light_exposure_s, np.float64)):
        values = dark.at(t)
        level = np.empty_like(values)
        for i in range(cy):
            for j in range(cx):
                site = values[i::cy, j::cx]
                median = np.median(site)
                spread = max(MAD_TO_SIGMA * np.median(np.abs(site - median)), DARK_SPREAD_FLOOR)
                hot[i::cy, j::cx] |= site > median + DARK_HOT_K * spread
                level[i::cy, j::cx] = median
        levels[t] = level
    return hot, levels


def level_for(levels: dict, exposure_s: float) -> np.ndarray:
    """The population dark level [DN] of ``levels`` (from :func:`dark_frame_hot`) at ``exposure_s``."""
    for t, level in levels.items():
        if math.isclose(t, exposure_s, rel_tol=EXPOSURE_RTOL):
            return level
    raise KeyError(exposure_s)


def neighbours(values, clipped) -> np.ndarray:
    """(8, ny, nx): each pixel's same-channel neighbours (NEIGHBOUR_OFFSETS) [DN]; a clipped one is
    inf (it is at least the white level, brighter than any value), one outside the frame NaN."""
    ny, nx = values.shape
    padded = np.full((ny + 4, nx + 4), np.nan)
    padded[2:-2, 2:-2] = np.where(clipped, np.inf, values)
    return np.stack([padded[2 + dy:2 + dy + ny, 2 + dx:2 + dx + nx] for dy, dx in NEIGHBOUR_OFFSETS])


def neighbour_median(stack):
    """(median, count): the median of each pixel's neighbours in the frame (a stack from
    :func:`neighbours`; inf where the middle ones are clipped, NaN where there are none) and how
    many lie in the frame."""
    ordered = np.sort(stack, axis=0)  # ascending, then the clipped (inf), then the outside (NaN)
    count = (~np.isnan(ordered)).sum(axis=0)
    pick = lambda index: np.take_along_axis(ordered, np.maximum(index, 0)[None], axis=0)[0]  # noqa: E731
    low, high = pick((count - 1) // 2), pick(count // 2)
    with np.errstate(invalid="ignore"):  # inf - inf where both middle neighbours are clipped
        median = np.where(np.isinf(high), np.inf, 0.5 * (low + high))
    return median, count


def neighbour_hot(signal, exposure_s, clipped, sensor, prnu_rms: float = 0.0) -> np.ndarray:
    """Hot pixels found from their excess over their same-channel neighbours, frame by frame.

    In frame f a pixel's excess is e_f = v_f - m_f, with m_f the median of its
    same-channel neighbours in the frame (at least MIN_NEIGHBOURS; a clipped
    one counts as brighter than all, and a frame whose median is clipped
    does not take part), in units of
    sigma_f, sigma_f^2 = (1 + MEDIAN_VARIANCE) (noise_sigma(m_f)^2 +
    (prnu_rms m_f)^2) (the pixel's noise at the neighbours' level, and the
    median's own). Over its unclipped frames (at least MIN_FRAMES) the
    excess is fitted as c + r t with c >= 0 and r >= 0 (weighted least
    squares: rate-like, offset-like or both). A pixel is hot when

    1. the fit improves chi^2 over "no excess" by more than NEIGHBOUR_Z^2
       (the combined significance over the bracket: a pixel 10 sigma above
       its neighbours in the longest of 1, 2, 4, 8 ms is about 11 to 13 sigma);
    2. every one of those frames agrees with the fit within CONSISTENCY_Z
       sigma, sigma^2 = sigma_f^2 + (CONSISTENCY_RTOL (c + r t_f))^2: a
       spike in one frame (a cosmic ray) fits neither a rate nor an offset;
    3. it stands out in more than half of the frames where the fit
       predicts a significant excess (> NEIGHBOUR_Z sigma_f) and no
       neighbour is clipped: it is PEAK_Z sigma_f above the mean of each
       opposite pair of neighbours (the 4 lines through it: a linear
       gradient cancels), and above all but at most MAX_BRIGHT_NEIGHBOURS
       of its neighbours by PEAK_Z sigma_f. Image structure whose contrast
       grows with t just like a dark current passes 1 and 2, because the
       median of 8 sits on the darker side where 4 or more neighbours are
       darker for another reason than noise: a pixel at the corner of a
       bright region (a reference patch's, an occluder silhouette's: 3
       neighbours at its own level, stopped by the count), on a bright
       ridge (the lit strip between a silhouette and its shadow, stopped by
       the pair along the ridge), or at an edge across a steep gradient
       (stopped by both);

    or when it is clipped alone (at most LONE_CLIPPED_NEIGHBOURS of its
    neighbours clipped, and NEIGHBOUR_Z sigma above their median) in at
    least MIN_FRAMES frames.

    Args:
        signal: (F, ny, nx) black-subtracted raw values [DN] (unbinned).
        exposure_s: (F,) exposure times t [s].
        clipped: (F, ny, nx) bool.
        sensor: the :class:`render.sensor.Sensor` (gain, read noise).
        prnu_rms: photo-response non-uniformity [1].

    Returns:
        (ny, nx) bool.
    """
    signal = np.asarray(signal, np.float64)
    frames, ny, nx = signal.shape
    t = np.asarray(exposure_s, np.float64)
    sums = {key: np.zeros((ny, nx)) for key in ("n", "w", "t", "tt", "e", "te")}
    lone = np.zeros((ny, nx), int)
    excess = np.zeros((frames, ny, nx), np.float32)
    sigma = np.ones((frames, ny, nx), np.float32)
    stands = np.zeros((frames, ny, nx), bool)
    eligible = np.zeros((frames, ny, nx), bool)
    used = np.zeros((frames, ny, nx), bool)
    for f in range(frames):
        valid = ~clipped[f]
        stack = neighbours(signal[f], clipped[f])
        median, count = neighbour_median(stack)
        enough = (count >= MIN_NEIGHBOURS) & np.isfinite(median)
        level = np.where(enough, median, 0.0)
        s = np.sqrt((1.0 + MEDIAN_VARIANCE) * (noise_sigma(level, sensor) ** 2 + (prnu_rms * level) ** 2))
        e = signal[f] - level
        use = valid & enough
        clipped_neighbours = _clipped_neighbours(clipped[f])
        lone += clipped[f] & enough & (clipped_neighbours <= LONE_CLIPPED_NEIGHBOURS) & (e > NEIGHBOUR_Z * s)
        w = np.where(use, 1.0 / s**2, 0.0)
        sums["n"] += use
        sums["w"] += w
        sums["t"] += w * t[f]
        sums["tt"] += w * t[f] ** 2
        sums["e"] += w * e
        sums["te"] += w * t[f] * e
        excess[f], sigma[f], used[f] = np.where(use, e, 0.0), s, use
        present = ~np.isnan(stack)
        eligible[f] = use & ~np.any(np.isinf(stack), axis=0)
        with np.errstate(invalid="ignore"):  # NaN (outside) and inf (clipped) neighbours compare False
            above = np.where(present, signal[f] - stack > PEAK_Z * s, True)
            pairs = 0.5 * (stack + stack[::-1])[:4]  # NaN where either lies outside: no constraint
            above_pairs = np.where(np.isnan(pairs), True, signal[f] - pairs > PEAK_Z * s)
        stands[f] = above_pairs.all(axis=0) & ((~above).sum(axis=0) <= MAX_BRIGHT_NEIGHBOURS)
    c, r, improvement = _nonnegative_line(sums)
    model = c[None] + r[None] * t[:, None, None]
    tolerance = CONSISTENCY_Z * np.sqrt(sigma.astype(np.float64) ** 2 + (CONSISTENCY_RTOL * model) ** 2)
    consistent = np.all(~used | (np.abs(excess - model) <= tolerance), axis=0)
    significant = eligible & (model > NEIGHBOUR_Z * sigma)
    stands_alone = 2 * (significant & stands).sum(axis=0) > significant.sum(axis=0)
    found = (sums["n"] >= MIN_FRAMES) & (improvement > NEIGHBOUR_Z**2) & consistent & stands_alone
    return found | (lone >= MIN_FRAMES)


def intercept_hot(signal, exposure_s, pose, clipped, sensor) -> np.ndarray:
    """Pixels with a constant dark offset: the intercept of DN against exposure time is far above 0.

    Per pose with at least two distinct exposures, each pixel's signal over
    its unclipped frames (at least MIN_LINE_FRAMES) is fitted as a + b t by
    least squares; an offset does not scale with t, so a / sigma_a >
    HOT_PIXEL_Z marks it (sigma_a from the noise model at the pixel's mean
    signal), provided every one of those frames lies within CONSISTENCY_Z
    sigma of the line (sigma from the noise model at the line's value): a
    spike in one frame (a cosmic ray) also raises the intercept, but leaves
    the line. With two frames the line fits any pair; the neighbour test
    finds offsets there. Poses with one exposure add nothing.
    A dark current (excess proportional to t) is invisible to this test:
    :func:`neighbour_hot` and :func:`dark_frame_hot` find it.

    Returns:
        (ny, nx) bool.
    """
    hot = np.zeros(signal.shape[1:], bool)
    gain, read = float(sensor.gain), float(sensor.read_noise)
    for p in np.unique(pose):
        frames = np.flatnonzero(pose == p)
        t = exposure_s[frames]
        if len(np.unique(t)) < 2:
            continue
        usable = ~clipped[frames]
        weights = usable.astype(float)
        count = weights.sum(axis=0)
        t_mean = (weights * t[:, None, None]).sum(axis=0) / np.maximum(count, 1)
        d = signal[frames]
        d_mean = (weights * d).sum(axis=0) / np.maximum(count, 1)
        dt = (t[:, None, None] - t_mean) * weights
        sxx = (dt * (t[:, None, None] - t_mean)).sum(axis=0)
        slope = (dt * (d - d_mean)).sum(axis=0) / np.where(sxx > 0, sxx, 1.0)
        intercept = d_mean - slope * t_mean
        variance = (np.maximum(d_mean, 0.0) * gain + read**2) / gain**2 + 1.0 / 12.0
        t2_mean = (weights * t[:, None, None] ** 2).sum(axis=0) / np.maximum(count, 1)
        sigma = np.sqrt(variance * t2_mean / np.where(sxx > 0, sxx, np.inf))
        line = intercept + slope * t[:, None, None]
        line_sigma = np.sqrt((np.maximum(line, 0.0) * gain + read**2) / gain**2 + 1.0 / 12.0)
        consistent = np.all(~usable | (np.abs(d - line) <= CONSISTENCY_Z * line_sigma), axis=0)
        enough = (count >= MIN_LINE_FRAMES) & (sxx > 0)
        hot |= enough & consistent & (intercept > HOT_PIXEL_Z * sigma)
    return hot


def _nonnegative_line(sums):
    """Per pixel, the weighted least-squares c + r t with c, r >= 0, and its chi^2 improvement over 0.

    The optimum of this convex problem is the unconstrained line where that
    is feasible, else the better of the offset-only and rate-only fits (or 0).
    """
    w, st, stt, se, ste = (sums[k] for k in ("w", "t", "tt", "e", "te"))
    safe = lambda a: np.where(a > 0, a, 1.0)  # noqa: E731
    c_only = np.where(w > 0, se / safe(w), 0.0)
    r_only = np.where(stt > 0, ste / safe(stt), 0.0)
    gain_c = np.where(c_only > 0, c_only * se, 0.0)
    gain_r = np.where(r_only > 0, r_only * ste, 0.0)
    det = w * stt - st**2
    full = det > 1e-9 * w * stt
    c_full = np.where(full, (stt * se - st * ste) / safe(det), 0.0)
    r_full = np.where(full, (w * ste - st * se) / safe(det), 0.0)
    gain_full = np.where(full & (c_full >= 0) & (r_full >= 0), c_full * se + r_full * ste, 0.0)
    best = np.argmax(np.stack([np.zeros_like(w), gain_c, gain_r, gain_full]), axis=0)
    c = np.choose(best, [np.zeros_like(w), c_only, np.zeros_like(w), c_full])
    r = np.choose(best, [np.zeros_like(w), np.zeros_like(w), r_only, r_full])
    improvement = np.choose(best, [np.zeros_like(w), gain_c, gain_r, gain_full])
    return c, r, improvement


def _clipped_neighbours(clipped) -> np.ndarray:
    ny, nx = clipped.shape
    padded = np.zeros((ny + 4, nx + 4), int)
    padded[2:-2, 2:-2] = clipped
    return sum(padded[2 + dy:2 + dy + ny, 2 + dx:2 + dx + nx] for dy, dx in NEIGHBOUR_OFFSETS)


def _distinct(t) -> tuple:
    """The distinct values of ``t``, ascending, values within EXPOSURE_RTOL merged."""
    out = []
    for value in sorted(float(v) for v in t):
        if not out or not math.isclose(value, out[-1], rel_tol=EXPOSURE_RTOL):
            out.append(value)
    return tuple(out)
