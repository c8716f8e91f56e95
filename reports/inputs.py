"""Reading and checking what a calibration report is made from.

RESULT.json (docs/result.md), its images sidecar (docs/report.md), and the
optional LAWS.json, truth.json and benchmark JSON. Every check failure raises
:class:`ReportInputError` with one line naming the file, the field and the
value; nothing here formats, plots or writes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import zipfile

import numpy as np

RESULT_KIND = "shadowfit.result"
RESULT_FORMAT_VERSION = 1
LAWS_KIND = "shadowfit.laws"
LAWS_FORMAT_VERSION = 1
TRUTH_KIND = "shadowfit.truth"
TRUTH_FORMAT_VERSION = 1
VALUE_REPR_CHARS = 60  # characters of an offending value quoted in a message


class ReportInputError(ValueError):
    """An input file of a report is missing, unreadable or not what it should be (one-line message)."""


@dataclasses.dataclass(frozen=True)
class DisplayImages:
    """One display frame of a fit, from the images sidecar (each of ny x nx values: pixels or binned blocks).

    Attributes:
        measured_dn: (ny, nx) black-subtracted signal [DN].
        predicted_dn: (ny, nx) the fitted model's prediction [DN].
        sigma_dn: (ny, nx) noise standard deviation at the prediction [DN].
        used: (ny, nx) bool, values the fit used (the others are clipped, hot or masked).
        dn_per_radiance: (ny, nx) DN per unit receiver radiance [DN / (W/(m^2 sr))].
        receiver_st_m: (ny, nx, 2) receiver-plane coordinates (s, t) [m] each value sees (NaN where none).
        whitened_residuals: (K,) (measured - predicted) / sigma [1] of every used value of every frame.
        frame: index of the display frame in the capture.
        exposure_s: its exposure time [s] (None where not recorded).
        pose: its pose (as RESULT.json gives it; None where not recorded).
        path: the sidecar file.
    """

    measured_dn: np.ndarray
    predicted_dn: np.ndarray
    sigma_dn: np.ndarray
    used: np.ndarray
    dn_per_radiance: np.ndarray
    receiver_st_m: np.ndarray
    whitened_residuals: np.ndarray
    frame: int
    exposure_s: float | None
    pose: object
    path: str


@dataclasses.dataclass(frozen=True)
class ReportInputs:
    """Everything a report is built from, checked.

    Attributes:
        result: the parsed RESULT.json.
        images: its display frame, or None where RESULT.json names no sidecar.
        laws: the parsed LAWS.json, or None.
        truth: the parsed truth.json, or None.
        bench: the parsed benchmark JSON, or None.
        files: role ("result", "images", "laws", "truth", "bench") -> {"path", "sha256"} of each file read.
    """

    result: dict
    images: DisplayImages | None
    laws: dict | None
    truth: dict | None
    bench: dict | None
    files: dict


# --- small checks -------------------------------------------------------------------------------

def _quote(value) -> str:
    text = repr(value).replace("\n", " ")
    return text if len(text) <= VALUE_REPR_CHARS else text[:VALUE_REPR_CHARS - 3] + "..."


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _is_number_or_null(value) -> bool:
    return value is None or _is_number(value)


def _is_numbers(value) -> bool:
    return isinstance(value, list) and all(_is_number_or_null(v) for v in value)


def _is_number_or_numbers(value) -> bool:
    return _is_number_or_null(value) or _is_numbers(value)


def _is_string(value) -> bool:
    return isinstance(value, str)


def _is_bool(value) -> bool:
    return isinstance(value, bool)


def _is_object(value) -> bool:
    return isinstance(value, dict)


def _is_list(value) -> bool:
    return isinstance(value, list)


KIND_WORDS = {
    _is_number: "a number", _is_number_or_null: "a number or null", _is_numbers: "a list of numbers",
    _is_number_or_numbers: "a number or a list of numbers", _is_string: "a string", _is_bool: "true or false",
    _is_object: "an object", _is_list: "a list",
}


class _Fields:
    """Checks fields of one JSON object, naming the file and the dotted field path in every message."""

    def __init__(self, label: str, document: dict, where: str = ""):
        self.label, self.document, self.where = label, document, where

    def name(self, key) -> str:
        return f"{self.where}.{key}" if self.where else str(key)

    def fail(self, key, message):
        raise ReportInputError(f"{self.label}: field '{self.name(key)}' {message}")

    def get(self, key, check, required=True, default=None):
        """The field ``key`` after ``check``; a missing optional field gives ``default``."""
        if key not in self.document:
            if required:
                raise ReportInputError(f"{self.label}: missing field '{self.name(key)}'")
            return default
        value = self.document[key]
        if not check(value):
            self.fail(key, f"must be {KIND_WORDS[check]}, got {_quote(value)}")
        return value

    def child(self, key, required=True):
        """A _Fields over the object at ``key`` (None where optional and missing or null)."""
        value = self.get(key, lambda v: v is None or _is_object(v), required)
        if value is None:
            if required:
                self.fail(key, "must be an object, got None")
            return None
        return _Fields(self.label, value, self.name(key))

    def items(self, key, required=True):
        """_Fields over each object of the list at ``key`` ([] where optional and missing)."""
        values = self.get(key, _is_list, required, default=[])
        children = []
        for index, value in enumerate(values):
            if not _is_object(value):
                self.fail(f"{key}[{index}]", f"must be an object, got {_quote(value)}")
            children.append(_Fields(self.label, value, f"{self.name(key)}[{index}]"))
        return children


def _read_bytes(path: str, role: str) -> bytes:
    try:
        with open(path, "rb") as handle:
            return handle.read()
    except OSError as error:
        raise ReportInputError(f"{path}: cannot read the {role} ({error.strerror or error})") from None


def _parse_json(path: str, raw: bytes, role: str) -> dict:
    try:
        document = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as error:
        raise ReportInputError(f"{path}: {role} is not UTF-8 text (byte {error.start})") from None
    except json.JSONDecodeError as error:
        raise ReportInputError(f"{path}: {role} is not valid JSON ({error.msg} at line {error.lineno} "
                               f"column {error.colno})") from None
    if not isinstance(document, dict):
        raise ReportInputError(f"{path}: {role} must hold a JSON object, got {type(document).__name__}")
    return document


def _check_kind(fields: _Fields, kind: str, version: int):
    found = fields.get("kind", lambda v: True)
    if found != kind:
        fields.fail("kind", f"must be {kind!r}, got {_quote(found)}")
    found = fields.get("format_version", lambda v: True)
    if found != version or isinstance(found, bool):
        raise ReportInputError(f"{fields.label}: format_version {_quote(found)} is not supported "
                               f"(this shadowfit reads {version})")


def _same_length(fields: _Fields, key: str, keys: tuple[str, ...]):
    lengths = {k: len(fields.document[k]) for k in keys}
    if len(set(lengths.values())) > 1:
        fields.fail(key, "lists must have equal lengths, got "
                    + ", ".join(f"{k}: {n}" for k, n in lengths.items()))


# --- RESULT.json ---------------------------------------------------------------------------------

def check_result(document: dict, label: str) -> dict:
    """Check a parsed RESULT.json (the fields a report reads); returns it unchanged.

    Raises:
        ReportInputError: naming ``label``, the field and its value.
    """
    fields = _Fields(label, document)
    _check_kind(fields, RESULT_KIND, RESULT_FORMAT_VERSION)
    parameters = fields.child("parameters")
    for name in parameters.document:
        entry = parameters.child(name)
        value = entry.get("value", _is_numbers)
        error = entry.get("standard_error", _is_numbers)
        entry.get("unit", _is_string)
        if len(value) != len(error):
            entry.fail("standard_error", f"must have as many entries as value ({len(value)}), got {len(error)}")
        entry.get("identifiable", _is_bool, required=False)
        entry.get("true", _is_number_or_numbers, required=False)
        entry.get("pull", _is_number_or_numbers, required=False)
    correlation = fields.child("correlation")
    labels = correlation.get("labels", _is_list)
    for index, text in enumerate(labels):
        if not _is_string(text):
            correlation.fail(f"labels[{index}]", f"must be a string, got {_quote(text)}")
    matrix = correlation.get("matrix", _is_list)
    if len(matrix) != len(labels) or not all(_is_numbers(row) and len(row) == len(labels) for row in matrix):
        correlation.fail("matrix", f"must be {len(labels)} lists of {len(labels)} numbers (one per label), "
                         f"got {_quote(matrix)}")
    fields.get("chi2", _is_number_or_null)
    fields.get("dof", _is_number_or_null)
    fields.get("converged", _is_bool)
    fields.get("model", _is_string)
    fields.get("solver", _is_string)
    fields.get("model_reason", _is_string, required=False)
    for verdict in fields.items("identifiability", required=False):
        verdict.get("message", _is_string)
        verdict.get("kind", _is_string, required=False)
        verdict.get("parameters", _is_list, required=False)
        verdict.get("standard_error", _is_number_or_null, required=False)
    for row in fields.items("model_selection", required=False):
        row.get("model", _is_string)
        row.get("k", _is_number)
        row.get("free", _is_list, required=False)
        for key in ("chi2", "aic", "bic"):
            row.get(key, _is_number_or_null)
        row.get("converged", _is_bool)
        row.get("size_relative_error", _is_number_or_null, required=False)
    for key in ("combinations", "derived"):
        group = fields.child(key, required=False)
        if group is not None:
            for name in group.document:
                entry = group.child(name)
                entry.get("value", _is_number_or_numbers)
                entry.get("standard_error", _is_number_or_numbers, required=False)
                entry.get("unit", _is_string, required=False)
    fixed = fields.child("fixed", required=False)
    if fixed is not None:
        for name in fixed.document:
            entry = fixed.child(name)
            entry.get("value", _is_number_or_numbers)
            entry.get("unit", _is_string, required=False)
    for key in ("data", "multi_start", "timings_s", "provenance"):
        fields.get(key, lambda v: v is None or _is_object(v), required=False)
    images = fields.child("images", required=False)
    if images is not None:
        images.get("file", _is_string)
        images.get("frame", _is_number)
        images.get("exposure_s", _is_number_or_null, required=False)
    return document


# --- the images sidecar --------------------------------------------------------------------------

IMAGE_ARRAYS = ("measured_dn", "predicted_dn", "sigma_dn", "used", "dn_per_radiance", "receiver_st_m",
                "whitened_residuals")


def load_images(path: str, frame: int, exposure_s, pose) -> DisplayImages:
    """Read and check an images sidecar (.npz, see docs/report.md).

    Raises:
        ReportInputError: the file is missing or unreadable, an array is missing, or its dtype or
            shape does not fit the others.
    """
    if not os.path.isfile(path):
        raise ReportInputError(f"{path}: images sidecar named by RESULT.json's images.file does not exist")
    try:
        with np.load(path, allow_pickle=False) as archive:
            missing = [name for name in IMAGE_ARRAYS if name not in archive.files]
            if missing:
                raise ReportInputError(f"{path}: images sidecar lacks the array '{missing[0]}'")
            arrays = {name: archive[name] for name in IMAGE_ARRAYS}
    except ReportInputError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
        raise ReportInputError(f"{path}: images sidecar is not a readable .npz ({error})") from None
    measured = arrays["measured_dn"]
    if measured.ndim != 2 or measured.size == 0:
        raise ReportInputError(f"{path}: array 'measured_dn' must be 2-D (ny, nx), got shape {measured.shape}")
    expected = {"predicted_dn": measured.shape, "sigma_dn": measured.shape, "used": measured.shape,
                "dn_per_radiance": measured.shape, "receiver_st_m": measured.shape + (2,)}
    for name, shape in expected.items():
        if arrays[name].shape != shape:
            raise ReportInputError(f"{path}: array '{name}' must have shape {shape} like measured_dn, "
                                   f"got {arrays[name].shape}")
    if arrays["whitened_residuals"].ndim != 1:
        raise ReportInputError(f"{path}: array 'whitened_residuals' must be 1-D, "
                               f"got shape {arrays['whitened_residuals'].shape}")
    for name in IMAGE_ARRAYS:
        kind = arrays[name].dtype.kind
        if name == "used" and kind != "b":
            raise ReportInputError(f"{path}: array 'used' must be bool, got {arrays[name].dtype}")
        if name != "used" and kind != "f":
            raise ReportInputError(f"{path}: array '{name}' must be floating point, got {arrays[name].dtype}")
    return DisplayImages(**arrays, frame=int(frame), exposure_s=exposure_s, pose=pose, path=path)


# --- LAWS.json -----------------------------------------------------------------------------------

def _check_points(series: _Fields, abscissa: str):
    points = series.items("points")
    for point in points:
        point.get(abscissa, _is_number)
        point.get("value", _is_number_or_null)
        point.get("standard_error", _is_number_or_null)
    return points


def _check_curves(curves: _Fields, keys: tuple[str, ...], optional: tuple[str, ...] = ()):
    """Curves sampled on ``keys[0]``: every key of ``keys`` (and of ``optional`` where present) a list
    of numbers of the same length."""
    for key in keys:
        curves.get(key, _is_numbers)
    present = keys + tuple(key for key in optional if curves.get(key, _is_numbers, required=False) is not None)
    _same_length(curves, keys[0], present)


def check_laws(document: dict, label: str) -> dict:
    """Check a parsed LAWS.json (written by ``shadowfit laws``); returns it unchanged.

    Raises:
        ReportInputError: naming ``label``, the field and its value.
    """
    fields = _Fields(label, document)
    _check_kind(fields, LAWS_KIND, LAWS_FORMAT_VERSION)
    fields.child("target")
    fields.get("quantity", _is_string)
    fields.get("unit", _is_string)
    if "inverse_square" not in document:
        raise ReportInputError(f"{label}: missing field 'inverse_square'")
    inverse_square = fields.child("inverse_square", required=False)  # null: no distance series
    if inverse_square is not None:
        for point in _check_points(inverse_square, "distance_m"):
            point.get("far_field", _is_bool, required=False)
            point.get("deviation_detected", _is_bool, required=False)
            point.get("finite_source_deviation", _is_number_or_null, required=False)
        if "power_law" not in inverse_square.document:
            raise ReportInputError(f"{label}: missing field 'inverse_square.power_law'")
        power_law = inverse_square.child("power_law", required=False)  # null: fewer than two far-field poses
        if power_law is not None:
            power_law.get("n", _is_number_or_null)
            power_law.get("standard_error", _is_number_or_null)
            power_law.get("pull", _is_number_or_null, required=False)
        inverse_square.child("finite_source", required=False)
        _check_curves(inverse_square.child("curves"), ("distance_m", "finite_source", "inverse_square"),
                      ("power_law",))
        inverse_square.get("distance_1_percent_m", _is_number_or_null)
        inverse_square.get("five_times_rule_m", _is_number_or_null)
        inverse_square.get("largest_dimension_m", _is_number_or_null, required=False)
        inverse_square.get("violation", _is_bool)
        inverse_square.get("verdict", _is_string)
    for series in fields.items("cosine"):
        series.get("series", _is_string)
        _check_points(series, "angle_deg")
        series.get("m", _is_number_or_null)
        series.get("standard_error", _is_number_or_null)
        series.get("m_physics", _is_number_or_null)
        series.get("pull", _is_number_or_null, required=False)
        curves = series.child("curves")
        _check_curves(curves, ("angle_deg", "cosine_power", "lambert"))
        if "physics_angle_deg" in curves.document:  # the physics curve sampled at its own angles
            _check_curves(curves, ("physics_angle_deg", "physics"))
        else:
            _check_curves(curves, ("angle_deg", "physics"))
        series.get("violation", _is_bool)
        series.get("verdict", _is_string)
    violations = fields.get("violations", _is_list)
    for index, sentence in enumerate(violations):
        if not _is_string(sentence):
            fields.fail(f"violations[{index}]", f"must be a string, got {_quote(sentence)}")
    return document


# --- truth.json and the benchmark ---------------------------------------------------------------

def check_truth(document: dict, label: str) -> dict:
    """Check a parsed truth.json (the scene a synthetic capture was made from); returns it unchanged."""
    fields = _Fields(label, document)
    found = fields.get("kind", lambda v: True)
    if found != TRUTH_KIND:
        fields.fail("kind", f"must be {TRUTH_KIND!r}, got {_quote(found)}")
    if "format_version" in document and document["format_version"] != TRUTH_FORMAT_VERSION:
        raise ReportInputError(f"{label}: format_version {_quote(document['format_version'])} is not supported "
                               f"(this shadowfit reads {TRUTH_FORMAT_VERSION})")
    scene = fields.child("scene")
    scene.child("light")
    scene.child("receiver")
    return document


def check_bench(document: dict, label: str) -> dict:
    """Check a parsed benchmark JSON (bench/speed_vs_error.py); returns it unchanged."""
    fields = _Fields(label, document)
    scenes = fields.child("scenes")
    if not scenes.document:
        scenes.fail("", "must name at least one scene, got {}")
    for name in scenes.document:
        scene = scenes.child(name)
        estimators = scene.child("monte_carlo")
        for method in estimators.document:
            for row in estimators.items(method):
                row.get("seconds_per_point", _is_number_or_null)
                row.get("relative_rms_error", _is_number_or_null)
                row.get("samples", _is_number, required=False)
        grid = scene.child("exact_grid", required=False)
        if grid is not None and "exact" in grid.document:
            grid.child("exact").get("points_per_s", _is_number_or_null)
        scene.child("time_to_reach", required=False)
    return document


# --- all of it -----------------------------------------------------------------------------------

ROLE_NAMES = {"result": "RESULT.json", "laws": "LAWS.json", "truth": "truth.json", "bench": "benchmark JSON"}


def _read(path, role, check, files):
    path = os.fspath(path)
    raw = _read_bytes(path, ROLE_NAMES[role])
    files[role] = {"path": os.path.abspath(path), "sha256": hashlib.sha256(raw).hexdigest()}
    return check(_parse_json(path, raw, ROLE_NAMES[role]), path)


def load_inputs(result_path, laws_path=None, truth_path=None, bench_path=None) -> ReportInputs:
    """Read and check a report's inputs.

    Args:
        result_path: RESULT.json of ``shadowfit fit``; its ``images.file`` (relative to its
            directory) is read too.
        laws_path: LAWS.json of ``shadowfit laws``, optional.
        truth_path: truth.json of a synthetic capture, optional.
        bench_path: bench/results/speed_vs_error.json, optional.

    Returns:
        The checked :class:`ReportInputs`.

    Raises:
        ReportInputError: one line naming the file, the field and the value.
    """
    files = {}
    result = _read(result_path, "result", check_result, files)
    images = None
    if result.get("images") is not None:
        entry = result["images"]
        path = os.path.join(os.path.dirname(os.path.abspath(os.fspath(result_path))), entry["file"])
        images = load_images(path, entry["frame"], entry.get("exposure_s"), entry.get("pose"))
        with open(path, "rb") as handle:
            files["images"] = {"path": path, "sha256": hashlib.sha256(handle.read()).hexdigest()}
    laws = _read(laws_path, "laws", check_laws, files) if laws_path is not None else None
    truth = _read(truth_path, "truth", check_truth, files) if truth_path is not None else None
    bench = _read(bench_path, "bench", check_bench, files) if bench_path is not None else None
    return ReportInputs(result=result, images=images, laws=laws, truth=truth, bench=bench, files=files)
