"""Printed ArUco markers on the receiver, rendered: the black cells as arrays for the renderer.

The layout format, its checks and geometry are :mod:`formats.marker_layout` (re-exported here);
this module turns a layout into the :class:`MarkerRaster` the supersampled path samples.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from formats.marker_layout import (  # noqa: F401  (the layout API, public here too)
    BORDER_CELLS,
    QUIET_ZONE_CELLS,
    DICTIONARY_PREFIX,
    CORNERS_AB,
    OVERLAP_TOLERANCE,
    MarkerPlacement,
    MarkerLayout,
    dictionary_names,
    aruco_dictionary,
    dictionary_size,
    marker_bitmap,
    corners_st,
    quiet_zone_st,
    layout_from_dict,
    check_on_receiver,
)


# --- the rendering's albedo ----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MarkerRaster:
    """The layout as arrays for the renderer (a pytree).

    Attributes:
        centers: marker centres (s, t) [m], (M, 2).
        cosines, sines: cos and sin of the rotations [1], (M,).
        half_side: h [m], scalar.
        cell: cell side [m], scalar.
        black: 1 on black cells, 0 on white, (M, n + 2, n + 2) (row 0 at +b).
        black_albedo: rho [1] of the printed black, scalar.
    """

    centers: jax.Array
    cosines: jax.Array
    sines: jax.Array
    half_side: jax.Array
    cell: jax.Array
    black: jax.Array
    black_albedo: jax.Array


jax.tree_util.register_dataclass(
    MarkerRaster, data_fields=["centers", "cosines", "sines", "half_side", "cell", "black", "black_albedo"],
    meta_fields=[])


def marker_raster(layout: MarkerLayout, dtype=jnp.float64) -> MarkerRaster:
    """The :class:`MarkerRaster` of a layout in float ``dtype``."""
    angles = np.radians([p.rotation_deg for p in layout.placements])
    return MarkerRaster(
        centers=jnp.asarray([p.center_st_m for p in layout.placements], dtype),
        cosines=jnp.asarray(np.cos(angles), dtype), sines=jnp.asarray(np.sin(angles), dtype),
        half_side=jnp.asarray(0.5 * layout.side_m, dtype), cell=jnp.asarray(layout.cell_m, dtype),
        black=jnp.asarray(np.stack([marker_bitmap(layout.dictionary, p.id) for p in layout.placements]), dtype),
        black_albedo=jnp.asarray(layout.black_albedo, dtype))


def black_at(raster: MarkerRaster, st) -> jax.Array:
    """Whether receiver points (s, t) [m], (..., 2), lie on a black cell of a marker; bool (...).

    A point on a cell boundary belongs to the cell below-right of it
    (floor of the cell coordinates); square boundaries count as inside, as
    for the patches (:func:`render.scene.albedo_at`).
    """
    rel = st[..., None, :] - raster.centers  # (..., M, 2)
    a = raster.cosines * rel[..., 0] + raster.sines * rel[..., 1]  # R(-rotation) (s, t)
    b = -raster.sines * rel[..., 0] + raster.cosines * rel[..., 1]
    cells = raster.black.shape[-1]
    inside = (jnp.abs(a) <= raster.half_side) & (jnp.abs(b) <= raster.half_side)
    column = jnp.clip(jnp.floor((a + raster.half_side) / raster.cell), 0, cells - 1).astype(jnp.int32)
    row = jnp.clip(jnp.floor((raster.half_side - b) / raster.cell), 0, cells - 1).astype(jnp.int32)
    marker = jnp.arange(raster.black.shape[0])
    black = raster.black[marker, row, column] > 0.5
    return jnp.any(inside & black, axis=-1)
