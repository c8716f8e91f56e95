"""Channel responsivities and DNG colour metadata from colour-science's spectral data."""

from __future__ import annotations

import math

import colour
import numpy as np
import pytest

from data_synth import spectral

CAMERA = "Nikon 5100 (NPL)"


def responsivity(illuminant="D65", f_number=4.0, pitch=4.8e-6, qe=0.5, camera=CAMERA):
    return spectral.channel_responsivity(camera, illuminant, f_number, pitch * pitch, qe)


def test_scales_with_etendue_and_quantum_efficiency():
    base = responsivity()
    np.testing.assert_allclose(responsivity(f_number=8.0), base / 4.0, rtol=1e-14)
    np.testing.assert_allclose(responsivity(pitch=9.6e-6), base * 4.0, rtol=1e-14)
    np.testing.assert_allclose(responsivity(qe=0.25), base / 2.0, rtol=1e-14)


def test_bounded_by_photons_per_joule_at_the_band_edges():
    """k_c / (etendue * eta) is a spectrum-weighted mean of S_c(lambda) lambda / (h c), S_c <= 1:
    below 780 nm / (h c) and, for the green channel, well above a tenth of 380 nm / (h c)."""
    etendue = math.pi / (4 * 4.0**2) * (4.8e-6) ** 2
    per_joule = responsivity() / (etendue * 0.5)
    hc = spectral.PLANCK_CONSTANT * spectral.SPEED_OF_LIGHT
    assert np.all(per_joule < 780e-9 / hc)
    assert per_joule[1] > 0.1 * 380e-9 / hc


def test_equal_energy_spectrum_by_hand():
    """For illuminant E (flat), k_c = etendue eta mean_lambda(S_c lambda / (h c)) over the data's range."""
    data = colour.MSDS_CAMERA_SENSITIVITIES[CAMERA]
    wavelengths = np.asarray(data.wavelengths, float)
    sensitivity = np.asarray(data.values, float) / np.asarray(data.values, float).max(axis=0)
    hc = spectral.PLANCK_CONSTANT * spectral.SPEED_OF_LIGHT
    weights = np.full(len(wavelengths), 5.0)  # trapezoid on the 5 nm grid
    weights[[0, -1]] = 2.5
    mean = (weights[:, None] * sensitivity * (wavelengths * 1e-9 / hc)[:, None]).sum(axis=0) / weights.sum()
    expected = math.pi / (4 * 4.0**2) * (4.8e-6) ** 2 * 0.5 * mean
    np.testing.assert_allclose(responsivity("E"), expected, rtol=1e-6)  # E is tabulated, flat to 1e-6


def test_spectrum_changes_channel_balance():
    """Tungsten (A) is red-heavy against daylight (D65): the R/B ratio rises."""
    d65, tungsten = responsivity("D65"), responsivity("A")
    assert tungsten[0] / tungsten[2] > 2.0 * d65[0] / d65[2]


def test_as_shot_neutral_and_color_matrix_normalisation():
    neutral = spectral.as_shot_neutral(responsivity())
    assert neutral.max() == 1.0 and np.all(neutral > 0)
    matrix = spectral.xyz_to_camera_matrix(CAMERA)
    white = colour.xy_to_XYZ(colour.CCS_ILLUMINANTS[spectral.CIE_1931]["D65"])
    assert math.isclose((matrix @ white).max(), 1.0, rel_tol=1e-12)
    # The least-squares matrix reproduces the sensitivities from the CIE functions to within 15 % rms
    # of their peak (a real camera only roughly meets the Luther condition).
    data = colour.MSDS_CAMERA_SENSITIVITIES[CAMERA]
    cmfs = colour.MSDS_CMFS[spectral.CIE_1931]
    xyz = np.stack([np.interp(data.wavelengths, cmfs.wavelengths, cmfs.values[:, k]) for k in range(3)], axis=1)
    fitted = xyz @ matrix.T
    sens = np.asarray(data.values) / np.asarray(data.values).max(axis=0)
    scale = fitted.max(axis=0) / sens.max(axis=0)
    assert np.sqrt(np.mean((fitted / scale - sens) ** 2)) < 0.15


def test_unknown_names_are_refused():
    with pytest.raises(ValueError, match="camera sensitivities 'Canon' unknown"):
        responsivity(camera="Canon")
    with pytest.raises(ValueError, match="illuminant 'sun' unknown"):
        responsivity("sun")
