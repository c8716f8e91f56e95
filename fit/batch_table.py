"""The batch's results table: one row per capture, OUTDIR/summary.json and summary.csv, and the
``--resume`` check.

A row holds the capture's directory and label (its folder under OUTDIR), its status, the model,
every fitted value with its standard error (vectors as ``size[0]``, ``size[1]``; with truth also
``NAME_true`` and ``NAME_pull``), the fitted combinations and derived quantities (their units in
the row's ``units``, summary.json only), reduced chi^2,
iterations, wall time, worker, what was compiled, and the one-line reason of a failure. The
statuses (:data:`STATUSES`): ``ok``; ``model_mismatch`` (fitted, but chi^2 is beyond what the
noise allows: RESULT.json's ``model_mismatch``); ``not_converged`` (fitted, but the solver did not
converge); ``failed`` (nothing fitted: see ``reason``); ``pending`` (not finished yet).

Both files are rewritten atomically (a temporary file moved into place) each time a row arrives,
so a crash leaves a valid table of what finished (docs/batch.md).
"""

from __future__ import annotations

import csv
import datetime
import io
import json
from pathlib import Path

STATUSES = ("ok", "model_mismatch", "not_converged", "failed", "pending")
FITTED = ("ok", "model_mismatch", "not_converged")
SUMMARY_JSON = "summary.json"
SUMMARY_CSV = "summary.csv"
FIXED_COLUMNS = ("directory", "label", "status", "reason", "model", "structure", "converged", "reduced_chi2", "chi2",
                 "dof", "iterations", "wall_s", "worker", "attempts", "programs_compiled", "xla_compilations",
                 "cache_loads", "resumed", "result")


def structure(document: dict) -> str:
    """The fit structure a RESULT document was fitted with, in words: the model and its free
    parameters, the pixel mapping, the measurement model, the dtype and the solver. Captures of one
    structure share their compiled programs."""
    data = document.get("data", {})
    names = ",".join(document.get("parameters", {}))
    return (f"{document.get('model')}({names}) {data.get('pixel_mapping')} "
            f"{data.get('measurement', {}).get('kind')} {data.get('dtype')} {document.get('solver')}")


def status_of(document: dict) -> str:
    if document.get("model_mismatch") is not None:
        return "model_mismatch"
    return "ok" if document.get("converged") else "not_converged"


def _scalars(name: str, entry: dict) -> dict:
    """NAME, NAME_se (and NAME_true, NAME_pull) columns of one RESULT parameter or combination entry."""
    values = entry["value"] if isinstance(entry["value"], list) else [entry["value"]]
    errors = entry["standard_error"] if isinstance(entry["standard_error"], list) else [entry["standard_error"]]
    trues = entry.get("true")
    pulls = entry.get("pull")
    trues = None if trues is None else (trues if isinstance(trues, list) else [trues])
    pulls = None if pulls is None else (pulls if isinstance(pulls, list) else [pulls])
    out = {}
    for k, (value, error) in enumerate(zip(values, errors)):
        column = name if len(values) == 1 else f"{name}[{k}]"
        out[column] = value
        out[f"{column}_se"] = error
        if trues is not None:
            out[f"{column}_true"] = trues[k]
        if pulls is not None:
            out[f"{column}_pull"] = pulls[k]
    return out


def row(directory: str, label: str, document: dict | None, entry: dict, reason: str | None = None,
        resumed: bool = False) -> dict:
    """The table's row of one capture: from its RESULT document (None for a failure, with its
    ``reason``) and the worker's ``entry`` (wall_s, worker, compile counts)."""
    out = {"directory": directory, "label": label, "status": "failed" if document is None else status_of(document),
           "reason": reason, "model": None, "structure": None, "converged": None, "reduced_chi2": None,
           "chi2": None, "dof": None, "iterations": None, "wall_s": entry.get("wall_s"),
           "worker": entry.get("worker"), "attempts": entry.get("attempts"),
           "programs_compiled": entry.get("programs_compiled"), "xla_compilations": entry.get("xla_compilations"),
           "cache_loads": entry.get("cache_loads"), "resumed": resumed,
           "result": None if document is None else f"{label}/RESULT.json"}
    if document is None:
        return out
    out.update(model=document.get("model"), structure=structure(document), converged=document.get("converged"),
               reduced_chi2=document.get("reduced_chi2"), chi2=document.get("chi2"), dof=document.get("dof"),
               iterations=document.get("iterations"))
    if document.get("model_mismatch") is not None:
        out["reason"] = document["model_mismatch"].get("message")
    units = {}
    for group in ("parameters", "combinations", "derived"):
        for name, value in (document.get(group) or {}).items():
            out.update(_scalars(name, value))
            units[name] = value.get("unit")
    out["units"] = units  # summary.json only: parameter name -> unit
    return out


def pending_row(directory: str, label: str) -> dict:
    return {**{name: None for name in FIXED_COLUMNS}, "directory": directory, "label": label, "status": "pending",
            "resumed": False}


def columns(rows) -> list:
    """The fixed columns, then every value column in the order the rows first give them (a row's
    ``units`` mapping is summary.json's alone)."""
    out = list(FIXED_COLUMNS)
    for r in rows:
        out.extend(name for name in r if name not in out and name != "units")
    return out


def counts(rows) -> dict:
    return {status: sum(r["status"] == status for r in rows) for status in STATUSES}


def write_summary(outdir, rows, meta: dict, complete: bool) -> None:
    """Rewrite OUTDIR/summary.json and summary.csv atomically from ``rows`` (in the batch's order)."""
    from shadowfit.output import staged_outputs

    outdir = Path(outdir)
    now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    document = {"kind": "shadowfit.batch_summary", "format_version": 1, **meta, "updated_utc": now,
                "complete": complete, "counts": counts(rows), "columns": columns(rows), "rows": list(rows)}
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=document["columns"], lineterminator="\n", extrasaction="ignore")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: ("" if v is None else v) for k, v in r.items()})
    with staged_outputs() as stage:
        stage.json(outdir / SUMMARY_JSON, document)
        with stage.open(outdir / SUMMARY_CSV) as handle:
            handle.write(text.getvalue().encode("utf-8"))


def read_summary(outdir) -> dict:
    """OUTDIR/summary.json, parsed; ValueError with one line if it is not one."""
    path = Path(outdir) / SUMMARY_JSON
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: cannot read a batch summary ({' '.join(str(error).split())})") from None
    if not isinstance(document, dict) or document.get("kind") != "shadowfit.batch_summary":
        raise ValueError(f"{path}: not a batch summary (kind must be \"shadowfit.batch_summary\")")
    return document


def resumable_row(directory: str, label: str, outdir, digest: str) -> dict | None:
    """The row of a capture whose earlier result can be kept by ``--resume``, or None to fit it again.

    Kept: OUTDIR/LABEL/BATCH.json records the same inputs' hash (``digest``: the capture's files
    and the fit options, :func:`fit.batch_worker.inputs_sha256`), and RESULT.json and RESULT.npz
    are there with the hashes BATCH.json recorded when they were written (so neither is half
    written nor from another run)."""
    from fit.batch_worker import BATCH_FILE, IMAGES_FILE, RESULT_FILE, file_sha256

    folder = Path(outdir) / label
    try:
        entry = json.loads((folder / BATCH_FILE).read_text(encoding="utf-8"))
        if entry.get("inputs_sha256") != digest:
            return None
        if file_sha256(folder / RESULT_FILE) != entry.get("result_sha256"):
            return None
        if file_sha256(folder / IMAGES_FILE) != entry.get("images_sha256"):
            return None
        document = json.loads((folder / RESULT_FILE).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
        return None
    return row(directory, label, document, entry, resumed=True)
