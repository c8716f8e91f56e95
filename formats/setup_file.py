"""SETUP.json: what a photographer measures with a tape, for ``shadowfit capture init`` (docs/photos.md).

One JSON object (format_version 1, kind "shadowfit.setup"):

* ``scene``: the base pose's scene as a scene-file object (docs/scene.md): the light's centre,
  normal and nominal shape, the receiver plane, its reference patches and the occluders; the
  fields listed in ``unknown`` may be null (their nominal values, where given, are dropped).
* ``unknown``: the scene fields to fit (default: the light's emission and size, the albedo).
* ``markers``: the printed ArUco markers on the receiver (docs/markers.md).
* ``camera`` (optional): ``focal_length_m``, ``sensor_size_m`` where the files do not say.
* ``sensor`` (optional): ``gain_e_per_dn``, ``read_noise_e`` (else a photon-transfer estimate from
  the frames), ``responsivity`` (else null: camera units), ``prnu_rms``.
* ``optics`` (optional): ``relative_illumination`` ("cos4" or "none"), ``psf_sigma_px``.
* ``lens`` (optional): the lens's distortion, either calibrated from ``calibration_photos`` of a
  printed marker ``board`` (a marker layout, docs/markers.md) with ``model`` (fit/lens_calibration.py:
  "radial2" by default), or given as ``distortion`` {k1, k2, p1, p2, k3} (OpenCV's coefficients
  from an earlier calibration of the same lens, focal length and focus).
* ``poses``: the photographed poses in order, each with ``photos`` (file names), optional
  ``exposures_s`` (what the photographer set: checked against each file), ``series``/``value``
  (e.g. "light_distance", 0.5) and ``light``/``receiver`` (fields that differ from ``scene``).
* ``dark_photos`` (optional): lens-capped frames.

Every problem is a :class:`SetupError` with one line naming the field, its value and its unit.
"""

from __future__ import annotations

import copy
import dataclasses
import math

from formats.fields import list_of, object_keys, positive, positive_vector, read_json, show
from formats.fields import SceneError
from formats.scene_file import scene_from_dict

FORMAT_VERSION = 1
KIND = "shadowfit.setup"
SERIES = ("base", "light_distance", "light_tilt", "receiver_tilt")
SERIES_UNITS = {"base": None, "light_distance": "m", "light_tilt": "deg", "receiver_tilt": "deg"}
UNKNOWN_FIELDS = ("light.radiance", "light.size", "light.radius", "light.intensity", "receiver.albedo")
DEFAULT_UNKNOWN = {"rect": ["light.radiance", "light.size", "receiver.albedo"],
                   "disk": ["light.radiance", "light.radius", "receiver.albedo"],
                   "polygon": ["light.radiance", "receiver.albedo"],
                   "point": ["light.intensity", "receiver.albedo"]}
SHAPE_FIELDS = {"rect": ("radiance", "size"), "disk": ("radiance", "radius"), "polygon": ("radiance",),
                "point": ("intensity",)}
PLACEHOLDERS = {"radiance": 1.0, "intensity": 1.0, "albedo": 0.5, "size": [1.0, 1.0], "radius": 1.0}
RELATIVE_ILLUMINATIONS = ("cos4", "none")
LENS_MODELS = ("none", "radial1", "radial2", "radial3", "radial2_tangential")  # fit/lens_calibration.py's MODELS
DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3")  # OpenCV's order


class SetupError(ValueError):
    """A SETUP.json is malformed; the message is one line."""


@dataclasses.dataclass(frozen=True)
class PoseSetup:
    """One photographed pose: its scene (unknown fields null), its photos and what the photographer set."""

    index: int
    series: str
    value: float | None
    scene: dict
    photos: tuple[str, ...]
    exposures_s: tuple[float, ...] | None


@dataclasses.dataclass(frozen=True)
class Setup:
    """A checked SETUP.json (see the module docstring)."""

    description: str
    scene: dict
    unknown: tuple[str, ...]
    markers: dict
    camera: dict
    sensor: dict
    optics: dict
    poses: tuple[PoseSetup, ...]
    dark_photos: tuple[str, ...]
    document: dict
    lens: dict = dataclasses.field(default_factory=dict)


def load_setup(path) -> Setup:
    """Read and check a SETUP.json (messages carry the file name)."""
    data = read_json(path, "setup", error=SetupError)
    try:
        return setup_from_dict(data)
    except (SetupError, SceneError) as error:
        raise SetupError(f"{path}: {error}") from None


def setup_from_dict(data) -> Setup:
    """Check a parsed SETUP.json object.

    Raises:
        SetupError: one line naming the field, its value and its unit.
    """
    try:
        return _setup_from_dict(data)
    except SceneError as error:  # the shared field readers' errors
        raise SetupError(str(error)) from None


def _setup_from_dict(data) -> Setup:
    from formats.marker_layout import layout_from_dict  # the marker layout's checks (docs/markers.md)

    object_keys(data, "setup", required=("scene", "markers", "poses"),
                optional=("format_version", "kind", "description", "unknown", "camera", "sensor", "optics",
                          "dark_photos", "lens"))
    if data.get("format_version", FORMAT_VERSION) != FORMAT_VERSION:
        raise SetupError(f"setup.format_version must be {FORMAT_VERSION}, got {show(data['format_version'])}")
    if data.get("kind", KIND) != KIND:
        raise SetupError(f"setup.kind must be \"{KIND}\", got {show(data['kind'])}")
    scene = data["scene"]
    if not isinstance(scene, dict) or not isinstance(scene.get("light"), dict):
        raise SetupError(f"setup.scene must be a scene object with a light (docs/scene.md), got {show(scene)}")
    shape = scene["light"].get("shape")
    unknown = data.get("unknown", DEFAULT_UNKNOWN.get(shape, []))
    list_of(unknown, "setup.unknown")
    for k, name in enumerate(unknown):
        if name not in UNKNOWN_FIELDS:
            raise SetupError(f"setup.unknown[{k}] must be one of {', '.join(UNKNOWN_FIELDS)}, got {show(name)}")
    unknown = tuple(dict.fromkeys(unknown))
    for name in unknown:
        if name.startswith("light.") and name.split(".", 1)[1] not in SHAPE_FIELDS.get(shape, ()):
            raise SetupError(f"setup.unknown: {name} is not a field of a {shape} light "
                             f"({', '.join(SHAPE_FIELDS.get(shape, ()))})")
    _checked_scene(scene, unknown, "setup.scene")
    try:
        layout_from_dict(data["markers"], "setup.markers")
    except ValueError as error:
        raise SetupError(str(error)) from None
    camera = data.get("camera", {})
    object_keys(camera, "setup.camera", required=(), optional=("focal_length_m", "sensor_size_m"))
    if "focal_length_m" in camera:
        positive(camera["focal_length_m"], "setup.camera.focal_length_m", "m")
    if "sensor_size_m" in camera:
        positive_vector(camera["sensor_size_m"], "setup.camera.sensor_size_m", 2, "m")
    sensor = data.get("sensor", {})
    object_keys(sensor, "setup.sensor", required=(), optional=("gain_e_per_dn", "read_noise_e", "responsivity",
                                                                "prnu_rms"))
    if "gain_e_per_dn" in sensor:
        positive(sensor["gain_e_per_dn"], "setup.sensor.gain_e_per_dn", "e-/DN")
    if "read_noise_e" in sensor:
        value = sensor["read_noise_e"]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
            raise SetupError(f"setup.sensor.read_noise_e must be a number >= 0 e-, got {show(value)}")
    if sensor.get("responsivity") is not None:
        positive_vector(sensor["responsivity"], "setup.sensor.responsivity", 3, "e-/(W m^-2 sr^-1 s)")
    if "gain_e_per_dn" in sensor and "read_noise_e" not in sensor or "read_noise_e" in sensor and "gain_e_per_dn" not in sensor:
        raise SetupError("setup.sensor: give gain_e_per_dn and read_noise_e together (or neither: both are then "
                         "measured from the frames by photon transfer)")
    optics = data.get("optics", {})
    object_keys(optics, "setup.optics", required=(), optional=("relative_illumination", "psf_sigma_px"))
    if optics.get("relative_illumination", "cos4") not in RELATIVE_ILLUMINATIONS:
        raise SetupError(f"setup.optics.relative_illumination must be one of {', '.join(RELATIVE_ILLUMINATIONS)}, "
                         f"got {show(optics['relative_illumination'])}")
    poses_data = data["poses"]
    list_of(poses_data, "setup.poses")
    if not poses_data:
        raise SetupError("setup.poses is empty: give at least one pose with its photos")
    poses, seen = [], {}
    for p, pose in enumerate(poses_data):
        poses.append(_pose(pose, p, scene, unknown, seen))
    dark = data.get("dark_photos", [])
    list_of(dark, "setup.dark_photos")
    for k, name in enumerate(dark):
        _photo_name(name, f"setup.dark_photos[{k}]", seen)
    lens = _lens(data.get("lens", {}), seen)
    return Setup(description=str(data.get("description", "")), scene=_nulled(scene, unknown), unknown=unknown,
                 markers=copy.deepcopy(data["markers"]), camera=dict(camera), sensor=dict(sensor),
                 optics=dict(optics), poses=tuple(poses), dark_photos=tuple(dark), document=copy.deepcopy(data),
                 lens=lens)


def _lens(lens, seen) -> dict:
    """The checked ``lens`` section: {} (no distortion modelled), {"calibration_photos", "board",
    "model"} or {"distortion"}."""
    from formats.marker_layout import layout_from_dict

    path = "setup.lens"
    object_keys(lens, path, required=(), optional=("calibration_photos", "board", "model", "distortion"))
    if not lens:
        return {}
    if "distortion" in lens:
        if any(key in lens for key in ("calibration_photos", "board", "model")):
            raise SetupError(f"{path}: give either distortion (known coefficients) or calibration_photos with a "
                             f"board (a calibration), not both")
        distortion = lens["distortion"]
        object_keys(distortion, f"{path}.distortion", required=(), optional=DISTORTION_KEYS)
        for key, value in distortion.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise SetupError(f"{path}.distortion.{key} must be a finite number [1], got {show(value)}")
        return {"distortion": {key: float(distortion.get(key, 0.0)) for key in DISTORTION_KEYS}}
    for key in ("calibration_photos", "board"):
        if key not in lens:
            raise SetupError(f"{path}.{key} is required for a lens calibration (or give {path}.distortion)")
    photos = _photo_list(lens["calibration_photos"], f"{path}.calibration_photos", seen,
                         "a calibration needs at least one photo of the board")
    try:
        layout_from_dict(lens["board"], f"{path}.board")
    except ValueError as error:
        raise SetupError(str(error)) from None
    model = lens.get("model", "radial2")
    if model not in LENS_MODELS:
        raise SetupError(f"{path}.model must be one of {', '.join(LENS_MODELS)}, got {show(model)}")
    return {"calibration_photos": tuple(photos), "board": copy.deepcopy(lens["board"]), "model": model}


def _pose(pose, p, scene, unknown, seen) -> PoseSetup:
    path = f"setup.poses[{p}]"
    object_keys(pose, path, required=("photos",), optional=("series", "value", "exposures_s", "light", "receiver"))
    series = pose.get("series", "base")
    if series not in SERIES:
        raise SetupError(f"{path}.series must be one of {', '.join(SERIES)}, got {show(series)}")
    value = pose.get("value")
    if series == "base":
        if value is not None:
            raise SetupError(f"{path}.value must be null for the base series, got {show(value)}")
    elif isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SetupError(f"{path}.value must be a number [{SERIES_UNITS[series]}] for the {series} series, "
                         f"got {show(value)}")
    photos = _photo_list(pose["photos"], f"{path}.photos", seen, "a pose needs at least one photo")
    exposures = pose.get("exposures_s")
    if exposures is not None:
        list_of(exposures, f"{path}.exposures_s")
        if len(exposures) != len(photos):
            raise SetupError(f"{path}.exposures_s has {len(exposures)} entries for {len(photos)} photos")
        for k, t in enumerate(exposures):
            positive(t, f"{path}.exposures_s[{k}]", "s")
        exposures = tuple(float(t) for t in exposures)
    pose_scene = copy.deepcopy(scene)
    for section in ("light", "receiver"):
        changes = pose.get(section, {})
        if not isinstance(changes, dict):
            raise SetupError(f"{path}.{section} must be an object of {section} fields, got {show(changes)}")
        for key, field in changes.items():
            if f"{section}.{key}" in unknown:
                raise SetupError(f"{path}.{section}.{key} is unknown (setup.unknown): it cannot change per pose")
            pose_scene.setdefault(section, {})[key] = copy.deepcopy(field)
    _checked_scene(pose_scene, unknown, f"{path} (its scene)")
    return PoseSetup(index=p, series=series, value=None if value is None else float(value),
                     scene=_nulled(pose_scene, unknown), photos=tuple(photos), exposures_s=exposures)


def _photo_list(photos, path, seen, need: str) -> list:
    """A non-empty list of file names, each named once in the whole set-up (``seen``)."""
    list_of(photos, path)
    if not photos:
        raise SetupError(f"{path} is empty: {need}")
    for k, name in enumerate(photos):
        _photo_name(name, f"{path}[{k}]", seen)
    return photos


def _photo_name(name, path, seen) -> None:
    if not isinstance(name, str) or not name or "/" in name or "\\" in name:
        raise SetupError(f"{path} must be a file name (no directory), got {show(name)}")
    if name in seen:
        raise SetupError(f"{path} = {show(name)} is listed twice (also {seen[name]})")
    seen[name] = path


def _nulled(scene, unknown) -> dict:
    out = copy.deepcopy(scene)
    for name in unknown:
        section, field = name.split(".", 1)
        out.setdefault(section, {})[field] = None
    return out


def _checked_scene(scene, unknown, path) -> dict:
    """The scene with placeholders in its unknown fields, checked as a scene file."""
    filled = copy.deepcopy(scene)
    for name in unknown:
        section, field = name.split(".", 1)
        if filled.get(section, {}).get(field) is None:
            filled.setdefault(section, {})[field] = copy.deepcopy(PLACEHOLDERS[field])
    try:
        scene_from_dict(filled)
    except SceneError as error:
        raise SetupError(f"{path}: {error}") from None
    return filled
