"""Which binned blocks the footprint model describes: those without an edge inside.

A binned value is modelled as the block's summed response times the radiance averaged over a
square footprint as wide as the block, centred at the block's response-weighted centre
(:func:`fit.capture_file.binned`, :class:`fit.model.Measurement`). That is exact to first order
and accurate to second order where the radiance is smooth over the block, and wrong by a finite
amount where the block straddles an edge: a reference patch's border (the albedo jumps) or, with
the camera mapping, an occluder's silhouette (the view is blocked on one side), because the
block's pixels count with their colour channels' responses. Such blocks are left out of the fit.
Soft shadows need no care: the irradiance is continuous.
"""

from __future__ import annotations

import jax
import numpy as np

from fit import evaluate
from render.measurement import footprint_edges


def straddling_blocks(capture, scenes) -> np.ndarray:
    """(P, ny, nx) bool: the binned values, per pose, whose block an edge crosses.

    An edge crosses a block where a reference patch, or with the camera mapping an occluder's
    silhouette, covers part of the block's square but neither none nor all of it
    (:func:`render.measurement.footprint_edges`: exact polygon coverage, no sampling). All False
    for an unbinned capture.

    Such blocks are left out although the footprint model would treat their
    coverage exactly: a block's value weights its pixels by their colour
    channels' responses, so an edge in one pixel of the block counts with
    that channel's weight, not the block's mean.

    Args:
        capture: a :class:`fit.capture_file.Capture`.
        scenes: every pose's scene (patch geometry and occluders as fitted:
            neither is a fit parameter).
    """
    b = capture.binning
    shape = capture.x_px.shape
    if b == 1:
        return np.zeros((len(scenes),) + shape, bool)
    # the blocks' squares: b raw pixels wide, centred on the block's geometric centre
    rows, columns = np.indices(shape)
    x_center, y_center = columns * b + 0.5 * (b - 1), rows * b + 0.5 * (b - 1)
    return np.stack([evaluate.map_values(capture, p, lambda camera, x, y, homography, shape, scene=scene: _edges(
        scene, camera, x, y, float(b), homography, shape), (x_center, y_center)) for p, scene in enumerate(scenes)])


@jax.jit
def _edges(scene, camera, x, y, width_px, homography, shape=None):
    return footprint_edges(scene, camera, x, y, width_px, homography, shape)


# Values rendered per model evaluation (poses x values per pose) up to which a fit runs unbinned when
# the binning is "auto": about 3 s per residual and 14 s per normal-equation evaluation of the
# footprint model with an occluder on a 2-core CPU (measured on the default capture binned 8 x 8,
# 12 poses of 12 288 values: bench/default_capture_fit.py).
AUTO_RENDERED_VALUES = 160_000


def auto_binning(shape, poses: int, budget: int = AUTO_RENDERED_VALUES) -> int:
    """The binning b of ``--binning auto``: 1 when ``poses`` x ny x nx values are within ``budget``,
    else the smallest even b with poses x (ny // b) x (nx // b) within it (never wider than the frame).

    Args:
        shape: (ny, nx) of the unbinned frame [px].
        poses: poses fitted (each is its own rendering of every value).
        budget: values rendered per model evaluation.
    """
    ny, nx = (int(v) for v in shape)
    if poses * ny * nx <= budget:
        return 1
    b = 2
    while poses * (ny // b) * (nx // b) > budget and b + 2 <= min(ny, nx):
        b += 2
    return b
