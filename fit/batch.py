"""Batch fitting of many capture directories on Dask distributed (``shadowfit batch``).

:func:`fit_many` fits each capture as ``shadowfit fit`` would (the same RESULT.json and RESULT.npz,
under OUTDIR/LABEL/), on a ``LocalCluster`` of worker processes or on an existing Dask cluster
given by its scheduler address, and keeps OUTDIR/summary.json and summary.csv up to date as the
results arrive (:mod:`fit.batch_table`). The task each worker runs is
:func:`fit.batch_worker.run_task`. docs/batch.md describes the files, the statuses, the retries
and how to run on a cluster.

Fault tolerance: a bad capture is a failed row, never an exception; a worker that dies mid-task
(killed, out of memory) has its task run again on another worker by the scheduler, until the task
has been on ``allowed_failures + 1`` workers that died (Dask's
``distributed.scheduler.allowed-failures``); then it is a failed row. Every file is written
atomically, so a killed worker leaves no half-written result (stale temporary files are removed).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import os
import re
import sys
import time
import uuid
from pathlib import Path

from fit import batch_table, batch_worker

ALLOWED_FAILURES = 3  # worker deaths a task survives (Dask's own default); one more and it is a failed row
PROGRESS_INTERVAL_S = 10.0  # [s]: a progress line at least this often while fits run
CONNECT_TIMEOUT_S = 30.0  # [s]: to reach a scheduler given by address
POLL_S = 0.1  # [s]: between looks at the finished tasks


class BatchInputError(ValueError):
    """Bad input to a batch (a capture directory, OUTDIR, an option): one line, nothing written."""


@dataclasses.dataclass(frozen=True)
class BatchResult:
    """A finished batch: the table's rows (one per capture, in the order given), their counts by
    status, OUTDIR, the dashboard address (None where the cluster has none) and the seconds taken."""

    rows: tuple
    counts: dict
    outdir: Path
    dashboard: str | None
    wall_s: float

    @property
    def failed(self) -> int:
        return self.counts.get("failed", 0)


def labels(directories) -> list:
    """Each capture's folder name under OUTDIR: its path relative to the captures' common parent,
    with ``/`` as ``__`` (a single capture: its own name). Deterministic, so ``--resume`` finds
    them again."""
    paths = [Path(os.path.abspath(d)) for d in directories]
    if len(paths) == 1:
        return [paths[0].name or "capture"]
    common = Path(os.path.commonpath(paths))
    return [re.sub(r"[^A-Za-z0-9._-]", "_", "__".join(p.relative_to(common).parts)) or "capture" for p in paths]


def default_workers() -> int:
    """Worker processes of a LocalCluster: one per CPU core this process may use."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def check_inputs(directories, outdir, workers, resume: bool, force: bool) -> None:
    """Refuse bad input before anything is written (:class:`BatchInputError`, one line)."""
    if not directories:
        raise BatchInputError("give at least one capture directory")
    seen = {}
    for directory in directories:
        path = Path(directory)
        if not path.is_dir():
            raise BatchInputError(f"capture directory not found: {directory}")
        key = os.path.abspath(path)
        if key in seen:
            raise BatchInputError(f"capture directory {directory} is given twice (also as {seen[key]})")
        seen[key] = directory
    names = labels(directories)
    if len(set(names)) < len(names):
        twice = next(n for n in names if names.count(n) > 1)
        raise BatchInputError(f"two capture directories would share the output folder {twice!r} (their paths differ "
                              f"only in characters other than letters, digits, '.', '_' and '-'); rename one")
    if workers is not None and workers < 1:
        raise BatchInputError(f"--workers must be >= 1, got {workers}")
    if resume and force:
        raise BatchInputError("give either --resume or --force, not both")
    outdir = Path(outdir)
    if outdir.exists() and not outdir.is_dir():
        raise BatchInputError(f"-o/--output {outdir} is a file, expected a directory")
    if not outdir.parent.is_dir():
        raise BatchInputError(f"-o/--output: parent directory {outdir.parent} does not exist")
    if outdir.is_dir() and any(outdir.iterdir()) and not (resume or force):
        raise BatchInputError(f"-o/--output {outdir} exists and is not empty (give --resume to continue it "
                              f"or --force to fit everything again)")


@contextlib.contextmanager
def dask_client(workers=None, scheduler=None, allowed_failures: int = ALLOWED_FAILURES):
    """A Dask client: of a new LocalCluster of ``workers`` processes (one thread each: a fit at a
    time per process, XLA using the cores), or of the cluster whose scheduler is at ``scheduler``.
    Both are closed on exit (an existing cluster keeps running)."""
    import dask
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError) as error:
            raise BatchInputError(f"--scheduler {scheduler}: cannot connect ({batch_worker.one_line(error)})") from None
        with client:
            yield client
        return
    import logging

    with dask.config.set({"distributed.scheduler.allowed-failures": allowed_failures}):
        cluster = LocalCluster(n_workers=workers or default_workers(), threads_per_worker=1, processes=True,
                               dashboard_address=":0", silence_logs=logging.ERROR)
    with cluster, Client(cluster) as client:
        yield client


def dashboard_address(client, local: bool) -> str | None:
    """The Dask dashboard's address where one is served: Dask's dashboard needs bokeh where the
    scheduler runs (here, for a LocalCluster)."""
    import importlib.util

    if local and importlib.util.find_spec("bokeh") is None:
        return None
    try:
        services = client.scheduler_info().get("services", {})
    except (OSError, TimeoutError):
        return None
    return client.dashboard_link if "dashboard" in services else None


def fit_many(directories, outdir, options=None, workers=None, scheduler=None, client=None, resume: bool = False,
             force: bool = False, truth_from_capture: bool = False, allowed_failures: int = ALLOWED_FAILURES,
             progress=None, command_line=None) -> BatchResult:
    """Fit many capture directories on Dask and write OUTDIR (docs/batch.md).

    Args:
        directories: capture directories (docs/capture.md); the table and RESULT.json record
            their absolute paths.
        outdir: where to write: OUTDIR/LABEL/RESULT.json, RESULT.npz and BATCH.json per capture,
            OUTDIR/summary.json and summary.csv, OUTDIR/logs/ (one log per worker process).
            Must not hold anything unless ``resume`` or ``force``.
        options: the fit options of every capture (:class:`shadowfit.pipeline.FitOptions`).
        workers: worker processes of the LocalCluster (default: one per CPU core).
        scheduler: the address of a running Dask scheduler (``tcp://host:8786``) to use instead.
        client: a ``distributed.Client`` to use instead (the caller's cluster).
        resume: keep every capture whose earlier result is complete and matches its inputs
            (:func:`fit.batch_table.resumable_row`) and fit only the others.
        force: fit every capture again, whatever OUTDIR holds.
        truth_from_capture: compare with each capture's own truth.json where it has one (adds
            truth and pulls, as ``shadowfit fit --truth DIR/truth.json``).
        allowed_failures: worker deaths a task survives on the LocalCluster (an existing cluster
            keeps its scheduler's ``distributed.scheduler.allowed-failures``).
        progress: ``progress(line)`` for the progress lines (default: stderr).
        command_line: for RESULT.json's provenance (default ``sys.argv``).

    Returns:
        :class:`BatchResult`.

    Raises:
        BatchInputError: bad input (nothing written).
    """
    from shadowfit.pipeline import FitOptions

    options = FitOptions() if options is None else options
    directories = [str(d) for d in directories]
    check_inputs(directories, outdir, workers, resume, force)
    say = progress or (lambda line: print(line, file=sys.stderr, flush=True))
    # absolute paths: a worker of another machine or working directory reads and writes the same files
    directories = [os.path.abspath(d) for d in directories]
    outdir = Path(os.path.abspath(outdir))
    names = labels(directories)
    command_line = tuple(sys.argv if command_line is None else command_line)
    run = uuid.uuid4().hex[:12]  # this run's id, in the task keys and the worker logs
    tasks = []
    for directory, label in zip(directories, names):
        truth = Path(directory) / "truth.json"
        own = dataclasses.replace(options, truth=str(truth)) if truth_from_capture and truth.is_file() else options
        tasks.append(batch_worker.Task(directory=directory, label=label, outdir=str(outdir), options=own,
                                       command_line=command_line, run=run))
    rows = {label: batch_table.pending_row(d, label) for d, label in zip(directories, names)}
    if resume:
        for task in tasks:
            kept = batch_table.resumable_row(task.directory, task.label, outdir,
                                             batch_worker.inputs_sha256(task.directory, task.options))
            if kept is not None:
                rows[task.label] = kept
    todo = [task for task in tasks if rows[task.label]["status"] == "pending"]
    outdir.mkdir(exist_ok=True)
    meta = {"outdir": str(outdir), "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(
        timespec="seconds"), "command_line": list(command_line), "options": dataclasses.asdict(options),
        "truth_from_capture": truth_from_capture}
    batch_table.write_summary(outdir, list(rows.values()), meta, complete=not todo)
    kept = len(tasks) - len(todo)
    say(f"shadowfit: batch: {len(tasks)} captures, {len(todo)} to fit"
        + (f", {kept} kept from the earlier run (--resume)" if resume else ""))
    clock = time.perf_counter()
    dashboard = None
    if todo:
        with (contextlib.nullcontext(client) if client is not None
              else dask_client(workers, scheduler, allowed_failures)) as active:
            dashboard = dashboard_address(active, local=client is None and scheduler is None)
            say(f"shadowfit: batch: {len(active.scheduler_info().get('workers', {}))} workers at "
                f"{active.scheduler.address}; dashboard: "
                f"{dashboard or 'none (Dask serves one where bokeh is installed: pip install bokeh)'}")
            _run(active, todo, rows, outdir, meta, say, clock, allowed_failures)
    for folder in [outdir] + [outdir / task.label for task in tasks]:  # what killed writers left
        batch_worker.remove_stale_temporaries(folder)
    attempts = _attempts(outdir, run)
    for label, r in rows.items():
        if not r["resumed"] and r["status"] != "pending":
            r["attempts"] = attempts.get(label, r.get("attempts"))
    final = list(rows.values())
    batch_table.write_summary(outdir, final, meta, complete=True)
    tally = batch_table.counts(final)
    wall_s = time.perf_counter() - clock
    say(f"shadowfit: batch: done in {wall_s:.0f} s: " + ", ".join(f"{n} {s}" for s, n in tally.items() if n)
        + f"; table: {outdir / batch_table.SUMMARY_CSV}")
    return BatchResult(rows=tuple(final), counts=tally, outdir=outdir, dashboard=dashboard, wall_s=wall_s)


def _run(client, todo, rows, outdir, meta, say, clock, allowed_failures) -> None:
    """Submit the tasks, and fill ``rows`` (and the summary files) as their results arrive; a
    progress line after each result and every PROGRESS_INTERVAL_S while fits run."""
    from distributed import as_completed

    futures = {client.submit(batch_worker.run_task, task, key=f"shadowfit-fit-{task.label}-{task.run}", pure=False,
                             retries=0): task for task in todo}
    with contextlib.suppress(Exception):  # the scheduler's own limit (a running scheduler keeps its setting)
        allowed_failures = client.run_on_scheduler(_scheduler_allowed_failures)
    completed = as_completed(futures)
    finished, last = 0, time.perf_counter()
    try:
        while finished < len(todo):
            ready = completed.next_batch(block=False)
            for future in ready:
                task = futures[future]
                rows[task.label] = _row_of(future, task, allowed_failures)
                finished += 1
            now = time.perf_counter()
            if ready:
                batch_table.write_summary(outdir, list(rows.values()), meta, complete=False)
            if ready or now - last >= PROGRESS_INTERVAL_S:
                say(_progress_line(rows, len(todo), finished, now - clock, _running(client, futures)))
                last = now
            if not ready:
                time.sleep(POLL_S)
    except KeyboardInterrupt:
        for future in futures:
            future.cancel()
        raise


def _scheduler_allowed_failures(dask_scheduler=None) -> int:
    """Runs on the scheduler: its ``distributed.scheduler.allowed-failures``."""
    return int(dask_scheduler.allowed_failures)


def _row_of(future, task, allowed_failures) -> dict:
    """A finished future's row: the task's own, or a failed one for a task the cluster gave up on."""
    if future.status == "finished":
        return future.result()
    if future.status == "cancelled":
        reason = "cancelled on the cluster"
    else:
        error = future.exception()
        deaths = allowed_failures + 1
        reason = (f"the workers fitting it died {deaths} time{'s' if deaths > 1 else ''} (killed or out of memory; "
                  f"allowed-failures = {allowed_failures})" if type(error).__name__ == "KilledWorker"
                  else f"{type(error).__name__}: {batch_worker.one_line(error)}")
    return batch_table.row(task.directory, task.label, None, {}, reason=reason)


def _running(client, futures) -> int:
    keys = {future.key for future in futures if not future.done()}
    try:
        processing = client.processing()
    except (OSError, TimeoutError):
        return 0
    return sum(1 for tasks in processing.values() for key in tasks if key in keys)


def _progress_line(rows, total: int, finished: int, elapsed_s: float, running: int) -> str:
    tally = batch_table.counts(list(rows.values()))
    fitted = sum(tally[s] for s in batch_table.FITTED)
    left = total - finished
    eta = f"about {elapsed_s / finished * left:.0f} s left" if finished and left else "none left"
    waiting = max(left - running, 0)
    return (f"shadowfit: batch: {finished}/{total} done ({fitted} fitted, {tally['failed']} failed), {running} running, "
            f"{waiting} waiting; {elapsed_s:.0f} s elapsed, {eta}")


def _attempts(outdir, run: str) -> dict:
    """label -> how many times a worker started its fit in this run, from the worker logs (a worker
    killed mid-fit leaves a start without its done)."""
    counts: dict = {}
    for path in (Path(outdir) / batch_worker.LOGS).glob("*.log"):
        for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
            parts = line.split()
            if len(parts) >= 4 and parts[1] == "start" and parts[3] == f"run={run}":
                counts[parts[2]] = counts.get(parts[2], 0) + 1
    return counts
