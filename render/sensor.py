"""Sensor model: pixel radiance to raw digital numbers, with shot and read noise.

A pixel of colour channel c (R, G, B = 0, 1, 2) that sees radiance L for an
exposure time t collects on average

    mu_e = k_c * L * t * a        [electrons, e-]

photo-electrons, where k_c [e- / (W m^-2 sr^-1 s)] is the channel's
responsivity (quantum efficiency, the lens's etendue pi / (4 N^2) times the
pixel area, and the photons per joule of the light's spectrum, folded into one
number; see :mod:`data_synth.spectral`) and a [1] the relative illumination of
that pixel (cos^4 falloff times a flat-field map, 1 on axis). The raw value is

    DN = clip(round(black + (Poisson(mu_e) + Normal(0, sigma_r)) / g), 0, white)

with the conversion gain g [e-/DN], the read noise sigma_r [e-], the black
level and the white level [DN]. Before clipping, its mean and variance are

    E[DN]   = black + mu_e / g
    Var[DN] = (mu_e + sigma_r^2) / g^2 + 1/12

(the 1/12 DN^2 is uniform quantisation noise), so the photon transfer curve,
the variance against the mean above black, has slope 1/g.

References:
    J. R. Janesick, Photon Transfer: DN -> lambda, SPIE Press (2007), ch. 2-4.
    EMVA Standard 1288, Release 4.0 (2021): the linear camera model and its
    mean and variance (sections 2.1-2.4).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

Array = jax.Array

CHANNELS = ("R", "G", "B")  # colour-channel index -> name
QUANTISATION_VARIANCE = 1.0 / 12.0  # [DN^2], variance of rounding to the nearest integer


@dataclasses.dataclass(frozen=True)
class Sensor:
    """A linear raw sensor with shot noise, read noise, quantisation and clipping.

    Attributes:
        responsivity: k_c, mean photo-electrons per unit radiance and exposure
            time for channels R, G, B [e- / (W m^-2 sr^-1 s)], shape (3,).
        gain: conversion gain g [e-/DN], scalar, > 0.
        read_noise: read-noise standard deviation sigma_r [e-], scalar, >= 0.
        black_level: black level (offset) [DN], scalar.
        white_level: white (clipping) level [DN], scalar, <= 2**bit_depth - 1.
        bit_depth: ADC bits (static), 1 to 16 for a 16-bit container.
    """

    responsivity: Array
    gain: Array
    read_noise: Array
    black_level: Array
    white_level: Array
    bit_depth: int = 14


jax.tree_util.register_dataclass(
    Sensor,
    data_fields=["responsivity", "gain", "read_noise", "black_level", "white_level"],
    meta_fields=["bit_depth"],
)


def mean_electrons(sensor: Sensor, radiance, exposure_time, channel, relative_illumination=1.0) -> Array:
    """Mean photo-electrons mu_e = k_c L t a of each pixel [e-].

    Args:
        sensor: the sensor (its responsivity k_c).
        radiance: radiance L seen by each pixel [W/(m^2 sr)], any shape.
        exposure_time: exposure time t [s], scalar or broadcastable.
        channel: colour-channel index (0, 1, 2 = R, G, B) of each pixel,
            integer array broadcastable to ``radiance`` (see
            :func:`render.bayer.cfa_channels`).
        relative_illumination: a [1], broadcastable (1 on the optical axis).

    Returns:
        mu_e [e-], the broadcast shape.
    """
    k = jnp.take(jnp.asarray(sensor.responsivity), jnp.asarray(channel))
    return k * radiance * exposure_time * relative_illumination


def mean_dn(sensor: Sensor, electrons) -> Array:
    """Mean raw value black + mu_e / g [DN], before clipping."""
    return sensor.black_level + electrons / sensor.gain


def dn_variance(sensor: Sensor, electrons) -> Array:
    """Variance of the raw value (mu_e + sigma_r^2) / g^2 + 1/12 [DN^2], before clipping."""
    return (electrons + sensor.read_noise**2) / sensor.gain**2 + QUANTISATION_VARIANCE


def electrons_from_dn(sensor: Sensor, dn) -> Array:
    """Invert the mean: mu_e = g (DN - black) [e-] (for a measured or mean raw value)."""
    return sensor.gain * (dn - sensor.black_level)


def simulate_raw(key, sensor: Sensor, electrons) -> Array:
    """Draw raw values: shot noise, read noise, quantisation and clipping.

    Args:
        key: a ``jax.random`` key; the same key gives the same values.
        sensor: the sensor.
        electrons: mean photo-electrons mu_e [e-] of each pixel, >= 0.

    Returns:
        Integer-valued raw numbers [DN] in [0, white_level], in the float
        dtype of ``electrons`` (exact for values below 2**24 in float32).
    """
    electrons = jnp.asarray(electrons)
    shot_key, read_key = jax.random.split(key)
    photo = jax.random.poisson(shot_key, electrons, electrons.shape).astype(electrons.dtype)
    read = sensor.read_noise * jax.random.normal(read_key, electrons.shape, electrons.dtype)
    analog = sensor.black_level + (photo + read) / sensor.gain
    return jnp.clip(jnp.floor(analog + 0.5), 0.0, sensor.white_level)


def saturated(sensor: Sensor, dn, margin=0.0) -> Array:
    """Pixels at or within ``margin`` [DN] of the white level (clipped data)."""
    return dn >= sensor.white_level - margin


def max_dn(bit_depth: int) -> int:
    """Largest value an ADC of ``bit_depth`` bits writes: 2**bit_depth - 1 [DN]."""
    return (1 << bit_depth) - 1
