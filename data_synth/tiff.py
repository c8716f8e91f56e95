"""Linear 16-bit TIFF output of a frame, for viewing and for tools without DNG support.

The file is an uncompressed baseline TIFF written by tifffile: a CFA mosaic
(H, W) as one grey channel, or a demosaicked frame (H, W, 3) as RGB. No
DateTime, no JSON description and a fixed Software tag are written, so the
same array always gives the same bytes. Values are stored as given [DN]; no
gamma, no scaling.
"""

from __future__ import annotations

import os

import numpy as np
import tifffile

SOFTWARE = "shadowfit"
RGB_CHANNELS = 3


def write_linear_tiff(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write a linear uint16 frame as an uncompressed TIFF.

    Args:
        path: destination file; overwritten if it exists (plain write, not
            atomic).
        image: samples [DN], uint16, shape (H, W) (a CFA mosaic, written
            grey) or (H, W, 3) (RGB, written chunky).

    Raises:
        ValueError: if ``image`` is not uint16 of shape (H, W) or (H, W, 3).
    """
    _check_image(image, "image")
    photometric = "minisblack" if image.ndim == 2 else "rgb"
    tifffile.imwrite(
        os.fspath(path),
        np.ascontiguousarray(image),
        photometric=photometric,
        planarconfig="contig" if image.ndim == 3 else None,
        compression=None,
        metadata=None,
        datetime=None,
        software=SOFTWARE,
    )


def read_linear_tiff(path: str | os.PathLike) -> np.ndarray:
    """Read a frame written by :func:`write_linear_tiff`.

    Args:
        path: TIFF file.

    Returns:
        Samples [DN], uint16, shape (H, W) or (H, W, 3).

    Raises:
        ValueError: if the file does not hold a uint16 (H, W) or (H, W, 3) image.
    """
    image = tifffile.imread(os.fspath(path))
    _check_image(image, f"TIFF {os.fspath(path)!r}")
    return image


def _check_image(image, name):
    """Raise ValueError unless ``image`` is uint16 of shape (H, W) or (H, W, 3)."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{name} must be a numpy.ndarray, got {type(image).__name__}")
    shape_ok = (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == RGB_CHANNELS)) and min(
        image.shape[:2], default=0
    ) >= 1
    if image.dtype != np.uint16 or not shape_ok:
        raise ValueError(
            f"{name} must be uint16 of shape (H, W) or (H, W, 3), got shape {image.shape} {image.dtype}"
        )
