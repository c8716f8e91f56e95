"""RESULT.json: a fit's parameters, uncertainties, derived quantities and diagnostics.

Written atomically by the CLI (``shadowfit fit``); format_version 1,
documented in docs/result.md.
"""

from __future__ import annotations

import math

import numpy as np

from fit import model
from fit.fitter import FitResult

FORMAT_VERSION = 1


def derived_quantities(result: FitResult) -> dict:
    """Intensity I = L A [W/sr] and flux Phi = pi L A [W] of a rect or disk light, with
    standard errors by the delta method on the log coordinates."""
    names = result.layout.names
    if "radiance" not in names or not ({"size", "radius"} & set(names)):
        return {}
    sl_l = result.layout.slices["radiance"]
    if "size" in names:
        sl_a = result.layout.slices["size"]
        area = float(np.prod(result.values["size"]))
        gradient_index = [sl_l.start] + list(range(sl_a.start, sl_a.stop))
        weights = [1.0, 1.0, 1.0]
    else:
        sl_a = result.layout.slices["radius"]
        area = math.pi * float(result.values["radius"][0]) ** 2
        gradient_index = [sl_l.start, sl_a.start]
        weights = [1.0, 2.0]
    g = np.zeros(result.layout.size)
    g[gradient_index] = weights  # d log I / d theta
    relative = float(np.sqrt(g @ result.covariance_theta @ g))
    intensity = float(result.values["radiance"][0]) * area
    return {
        "intensity": {"value": intensity, "standard_error": intensity * relative, "unit": "W/sr"},
        "flux": {"value": math.pi * intensity, "standard_error": math.pi * intensity * relative, "unit": "W"},
    }


def result_document(result: FitResult, capture_directory: str, truth: dict | None = None) -> dict:
    """The RESULT.json document of a fit (``truth``: a parsed truth.json, adds pulls)."""
    parameters = {}
    for name in result.layout.names:
        value, error = result.values[name], result.standard_errors[name]
        entry = {"value": value.tolist(), "standard_error": error.tolist(), "unit": model.UNITS[name],
                 "fitted": True, "transform": model.TRANSFORMS[name]}
        if truth is not None:
            true = true_value(name, truth)
            if true is not None:
                entry["true"] = true
                entry["pull"] = ((value - np.asarray(true)) / error).tolist()
        parameters[name] = entry
    solution = result.solution
    return {
        "format_version": FORMAT_VERSION,
        "kind": "shadowfit.result",
        "capture": capture_directory,
        "model": "point" if result.layout.point else "area",
        "solver": solution.solver,
        "converged": solution.converged,
        "iterations": solution.iterations,
        "newton_decrement": solution.newton_decrement,
        "chi2": result.chi2,
        "dof": result.dof,
        "reduced_chi2": result.reduced_chi2,
        "parameters": parameters,
        "derived": derived_quantities(result),
        "correlation": {"labels": result.layout.labels(), "matrix": result.correlation.tolist()},
        "singular_values": result.singular_values.tolist(),
        "data": result.data,
        "multi_start": result.starts or {},
        "outliers": None if result.outliers is None else result.outliers.summary(result.image_shape),
        "model_mismatch": result.model_mismatch,
        "timings_s": result.timings_s,
    }


def true_value(name, truth):
    """The true value of a fitted parameter from a parsed truth.json (None where it has none)."""
    scene = truth["scene"]
    if name == "radiance":
        return scene["light"].get("radiance")
    if name == "size":
        return scene["light"].get("size")
    if name == "radius":
        return scene["light"].get("radius")
    if name == "albedo":
        return scene["receiver"]["albedo"]
    if name == "position":
        return scene["light"].get("center")
    return None


def analysis_document(analysis, capture_directory: str, truth: dict | None = None, provenance: dict | None = None,
                      camera_units=None) -> dict:
    """RESULT.json of an :class:`fit.analysis.Analysis`: the chosen fit plus identifiability,
    fitted combinations, fixed values and the model-selection table. ``camera_units``: the
    capture's :class:`fit.camera_units.ChannelBalance` where its responsivity is null (the
    emission is then in camera units: :func:`in_camera_units`)."""
    document = result_document(analysis.result, capture_directory, truth)
    document["model"] = analysis.model
    document["model_reason"] = analysis.reason
    for name in analysis.unidentified:
        if name in document["parameters"]:
            document["parameters"][name]["identifiable"] = False
    document["fixed"] = {name: {"value": value, "unit": model.UNITS[name]} for name, value in analysis.fixed.items()}
    document["combinations"] = analysis.combinations
    if truth is not None and "albedo_x_radiance" in analysis.combinations:
        light, receiver = truth["scene"]["light"], truth["scene"]["receiver"]
        if light.get("radiance") is not None:
            entry = analysis.combinations["albedo_x_radiance"]
            entry["true"] = receiver["albedo"] * light["radiance"]
            entry["pull"] = (entry["value"] - entry["true"]) / entry["standard_error"]
    if truth is not None and analysis.model == "point" and "intensity" in document["parameters"]:
        light = truth["scene"]["light"]
        area = (light["size"][0] * light["size"][1] if "size" in light and light["size"]
                else math.pi * light["radius"] ** 2 if light.get("radius") else None)
        if area is not None:
            entry = document["parameters"]["intensity"]
            entry["true"] = light["radiance"] * area
            entry["pull"] = ((np.asarray(entry["value"]) - entry["true"]) / np.asarray(entry["standard_error"])).tolist()
    document["identifiability"] = [
        {"kind": v.kind, "parameters": list(v.parameters), "standard_error": v.standard_error, "message": v.message}
        for v in analysis.verdicts]
    document["model_selection"] = list(analysis.selection)
    if camera_units is not None:
        in_camera_units(document, camera_units, truth)
    if provenance is not None:
        document["provenance"] = provenance
    return json_safe(document)


def in_camera_units(document: dict, balance, truth: dict | None) -> None:
    """Relabel a RESULT document of a camera-units fit in place (docs/result.md, *Camera units*).

    The fitted emission is the green channel's C_G = k_G L / g [DN/s] (the point model's
    intensity: k_G I / g [DN m^2/s]); its truth, where a truth.json holds the sensor's responsivity
    and gain, is converted alike. ``camera_units`` gets the channel balance and every channel's
    emission C_c = b_c C_G with standard errors."""
    from fit import camera_units as cu

    light = (truth or {}).get("scene", {}).get("light", {})
    units = {"radiance": cu.CAMERA_RADIANCE_UNIT, "intensity": cu.CAMERA_INTENSITY_UNIT}
    section = {"balance": balance.as_dict(), "reference_channel": "G",
               "meaning": "C_c = k_c L / g: the DN rate per unit relative illumination that a pixel of channel c "
                          "records seeing radiance L (intensity: k_c I / g)"}
    for name, unit in units.items():
        entry = document["parameters"].get(name)
        if entry is None:
            continue
        entry["unit"] = unit
        entry["camera_units"] = True
        value, error = float(entry["value"][0]), float(entry["standard_error"][0])
        per_channel = cu.camera_radiance(value, error, balance)
        per_channel["unit"] = unit
        true_natural = None
        if truth is not None:
            if name == "radiance":
                true_natural = light.get("radiance")
            elif light.get("radiance") is not None:
                area = (light["size"][0] * light["size"][1] if light.get("size")
                        else math.pi * light["radius"] ** 2 if light.get("radius") else None)
                true_natural = None if area is None else light["radiance"] * area
        true = cu.true_camera_radiance(truth, true_natural) if truth is not None else None
        entry.pop("true", None)
        entry.pop("pull", None)
        if true is not None:
            entry["true"] = [true[1]]
            entry["pull"] = [(value - true[1]) / error]
            per_channel["true"] = true
            per_channel["pull"] = [(v - t) / e for v, t, e in zip(per_channel["value"], true, per_channel["standard_error"])]
        section[name] = per_channel
    for name, unit in (("intensity", cu.CAMERA_INTENSITY_UNIT), ("flux", cu.CAMERA_INTENSITY_UNIT + " sr")):
        if name in document.get("derived", {}):
            document["derived"][name]["unit"] = unit
    for entry in document.get("combinations", {}).values():
        if entry.get("unit") == model.UNITS["radiance"]:
            entry["unit"] = cu.CAMERA_RADIANCE_UNIT
            entry.pop("true", None)
            entry.pop("pull", None)
    document["camera_units"] = section


def display_frame(capture, used) -> int:
    """The frame the report shows: the one with the most fitted signal (sum of used values' DN)."""
    totals = [float(np.sum(np.where(used[f], capture.signal[f], 0.0))) for f in range(len(capture.signal))]
    return int(np.argmax(totals))


def images_arrays(capture, analysis) -> tuple[dict, dict]:
    """The images sidecar of a fit (docs/report.md): one display frame's measured and predicted DN,
    noise, mask, DN per unit radiance and receiver coordinates, and every used value's whitened
    residual. Returns (the RESULT.json ``images`` entry without ``file``, name -> array)."""
    from fit.capture_file import receiver_coordinates
    from fit.fitter import capture_prnu, predicted_values

    result = analysis.result
    predicted = predicted_values(capture, result, analysis.fixed.get("albedo"))
    used = (np.asarray(result.observations.weight) > 0).reshape(capture.signal.shape)
    sigma = model.noise_sigma(predicted, capture.sensor, capture.pixels_per_value, capture_prnu(capture))
    frame = display_frame(capture, used)
    pose = int(capture.pose[frame])
    exposure = float(capture.exposure_s[frame])
    st = receiver_coordinates(capture, result.scenes)[pose]  # the fit moves no receiver
    whitened = ((capture.signal - predicted) / sigma)[used]
    arrays = {
        "measured_dn": capture.signal[frame].astype(np.float32),
        "predicted_dn": predicted[frame].astype(np.float32),
        "sigma_dn": sigma[frame].astype(np.float32),
        "used": used[frame],
        "dn_per_radiance": (capture.response * exposure / float(capture.sensor.gain)).astype(np.float32),
        "receiver_st_m": st.astype(np.float32),
        "whitened_residuals": whitened.astype(np.float32),
        "outliers": (np.zeros(capture.signal.shape[1:], bool) if result.outliers is None
                     else result.outliers.mask.reshape(capture.signal.shape)[frame]),
    }
    return {"frame": frame, "exposure_s": exposure, "pose": pose}, arrays


def json_safe(value):
    """The document with NumPy scalars as Python numbers and NaN or infinities as null (JSON has neither)."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value
