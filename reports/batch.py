"""The batch report (``shadowfit report --batch OUTDIR``): the results table of a batch in HTML, and
each fitted parameter across the captures.

Reads OUTDIR/summary.json (``shadowfit batch``, docs/batch.md) and nothing else: one
self-contained page like the calibration report (figures embedded, no scripts), the figures also
as PNGs, the numbers as report.json, written atomically by :func:`reports.calibration.write_report`.

The figures: per fitted parameter (each vector component on its own), the value with its
standard-error bar against the capture's order in the batch, or against a series value given per
capture (``series``: the light's distance, a date, ...); and, where the captures had truth files,
the pulls (value - true) / standard error of every parameter with the 1 and 3 sigma bands.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
from pathlib import Path

from matplotlib.ticker import MaxNLocator

from reports import figures
from reports.calibration import Report, _json_safe, _report_provenance
from reports.html import (Cell, FigureBlock, Paragraph, Section, Table, format_measurement, format_number, is_finite,
                          unit_text)
from reports.inputs import ReportInputError

SUMMARY_KIND = "shadowfit.batch_summary"
TITLE = "shadowfit batch report"
REPORT_KIND = "shadowfit.batch_report"
SERIES_HEADER = ("capture",)  # the series file's first column: a capture's directory or label
PULL_BANDS = (1.0, 3.0)  # [standard errors]: bands drawn on the pulls figure
SKIP_SUFFIXES = ("_se", "_true", "_pull")
ORDER_LABEL = "capture (order in the batch)"


def load_summary(outdir) -> dict:
    """OUTDIR/summary.json, checked: a batch summary whose rows each have a label and a status.

    Raises:
        ReportInputError: one line naming the file and what is wrong.
    """
    path = Path(outdir) / "summary.json"
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ReportInputError(f"--batch {outdir}: no summary.json (is it a shadowfit batch output directory?)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ReportInputError(f"{path}: cannot read ({' '.join(str(error).split())})") from None
    if not isinstance(document, dict) or document.get("kind") != SUMMARY_KIND:
        raise ReportInputError(f"{path}: not a batch summary (kind must be \"{SUMMARY_KIND}\")")
    rows = document.get("rows")
    if not isinstance(rows, list) or not all(isinstance(r, dict) and isinstance(r.get("label"), str)
                                             and isinstance(r.get("status"), str) for r in rows):
        raise ReportInputError(f"{path}: rows must be a list of objects, each with a label and a status")
    return document


def load_series(path, rows) -> tuple[str, dict]:
    """(the series' name, label -> value) from a CSV file of two columns: ``capture`` (a capture's
    directory, relative to the working directory or absolute, or its label) and the series value (its header names it,
    e.g. ``distance_m``). Captures it leaves out are not plotted.

    Raises:
        ReportInputError: unreadable, the wrong header, a value that is not a number, or a
            capture that is not in the batch.
    """
    by_directory = {r.get("directory"): r["label"] for r in rows}
    labels = {r["label"] for r in rows}
    try:
        with open(path, newline="", encoding="utf-8") as handle:
            lines = list(csv.reader(handle))
    except (OSError, UnicodeDecodeError) as error:
        raise ReportInputError(f"--series {path}: cannot read ({' '.join(str(error).split())})") from None
    if not lines or len(lines[0]) != 2 or lines[0][0].strip() != SERIES_HEADER[0]:
        raise ReportInputError(f"--series {path}: the header must be two columns, capture,NAME")
    name = lines[0][1].strip() or "series"
    values = {}
    for number, line in enumerate(lines[1:], start=2):
        if not line:
            continue
        capture = line[0].strip()
        label = capture if capture in labels else by_directory.get(os.path.abspath(capture))
        if label is None:
            raise ReportInputError(f"--series {path} line {number}: capture {capture!r} is not in the batch")
        try:
            value = float(line[1])
        except (IndexError, ValueError):
            raise ReportInputError(f"--series {path} line {number}: {name} must be a number, got "
                                   f"{line[1:] or ''!r}") from None
        values[label] = value
    return name, values


def parameter_columns(rows) -> list:
    """The value columns (NAME or NAME[k]) that have a standard-error column, in the table's order."""
    out = []
    for r in rows:
        for key in r:
            if f"{key}_se" in r and not key.endswith(SKIP_SUFFIXES) and key not in out:
                out.append(key)
    return out


def _units(rows) -> dict:
    units = {}
    for r in rows:
        units.update(r.get("units") or {})
    return units


def _unit_of(column: str, units: dict) -> str:
    return units.get(re.sub(r"\[\d+\]$", "", column)) or ""


def _slug(column: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", column).strip("-")


def _integer_ticks(axes, x_label) -> None:
    if x_label == ORDER_LABEL:  # captures are numbered: no tick between two
        axes.xaxis.set_major_locator(MaxNLocator(integer=True))


def parameter_figure(column, unit, xs, values, errors, x_label):
    """One parameter across the captures: value with its standard-error bar against x."""
    figure = figures.new_figure(6.4, 3.2)
    axes = figure.add_subplot()
    axes.errorbar(xs, values, yerr=errors, fmt="o", color="#2f5f98", ecolor="#2f5f98", capsize=3, markersize=4)
    axes.set_xlabel(x_label)
    axes.set_ylabel(f"{column} [{unit_text(unit)}]" if unit else column)
    _integer_ticks(axes, x_label)
    axes.set_title(f"{column} across the captures (error bars: 1 standard error)")
    axes.grid(True, alpha=0.3)
    return figure


def pulls_figure(series: dict, x_label):
    """Pulls (value - true) / standard error against x, one marker series per parameter."""
    figure = figures.new_figure(6.4, 3.4)
    axes = figure.add_subplot()
    low = min(min(x for x, _ in points) for points in series.values())
    high = max(max(x for x, _ in points) for points in series.values())
    for band, shade in zip(sorted(PULL_BANDS, reverse=True), ("0.93", "0.83")):  # the wide band first, under
        axes.axhspan(-band, band, color=shade, zorder=0)
    axes.axhline(0.0, color="0.4", linewidth=0.8)
    for column, points in series.items():
        axes.plot([x for x, _ in points], [p for _, p in points], "o", markersize=4, label=column)
    if low == high:
        axes.set_xlim(low - 0.5, high + 0.5)
    axes.set_xlabel(x_label)
    axes.set_ylabel("pull [standard errors]")
    _integer_ticks(axes, x_label)
    axes.set_title("pulls against the truth (bands: 1 and 3 standard errors)")
    axes.legend(fontsize="small", ncol=3)
    return figure


def build_batch_report(summary: dict, series: tuple | None = None, provenance: dict | None = None) -> Report:
    """The batch report of a checked summary (:func:`load_summary`).

    Args:
        summary: the parsed summary.json.
        series: (name, label -> value) to plot against (:func:`load_series`); default the capture's
            order in the batch.
        provenance: what produced the report (shown with the batch's command line).
    """
    rows = summary["rows"]
    counts = {status: sum(r["status"] == status for r in rows) for status in dict.fromkeys(r["status"] for r in rows)}
    summary_text = f"{len(rows)} captures: " + ", ".join(f"{n} {status}" for status, n in counts.items())
    if not summary.get("complete", False):
        summary_text += " (the batch had not finished when this table was written)"
    failed = counts.get("failed", 0) + counts.get("pending", 0)
    columns = parameter_columns(rows)
    units = _units(rows)
    header = ("#", "capture", "status", "model", "reduced chi²", "iterations", "wall [s]", "worker",
              *(f"{c} [{unit_text(_unit_of(c, units))}]" if _unit_of(c, units) else c for c in columns), "reason")
    body, classes = [], []
    for index, r in enumerate(rows):
        cells = [str(index), r["label"], r["status"], r.get("model") or "", format_number(r.get("reduced_chi2"), 4),
                 format_number(r.get("iterations")), format_number(r.get("wall_s"), 3), r.get("worker") or ""]
        cells += [Cell(format_measurement(r.get(c), r.get(f"{c}_se")) if c in r else "", "number") for c in columns]
        cells.append(r.get("reason") or "")
        body.append(tuple(cells))
        classes.append("violation" if r["status"] in ("failed", "pending") else
                       "unidentifiable" if r["status"] != "ok" else "")
    table = Table(id="captures", caption="one row per capture, in the batch's order (OUTDIR/summary.csv)",
                  header=header, rows=tuple(body), row_classes=tuple(classes), row_header=False)
    if series is None:
        x_label, x_of = ORDER_LABEL, {r["label"]: float(i) for i, r in enumerate(rows)}
    else:
        x_label, x_of = series
    made, blocks, numbers = {}, [], {}
    pulls = {}
    for column in columns:
        points = [(x_of[r["label"]], r[column], r[f"{column}_se"]) for r in rows
                  if r["label"] in x_of and is_finite(r.get(column)) and is_finite(r.get(f"{column}_se"))]
        if not points:
            continue
        name = f"parameter-{_slug(column)}"
        made[name] = parameter_figure(column, _unit_of(column, units), *zip(*points), x_label)
        blocks.append(FigureBlock(name=name, alt=f"{column} with error bars across the captures",
                                  caption=f"{column} of each fitted capture against {x_label}; error bars are 1 "
                                  f"standard error."))
        numbers[column] = [{"x": x, "value": v, "standard_error": e} for x, v, e in points]
        pull_points = [(x_of[r["label"]], r[f"{column}_pull"]) for r in rows
                       if r["label"] in x_of and is_finite(r.get(f"{column}_pull"))]
        if pull_points:
            pulls[column] = pull_points
    sections = [Section(id="table", heading="Captures", explanation="status, model, each fitted value with its "
                        "standard error, and why a capture failed.", blocks=(table,))]
    sections.append(Section(id="parameters", heading="Parameters across the captures",
                            explanation="each fitted parameter with its standard error, capture by capture.",
                            blocks=tuple(blocks) or (Paragraph("no capture was fitted: nothing to plot.", "warning"),)))
    if pulls:
        made["pulls"] = pulls_figure(pulls, x_label)
        pull_blocks = (FigureBlock(name="pulls", alt="pulls of every parameter across the captures",
                                   caption="(value - true) / standard error per capture, from each capture's "
                                   "truth.json; about 68 % should lie within the inner band."),)
        spread = [p for points in pulls.values() for _, p in points]
        mean = sum(spread) / len(spread)
        rms = math.sqrt(sum(p * p for p in spread) / len(spread))
        pull_blocks += (Paragraph(f"{len(spread)} pulls: mean {mean:+.2f}, root mean square {rms:.2f} "
                                  f"(1 for standard errors that describe the scatter)."),)
        sections.append(Section(id="pulls", heading="Pulls against the truth",
                                explanation="where the captures had truth files (shadowfit batch --with-truth).",
                                blocks=pull_blocks))
    report_provenance = _report_provenance(provenance)
    provenance_rows = (("batch command line", " ".join(summary.get("command_line") or [])),
                       ("batch written", str(summary.get("updated_utc", ""))),
                       ("report command line", " ".join(report_provenance.get("command_line") or [])),
                       ("report packages", ", ".join(f"{k} {v}" for k, v in report_provenance["versions"].items())))
    sections.append(Section(id="provenance", heading="Provenance", explanation="what produced the batch and this "
                            "report.", blocks=(Table(id="provenance-table", caption="", header=("what", "value"),
                                                     rows=tuple((k, Cell(v, "wrap")) for k, v in provenance_rows),
                                                     row_header=True),)))
    document = {"format_version": 1, "kind": REPORT_KIND, "summary": summary_text, "counts": counts,
                "x": x_label, "parameters": numbers, "pulls": {c: [{"x": x, "pull": p} for x, p in points]
                                                               for c, points in pulls.items()},
                "figures": {name: f"figures/{name}.png" for name in made}, "rows": rows,
                "provenance": {"batch": summary.get("command_line"), "report": report_provenance}}
    return Report(title=TITLE, summary=summary_text, summary_class="warning" if failed else "",
                  sections=tuple(sections), figures=made, numbers=_json_safe(document))
