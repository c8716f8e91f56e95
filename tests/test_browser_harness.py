"""Tests of the headless-chromium harness (tests/browser.py) on small pages written here.

Each page is opened in a real chromium (about a second each). Without chromium these tests fail
(inspect_page raises ChromiumNotFound, whose message is the install command; the last test checks
it): a missing browser must never let a report test pass unseen.
"""

import base64
import io

import matplotlib.image
import numpy as np
import pytest

from tests.browser import BrowserTimeout, ChromiumNotFound, find_chromium, inspect_page


def png_data_uri(rgb: np.ndarray) -> str:
    """An <img> src holding ``rgb`` (floats in [0, 1], height x width x 3) as a PNG."""
    buffer = io.BytesIO()
    matplotlib.image.imsave(buffer, rgb, format="png")
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode()


def gradient_image(height: int = 40, width: int = 60) -> np.ndarray:
    """Red rising left to right, blue top to bottom: every pixel its own colour."""
    rgb = np.zeros((height, width, 3))
    rgb[..., 0] = np.linspace(0, 1, width)[None, :]
    rgb[..., 2] = np.linspace(0, 1, height)[:, None]
    return rgb


def write_page(tmp_path, body: str, title: str = "harness test"):
    path = tmp_path / "page.html"
    path.write_text(f"<!doctype html><html><head><meta charset='utf-8'><title>{title}</title></head>"
                    f"<body>{body}</body></html>")
    return path


def inspect(tmp_path, body: str, **kwargs):
    return inspect_page(write_page(tmp_path, body), tmp_path / "screenshot.png", **kwargs)


FIGURE_AND_TABLE = """
<h1>Calibration</h1>
<img alt="irradiance map" src="{src}">
<table id="fit-summary">
  <caption>Fitted parameters</caption>
  <thead><tr><th>parameter</th><th>value</th><th>unit</th></tr></thead>
  <tbody>
    <tr><td>radiance</td><td>12.5</td><td>W/(m^2 sr)</td></tr>
    <tr><td>albedo</td><td>0.81</td><td>1</td></tr>
  </tbody>
</table>
"""


def test_figure_and_table_are_measured_and_screenshot_written(tmp_path):
    report = inspect(tmp_path, FIGURE_AND_TABLE.format(src=png_data_uri(gradient_image())))

    assert report.console_errors == []
    assert report.title == "harness test"
    [image] = report.images
    assert image["alt"] == "irradiance map"
    assert image["complete"] and image["decoded"]
    assert (image["natural_width"], image["natural_height"]) == (60, 40)
    assert image["distinct_colours"] > 1000  # 2400 pixels, all different
    assert image["luminance_std"] > 10
    [table] = report.tables
    assert table["id"] == "fit-summary"
    assert table["caption"] == "Fitted parameters"
    assert table["headers"] == ["parameter", "value", "unit"]
    assert table["rows"] == [["radiance", "12.5", "W/(m^2 sr)"], ["albedo", "0.81", "1"]]

    pixels = matplotlib.image.imread(report.screenshot_path)
    assert pixels.shape[0] >= 2000 and pixels.shape[1] >= 1280
    assert pixels.std() > 0  # the page is not one colour


@pytest.mark.parametrize(
    ("script", "expected"),
    [
        ("console.error('x')", "console.error: x"),
        ("throw new Error('boom')", "uncaught exception: Error: boom"),
    ],
    ids=["console-error", "uncaught-exception"],
)
def test_script_errors_are_reported(tmp_path, script, expected):
    report = inspect(tmp_path, f"<p>text</p><script>console.log('fine'); {script}</script>")

    assert [error.splitlines()[0] for error in report.console_errors] == [expected]
    assert "[log] console.log: fine" in report.console_messages


def test_failed_resource_load_is_a_console_error(tmp_path):
    report = inspect(tmp_path, "<img alt='missing' src='missing.png'>")

    [error] = report.console_errors
    assert "ERR_FILE_NOT_FOUND" in error and "missing.png" in error


def test_blank_figure_has_one_colour(tmp_path):
    report = inspect(tmp_path, f"<img alt='blank' src='{png_data_uri(np.ones((40, 60, 3)))}'>")

    [image] = report.images
    assert image["decoded"] and image["natural_width"] == 60
    assert image["distinct_colours"] == 1
    assert image["luminance_std"] == pytest.approx(0, abs=1e-9)


def test_broken_image_is_not_decoded(tmp_path):
    report = inspect(tmp_path, "<img alt='broken' src='data:image/png;base64,AAAA'>")

    [image] = report.images
    assert not image["decoded"]
    assert image["natural_width"] == 0
    assert image["distinct_colours"] is None


def test_page_that_never_loads_times_out(tmp_path):
    with pytest.raises(BrowserTimeout, match="Page.loadEventFired"):
        inspect(tmp_path, "<script>while (true) {}</script>", timeout_s=2)


def test_missing_browser_fails_naming_the_install_command(tmp_path, monkeypatch):
    monkeypatch.setenv("SHADOWFIT_CHROMIUM", str(tmp_path / "no-such-browser"))

    assert find_chromium() is None
    with pytest.raises(ChromiumNotFound, match="apt-get install -y --no-install-recommends chromium"):
        inspect(tmp_path, "<p>never opened</p>")
