"""Channel responsivities and colour metadata from measured camera spectral sensitivities.

The renderer works with radiance L [W/(m^2 sr)] integrated over the visible
band (here: the wavelength range of the camera's sensitivity data, 380 to
780 nm for the default camera); the light's spectrum only shapes how that
power splits into photons and over the colour channels. A grey receiver
keeps the spectrum, so each channel sees the same L with its own
responsivity

    k_c = (pi / (4 N^2)) A_px * eta * integral s(lambda) S_c(lambda) lambda / (h c) dlambda

[e- / (W m^-2 sr^-1 s)], with the f-number N, the pixel area A_px [m^2], the
peak quantum efficiency eta [1], the light's spectrum s normalised to unit
integral [1/nm], and the channel's relative spectral sensitivity S_c (peak
1). pi / (4 N^2) is the camera equation's factor from scene radiance to
image irradiance on the optical axis (object far beyond the focal length;
the off-axis cos^4 factor is applied per pixel).

Spectral data come from colour-science: camera sensitivities
(``colour.MSDS_CAMERA_SENSITIVITIES``), illuminants
(``colour.SDS_ILLUMINANTS``) and the CIE 1931 colour-matching functions.

References:
    P. N. Slater, Remote Sensing: Optics and Optical Systems (1980), the
    camera equation E = pi L / (4 N^2) cos^4 theta.
    Adobe, Digital Negative (DNG) Specification 1.4 (2012), ColorMatrix1
    and AsShotNeutral.
"""

from __future__ import annotations

import math

import colour
import numpy as np

PLANCK_CONSTANT = 6.62607015e-34  # J s (exact, SI 2019)
SPEED_OF_LIGHT = 299_792_458.0  # m/s (exact)
NANOMETRE = 1e-9  # m
CIE_1931 = "CIE 1931 2 Degree Standard Observer"
COLOR_MATRIX_WHITE = "D65"  # illuminant whose XYZ the colour matrix maps to a camera neutral of max 1
CALIBRATION_ILLUMINANT_D65 = 21  # EXIF LightSource code written with the matrix


def camera_names() -> tuple[str, ...]:
    """Names of the camera sensitivity data sets colour-science ships."""
    return tuple(colour.MSDS_CAMERA_SENSITIVITIES.keys())


def illuminant_names() -> tuple[str, ...]:
    """Names of the illuminant spectra colour-science ships."""
    return tuple(colour.SDS_ILLUMINANTS.keys())


def _sensitivities(camera: str) -> tuple[np.ndarray, np.ndarray]:
    """Wavelengths [nm] (K,) and relative R, G, B sensitivities, each peak 1, (K, 3)."""
    if camera not in colour.MSDS_CAMERA_SENSITIVITIES:
        raise ValueError(f"camera sensitivities {camera!r} unknown; known: {', '.join(camera_names())}")
    data = colour.MSDS_CAMERA_SENSITIVITIES[camera]
    values = np.asarray(data.values, dtype=np.float64)
    return np.asarray(data.wavelengths, dtype=np.float64), values / values.max(axis=0)


def _spectrum(illuminant: str, wavelengths: np.ndarray) -> np.ndarray:
    """The illuminant's spectrum on ``wavelengths``, normalised to unit integral [1/nm]."""
    if illuminant not in colour.SDS_ILLUMINANTS:
        raise ValueError(f"illuminant {illuminant!r} unknown; known: {', '.join(illuminant_names())}")
    sd = colour.SDS_ILLUMINANTS[illuminant]
    values = np.interp(wavelengths, np.asarray(sd.wavelengths, float), np.asarray(sd.values, float))
    return values / np.trapezoid(values, wavelengths)


def channel_responsivity(camera: str, illuminant: str, f_number: float, pixel_area_m2: float,
                         peak_quantum_efficiency: float) -> np.ndarray:
    """Responsivity k_c of the R, G, B channels [e- / (W m^-2 sr^-1 s)].

    Args:
        camera: a name from :func:`camera_names`.
        illuminant: the light's spectrum, a name from :func:`illuminant_names`.
        f_number: N [1], > 0.
        pixel_area_m2: A_px [m^2], > 0 (pitch x pitch for square pixels).
        peak_quantum_efficiency: eta [1], in (0, 1].

    Returns:
        float64 array (3,).
    """
    wavelengths, sensitivity = _sensitivities(camera)
    spectrum = _spectrum(illuminant, wavelengths)
    photons_per_joule = wavelengths * NANOMETRE / (PLANCK_CONSTANT * SPEED_OF_LIGHT)  # [1/J]
    weighted = spectrum[:, None] * sensitivity * photons_per_joule[:, None]
    electrons_per_joule = peak_quantum_efficiency * np.trapezoid(weighted, wavelengths, axis=0)
    etendue = math.pi / (4.0 * f_number**2) * pixel_area_m2  # [m^2 sr] per pixel
    return etendue * electrons_per_joule


def as_shot_neutral(responsivity) -> np.ndarray:
    """Camera-space neutral of the light: k_c / max(k) [1], the DNG AsShotNeutral."""
    responsivity = np.asarray(responsivity, dtype=np.float64)
    return responsivity / responsivity.max()


def xyz_to_camera_matrix(camera: str) -> np.ndarray:
    """Least-squares 3 x 3 matrix from CIE 1931 XYZ to the camera's R, G, B.

    The camera's sensitivities are fitted as linear combinations of the CIE
    1931 colour-matching functions over the data's wavelengths (the Luther
    condition holds only approximately for real cameras), then scaled so that
    the D65 white point (Y = 1) maps to a camera neutral whose largest
    component is 1, as DNG's ColorMatrix1 is normalised.

    Returns:
        float64 array (3, 3), rows R, G, B.
    """
    wavelengths, sensitivity = _sensitivities(camera)
    cmfs = colour.MSDS_CMFS[CIE_1931]
    xyz_bar = np.stack([np.interp(wavelengths, np.asarray(cmfs.wavelengths, float),
                                  np.asarray(cmfs.values[:, k], float)) for k in range(3)], axis=1)
    solution, *_ = np.linalg.lstsq(xyz_bar, sensitivity, rcond=None)  # sensitivity ~ xyz_bar @ solution
    matrix = solution.T
    xy = colour.CCS_ILLUMINANTS[CIE_1931][COLOR_MATRIX_WHITE]
    white_xyz = np.asarray(colour.xy_to_XYZ(xy), dtype=np.float64)
    return matrix / (matrix @ white_xyz).max()
