"""Fits with an unknown absolute responsivity (sensor.responsivity null): camera units.

The captures are tests/fit/realistic.py's (supersampled footprints, a reference patch, an occluder
and its penumbra in view, hot pixels and dark frames), written with the spectral responsivity of
data_synth's camera model and then loaded with capture.json's responsivity set to null: the fitter
must find the channels' ratios in the frames and report the green channel's C_G = k_G L / g
[DN/s], which truth.json's responsivity and gain give independently.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import shutil

import numpy as np
import pytest

from fit import camera_units, fit_capture, load_capture
from fit.capture_file import CaptureError
from fit.outliers import OutlierError
from fit.result_file import in_camera_units, result_document
from render.bayer import cfa_channels
from tests.fit import realistic
from tests.fit.synthetic import noise_free, write


def _null_responsivity(directory, target):
    shutil.copytree(directory, target)
    document = json.loads((target / "capture.json").read_text())
    document["sensor"]["responsivity"] = None
    (target / "capture.json").write_text(json.dumps(document))
    return target


def _true_ratio(truth):
    k = np.asarray(truth["sensor"]["responsivity"])
    return k / k[1]


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    root = tmp_path_factory.mktemp("camera-units")
    directory = write(root / "known", seed=4, scene=realistic.scene(), plan=realistic.PLANS["supersampled"])
    truth = json.loads((directory / "truth.json").read_text())
    unknown = _null_responsivity(directory, root / "unknown")
    return {"known": directory, "unknown": unknown, "truth": truth, "root": root}


def test_channel_balance_of_noise_free_frames_is_the_true_ratio(captures):
    # Each value its expected DN (the same rendering, no noise): the estimator's own bias.
    loaded = load_capture(captures["unknown"])
    clean = noise_free(loaded, seed=4, scene=realistic.scene(), plan=realistic.PLANS["supersampled"])
    balance = camera_units.channel_balance(clean.signal, clean.usable, "RGGB", float(clean.sensor.gain))
    true = _true_ratio(captures["truth"])
    bias = (balance.ratio - true)[[0, 2]] / loaded.camera_units.standard_error[[0, 2]]
    assert np.all(np.abs(bias) < 0.3), bias
    assert np.all(np.abs(balance.ratio / true - 1.0) < 2e-4), balance.ratio / true


def test_channel_balance_of_noisy_frames_within_its_error(captures):
    loaded = load_capture(captures["unknown"])
    balance, true = loaded.camera_units, _true_ratio(captures["truth"])
    pulls = (balance.ratio - true)[[0, 2]] / balance.standard_error[[0, 2]]
    assert np.all(np.abs(pulls) < 3.0), pulls
    assert balance.ratio[1] == 1.0 and balance.standard_error[1] == 0.0
    # the loader fits with k_c = g b_c
    k = float(loaded.sensor.gain) * balance.ratio
    np.testing.assert_allclose(np.asarray(loaded.sensor.responsivity), k)


def test_camera_units_fit_recovers_camera_radiance_and_the_absolute_geometry(captures):
    truth = captures["truth"]
    loaded = load_capture(captures["unknown"])
    result = fit_capture(loaded, realistic.FREE)
    assert result.converged and result.model_mismatch is None
    document = result_document(result, "unknown", truth)
    in_camera_units(document, loaded.camera_units, truth)
    radiance = document["parameters"]["radiance"]
    assert radiance["unit"] == "DN/s" and radiance["camera_units"]
    true = camera_units.true_camera_radiance(truth, truth["scene"]["light"]["radiance"])
    assert radiance["true"] == [true[1]]
    assert abs(radiance["pull"][0]) < 3.0, radiance
    per_channel = document["camera_units"]["radiance"]
    assert np.all(np.abs(per_channel["pull"]) < 3.0), per_channel
    for name in ("size", "albedo"):  # fitted absolutely, as with a known responsivity
        assert np.all(np.abs(document["parameters"][name]["pull"]) < 3.0), document["parameters"][name]
    # the same data with the true responsivity: the geometry agrees to a small part of its error
    known = fit_capture(load_capture(captures["known"]), realistic.FREE)
    for name in ("size", "albedo"):
        shift = (result.values[name] - known.values[name]) / known.standard_errors[name]
        assert np.all(np.abs(shift) < 0.5), (name, shift)
    # and C_G is the known fit's radiance times k_G / g, within a small part of its error
    known_sensor = load_capture(captures["known"]).sensor
    expected = known.values["radiance"][0] * float(np.asarray(known_sensor.responsivity)[1]) / float(known_sensor.gain)
    assert abs(result.values["radiance"][0] - expected) < 0.5 * result.standard_errors["radiance"][0]


def test_without_the_channel_balance_the_fit_does_not_describe_the_data(captures):
    # Switch the measured balance off (every channel as green): the model is then wrong by
    # 14 % (R) and 45 % (B), and the fit must say so.
    loaded = load_capture(captures["unknown"])
    channel = cfa_channels("RGGB", loaded.signal.shape[1:])
    flat = dataclasses.replace(loaded, response=loaded.response / loaded.camera_units.ratio[channel])
    with pytest.raises(OutlierError, match="the model does not describe these frames"):
        fit_capture(flat, realistic.FREE)


def test_transfer_scale_from_a_light_of_known_radiance(captures, tmp_path):
    # Target: the same camera and settings, a light of 40 W/(m^2 sr) (unknown to the fit).
    scene = realistic.scene()
    scene["light"]["radiance"] = 40.0
    plan = copy.deepcopy(realistic.PLANS["supersampled"])
    plan["exposures_s"] = [t * 2.5 for t in plan["exposures_s"]]
    plan["dark_frames"] = [plan["exposures_s"][0], plan["exposures_s"][-1]]
    target_dir = _null_responsivity(write(tmp_path / "target-known", seed=5, scene=scene, plan=plan),
                                    tmp_path / "target")
    documents = {}
    for label, directory in (("reference", captures["unknown"]), ("target", target_dir)):
        loaded = load_capture(directory)
        document = result_document(fit_capture(loaded, realistic.FREE), label)
        in_camera_units(document, loaded.camera_units, None)
        documents[label] = document
    transferred = camera_units.transfer_scale(documents["reference"], 100.0, documents["target"])
    radiance = transferred["radiance"]
    assert abs(radiance["mean"] - 40.0) < 3.0 * radiance["mean_standard_error"], radiance
    assert np.all(np.abs(np.asarray(radiance["value"]) - 40.0) < 3.0 * np.asarray(radiance["standard_error"]))
    with pytest.raises(ValueError, match="not a camera-units fit"):
        camera_units.transfer_scale({"parameters": {}}, 100.0, documents["target"])
    with pytest.raises(ValueError, match="must be > 0 W"):
        camera_units.transfer_scale(documents["reference"], -1.0, documents["target"])


@pytest.mark.parametrize("value", [[1.0, 2.0], [1.0, -2.0, 3.0], "k", [1.0, float("nan"), 2.0]])
def test_a_malformed_responsivity_is_one_line(captures, tmp_path, value):
    target = _null_responsivity(captures["known"], tmp_path / "bad")
    document = json.loads((target / "capture.json").read_text())
    document["sensor"]["responsivity"] = value
    (target / "capture.json").write_text(json.dumps(document))
    with pytest.raises(CaptureError, match=r"sensor.responsivity must be three numbers > 0") as error:
        load_capture(target)
    assert "\n" not in str(error.value)


def test_frames_too_dark_for_the_balance_are_one_line(tmp_path):
    plan = copy.deepcopy(realistic.PLANS["supersampled"])
    plan["exposures_s"] = [1e-6, 2e-6]
    plan["dark_frames"] = [1e-6, 2e-6]
    target = _null_responsivity(write(tmp_path / "dark-known", seed=1, scene=realistic.scene(), plan=plan),
                                tmp_path / "dark")
    with pytest.raises(CaptureError, match=r"sensor.responsivity is null: the channel balance needs") as error:
        load_capture(target)
    assert "\n" not in str(error.value)
