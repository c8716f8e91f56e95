"""What the calibration report's page says: the numbers drawn from the inputs and the sections that show them.

The numbers (receiver radiance, whitened residuals, the penumbra row, the parameter rows with true
values and pulls) are plain functions of arrays and parsed JSON; the section builders lay them out
as :mod:`reports.html` blocks and make their :mod:`reports.figures` figures, each returning its
:class:`reports.html.Section` and, where it has them, its figures and report.json numbers.
:func:`reports.calibration.build_report` puts them together in page order. Nothing here fits,
renders or writes files.
"""

from __future__ import annotations

import json
import math
import shlex

import numpy as np

from reports import figures
from reports.html import (MISSING, Cell, FigureBlock, Items, Paragraph, Section, Table, format_measurement,
                          format_number, format_pull, is_finite, unit_text)
from reports.inputs import DisplayImages

BENCH_COMMAND = "python bench/speed_vs_error.py"
CONTINUITY = 0.5  # [1]: a penumbra's slope has a neighbour at least this fraction as steep (see steepest_row)
CORRELATION_ALPHA = 0.55  # [1]: background opacity of a correlation cell of |r| = 1


# --- numbers from arrays -------------------------------------------------------------------------

def radiance_from_dn(dn, dn_per_radiance) -> np.ndarray:
    """Receiver radiance L_out = DN / (DN per radiance) [W/(m^2 sr)]; NaN where the conversion is not
    a positive finite number."""
    dn = np.asarray(dn, np.float64)
    k = np.asarray(dn_per_radiance, np.float64)
    good = np.isfinite(k) & (k > 0)
    return np.where(good, dn / np.where(good, k, 1.0), np.nan)


def whitened_residual(measured_dn, predicted_dn, sigma_dn) -> np.ndarray:
    """(measured - predicted) / sigma [1]; NaN where sigma is not a positive finite number."""
    sigma = np.asarray(sigma_dn, np.float64)
    good = np.isfinite(sigma) & (sigma > 0)
    difference = np.asarray(measured_dn, np.float64) - np.asarray(predicted_dn, np.float64)
    return np.where(good, difference / np.where(good, sigma, 1.0), np.nan)


def steepest_row(predicted_radiance, used, receiver_st_m) -> int | None:
    """The image row crossing the steepest predicted penumbra among used values.

    The slope between two adjacent used values of a row is |dL| over their receiver-plane distance
    [W/(m^2 sr) / m]. A penumbra spreads its gradient over several values, whereas a reflectance
    edge (a reference patch's border) is a jump between two: a slope counts only where a
    neighbouring slope on the same row is at least CONTINUITY times as steep. Where no slope
    qualifies, the steepest of all is taken.

    Returns:
        The row index, or None where no two adjacent values are used and located on the receiver.
    """
    radiance = np.asarray(predicted_radiance, np.float64)
    used = np.asarray(used, bool)
    st = np.asarray(receiver_st_m, np.float64)
    step = np.hypot(*np.moveaxis(np.diff(st, axis=1), -1, 0))
    rise = np.abs(np.diff(radiance, axis=1))
    valid = used[:, 1:] & used[:, :-1] & np.isfinite(step) & (step > 0) & np.isfinite(rise)
    if not valid.any():
        return None
    slope = np.where(valid, rise / np.where(valid, step, 1.0), 0.0)
    before = np.pad(slope[:, :-1], ((0, 0), (1, 0)))  # the slope of the pair to the left (0 at the border)
    after = np.pad(slope[:, 1:], ((0, 0), (0, 1)))
    spread = valid & (np.maximum(before, after) >= CONTINUITY * slope)
    chosen = spread if spread.any() else valid
    score = np.where(chosen, slope, -np.inf)
    return int(np.unravel_index(np.argmax(score), score.shape)[0])


def residual_statistics(residuals) -> dict:
    """Count, mean, standard deviation and sum of squares of whitened residuals [1], and how many lie
    beyond the residual map's limit."""
    r = np.asarray(residuals, np.float64)
    r = r[np.isfinite(r)]
    if r.size == 0:
        return {"count": 0, "mean": None, "std": None, "sum_of_squares": None, "beyond_limit": 0,
                "limit_sigma": figures.RESIDUAL_LIMIT}
    return {"count": int(r.size), "mean": float(r.mean()), "std": float(r.std()),
            "sum_of_squares": float(np.sum(r ** 2)), "beyond_limit": int(np.sum(np.abs(r) > figures.RESIDUAL_LIMIT)),
            "limit_sigma": figures.RESIDUAL_LIMIT}


# --- truth ---------------------------------------------------------------------------------------

def light_area(light: dict) -> float | None:
    """Emitting area A [m^2] of a truth.json light (rect w h, disk pi r^2, polygon by the shoelace
    formula); None for a point light or where the size is not given."""
    if light.get("size"):
        return float(np.prod(light["size"]))
    if light.get("radius") is not None:
        return math.pi * float(light["radius"]) ** 2
    if light.get("vertices"):
        v = np.asarray(light["vertices"], np.float64)
        return float(0.5 * np.linalg.norm(np.sum(np.cross(v, np.roll(v, -1, axis=0)), axis=0)))
    return None


def true_value(name: str, truth: dict):
    """The true value of a fitted parameter, combination or derived quantity from a parsed
    truth.json (None where it holds none). The same mapping as ``fit.result_file.true_value``,
    plus intensity I = L A [W/sr], flux Phi = pi L A [W] and albedo_x_radiance rho L."""
    light, receiver = truth["scene"]["light"], truth["scene"]["receiver"]
    radiance, area = light.get("radiance"), light_area(light)
    if name in ("radiance", "size", "radius"):
        return light.get(name)
    if name == "albedo":
        return receiver.get("albedo")
    if name == "position":
        return light.get("center", light.get("position"))
    if name == "intensity":
        if light.get("intensity") is not None:
            return light["intensity"]
        return radiance * area if radiance is not None and area is not None else None
    if name == "flux":
        return math.pi * radiance * area if radiance is not None and area is not None else None
    if name == "albedo_x_radiance":
        albedo = receiver.get("albedo")
        return albedo * radiance if albedo is not None and radiance is not None else None
    return None


EMISSION_LIKE = ("radiance", "intensity", "flux", "albedo_x_radiance")


def _camera_units_factor(truth: dict | None, channel: int = 1):
    """k_c / g of truth.json's sensor (channel 1: green), or None where it holds no responsivity."""
    sensor = (truth or {}).get("sensor") or {}
    k, gain = sensor.get("responsivity"), sensor.get("gain_e_per_dn")
    if truth is None or k is None or gain is None:
        return None
    return float(k[channel]) / float(gain)


def _channel_truth(name: str, truth: dict, channel: int):
    true, factor = true_value(name, truth), _camera_units_factor(truth, channel)
    return None if true is None or factor is None else true * factor


def _component(value, index, count):
    if isinstance(value, list):
        return value[index] if index < len(value) else None
    return value if count == 1 else None


def _pull(value, true, error):
    if is_finite(value) and is_finite(true) and is_finite(error) and error > 0:
        return (value - true) / error
    return None


def parameter_rows(result: dict, truth: dict | None) -> list[dict]:
    """The parameter table as dicts: fitted parameters (one row per component), combinations,
    derived quantities and fixed parameters, each with value, standard error, unit, and the true
    value and pull (value - true) / standard error where known (from ``truth`` if given, else from
    RESULT.json's own ``true``)."""
    rows = []
    camera = result.get("camera_units")
    # In camera units (sensor.responsivity null) the emission-like values are k_G / g times the
    # physical ones: truth.json's sensor (responsivity, gain) converts its truth alike.
    to_camera = _camera_units_factor(truth) if camera else 1.0

    def add(name, role, entry, identifiable=True):
        values = entry["value"] if isinstance(entry["value"], list) else [entry["value"]]
        errors = entry.get("standard_error")
        true = true_value(name, truth) if truth is not None else entry.get("true")
        if camera and truth is not None and name in EMISSION_LIKE:
            true = None if true is None or to_camera is None else true * to_camera
        for index, value in enumerate(values):
            error = _component(errors, index, len(values))
            true_i = _component(true, index, len(values))
            label = name if len(values) == 1 else f"{name}[{index}]"
            rows.append({"name": label, "parameter": name, "index": index, "role": role, "value": value,
                         "standard_error": error, "unit": entry.get("unit", ""), "true": true_i,
                         "pull": _pull(value, true_i, error) if role != "fixed" else None,
                         "identifiable": identifiable})

    for name, entry in result["parameters"].items():
        add(name, "fitted", entry, entry.get("identifiable", True))
    for name in ("radiance", "intensity"):  # every channel's camera-unit emission
        if camera and name in camera:
            per_channel = camera[name]
            for c, channel in enumerate(per_channel["channels"]):
                true = per_channel.get("true", [None] * 3)[c] if truth is None else _channel_truth(name, truth, c)
                value, error = per_channel["value"][c], per_channel["standard_error"][c]
                rows.append({"name": f"{name} ({channel})", "parameter": name, "index": c, "role": "derived",
                             "value": value, "standard_error": error, "unit": per_channel.get("unit", ""),
                             "true": true, "pull": _pull(value, true, error), "identifiable": True})
    for group, role in (("combinations", "combination"), ("derived", "derived"), ("fixed", "fixed")):
        for name, entry in (result.get(group) or {}).items():
            add(name, role, entry)
    return rows


# --- sections ------------------------------------------------------------------------------------

def _number_cell(text: str) -> Cell:
    return Cell(text, "number")


def summary_line(result: dict, laws: dict | None) -> tuple[str, str, dict]:
    """The line under the title, its CSS class ("" or "warning": not converged, or a law violated)
    and its report.json numbers."""
    chi2, dof = result.get("chi2"), result.get("dof")
    reduced = chi2 / dof if is_finite(chi2) and is_finite(dof) and dof > 0 else None
    violations = None if laws is None else len(laws["violations"])
    converged = result["converged"]
    text = (f"{result['model']} model ({result['solver']} solver), "
            f"{'converged' if converged else 'NOT converged'}, "
            f"χ²/dof = {format_number(chi2)}/{format_number(dof)} = {format_number(reduced, 4)}; ")
    if violations is None:
        text += "law checks not given"
    else:
        text += f"{violations} law violation{'s' if violations != 1 else ''}"
    mismatch = result.get("model_mismatch")
    if mismatch:
        text = "MODEL MISMATCH: the model does not describe the data; " + text
    css = "warning" if (not converged or violations or mismatch) else ""
    numbers = {"model": result["model"], "solver": result["solver"], "converged": converged, "chi2": chi2,
               "dof": dof, "reduced_chi2": reduced, "law_violations": violations,
               "model_mismatch": bool(mismatch)}
    return text, css, numbers


def summary_section(result: dict) -> Section:
    """The fit at a glance: model, solver, convergence, chi^2, data, starts and timings."""
    data = result.get("data") or {}
    multi = result.get("multi_start") or {}
    timings = result.get("timings_s") or {}
    rows = [("capture", str(result.get("capture", MISSING))),
            ("model", result["model"]), ("solver", result["solver"]),
            ("converged", "yes" if result["converged"] else "NO"),
            ("iterations", format_number(result.get("iterations"))),
            ("χ²", format_number(result.get("chi2"))), ("degrees of freedom", format_number(result.get("dof"))),
            ("reduced χ²", format_number(result.get("reduced_chi2"), 4))]
    for key, label in (("frames", "frames"), ("values", "values (frames × values per frame)"),
                       ("used", "values used"), ("binning", "binning [px]"), ("pixel_mapping", "pixel mapping"),
                       ("dtype", "model dtype")):
        if key in data:
            rows.append((label, format_number(data[key]) if not isinstance(data[key], str) else data[key]))
    if multi:
        rows.append(("starts (reached the optimum / converged / count)",
                     f"{multi.get('reached_optimum', MISSING)} / {multi.get('converged', MISSING)} / "
                     f"{multi.get('count', MISSING)}"))
    outliers = result.get("outliers")
    if outliers:
        rows.append(("outliers left out (values / pixels in every frame)",
                     f"{format_number(outliers.get('count'))} / {format_number(outliers.get('hot_pixels'))} "
                     f"(beyond {format_number(outliers.get('threshold_sigma'))} σ)"))
    measurement = data.get("measurement")
    if isinstance(measurement, dict):
        rows.append(("measurement model", f"{measurement.get('kind')}, footprint {format_number(measurement.get('footprint_px'))}"
                     f" px, PSF σ = {format_number(measurement.get('psf_sigma_px'))} px"))
    for key, value in timings.items():
        rows.append((f"time: {key} [s]", format_number(value, 3)))
    blocks = [Table("summary-table", "The fit at a glance", ("quantity", "value"), tuple(rows), row_header=True)]
    mismatch = result.get("model_mismatch")
    if mismatch:
        blocks.insert(0, Paragraph(mismatch.get("message", "MODEL MISMATCH"), "warning"))
    if not result["converged"]:
        blocks.insert(1, Paragraph("The fit did not converge: the parameters below are where the solver stopped, "
                                   "not an optimum.", "warning"))
    return Section("section-summary", "Summary", "The chosen model, whether the solver converged, and how well "
                   "it fits (χ²/dof near 1 for a correct noise model); the line under the title says it in short.",
                   tuple(blocks))


def radiance_unit(result: dict) -> str:
    """The unit of the receiver radiance the images show: W/(m^2 sr), or DN/s for a camera-units
    fit (sensor.responsivity null: DN per unit radiance is then t b_c a, docs/result.md)."""
    return "DN/s" if result.get("camera_units") else "W/(m² sr)"


def images_sections(images: DisplayImages | None, unit: str = "W/(m² sr)"):
    """The images section and the penumbra-profile section, their figures and numbers; ``unit``
    the displayed radiance's (:func:`radiance_unit`)."""
    if images is None:
        sentence = ("RESULT.json names no images sidecar, so the measured and predicted images, the residual "
                    "map and histogram, and the penumbra profile are omitted.")
        return ([Section("section-images", "Measured and predicted images", "What the camera saw against what "
                         "the fitted model predicts.", (Paragraph(sentence),)),
                 Section("section-profile", "Penumbra profile", "One image row across the shadow edge, with the "
                         "fit.", (Paragraph(sentence),))], {}, {"residuals": None, "profile": None})
    measured = radiance_from_dn(images.measured_dn, images.dn_per_radiance)
    predicted = radiance_from_dn(images.predicted_dn, images.dn_per_radiance)
    sigma = radiance_from_dn(images.sigma_dn, images.dn_per_radiance)
    whitened = whitened_residual(images.measured_dn, images.predicted_dn, images.sigma_dn)
    used = np.asarray(images.used, bool)
    stats = residual_statistics(images.whitened_residuals)
    frame_text = f"frame {images.frame}"
    if images.pose is not None:
        frame_text += f" (pose {images.pose})"
    if is_finite(images.exposure_s):
        frame_text += f", exposure {images.exposure_s:.4g} s"
    label = f"radiance L [{unit}]"
    made = {"images": figures.radiance_images_figure(measured, predicted, used, label),
            "residual_map": figures.residual_map_figure(whitened, used),
            "residual_histogram": figures.residual_histogram_figure(images.whitened_residuals)}
    ny, nx = used.shape
    blocks = [
        Paragraph(f"Display {frame_text}: {ny} × {nx} values, {int(used.sum())} used by the fit; radiance "
                  "L = DN / (DN per unit radiance)."),
        FigureBlock("images", f"Measured and predicted receiver radiance of {frame_text} side by side on one colour "
                    f"scale in {unit}; values the fit did not use are grey.",
                    "Measured (left) and predicted (right) receiver radiance, same colour scale; grey: not used "
                    "(clipped, hot or masked)."),
        FigureBlock("residual_map", f"Map of the whitened residual (measured − predicted)/σ of {frame_text}, "
                    f"diverging colours clipped at ±{figures.RESIDUAL_LIMIT:g} σ; unused values grey.",
                    "Residual in units of the noise σ: structure here is model error, speckle is noise."),
        FigureBlock("residual_histogram", "Histogram of the whitened residuals of every used value of every frame "
                    f"(mean {format_number(stats['mean'], 3)}, standard deviation {format_number(stats['std'], 3)}) "
                    "with the standard normal density overlaid.",
                    "All frames' whitened residuals against N(0, 1): a correct model and noise model give mean 0 "
                    "and standard deviation 1."),
        Table("residuals", "Whitened residuals, all frames", ("quantity", "value"),
              (("count", format_number(stats["count"])), ("mean [σ]", format_number(stats["mean"], 4)),
               ("standard deviation [σ]", format_number(stats["std"], 4)),
               ("sum of squares", format_number(stats["sum_of_squares"])),
               (f"beyond ±{figures.RESIDUAL_LIMIT:g} σ", format_number(stats["beyond_limit"]))), row_header=True),
    ]
    sections = [Section("section-images", "Measured and predicted images", "What the camera saw against what the "
                        "fitted model predicts, and the difference in units of the noise.", tuple(blocks))]
    row = steepest_row(predicted, used, images.receiver_st_m)
    profile = None
    if row is None:
        profile_blocks = (Paragraph("No two adjacent used values with receiver coordinates lie on one image row, "
                                    "so no profile is drawn."),)
    else:
        s_m = np.asarray(images.receiver_st_m[row, :, 0], np.float64)
        made["penumbra_profile"] = figures.penumbra_profile_figure(s_m, measured[row], sigma[row], predicted[row],
                                                                   used[row], row, label)
        profile = {"row": row, "frame": images.frame, "used_values": int(used[row].sum())}
        profile_blocks = (FigureBlock("penumbra_profile", f"Measured radiance with error bars and the fitted curve "
                                      f"along image row {row} of {frame_text}, against receiver coordinate s in "
                                      "metres, with residuals in σ below.",
                                      f"Image row {row}, the one crossing the steepest predicted penumbra among used "
                                      "values: the penumbra's width and shape fix the light's size."),)
    sections.append(Section("section-profile", "Penumbra profile", "One image row across the shadow edge: the "
                            "shape of the penumbra is what resolves the light's size.", profile_blocks))
    return sections, made, {"residuals": stats, "profile": profile}


def parameters_section(rows: list[dict], truth_given: bool) -> Section:
    """The parameter table of :func:`parameter_rows`, with true values and pulls where known
    (``truth_given``: they come from truth.json, not RESULT.json)."""
    with_truth = any(r["true"] is not None for r in rows)
    header = ("parameter", "role", "value ± standard error", "unit") + (("true", "pull") if with_truth else ())
    roles = {"fitted": "fitted", "combination": "fitted combination", "derived": "derived", "fixed": "held fixed"}
    cells, classes = [], []
    for r in rows:
        role = roles[r["role"]] + ("" if r["identifiable"] else " — not identifiable alone")
        value = (format_number(r["value"]) + " (fixed)" if r["role"] == "fixed"
                 else format_measurement(r["value"], r["standard_error"]))
        row = [r["name"], role, _number_cell(value), unit_text(r["unit"])]
        if with_truth:
            row += [_number_cell(format_number(r["true"]) if r["true"] is not None else MISSING),
                    _number_cell(format_pull(r["pull"]))]
        cells.append(tuple(row))
        classes.append("" if r["identifiable"] else "unidentifiable")
    blocks = [Table("parameters", "Parameters: value ± one standard error", header, tuple(cells), tuple(classes),
                    row_header=True)]
    if any(not r["identifiable"] for r in rows):
        blocks.append(Paragraph("Rows marked 'not identifiable alone' are fitted but only a combination of them is "
                                "determined by the data (see Identifiability); read their combination instead.",
                                "warning"))
    if with_truth:
        source = "truth.json" if truth_given else "RESULT.json's own true values"
        blocks.append(Paragraph(f"True values from {source}; pull = (value − true) / standard error, which should "
                                "scatter as N(0, 1) over repeated captures."))
    return Section("section-parameters", "Parameters", "What was fitted, with one-standard-error uncertainties from "
                   "the covariance at the optimum.", tuple(blocks))


def _correlation_colour(r) -> str:
    if not is_finite(r):
        return ""
    colour = "192, 57, 43" if r > 0 else "31, 78, 140"
    return f"background: rgba({colour}, {abs(r) * CORRELATION_ALPHA:.2f})"


def correlation_section(result: dict):
    """The correlation heatmap and table, and its figures."""
    labels = result["correlation"]["labels"]
    matrix = result["correlation"]["matrix"]
    made = {}
    blocks = []
    if labels:
        made["correlation"] = figures.correlation_figure(labels, matrix)
        blocks.append(FigureBlock("correlation", f"Heatmap of the correlation matrix of the {len(labels)} fitted "
                                  f"coordinates ({', '.join(labels)}), from −1 (blue) to +1 (red), each coefficient "
                                  "printed.", "Correlations near ±1 mean two parameters trade off against each "
                                  "other."))
    rows = tuple((label,) + tuple(Cell(f"{v:+.3f}" if is_finite(v) else MISSING, "number", _correlation_colour(v))
                                  for v in row) for label, row in zip(labels, matrix))
    blocks.append(Table("correlation", "Correlation coefficients [1]", ("",) + tuple(labels), rows, row_header=True))
    return Section("section-correlation", "Correlations", "How the fitted parameters' errors move together.",
                   tuple(blocks)), made


def identifiability_section(result: dict) -> Section:
    """The identifiability verdicts of RESULT.json."""
    verdicts = result.get("identifiability")
    if verdicts is None:
        blocks = (Paragraph("RESULT.json holds no identifiability analysis."),)
    elif not verdicts:
        blocks = (Paragraph("All parameters resolved: the data determine every fitted parameter on its own.", "ok"),)
    else:
        blocks = (Items("identifiability", tuple(v["message"] for v in verdicts), "warning"),)
    return Section("section-identifiability", "Identifiability", "Directions of parameter space the data do not "
                   "resolve (e.g. albedo × radiance), and what was fitted instead.", blocks)


def _chosen_index(result: dict, rows: list[dict]) -> int | None:
    free = set(result["parameters"])
    candidates = [i for i, r in enumerate(rows) if r["model"] == result["model"]]
    for i in candidates:
        if set(rows[i].get("free") or ()) == free:
            return i
    return candidates[0] if candidates else None


def model_selection_section(result: dict):
    """The models tried, the chosen one marked, and its report.json numbers."""
    rows = result.get("model_selection") or []
    reason = result.get("model_reason")
    chosen = _chosen_index(result, rows)
    blocks = []
    if rows:
        best_bic = rows[chosen]["bic"] if chosen is not None else None
        cells, classes = [], []
        for i, r in enumerate(rows):
            delta = r["bic"] - best_bic if is_finite(r["bic"]) and is_finite(best_bic) else None
            cells.append((r["model"] + (" (chosen)" if i == chosen else ""), ", ".join(map(str, r.get("free") or [])),
                          _number_cell(format_number(r["k"])), _number_cell(format_number(r["chi2"])),
                          _number_cell(format_number(r["aic"])), _number_cell(format_number(r["bic"])),
                          _number_cell(format_number(delta, 4)), "yes" if r["converged"] else "NO",
                          _number_cell(format_number(r.get("size_relative_error"), 3))))
            classes.append("chosen" if i == chosen else "")
        blocks.append(Table("model-selection", "Models tried", ("model", "free", "k", "χ²", "AIC", "BIC",
                                                                "ΔBIC to chosen", "converged", "size relative error"),
                            tuple(cells), tuple(classes), row_header=True))
    else:
        blocks.append(Paragraph("Only one model was fitted (no model selection in RESULT.json)."))
    blocks.append(Paragraph(f"Chosen: {result['model']} model" + (f" — {reason}" if reason else ".")))
    numbers = {"chosen": result["model"], "chosen_row": chosen, "reason": reason, "rows": rows}
    return Section("section-model-selection", "Model selection", "Point against area light by information "
                   "criteria (lower AIC/BIC is better; k free coordinates).", tuple(blocks)), numbers


def finite_source_text(source: dict) -> str:
    """LAWS.json's ``inverse_square.finite_source`` in words: shape, size, intensity, chi^2."""
    parts = [str(source.get("shape", MISSING))]
    for key, name in (("size_m", "size"), ("radius_m", "radius")):
        if source.get(key) is not None:
            error = source.get(key.replace("_m", "_standard_error_m"))
            values = source[key] if isinstance(source[key], list) else [source[key]]
            errors = error if isinstance(error, list) else [error] * len(values)
            parts.append(f"{name} " + " × ".join(format_measurement(v, e) if is_finite(e) else format_number(v, 4)
                                                 for v, e in zip(values, errors)) + " m")
    if source.get("scale") is not None:
        parts.append(f"scale {format_number(source['scale'], 4)}")
    for key, name in (("intensity_W_per_sr", "intensity"), ("intensity_times_albedo_W_per_sr", "ρ I")):
        if source.get(key) is not None:
            parts.append(f"{name} {format_number(source[key], 5)} W/sr")
    if source.get("chi2") is not None:
        parts.append(f"χ² {format_number(source['chi2'], 4)} / dof {format_number(source.get('dof'))}")
    if source.get("p_value") is not None:
        parts.append(f"p = {format_number(source['p_value'], 3)}")
    return ", ".join(parts)


QUANTITY_SYMBOLS = {"rho_E": "ρE"}  # LAWS.json quantity -> symbol
QUANTITY_NAMES = {"rho_E": "ρE (albedo × irradiance)"}


def _quantity_label(laws: dict) -> str:
    return f"{QUANTITY_NAMES.get(laws['quantity'], laws['quantity'])} [{unit_text(laws['unit'])}]"


def laws_section(laws: dict | None):
    """The inverse-square and cosine checks of LAWS.json, their figures and report.json numbers
    (None where no LAWS.json is given)."""
    explanation = ("Whether the light obeyed the inverse-square and cosine laws at a target point of the receiver, "
                   "as the fitted finite source predicts.")
    if laws is None:
        return Section("section-laws", "Physical-law checks", explanation,
                       (Paragraph("The physical-law checks were not given: run `shadowfit laws` on a capture with "
                                  "distance or tilt series and pass its LAWS.json with --laws."),)), {}, None
    made, blocks = {}, []
    target = laws["target"]
    st = target.get("receiver_st_m")
    where = f"(s, t) = ({st[0]:.4g}, {st[1]:.4g}) m" if isinstance(st, list) and len(st) == 2 else "the target"
    blocks.append(Paragraph(f"Target: receiver point {where}, radius {format_number(target.get('radius_m'), 3)} m, "
                            f"albedo {format_number(target.get('albedo'), 3)}; value: {_quantity_label(laws)}."))
    numbers = {"quantity": laws["quantity"], "unit": laws["unit"], "target": target, "violations": laws["violations"]}
    inverse = laws["inverse_square"]
    if inverse is None:
        blocks.append(Paragraph("No distance series in the capture: the inverse-square law was not checked."))
        numbers["inverse_square"] = None
    else:
        power = inverse["power_law"] or {}  # null: not fitted
        made["inverse_square"] = figures.inverse_square_figure(inverse, _quantity_label(laws))
        n_text = (format_measurement(power.get("n"), power.get("standard_error")) if is_finite(power.get("n"))
                  else "not fitted")
        blocks.append(FigureBlock("inverse_square", f"Log-log plot of {_quantity_label(laws)} against distance with "
                                  f"error bars, the fitted power law (n {n_text}), the finite-source curve, the "
                                  "inverse-square asymptote and vertical lines at the 1 % distance and the "
                                  "five-times rule; below, the relative deviation from inverse square.",
                                  "Inverse square: far from the light the value falls as 1/d²; near it, the finite "
                                  "source falls slower."))
        blocks.append(Paragraph(f"Inverse square: {inverse['verdict']}", "violation" if inverse["violation"] else "ok"))
        rows = (("fitted exponent n", n_text), ("pull (n − 2)/σ", format_pull(power.get("pull"))),
                ("power-law χ² / dof", f"{format_number(power.get('chi2'), 4)} / {format_number(power.get('dof'))}"),
                ("far-field frames fitted", format_number(power.get("frames"))),
                ("distance of 1 % deviation [m]", format_number(inverse.get("distance_1_percent_m"), 4)),
                ("five times the largest dimension [m]", format_number(inverse.get("five_times_rule_m"), 4)),
                ("largest dimension [m]", format_number(inverse.get("largest_dimension_m"), 4)),
                ("finite source", finite_source_text(inverse.get("finite_source") or {})),
                ("violation", "YES" if inverse["violation"] else "no"))
        blocks.append(Table("inverse-square", "Inverse-square fit", ("quantity", "value"), rows, row_header=True))
        point_rows = []
        for p in inverse["points"]:
            point_rows.append((format_number(p.get("pose")), _number_cell(format_number(p["distance_m"], 4)),
                               _number_cell(format_measurement(p["value"], p["standard_error"])),
                               "yes" if p.get("far_field") else "no",
                               _number_cell(format_number(p.get("finite_source_deviation"), 3)),
                               _number_cell(format_pull(p.get("pull_inverse_square"))),
                               _number_cell(format_pull(p.get("pull_finite_source"))),
                               "YES" if p.get("deviation_detected") else "no"))
        blocks.append(Table("inverse-square-points", f"Distance series, {_quantity_label(laws)} (deviation detected: "
                            "the value differs measurably from inverse square, as a finite source does near it)",
                            ("pose", "distance [m]", "value", "far field", "finite-source deviation",
                             "pull (inverse square)", "pull (finite source)", "deviation detected"),
                            tuple(point_rows)))
        numbers["inverse_square"] = {key: inverse.get(key) for key in (
            "power_law", "finite_source", "distance_1_percent_m", "five_times_rule_m", "largest_dimension_m",
            "violation", "verdict", "points")}
    series_list = laws["cosine"]
    if not series_list:
        blocks.append(Paragraph("No tilt series in the capture: the cosine law was not checked."))
    else:
        made["cosine"] = figures.cosine_figure(series_list, QUANTITY_SYMBOLS.get(laws["quantity"], laws["quantity"]))
        names = ", ".join(s["series"].replace("_", " ") for s in series_list)
        fits = "; ".join(f"{s['series'].replace('_', ' ')} m = {format_measurement(s['m'], s['standard_error'])}"
                         for s in series_list)
        blocks.append(FigureBlock("cosine", f"Normalised value against angle for {names}, with Lambert's cos θ, the "
                                  f"fitted cos^m θ ({fits}) and the physics curve.",
                                  "Cosine law: values divided by the Lambert curve's amplitude A, so Lambert's law "
                                  "is cos θ."))
        rows, classes = [], []
        for s in series_list:
            inconclusive = s.get("outcome") == "inconclusive"  # LAWS.json before outcomes: pass or violation
            blocks.append(Paragraph(f"{s['series'].replace('_', ' ')}: {s['verdict']}",
                                    "violation" if s["violation"] else "warning" if inconclusive else "ok"))
            rows.append((s["series"], _number_cell(format_measurement(s["m"], s["standard_error"])),
                         _number_cell(format_number(s["m_physics"], 4)), _number_cell(format_pull(s.get("pull"))),
                         _number_cell(format_number(len(s["points"]))),
                         "YES" if s["violation"] else "inconclusive" if inconclusive else "no"))
            classes.append("violation" if s["violation"] else "warning" if inconclusive else "")
        blocks.append(Table("cosine", "Cosine-power fits", ("series", "m", "m (physics)", "pull", "points",
                                                            "violation"), tuple(rows), tuple(classes), row_header=True))
    numbers["cosine"] = [{key: s.get(key) for key in ("series", "m", "standard_error", "m_physics", "pull",
                                                      "violation", "outcome", "size_source", "verdict", "points")}
                         for s in series_list]
    if laws["violations"]:
        blocks.append(Items("violations", tuple(laws["violations"]), "violation"))
    else:
        blocks.append(Paragraph("No law violated.", "ok"))
    if laws.get("inconclusive"):
        blocks.append(Items("inconclusive", tuple(laws["inconclusive"]), "warning"))
    return Section("section-laws", "Physical-law checks", explanation, tuple(blocks)), made, numbers


def bench_section(bench: dict | None):
    """Speed against error of the benchmark, its figures and report.json numbers (None where no
    benchmark is given)."""
    explanation = "How fast each irradiance estimator reaches a given accuracy on penumbra scenes."
    if bench is None:
        return Section("section-benchmark", "Speed against error", explanation,
                       (Paragraph(f"The benchmark was not given (or not run): run `{BENCH_COMMAND}` and pass "
                                  "bench/results/speed_vs_error.json with --bench."),)), {}, None
    made = {"speed_vs_error": figures.speed_vs_error_figure(bench)}
    blocks = [FigureBlock("speed_vs_error", "Log-log plot of warm time per receiver point against relative RMS "
                          f"error, one line per Monte Carlo estimator, for the scenes {', '.join(bench['scenes'])}; the "
                          "exact estimator's time as a vertical line.",
                          "Monte Carlo estimators trade time for error; the exact estimator's error is rounding.")]
    targets = sorted({t for data in bench["scenes"].values() for reach in (data.get("time_to_reach") or {}).values()
                      for t in reach}, key=float, reverse=True)
    rows = []
    for scene, data in bench["scenes"].items():
        exact = (data.get("exact_grid") or {}).get("exact") or {}
        if is_finite(exact.get("points_per_s")) and exact["points_per_s"] > 0:
            rows.append((scene, "exact", *[_number_cell(format_number(1e6 / exact["points_per_s"], 3))] * len(targets)))
        for method, reach in (data.get("time_to_reach") or {}).items():
            cells = []
            for target in targets:
                entry = reach.get(target) or {}
                seconds = entry.get("seconds_per_point")
                text = format_number(seconds * 1e6, 3) if is_finite(seconds) else MISSING
                cells.append(_number_cell(("~" if entry.get("extrapolated") else "") + text))
            rows.append((scene, f"Monte Carlo, {method}", *cells))
    if targets and rows:
        blocks.append(Table("speed-vs-error", "Warm time per point [µs] to reach a relative RMS error (~: extrapolated; "
                            "the exact estimator's error is rounding at any time)",
                            ("scene", "estimator", *[f"error {float(t):g}" for t in targets]), tuple(rows)))
    numbers = {"machine": bench.get("machine"), "scenes": {
        name: {"time_to_reach": data.get("time_to_reach"),
               "exact_points_per_s": ((data.get("exact_grid") or {}).get("exact") or {}).get("points_per_s")}
        for name, data in bench["scenes"].items()}}
    return Section("section-benchmark", "Speed against error", explanation, tuple(blocks)), made, numbers


def _flatten(document, prefix=""):
    for key, value in document.items():
        name = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, dict) and value:
            yield from _flatten(value, name)
        else:
            yield name, value


def _provenance_text(key: str, value) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list) and key.endswith("command_line") and all(isinstance(v, str) for v in value):
        return shlex.join(value)
    if isinstance(value, (list, dict)):
        return json.dumps(value, separators=(", ", ": "))
    return str(value)


def provenance_section(sources: list[tuple[str, dict]], files: dict) -> Section:
    """The provenance table, one column per (label, provenance dict) in ``sources``, and the input files."""
    flat = [dict(_flatten(document)) for _, document in sources]
    keys = list(dict.fromkeys(key for rows in flat for key in rows))
    rows = tuple((key, *[Cell(_provenance_text(key, rows[key]) if key in rows else "", "wrap") for rows in flat])
                 for key in keys)
    blocks = [Table("provenance", "What produced the fit and this report", ("key", *[label for label, _ in sources]),
                    rows, row_header=True)]
    if not sources[0][1]:
        blocks.insert(0, Paragraph("RESULT.json holds no provenance."))
    blocks.append(Table("inputs", "Input files", ("role", "path", "SHA-256"),
                        tuple((role, Cell(f["path"], "wrap"), Cell(f["sha256"], "wrap")) for role, f in files.items()),
                        row_header=True))
    return Section("section-provenance", "Provenance", "Package versions, source revision, dtype, seeds and command "
                   "lines of the fit, the law checks and this report, and the files read.", tuple(blocks))

