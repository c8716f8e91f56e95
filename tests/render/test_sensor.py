"""The sensor model (render.sensor) and Bayer sampling (render.bayer).

The noise model is checked by its statistics: over many frames of a flat
field, each pixel's sample mean and variance must match E[DN] and Var[DN]
within their sampling errors, and the photon transfer curve (variance
against mean above black) must have slope 1/g within its standard error.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from render.bayer import CFA_PATTERNS, cfa_cell, cfa_channels, cfa_planes, mosaic
from render.sensor import (
    QUANTISATION_VARIANCE,
    Sensor,
    dn_variance,
    electrons_from_dn,
    max_dn,
    mean_dn,
    mean_electrons,
    saturated,
    simulate_raw,
)

GAIN = 1.7  # e-/DN
READ_NOISE = 4.0  # e-
BLACK = 256.0  # DN
WHITE = 16383.0  # DN (14 bit)
FRAMES = 400
PIXELS = (32, 32)
LEVELS = (0.0, 3.0, 30.0, 300.0, 3000.0, 12000.0)  # mean electrons, all well below white
Z = 4.5  # tolerance in standard errors


def make_sensor(dtype=jnp.float64, **changes) -> Sensor:
    values = dict(responsivity=[1.0e5, 2.0e5, 0.5e5], gain=GAIN, read_noise=READ_NOISE, black_level=BLACK,
                  white_level=WHITE)
    values.update(changes)
    arrays = {k: jnp.asarray(v, dtype) for k, v in values.items()}
    return Sensor(**arrays, bit_depth=14)


@jax.jit
def _frames(key, sensor, electrons):
    keys = jax.random.split(key, FRAMES)
    return jax.vmap(lambda k: simulate_raw(k, sensor, electrons))(keys)


@pytest.fixture(scope="module")
def flat_fields():
    """FRAMES frames of each flat field LEVELS, shape (FRAMES, levels, ny, nx), and the sensor."""
    sensor = make_sensor()
    electrons = jnp.broadcast_to(jnp.asarray(LEVELS)[:, None, None], (len(LEVELS),) + PIXELS)
    return np.asarray(_frames(jax.random.PRNGKey(20261213), sensor, electrons)), sensor


def test_per_pixel_mean_matches_model(flat_fields):
    frames, sensor = flat_fields
    pixels = np.prod(PIXELS)
    for k, level in enumerate(LEVELS):
        expected = float(mean_dn(sensor, level))
        sigma = float(np.sqrt(dn_variance(sensor, level)))
        z = (frames[:, k].mean(axis=0) - expected) / (sigma / np.sqrt(FRAMES))
        # z is standard normal per pixel: its mean over pixels is N(0, 1/pixels), its spread ~1.
        assert abs(z.mean()) < Z / np.sqrt(pixels), (level, z.mean())
        assert abs(z.std() - 1.0) < Z / np.sqrt(2 * pixels), (level, z.std())


def test_per_pixel_variance_matches_model(flat_fields):
    frames, sensor = flat_fields
    pixels = np.prod(PIXELS)
    for k, level in enumerate(LEVELS):
        ratio = frames[:, k].var(axis=0, ddof=1) / float(dn_variance(sensor, level))
        # (K - 1) s^2 / sigma^2 ~ chi^2(K - 1) for near-Gaussian noise: mean 1, variance 2 / (K - 1)
        # per pixel (the Poisson excess kurtosis adds 1/mu_e / K, included).
        spread = np.sqrt(2.0 / (FRAMES - 1) + 1.0 / (max(level, 1.0) * FRAMES))
        assert abs(ratio.mean() - 1.0) < Z * spread / np.sqrt(pixels), (level, ratio.mean())


def test_photon_transfer_curve_slope_is_inverse_gain(flat_fields):
    """Variance against mean above black, fitted by weighted least squares over the levels."""
    frames, sensor = flat_fields
    pixels = np.prod(PIXELS)
    mean = np.array([frames[:, k].mean() - BLACK for k in range(len(LEVELS))])
    variance = np.array([frames[:, k].var(axis=0, ddof=1).mean() for k in range(len(LEVELS))])
    sigma_v = variance * np.sqrt(2.0 / ((FRAMES - 1) * pixels))  # standard error of each pooled variance
    design = np.stack([np.ones_like(mean), mean], axis=1) / sigma_v[:, None]
    coeffs, *_ = np.linalg.lstsq(design, variance / sigma_v, rcond=None)
    covariance = np.linalg.inv(design.T @ design)
    intercept, slope = coeffs
    assert abs(slope - 1.0 / GAIN) < Z * np.sqrt(covariance[1, 1]), (slope, 1.0 / GAIN, np.sqrt(covariance[1, 1]))
    read_floor = READ_NOISE**2 / GAIN**2 + QUANTISATION_VARIANCE
    assert abs(intercept - read_floor) < Z * np.sqrt(covariance[0, 0]), (intercept, read_floor)
    # The statistics resolve the gain to better than 1 %, so a wrong model cannot pass.
    assert np.sqrt(covariance[1, 1]) < 0.01 / GAIN


def test_gain_error_is_detected(flat_fields):
    """The PTC test has power: the 1/g slope differs from 1/(1.05 g) by many standard errors."""
    frames, _ = flat_fields
    mean = np.array([frames[:, k].mean() - BLACK for k in range(len(LEVELS))])
    variance = np.array([frames[:, k].var(axis=0, ddof=1).mean() for k in range(len(LEVELS))])
    slope = np.polyfit(mean[2:], variance[2:], 1)[0]
    assert abs(slope - 1.0 / (1.05 * GAIN)) > 0.02 / GAIN


def test_output_is_integer_and_clipped():
    sensor = make_sensor()
    electrons = jnp.array([0.0, 10.0, 1e5, 1e9])
    raw = np.asarray(simulate_raw(jax.random.PRNGKey(1), sensor, electrons))
    assert np.all(raw == np.round(raw))
    assert raw[2] == WHITE and raw[3] == WHITE  # saturated: exactly the white level
    assert np.all(raw >= 0)
    assert saturated(sensor, jnp.asarray(raw)).tolist() == [False, False, True, True]
    assert saturated(sensor, jnp.asarray([WHITE - 3.0]), margin=5.0).tolist() == [True]


def test_zero_black_level_clips_at_zero():
    sensor = make_sensor(black_level=0.0)
    raw = np.asarray(simulate_raw(jax.random.PRNGKey(2), sensor, jnp.zeros(4096)))
    assert raw.min() == 0.0 and np.mean(raw == 0.0) > 0.3  # read noise below zero is clipped, not wrapped


def test_same_key_same_values_and_keys_differ():
    sensor = make_sensor()
    electrons = jnp.full((64,), 500.0)
    a = np.asarray(simulate_raw(jax.random.PRNGKey(5), sensor, electrons))
    b = np.asarray(simulate_raw(jax.random.PRNGKey(5), sensor, electrons))
    c = np.asarray(simulate_raw(jax.random.PRNGKey(6), sensor, electrons))
    np.testing.assert_array_equal(a, b)
    assert np.any(a != c)


def test_float32_in_float32_out():
    sensor = make_sensor(jnp.float32)
    raw = simulate_raw(jax.random.PRNGKey(0), sensor, jnp.full((8,), 100.0, jnp.float32))
    assert raw.dtype == jnp.float32
    assert mean_dn(sensor, jnp.float32(10.0)).dtype == jnp.float32


def test_mean_electrons_per_channel_and_inverse():
    sensor = make_sensor()
    channel = jnp.array([[0, 1], [1, 2]])
    mu = mean_electrons(sensor, radiance=2.0, exposure_time=0.01, channel=channel, relative_illumination=0.5)
    np.testing.assert_allclose(mu, np.array([[1e5, 2e5], [2e5, 0.5e5]]) * 2.0 * 0.01 * 0.5, rtol=1e-15)
    np.testing.assert_allclose(electrons_from_dn(sensor, mean_dn(sensor, mu)), mu, rtol=1e-12)


def test_max_dn():
    assert max_dn(12) == 4095 and max_dn(14) == 16383 and max_dn(16) == 65535


# --- Bayer ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("pattern", CFA_PATTERNS)
def test_cfa_cell_and_tiling(pattern):
    names = np.array(["R", "G", "B"])
    cell = cfa_cell(pattern)
    assert "".join(names[cell.ravel()]) == pattern
    channels = cfa_channels(pattern, (6, 8))
    np.testing.assert_array_equal(channels[2:4, 4:6], cell)
    counts = np.bincount(channels.ravel(), minlength=3)
    assert counts.tolist() == [12, 24, 12]  # half the pixels green


@pytest.mark.parametrize("pattern", CFA_PATTERNS)
def test_mosaic_picks_each_pixels_channel(pattern):
    rng = np.random.default_rng(3)
    image = rng.uniform(size=(3, 4, 6))
    raw = np.asarray(mosaic(jnp.asarray(image), pattern))
    channels = cfa_channels(pattern, (4, 6))
    for j in range(4):
        for i in range(6):
            assert raw[j, i] == image[channels[j, i], j, i]
    planes = np.asarray(cfa_planes(jnp.asarray(raw)))
    assert planes.shape == (4, 2, 3)
    for k in range(4):
        np.testing.assert_array_equal(planes[k], image[cfa_cell(pattern).ravel()[k], k // 2::2, k % 2::2])


def test_bayer_errors():
    with pytest.raises(ValueError, match="cfa_pattern must be one of"):
        cfa_cell("RGBG")
    with pytest.raises(ValueError, match="even height and width, got 5 x 4 px"):
        cfa_channels("RGGB", (5, 4))
