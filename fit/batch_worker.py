"""What a batch worker runs for one capture: the fit of ``shadowfit fit``, its files, a row of the table.

:func:`run_task` is the task :func:`fit.batch.fit_many` sends to the Dask workers. It fits the
capture with :func:`shadowfit.pipeline.fit_directory` (the code of ``shadowfit fit``, so the files
are the same), writes BATCH.json beside RESULT.json (the inputs' hash, the results' hashes, the
time, the worker and what was compiled: what ``--resume`` checks), appends a line to the worker's
log, and returns the capture's row. A capture that cannot be fitted becomes a failed row with a
one-line reason: the task itself never raises for a bad capture.

Compiled programs live in the worker process between tasks (``fit.evaluate`` keeps one pair of
chunk programs per fit structure), so captures of one structure compile once per worker; JAX's
persistent compilation cache (:func:`shadowfit.cli.use_compilation_cache`) is on in every worker
as in the command line. Each task counts honestly what it compiled: the fit's chunk programs
traced during the task (``programs_compiled``) and every XLA compilation of the process during the
task (``xla_compilations``; ``cache_loads`` of them came from the persistent cache instead).
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import os
import socket
import threading
import time
from pathlib import Path

BATCH_FILE = "BATCH.json"  # beside RESULT.json: what --resume checks
RESULT_FILE = "RESULT.json"
IMAGES_FILE = "RESULT.npz"
LOGS = "logs"  # OUTDIR/logs/: one file per worker process
HASH_BLOCK = 1 << 20  # bytes read at a time when hashing a capture's files
XLA_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"

_COUNTS = {"xla_compilations": 0, "cache_loads": 0}
_LOCK = threading.Lock()
_PREPARED = False


@dataclasses.dataclass(frozen=True)
class Task:
    """One capture of a batch: where it is, its label (its folder under OUTDIR), the fit options
    (:class:`shadowfit.pipeline.FitOptions`, with the capture's truth.json already chosen), the
    batch's OUTDIR and command line (for RESULT.json's provenance), and the batch run's id (in the
    worker log)."""

    directory: str
    label: str
    outdir: str
    options: object
    command_line: tuple
    run: str = ""


def prepare_worker() -> None:
    """Put this process in the command line's state, once: float64, the persistent compilation
    cache, and the compilation counters."""
    global _PREPARED
    import jax

    jax.config.update("jax_enable_x64", True)  # as shadowfit.cli.main: the fit computes in float64
    if _PREPARED:
        return
    from shadowfit.cli import use_compilation_cache

    use_compilation_cache()

    def on_duration(event, duration_s, **kwargs):
        if event == XLA_COMPILE_EVENT:
            with _LOCK:
                _COUNTS["xla_compilations"] += 1

    def on_event(event, **kwargs):
        if event == CACHE_HIT_EVENT:
            with _LOCK:
                _COUNTS["cache_loads"] += 1

    jax.monitoring.register_event_duration_secs_listener(on_duration)
    jax.monitoring.register_event_listener(on_event)
    _PREPARED = True


def fit_programs_compiled() -> int:
    """How many specialisations of the fit's compiled programs this process holds: the chunk
    programs of :mod:`fit.evaluate` (per structure one radiance and one tangents program, and with
    the footprint model its geometry program) and the
    whole-program residuals of jaxopt's solvers (:mod:`fit.fitter`). It grows by one per program
    traced and compiled, and never for a program served from memory."""
    from fit import evaluate, fitter

    count = sum(program._cache_size() for entry in evaluate._PROGRAMS.values() for program in entry
                if program is not None)
    return count + sum(entry[0]._cache_size() for entry in fitter._COMPILED.values())


def inputs_sha256(directory, options) -> str:
    """SHA-256 of what a capture's fit depends on: every file under the capture directory (path
    and bytes), the fit options, and the scene and truth files they name."""
    digest = hashlib.sha256()
    root = Path(directory)
    files = sorted(p for p in root.rglob("*") if p.is_file())
    extra = [Path(p) for p in (options.scene, options.truth) if p is not None]
    for path in files + extra:
        digest.update(str(path.relative_to(root) if path in files else path).encode("utf-8") + b"\0")
        with open(path, "rb") as handle:
            while block := handle.read(HASH_BLOCK):
                digest.update(block)
        digest.update(b"\0")
    digest.update(json.dumps(dataclasses.asdict(options), sort_keys=True).encode("utf-8"))
    return digest.hexdigest()


def file_sha256(path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(HASH_BLOCK):
            digest.update(block)
    return digest.hexdigest()


def worker_name() -> str:
    """The Dask worker's address, or host:pid outside a worker."""
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"{socket.gethostname()}:{os.getpid()}"


def log_line(outdir, message: str) -> None:
    """Append one line to this process's log, OUTDIR/logs/worker-HOST-PID.log (one write, O_APPEND)."""
    folder = Path(outdir) / LOGS
    folder.mkdir(parents=True, exist_ok=True)
    stamp = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="milliseconds")
    path = folder / f"worker-{socket.gethostname()}-{os.getpid()}.log"
    with open(path, "a", encoding="utf-8") as handle:
        handle.write(f"{stamp} {message}\n")


def remove_stale_temporaries(folder) -> int:
    """Remove the temporary files an interrupted atomic write left in ``folder`` (shadowfit.output's
    ``.NAME.HEX.tmp``); returns how many."""
    removed = 0
    for path in Path(folder).glob(".*.tmp"):
        path.unlink(missing_ok=True)
        removed += 1
    return removed


def one_line(error: BaseException) -> str:
    """An exception as one line: its message with whitespace collapsed, or its type's name."""
    text = " ".join(str(error).split())
    return text or type(error).__name__


def run_task(task: Task) -> dict:
    """Fit one capture of a batch and return its row (:func:`fit.batch_table.row`).

    Writes OUTDIR/LABEL/RESULT.json and RESULT.npz (as ``shadowfit fit`` does), then BATCH.json;
    a failure removes the capture's earlier files so that nothing stale passes for its result.
    """
    prepare_worker()
    from fit.batch_table import row
    from fit.capture_file import CaptureError
    from shadowfit.pipeline import FitInputError, fit_directory
    from shadowfit.scene_file import SceneError

    folder = Path(task.outdir) / task.label
    folder.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(folder)
    worker = worker_name()
    log_line(task.outdir, f"start {task.label} run={task.run} pid={os.getpid()} worker={worker}")
    programs_before = fit_programs_compiled()
    with _LOCK:
        counts_before = dict(_COUNTS)
    clock = time.perf_counter()
    document, reason = None, None
    try:
        digest = inputs_sha256(task.directory, task.options)
        outcome = fit_directory(task.directory, folder / RESULT_FILE, task.options, command_line=list(task.command_line))
        document = outcome.document
    except (FitInputError, CaptureError, SceneError, OSError, ValueError) as error:
        reason = one_line(error)
    except MemoryError:
        reason = "out of memory while fitting (host or accelerator); bin the frames (--binning B) or fit fewer poses"
    except Exception as error:  # noqa: BLE001: one bad capture never stops the batch; its row says why
        text = one_line(error)
        reason = ("out of memory while fitting (accelerator)" if "RESOURCE_EXHAUSTED" in text
                  else f"{type(error).__name__}: {text}")
    wall_s = time.perf_counter() - clock
    with _LOCK:
        compiled = {name: _COUNTS[name] - counts_before[name] for name in _COUNTS}
    compiled["programs_compiled"] = fit_programs_compiled() - programs_before
    entry = {"wall_s": wall_s, "worker": worker, "pid": os.getpid(), **compiled}
    if document is None:
        for name in (RESULT_FILE, IMAGES_FILE, BATCH_FILE):
            (folder / name).unlink(missing_ok=True)
        result = row(task.directory, task.label, None, entry, reason=reason)
    else:
        from shadowfit.output import write_json

        write_json(folder / BATCH_FILE, {
            "kind": "shadowfit.batch_entry", "format_version": 1, "directory": task.directory, "label": task.label,
            "inputs_sha256": digest, "options": dataclasses.asdict(task.options),
            "result_sha256": file_sha256(folder / RESULT_FILE), "images_sha256": file_sha256(folder / IMAGES_FILE),
            **entry})
        result = row(task.directory, task.label, document, entry)
    log_line(task.outdir, f"done {task.label} run={task.run} status={result['status']} wall_s={wall_s:.2f} "
                          f"programs_compiled={compiled['programs_compiled']} "
                          f"xla_compilations={compiled['xla_compilations']} cache_loads={compiled['cache_loads']}")
    return result
