"""Printed ArUco markers on the receiver: the layout format and its geometry (no JAX).

A marker layout (``docs/markers.md``) lists square ArUco markers printed on
the receiver's material: their black cells (the one-cell border and the
dictionary's 0-bits) have the albedo ``black_albedo``, everything else keeps
the receiver's albedo. The layout is the ``markers`` object of a capture plan
and of capture.json::

    {"dictionary": "DICT_4X4_50", "side_m": 0.08, "black_albedo": 0.04,
     "placements": [{"id": 0, "center_st_m": [-0.4, -0.4], "rotation_deg": 0.0}, ...]}

Corner convention. In the marker's own frame (a, b) [m], before rotation,
corner 0 = (-h, +h), 1 = (+h, +h), 2 = (+h, -h), 3 = (-h, -h) about its
centre, h = side / 2: the marker image's "up" is +b and its "right" is +a,
cell row 0 at the top (+b) and column 0 at the left (-a). A placement turns
the marker by ``rotation_deg`` about the receiver normal (counter-clockwise
from s towards t) and puts its centre at ``center_st_m``:
(s, t) = center + R(rotation) (a, b). Seen from the lit side (s to the right,
t up) this is OpenCV's order: top-left, top-right, bottom-right, bottom-left
of the marker image (``tests/fit/test_markers.py`` checks it on rendered
captures with rotations 0, 90, 37 deg and more).

The bitmaps come from OpenCV's own dictionaries
(``cv2.aruco.Dictionary.generateImageMarker`` with one border cell), so the
rendering prints exactly what ``cv2.aruco.ArucoDetector`` decodes.

The rendering's albedo (the black cells as arrays for the renderer) is
:mod:`data_synth.markers`; the detection is :mod:`fit.markers`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers

import numpy as np

from formats import fields
from formats.fields import SceneError

BORDER_CELLS = 1  # cells: the black border of every marker (OpenCV's borderBits = 1)
QUIET_ZONE_CELLS = 1  # cells: white margin required around a marker (the detector needs it to find the square)
DICTIONARY_PREFIX = "DICT_"  # cv2.aruco's predefined dictionary constants
CORNERS_AB = ((-1.0, 1.0), (1.0, 1.0), (1.0, -1.0), (-1.0, -1.0))  # [h]: corners 0..3 in the marker frame
OVERLAP_TOLERANCE = 1e-12  # m: squares closer than this count as touching, not overlapping


@dataclasses.dataclass(frozen=True)
class MarkerPlacement:
    """One printed marker.

    Attributes:
        id: its id in the dictionary.
        center_st_m: centre (s, t) [m] on the receiver plane.
        rotation_deg: turn [deg] about the receiver normal, from s towards t.
    """

    id: int
    center_st_m: tuple[float, float]
    rotation_deg: float = 0.0


@dataclasses.dataclass(frozen=True)
class MarkerLayout:
    """A checked marker layout.

    Attributes:
        dictionary: an OpenCV predefined ArUco dictionary name, e.g. "DICT_4X4_50".
        side_m: the outer side [m] of the black square, border included.
        black_albedo: albedo rho [1] of the printed black.
        placements: the markers, ids unique.
    """

    dictionary: str
    side_m: float
    black_albedo: float
    placements: tuple[MarkerPlacement, ...]

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(p.id for p in self.placements)

    @property
    def cells_per_side(self) -> int:
        """n + 2 [cells]: the dictionary's n x n bits and the border on both sides."""
        return aruco_dictionary(self.dictionary).markerSize + 2 * BORDER_CELLS

    @property
    def cell_m(self) -> float:
        """Side [m] of one cell."""
        return self.side_m / self.cells_per_side

    def to_dict(self) -> dict:
        """The layout as its JSON object (defaults filled in)."""
        return {"dictionary": self.dictionary, "side_m": self.side_m, "black_albedo": self.black_albedo,
                "placements": [{"id": p.id, "center_st_m": list(p.center_st_m), "rotation_deg": p.rotation_deg}
                               for p in self.placements]}


def dictionary_names() -> tuple[str, ...]:
    """The predefined ArUco dictionaries of the installed OpenCV (``DICT_4X4_50`` ...)."""
    import cv2

    return tuple(sorted(name for name in dir(cv2.aruco) if name.startswith(DICTIONARY_PREFIX)))


@functools.lru_cache(maxsize=None)
def aruco_dictionary(name: str):
    """``cv2.aruco.getPredefinedDictionary`` of a dictionary name (checked by :func:`layout_from_dict`)."""
    import cv2

    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def dictionary_size(name: str) -> int:
    """How many markers (ids 0 .. size - 1) the dictionary holds."""
    return int(aruco_dictionary(name).bytesList.shape[0])


@functools.lru_cache(maxsize=None)
def _bitmap(name: str, marker_id: int) -> np.ndarray:
    dictionary = aruco_dictionary(name)
    cells = dictionary.markerSize + 2 * BORDER_CELLS
    image = dictionary.generateImageMarker(marker_id, cells, borderBits=BORDER_CELLS)
    black = image < 128
    black.setflags(write=False)
    return black


def marker_bitmap(name: str, marker_id: int) -> np.ndarray:
    """Black cells of a marker, (n + 2, n + 2) bool, row 0 at the top (+b), column 0 at the left (-a).

    The border is black; inside it, OpenCV's 0-bits are black and 1-bits white.
    """
    return _bitmap(name, int(marker_id))


def corners_st(layout: MarkerLayout) -> np.ndarray:
    """Marker corners (s, t) [m] on the receiver plane, (M, 4, 2), in the corner convention's order."""
    h = 0.5 * layout.side_m
    out = np.empty((len(layout.placements), 4, 2))
    for m, p in enumerate(layout.placements):
        out[m] = _square(np.asarray(p.center_st_m), p.rotation_deg, h)
    return out


def quiet_zone_st(layout: MarkerLayout) -> np.ndarray:
    """Corners (s, t) [m], (M, 4, 2), of the markers' squares grown by the quiet zone (one cell each side)."""
    half = 0.5 * layout.side_m + QUIET_ZONE_CELLS * layout.cell_m
    return np.stack([_grown_square(p, half) for p in layout.placements])


def _square(center, rotation_deg, half) -> np.ndarray:
    angle = math.radians(rotation_deg)
    c, s = math.cos(angle), math.sin(angle)
    local = half * np.asarray(CORNERS_AB)
    return center + local @ np.array([[c, s], [-s, c]])  # rows: R (a, b) with R = [[c, -s], [s, c]]


# --- reading a layout ---------------------------------------------------------------------------


def layout_from_dict(data, path: str = "markers") -> MarkerLayout:
    """Check a parsed ``markers`` object and build a :class:`MarkerLayout`.

    Checks the dictionary name, side and albedo, the ids (integers, unique,
    valid for the dictionary) and that no two markers overlap or come within
    one cell (the quiet zone) of each other. Checks that need the scene (the
    patches, the receiver's albedo) are in :func:`check_on_receiver`.

    Raises:
        SceneError: one line naming the field, its value and unit.
    """
    fields.object_keys(data, path, required=("dictionary", "side_m", "black_albedo", "placements"))
    name = data["dictionary"]
    names = dictionary_names()
    if not isinstance(name, str) or name not in names:
        raise SceneError(f"{path}.dictionary must be the name of an OpenCV predefined ArUco dictionary "
                         f"(cv2.aruco.DICT_*, e.g. DICT_4X4_50, DICT_6X6_250, DICT_APRILTAG_36h11), "
                         f"got {fields.show(name)}")
    side = fields.positive(data["side_m"], f"{path}.side_m", "m")
    black = fields.number(data["black_albedo"], f"{path}.black_albedo", "")
    if not 0.0 <= black < 1.0:
        raise SceneError(f"{path}.black_albedo must be in [0, 1), got {fields.show(data['black_albedo'])}")
    items = fields.list_of(data["placements"], f"{path}.placements")
    if not items:
        raise SceneError(f"{path}.placements must list at least one marker, got []")
    size = dictionary_size(name)
    placements, first = [], {}
    for k, item in enumerate(items):
        where = f"{path}.placements[{k}]"
        fields.object_keys(item, where, required=("id", "center_st_m"), optional=("rotation_deg",))
        marker_id = item["id"]
        if isinstance(marker_id, bool) or not isinstance(marker_id, numbers.Integral) or not 0 <= marker_id < size:
            raise SceneError(f"{where}.id must be an integer from 0 to {size - 1} ({name} holds {size} markers), "
                             f"got {fields.show(marker_id)}")
        if marker_id in first:
            raise SceneError(f"{where}.id {marker_id} repeats {path}.placements[{first[marker_id]}].id: "
                             f"ids must be unique")
        first[marker_id] = k
        center = fields.vector(item["center_st_m"], f"{where}.center_st_m", 2, "m")
        rotation = fields.number(item.get("rotation_deg", 0.0), f"{where}.rotation_deg", "deg")
        placements.append(MarkerPlacement(int(marker_id), (float(center[0]), float(center[1])), rotation))
    layout = MarkerLayout(dictionary=name, side_m=side, black_albedo=black, placements=tuple(placements))
    squares = corners_st(layout)
    quiet = QUIET_ZONE_CELLS * layout.cell_m
    for k in range(len(placements)):
        grown = _grown_square(layout.placements[k], 0.5 * side + quiet)
        for earlier in range(k):
            if _convex_overlap(grown, squares[earlier]):
                raise SceneError(
                    f"{path}.placements[{k}] (id {placements[k].id}) at {_show(placements[k].center_st_m)} m "
                    f"overlaps {path}.placements[{earlier}] (id {placements[earlier].id}) or its quiet zone: "
                    f"markers must be at least one cell ({quiet:.6g} m) apart")
    return layout


def check_on_receiver(layout: MarkerLayout, patch_centers, patch_sizes, receiver_albedo: float,
                      path: str = "markers") -> None:
    """Raise SceneError if a marker (with its one-cell quiet zone) overlaps a reference patch, or if the
    black is not darker than the receiver.

    Args:
        patch_centers, patch_sizes: the receiver's patches (s, t) [m], (P, 2) each.
        receiver_albedo: rho [1] of the bare receiver: the markers' white.
    """
    if not layout.black_albedo < receiver_albedo:
        raise SceneError(f"{path}.black_albedo must be < the receiver's albedo {receiver_albedo:g} "
                         f"(the markers' white), got {layout.black_albedo:g}")
    quiet = QUIET_ZONE_CELLS * layout.cell_m
    for k, placement in enumerate(layout.placements):
        grown = _grown_square(placement, 0.5 * layout.side_m + quiet)
        for p, (center, size) in enumerate(zip(np.asarray(patch_centers), np.asarray(patch_sizes))):
            rectangle = center + 0.5 * np.asarray(size) * np.asarray(CORNERS_AB)
            if _convex_overlap(grown, rectangle):
                raise SceneError(
                    f"{path}.placements[{k}] (id {placement.id}) at {_show(placement.center_st_m)} m overlaps "
                    f"receiver.patches[{p}] or comes within one cell ({quiet:.6g} m) of it: markers are printed "
                    f"on the bare receiver")


def _grown_square(placement: MarkerPlacement, half: float) -> np.ndarray:
    return _square(np.asarray(placement.center_st_m), placement.rotation_deg, half)


def _convex_overlap(first: np.ndarray, second: np.ndarray) -> bool:
    """True when two convex polygons (K, 2) overlap by more than OVERLAP_TOLERANCE (separating axes)."""
    for polygon in (first, second):
        edges = np.roll(polygon, -1, axis=0) - polygon
        for normal in np.stack([-edges[:, 1], edges[:, 0]], axis=1):
            normal = normal / np.linalg.norm(normal)
            a, b = first @ normal, second @ normal
            if a.max() <= b.min() + OVERLAP_TOLERANCE or b.max() <= a.min() + OVERLAP_TOLERANCE:
                return False
    return True


def _show(values) -> str:
    return "[" + ", ".join(f"{float(v):.6g}" for v in np.asarray(values).ravel()) + "]"
