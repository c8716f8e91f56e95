"""SETUP.json (formats/setup_file.py): a valid set-up, and one line naming the field for each bad one."""

from __future__ import annotations

import copy
import json

import pytest

from formats.setup_file import SetupError, load_setup, setup_from_dict

SETUP = {
    "format_version": 1, "kind": "shadowfit.setup",
    "scene": {"light": {"shape": "rect", "center": [0.0, 0.0, 1.0], "normal": [0.0, 0.0, -1.0],
                        "u_axis": [1.0, 0.0, 0.0], "size": [0.5, 0.5], "radiance": None},
              "receiver": {"albedo": None, "patches": [{"center": [0.0, 0.0], "size": [0.2, 0.2], "albedo": 0.95}]}},
    "markers": {"dictionary": "DICT_4X4_50", "side_m": 0.15, "black_albedo": 0.04,
                "placements": [{"id": 0, "center_st_m": [-0.4, -0.3]}, {"id": 1, "center_st_m": [0.4, -0.3]}]},
    "poses": [{"photos": ["a.dng", "b.dng"], "exposures_s": [0.001, 0.002]},
              {"series": "light_distance", "value": 0.5, "photos": ["c.dng"], "light": {"center": [0.0, 0.0, 1.5]}}],
    "dark_photos": ["d.dng"],
}


def test_a_valid_setup():
    setup = setup_from_dict(copy.deepcopy(SETUP))
    assert setup.unknown == ("light.radiance", "light.size", "receiver.albedo")
    assert setup.scene["light"]["size"] is None and setup.scene["light"]["radiance"] is None  # unknown: nulled
    assert setup.poses[1].scene["light"]["center"] == [0.0, 0.0, 1.5]
    assert setup.poses[0].exposures_s == (0.001, 0.002) and setup.poses[1].series == "light_distance"
    assert setup.dark_photos == ("d.dng",)


def _edit(path, value):
    data = copy.deepcopy(SETUP)
    *parents, last = path
    target = data
    for key in parents:
        target = target[key]
    if value is KeyError:
        del target[last]
    else:
        target[last] = value
    return data


@pytest.mark.parametrize("path, value, message", [
    (("poses",), [], "setup.poses is empty"),
    (("poses", 0, "photos", 1), "a.dng", 'setup.poses[0].photos[1] = "a.dng" is listed twice'),
    (("poses", 0, "photos", 0), "dir/a.dng", "setup.poses[0].photos[0] must be a file name"),
    (("poses", 0, "exposures_s"), [0.001], "setup.poses[0].exposures_s has 1 entries for 2 photos"),
    (("poses", 0, "exposures_s", 1), -1.0, "setup.poses[0].exposures_s[1] must be > 0 s"),
    (("poses", 1, "series"), "zoom", "setup.poses[1].series must be one of"),
    (("poses", 1, "value"), None, "setup.poses[1].value must be a number [m]"),
    (("poses", 1, "light"), {"radiance": 5.0}, "setup.poses[1].light.radiance is unknown"),
    (("unknown",), ["light.radius"], "light.radius is not a field of a rect light"),
    (("unknown",), ["light.colour"], "setup.unknown[0] must be one of"),
    (("markers", "dictionary"), "DICT_9X9", "setup.markers.dictionary"),
    (("sensor",), {"gain_e_per_dn": 1.5}, "give gain_e_per_dn and read_noise_e together"),
    (("sensor",), {"responsivity": [1.0, 2.0]}, "setup.sensor.responsivity"),
    (("camera",), {"focal_length_m": 0.0}, "setup.camera.focal_length_m must be > 0 m"),
    (("optics",), {"relative_illumination": "cos3"}, "setup.optics.relative_illumination must be one of"),
    (("scene", "light", "normal"), [0.0, 0.0, 0.0], "setup.scene"),
    (("kind",), "shadowfit.capture", 'setup.kind must be "shadowfit.setup"'),
    (("markers",), KeyError, "markers"),
    (("lens",), {"calibration_photos": ["e.dng"]}, "setup.lens.board is required for a lens calibration"),
    (("lens",), {"calibration_photos": [], "board": SETUP["markers"]}, "setup.lens.calibration_photos is empty"),
    (("lens",), {"calibration_photos": ["a.dng"], "board": SETUP["markers"]},
     'setup.lens.calibration_photos[0] = "a.dng" is listed twice'),
    (("lens",), {"calibration_photos": ["e.dng"], "board": SETUP["markers"], "model": "fisheye"},
     "setup.lens.model must be one of none, radial1, radial2, radial3, radial2_tangential"),
    (("lens",), {"calibration_photos": ["e.dng"], "board": {"dictionary": "DICT_9X9"}}, "setup.lens.board"),
    (("lens",), {"distortion": {"k1": "big"}}, "setup.lens.distortion.k1 must be a finite number [1]"),
    (("lens",), {"distortion": {"k4": 0.1}}, "setup.lens.distortion"),
    (("lens",), {"distortion": {"k1": 0.1}, "board": SETUP["markers"]}, "give either distortion"),
    (("lens",), {"focal": 1.0}, "setup.lens"),
])
def test_bad_setups_are_one_line(path, value, message):
    with pytest.raises(SetupError) as error:
        setup_from_dict(_edit(path, value))
    assert message in str(error.value) and "\n" not in str(error.value), str(error.value)


def test_lens_sections():
    calibrated = setup_from_dict(_edit(("lens",), {"calibration_photos": ["e.dng", "f.dng"], "board": SETUP["markers"]}))
    assert calibrated.lens["calibration_photos"] == ("e.dng", "f.dng") and calibrated.lens["model"] == "radial2"
    known = setup_from_dict(_edit(("lens",), {"distortion": {"k1": -0.1}}))
    assert known.lens == {"distortion": {"k1": -0.1, "k2": 0.0, "p1": 0.0, "p2": 0.0, "k3": 0.0}}
    assert setup_from_dict(copy.deepcopy(SETUP)).lens == {}


def test_load_setup_names_the_file(tmp_path):
    path = tmp_path / "SETUP.json"
    path.write_text(json.dumps(_edit(("poses",), [])))
    with pytest.raises(SetupError, match=r"SETUP.json: setup.poses is empty"):
        load_setup(path)
    path.write_text("{not json")
    with pytest.raises(SetupError, match="invalid JSON"):
        load_setup(path)
