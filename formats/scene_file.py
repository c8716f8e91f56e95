"""Scene files: JSON text to a validated :class:`render.scene.Scene` and a :class:`Grid`.

This is where user input is checked (the pytrees in :mod:`render.scene` are
check-free so that JAX can rebuild them with tracers). Every problem is a
:class:`SceneError` whose one-line message names the field path, the value
and the unit, e.g. ``light.size[0] must be > 0 m, got -0.01``.

Lengths are in metres [m], radiance L in W/(m^2 sr), intensity I in W/sr,
albedo rho is dimensionless. The format is documented in ``docs/scene.md``.
"""

from __future__ import annotations

import dataclasses
import numbers

import jax
import jax.numpy as jnp
import numpy as np

from render.scene import (
    BoxOccluder,
    DiskLight,
    PointLight,
    PolygonLight,
    PolygonOccluder,
    QuadOccluder,
    Receiver,
    RectLight,
    Scene,
    box_from_corners,
    receiver_points,
)
from formats import fields
from formats.fields import POLYGON_TOLERANCE, UNIT_TOLERANCE, SceneError

__all__ = ["Grid", "SceneError", "grid_from_dict", "load_scene", "scene_from_dict",
           "scene_to_dict",
           "FORMAT_VERSION", "POLYGON_TOLERANCE", "UNIT_TOLERANCE"]

FORMAT_VERSION = 1
DEFAULT_GRID = {"x_range": [-1.0, 1.0], "y_range": [-1.0, 1.0], "n": [64, 64]}  # m, m, count
DEFAULT_RECEIVER = {"origin": [0.0, 0.0, 0.0], "normal": [0.0, 0.0, 1.0], "u_axis": [1.0, 0.0, 0.0]}
BOX_CORNER_KEYS = ("min", "max")  # axis-aligned box
BOX_FRAME_KEYS = ("center", "normal", "u_axis", "size")  # oriented box

RADIANCE_UNIT = "W/(m^2 sr)"
INTENSITY_UNIT = "W/sr"

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class Grid:
    """A regular grid of cell centres on the receiver plane.

    Attributes:
        x_range: (x0, x1) [m], receiver-plane s extent, x0 < x1.
        y_range: (y0, y1) [m], receiver-plane t extent, y0 < y1.
        n: (nx, ny), number of cells along s and t.
    """

    x_range: tuple[float, float]
    y_range: tuple[float, float]
    n: tuple[int, int]

    def coordinates(self, dtype=jnp.float64) -> tuple[Array, Array]:
        """Cell-centre coordinates on the receiver plane.

        Args:
            dtype: floating dtype of the result.

        Returns:
            (x, y): x [m], shape (nx,), with x[i] = x0 + (i + 0.5)(x1 - x0)/nx,
            and y [m], shape (ny,), with y[j] = y0 + (j + 0.5)(y1 - y0)/ny.
        """
        (x0, x1), (y0, y1), (nx, ny) = self.x_range, self.y_range, self.n
        x = x0 + (np.arange(nx) + 0.5) * (x1 - x0) / nx
        y = y0 + (np.arange(ny) + 0.5) * (y1 - y0) / ny
        return jnp.asarray(x, dtype), jnp.asarray(y, dtype)

    def points(self, receiver: Receiver) -> Array:
        """World points [m] of the cell centres, shape (ny, nx, 3), indexed [j, i].

        Point [j, i] lies at receiver-plane coordinates (x[i], y[j]) of
        :meth:`coordinates`, so rows follow y and columns follow x. The dtype
        is that of ``receiver.origin``.
        """
        x, y = self.coordinates(receiver.origin.dtype)
        s, t = jnp.meshgrid(x, y, indexing="xy")
        return receiver_points(receiver, s, t)


def load_scene(path, dtype=jnp.float64) -> tuple[Scene, Grid]:
    """Read and validate a scene JSON file.

    Args:
        path: path of the JSON file.
        dtype: floating dtype of every array in the scene (float64 needs
            ``jax_enable_x64``).

    Returns:
        (scene, grid).

    Raises:
        SceneError: the file is missing, unreadable, not valid JSON (the
            message gives line and column) or not a valid scene. Messages
            start with the file name.
    """
    data = fields.read_json(path, "scene")
    try:
        return scene_from_dict(data, dtype)
    except SceneError as error:
        raise SceneError(f"{path}: {error}") from None


def scene_from_dict(data, dtype=jnp.float64) -> tuple[Scene, Grid]:
    """Validate a parsed scene description and build the scene pytree.

    Args:
        data: the scene as parsed JSON (dicts, lists, numbers, strings).
        dtype: floating dtype of every array in the scene (float64 needs
            ``jax_enable_x64``).

    Returns:
        (scene, grid). Normals are normalised and u axes orthonormalised
        after the tolerance checks.

    Raises:
        SceneError: naming the first offending field, its value and unit.
        ValueError: ``dtype`` is not floating or is unavailable (float64
            without ``jax_enable_x64``).
    """
    dtype = _checked_dtype(dtype)
    fields.object_keys(data, "scene", required=("light", "receiver"),
                       optional=("description", "format_version", "occluders", "grid"))
    if "description" in data and not isinstance(data["description"], str):
        raise SceneError(f"description must be a string, got {fields.show(data['description'])}")
    if "format_version" in data:
        version = data["format_version"]
        if isinstance(version, bool) or not isinstance(version, int) or version != FORMAT_VERSION:
            raise SceneError(f"format_version must be {FORMAT_VERSION}, got {fields.show(version)}")
    light = _light(data["light"], "light", dtype)
    receiver = _receiver(data["receiver"], "receiver", dtype)
    occluders = tuple(
        _occluder(item, f"occluders[{k}]", dtype)
        for k, item in enumerate(fields.list_of(data.get("occluders", []), "occluders"))
    )
    grid = grid_from_dict(data.get("grid", {}), "grid")
    return Scene(light=light, receiver=receiver, occluders=occluders), grid


def grid_from_dict(data, path="grid") -> Grid:
    """Validate a grid description ``{"x_range", "y_range", "n"}`` (each optional).

    Args:
        data: dict with x_range [x0, x1] [m], y_range [y0, y1] [m], n [nx, ny].
            Missing keys take the defaults x_range = y_range = [-1, 1] m, n = [64, 64].
        path: name of the dict in error messages.

    Returns:
        The grid.

    Raises:
        SceneError: ranges not increasing or not finite, counts not positive integers.
    """
    fields.object_keys(data, path, required=(), optional=tuple(DEFAULT_GRID))
    merged = {**DEFAULT_GRID, **data}
    ranges = []
    for key in ("x_range", "y_range"):
        lo, hi = fields.vector(merged[key], f"{path}.{key}", 2, "m")
        if not lo < hi:
            raise SceneError(
                f"{path}.{key} must be increasing ({key[0]}0 < {key[0]}1) in m, got {fields.show(merged[key])}"
            )
        ranges.append((float(lo), float(hi)))
    counts = fields.sequence(merged["n"], f"{path}.n", 2, "integers")
    for k, count in enumerate(counts):
        if isinstance(count, bool) or not isinstance(count, numbers.Integral) or count <= 0:
            raise SceneError(f"{path}.n[{k}] must be a positive integer, got {fields.show(count)}")
    return Grid(x_range=ranges[0], y_range=ranges[1], n=(int(counts[0]), int(counts[1])))


# --- lights, receiver, occluders -------------------------------------------------


def _light(data, path, dtype):
    shapes = {"rect": _rect_light, "disk": _disk_light, "polygon": _polygon_light, "point": _point_light}
    return _by_kind(data, path, "shape", shapes, dtype)


def _by_kind(data, path, key, parsers, dtype):
    """Parse an object with the parser its ``key`` ("shape", "type") names."""
    if not isinstance(data, dict):
        raise SceneError(f"{path} must be a JSON object, got {fields.show(data)}")
    if key not in data:
        raise SceneError(f"{path}.{key} is required; one of {', '.join(parsers)}")
    kind = data[key]
    if not isinstance(kind, str) or kind not in parsers:
        raise SceneError(f"{path}.{key} must be one of {', '.join(parsers)}, got {fields.show(kind)}")
    return parsers[kind](data, path, dtype)


def _rect_light(data, path, dtype):
    fields.object_keys(data, path, required=("shape", "center", "normal", "u_axis", "size", "radiance"))
    center, normal, u_axis, size = _rectangle(data, path)
    return RectLight(
        center=_array(center, dtype), normal=_array(normal, dtype), u_axis=_array(u_axis, dtype),
        size=_array(size, dtype), radiance=_array(_radiance(data, path), dtype),
    )


def _disk_light(data, path, dtype):
    fields.object_keys(data, path, required=("shape", "center", "normal", "radius", "radiance"))
    return DiskLight(
        center=_array(fields.vector(data["center"], f"{path}.center", 3, "m"), dtype),
        normal=_array(fields.unit_vector(data["normal"], f"{path}.normal"), dtype),
        radius=_array(fields.positive(data["radius"], f"{path}.radius", "m"), dtype),
        radiance=_array(_radiance(data, path), dtype),
    )


def _polygon_light(data, path, dtype):
    fields.object_keys(data, path, required=("shape", "vertices", "radiance"), optional=("normal",))
    vertices = fields.polygon_vertices(data["vertices"], f"{path}.vertices")
    normal = fields.unit_vector(data["normal"], f"{path}.normal") if "normal" in data else None
    fields.check_convex_polygon(vertices, f"{path}.vertices", normal, f"{path}.normal")
    return PolygonLight(vertices=_array(vertices, dtype), radiance=_array(_radiance(data, path), dtype))


def _point_light(data, path, dtype):
    fields.object_keys(data, path, required=("shape", "position", "intensity"))
    return PointLight(
        position=_array(fields.vector(data["position"], f"{path}.position", 3, "m"), dtype),
        intensity=_array(fields.nonnegative(data["intensity"], f"{path}.intensity", INTENSITY_UNIT), dtype),
    )


def _receiver(data, path, dtype):
    fields.object_keys(data, path, required=("albedo",), optional=("origin", "normal", "u_axis", "patches"))
    merged = {**DEFAULT_RECEIVER, **data}
    origin = fields.vector(merged["origin"], f"{path}.origin", 3, "m")
    normal = fields.unit_vector(merged["normal"], f"{path}.normal")
    u_path = f"{path}.u_axis" if "u_axis" in data else f"{path}.u_axis (default [1, 0, 0])"
    u_axis = fields.u_axis(merged["u_axis"], u_path, normal, f"{path}.normal")
    albedo = fields.albedo(data["albedo"], f"{path}.albedo")
    listed = fields.list_of(data.get("patches", []), f"{path}.patches")
    patches = [_patch(p, f"{path}.patches[{k}]") for k, p in enumerate(listed)]
    centers = np.array([p[0] for p in patches]).reshape(-1, 2)
    sizes = np.array([p[1] for p in patches]).reshape(-1, 2)
    albedos = np.array([p[2] for p in patches]).reshape(-1)
    return Receiver(
        origin=_array(origin, dtype), normal=_array(normal, dtype), u_axis=_array(u_axis, dtype),
        albedo=_array(albedo, dtype), patch_centers=_array(centers, dtype),
        patch_sizes=_array(sizes, dtype), patch_albedos=_array(albedos, dtype),
    )


def _patch(data, path):
    fields.object_keys(data, path, required=("center", "size", "albedo"))
    center = fields.vector(data["center"], f"{path}.center", 2, "m")
    size = fields.positive_vector(data["size"], f"{path}.size", 2, "m")
    return center, size, fields.albedo(data["albedo"], f"{path}.albedo")


def _occluder(data, path, dtype):
    kinds = {"quad": _quad_occluder, "polygon": _polygon_occluder, "box": _box_occluder}
    return _by_kind(data, path, "type", kinds, dtype)


def _quad_occluder(data, path, dtype):
    fields.object_keys(data, path, required=("type", "center", "normal", "u_axis", "size"))
    center, normal, u_axis, size = _rectangle(data, path)
    return QuadOccluder(center=_array(center, dtype), normal=_array(normal, dtype),
                        u_axis=_array(u_axis, dtype), size=_array(size, dtype))


def _polygon_occluder(data, path, dtype):
    fields.object_keys(data, path, required=("type", "vertices"))
    vertices = fields.polygon_vertices(data["vertices"], f"{path}.vertices")
    fields.check_convex_polygon(vertices, f"{path}.vertices")  # either orientation: opaque, no front side
    return PolygonOccluder(vertices=_array(vertices, dtype))


def _box_occluder(data, path, dtype):
    """Axis-aligned ``{min, max}`` or oriented ``{center, normal, u_axis, size}``;
    the first form-specific key in the object picks the form."""
    form_keys = [key for key in data if key in BOX_CORNER_KEYS + BOX_FRAME_KEYS]
    if not form_keys:
        raise SceneError(f"{path} (box) needs either min and max, or center, normal, u_axis and size")
    corners = form_keys[0] in BOX_CORNER_KEYS
    chosen, other = (BOX_CORNER_KEYS, BOX_FRAME_KEYS) if corners else (BOX_FRAME_KEYS, BOX_CORNER_KEYS)
    for key in form_keys:
        if key in other:
            raise SceneError(
                f"{path}.{key} cannot be combined with {path}.{form_keys[0]} (a box is given by either "
                f"min and max, or center, normal, u_axis and size), got {fields.show(data[key])}"
            )
    fields.object_keys(data, path, required=("type",) + chosen)
    return (_axis_aligned_box if corners else _oriented_box)(data, path, dtype)


def _oriented_box(data, path, dtype):
    center, normal, u_axis = _frame(data, path)
    size = fields.positive_vector(data["size"], f"{path}.size", 3, "m")
    axes = np.stack([u_axis, np.cross(normal, u_axis), normal])  # rows u, v = n x u, n: right-handed
    return BoxOccluder(center=_array(center, dtype), axes=_array(axes, dtype), size=_array(size, dtype))


def _axis_aligned_box(data, path, dtype):
    low = fields.vector(data["min"], f"{path}.min", 3, "m")
    high = fields.vector(data["max"], f"{path}.max", 3, "m")
    for k in range(3):
        if not low[k] < high[k]:
            raise SceneError(
                f"{path}.min[{k}] must be < {path}.max[{k}] = {fields.show(data['max'][k])} m, "
                f"got {fields.show(data['min'][k])}"
            )
    return box_from_corners(_array(low, dtype), _array(high, dtype))


def _frame(data, path):
    """Centre [m], unit normal, unit u axis orthogonal to it (rectangles and oriented boxes)."""
    center = fields.vector(data["center"], f"{path}.center", 3, "m")
    normal = fields.unit_vector(data["normal"], f"{path}.normal")
    u_axis = fields.u_axis(data["u_axis"], f"{path}.u_axis", normal, f"{path}.normal")
    return center, normal, u_axis


def _rectangle(data, path):
    """Centre [m], unit normal, unit u axis orthogonal to it, positive size [w, h] [m]."""
    center, normal, u_axis = _frame(data, path)
    size = fields.positive_vector(data["size"], f"{path}.size", 2, "m")
    return center, normal, u_axis, size


def _radiance(data, path):
    return fields.nonnegative(data["radiance"], f"{path}.radiance", RADIANCE_UNIT)


def _array(value, dtype):
    return jnp.asarray(np.asarray(value, dtype=np.float64), dtype=dtype)


def _checked_dtype(dtype):
    dtype = np.dtype(dtype)
    if not np.issubdtype(dtype, np.floating):
        raise ValueError(f"dtype must be a floating dtype, got {dtype}")
    if jax.dtypes.canonicalize_dtype(dtype) != dtype:
        raise ValueError(f"dtype {dtype} needs jax_enable_x64 = True; enable it or pass dtype=jnp.float32")
    return dtype


def scene_to_dict(scene: Scene) -> dict:
    """The scene-file dictionary of a scene: the inverse of :func:`scene_from_dict`.

    Boxes are written in the oriented form (center, normal = third axis,
    u_axis = first axis, size); values are plain Python floats (float64
    precision), so ``scene_from_dict(scene_to_dict(s))`` rebuilds ``s``. No
    grid is written.

    Args:
        scene: a scene with concrete (non-traced) arrays.

    Returns:
        dict with keys format_version, light, receiver, occluders.
    """
    return {
        "format_version": FORMAT_VERSION,
        "light": _light_to_dict(scene.light),
        "receiver": _receiver_to_dict(scene.receiver),
        "occluders": [_occluder_to_dict(o) for o in scene.occluders],
    }


def _plain(value):
    """A concrete array as nested Python floats (a 0-d array as one float)."""
    return np.asarray(value, dtype=np.float64).tolist()


def _light_to_dict(light) -> dict:
    if isinstance(light, RectLight):
        return {"shape": "rect", "center": _plain(light.center), "normal": _plain(light.normal),
                "u_axis": _plain(light.u_axis), "size": _plain(light.size), "radiance": _plain(light.radiance)}
    if isinstance(light, DiskLight):
        return {"shape": "disk", "center": _plain(light.center), "normal": _plain(light.normal),
                "radius": _plain(light.radius), "radiance": _plain(light.radiance)}
    if isinstance(light, PolygonLight):
        return {"shape": "polygon", "vertices": _plain(light.vertices), "radiance": _plain(light.radiance)}
    if isinstance(light, PointLight):
        return {"shape": "point", "position": _plain(light.position), "intensity": _plain(light.intensity)}
    raise TypeError(f"unknown light type {type(light).__name__}")


def _receiver_to_dict(receiver: Receiver) -> dict:
    patches = [
        {"center": c, "size": s, "albedo": a}
        for c, s, a in zip(_plain(receiver.patch_centers), _plain(receiver.patch_sizes),
                           _plain(receiver.patch_albedos))
    ]
    return {"origin": _plain(receiver.origin), "normal": _plain(receiver.normal),
            "u_axis": _plain(receiver.u_axis), "albedo": _plain(receiver.albedo), "patches": patches}


def _occluder_to_dict(occluder) -> dict:
    if isinstance(occluder, QuadOccluder):
        return {"type": "quad", "center": _plain(occluder.center), "normal": _plain(occluder.normal),
                "u_axis": _plain(occluder.u_axis), "size": _plain(occluder.size)}
    if isinstance(occluder, PolygonOccluder):
        return {"type": "polygon", "vertices": _plain(occluder.vertices)}
    if isinstance(occluder, BoxOccluder):
        axes = _plain(occluder.axes)
        return {"type": "box", "center": _plain(occluder.center), "normal": axes[2], "u_axis": axes[0],
                "size": _plain(occluder.size)}
    raise TypeError(f"unknown occluder type {type(occluder).__name__}")
