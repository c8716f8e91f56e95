"""The calibration report: built from fixtures, written atomically, and refusing bad input.

Fixtures: tests/reports/data/result.json (a real RESULT.json of the 96 x 64 px
demo capture, with a provenance block), truth.json, laws.json (hand-made:
a 0.5 m square light of 100 W/(m^2 sr), distances 1.25-9 m, tilts 0-45 deg)
and bench.json (bench/results/speed_vs_error.json, thinned). The images
sidecar is made here: a synthetic penumbra with Poisson-like noise.
"""

import base64
import copy
import json
import os
import re
from html.parser import HTMLParser
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

import reports
import reports.calibration
import reports.figures
import reports.sections
from reports import ReportInputError, build_report, load_inputs, write_report
from reports.html import format_measurement

DATA = Path(__file__).parent / "data"
SECTIONS = ("section-summary", "section-images", "section-profile", "section-parameters", "section-correlation",
            "section-identifiability", "section-model-selection", "section-laws", "section-benchmark",
            "section-provenance")
TABLES = ("summary-table", "residuals", "parameters", "correlation", "model-selection", "inverse-square",
          "inverse-square-points", "cosine", "speed-vs-error", "provenance", "inputs")
ALL_FIGURES = ("images", "residual_map", "residual_histogram", "penumbra_profile", "correlation", "inverse_square",
               "cosine", "speed_vs_error")
SHAPE = (24, 32)  # (ny, nx) values of the synthetic display frame
EDGE_S_M = 0.05  # m: where the synthetic penumbra is centred on the receiver
PENUMBRA_WIDTH_M = 0.03  # m


def write_images(path: Path, seed: int = 0) -> None:
    """A small images sidecar: a penumbra across s, noise sigma = sqrt(DN + 25), a masked patch,
    a corner off the receiver, and the residuals of two frames."""
    rng = np.random.default_rng(seed)
    ny, nx = SHAPE
    s, t = np.meshgrid(np.linspace(-0.2, 0.2, nx), np.linspace(-0.15, 0.15, ny))
    st = np.stack([s, t], axis=-1).astype(np.float32)
    st[:3, :3] = np.nan  # sees no receiver
    dn_per_radiance = (40.0 * (1.0 - 0.5 * (s ** 2 + t ** 2))).astype(np.float32)
    radiance = 25.0 * (0.55 + 0.45 * np.tanh((s - EDGE_S_M) / PENUMBRA_WIDTH_M))
    predicted = (radiance * dn_per_radiance).astype(np.float32)
    sigma = np.sqrt(predicted + 25.0).astype(np.float32)
    measured = (predicted + sigma * rng.standard_normal(SHAPE)).astype(np.float32)
    used = np.ones(SHAPE, bool)
    used[10:14, 4:8] = False  # a reference patch
    used[:3, :3] = False
    whitened = ((measured - predicted) / sigma)[used]
    residuals = np.concatenate([whitened, rng.standard_normal(whitened.size)]).astype(np.float32)
    np.savez(path, measured_dn=measured, predicted_dn=predicted, sigma_dn=sigma, used=used,
             dn_per_radiance=dn_per_radiance, receiver_st_m=st, whitened_residuals=residuals)


def result_document() -> dict:
    return json.loads((DATA / "result.json").read_text())


def write_json(path: Path, document) -> Path:
    path.write_text(json.dumps(document))
    return path


@pytest.fixture
def full_inputs(tmp_path):
    """RESULT.json with an images sidecar beside it, plus the laws, truth and bench fixtures."""
    document = result_document()
    document["images"] = {"file": "R.npz", "frame": 2, "exposure_s": 0.01, "pose": 1}
    write_images(tmp_path / "R.npz")
    result = write_json(tmp_path / "R.json", document)
    return load_inputs(result, laws_path=DATA / "laws.json", truth_path=DATA / "truth.json",
                       bench_path=DATA / "bench.json")


@pytest.fixture
def minimal_inputs(tmp_path):
    """RESULT.json alone: no images, laws, truth or benchmark."""
    return load_inputs(DATA / "result.json")


class PageParser(HTMLParser):
    """Collects ids, <img> attributes, tag names and the text of an HTML page."""

    def __init__(self):
        super().__init__()
        self.ids, self.images, self.tags, self.text = [], [], [], []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        self.tags.append(tag)
        if "id" in attrs:
            self.ids.append(attrs["id"])
        if tag == "img":
            self.images.append(attrs)

    def handle_data(self, data):
        self.text.append(data)


def parse_page(path) -> PageParser:
    parser = PageParser()
    parser.feed(Path(path).read_text(encoding="utf-8"))
    return parser


def assert_not_blank(png_path):
    pixels = matplotlib.image.imread(png_path)
    assert pixels.ndim == 3 and pixels.shape[0] > 100 and pixels.shape[1] > 100
    assert pixels.std() > 0.01
    rgb = np.round(pixels[..., :3] * 255).astype(np.int64)
    colours = np.unique(rgb[..., 0] * 65536 + rgb[..., 1] * 256 + rgb[..., 2])
    assert len(colours) > 20


# --- the full report -----------------------------------------------------------------------------

def test_full_report_html_figures_and_numbers(full_inputs, tmp_path):
    report = build_report(full_inputs, provenance={"command_line": ["shadowfit", "report", "R.json"], "seed": 7})
    assert tuple(report.figures) == ALL_FIGURES
    paths = write_report(report, tmp_path / "out")
    out = tmp_path / "out"
    assert paths["directory"] == str(out) and paths["html"] == str(out / "report.html")
    assert sorted(os.listdir(out)) == ["figures", "report.html", "report.json"]
    assert sorted(os.listdir(tmp_path)) == ["R.json", "R.npz", "out"]  # no temporary directory left

    page = parse_page(out / "report.html")
    html_text = (out / "report.html").read_text(encoding="utf-8")
    assert html_text.startswith("<!DOCTYPE html>")
    assert '<html lang="en">' in html_text and '<meta charset="utf-8">' in html_text
    assert "script" not in page.tags and page.tags.count("link") == 1  # the empty data: favicon
    assert not re.search(r'(src|href)="(https?:)?//', html_text)  # nothing external
    for name in SECTIONS + TABLES:
        assert page.ids.count(name) == 1, name
    assert len(page.ids) == len(set(page.ids))
    assert len(page.images) == len(ALL_FIGURES)
    for attrs in page.images:
        assert attrs["src"].startswith("data:image/png;base64,")
        assert len(attrs["alt"]) > 40
        assert base64.b64decode(attrs["src"].split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"

    assert sorted(paths["figures"]) == sorted(ALL_FIGURES)
    for name in ALL_FIGURES:
        png = out / "figures" / f"{name}.png"
        assert png.stat().st_size < 200_000, name
        assert_not_blank(png)

    numbers = json.loads((out / "report.json").read_text())
    assert numbers["kind"] == "shadowfit.report"
    result = full_inputs.result
    fitted = {r["name"]: r for r in numbers["parameters"] if r["role"] == "fitted"}
    assert fitted["radiance"]["value"] == result["parameters"]["radiance"]["value"][0]
    assert fitted["size[1]"]["value"] == result["parameters"]["size"]["value"][1]
    assert fitted["size[1]"]["standard_error"] == result["parameters"]["size"]["standard_error"][1]
    assert numbers["correlation"] == result["correlation"]
    assert numbers["summary"]["converged"] is True and numbers["summary"]["law_violations"] == 0
    assert numbers["laws"]["inverse_square"]["power_law"]["n"] == 2.0118
    assert numbers["model_selection"]["chosen"] == "area" and numbers["model_selection"]["chosen_row"] == 0
    assert numbers["provenance"]["report"]["seed"] == 7
    assert numbers["provenance"]["fit"]["git"]["commit"] == "a8c8622"
    assert numbers["figures"]["cosine"] == "figures/cosine.png"
    assert numbers["residuals"]["count"] == len(full_inputs.images.whitened_residuals)
    assert numbers["inputs"]["images"]["path"].endswith("R.npz")

    text = " ".join(page.text)
    assert "shadowfit report R.json" in text  # the report's command line, as a shell line
    assert "2.012 ± 0.004" in text  # n with uncertainty-driven digits
    assert "99.91 ± 0.07" in text  # the radiance


def test_truth_columns_and_pulls(full_inputs):
    truth = json.loads((DATA / "truth.json").read_text())
    light = truth["scene"]["light"]
    report = build_report(full_inputs)
    rows = {r["name"]: r for r in report.numbers["parameters"]}
    parameters = full_inputs.result["parameters"]
    for name, index, true in (("radiance", 0, light["radiance"]), ("size[0]", 0, light["size"][0]),
                              ("size[1]", 1, light["size"][1]), ("albedo", 0, truth["scene"]["receiver"]["albedo"])):
        entry = parameters[name.split("[")[0]]
        expected = (entry["value"][index] - true) / entry["standard_error"][index]
        assert rows[name]["true"] == true
        assert rows[name]["pull"] == pytest.approx(expected, rel=1e-12)
        assert rows[name]["pull"] == pytest.approx(entry["pull"][index], rel=1e-9)  # as the fit computed it
    area = light["size"][0] * light["size"][1]
    intensity = full_inputs.result["derived"]["intensity"]
    assert rows["intensity"]["true"] == pytest.approx(light["radiance"] * area)
    assert rows["intensity"]["pull"] == pytest.approx((intensity["value"] - 25.0) / intensity["standard_error"])
    assert rows["flux"]["true"] == pytest.approx(np.pi * 25.0)
    table = next(b for s in report.sections for b in s.blocks if getattr(b, "id", "") == "parameters")
    assert table.header[-2:] == ("true", "pull")


def test_truth_file_overrides_result_truth(tmp_path):
    document = result_document()
    document["parameters"]["radiance"]["true"] = 50.0  # a stale truth inside RESULT.json
    result = write_json(tmp_path / "R.json", document)
    from_file = {r["name"]: r for r in build_report(load_inputs(result, truth_path=DATA / "truth.json")).numbers["parameters"]}
    from_result = {r["name"]: r for r in build_report(load_inputs(result)).numbers["parameters"]}
    assert from_file["radiance"]["true"] == 100.0
    assert from_result["radiance"]["true"] == 50.0
    entry = document["parameters"]["radiance"]
    assert from_result["radiance"]["pull"] == pytest.approx((entry["value"][0] - 50.0) / entry["standard_error"][0])


def test_combinations_fixed_and_unidentifiable_parameters(tmp_path):
    document = result_document()
    document["parameters"]["radiance"]["identifiable"] = False
    document["combinations"] = {"albedo_x_radiance": {"value": 79.93, "standard_error": 0.05, "unit": "W/(m^2 sr)"}}
    document["fixed"] = {"albedo": {"value": 0.8, "unit": "1"}}
    document["identifiability"] = [{"kind": "product", "parameters": ["albedo", "radiance"], "standard_error": 0.4,
                                    "message": "albedo and radiance enter only as their product: fitted albedo_x_radiance"}]
    inputs = load_inputs(write_json(tmp_path / "R.json", document), truth_path=DATA / "truth.json")
    report = build_report(inputs)
    rows = {(r["name"], r["role"]): r for r in report.numbers["parameters"]}
    combination = rows[("albedo_x_radiance", "combination")]
    assert combination["true"] == pytest.approx(80.0)
    assert combination["pull"] == pytest.approx((79.93 - 80.0) / 0.05)
    assert rows[("albedo", "fixed")]["pull"] is None
    assert rows[("radiance", "fitted")]["identifiable"] is False
    write_report(report, tmp_path / "out")
    html_text = (tmp_path / "out" / "report.html").read_text(encoding="utf-8")
    assert 'class="unidentifiable"' in html_text and "not identifiable alone" in html_text
    assert "enter only as their product" in html_text
    assert "All parameters resolved" not in html_text


def test_diverged_fit_with_nulls(tmp_path):
    document = result_document()
    document.update(converged=False, chi2=None, reduced_chi2=None)
    document["parameters"]["radiance"]["standard_error"] = [None]
    document["correlation"]["matrix"][0][1] = None
    document["model_selection"][1]["bic"] = None
    report = build_report(load_inputs(write_json(tmp_path / "R.json", document)))
    assert "NOT converged" in report.summary and report.summary_class == "warning"
    radiance = next(r for r in report.numbers["parameters"] if r["name"] == "radiance")
    assert radiance["standard_error"] is None and radiance["pull"] is None
    write_report(report, tmp_path / "out")
    html_text = (tmp_path / "out" / "report.html").read_text(encoding="utf-8")
    assert "99.9081 ± n/a" in html_text and "did not converge" in html_text
    numbers = json.loads((tmp_path / "out" / "report.json").read_text())
    assert numbers["summary"]["chi2"] is None and numbers["correlation"]["matrix"][0][1] is None


# --- omitted inputs ------------------------------------------------------------------------------

def test_minimal_report_explains_what_is_missing(minimal_inputs, tmp_path):
    report = build_report(minimal_inputs)
    assert tuple(report.figures) == ("correlation",)
    write_report(report, tmp_path / "out")
    page = parse_page(tmp_path / "out" / "report.html")
    text = " ".join(page.text)
    assert "names no images sidecar" in text
    assert "physical-law checks were not given" in text
    assert "python bench/speed_vs_error.py" in text
    assert "All parameters resolved" in text
    assert len(page.images) == 1
    for name in SECTIONS + ("parameters", "correlation", "model-selection", "provenance"):
        assert name in page.ids
    assert sorted(os.listdir(tmp_path / "out" / "figures")) == ["correlation.png"]
    numbers = json.loads((tmp_path / "out" / "report.json").read_text())
    assert numbers["laws"] is None and numbers["residuals"] is None and numbers["benchmark"] is None
    assert numbers["summary"]["law_violations"] is None
    assert numbers["parameters"][0]["true"] == 100.0  # without truth.json, RESULT.json's own truth is shown


def test_laws_without_series_and_with_a_violation(tmp_path):
    laws = json.loads((DATA / "laws.json").read_text())
    laws["inverse_square"] = None
    laws["cosine"][0]["violation"] = True
    laws["cosine"][0]["verdict"] = "m = 1.20 +- 0.01: the receiver is not Lambertian"
    laws["cosine"] = laws["cosine"][:1]
    laws["violations"] = ["receiver tilt: cos^m with m = 1.20 +- 0.01 against 1 (20 sigma)"]
    inputs = load_inputs(DATA / "result.json", laws_path=write_json(tmp_path / "L.json", laws))
    report = build_report(inputs)
    assert "inverse_square" not in report.figures and "cosine" in report.figures
    assert report.summary_class == "warning" and "1 law violation" in report.summary
    write_report(report, tmp_path / "out")
    html_text = (tmp_path / "out" / "report.html").read_text(encoding="utf-8")
    assert "inverse-square law was not checked" in html_text
    assert re.search(r'<ul id="violations" class="violation"><li>receiver tilt: cos\^m', html_text)
    assert '<tr class="violation">' in html_text


def test_inverse_square_without_far_field_and_laws_provenance(tmp_path):
    laws = json.loads((DATA / "laws.json").read_text())
    laws["inverse_square"]["power_law"] = None  # fewer than two far-field distances: n not fitted
    del laws["inverse_square"]["curves"]["power_law"]
    laws["inverse_square"]["distance_1_percent_m"] = None
    inputs = load_inputs(DATA / "result.json", laws_path=write_json(tmp_path / "L.json", laws))
    report = build_report(inputs)
    assert "inverse_square" in report.figures
    assert report.numbers["laws"]["inverse_square"]["power_law"] is None
    assert report.numbers["provenance"]["laws"]["command_line"][:2] == ["shadowfit", "laws"]
    write_report(report, tmp_path / "out")
    html_text = (tmp_path / "out" / "report.html").read_text(encoding="utf-8")
    assert "<td>not fitted</td>" in html_text
    assert "law checks (LAWS.json)" in html_text and "shadowfit laws captures/laws -o LAWS.json" in html_text
    assert_not_blank(tmp_path / "out" / "figures" / "inverse_square.png")


# --- bad input -----------------------------------------------------------------------------------

def one_line(error) -> str:
    message = str(error.value)
    assert "\n" not in message
    return message


@pytest.mark.parametrize("change, words", [
    (lambda d: d.update(format_version=2), ("format_version 2 is not supported", "reads 1")),
    (lambda d: d.update(kind="shadowfit.laws"), ("field 'kind'", "shadowfit.result")),
    (lambda d: d.pop("parameters"), ("missing field 'parameters'",)),
    (lambda d: d.pop("converged"), ("missing field 'converged'",)),
    (lambda d: d.update(converged="yes"), ("field 'converged'", "'yes'")),
    (lambda d: d["parameters"]["size"].update(standard_error=[0.1]), ("parameters.size.standard_error",)),
    (lambda d: d["parameters"]["radiance"].update(value="100"), ("parameters.radiance.value", "'100'")),
    (lambda d: d["correlation"].update(matrix=[[1.0]]), ("correlation.matrix",)),
    (lambda d: d["model_selection"][1].pop("bic"), ("missing field 'model_selection[1].bic'",)),
    (lambda d: d.update(images={"frame": 0}), ("missing field 'images.file'",)),
])
def test_bad_result_is_one_line_naming_file_and_field(tmp_path, change, words):
    document = result_document()
    change(document)
    path = write_json(tmp_path / "R.json", document)
    with pytest.raises(ReportInputError) as error:
        load_inputs(path)
    message = one_line(error)
    assert str(path) in message
    for word in words:
        assert word in message


def test_result_not_json_or_not_an_object_or_missing(tmp_path):
    broken = tmp_path / "R.json"
    broken.write_text('{"kind": "shadowfit.result",')
    with pytest.raises(ReportInputError, match=r"R\.json: RESULT\.json is not valid JSON .*line 1") as error:
        load_inputs(broken)
    one_line(error)
    broken.write_text("[1, 2]")
    with pytest.raises(ReportInputError, match="must hold a JSON object, got list"):
        load_inputs(broken)
    with pytest.raises(ReportInputError, match=r"nothing\.json: cannot read the RESULT\.json"):
        load_inputs(tmp_path / "nothing.json")


def test_missing_or_malformed_images_sidecar(tmp_path):
    document = result_document()
    document["images"] = {"file": "R.npz", "frame": 0}
    result = write_json(tmp_path / "R.json", document)
    with pytest.raises(ReportInputError, match=r"R\.npz: images sidecar .* does not exist") as error:
        load_inputs(result)
    one_line(error)
    (tmp_path / "R.npz").write_bytes(b"not a zip")
    with pytest.raises(ReportInputError, match=r"R\.npz: images sidecar is not a readable \.npz"):
        load_inputs(result)
    write_images(tmp_path / "R.npz")
    with np.load(tmp_path / "R.npz") as archive:
        arrays = dict(archive)
    for change, pattern in ((lambda a: a.pop("sigma_dn"), "lacks the array 'sigma_dn'"),
                            (lambda a: a.update(used=a["used"][:, :-1]), r"'used' must have shape \(24, 32\)"),
                            (lambda a: a.update(used=a["used"].astype(np.uint8)), "'used' must be bool"),
                            (lambda a: a.update(receiver_st_m=a["receiver_st_m"][..., 0]), "'receiver_st_m'"),
                            (lambda a: a.update(whitened_residuals=a["whitened_residuals"][:, None]), "1-D")):
        changed = dict(arrays)
        change(changed)
        np.savez(tmp_path / "R.npz", **changed)
        with pytest.raises(ReportInputError, match=pattern):
            load_inputs(result)


def test_bad_laws_truth_and_bench(tmp_path):
    laws = json.loads((DATA / "laws.json").read_text())
    for change, pattern in ((lambda d: d.update(format_version=3), "format_version 3 is not supported"),
                            (lambda d: d.update(kind="shadowfit.result"), "field 'kind'"),
                            (lambda d: d.pop("violations"), "missing field 'violations'"),
                            (lambda d: d["inverse_square"]["power_law"].pop("n"), "'inverse_square.power_law.n'"),
                            (lambda d: d["cosine"][1]["curves"]["lambert"].pop(), r"cosine\[1\]\.curves.*equal lengths")):
        changed = copy.deepcopy(laws)
        change(changed)
        with pytest.raises(ReportInputError, match=pattern) as error:
            load_inputs(DATA / "result.json", laws_path=write_json(tmp_path / "L.json", changed))
        assert "L.json" in one_line(error)
    with pytest.raises(ReportInputError, match=r"T\.json: field 'kind' must be 'shadowfit\.truth'"):
        load_inputs(DATA / "result.json", truth_path=write_json(tmp_path / "T.json", {"kind": "x", "scene": {}}))
    with pytest.raises(ReportInputError, match=r"B\.json: missing field 'scenes'"):
        load_inputs(DATA / "result.json", bench_path=write_json(tmp_path / "B.json", {"machine": {}}))


# --- atomic writing ------------------------------------------------------------------------------

def test_existing_directory_refused_then_replaced_with_force(minimal_inputs, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    report = build_report(minimal_inputs)
    with pytest.raises(ReportInputError) as error:
        write_report(report, out)
    assert one_line(error) == f"-o {out} exists (give --force to replace it)"
    assert os.listdir(out) == ["keep.txt"] and sorted(os.listdir(tmp_path)) == ["out"]
    with pytest.raises(ReportInputError, match="exists"):
        reports.check_output_directory(out)
    write_report(report, out, force=True)
    assert sorted(os.listdir(out)) == ["figures", "report.html", "report.json"]
    assert sorted(os.listdir(tmp_path)) == ["out"]


def test_failure_while_building_writes_nothing(minimal_inputs, tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("figure failed")

    monkeypatch.setattr(reports.figures, "correlation_figure", broken)
    with pytest.raises(RuntimeError, match="figure failed"):
        write_report(build_report(minimal_inputs), tmp_path / "out")
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("existing", [False, True])
def test_failure_while_writing_leaves_no_output_and_no_temporary(minimal_inputs, tmp_path, monkeypatch, existing):
    out = tmp_path / "reports_out"
    if existing:
        out.mkdir()
        (out / "old.txt").write_text("old report")
    report = build_report(minimal_inputs)
    calls = []

    def render_then_fail(*args, **kwargs):
        calls.append(sorted(os.listdir(tmp_path)))  # the PNGs are written by now, in the hidden directory
        raise OSError("disk full")

    monkeypatch.setattr(reports.calibration, "render_page", render_then_fail)
    with pytest.raises(OSError, match="disk full"):
        write_report(report, out, force=True)
    assert any(name.startswith(".reports_out.") for name in calls[0])
    assert os.listdir(tmp_path) == (["reports_out"] if existing else [])
    if existing:
        assert os.listdir(out) == ["old.txt"]


def test_missing_parent_directory(minimal_inputs, tmp_path):
    with pytest.raises(ReportInputError, match="parent directory .* does not exist"):
        write_report(build_report(minimal_inputs), tmp_path / "no" / "out")
    assert os.listdir(tmp_path) == []


# --- escaping and formatting ---------------------------------------------------------------------

def test_text_is_escaped(tmp_path):
    document = result_document()
    document["model_reason"] = 'the area model <script>alert("x")</script> & more'
    document["provenance"]["command_line"] = ["shadowfit", "fit", "<img src=x onerror=alert(1)>"]
    inputs = load_inputs(write_json(tmp_path / "R.json", document))
    write_report(build_report(inputs), tmp_path / "out")
    html_text = (tmp_path / "out" / "report.html").read_text(encoding="utf-8")
    assert "<script>" not in html_text and "<img src=x" not in html_text
    assert "&lt;script&gt;alert(&quot;x&quot;)&lt;/script&gt; &amp; more" in html_text
    assert "script" not in parse_page(tmp_path / "out" / "report.html").tags


@pytest.mark.parametrize("value, error, text", [
    (100.1234, 0.0665, "100.12 ± 0.07"),
    (100.1234, 0.0123, "100.123 ± 0.012"),
    (2.0118, 0.0041, "2.012 ± 0.004"),
    (0.0996, 0.0996, "0.10 ± 0.10"),
    (48172.7, 220.0, "48170 ± 220"),
    (2.5e-5, 1.23e-7, "(2.500 ± 0.012)e-05"),
    (1.5e7, 3e5, "(1.500 ± 0.030)e+07"),
    (-0.003, 0.0996, "0.00 ± 0.10"),
    (5.0, None, "5 ± n/a"),
    (None, 1.0, "n/a"),
])
def test_format_measurement(value, error, text):
    assert format_measurement(value, error) == text


def test_steepest_row_and_radiance():
    predicted = np.zeros((4, 5))
    predicted[1] = [0, 1, 2, 3, 4]  # a gentle penumbra
    predicted[2] = [0, 0, 9, 18, 18]  # the steepest penumbra, spread over two steps
    predicted[3] = [0, 0, 0, 50, 50]  # a reflectance edge: one jump, no neighbouring slope
    st = np.stack(np.meshgrid(np.arange(5) * 0.01, np.arange(4) * 0.01), axis=-1)
    used = np.ones((4, 5), bool)
    assert reports.sections.steepest_row(predicted, used, st) == 2
    used[2, 2] = False  # the penumbra now straddles an unused value
    assert reports.sections.steepest_row(predicted, used, st) == 1
    assert reports.sections.steepest_row(predicted[3:], used[3:], st[3:]) == 0  # only edges: the steepest
    assert reports.sections.steepest_row(predicted, np.zeros((4, 5), bool), st) is None
    radiance = reports.sections.radiance_from_dn(np.array([10.0, 10.0, 10.0]), np.array([2.0, 0.0, np.nan]))
    assert radiance[0] == 5.0 and np.isnan(radiance[1:]).all()


def test_no_jax_import():
    modules = sorted(Path(reports.__file__).parent.glob("*.py"))
    assert {"calibration.py", "sections.py", "figures.py"} <= {m.name for m in modules}
    source = "".join(module.read_text() for module in modules)
    assert not re.search(r"^\s*(import|from)\s+(jax|fit|render|data_synth)\b", source, re.M)
    assert not re.search(r"^\s*(import|from)\s+matplotlib\.pyplot|import pyplot", source, re.M)
