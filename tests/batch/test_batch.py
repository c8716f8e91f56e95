"""`shadowfit batch` on Dask: the same results as `shadowfit fit`, failed rows, compilations per
worker, a killed worker, --resume after an interrupted run, and a separately started cluster.

Six 32 x 24 px captures of two structures (rect and disk lights), one of them corrupted, are
written once; `shadowfit fit` fits the five good ones in this process for the reference files.
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import jax
import pytest

from fit import batch_table, batch_worker
from fit.batch import labels
from shadowfit.cli import main
from shadowfit.pipeline import FitOptions
from tests.batch.captures import assert_same_result, corrupt, write_disk, write_rect

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
OPTIONS = ("--no-model-selection", "--with-truth")  # each capture's truth.json: pulls in RESULT.json and the table
GOOD = ("rect_0", "rect_1", "rect_2", "disk_0", "disk_1")
BROKEN = "rect_broken"
STRUCTURES = 2
PROGRAMS_PER_STRUCTURE = 3  # fit.evaluate compiles a geometry, a radiance and a tangents program per structure
START_TIMEOUT_S = 60.0  # [s]: for a cluster's processes to come up
BATCH_TIMEOUT_S = 240.0  # [s]: no batch here may take longer (a hang fails instead of blocking CI)


@pytest.fixture(autouse=True)
def x64_restored():
    previous = jax.config.read("jax_enable_x64")
    yield
    jax.config.update("jax_enable_x64", previous)


@pytest.fixture(scope="module")
def captures(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("captures")
    out = {}
    for k in range(3):
        out[f"rect_{k}"] = write_rect(root / f"rect_{k}", seed=10 + k)
    for k in range(2):
        out[f"disk_{k}"] = write_disk(root / f"disk_{k}", seed=20 + k)
    out[BROKEN] = write_rect(root / BROKEN, seed=30)
    corrupt(out[BROKEN])
    return out


@pytest.fixture(scope="module")
def references(captures, tmp_path_factory) -> dict:
    """label -> the RESULT.json `shadowfit fit` writes for each good capture."""
    root = tmp_path_factory.mktemp("references")
    out = {}
    for label in GOOD:
        (root / label).mkdir()
        out[label] = root / label / "RESULT.json"  # the name a batch gives it: RESULT.json's images entry names RESULT.npz
        truth = captures[label] / "truth.json"
        assert main(["fit", str(captures[label]), "-o", str(out[label]), "--no-model-selection", "--truth", str(truth)]) == 0
    return out


@pytest.fixture(scope="module")
def local_batch(captures, references, tmp_path_factory):
    """The six captures on a LocalCluster of 2 workers: (exit status, stdout, stderr, OUTDIR)."""
    outdir = tmp_path_factory.mktemp("batch") / "out"
    status, out, err = _batch_subprocess([*_dirs(captures), "-o", outdir, "--workers", 2, *OPTIONS])
    return status, out, err, outdir


def _options(directory, **changes) -> FitOptions:
    """The fit options the batch gives a capture (OPTIONS)."""
    return FitOptions(model_selection=False, truth=str(Path(directory) / "truth.json"), **changes)


def _dirs(captures, names=None):
    return [str(captures[n]) for n in (names or (*GOOD, BROKEN))]


def _batch_subprocess(argv, timeout=BATCH_TIMEOUT_S):
    process = subprocess.run([str(BIN / "shadowfit"), "batch", *map(str, argv)], capture_output=True, text=True,
                             timeout=timeout, cwd=ROOT)
    return process.returncode, process.stdout, process.stderr


def _rows(outdir) -> dict:
    summary = json.loads((Path(outdir) / "summary.json").read_text())
    return {r["label"]: r for r in summary["rows"]}


def _starts(outdir, run=None) -> collections.Counter:
    """label -> how many times a worker started it (in the given run, or in any)."""
    counter = collections.Counter()
    for path in (Path(outdir) / "logs").glob("*.log"):
        for line in path.read_text().splitlines():
            parts = line.split()
            if parts[1] == "start" and (run is None or parts[3] == f"run={run}"):
                counter[parts[2]] += 1
    return counter


def _no_temporaries(outdir) -> list:
    return [str(p) for p in Path(outdir).rglob("*.tmp")]


def test_local_cluster_results_equal_shadowfit_fit(local_batch, references, captures):
    status, out, err, outdir = local_batch
    assert status == 1, err  # documented: 1 when any capture failed
    rows = _rows(outdir)
    assert list(rows) == labels(_dirs(captures)) == [*GOOD, BROKEN]
    for label in GOOD:
        assert rows[label]["status"] == "ok" and rows[label]["attempts"] == 1, rows[label]
        assert_same_result(outdir / label / "RESULT.json", references[label])
        document = json.loads(references[label].read_text())
        for name, entry in document["parameters"].items():  # the table holds every value and its error
            for k, (value, error) in enumerate(zip(entry["value"], entry["standard_error"])):
                column = name if len(entry["value"]) == 1 else f"{name}[{k}]"
                assert rows[label][column] == value and rows[label][f"{column}_se"] == error
        assert rows[label]["reduced_chi2"] == document["reduced_chi2"]
        assert rows[label]["iterations"] == document["iterations"] and rows[label]["wall_s"] > 0
    assert "captures (5 ok, 1 failed)" in out
    # the summary line, and the progress with its estimate of the time left, on stderr
    assert "shadowfit: batch: 6/6 done (5 fitted, 1 failed)" in err and "s left" in err
    assert "dashboard: " in err
    assert _no_temporaries(outdir) == []


def test_corrupted_capture_is_a_failed_row_with_one_line(local_batch):
    status, out, err, outdir = local_batch
    row = _rows(outdir)[BROKEN]
    assert row["status"] == "failed" and row["result"] is None
    assert row["reason"] == ("frames[0] frames/frame_000.dng: cannot decode the raw file (LibRawIOError: "
                             "b'Input/output error'); is it truncated or corrupted?")
    assert "\n" not in row["reason"] and f"failed: {row['directory']}: {row['reason']}" in out
    assert not (outdir / BROKEN / "RESULT.json").exists()
    # the CSV holds the same table
    csv_lines = (outdir / "summary.csv").read_text().splitlines()
    assert csv_lines[0].startswith("directory,label,status,reason,model,structure") and len(csv_lines) == 7
    assert any(line.split(",")[1:3] == [BROKEN, "failed"] for line in csv_lines)


def test_each_structure_compiled_at_most_once_per_worker(local_batch):
    _, _, _, outdir = local_batch
    rows = [r for r in _rows(outdir).values() if r["status"] == "ok"]
    assert len({r["structure"] for r in rows}) == STRUCTURES
    assert len({r["worker"] for r in rows}) == 2  # both workers fitted
    groups = collections.defaultdict(list)
    for r in rows:
        groups[(r["worker"], r["structure"])].append(r["programs_compiled"])
    assert any(len(compiled) > 1 for compiled in groups.values())  # a worker fitted a structure again
    for key, compiled in groups.items():
        # compiled once, by the worker's first capture of the structure; nothing later
        assert sorted(compiled, reverse=True)[0] == PROGRAMS_PER_STRUCTURE, (key, compiled)
        assert all(c == 0 for c in sorted(compiled, reverse=True)[1:]), (key, compiled)


def test_bad_input_is_one_line_and_writes_nothing(captures, tmp_path, capsys):
    outdir = tmp_path / "out"
    missing = tmp_path / "missing"
    assert main(["batch", str(captures["rect_0"]), str(missing), "-o", str(outdir)]) == 2
    assert capsys.readouterr().err.strip() == f"shadowfit: error: capture directory not found: {missing}"
    assert not outdir.exists()
    outdir.mkdir()
    (outdir / "something").write_text("")
    assert main(["batch", str(captures["rect_0"]), "-o", str(outdir)]) == 2
    assert capsys.readouterr().err.strip() == (f"shadowfit: error: -o/--output {outdir} exists and is not empty "
                                               f"(give --resume to continue it or --force to fit everything again)")
    assert main(["batch", str(captures["rect_0"]), "-o", str(tmp_path / "o2"), "--workers", "0"]) == 2
    assert "--workers must be a positive integer, got '0'" in capsys.readouterr().err
    assert not (tmp_path / "o2").exists()


def test_resume_check_needs_the_same_inputs_and_complete_files(local_batch, captures):
    _, _, _, outdir = local_batch
    label = "disk_0"
    digest = batch_worker.inputs_sha256(captures[label], _options(captures[label]))
    assert batch_table.resumable_row(str(captures[label]), label, outdir, digest)["status"] == "ok"
    other = batch_worker.inputs_sha256(captures[label], _options(captures[label], seed=1))
    assert other != digest and batch_table.resumable_row(str(captures[label]), label, outdir, other) is None


@contextlib.contextmanager
def dask_cluster(tmp_path, workers=2):
    """A `dask scheduler` and `dask worker` processes started from .venv/bin, stopped at the end."""
    scheduler_file = tmp_path / "scheduler.json"
    started = []
    environment = {**os.environ, "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "3"}

    def start(*argv):
        with open(tmp_path / f"process-{len(started)}.log", "w") as log:  # the process keeps its own descriptor
            started.append(subprocess.Popen([str(BIN / "dask"), *argv], stdout=log, stderr=subprocess.STDOUT,
                                            cwd=ROOT, env=environment, start_new_session=True))

    try:
        start("scheduler", "--scheduler-file", str(scheduler_file), "--port", "0", "--dashboard-address", ":0")
        deadline = time.monotonic() + START_TIMEOUT_S
        while not scheduler_file.exists():
            assert time.monotonic() < deadline, "the dask scheduler did not start"
            time.sleep(0.1)
        address = json.loads(scheduler_file.read_text())["address"]
        for _ in range(workers):
            start("worker", address, "--nthreads", "1", "--nworkers", "1", "--no-dashboard")
        from distributed import Client

        with Client(address, timeout=START_TIMEOUT_S) as client:
            client.wait_for_workers(workers, timeout=START_TIMEOUT_S)
        yield address
    finally:
        for process in reversed(started):  # workers first: each nanny stops its worker
            with contextlib.suppress(ProcessLookupError):
                os.killpg(process.pid, signal.SIGTERM)
        for process in reversed(started):
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()


@pytest.fixture(scope="module")
def external_cluster(tmp_path_factory):
    with dask_cluster(tmp_path_factory.mktemp("cluster")) as address:
        yield address


def test_separately_started_cluster_gives_the_same_results(external_cluster, local_batch, captures, tmp_path):
    _, _, _, local = local_batch
    outdir = tmp_path / "out"
    status, out, err = _batch_subprocess([*_dirs(captures), "-o", outdir, "--scheduler", external_cluster, *OPTIONS])
    assert status == 1, err
    assert f"2 workers at {external_cluster}" in err
    rows, local_rows = _rows(outdir), _rows(local)
    assert [r["status"] for r in rows.values()] == [r["status"] for r in local_rows.values()]
    assert rows[BROKEN]["reason"] == local_rows[BROKEN]["reason"]
    for label in GOOD:
        assert_same_result(outdir / label / "RESULT.json", local / label / "RESULT.json")


def test_killed_worker_task_runs_again_elsewhere(external_cluster, references, captures, tmp_path):
    """SIGKILL the worker process that has just started a fit: the scheduler runs that capture again
    on a worker (the nanny restarts the killed one); every capture ends up fitted once."""
    outdir = tmp_path / "out"
    killed = {}

    def kill_first_started():
        deadline = time.monotonic() + BATCH_TIMEOUT_S
        while time.monotonic() < deadline:
            for path in (outdir / "logs").glob("*.log") if (outdir / "logs").is_dir() else ():
                for line in path.read_text().splitlines():
                    parts = line.split()
                    if len(parts) > 4 and parts[1] == "start":
                        killed["label"] = parts[2]
                        killed["pid"] = int(parts[4].removeprefix("pid="))
                        os.kill(killed["pid"], signal.SIGKILL)
                        return
            time.sleep(0.01)

    watcher = threading.Thread(target=kill_first_started, daemon=True)
    watcher.start()
    status, out, err = _batch_subprocess([*_dirs(captures, GOOD), "-o", outdir, "--scheduler", external_cluster,
                                          *OPTIONS])
    watcher.join(timeout=5)
    assert status == 0, err
    assert killed, "no fit was seen starting"
    rows = _rows(outdir)
    assert list(rows) == list(GOOD) and all(r["status"] == "ok" for r in rows.values())
    starts, done = _starts(outdir), collections.Counter()
    for path in (outdir / "logs").glob("*.log"):
        done.update(line.split()[2] for line in path.read_text().splitlines() if line.split()[1] == "done")
    # the killed capture started twice (once on the killed worker, which never finished it)
    assert starts == {label: 2 if label == killed["label"] else 1 for label in GOOD}, (starts, killed)
    assert done == {label: 1 for label in GOOD} and rows[killed["label"]]["attempts"] == 2
    assert rows[killed["label"]]["worker"] is not None
    assert _no_temporaries(outdir) == []
    for label in GOOD:  # nothing half-written: every result whole and equal to shadowfit fit's
        assert_same_result(outdir / label / "RESULT.json", references[label])


def test_a_capture_whose_workers_keep_dying_is_a_failed_row(captures, tmp_path):
    """With --allowed-failures 0 the first worker death gives up on the capture: a failed row, the
    batch finishes (exit 1), nothing written for it."""
    outdir = tmp_path / "out"
    argv = [str(BIN / "shadowfit"), "batch", str(captures["disk_0"]), "-o", str(outdir), "--workers", "1",
            "--allowed-failures", "0", *OPTIONS]
    process = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                               start_new_session=True)
    try:
        pid, deadline = None, time.monotonic() + BATCH_TIMEOUT_S
        while pid is None:
            assert time.monotonic() < deadline and process.poll() is None, "no fit was seen starting"
            for path in (outdir / "logs").glob("*.log") if (outdir / "logs").is_dir() else ():
                starts = [line.split() for line in path.read_text().splitlines() if line.split()[1] == "start"]
                if starts:
                    pid = int(starts[0][4].removeprefix("pid="))
            time.sleep(0.01)
        os.kill(pid, signal.SIGKILL)
        out, err = process.communicate(timeout=BATCH_TIMEOUT_S)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    assert process.returncode == 1, err
    row = _rows(outdir)["disk_0"]
    assert row["status"] == "failed" and row["attempts"] == 1
    assert row["reason"] == "the workers fitting it died 1 time (killed or out of memory; allowed-failures = 0)"
    assert not (outdir / "disk_0" / "RESULT.json").exists() and _no_temporaries(outdir) == []


def test_resume_after_an_interrupted_run_redoes_only_what_was_missing(external_cluster, references, captures,
                                                                      tmp_path):
    outdir = tmp_path / "out"
    argv = [str(BIN / "shadowfit"), "batch", *_dirs(captures), "-o", str(outdir), "--scheduler", external_cluster,
            *OPTIONS]
    process = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT,
                               start_new_session=True)
    try:  # interrupt it (SIGKILL: no clean-up) once two captures are in the table
        deadline = time.monotonic() + BATCH_TIMEOUT_S
        while not (outdir / "summary.json").exists() or sum(
                r["status"] != "pending" for r in _rows(outdir).values()) < 2:
            assert time.monotonic() < deadline and process.poll() is None, "the batch ended before it was interrupted"
            time.sleep(0.02)
        os.killpg(process.pid, signal.SIGKILL)
    finally:
        process.wait(timeout=30)
    interrupted = _rows(outdir)
    assert any(r["status"] == "pending" for r in interrupted.values())  # a valid table of what finished
    _wait_until_idle(outdir)  # fits that were running finish on their own
    complete = {label for label in (*GOOD, BROKEN) if batch_table.resumable_row(
        str(captures[label]), label, outdir, batch_worker.inputs_sha256(captures[label], _options(captures[label])))
        is not None}
    assert len(complete) >= 2 and BROKEN not in complete  # a failed capture is never complete
    before = {label: (outdir / label / "RESULT.json").stat().st_mtime_ns for label in complete}
    status, out, err = _batch_subprocess([*_dirs(captures), "-o", outdir, "--scheduler", external_cluster,
                                          "--resume", *OPTIONS])
    assert status == 1, err
    assert f"{6 - len(complete)} to fit, {len(complete)} kept from the earlier run (--resume)" in err
    run = json.loads((outdir / "summary.json").read_text())
    rows = {r["label"]: r for r in run["rows"]}
    assert run["complete"] is True and [r["status"] for r in rows.values()] == ["ok"] * 5 + ["failed"]
    resumed_run = _last_run(outdir)
    assert set(_starts(outdir, resumed_run)) == {*GOOD, BROKEN} - complete  # only what was missing
    for label in complete:
        assert rows[label]["resumed"] is True
        assert (outdir / label / "RESULT.json").stat().st_mtime_ns == before[label]
    for label in GOOD:
        assert_same_result(outdir / label / "RESULT.json", references[label])


def _wait_until_idle(outdir) -> None:
    """Wait until every fit a worker started has its done line (the interrupted batch's scheduler
    forgets its tasks, but a fit already running finishes and writes its files)."""
    deadline = time.monotonic() + BATCH_TIMEOUT_S
    while True:
        lines = [line.split() for path in (Path(outdir) / "logs").glob("*.log") for line in path.read_text().splitlines()]
        if sum(p[1] == "start" for p in lines) == sum(p[1] == "done" for p in lines):
            return
        assert time.monotonic() < deadline, "a worker did not finish its fit"
        time.sleep(0.1)


def _last_run(outdir) -> str:
    """The run id of the latest start line in the worker logs."""
    lines = sorted(line for path in (Path(outdir) / "logs").glob("*.log") for line in path.read_text().splitlines()
                   if line.split()[1] == "start")
    return lines[-1].split()[3].removeprefix("run=")


def test_batch_report_in_headless_chromium(local_batch, captures, tmp_path, capsys):
    from tests.browser import inspect_page

    _, _, _, outdir = local_batch
    report = tmp_path / "report"
    assert main(["report", "--batch", str(outdir), "-o", str(report)]) == 0
    assert capsys.readouterr().out.strip() == f"shadowfit: wrote {report / 'report.html'}"
    page = inspect_page(report / "report.html", tmp_path / "screenshot.png")
    assert page.console_errors == [] and page.title == "shadowfit batch report"
    figures = sorted(p.stem for p in (report / "figures").glob("*.png"))
    # radiance, size[0], size[1], radius, albedo, intensity, flux, and the pulls
    assert len(figures) == 8 and "pulls" in figures and "parameter-radius" in figures
    assert len(page.images) == len(figures)
    for image in page.images:
        assert image["complete"] and image["decoded"] and image["natural_width"] > 300, image
        assert image["distinct_colours"] >= 16 and image["luminance_std"] > 1.0, image
    table = {t["id"]: t for t in page.tables}["captures"]
    assert "radiance [W/(m² sr)]" in table["headers"] and "status" in table["headers"]
    assert [row[1] for row in table["rows"]] == [*GOOD, BROKEN]
    assert [row[2] for row in table["rows"]] == ["ok"] * 5 + ["failed"]
    assert "cannot decode the raw file" in table["rows"][-1][-1]
    numbers = json.loads((report / "report.json").read_text())
    assert len(numbers["pulls"]["radiance"]) == 5 and len(numbers["parameters"]["radius"]) == 2
    # against a series value per capture (here a made-up distance) instead of the order
    series = tmp_path / "series.csv"
    series.write_text("capture,distance_m\n" + "".join(f"{captures[label]},{1.0 + k}\n"
                                                       for k, label in enumerate(GOOD)))
    assert main(["report", "--batch", str(outdir), "--series", str(series), "-o", str(tmp_path / "r2")]) == 0
    numbers = json.loads((tmp_path / "r2" / "report.json").read_text())
    assert numbers["x"] == "distance_m" and [p["x"] for p in numbers["parameters"]["radius"]] == [4.0, 5.0]
    capsys.readouterr()
    assert main(["report", "--batch", str(tmp_path), "-o", str(tmp_path / "r3")]) == 2
    assert capsys.readouterr().err.strip() == (f"shadowfit: error: --batch {tmp_path}: no summary.json (is it a "
                                               f"shadowfit batch output directory?)")
    assert not (tmp_path / "r3").exists()
