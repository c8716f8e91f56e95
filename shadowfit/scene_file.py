"""Scene files (the public API of :mod:`formats.scene_file`, re-exported) and the embedded default scene.

The parser and its validators live in :mod:`formats` (below ``fit``, ``data_synth`` and this
package, which all read scene files); this module keeps the names scripts import from
``shadowfit.scene_file`` and adds :func:`load_default_scene`, the command line's default.
"""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp

from formats.scene_file import (  # noqa: F401  (re-exported)
    DEFAULT_GRID,
    DEFAULT_RECEIVER,
    FORMAT_VERSION,
    POLYGON_TOLERANCE,
    UNIT_TOLERANCE,
    Grid,
    SceneError,
    grid_from_dict,
    load_scene,
    scene_from_dict,
    scene_to_dict,
)
from render.scene import Scene

__all__ = ["Grid", "SceneError", "grid_from_dict", "load_default_scene", "load_scene", "scene_from_dict",
           "scene_to_dict", "FORMAT_VERSION", "POLYGON_TOLERANCE", "UNIT_TOLERANCE"]

DEFAULT_SCENE_PATH = Path(__file__).resolve().parent / "data" / "default_scene.json"  # package data


def load_default_scene(dtype=jnp.float64) -> tuple[Scene, Grid]:
    """The embedded default scene ``shadowfit/data/default_scene.json``.

    A 0.5 m x 0.5 m rectangle light of radiance L = 100 W/(m^2 sr) centred
    1 m above the receiver z = 0 and facing down; receiver albedo 0.8 with a
    0.2 m x 0.2 m reference patch of albedo 0.95 at the origin; no occluders;
    a 128 x 128 grid over [-1.5, 1.5]^2 m.

    Args:
        dtype: floating dtype of every array in the scene.

    Returns:
        (scene, grid).
    """
    return load_scene(DEFAULT_SCENE_PATH, dtype)
