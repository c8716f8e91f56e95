"""Bayer colour-filter arrays: which colour channel each raw pixel records.

A pattern names the top-left 2 x 2 cell row by row ("RGGB": R at (0, 0),
G at (0, 1) and (1, 0), B at (1, 1)); the cell repeats over the frame.
Channel indices are 0, 1, 2 for R, G, B (:data:`render.sensor.CHANNELS`),
the CFAPattern codes of TIFF/EP and DNG.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

CFA_PATTERNS = ("RGGB", "BGGR", "GRBG", "GBRG")
_CHANNEL_INDEX = {"R": 0, "G": 1, "B": 2}


def cfa_cell(pattern: str) -> np.ndarray:
    """The 2 x 2 cell of channel indices of a pattern, shape (2, 2), int.

    Raises:
        ValueError: an unknown pattern.
    """
    if pattern not in CFA_PATTERNS:
        raise ValueError(f"cfa_pattern must be one of {', '.join(CFA_PATTERNS)}, got {pattern!r}")
    return np.array([_CHANNEL_INDEX[c] for c in pattern], dtype=np.int32).reshape(2, 2)


def cfa_channels(pattern: str, shape) -> np.ndarray:
    """Channel index (0, 1, 2 = R, G, B) of every pixel of a frame.

    Args:
        pattern: one of :data:`CFA_PATTERNS`.
        shape: (height, width) of the raw frame [px], both even.

    Returns:
        int32 array of shape ``shape``.
    """
    height, width = shape
    if height % 2 or width % 2:
        raise ValueError(f"a Bayer frame needs an even height and width, got {height} x {width} px")
    return np.tile(cfa_cell(pattern), (height // 2, width // 2))


def mosaic(channel_images, pattern: str):
    """Sample a 3-channel image through the colour-filter array.

    Args:
        channel_images: per-channel values, shape (3, H, W) (R, G, B).
        pattern: one of :data:`CFA_PATTERNS`.

    Returns:
        The mosaic, shape (H, W): pixel (j, i) holds channel
        ``cfa_channels(pattern, (H, W))[j, i]`` of ``channel_images``.
    """
    channel_images = jnp.asarray(channel_images)
    index = jnp.asarray(cfa_channels(pattern, channel_images.shape[1:]))
    return jnp.take_along_axis(channel_images, index[None], axis=0)[0]


def cfa_planes(raw) -> jnp.ndarray:
    """Split a mosaic into its four 2 x 2-cell positions (the sub-images).

    Args:
        raw: mosaic, shape (..., H, W), H and W even.

    Returns:
        shape (..., 4, H/2, W/2); plane k holds cell position (k // 2, k % 2),
        whose channel is ``cfa_cell(pattern).ravel()[k]``.
    """
    raw = jnp.asarray(raw)
    planes = [raw[..., r::2, c::2] for r in (0, 1) for c in (0, 1)]
    return jnp.stack(planes, axis=-3)
