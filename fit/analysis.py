"""The fit users run: identifiability handled, and the simplest model the data support chosen.

:func:`analyse` fits the requested (or default) free parameters, then

1. if albedo and radiance are degenerate (no patch of known albedo in view),
   refits with the albedo fixed at ``FIXED_ALBEDO`` and reports the product
   albedo x radiance, the combination the data determine;
2. if the light's size is free, fits the point model too (intensity
   I = L A of a vanishingly small light of the same shape) and compares the
   two by BIC = chi^2 + k ln n (and AIC = chi^2 + 2 k); the point model is
   chosen when its BIC is lower, when the size's relative standard error
   exceeds ``SIZE_RESOLVED_LIMIT``, or when radiance and size are degenerate.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from fit.capture_file import Capture
from fit.fitter import FitResult, default_free, fit_capture, scenes_from_capture
from fit.model import layout_for
from fit.outliers import OutlierError

FIXED_ALBEDO = 0.5  # [1]: where albedo and radiance are degenerate, the albedo is fixed here
SIZE_RESOLVED_LIMIT = 0.3  # [1]: relative standard error of the size beyond which it counts as unresolved


@dataclasses.dataclass(frozen=True)
class Analysis:
    """The outcome users read.

    Attributes:
        result: the chosen model's fit.
        model: "area" or "point".
        reason: why that model, in words.
        verdicts: unresolved directions of the first fit (with their remedies).
        combinations: name -> {value, standard_error, unit} of fitted combinations
            ("albedo_x_radiance" where the product is what the data determine).
        unidentified: parameters reported only through a combination.
        fixed: name -> value held fixed to fit a combination.
        selection: one row per model tried: model, free, k, chi2, aic, bic, converged,
            size_relative_error.
    """

    result: FitResult
    model: str
    reason: str
    verdicts: tuple
    combinations: dict
    unidentified: tuple
    fixed: dict
    selection: tuple


def _row(name, result: FitResult) -> dict:
    k, n = result.layout.size, result.used
    size_error = None
    for key in ("size", "radius"):
        if key in result.values:
            size_error = float(np.max(result.standard_errors[key] / result.values[key]))
    return {"model": name, "free": list(result.layout.names), "k": k, "chi2": result.chi2,
            "aic": result.chi2 + 2 * k, "bic": result.chi2 + k * math.log(max(n, 1)),
            "converged": result.converged, "size_relative_error": size_error}


def analyse(capture: Capture, free=None, solver: str = "lm", select_model: bool = True, progress=None,
            noise_known: bool = True, noise_known_exactly: bool = False, pose_progress=None,
            **fit_options) -> Analysis:
    """Fit a capture, name what it cannot determine, fit what it can, and choose the model.

    Args:
        capture: a loaded capture.
        free: parameter names, or None for the scene's default.
        solver: "lm" (the direct Levenberg-Marquardt), "jaxopt-lm", "gn" or "lbfgsb" (:mod:`fit.solvers`).
        select_model: also fit the point model where the size is free.
        progress: optional callable(message) for progress lines (also each solver iteration's).
        pose_progress: optional callable(done, total) after each pose of a model evaluation.
        noise_known, noise_known_exactly: see :func:`fit.fitter.fit_capture`.
        fit_options: passed to every :func:`fit.fitter.fit_capture` (starts, seed, dtype, max_iterations).
    """
    say = progress or (lambda message: None)
    noise = {"noise_known": noise_known, "noise_known_exactly": noise_known_exactly, "progress": progress,
             "pose_progress": pose_progress}
    scenes = scenes_from_capture(capture)
    free = tuple(default_free(scenes[0]) if free is None else free)
    say(f"fitting {', '.join(free)} ({solver}; the first fit of a structure includes compilation)")
    first = fit_capture(capture, free, solver, **noise, **fit_options)
    verdicts = first.verdicts
    combinations, unidentified, fixed = {}, (), {}
    area = first
    if any(v.kind == "product" for v in verdicts) and "albedo" in free and "radiance" in free:
        reduced = tuple(n for n in free if n != "albedo")
        say(f"albedo and radiance are degenerate: refitting {', '.join(reduced)} with the albedo fixed at {FIXED_ALBEDO}")
        area = fit_capture(capture, reduced, solver, albedo=FIXED_ALBEDO, **noise,
                           **fit_options)
        radiance, error = float(area.values["radiance"][0]), float(area.standard_errors["radiance"][0])
        combinations["albedo_x_radiance"] = {"value": FIXED_ALBEDO * radiance, "standard_error": FIXED_ALBEDO * error,
                                             "unit": "W/(m^2 sr)"}
        unidentified, fixed = ("albedo", "radiance"), {"albedo": FIXED_ALBEDO}
        free = reduced
    rows = [_row("area", area)]
    chosen, model_name, reason = area, "area", "the area model (no point model was tried)"
    size_name = next((n for n in ("size", "radius") if n in free), None)
    if select_model and size_name is not None:
        point_free = ("intensity",) + tuple(n for n in free if n not in ("radiance", size_name))
        say(f"fitting the point model ({', '.join(point_free)}) for model selection")
        try:
            point = fit_capture(capture, point_free, solver, albedo=fixed.get("albedo"), **noise,
                                **fit_options)
        except OutlierError as error:  # the point model leaves most values unexplained: it is rejected
            say(f"the point model does not describe the frames ({error}); keeping the area model")
            k = layout_for(point_free, scenes[0]).size
            rows.append({"model": "point", "free": list(point_free), "k": k, "chi2": None, "aic": None,
                         "bic": None, "converged": False, "size_relative_error": None,
                         "rejected": "more than half of the values are outliers of the point model"})
            return Analysis(result=area, model="area", reason=(
                "the area model: the point model leaves more than half of the values beyond 20 sigma "
                "(fit.outliers.OutlierError)"), verdicts=verdicts, combinations=combinations,
                unidentified=unidentified, fixed=fixed, selection=tuple(rows))
        rows.append(_row("point", point))
        area_row, point_row = rows
        degenerate = any(v.kind == "intensity" for v in verdicts)
        unresolved = area_row["size_relative_error"] is not None and (
            not math.isfinite(area_row["size_relative_error"]) or area_row["size_relative_error"] > SIZE_RESOLVED_LIMIT)
        if degenerate or unresolved or point_row["bic"] <= area_row["bic"] or not area.converged:
            why = []
            if degenerate:
                why.append("radiance and size are degenerate (far field)")
            if unresolved:
                why.append(f"the size's relative standard error {area_row['size_relative_error']:.3g} exceeds "
                           f"{SIZE_RESOLVED_LIMIT}")
            if point_row["bic"] <= area_row["bic"]:
                why.append(f"BIC prefers it ({point_row['bic']:.1f} vs {area_row['bic']:.1f})")
            if not area.converged:
                why.append("the area fit did not converge")
            chosen, model_name = point, "point"
            reason = "the point model: " + "; ".join(why) + "; the size is not resolved"
            if "radiance" not in unidentified:
                unidentified = unidentified + ("radiance", size_name)
        else:
            reason = (f"the area model: BIC {area_row['bic']:.1f} against {point_row['bic']:.1f} for the point model "
                      f"(the size is resolved to {area_row['size_relative_error']:.2g} relative)")
    return Analysis(result=chosen, model=model_name, reason=reason, verdicts=verdicts, combinations=combinations,
                    unidentified=unidentified, fixed=fixed, selection=tuple(rows))
