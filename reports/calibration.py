"""The calibration report: what was measured, what was fitted, how sure we are, whether the physics held.

:func:`build_report` turns checked inputs (:func:`reports.inputs.load_inputs`)
into a :class:`Report` (figures, tables, numbers), putting together the
sections of :mod:`reports.sections` in page order; :func:`write_report`
writes it as one self-contained HTML page, a PNG per figure and report.json,
atomically. Nothing here fits or renders; the numbers come from the inputs.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import math
import os
import shutil
import sys
import uuid

import numpy as np

from reports import figures
from reports.html import render_page
from reports.inputs import ReportInputError, ReportInputs
from reports.sections import (bench_section, correlation_section, identifiability_section, images_sections,
                              laws_section, model_selection_section, parameter_rows, parameters_section,
                              provenance_section, radiance_unit, summary_line, summary_section)

__all__ = ["Report", "build_report", "check_output_directory", "write_report"]

REPORT_KIND = "shadowfit.report"
REPORT_FORMAT_VERSION = 1
TITLE = "shadowfit calibration report"
REPORT_PACKAGES = ("numpy", "matplotlib")  # what formats the report, besides Python


@dataclasses.dataclass(frozen=True)
class Report:
    """A built report, ready to write.

    Attributes:
        title: page title.
        summary: the one-line summary (model, convergence, chi^2/dof, law violations).
        summary_class: "" or "warning" (not converged, or a law violated).
        sections: the page's :class:`reports.html.Section` list, in order.
        figures: figure name -> matplotlib Figure, in page order.
        numbers: the report.json document.
    """

    title: str
    summary: str
    summary_class: str
    sections: tuple
    figures: dict
    numbers: dict


# --- the report ----------------------------------------------------------------------------------

def _report_provenance(given: dict | None) -> dict:
    """The given provenance; package versions of its own only where none are given (``reports``
    does not import :mod:`shadowfit.provenance`, which imports JAX through its package)."""
    given = dict(given or {})
    if "versions" in given:
        return given
    versions = {"python": sys.version.split()[0]}
    for name in REPORT_PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return {"versions": versions, **given}


def build_report(inputs: ReportInputs, provenance: dict | None = None) -> Report:
    """The calibration report of checked inputs.

    Args:
        inputs: from :func:`reports.inputs.load_inputs`.
        provenance: what produced the report (e.g. {"command_line": [...], "created_utc": ...}); shown
            beside RESULT.json's own provenance, with the report's Python, NumPy and matplotlib versions.

    Returns:
        A :class:`Report`: sections in page order (summary, images, penumbra profile, parameters,
        correlations, identifiability, model selection, law checks, speed against error,
        provenance), its figures and the report.json numbers.
    """
    result = inputs.result
    summary, summary_class, summary_numbers = summary_line(result, inputs.laws)
    made = {}
    sections = [summary_section(result)]
    image_sections, image_figures, image_numbers = images_sections(inputs.images, radiance_unit(result))
    sections += image_sections
    made.update(image_figures)
    rows = parameter_rows(result, inputs.truth)
    sections.append(parameters_section(rows, inputs.truth is not None))
    correlation, correlation_figures = correlation_section(result)
    sections.append(correlation)
    made.update(correlation_figures)
    sections.append(identifiability_section(result))
    selection, selection_numbers = model_selection_section(result)
    sections.append(selection)
    laws, law_figures, law_numbers = laws_section(inputs.laws)
    sections.append(laws)
    made.update(law_figures)
    bench, bench_figures, bench_numbers = bench_section(inputs.bench)
    sections.append(bench)
    made.update(bench_figures)
    fit_provenance = result.get("provenance") or {}
    report_provenance = _report_provenance(provenance)
    laws_provenance = (inputs.laws or {}).get("provenance")
    sources = [("fit (RESULT.json)", fit_provenance)]
    if isinstance(laws_provenance, dict):
        sources.append(("law checks (LAWS.json)", laws_provenance))
    sources.append(("report", report_provenance))
    sections.append(provenance_section(sources, inputs.files))
    numbers = {
        "format_version": REPORT_FORMAT_VERSION, "kind": REPORT_KIND, "summary": summary_numbers,
        "parameters": rows, "correlation": result["correlation"],
        "identifiability": result.get("identifiability"), "model_selection": selection_numbers,
        "residuals": image_numbers["residuals"], "profile": image_numbers["profile"], "laws": law_numbers,
        "verdicts": {
            "converged": result["converged"],
            "identifiability": [v["message"] for v in result.get("identifiability") or []],
            "inverse_square": None if law_numbers is None or law_numbers["inverse_square"] is None
            else law_numbers["inverse_square"]["verdict"],
            "cosine": [] if law_numbers is None else [s["verdict"] for s in law_numbers["cosine"]],
            "law_violations": None if law_numbers is None else law_numbers["violations"]},
        "benchmark": bench_numbers,
        "figures": {name: f"figures/{name}.png" for name in made},
        "inputs": inputs.files,
        "provenance": {"fit": fit_provenance, "laws": laws_provenance if isinstance(laws_provenance, dict) else None,
                       "report": report_provenance},
    }
    return Report(title=TITLE, summary=summary, summary_class=summary_class, sections=tuple(sections),
                  figures=made, numbers=_json_safe(numbers))


def _json_safe(value):
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


# --- writing -------------------------------------------------------------------------------------

def check_output_directory(out_dir, force: bool = False) -> str:
    """The absolute output path, after checking it can be written: its parent is a directory, and
    it does not exist unless ``force``. Cheap; a caller may run it before loading any input.

    Raises:
        ReportInputError: ``out_dir`` exists and not ``force``, or its parent does not exist.
    """
    path = os.path.abspath(os.fspath(out_dir))
    parent = os.path.dirname(path)
    if not os.path.isdir(parent):
        raise ReportInputError(f"-o {out_dir}: the parent directory {parent} does not exist")
    if os.path.lexists(path) and not force:
        raise ReportInputError(f"-o {out_dir} exists (give --force to replace it)")
    return path


def _write_tree(report: Report, directory: str) -> dict:
    figure_dir = os.path.join(directory, "figures")
    os.mkdir(figure_dir)
    pngs, written = {}, {}
    for name, figure in report.figures.items():
        png = figures.figure_png(figure)
        pngs[name] = png
        written[name] = os.path.join(figure_dir, f"{name}.png")
        with open(written[name], "wb") as handle:
            handle.write(png.data)
    page = render_page(report.title, report.summary, report.summary_class, report.sections, pngs)
    with open(os.path.join(directory, "report.html"), "w", encoding="utf-8") as handle:
        handle.write(page)
    with open(os.path.join(directory, "report.json"), "w", encoding="utf-8") as handle:
        json.dump(report.numbers, handle, indent=2, allow_nan=False, ensure_ascii=False)
        handle.write("\n")
    return written


def _remove(path: str):
    """Remove a retired output (a directory, or whatever else stood at the path); best effort."""
    if os.path.isdir(path) and not os.path.islink(path):
        shutil.rmtree(path, ignore_errors=True)
    else:
        try:
            os.remove(path)
        except OSError:
            pass


def write_report(report: Report, out_dir, force: bool = False) -> dict:
    """Write the report atomically: DIR/report.html, DIR/report.json and DIR/figures/<name>.png.

    Everything is written into a hidden sibling directory first and renamed into place when
    complete, so a failure leaves neither DIR nor the temporary directory; with ``force`` an
    existing DIR is replaced only then.

    Args:
        report: from :func:`build_report`.
        out_dir: the directory to create.
        force: replace ``out_dir`` if it exists.

    Returns:
        {"directory", "html", "json": paths, "figures": {name: path}}, as absolute paths.

    Raises:
        ReportInputError: ``out_dir`` exists and not ``force`` (checked before anything is
            written), or its parent directory does not exist.
    """
    path = check_output_directory(out_dir, force)
    parent, base = os.path.split(path)
    staging = os.path.join(parent, f".{base}.{uuid.uuid4().hex}.partial")
    os.mkdir(staging)  # hidden sibling, same file system: the rename below is atomic
    try:
        written = _write_tree(report, staging)
        if os.path.lexists(path):
            if not force:
                raise ReportInputError(f"-o {out_dir} exists (give --force to replace it)")
            retired = os.path.join(parent, f".{base}.{uuid.uuid4().hex}.old")
            os.rename(path, retired)
            try:
                os.rename(staging, path)
            except BaseException:
                os.rename(retired, path)
                raise
            _remove(retired)
        else:
            os.rename(staging, path)
    except BaseException:
        if os.path.lexists(staging):
            shutil.rmtree(staging, ignore_errors=True)
        raise
    return {"directory": path, "html": os.path.join(path, "report.html"), "json": os.path.join(path, "report.json"),
            "figures": {name: os.path.join(path, "figures", os.path.basename(p)) for name, p in written.items()}}
