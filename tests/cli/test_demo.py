"""`shadowfit demo` end to end, and its calibration report in a real headless browser.

The demo synthesises the default scene as DNG frames, fits, checks the laws
and writes the report; the test holds it to the truth (every fitted value
within 3 standard errors), opens the report in Debian's chromium (no
console errors, every figure decoded and not blank, the parameter table
present, a screenshot), and checks the refusals of `shadowfit report` and
`shadowfit demo` on bad input.
"""

from __future__ import annotations

import json
import shutil

import pytest

from shadowfit.cli import main
from tests.browser import inspect_page

MIN_DISTINCT_COLOURS = 16  # a figure with fewer is taken as blank (a plot has axes, text and data)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """Run the demo once: (output directory, exit status, stdout, stderr)."""
    import contextlib
    import io

    directory = tmp_path_factory.mktemp("demo") / "out"
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = main(["demo", "-o", str(directory)])
    return directory, status, out.getvalue(), err.getvalue()


def test_demo_fits_within_three_sigma_of_the_truth(demo):
    directory, status, out, err = demo
    assert status == 0, err
    result = json.loads((directory / "RESULT.json").read_text())
    assert result["converged"] and result["model"] == "area"
    pulls = {name: entry["pull"] for name, entry in result["parameters"].items()}
    assert set(pulls) == {"radiance", "size", "albedo"}
    for name, values in pulls.items():
        values = values if isinstance(values, list) else [values]
        assert all(abs(p) <= 3.0 for p in values), (name, values)
        assert f"{name}: pull against the truth" in out
    # the fitted values are real estimates, not the truth copied: they differ from it
    assert any(abs(p) > 1e-3 for values in pulls.values() for p in values)


def test_demo_prints_the_report_path_and_shows_progress(demo):
    directory, _, out, err = demo
    report = directory / "report" / "report.html"
    assert report.is_file()
    assert out.strip().splitlines()[-1] == f"shadowfit: demo: report: {report}"
    for step in ("[1/4] synth", "[2/4] fit", "[3/4]", "[4/4]"):
        assert f"shadowfit: demo {step}" in err
    assert "synth [" in err and "] 35/35" in err  # the synth progress bar reached its end


def test_demo_laws_hold_on_the_default_scene(demo):
    directory, *_ = demo
    laws = json.loads((directory / "LAWS.json").read_text())
    assert laws["violations"] == []
    power = laws["inverse_square"]["power_law"]
    assert power is not None and abs(power["n"] - 2.0) <= 3.0 * power["standard_error"]
    assert any(p["deviation_detected"] for p in laws["inverse_square"]["points"])
    assert {c["series"] for c in laws["cosine"]} == {"receiver_tilt", "light_tilt"}


def test_report_opens_in_a_headless_browser(demo, tmp_path):
    directory, *_ = demo
    page = inspect_page(directory / "report" / "report.html", tmp_path / "screenshot.png")
    assert page.console_errors == []
    assert page.screenshot_path.is_file() and page.screenshot_path.stat().st_size > 10_000
    figures = sorted(p.name for p in (directory / "report" / "figures").glob("*.png"))
    # images, residual map and histogram, penumbra, correlation, inverse square, cosine (+ the benchmark's
    # speed-against-error plot where bench/results/speed_vs_error.json exists)
    assert len(page.images) == len(figures) >= 7
    for image in page.images:
        assert image["complete"] and image["decoded"] and image["natural_width"] > 100, image
        assert image["distinct_colours"] >= MIN_DISTINCT_COLOURS and image["luminance_std"] > 1.0, image
    tables = {table["id"]: table for table in page.tables}
    parameters = tables["parameters"]
    names = [row[0] for row in parameters["rows"]]
    assert {"radiance", "albedo"} <= set(names) and any(name.startswith("size") for name in names)
    assert any("pull" in header for header in parameters["headers"])
    assert {"correlation", "model-selection"} <= set(tables)


def test_report_refuses_an_existing_directory_and_bad_results(demo, tmp_path, capsys):
    directory, *_ = demo
    result = directory / "RESULT.json"
    existing = tmp_path / "existing"
    existing.mkdir()
    (existing / "keep.txt").write_text("mine")
    assert main(["report", str(result), "-o", str(existing)]) == 2
    assert capsys.readouterr().err.strip() == f"shadowfit: error: -o {existing} exists (give --force to replace it)"
    assert (existing / "keep.txt").read_text() == "mine"
    assert main(["report", str(result), "--laws", str(directory / "LAWS.json"), "-o", str(existing), "--force"]) == 0
    assert (existing / "report.html").is_file() and not (existing / "keep.txt").exists()
    capsys.readouterr()

    document = json.loads(result.read_text())
    for name, broken in (("version", {**document, "format_version": 2}),
                         ("missing", {k: v for k, v in document.items() if k != "parameters"})):
        bad = tmp_path / f"{name}.json"
        bad.write_text(json.dumps(broken))
        shutil.copy(directory / "RESULT.npz", tmp_path / f"{name}.npz")
        output = tmp_path / f"report-{name}"
        assert main(["report", str(bad), "-o", str(output)]) == 2
        error = capsys.readouterr().err
        assert error.count("\n") == 1 and error.startswith("shadowfit: error: ")
        assert ("format_version" in error) if name == "version" else ("parameters" in error)
        assert not output.exists()


def test_demo_refuses_an_existing_directory(demo, capsys):
    directory, *_ = demo
    assert main(["demo", "-o", str(directory)]) == 2
    assert capsys.readouterr().err.strip() == (f"shadowfit: error: -o/--output {directory} exists "
                                               f"(give --force to replace it)")
    assert (directory / "report" / "report.html").is_file()
