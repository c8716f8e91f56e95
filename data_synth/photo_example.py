"""The shipped "your own photos" example: a folder of RAW photos and a tape-measured SETUP.json.

``write_photo_example(directory)`` photographs the embedded example scene and plan
(``data_synth/data/photo_example_scene.json``, ``photo_example_plan.json``: a rect panel light,
a grey receiver with a reference patch and seven printed ArUco markers, a black plate casting a
soft shadow, a realistic sensor with PRNU, fixed-offset and dark-current hot pixels, a bracket
at the base pose and a light-distance step) through data_synth's supersampled path, and lays
it out as a photographer's folder:

    DIR/photos/DSC_0001.NEF.dng ...   the frames, as DNGs with the EXIF a real camera writes
                                       (make and model, exposure as a rational, ISO, f-number,
                                       focal length, focal-plane resolution, date and time)
    DIR/photos/DSC_0101.dng ...       lens-capped dark frames
    DIR/photos/CAL_0001.dng ...       the printed calibration board from six tilted views, through
                                       the same lens (its barrel distortion, plan camera.distortion)
    DIR/SETUP.json                     what a tape measure gives (formats/setup_file.py): no
                                       pixel positions, no gain, no responsivity, no distortion
    DIR/truth.json                     every true value, for comparisons only

The frames are those of ``shadowfit synth``; only their container is rewritten with the
camera's EXIF (the same mosaic, levels and CFA pattern).
"""

from __future__ import annotations

import copy
import dataclasses
import datetime
import fractions
import json
import shutil
import tempfile
from pathlib import Path

from data_synth.capture import dng_metadata, prepare, write_capture
from data_synth.dng import write_dng
from data_synth.plan import plan_from_dict
from formats.scene_file import scene_from_dict

DATA = Path(__file__).resolve().parent / "data"
SCENE_PATH = DATA / "photo_example_scene.json"
PLAN_PATH = DATA / "photo_example_plan.json"
CAMERA_MAKE, CAMERA_MODEL = "NIKON CORPORATION", "NIKON D5100"
LENS_MODEL = "shadowfit synthetic 0.75 mm"
FIRST_SHOT = datetime.datetime(2026, 12, 20, 14, 30, 0)  # camera-local time of the first frame
SECONDS_BETWEEN_SHOTS = 7
SERIES_LABEL = {"base": "base", "light_distance": "light_distance"}
# The calibration board for a 256 x 192 px camera: 4 x 3 markers of 0.07 m (cells of 3 to 5 px in the
# views; data_synth.calibration_photos' default 0.04 m board is for full-size sensors).
BOARD = {"columns": 4, "rows": 3, "side_m": 0.07, "pitch_m": 0.1}
LENS_MODEL_FIT = "radial2"


def example_inputs() -> tuple[dict, dict]:
    """(scene dict, plan dict) of the example."""
    return (json.loads(SCENE_PATH.read_text(encoding="utf-8")), json.loads(PLAN_PATH.read_text(encoding="utf-8")))


def write_photo_example(directory, seed: int = 0, force: bool = False) -> Path:
    """Write the example folder (see the module docstring); returns it."""
    directory = Path(directory)
    if directory.exists() and not force:
        raise FileExistsError(f"-o/--output {directory} exists (give --force to replace it)")
    scene_data, plan_data = example_inputs()
    setup = prepare(scene_from_dict(copy.deepcopy(scene_data))[0], plan_from_dict(copy.deepcopy(plan_data)))
    directory.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
    try:
        capture_dir = write_capture(staging / "capture", setup, seed=seed, plan_data=plan_data, force=True)
        capture = json.loads((capture_dir / "capture.json").read_text())
        truth = json.loads((capture_dir / "truth.json").read_text())
        photos = staging / "photos"
        photos.mkdir()
        names, shot = {}, 0
        for k, frame in enumerate(capture["frames"]):
            names[k] = f"DSC_{k + 1:04d}.dng"
            _rewrite(capture_dir / frame["file"], photos / names[k], setup, frame["exposure_time_s"], plan_data, shot)
            shot += 1
        dark_names = []
        for k, frame in enumerate(capture.get("dark_frames", [])):
            name = f"DSC_{101 + k:04d}.dng"
            _rewrite(capture_dir / frame["file"], photos / name, setup, frame["exposure_time_s"], plan_data, shot)
            dark_names.append(name)
            shot += 1
        from data_synth.calibration_photos import calibration_board_layout, write_calibration_photos  # it uses this module's EXIF

        board = calibration_board_layout(**BOARD)
        calibration = write_calibration_photos(staging / "calibration", setup.plan, board, seed=seed)
        for name in calibration.files:
            (staging / "calibration" / name).rename(photos / name)
        shutil.rmtree(staging / "calibration")
        setup_doc = _setup_document(scene_data, plan_data, capture, names, dark_names)
        setup_doc["lens"] = {"calibration_photos": list(calibration.files), "board": board.to_dict(),
                             "model": LENS_MODEL_FIT}
        (staging / "SETUP.json").write_text(json.dumps(setup_doc, indent=2) + "\n", encoding="utf-8")
        (staging / "truth.json").write_text(json.dumps(truth, indent=2) + "\n", encoding="utf-8")
        shutil.rmtree(capture_dir)
        if directory.exists():
            shutil.rmtree(directory)
        staging.rename(directory)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return directory


def _rewrite(source: Path, target: Path, setup, exposure_s: float, plan_data: dict, shot: int) -> None:
    """The frame's mosaic again, in a DNG with the EXIF of a real camera."""
    from formats.raw_metadata import read_raw_mosaic

    mosaic, _ = read_raw_mosaic(source)
    camera = plan_data["camera"]
    nx, ny = camera["resolution"]
    width, height = camera["sensor_size_m"]
    when = FIRST_SHOT + datetime.timedelta(seconds=SECONDS_BETWEEN_SHOTS * shot)
    metadata = dataclasses.replace(
        dng_metadata(setup, float(exposure_s)),
        exposure_time_s=fractions.Fraction(exposure_s).limit_denominator(1_000_000),
        make=CAMERA_MAKE, model=CAMERA_MODEL, unique_camera_model=f"{CAMERA_MAKE} {CAMERA_MODEL}",
        f_number=float(setup.plan.sensor.f_number), focal_length_m=float(camera["focal_length_m"]),
        focal_plane_resolution_px_per_m=(nx / width, ny / height), exposure_program=1,
        datetime_original=when.isoformat(timespec="seconds"), lens_model=LENS_MODEL)
    write_dng(target, mosaic, metadata)


def _setup_document(scene_data, plan_data, capture, names, dark_names) -> dict:
    """SETUP.json as the photographer writes it: the nominal geometry, the markers, which photo is which."""
    poses = []
    for p, pose in enumerate(capture["poses"]):
        photos = [names[k] for k, f in enumerate(capture["frames"]) if f["pose"] == p]
        entry = {"series": pose["series"], "value": pose["value"], "photos": photos,
                 "exposures_s": [f["exposure_time_s"] for f in capture["frames"] if f["pose"] == p]}
        if pose["series"] == "light_distance":
            entry["light"] = {"center": pose["scene"]["light"]["center"]}
        poses.append(entry)
    scene = copy.deepcopy(capture["scene"])
    return {
        "format_version": 1, "kind": "shadowfit.setup",
        "description": "Example: a 0.5 m panel light photographed at two distances with a printed marker sheet",
        "scene": scene, "unknown": capture["unknown"], "markers": plan_data["markers"],
        "optics": {"relative_illumination": capture["optics"]["relative_illumination"]},

        "poses": poses, "dark_photos": dark_names,
    }
