"""``shadowfit synth``: capture directories, progress, refusals (shadowfit.cli, data_synth.capture).

Every run uses a 48 x 32 px camera (LibRaw's minimum is 22 px) and two
exposures, so the file runs in seconds; the 19-frame default plan is never
rendered end to end here.
"""

import copy
import json

import numpy as np
import pytest
import rawpy
import tifffile

import data_synth.capture
from shadowfit.cli import main

NX, NY = 48, 32  # px
BITS = 12  # ADC bits; white level 2^12 - 1 = 4095 DN
BLACK = 512  # DN
EXPOSURES_S = [1e-6, 2e-6]  # s: about 1/4 and 1/2 of full scale under the light for this camera

PLAN = {
    "format_version": 1,
    "description": "test plan: 48 x 32 px, two exposures",
    "camera": {
        "position": [0.0, -2.0, 1.2],
        "look_at": [0.0, 0.2, 0.0],
        "up": [0.0, 0.0, 1.0],
        "focal_length_m": 0.008,
        "sensor_size_m": [0.0048, 0.0032],
        "resolution": [NX, NY],
    },
    "sensor": {"bit_depth": BITS, "black_level_dn": BLACK},
    "exposures_s": EXPOSURES_S,
    "fiducials_st_m": [[-0.4, -0.4], [0.4, -0.4]],
    "hot_pixel_fraction": 0.002,
}

RECT_LIGHT = {"shape": "rect", "center": [0.0, 0.0, 1.0], "normal": [0.0, 0.0, -1.0], "u_axis": [1.0, 0.0, 0.0],
              "size": [0.5, 0.5], "radiance": 100.0}
SCENE = {
    "light": RECT_LIGHT,
    "receiver": {"albedo": 0.8, "patches": [{"center": [0.0, 0.0], "size": [0.2, 0.2], "albedo": 0.95}]},
}
PLATE = {"type": "quad", "center": [0.3, 0.1, 0.25], "normal": [0.0, 0.0, 1.0], "u_axis": [1.0, 0.0, 0.0],
         "size": [0.25, 0.25]}
SHADOWED_SCENE = {**SCENE, "occluders": [PLATE]}
POINT_SCENE = {**SCENE, "light": {"shape": "point", "position": [0.0, 0.0, 1.0], "intensity": 10.0}}
# The receiver point behind the plate's centre as seen from the camera:
# camera + t (plate - camera) with z = 0, t = 1.2 / 0.95.
HIDDEN_ST_M = [0.3 * 1.2 / 0.95, -2.0 + 2.1 * 1.2 / 0.95]


def _plan(**changes):
    """PLAN with dotted-path changes, e.g. ``_plan(**{"camera.position": [0, 0, -1]})``."""
    plan = copy.deepcopy(PLAN)
    for dotted, value in changes.items():
        *parents, key = dotted.split(".")
        node = plan
        for name in parents:
            node = node.setdefault(name, {})
        node[key] = value
    return plan


def _write_json(path, data):
    path.write_text(json.dumps(data))
    return path


def _run(capsys, *argv):
    status = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return status, out, err


def _synth(tmp_path, capsys, *options, plan=PLAN, scene=SCENE, name="capture"):
    inputs = tmp_path / "inputs"
    inputs.mkdir(exist_ok=True)
    scene_path = _write_json(inputs / "scene.json", scene)
    plan_path = _write_json(inputs / "plan.json", plan)
    return _run(capsys, "synth", scene_path, "--plan", plan_path, "-o", tmp_path / name, *options)


def _leftovers(folder):
    """Temporary siblings the atomic write may leave behind."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def _read_dng(path):
    with rawpy.imread(str(path)) as raw:
        return raw.raw_image.copy(), raw.black_level_per_channel, raw.white_level, raw.other.shutter_speed


# --- success -------------------------------------------------------------------------------


def test_synth_writes_the_capture_directory(tmp_path, capsys):
    status, out, err = _synth(tmp_path, capsys)
    assert status == 0, err
    capture = tmp_path / "capture"
    assert sorted(p.name for p in capture.iterdir()) == ["capture.json", "frames", "truth.json"]
    assert sorted(p.name for p in (capture / "frames").iterdir()) == ["frame_000.dng", "frame_001.dng"]
    assert _leftovers(tmp_path) == []
    assert out == (f"shadowfit: wrote {capture}: 2 DNG frames ({NX} x {NY} px, RGGB, {BITS}-bit), "
                   "capture.json, truth.json\n")
    lines = err.splitlines()
    assert lines[0] == f"shadowfit: synth: 2 frames of {NX} x {NY} px in 1 pose, seed 0"
    assert len(lines) == 3  # a log, not a terminal: one line per frame
    for done, line in enumerate(lines[1:], start=1):
        assert line.startswith("shadowfit: synth [") and f"] {done}/2 " in line
        assert line.endswith(f"frames/frame_{done - 1:03d}.dng")
    assert lines[-1].startswith("shadowfit: synth [" + "#" * 24 + "] 2/2")


def test_capture_json_describes_the_frames_without_the_unknowns(tmp_path, capsys):
    assert _synth(tmp_path, capsys)[0] == 0
    capture = json.loads((tmp_path / "capture" / "capture.json").read_text())
    assert (capture["format_version"], capture["kind"]) == (1, "shadowfit.capture")
    assert capture["description"] == PLAN["description"]
    assert capture["camera"]["resolution_px"] == [NX, NY]
    assert capture["camera"]["position_m"] == PLAN["camera"]["position"]
    sensor = capture["sensor"]
    assert (sensor["cfa_pattern"], sensor["bit_depth"]) == ("RGGB", BITS)
    assert (sensor["black_level_dn"], sensor["white_level_dn"]) == (BLACK, 2**BITS - 1)
    assert len(sensor["responsivity"]) == 3 and min(sensor["responsivity"]) > 0
    assert capture["optics"] == {"f_number": 4.0, "relative_illumination": "cos4", "flat_field": None}
    assert capture["unknown"] == ["light.radiance", "light.size", "receiver.albedo"]
    assert capture["scene"]["light"]["radiance"] is None and capture["scene"]["light"]["size"] is None
    assert capture["scene"]["receiver"]["albedo"] is None
    assert capture["scene"]["receiver"]["patches"][0]["albedo"] == 0.95  # only the listed fields are hidden
    assert [(f["file"], f["pose"], f["exposure_time_s"]) for f in capture["frames"]] == [
        ("frames/frame_000.dng", 0, EXPOSURES_S[0]), ("frames/frame_001.dng", 0, EXPOSURES_S[1])]
    [pose] = capture["poses"]
    assert (pose["index"], pose["series"], pose["value"], pose["unit"]) == (0, "base", None, None)
    assert [f["receiver_st_m"] for f in pose["fiducials"]] == PLAN["fiducials_st_m"]
    for fiducial in pose["fiducials"]:
        x, y = fiducial["pixel_xy"]
        assert 0 <= x <= NX - 1 and 0 <= y <= NY - 1
    truth = json.loads((tmp_path / "capture" / "truth.json").read_text())
    assert (truth["kind"], truth["seed"], truth["plan"]) == ("shadowfit.truth", 0, PLAN)
    assert truth["scene"]["light"]["radiance"] == 100.0 and truth["scene"]["receiver"]["albedo"] == 0.8
    assert truth["sensor"]["responsivity"] == sensor["responsivity"]


def test_frames_read_back_with_rawpy(tmp_path, capsys):
    assert _synth(tmp_path, capsys)[0] == 0
    capture = tmp_path / "capture"
    truth = json.loads((capture / "truth.json").read_text())
    hot = (np.array(truth["hot_pixels"]["rows"]), np.array(truth["hot_pixels"]["cols"]))
    assert len(hot[0]) == round(PLAN["hot_pixel_fraction"] * NX * NY)
    medians = []
    for k, exposure in enumerate(EXPOSURES_S):
        mosaic, black, white, shutter = _read_dng(capture / "frames" / f"frame_{k:03d}.dng")
        assert mosaic.shape == (NY, NX) and mosaic.dtype == np.uint16
        assert list(black) == [BLACK] * 4 and white == 2**BITS - 1
        assert shutter == pytest.approx(exposure, rel=1e-6)
        assert mosaic.max() <= white
        cold = np.ones(mosaic.shape, bool)
        cold[hot] = False
        medians.append(np.median(mosaic[cold]) - BLACK)
    assert 0 < medians[0] and medians[1] == pytest.approx(2 * medians[0], rel=0.1)  # DN - black grows as t


def test_same_seed_gives_identical_files_and_another_seed_other_frames(tmp_path, capsys):
    for name, seed in (("a", 7), ("b", 7), ("c", 8)):
        assert _synth(tmp_path, capsys, "--seed", seed, name=name)[0] == 0
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    for path in files:
        assert (tmp_path / "a" / path).read_bytes() == (tmp_path / "b" / path).read_bytes(), path
    frame = "frames/frame_000.dng"
    assert (tmp_path / "a" / frame).read_bytes() != (tmp_path / "c" / frame).read_bytes()


def test_tiff_option_writes_tiff_copies_listed_in_capture_json(tmp_path, capsys):
    status, _, err = _synth(tmp_path, capsys, "--tiff")
    assert status == 0, err
    frames = tmp_path / "capture" / "frames"
    assert sorted(p.name for p in frames.iterdir()) == [
        "frame_000.dng", "frame_000.tiff", "frame_001.dng", "frame_001.tiff"]
    capture = json.loads((tmp_path / "capture" / "capture.json").read_text())
    assert [f["tiff"] for f in capture["frames"]] == ["frames/frame_000.tiff", "frames/frame_001.tiff"]
    for k in range(2):
        mosaic = _read_dng(frames / f"frame_{k:03d}.dng")[0]
        np.testing.assert_array_equal(tifffile.imread(str(frames / f"frame_{k:03d}.tiff")), mosaic)


def test_without_tiff_capture_json_lists_no_tiff(tmp_path, capsys):
    assert _synth(tmp_path, capsys)[0] == 0
    capture = json.loads((tmp_path / "capture" / "capture.json").read_text())
    assert all("tiff" not in f for f in capture["frames"])


# --- the output directory ------------------------------------------------------------------


def _existing_output(tmp_path):
    output = tmp_path / "capture"
    output.mkdir()
    (output / "keep.txt").write_text("old capture")
    return output


def test_existing_output_is_refused_without_force_and_left_untouched(tmp_path, capsys):
    output = _existing_output(tmp_path)
    status, out, err = _synth(tmp_path, capsys)
    assert (status, out) == (2, "")
    assert len(err.splitlines()) == 1 and err.startswith("shadowfit: error: ")
    assert "--force" in err and str(output) in err
    assert sorted(p.name for p in output.iterdir()) == ["keep.txt"]
    assert (output / "keep.txt").read_text() == "old capture"
    assert _leftovers(tmp_path) == []


def test_force_replaces_the_existing_output(tmp_path, capsys):
    output = _existing_output(tmp_path)
    status, _, err = _synth(tmp_path, capsys, "--force")
    assert status == 0, err
    assert sorted(p.name for p in output.iterdir()) == ["capture.json", "frames", "truth.json"]
    assert _leftovers(tmp_path) == []


def test_failure_while_writing_leaves_nothing(tmp_path, capsys, monkeypatch):
    def broken_write_dng(path, mosaic, metadata):
        with open(path, "wb") as handle:
            handle.write(b"partial")
        raise OSError("No space left on device")

    monkeypatch.setattr(data_synth.capture, "write_dng", broken_write_dng)
    status, out, err = _synth(tmp_path, capsys)
    assert (status, out) == (2, "")
    assert err.splitlines()[-1] == "shadowfit: error: No space left on device"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["inputs"]


def test_failure_while_writing_into_missing_parents_leaves_nothing(tmp_path, capsys, monkeypatch):
    """The help promises "on any error nothing is left behind": that includes the parents -o created."""
    def broken_write_dng(path, mosaic, metadata):
        raise OSError("No space left on device")

    monkeypatch.setattr(data_synth.capture, "write_dng", broken_write_dng)
    status, _, _ = _synth(tmp_path, capsys, name="new/parents/capture")
    assert status == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["inputs"]


def test_failure_with_force_keeps_the_old_output(tmp_path, capsys, monkeypatch):
    def broken_write_dng(path, mosaic, metadata):
        raise OSError("No space left on device")

    monkeypatch.setattr(data_synth.capture, "write_dng", broken_write_dng)
    output = _existing_output(tmp_path)
    assert _synth(tmp_path, capsys, "--force")[0] == 2
    assert sorted(p.name for p in output.iterdir()) == ["keep.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["capture", "inputs"]


# --- bad input -----------------------------------------------------------------------------

# case -> (plan, scene, message fragments that must all appear in the one error line)
BAD_PLANS = {
    "exposure zero": (_plan(exposures_s=[0, 1e-6]), SCENE, ["plan.exposures_s[0] must be > 0 s, got 0"]),
    "exposure negative": (_plan(exposures_s=[1e-6, -0.001]), SCENE,
                          ["plan.exposures_s[1] must be > 0 s, got -0.001"]),
    "series exposure zero": (_plan(series={"light_distance": {"offsets_m": [0.5], "exposures_s": [0.0]}}), SCENE,
                             ["plan.series.light_distance.exposures_s[0] must be > 0 s, got 0.0"]),
    "camera behind the receiver": (_plan(**{"camera.position": [0.0, -2.0, -1.2]}), SCENE,
                                   ["plan.camera.position [0, -2, -1.2] m", "unlit side of the receiver",
                                    "does not see the receiver"]),
    "camera looking at the sky": (_plan(**{"camera.look_at": [0.0, 0.0, 3.0]}), SCENE,
                                  ["plan.camera does not see the receiver", "no pixel ray", "[0, 0, 3] m"]),
    "top rows above the horizon": (_plan(**{"camera.look_at": [0.0, 5.0, 0.3]}), SCENE,
                                   ["plan.camera:", "look above the receiver's horizon", "focal_length_m"]),
    "fiducial outside the frame": (_plan(fiducials_st_m=[[-0.4, -0.4], [5.0, 0.0]]), SCENE,
                                   ["plan.fiducials_st_m[1] = [5, 0] m", f"outside the {NX} x {NY} px frame"]),
    "fiducial hidden by an occluder": (_plan(fiducials_st_m=[[-0.4, -0.4], HIDDEN_ST_M]), SHADOWED_SCENE,
                                       ["plan.fiducials_st_m[1] =", "hidden from the camera by an occluder"]),
    "bit depth 20": (_plan(**{"sensor.bit_depth": 20}), SCENE,
                     ["plan.sensor.bit_depth must be an integer from 1 to 16 bits", "got 20"]),
    "bit depth 0": (_plan(**{"sensor.bit_depth": 0}), SCENE,
                    ["plan.sensor.bit_depth must be an integer from 1 to 16 bits", "got 0"]),
    "white level above 2^bits - 1": (_plan(**{"sensor.white_level_dn": 4096}), SCENE,
                                     ["plan.sensor.white_level_dn must be <= 4095 DN", "got 4096"]),
    "odd resolution": (_plan(**{"camera.resolution": [NX + 1, NY]}), SCENE,
                       ["plan.camera.resolution[0] must be even", f"got {NX + 1} px"]),
    "resolution below the minimum": (_plan(**{"camera.resolution": [20, NY]}), SCENE,
                                     ["plan.camera.resolution[0] must be an integer >= 22 px, got 20"]),
    "unknown plan key": (_plan(colour="red"), SCENE, ['plan: unknown key "colour"', "allowed keys:"]),
    "light tilt of a point light": (_plan(series={"light_tilt": {"angles_deg": [15.0]}}), POINT_SCENE,
                                    ["plan.series.light_tilt", "point light"]),
    "light moved behind the receiver": (_plan(series={"light_distance": {"offsets_m": [0.5, -1.5]}}), SCENE,
                                        ["plan.series.light_distance value -1.5 m", "the light's centre is -0.5 m",
                                         "must be in front of the receiver"]),
    "light in the camera's view": (_plan(**{"camera.position": [0.0, -0.3, 2.0], "camera.look_at": [0.0, 0.0, 0.0]}),
                                   SCENE, ["plan.camera: the light hides the receiver from", "pixels"]),
}


def _assert_refused(tmp_path, status, out, err, fragments):
    assert (status, out) == (2, "")
    assert len(err.splitlines()) == 1 and err.startswith("shadowfit: error: "), err
    for fragment in fragments:
        assert fragment in err, (fragment, err)
    assert not (tmp_path / "capture").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["inputs"]  # no .capture.partial-* sibling


@pytest.mark.parametrize("case", sorted(BAD_PLANS))
def test_bad_plan_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, case):
    plan, scene, fragments = BAD_PLANS[case]
    status, out, err = _synth(tmp_path, capsys, plan=plan, scene=scene)
    _assert_refused(tmp_path, status, out, err, fragments)


def _inputs(tmp_path):
    inputs = tmp_path / "inputs"
    inputs.mkdir()
    return _write_json(inputs / "scene.json", SCENE), _write_json(inputs / "plan.json", PLAN)


# case -> (argv builder taking (scene, plan, inputs folder), message fragments)
BAD_ARGUMENTS = {
    "invalid JSON in the plan": (
        lambda scene, plan, d: [scene, "--plan", _text(d / "bad.json", '{\n  "camera": ,\n}')],
        ["bad.json: invalid JSON at line 2, column 13"]),
    "missing plan file": (lambda scene, plan, d: [scene, "--plan", d / "nope.json"],
                          ["plan file not found:", "nope.json"]),
    "scene and --default": (lambda scene, plan, d: [scene, "--default", "--plan", plan],
                            ["give either SCENE.json or --default, not both"]),
    "neither scene nor --default": (lambda scene, plan, d: ["--plan", plan],
                                    ["a scene is required: give SCENE.json or --default"]),
    "scene without --plan": (lambda scene, plan, d: [scene], ["--plan PLAN.json is required with SCENE.json"]),
    "seed 2^32": (lambda scene, plan, d: [scene, "--plan", plan, "--seed", str(2**32)],
                  ["--seed must be an integer in [0, 2^32), got '4294967296'"]),
    "seed negative": (lambda scene, plan, d: [scene, "--plan", plan, "--seed=-1"],
                      ["--seed must be an integer in [0, 2^32), got '-1'"]),
    "seed not an integer": (lambda scene, plan, d: [scene, "--plan", plan, "--seed", "1.5"],
                            ["--seed must be an integer in [0, 2^32), got '1.5'"]),
    "--default with a bad --plan": (
        lambda scene, plan, d: ["--default", "--plan", _write_json(d / "bad.json", _plan(exposures_s=[-1]))],
        ["bad.json: plan.exposures_s[0] must be > 0 s, got -1"]),
    "--default with a missing --plan": (lambda scene, plan, d: ["--default", "--plan", d / "nope.json"],
                                        ["plan file not found:", "nope.json"]),
    "bad scene": (lambda scene, plan, d: [_write_json(d / "bad_scene.json", {"receiver": {"albedo": 0.8}}),
                                          "--plan", plan], ["bad_scene.json:", "light is required"]),
}


def _text(path, text):
    path.write_text(text)
    return path


@pytest.mark.parametrize("case", sorted(BAD_ARGUMENTS))
def test_bad_arguments_exit_2_with_one_line_and_write_nothing(tmp_path, capsys, case):
    make_args, fragments = BAD_ARGUMENTS[case]
    scene, plan = _inputs(tmp_path)
    status, out, err = _run(capsys, "synth", *make_args(scene, plan, tmp_path / "inputs"), "-o", tmp_path / "capture")
    _assert_refused(tmp_path, status, out, err, fragments)


def test_output_is_required(tmp_path, capsys):
    scene, plan = _inputs(tmp_path)
    status, out, err = _run(capsys, "synth", scene, "--plan", plan)
    assert (status, out) == (2, "")
    assert err == "shadowfit: error: the following arguments are required: -o/--output\n"


# --- help ----------------------------------------------------------------------------------


def test_help_names_the_files_and_the_format_document(capsys):
    assert main(["synth", "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: shadowfit synth")
    for text in ("capture.json", "truth.json", "docs/capture.md", "frames/frame_NNN.dng", "--force", "--tiff",
                 "--seed", "--default", "byte-identical"):
        assert text in out, text
