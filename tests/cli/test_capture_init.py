"""``shadowfit capture init`` on the shipped photo example: markers detected, photon-transfer gain,
camera-units capture, and one-line errors with nothing written."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from data_synth.photo_example import write_photo_example
from fit import load_capture
from formats.scene_file import scene_from_dict
from render.camera import look_at, receiver_homography
from shadowfit.cli import main
from formats.raw_metadata import read_raw_mosaic
from shadowfit.capture_init import init_capture


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    return write_photo_example(tmp_path_factory.mktemp("photos") / "example")


@pytest.fixture(scope="module")
def initialised(example, tmp_path_factory):
    output = tmp_path_factory.mktemp("capture") / "capture"
    document = init_capture(sorted((example / "photos").glob("*.dng")), example / "SETUP.json", output)
    return output, document


def _photos(example):
    return [str(p) for p in sorted((example / "photos").glob("*.dng"))]


def test_capture_init_writes_a_capture_the_loader_accepts(example, initialised):
    output, document = initialised
    truth = json.loads((example / "truth.json").read_text())
    assert document["sensor"]["responsivity"] is None
    assert document["camera"]["pixel_mapping"] == "fiducials"
    assert document["capture_init"]["camera"]["model"] == "NIKON D5100"
    # exposures read from the files' EXIF rationals
    exposures = [f["exposure_time_s"] for f in document["frames"]]
    np.testing.assert_allclose(exposures, [0.01422222, 0.02844444, 0.05688889, 0.02844444, 0.05688889], rtol=1e-6)
    # intrinsics from the EXIF focal length and focal-plane resolution
    plan = truth["plan"]["camera"]
    assert document["camera"]["focal_length_m"] == pytest.approx(plan["focal_length_m"], rel=1e-3)  # the markers'
    np.testing.assert_allclose(document["camera"]["sensor_size_m"], plan["sensor_size_m"], rtol=1e-6)
    # the focal length in pixels from the lens calibration (six photos of the board), used; the
    # markers' own estimate (Zhang's constraints on the undistorted corners) agrees
    true_fx = plan["focal_length_m"] * plan["resolution"][0] / plan["sensor_size_m"][0]
    intrinsics = document["capture_init"]["intrinsics"]
    calibrated = intrinsics["calibration_focal_px"]
    assert abs(calibrated["value"] - true_fx) < 3.0 * calibrated["standard_error"], (calibrated, true_fx)
    assert intrinsics["fx_px"] == pytest.approx(calibrated["value"], rel=1e-12)
    assert intrinsics["focal_length_source"].startswith("lens calibration")
    measured = intrinsics["markers_focal_px"]
    assert abs(measured["value"] - true_fx) < 3.0 * measured["standard_error"] + 1e-9, (measured, true_fx)
    # the lens: its distortion calibrated within 3 sigma of the truth and written as camera.distortion
    lens = document["capture_init"]["lens"]
    assert lens["source"] == "calibration_photos" and len(lens["photos"]) == 6
    errors = lens["calibration"]["standard_errors"]
    for key in ("k1", "k2"):
        true = plan["distortion"].get(key, 0.0)
        assert abs(document["camera"]["distortion"][key] - true) < 3.0 * errors[key], (key, lens["calibration"])
    assert lens["calibration"]["rms_px"] < 0.05
    # photon transfer: the gain within 2 % of the truth (the bound)
    gain = document["sensor"]["gain_e_per_dn"]
    assert abs(gain / truth["sensor"]["gain_e_per_dn"] - 1.0) < 0.02, gain
    assert document["capture_init"]["noise"]["source"] == "photon_transfer"
    # the PRNU measured from the frames' smooth regions (SETUP.json gives none): measured 0.00515 +- 0.00018
    true_prnu = truth["plan"]["sensor"]["prnu_rms"]
    prnu = document["capture_init"]["prnu"]
    assert prnu["source"] == "frames" and document["sensor"]["prnu_rms"] == prnu["prnu_rms"]
    assert abs(prnu["prnu_rms"] - true_prnu) < 3.0 * prnu["standard_error"] and abs(prnu["prnu_rms"] / true_prnu - 1) < 0.1
    capture = load_capture(output)
    assert capture.camera_units is not None
    assert capture.excluded is not None and capture.excluded.any()


def test_detected_markers_reproject_within_a_tenth_of_a_pixel(example, initialised):
    # Against the true camera (truth.json's plan): every layout corner mapped by the fiducial
    # homography the loader estimates from the detected corners lands within 0.1 px of its true pixel.
    output, document = initialised
    truth = json.loads((example / "truth.json").read_text())
    plan = truth["plan"]["camera"]
    camera = look_at(plan["position"], plan["look_at"], plan["up"], plan["focal_length_m"], plan["sensor_size_m"],
                     tuple(plan["resolution"]))
    capture = load_capture(output)
    for p, pose in enumerate(truth["poses"]):
        receiver = scene_from_dict(pose["scene"])[0].receiver
        true_h = np.asarray(receiver_homography(camera, receiver), np.float64)  # receiver -> pixel
        st = np.array([f["receiver_st_m"] for f in document["poses"][p]["fiducials"]])
        true_px = np.c_[st, np.ones(len(st))] @ true_h.T
        true_px = true_px[:, :2] / true_px[:, 2:]
        fitted = np.linalg.inv(capture.homographies[p])
        mapped = np.c_[st, np.ones(len(st))] @ fitted.T
        mapped = mapped[:, :2] / mapped[:, 2:]
        error = np.linalg.norm(mapped - true_px, axis=1)
        assert error.max() < 0.1, (p, error.max())
        assert len(document["capture_init"]["markers"][p]["markers_used"]) >= 4


def test_without_exif_intrinsics_the_markers_give_the_focal_length(example, tmp_path, monkeypatch):
    import dataclasses

    from shadowfit import capture_init

    def without_focal(path):
        mosaic, meta = read_raw_mosaic(path)
        return mosaic, dataclasses.replace(meta, focal_length_m=None, focal_plane_resolution_px_per_m=None)

    monkeypatch.setattr(capture_init, "read_raw_mosaic", without_focal)
    # the lens's distortion known from an earlier calibration (SETUP.json lens.distortion), no
    # calibration photos: the markers give the focal length (two passes: the coefficients are
    # normalised by it)
    plan = json.loads((example / "truth.json").read_text())["plan"]["camera"]
    setup = json.loads((example / "SETUP.json").read_text())
    setup["lens"] = {"distortion": plan["distortion"]}
    (tmp_path / "SETUP.json").write_text(json.dumps(setup))
    photos = [p for p in _photos(example) if not Path(p).name.startswith("CAL_")]
    document = init_capture(photos, tmp_path / "SETUP.json", tmp_path / "capture")
    true_fx = plan["focal_length_m"] * plan["resolution"][0] / plan["sensor_size_m"][0]
    camera = document["camera"]
    fx = camera["focal_length_m"] * camera["resolution_px"][0] / camera["sensor_size_m"][0]
    measured = document["capture_init"]["intrinsics"]["markers_focal_px"]
    assert abs(fx - true_fx) < 3.0 * measured["standard_error"], (fx, true_fx, measured)
    assert document["capture_init"]["intrinsics"]["focal_length_source"].startswith("markers")
    assert document["capture_init"]["lens"]["source"] == "setup"
    assert camera["distortion"]["k1"] == plan["distortion"]["k1"]
    load_capture(tmp_path / "capture")


def test_without_exif_intrinsics_the_lens_calibration_gives_the_focal_length(example, tmp_path, monkeypatch):
    import dataclasses

    from shadowfit import capture_init

    def without_focal(path):
        mosaic, meta = read_raw_mosaic(path)
        return mosaic, dataclasses.replace(meta, focal_length_m=None, focal_plane_resolution_px_per_m=None)

    monkeypatch.setattr(capture_init, "read_raw_mosaic", without_focal)
    document = init_capture(_photos(example), example / "SETUP.json", tmp_path / "capture")
    plan = json.loads((example / "truth.json").read_text())["plan"]["camera"]
    true_fx = plan["focal_length_m"] * plan["resolution"][0] / plan["sensor_size_m"][0]
    camera = document["camera"]
    fx = camera["focal_length_m"] * camera["resolution_px"][0] / camera["sensor_size_m"][0]
    calibrated = document["capture_init"]["intrinsics"]["calibration_focal_px"]
    assert fx == pytest.approx(calibrated["value"], rel=1e-12)
    assert abs(fx - true_fx) < 3.0 * calibrated["standard_error"]
    load_capture(tmp_path / "capture")


def test_cli_capture_init_and_its_one_line_errors(example, tmp_path, capsys):
    assert main(["capture", "init", *_photos(example), "--geometry", str(example / "SETUP.json"),
                 "-o", str(tmp_path / "ok")]) == 0
    assert (tmp_path / "ok" / "capture.json").is_file()
    capsys.readouterr()

    def refused(arguments, pattern, setup=None):
        geometry = example / "SETUP.json"
        if setup is not None:
            geometry = tmp_path / "SETUP-edited.json"
            geometry.write_text(json.dumps(setup))
        target = tmp_path / "refused"
        status = main(["capture", "init", *arguments, "--geometry", str(geometry), "-o", str(target)])
        err = [line for line in capsys.readouterr().err.strip().splitlines() if "error" in line]
        assert status == 2
        assert len(err) == 1 and err[0].startswith("shadowfit: error: "), err  # progress lines aside: one error
        assert pattern in err[0], err[0]
        assert not target.exists()
        assert not [p for p in tmp_path.iterdir() if p.name.startswith(".refused")]

    setup = json.loads((example / "SETUP.json").read_text())
    wrong = json.loads(json.dumps(setup))
    wrong["poses"][0]["exposures_s"][1] = 0.02
    refused(_photos(example), "disagrees with", wrong)
    refused(_photos(example)[1:], "is not among the", None)
    not_raw = tmp_path / "notes.dng"
    not_raw.write_text("not a raw file")
    renamed = json.loads(json.dumps(setup))
    renamed["dark_photos"].append("notes.dng")
    refused(_photos(example) + [str(not_raw)], "notes.dng", renamed)
    missing = json.loads(json.dumps(setup))
    refused(_photos(example) + [str(tmp_path / "gone.dng")], "gone.dng", missing)
    few = json.loads(json.dumps(setup))
    for placement in few["markers"]["placements"][1:5]:
        placement["id"] += 20  # the layout no longer names what is printed there: 3 of 7 markers match
    refused(_photos(example), "a homography needs at least 4 markers", few)
    bad = json.loads(json.dumps(setup))
    bad["sensor"] = {"gain_e_per_dn": -1.0, "read_noise_e": 3.0}
    refused(_photos(example), "setup.sensor.gain_e_per_dn", bad)
    # a lens calibration whose board layout names none of the printed markers: no view of the board
    wrong_board = json.loads(json.dumps(setup))
    for placement in wrong_board["lens"]["board"]["placements"]:
        placement["id"] += 30
    refused(_photos(example), "setup.lens: board_views: no frame gives a view of the board", wrong_board)


def test_the_example_fits_to_the_truth_in_camera_units(example, initialised, tmp_path):
    # The end-to-end check: markers detected (not typed), intrinsics from the EXIF, gain by
    # photon transfer, responsivity null. Size and albedo within 3 sigma of the truth, the emission
    # in camera units within 3 sigma of truth x true responsivity / true gain, in every channel.
    from shadowfit.pipeline import FitOptions, fit_directory

    output, _ = initialised
    outcome = fit_directory(output, tmp_path / "RESULT.json",
                            FitOptions(truth=str(example / "truth.json"), model_selection=False))
    document = outcome.document
    assert document["converged"] and document["model_mismatch"] is None, document["reduced_chi2"]
    for name in ("radiance", "size", "albedo"):
        entry = document["parameters"][name]
        assert np.all(np.abs(entry["pull"]) < 3.0), (name, entry)
    assert document["parameters"]["radiance"]["unit"] == "DN/s"
    per_channel = document["camera_units"]["radiance"]
    assert np.all(np.abs(per_channel["pull"]) < 3.0), per_channel
    budget = document["data"]["fiducial_mapping"]
    assert all(p["contributes"] for p in budget["poses"])
    # the report converts truth.json's radiance into camera units too
    from reports.sections import parameter_rows

    rows = {r["name"]: r for r in parameter_rows(document, json.loads((example / "truth.json").read_text()))}
    for name in ("radiance", "radiance (R)", "radiance (G)", "radiance (B)", "intensity", "flux"):
        assert rows[name]["pull"] is not None and abs(rows[name]["pull"]) < 3.0, rows[name]
    # and labels the images' radiance in camera units
    from reports import build_report, load_inputs

    report = build_report(load_inputs(tmp_path / "RESULT.json", truth_path=example / "truth.json"))
    images = next(section for section in report.sections if section.id == "section-images")
    captions = " ".join(f"{getattr(block, 'alt', '')} {getattr(block, 'caption', '')}" for block in images.blocks)
    assert "scale in DN/s" in captions and "W/(m² sr)" not in captions


def test_capture_example_cli_refuses_an_existing_directory(tmp_path, capsys):
    target = tmp_path / "exists"
    target.mkdir()
    assert main(["capture", "example", "-o", str(target)]) == 2
    assert "exists" in capsys.readouterr().err
