"""A Gaussian point-spread function applied to rendered images.

A real lens spreads each scene point over a small blur spot (diffraction,
defocus, aberrations); the usual first model is a Gaussian of standard
deviation sigma [px] measured from a slanted edge or a point source. It is
applied to the pixel-footprint image (:func:`render.measurement.footprint_radiance`)
as a separable convolution with the sampled, normalised kernel

    k_j = exp(-j^2 / (2 sigma^2)) / sum_|i|<=r exp(-i^2 / (2 sigma^2)),  |j| <= r,

truncated at the radius r = :func:`psf_radius_px` = ceil(4 sigma) [px]. The
truncation leaves out the two tails beyond r, a fraction
erfc(r / (sigma sqrt 2)) <= erfc(2 sqrt 2) = 6.3e-5 of a continuous Gaussian's
mass per axis (renormalising moves it onto the kept taps): a uniform or
linear image is reproduced exactly, and any other is off by at most that
fraction of its variation within the tails, per axis. The kernel is sampled
at the pixel offsets (not integrated over the pixels); for sigma below about
0.5 px the sampled kernel's variance departs from sigma^2.

The caller renders a margin of r pixels around the region it needs; the
result is the blurred region without the margin ("valid" convolution), so
no padding convention enters the values.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

# The kernel is truncated at this many standard deviations [1].
PSF_TRUNCATION_SIGMAS = 4.0


def psf_radius_px(sigma_px: float, truncation: float = PSF_TRUNCATION_SIGMAS) -> int:
    """Kernel radius r = ceil(truncation * sigma) [px] for a Gaussian PSF (a static Python int).

    Args:
        sigma_px: the largest sigma [px] the kernel is to serve, a Python float >= 0.
        truncation: the radius in standard deviations [1], > 0.

    Raises:
        ValueError: if sigma_px < 0 or is not finite, or truncation <= 0.

    >>> psf_radius_px(0.0), psf_radius_px(0.7), psf_radius_px(1.0)
    (0, 3, 4)
    """
    sigma_px = float(sigma_px)
    if not math.isfinite(sigma_px) or sigma_px < 0:
        raise ValueError(f"psf_radius_px: sigma_px must be a finite value >= 0 px, got {sigma_px}")
    if not truncation > 0:
        raise ValueError(f"psf_radius_px: truncation must be > 0 sigmas, got {truncation}")
    return int(math.ceil(truncation * sigma_px - 1e-12))


def gaussian_kernel(sigma_px, radius_px: int) -> Array:
    """The sampled, normalised Gaussian kernel of standard deviation sigma [px], shape (2 r + 1,).

    sigma = 0 gives the unit impulse. Differentiable in sigma (the gradient
    at sigma = 0 is 0, guarded with the double ``where``).
    """
    sigma = jnp.asarray(sigma_px)
    dtype = sigma.dtype if jnp.issubdtype(sigma.dtype, jnp.floating) else jnp.result_type(float)
    sigma = sigma.astype(dtype)
    offsets = jnp.asarray(np.arange(-radius_px, radius_px + 1), dtype)
    positive = sigma > 0
    safe = jnp.where(positive, sigma, 1.0)
    taps = jnp.exp(-0.5 * (offsets / safe) ** 2)
    taps = taps / jnp.sum(taps)
    impulse = (offsets == 0).astype(dtype)
    return jnp.where(positive, taps, impulse)


def gaussian_psf(image, sigma_px, margin_px: int) -> Array:
    """Blur an image with a Gaussian PSF and drop the margin.

    Args:
        image: values on the pixel grid, shape (..., H, W) (any quantity:
            radiance [W/(m^2 sr)], electrons [e-]); rendered with a margin of
            ``margin_px`` pixels on every side of the region wanted.
        sigma_px: the Gaussian's standard deviation sigma [px], scalar >= 0
            (traceable; differentiable).
        margin_px: the kernel radius r [px], a static Python int >= 0; use
            :func:`psf_radius_px` of the largest sigma expected.

    Returns:
        The blurred region, shape (..., H - 2 r, W - 2 r): output pixel (j, i)
        is the input pixel (j + r, i + r) blurred. sigma = 0 returns the
        input without its margin, unchanged.

    Raises:
        ValueError: if margin_px is not an int >= 0, or the image has fewer
            than 2 r + 1 rows or columns.
    """
    if not isinstance(margin_px, (int, np.integer)) or isinstance(margin_px, bool) or margin_px < 0:
        raise ValueError(f"gaussian_psf: margin_px must be an int >= 0 px, got {margin_px!r}")
    image = jnp.asarray(image)
    if image.ndim < 2:
        raise ValueError(f"gaussian_psf: image must have shape (..., H, W), got {image.shape}")
    r = int(margin_px)
    height, width = image.shape[-2:]
    if height < 2 * r + 1 or width < 2 * r + 1:
        raise ValueError(f"gaussian_psf: image of {height} x {width} px is too small for a margin of {r} px "
                         f"(needs at least {2 * r + 1} x {2 * r + 1})")
    dtype = jnp.result_type(image, sigma_px)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    image = image.astype(dtype)
    kernel = gaussian_kernel(jnp.asarray(sigma_px, dtype), r)
    rows = sum(kernel[k] * image[..., k:height - 2 * r + k, :] for k in range(2 * r + 1))
    return sum(kernel[k] * rows[..., :, k:width - 2 * r + k] for k in range(2 * r + 1))
