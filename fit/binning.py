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

import dataclasses

import jax.numpy as jnp
import numpy as np

from render.camera import pixel_to_receiver
from render.raytrace import visible
from render.scene import albedo_at, receiver_points


def straddling_blocks(capture, scenes) -> np.ndarray:
    """(P, ny, nx) bool: the binned values, per pose, whose block contains an edge.

    Points every half pixel over the block's square, its boundary included
    (the pixel centres, edges and corners), are classified by what they see
    (which reference patch, or the bare receiver, and whether the line of
    sight is clear); a block whose points disagree straddles an edge. An
    edge inside the square crosses between two of them unless it cuts off
    less than half a pixel's corner. All False for an unbinned capture.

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
    rows, columns = np.indices(shape)
    offsets = np.arange(2 * b + 1) * 0.5 - 0.5  # the block's pixel centres, edges and corners, every half pixel
    x = (columns * b)[..., None, None] + offsets[None, :]  # (ny, nx, 2b + 1, 2b + 1)
    y = (rows * b)[..., None, None] + offsets[:, None]
    homographies = capture.homographies
    out = []
    for p, scene in enumerate(scenes):
        receiver = scene.receiver
        count = receiver.patch_albedos.shape[0]
        labels = dataclasses.replace(receiver, albedo=jnp.asarray(-1.0, receiver.origin.dtype),
                                     patch_albedos=jnp.arange(count, dtype=receiver.origin.dtype))
        if homographies is None:
            _, points, hits = pixel_to_receiver(capture.camera, receiver, jnp.asarray(x), jnp.asarray(y))
            points = jnp.where(hits[..., None], points, receiver.origin)
            origin = jnp.broadcast_to(capture.camera.position, points.shape)
            seen = np.asarray(hits & visible(scene.occluders, origin, points))
        else:
            mapped = np.einsum("ij,...j->...i", homographies[p], np.stack([x, y, np.ones_like(x)], axis=-1))
            st = mapped[..., :2] / mapped[..., 2:]
            points = receiver_points(receiver, jnp.asarray(st[..., 0]), jnp.asarray(st[..., 1]))
            seen = np.ones(x.shape, bool)
        label = np.where(seen, np.asarray(albedo_at(labels, points)), -2.0).reshape(shape + (-1,))
        out.append(np.any(label != label[..., :1], axis=-1))
    return np.stack(out)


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
