"""Fits in camera units: a camera whose absolute responsivity is unknown (``sensor.responsivity: null``).

A value's mean signal is k_c a L t / g [DN] (docs/capture.md, *Measurement model*): the channel's
responsivity k_c [e-/(W m^-2 sr^-1 s)] and the conversion gain g [e-/DN] enter only as their
ratio, and L only as the product k_c L / g. Without a calibrated k_c the radiance is therefore
known only in camera units,

    C_c = k_c L / g [DN/s],

the DN rate per unit of the value's relative illumination a (1 on the optical axis without a
flat-field map) that a pixel of channel c records when it sees radiance L: the light's own C_c for
the light's radiance, rho C_c / pi E / L_e for a receiver point. Geometry (the light's size,
radius and position) and albedos do not depend on the scale and are fitted absolutely.

The three channels' C_c differ by the unknown ratios b_c = k_c / k_G (the camera's white balance
for the light's spectrum). The receiver and its patches are grey (one albedo for every channel, as
everywhere in shadowfit), so b_c is what the raw data show directly: per pixel of channel c, its
signal over the mean of its four green neighbours (a central interpolation, exact to first order
in the image's gradient), combined over the smooth, well-exposed, unmasked part of every frame
(:func:`channel_balance`). The loader then fits with k_c = g b_c: the fitted ``radiance`` is the
green channel's C_G [DN/s] and C_R = b_R C_G, C_B = b_B C_G (:func:`camera_radiance`).

One reference of known radiance transfers the scale (:func:`transfer_scale`): a fit of a light
whose radiance L_ref is known, taken with the same camera settings, gives k_c / g = C_c,ref / L_ref.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from render.bayer import cfa_channels

CHANNELS = ("R", "G", "B")
CAMERA_RADIANCE_UNIT = "DN/s"  # C_c = k_c L / g
CAMERA_INTENSITY_UNIT = "DN m^2/s"  # the point model's C_c I / L
CAMERA_IRRADIANCE_UNIT = "DN sr/s"  # rho E in camera units: pi times a receiver point's C_c
MIN_SNR = 5.0  # [1]: a region enters the balance where its pixels hold MIN_SNR^2 electrons (shot-noise SNR)
SMOOTH_TOLERANCE = 0.1  # [1]: the 2 x 2 cells around a pixel agree within this fraction of their mean (no edge)
NOISE_ALLOWANCE = 4.0  # [1]: the cells' spread may exceed the tolerance by this many shot-noise sigmas of a cell
MIN_PIXELS = 200  # pixels of a channel the balance needs
TILES = 4  # the balance's standard error: a jackknife over TILES x TILES tiles of the frame


class BalanceError(ValueError):
    """The frames cannot give the channel balance; the message is one line."""


@dataclasses.dataclass(frozen=True)
class ChannelBalance:
    """The ratios b_c = k_c / k_G of the channels' responsivities, measured from the frames.

    Attributes:
        ratio: (b_R, 1, b_B) [1].
        standard_error: their standard errors [1] (0 for G), by a jackknife over tiles of the frame.
        pixels: (R, G, B) how many pixels entered (G: the green neighbours' count is not used: 0).
    """

    ratio: np.ndarray
    standard_error: np.ndarray
    pixels: tuple

    def as_dict(self) -> dict:
        return {"channels": list(CHANNELS), "ratio": [float(v) for v in self.ratio],
                "standard_error": [float(v) for v in self.standard_error], "pixels": list(self.pixels)}


def channel_balance(signal, usable, pattern: str, gain: float) -> ChannelBalance:
    """b_R and b_B from black-subtracted frames.

    Per pixel of channel c (R or B) and frame, its signal S and the green signal G interpolated
    at it from its twelve nearest green pixels (symmetric about it, so an image gradient cancels,
    and weighted so that the image's curvature does too: exact for a quadratic image);
    b_c = sum S / sum G over the pixels selected. A pixel is selected where it and its neighbours
    are usable and its 2 x 2 cell lies in a smooth, well-exposed region: the 3 x 3 cells around it
    all within SMOOTH_TOLERANCE of their mean, plus NOISE_ALLOWANCE shot-noise sigmas (no patch
    border, silhouette or shadow edge, where the neighbours would not interpolate it), and above
    MIN_SNR^2 electrons per pixel.
    The selection looks at 36 pixels' sum, so one pixel's noise barely moves it: selecting on
    the noisy values themselves would bias the ratio.

    Args:
        signal: (F, ny, nx) black- (and dark-) subtracted values [DN] of single raw pixels.
        usable: (F, ny, nx) bool, neither clipped nor hot.
        pattern: the CFA pattern (e.g. "RGGB").
        gain: g [e-/DN] (only to select well-exposed regions).

    Returns:
        :class:`ChannelBalance`.

    Raises:
        BalanceError: fewer than MIN_PIXELS selected pixels of R or B.
    """
    signal = np.asarray(signal, np.float64)
    usable = np.asarray(usable, bool)
    frames, ny, nx = signal.shape
    channel = cfa_channels(pattern, (ny, nx))
    smooth = smooth_regions(signal, float(gain), SMOOTH_TOLERANCE, min_cell_electrons=4 * MIN_SNR**2)
    inner = (slice(None), slice(2, ny - 2), slice(2, nx - 2))

    def shifted(array, dj, di):
        return array[:, 2 + dj:ny - 2 + dj, 2 + di:nx - 2 + di]

    near = [(0, 1), (0, -1), (1, 0), (-1, 0)]  # the four green pixels at distance 1
    far = [(a * dj, b * di) for dj, di in ((1, 2), (2, 1)) for a in (1, -1) for b in (1, -1)]  # the eight at sqrt 5
    # mean(near) = G + lap G / 4 and mean(far) = G + 5 lap G / 4 for a quadratic image: their
    # combination (5 mean(near) - mean(far)) / 4 is G exact to second order (no curvature bias)
    green = (5.0 * np.mean([shifted(signal, *o) for o in near], axis=0)
             - np.mean([shifted(signal, *o) for o in far], axis=0)) / 4.0
    neighbours_ok = np.all([shifted(usable, *o) for o in near + far], axis=0)
    centre = signal[inner]
    ok = usable[inner] & neighbours_ok & smooth[inner]
    rows, cols = np.meshgrid(np.arange(2, ny - 2), np.arange(2, nx - 2), indexing="ij")
    tile = np.broadcast_to((rows * TILES // ny) * TILES + (cols * TILES // nx), ok.shape)
    ratio, error, pixels = np.ones(3), np.zeros(3), [0, 0, 0]
    for c in (0, 2):
        select = ok & (channel[2:-2, 2:-2] == c)[None]
        count = int(select.sum())
        pixels[c] = count
        if count < MIN_PIXELS:
            raise BalanceError(
                f"the channel balance needs at least {MIN_PIXELS} {CHANNELS[c]} pixel values in smooth, "
                f"well-exposed regions (not clipped or hot, the 2 x 2 cells around within "
                f"{SMOOTH_TOLERANCE:.0%} of each other and their noise, above {MIN_SNR**2:.0f} e- per pixel); "
                f"the frames have {count}: expose longer or photograph more of the bare receiver")
        numerator = np.bincount(tile[select], weights=centre[select], minlength=TILES * TILES)
        denominator = np.bincount(tile[select], weights=green[select], minlength=TILES * TILES)
        ratio[c] = numerator.sum() / denominator.sum()
        filled = np.flatnonzero(denominator > 0)
        if filled.size >= 2:  # delete-one-tile jackknife
            leave_out = np.array([(numerator.sum() - numerator[k]) / (denominator.sum() - denominator[k])
                                  for k in filled])
            n = filled.size
            error[c] = math.sqrt((n - 1) / n * np.sum((leave_out - leave_out.mean()) ** 2))
    return ChannelBalance(ratio=ratio, standard_error=error, pixels=tuple(pixels))


def smooth_regions(image, electrons_per_dn: float, tolerance: float, min_cell_electrons: float = 0.0) -> np.ndarray:
    """(..., ny, nx) bool: pixels whose 2 x 2 Bayer cell lies in a smooth region of ``image`` [DN]:
    the 3 x 3 cells around it (sums of 2 x 2 pixels, whole cells only) all within ``tolerance`` of
    their mean plus NOISE_ALLOWANCE of a cell's shot noise (``electrons_per_dn`` e- per unit of
    ``image``), and that mean above ``min_cell_electrons``. Rows and columns beyond the last whole
    cell are False. Shared by the channel balance and :mod:`fit.prnu`."""
    image = np.asarray(image, np.float64)
    ny, nx = image.shape[-2:]
    cy, cx = ny // 2, nx // 2
    cells = image[..., :2 * cy, :2 * cx].reshape(image.shape[:-2] + (cy, 2, cx, 2)).sum(axis=(-3, -1))
    padded = np.pad(cells, [(0, 0)] * (cells.ndim - 2) + [(1, 1), (1, 1)], mode="edge")
    around = np.stack([padded[..., 1 + dj:cy + 1 + dj, 1 + di:cx + 1 + di] for dj in (-1, 0, 1) for di in (-1, 0, 1)])
    mean = around.mean(axis=0)
    shot = np.sqrt(np.maximum(mean, 0.0) / electrons_per_dn)  # a cell's shot noise
    smooth = ((np.max(np.abs(around - mean), axis=0) < tolerance * mean + NOISE_ALLOWANCE * shot)
              & (mean * electrons_per_dn > min_cell_electrons))
    smooth = np.repeat(np.repeat(smooth, 2, axis=-2), 2, axis=-1)
    pad = [(0, 0)] * (smooth.ndim - 2) + [(0, ny - 2 * cy), (0, nx - 2 * cx)]
    return np.pad(smooth, pad)


def camera_radiance(green_value: float, green_error: float, balance: ChannelBalance) -> dict:
    """C_c = b_c C_G for every channel [DN/s] with standard errors (the fit's relative error of C_G and
    the balance's, in quadrature)."""
    relative = green_error / green_value if green_value else math.inf
    values = [float(b * green_value) for b in balance.ratio]
    errors = [abs(v) * math.sqrt(relative**2 + (e / b) ** 2)
              for v, b, e in zip(values, balance.ratio, balance.standard_error)]
    return {"channels": list(CHANNELS), "value": values, "standard_error": errors}


def true_camera_radiance(truth: dict, radiance: float) -> list[float] | None:
    """C_c = k_c L / g of a true radiance L from a truth.json (its sensor: responsivity and
    gain), per channel; None where the truth has no responsivity."""
    sensor = truth.get("sensor") or {}
    k, gain = sensor.get("responsivity"), sensor.get("gain_e_per_dn")
    if k is None or gain is None or radiance is None:
        return None
    return [float(kc) * float(radiance) / float(gain) for kc in k]


def transfer_scale(reference: dict, reference_radiance: float, target: dict) -> dict:
    """The absolute radiance of a camera-units fit from a fit of a light of known radiance.

    Args:
        reference: RESULT.json of a camera-units fit of a light whose radiance is known.
        reference_radiance: that light's radiance L_ref [W/(m^2 sr)].
        target: RESULT.json of a camera-units fit with the same camera settings (ISO, f-number,
            lens, white balance of the raw data: none).

    Returns:
        {"responsivity_per_gain": per channel k_c / g [DN/s per W/(m^2 sr)] with errors,
         "radiance": per channel L = C_c,target / (k_c / g) [W/(m^2 sr)] with errors, and their
         inverse-variance mean over the channels}.

    Raises:
        ValueError: a document that is not a camera-units fit, or a radiance <= 0.
    """
    if not (isinstance(reference_radiance, (int, float)) and math.isfinite(reference_radiance)
            and reference_radiance > 0):
        raise ValueError(f"the reference radiance must be > 0 W/(m^2 sr), got {reference_radiance!r}")
    ref, tgt = _camera_section(reference, "reference"), _camera_section(target, "target")
    k = np.asarray(ref["value"]) / reference_radiance
    k_error = np.asarray(ref["standard_error"]) / reference_radiance
    c, c_error = np.asarray(tgt["value"]), np.asarray(tgt["standard_error"])
    radiance = c / k
    radiance_error = np.abs(radiance) * np.sqrt((c_error / c) ** 2 + (k_error / k) ** 2)
    weights = 1.0 / radiance_error**2
    mean = float(np.sum(weights * radiance) / np.sum(weights))
    return {
        "responsivity_per_gain": {"channels": list(CHANNELS), "value": k.tolist(), "standard_error": k_error.tolist(),
                                  "unit": "DN/s per W/(m^2 sr)"},
        "radiance": {"channels": list(CHANNELS), "value": radiance.tolist(), "standard_error": radiance_error.tolist(),
                     "mean": mean, "mean_standard_error": float(1.0 / math.sqrt(np.sum(weights))),
                     "unit": "W/(m^2 sr)"},
        "note": "the channels' errors share the two fits' geometry; the mean treats them as independent",
    }


def _camera_section(document: dict, label: str) -> dict:
    section = document.get("camera_units") if isinstance(document, dict) else None
    if not section or "radiance" not in section:
        raise ValueError(f"{label}: not a camera-units fit (RESULT.json has no camera_units.radiance: "
                         f"fit a capture with sensor.responsivity null)")
    return section["radiance"]
