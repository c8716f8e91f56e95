"""Typed readers and geometry checks for scene-file fields.

Each reader takes a parsed JSON value and its field path (``light.size``) and
returns a checked float or NumPy array, or raises :class:`SceneError` with a
one-line message naming the path, the value and the unit.
"""

from __future__ import annotations

import json
import math
import numbers
from pathlib import Path

import numpy as np

UNIT_TOLERANCE = 1e-6  # [1], allowed | |n| - 1 | of unit vectors and |u.n| of axes
POLYGON_TOLERANCE = 1e-9  # [1], relative to the polygon's size (planarity, repeats, collinearity)


class SceneError(ValueError):
    """A scene file or scene dictionary is malformed; the message is one line."""


def read_json(path, what: str, error=SceneError):
    """Parse a JSON file, refusing repeated keys.

    Args:
        path: the file.
        what: what the file holds, for messages ("scene", "plan").
        error: the exception type to raise (a SceneError subclass).

    Raises:
        error: the file is missing or unreadable, or not valid JSON (with
            line and column); messages name the file.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise error(f"{what} file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as problem:
        raise error(f"cannot read {what} file {path}: {problem}") from None
    try:
        return json.loads(text, object_pairs_hook=_unique_keys)
    except json.JSONDecodeError as problem:
        raise error(f"{path}: invalid JSON at line {problem.lineno}, column {problem.colno}: {problem.msg}") from None
    except SceneError as problem:
        raise error(f"{path}: {problem}") from None


def _unique_keys(pairs):
    """JSON object hook that refuses repeated keys (json would keep the last silently)."""
    data = {}
    for key, value in pairs:
        if key in data:
            raise SceneError(f"duplicate key {show(key)} in a JSON object")
        data[key] = value
    return data


# --- polygon geometry ------------------------------------------------------------


def polygon_vertices(value, path):
    """A list of at least 3 vertices, each a list of 3 finite numbers in m, as a
    float64 array of shape (K, 3). Only the reading: the geometry is checked by
    :func:`check_convex_polygon`."""
    items = list_of(value, path)
    if len(items) < 3:
        raise SceneError(f"{path} must have at least 3 vertices, got {len(items)}")
    return np.stack([vector(v, f"{path}[{k}]", 3, "m") for k, v in enumerate(items)])


def check_convex_polygon(vertices, path, normal=None, normal_path=None):
    """Check that vertices form a planar, strictly convex, simple polygon.

    Args:
        vertices: vertex positions [m], shape (K, 3), K >= 3.
        path: field path of the vertex list, for messages.
        normal: unit emitting normal [1], shape (3,), that the vertex order
            must be counter-clockwise about (right-hand rule); None accepts
            either orientation (occluders, or lights whose right-hand rule
            defines the normal).
        normal_path: field path of ``normal``, for messages (unused when
            ``normal`` is None).

    Raises:
        SceneError: repeated vertices, a vertex farther than
            POLYGON_TOLERANCE x size from the best-fit plane (size: the
            largest vertex distance from the centroid), a vertex collinear
            with its neighbours, zero area, a reflex turn, a vertex order
            that winds more than once, or an order clockwise about (or a
            ``normal`` not perpendicular to) the polygon.
    """
    with np.errstate(all="ignore"):  # vertex spreads that overflow (1e300 m) give inf, refused below
        _check_convex_polygon(vertices, path, normal, normal_path)


def _check_convex_polygon(vertices, path, normal, normal_path):
    relative = vertices - vertices.mean(axis=0)  # m, from the centroid
    scale = float(np.max(np.linalg.norm(relative, axis=1)))  # m, the polygon's size
    if not np.isfinite(scale):
        raise SceneError(f"{path} must span a representable size, got a vertex {scale:.3g} m from the centroid")
    shape = relative / scale if scale > 0.0 else relative  # [1], scale-free: all tolerances are relative
    for a in range(len(shape)):
        for b in range(a + 1, len(shape)):
            if np.linalg.norm(shape[a] - shape[b]) <= POLYGON_TOLERANCE:
                raise SceneError(f"{path}[{b}] repeats {path}[{a}], got {show(vertices[b].tolist())} m")
    plane_normal = np.linalg.svd(shape)[2][-1]
    distance = np.abs(shape @ plane_normal)  # [1], in units of the size
    if distance.max() > POLYGON_TOLERANCE:
        k = int(np.argmax(distance))
        raise SceneError(
            f"{path} must be planar (distance from the best-fit plane <= {tolerance_text(POLYGON_TOLERANCE)} "
            f"x size = {POLYGON_TOLERANCE * scale:.3g} m), got {path}[{k}] at {distance[k] * scale:.3g} m"
        )
    before = shape - np.roll(shape, 1, axis=0)  # edge into vertex k
    after = np.roll(shape, -1, axis=0) - shape  # edge out of vertex k
    turn = np.cross(before, after)
    sine = np.linalg.norm(turn, axis=1) / (np.linalg.norm(before, axis=1) * np.linalg.norm(after, axis=1))
    if sine.min() <= POLYGON_TOLERANCE:
        k = int(np.argmin(sine))
        raise SceneError(
            f"{path}[{k}] is collinear with its neighbours (degenerate polygon), got {show(vertices[k].tolist())} m"
        )
    area_vector = 0.5 * np.sum(np.cross(shape, np.roll(shape, -1, axis=0)), axis=0)  # [1], Newell, in size^2
    area = float(np.linalg.norm(area_vector))
    if area <= POLYGON_TOLERANCE:
        raise SceneError(
            f"{path} enclose no area (self-intersecting polygon), got area {area * scale**2:.3g} m^2"
        )
    rhr_normal = area_vector / area
    signed = turn @ rhr_normal
    if signed.min() <= 0.0:
        k = int(np.argmin(signed))
        raise SceneError(
            f"{path} must form a convex polygon, got a reflex turn at {path}[{k}] = {show(vertices[k].tolist())} m"
        )
    winding = np.sum(np.arctan2(signed, np.sum(before * after, axis=1))) / (2.0 * math.pi)
    if round(winding) != 1:
        raise SceneError(f"{path} must form a simple polygon, got a vertex order that winds {winding:.3g} times")
    if normal is not None:
        rhr = show((np.round(rhr_normal, 9) + 0.0).tolist())  # + 0.0 turns -0.0 into 0.0
        if normal @ rhr_normal < 0.0:
            raise SceneError(
                f"{path} must be counter-clockwise about {normal_path}, got clockwise "
                f"(the right-hand rule gives {rhr}, {normal_path} is {show(normal.tolist())})"
            )
        misalignment = float(np.linalg.norm(np.cross(normal, rhr_normal)))
        if misalignment > UNIT_TOLERANCE:
            raise SceneError(
                f"{normal_path} must be perpendicular to the polygon "
                f"(|n x n_rhr| <= {tolerance_text(UNIT_TOLERANCE)}), "
                f"got {show(normal.tolist())} vs right-hand-rule normal {rhr} (|n x n_rhr| = {misalignment:.3g})"
            )


# --- typed field readers ---------------------------------------------------------


def object_keys(data, path, required, optional=()):
    """Check that ``data`` is a dict holding every ``required`` key and no unknown key."""
    if not isinstance(data, dict):
        raise SceneError(f"{path} must be a JSON object, got {show(data)}")
    allowed = set(required) | set(optional)
    for key in data:
        if key not in allowed:
            raise SceneError(f"{path}: unknown key {show(key)}; allowed keys: {', '.join(sorted(allowed))}")
    for key in required:
        if key not in data:
            raise SceneError(f"{path}.{key} is required")


def list_of(value, path):
    """``value`` itself, checked to be a JSON list."""
    if not isinstance(value, list):
        raise SceneError(f"{path} must be a list, got {show(value)}")
    return value


def sequence(value, path, length, what):
    """``value`` as a list, checked to have ``length`` items (``what`` describes them)."""
    if not isinstance(value, (list, tuple)) or len(value) != length:
        raise SceneError(f"{path} must be a list of {length} {what}, got {show(value)}")
    return list(value)


def number(value, path, unit):
    """A finite real number in ``unit`` as float; bools, NaN and infinities are rejected."""
    unit_text = f" in {unit}" if unit else ""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise SceneError(f"{path} must be a number{unit_text}, got {show(value)}")
    if not math.isfinite(value):
        raise SceneError(f"{path} must be finite{unit_text}, got {show(value)}")
    return float(value)


def vector(value, path, length, unit):
    """A list of ``length`` finite numbers in ``unit``, as a float64 array."""
    items = sequence(value, path, length, f"numbers in {unit}")
    return np.array([number(v, f"{path}[{k}]", unit) for k, v in enumerate(items)])


def positive(value, path, unit):
    """A number > 0 in ``unit``."""
    x = number(value, path, unit)
    if not x > 0.0:
        raise SceneError(f"{path} must be > 0 {unit}, got {show(value)}")
    return x


def positive_vector(value, path, length, unit):
    """A list of ``length`` numbers, each > 0 in ``unit``, as a float64 array."""
    items = sequence(value, path, length, f"numbers in {unit}")
    return np.array([positive(v, f"{path}[{k}]", unit) for k, v in enumerate(items)])


def nonnegative(value, path, unit):
    """A number >= 0 in ``unit``."""
    x = number(value, path, unit)
    if x < 0.0:
        raise SceneError(f"{path} must be >= 0 {unit}, got {show(value)}")
    return x


def albedo(value, path):
    """An albedo rho [1] in [0, 1]."""
    x = number(value, path, "")
    if not 0.0 <= x <= 1.0:
        raise SceneError(f"{path} must be in [0, 1], got {show(value)}")
    return x


def unit_vector(value, path):
    """A 3-vector of norm 1 within UNIT_TOLERANCE, returned normalised."""
    direction = vector(value, path, 3, "1")
    with np.errstate(over="ignore"):  # |n| of absurd components overflows to inf, which is refused
        norm = float(np.linalg.norm(direction))
    if not abs(norm - 1.0) <= UNIT_TOLERANCE:
        raise SceneError(
            f"{path} must be a unit vector (|n| = 1 within {tolerance_text(UNIT_TOLERANCE)}), "
            f"got {show(value)} (|n| = {norm:.9g})"
        )
    return direction / norm


def u_axis(value, path, normal, normal_path):
    """A unit 3-vector orthogonal to the unit ``normal`` within UNIT_TOLERANCE, returned
    orthonormalised (Gram-Schmidt)."""
    direction = unit_vector(value, path)
    dot = float(direction @ normal)
    if abs(dot) > UNIT_TOLERANCE:
        raise SceneError(
            f"{path} must be orthogonal to {normal_path} (|u.n| <= {tolerance_text(UNIT_TOLERANCE)}), "
            f"got {show(value)} (u.n = {dot:.9g})"
        )
    direction = direction - dot * normal
    return direction / np.linalg.norm(direction)


def tolerance_text(value):
    """A tolerance as the docs write it: 1e-6 rather than 1e-06."""
    return f"{value:g}".replace("e-0", "e-")


def show(value, limit=80):
    """Compact one-line rendering of a user value for error messages."""
    if isinstance(value, float):
        text = repr(value)
    elif isinstance(value, str):
        text = json.dumps(value)
    elif isinstance(value, (list, tuple)):
        text = "[" + ", ".join(show(v, limit) for v in value) + "]"
    elif isinstance(value, dict):
        text = json.dumps(value, default=repr)
    else:
        text = repr(value)
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."
