"""`shadowfit fit` on synthetic captures: RESULT.json's contents, and bad input refused in one line."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from shadowfit.cli import main
from tests.fit.synthetic import NX, NY, PLAN, SCENE, write

FREE = "radiance,size,albedo,position"


@pytest.fixture(autouse=True)
def x64_restored():
    import jax

    previous = jax.config.read("jax_enable_x64")
    yield
    jax.config.update("jax_enable_x64", previous)


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory):
    return write(tmp_path_factory.mktemp("cli") / "capture", seed=9)


def run(capsys, *argv):
    status = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return status, out, err


def test_fit_writes_result_json(capture_dir, tmp_path, capsys):
    result = tmp_path / "RESULT.json"
    scene = tmp_path / "scene.json"  # the true scene as a scene file: its values are the fixed ones
    scene.write_text(json.dumps({"format_version": 1, **SCENE}))
    status, out, err = run(capsys, "fit", capture_dir, "-o", result, "--free", FREE, "--no-model-selection",
                           "--truth", capture_dir / "truth.json", "--starts", 3, "--scene", scene)
    assert status == 0, err
    assert "shadowfit: fit: loading" in err and "fitting radiance, size, albedo, position" in err
    assert f"wrote {result}: area model, converged" in out
    document = json.loads(result.read_text())
    assert document["kind"] == "shadowfit.result" and document["format_version"] == 1
    assert document["converged"] is True and document["iterations"] > 0
    assert document["dof"] > 20000 and 0.9 < document["reduced_chi2"] < 1.1
    for name, unit in (("radiance", "W/(m^2 sr)"), ("size", "m"), ("albedo", "1"), ("position", "m")):
        entry = document["parameters"][name]
        assert entry["unit"] == unit and entry["fitted"] is True
        pulls = np.asarray(entry["pull"])
        assert np.all(np.abs(pulls) < 4.5), (name, entry)
    assert document["derived"]["intensity"]["unit"] == "W/sr" and document["derived"]["flux"]["unit"] == "W"
    assert document["correlation"]["labels"] == ["radiance", "size[0]", "size[1]", "albedo", "position[0]",
                                                 "position[1]", "position[2]"]
    # 96 x 64 px: more than 6000 values per frame, so a coarse stage (48 x 32 blocks) ran first
    assert set(document["timings_s"]) == {"coarse", "start", "compile_and_solve", "covariance"}
    assert document["identifiability"] == [] and document["model"] == "area"
    measurement = document["data"].pop("measurement")
    assert document["data"] == {"frames": 4, "values": 4 * NX * NY, "used": document["dof"] + 7, "binning": 1,
                                "pixel_mapping": "camera", "dtype": "float64", "image_shape": [NY, NX],
                                "coarse_binning": 2}
    assert measurement["kind"] == "footprint" and measurement["footprint_px"] == 1.0
    assert measurement["psf_sigma_px"] == 0.0 and measurement["gauss_legendre_order"] == 2
    assert document["model_mismatch"] is None and document["outliers"]["threshold_sigma"] == 5.0
    assert document["outliers"]["count"] == len(document["outliers"]["positions"])
    assert document["multi_start"]["count"] == 3 and document["multi_start"]["reached_optimum"] == 3
    assert document["provenance"]["command_line"][1:3] == ["fit", str(capture_dir)]
    assert document["provenance"]["versions"]["jax"] and document["provenance"]["seed"] == 0
    _check_images(document, result)


def _check_images(document, result):
    """The images sidecar: one display frame's arrays, consistent with RESULT.json."""
    images = document["images"]
    assert images["file"] == "RESULT.npz" and 0 <= images["frame"] < document["data"]["frames"]
    with np.load(result.with_suffix(".npz")) as arrays:
        for name in ("measured_dn", "predicted_dn", "sigma_dn", "used", "dn_per_radiance"):
            assert arrays[name].shape == (NY, NX), name
        assert arrays["receiver_st_m"].shape == (NY, NX, 2)
        used = arrays["used"]
        residuals = arrays["whitened_residuals"]
        assert residuals.shape == (document["data"]["used"],)
        # the fit's whitened residuals: chi^2 is their sum of squares (up to float32 storage)
        assert float(np.sum(residuals.astype(np.float64) ** 2)) == pytest.approx(document["chi2"], rel=1e-3)
        frame = (arrays["measured_dn"][used] - arrays["predicted_dn"][used]) / arrays["sigma_dn"][used]
        assert abs(frame.mean()) < 0.1 and 0.9 < frame.std() < 1.1
        # the prediction is complete: masked values too
        assert np.all(np.isfinite(arrays["predicted_dn"])) and np.all(arrays["predicted_dn"] > 0)


def test_fit_of_chosen_poses(capture_dir, tmp_path, capsys):
    result = tmp_path / "RESULT.json"
    status, out, err = run(capsys, "fit", capture_dir, "-o", result, "--poses", "base", "--free", FREE,
                           "--no-model-selection")
    assert status == 0, err
    assert json.loads(result.read_text())["data"]["frames"] == 4
    status, _, err = run(capsys, "fit", capture_dir, "-o", tmp_path / "R2.json", "--poses", "1")
    assert status == 2 and err.strip().splitlines()[-1] == "shadowfit: error: pose 1 is not in the capture (poses 0 to 0)"
    assert not (tmp_path / "R2.json").exists() and not (tmp_path / "R2.npz").exists()


@pytest.mark.parametrize("option, value, message", [
    ("--binning", 3, "--binning must be auto, 1 or an even number of pixels (whole 2 x 2 Bayer cells), got 3 px"),
    ("--starts", 0, "--starts must be >= 1, got 0"),
])
def test_bad_fit_options_are_refused(capture_dir, tmp_path, capsys, option, value, message):
    line = _refused(capsys, tmp_path, capture_dir, option, value)
    assert line == f"shadowfit: error: {message}"


def test_scene_for_a_capture_with_several_poses_is_refused(capture_dir, tmp_path, capsys):
    posed = tmp_path / "posed"
    shutil.copytree(capture_dir, posed)
    document = json.loads((posed / "capture.json").read_text())
    document["poses"].append(document["poses"][0])
    (posed / "capture.json").write_text(json.dumps(document))
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps({"format_version": 1, **SCENE}))
    line = _refused(capsys, tmp_path, posed, "--scene", scene)
    assert "--scene replaces the scene of a capture with one pose; this one has 2 poses" in line


def _refused(capsys, tmp_path, *argv):
    output = tmp_path / "out" / "RESULT.json"
    output.parent.mkdir(exist_ok=True)
    status, out, err = run(capsys, "fit", *argv, "-o", output, "--free", FREE, "--no-model-selection")
    assert status == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 or err.count("shadowfit: error:") == 1, err
    assert not output.exists() and list(output.parent.iterdir()) == []
    return err.strip().splitlines()[-1]


def test_truncated_dng_is_refused(capture_dir, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(capture_dir, broken)
    frame = broken / "frames" / "frame_002.dng"
    frame.write_bytes(frame.read_bytes()[:3000])
    line = _refused(capsys, tmp_path, broken)
    assert line.startswith("shadowfit: error: frames[2] frames/frame_002.dng: cannot decode the raw file")


def test_missing_exposure_is_refused(capture_dir, tmp_path, capsys):
    import rawpy

    npz = tmp_path / "npz"
    shutil.copytree(capture_dir, npz)
    document = json.loads((npz / "capture.json").read_text())
    for record in document["frames"]:
        with rawpy.imread(str(npz / record["file"])) as raw:
            np.savez(npz / (record["file"][:-4] + ".npz"), raw=raw.raw_image.copy())
        record["file"] = record["file"][:-4] + ".npz"
    del document["frames"][1]["exposure_time_s"]
    (npz / "capture.json").write_text(json.dumps(document))
    line = _refused(capsys, tmp_path, npz)
    assert "frames[1] frames/frame_001.npz: no exposure time: give frames[1].exposure_time_s" in line


def test_every_pixel_clipped_is_refused(tmp_path, capsys):
    directory = write(tmp_path / "bright", seed=1, plan={**PLAN, "exposures_s": [10.0, 20.0]})
    line = _refused(capsys, tmp_path, directory)
    assert "every pixel of every frame is clipped at the white level 16383 DN" in line


def test_capture_json_that_disagrees_with_the_frames_is_refused(capture_dir, tmp_path, capsys):
    wrong = tmp_path / "wrong"
    shutil.copytree(capture_dir, wrong)
    document = json.loads((wrong / "capture.json").read_text())
    document["sensor"]["cfa_pattern"] = "BGGR"
    (wrong / "capture.json").write_text(json.dumps(document))
    line = _refused(capsys, tmp_path, wrong)
    assert "CFA pattern RGGB disagrees with capture.json sensor.cfa_pattern BGGR" in line


def test_unknown_free_parameter_and_missing_directory(capture_dir, tmp_path, capsys):
    output = tmp_path / "RESULT.json"
    status, out, err = run(capsys, "fit", capture_dir, "-o", output, "--free", "radiance,colour")
    assert status == 2 and "--free: unknown free parameter 'colour'" in err and not output.exists()
    status, out, err = run(capsys, "fit", tmp_path / "nowhere", "-o", output)
    assert status == 2 and "capture directory not found" in err
    status, out, err = run(capsys, "fit", capture_dir, "-o", tmp_path / "no" / "RESULT.json")
    assert status == 2 and "output directory" in err and "does not exist" in err


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["optics"].update(psf_sigma_px=-1),
     "capture.json: optics.psf_sigma_px must be >= 0 px and <= 8 px (a Gaussian lens PSF wider than 8 px is a "
     "defocused capture or a unit mistake: sigma is in pixels), got -1"),
    (lambda d: d["sensor"].update(prnu_rms=0.5),
     "capture.json: sensor.prnu_rms must be >= 0 and < 0.1 (a fraction of the signal [1]: 0.005 is 0.5 %), got 0.5"),
    (lambda d: d.update(dark_frames=[{"file": "dark/d.npz", "exposure_time_s": 0.001}]),
     f"dark_frames[0] dark/d.npz: {NX - 2} x {NY} px disagrees with capture.json camera.resolution_px {NX} x {NY} px"),
    (lambda d: d.update(dark_frames=[{"file": "dark/d.npz", "exposure_time_s": 0.008}]),
     "capture.json: frames[0]: exposure 0.001 s is not covered by dark_frames (exposures 0.008 s): give dark frames "
     "at 0.001 s, or at two or more exposures (the line d_0 + r t then applies up to 2 x the longest)"),
])
def test_bad_dark_frames_optics_and_prnu_are_refused(capture_dir, tmp_path, capsys, edit, message):
    bad = tmp_path / "bad"
    shutil.copytree(capture_dir, bad)
    (bad / "dark").mkdir()
    width = NX - 2 if "px disagrees" in message else NX
    np.savez(bad / "dark" / "d.npz", raw=np.full((NY, width), 512, np.uint16))
    document = json.loads((bad / "capture.json").read_text())
    edit(document)
    (bad / "capture.json").write_text(json.dumps(document))
    assert _refused(capsys, tmp_path, bad) == f"shadowfit: error: {message}"


def test_frames_the_model_cannot_explain_are_refused_in_one_line(capture_dir, tmp_path, capsys):
    """Every pixel of every frame shuffled (NPZ frames): most values are outliers of any fit."""
    broken = tmp_path / "shuffled"
    shutil.copytree(capture_dir, broken)
    document = json.loads((broken / "capture.json").read_text())
    from fit import load_capture

    capture = load_capture(capture_dir)
    rng = np.random.default_rng(1)
    black = float(document["sensor"]["black_level_dn"])
    for k, record in enumerate(document["frames"]):
        raw = (capture.signal[k] + black).ravel()[rng.permutation(NX * NY)].reshape(NY, NX)
        np.savez(broken / f"shuffled_{k}.npz", raw=raw.astype(np.uint16))
        record["file"] = f"shuffled_{k}.npz"
    (broken / "capture.json").write_text(json.dumps(document))
    result = tmp_path / "RESULT.json"
    status, out, err = run(capsys, "fit", broken, "-o", result, "--free", "radiance,size,albedo",
                           "--no-model-selection")
    assert status == 2
    lines = [line for line in err.splitlines() if line.startswith("shadowfit: error:")]
    assert len(lines) == 1 and "the model does not describe these frames" in lines[0], err
    assert not result.exists() and not result.with_suffix(".npz").exists()


@pytest.mark.parametrize("failure", ["host", "accelerator"])
def test_running_out_of_memory_is_one_line_and_writes_nothing(capture_dir, tmp_path, capsys, monkeypatch, failure):
    import jax

    import fit.analysis

    def exhausted(*args, **kwargs):
        if failure == "host":
            raise MemoryError()
        raise jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 9.1GiB")

    monkeypatch.setattr(fit.analysis, "fit_capture", exhausted)
    line = _refused(capsys, tmp_path, capture_dir)
    assert line.startswith("shadowfit: error: out of memory") and "--binning" in line and "--poses" in line


def test_the_compilation_cache_lives_outside_the_capture_and_can_be_moved_or_turned_off(monkeypatch, tmp_path):
    from shadowfit import cli

    monkeypatch.delenv(cli.CACHE_ENVIRONMENT, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cli.compilation_cache_dir() == tmp_path / "xdg" / "shadowfit" / "jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cli.compilation_cache_dir() == tmp_path / "home" / ".cache" / "shadowfit" / "jax"
    monkeypatch.setenv(cli.CACHE_ENVIRONMENT, str(tmp_path / "mine"))
    assert cli.compilation_cache_dir() == tmp_path / "mine"
    for off in ("off", "", "none"):
        monkeypatch.setenv(cli.CACHE_ENVIRONMENT, off)
        assert cli.compilation_cache_dir() is None
