"""The batch's pieces that need no cluster: labels, input checks, rows and statuses, the summary
files, the --resume check, the progress line, --help."""

from __future__ import annotations

import csv
import json

import pytest

from fit import batch_table, batch_worker
from fit.batch import BatchInputError, _progress_line, check_inputs, labels
from shadowfit.cli import main
from shadowfit.pipeline import FitOptions

DOCUMENT = {"model": "area", "solver": "lm", "converged": True, "reduced_chi2": 1.02, "chi2": 1020.0, "dof": 1000,
            "iterations": 9, "model_mismatch": None,
            "data": {"pixel_mapping": "camera", "measurement": {"kind": "footprint"}, "dtype": "float64"},
            "parameters": {"radiance": {"value": [100.5], "standard_error": [1.25], "unit": "W/(m^2 sr)",
                                        "true": [100.0], "pull": [0.4]},
                           "size": {"value": [0.5, 0.49], "standard_error": [0.005, 0.004], "unit": "m"}},
            "combinations": {}, "derived": {"flux": {"value": 78.0, "standard_error": 0.3, "unit": "W"}}}


def test_labels_are_paths_below_the_common_parent(tmp_path):
    assert labels([tmp_path / "day1" / "a", tmp_path / "day2" / "a", tmp_path / "day2" / "b c"]) == [
        "day1__a", "day2__a", "day2__b_c"]
    assert labels([tmp_path / "only"]) == ["only"]


def test_inputs_that_would_share_a_folder_are_refused(tmp_path):
    for name in ("b c", "b_c"):
        (tmp_path / name).mkdir()
    with pytest.raises(BatchInputError, match="would share the output folder 'b_c'"):
        check_inputs([str(tmp_path / "b c"), str(tmp_path / "b_c")], tmp_path / "out", None, False, False)
    with pytest.raises(BatchInputError, match="is given twice"):
        check_inputs([str(tmp_path / "b c"), str(tmp_path / "b c")], tmp_path / "out", None, False, False)
    with pytest.raises(BatchInputError, match="either --resume or --force"):
        check_inputs([str(tmp_path / "b c")], tmp_path / "out", None, True, True)


def test_row_columns_and_statuses():
    row = batch_table.row("/data/a", "a", DOCUMENT, {"wall_s": 2.5, "worker": "tcp://w:1", "programs_compiled": 2})
    assert row["status"] == "ok" and row["structure"] == "area(radiance,size) camera footprint float64 lm"
    assert (row["radiance"], row["radiance_se"], row["radiance_true"], row["radiance_pull"]) == (100.5, 1.25, 100.0, 0.4)
    assert (row["size[0]"], row["size[1]_se"], row["flux"]) == (0.5, 0.004, 78.0)
    assert row["units"] == {"radiance": "W/(m^2 sr)", "size": "m", "flux": "W"}
    mismatch = {**DOCUMENT, "model_mismatch": {"message": "MODEL MISMATCH: chi2/dof = 3.1"}}
    row = batch_table.row("/data/a", "a", mismatch, {})
    assert row["status"] == "model_mismatch" and row["reason"] == "MODEL MISMATCH: chi2/dof = 3.1"
    assert batch_table.row("/data/a", "a", {**DOCUMENT, "converged": False}, {})["status"] == "not_converged"
    failed = batch_table.row("/data/b", "b", None, {}, reason="capture directory not found: /data/b")
    assert failed["status"] == "failed" and failed["result"] is None and failed["reason"].startswith("capture")


def test_summary_files_hold_every_row_and_column(tmp_path):
    rows = [batch_table.row("/data/a", "a", DOCUMENT, {"wall_s": 1.0}), batch_table.pending_row("/data/b", "b")]
    batch_table.write_summary(tmp_path, rows, {"command_line": ["shadowfit", "batch"]}, complete=False)
    summary = batch_table.read_summary(tmp_path)
    assert summary["complete"] is False and summary["counts"]["ok"] == 1 and summary["counts"]["pending"] == 1
    assert summary["columns"][:3] == ["directory", "label", "status"] and "units" not in summary["columns"]
    with open(tmp_path / "summary.csv", newline="") as handle:
        table = list(csv.DictReader(handle))
    assert [r["label"] for r in table] == ["a", "b"] and table[0]["size[1]"] == "0.49" and table[1]["size[1]"] == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.csv", "summary.json"]  # no temporary left


def test_resume_refuses_a_result_changed_after_it_was_recorded(tmp_path):
    capture, outdir = tmp_path / "capture", tmp_path / "out"
    capture.mkdir()
    (capture / "capture.json").write_text("{}")
    folder = outdir / "capture"
    folder.mkdir(parents=True)
    (folder / "RESULT.json").write_text(json.dumps(DOCUMENT))
    (folder / "RESULT.npz").write_bytes(b"images")
    options = FitOptions()
    digest = batch_worker.inputs_sha256(capture, options)
    (folder / "BATCH.json").write_text(json.dumps({
        "inputs_sha256": digest, "result_sha256": batch_worker.file_sha256(folder / "RESULT.json"),
        "images_sha256": batch_worker.file_sha256(folder / "RESULT.npz"), "wall_s": 1.0}))
    assert batch_table.resumable_row(str(capture), "capture", outdir, digest)["resumed"] is True
    (capture / "capture.json").write_text('{"changed": 1}')  # an input changed: its hash too
    assert batch_worker.inputs_sha256(capture, options) != digest
    (folder / "RESULT.json").write_text(json.dumps(DOCUMENT)[:-10])  # half written
    assert batch_table.resumable_row(str(capture), "capture", outdir, digest) is None


def test_progress_line_counts_and_estimates_the_time_left():
    rows = {"a": {"status": "ok"}, "b": {"status": "failed"}, "c": {"status": "pending"}, "d": {"status": "pending"}}
    line = _progress_line(rows, 4, 2, 30.0, 1)
    assert line == ("shadowfit: batch: 2/4 done (1 fitted, 1 failed), 1 running, 1 waiting; 30 s elapsed, "
                    "about 30 s left")


def test_batch_help_explains_the_outputs_and_exit_status(capsys):
    assert main(["batch", "--help"]) == 0
    text = capsys.readouterr().out
    for words in ("--scheduler ADDRESS", "--resume", "summary.csv", "1 when any capture", "dask-jobqueue",
                  "--allowed-failures"):
        assert words in " ".join(text.split()), words
