"""Tiny synthetic captures for the batch tests, and the comparison of two RESULT files.

32 x 24 px, two exposures, rendered on data_synth's centre path (fast to write; the fit's model is
the footprint one, so it is not an inverse crime either way). Two fit structures: a rect light
(radiance, size, albedo) and a disk light (radiance, radius, albedo).
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np

from tests.fit.synthetic import PLAN, SCENE, write

NX, NY = 32, 24  # px
DISK = {"shape": "disk", "center": [0.0, 0.0, 1.0], "normal": [0.0, 0.0, -1.0], "radius": 0.3, "radiance": 100.0}
RELATIVE = 1e-12  # [1]: "the same values" between a batch's RESULT.json and shadowfit fit's
ABSOLUTE = 1e-15  # numbers this close to each other are equal (correlations of exactly 0, say)
VOLATILE = ("provenance", "timings_s")  # keys that record when and how long, not what was fitted


def plan() -> dict:
    out = copy.deepcopy(PLAN)
    pitch = 4.8e-6 * 96 / NX  # the field of view of tests/fit/synthetic.py's camera
    out["camera"].update(sensor_size_m=[NX * pitch, NY * pitch], resolution=[NX, NY])
    area = (NX / 96) ** 2  # smaller pixels: longer exposures for the same signal
    out["exposures_s"] = [t * area for t in (0.002, 0.008)]
    out["rendering"] = {"path": "center"}
    return out


def write_rect(directory, seed: int) -> Path:
    return write(directory, seed=seed, plan=plan())


def write_disk(directory, seed: int) -> Path:
    scene = copy.deepcopy(SCENE)
    scene["light"] = copy.deepcopy(DISK)
    return write(directory, seed=seed, scene=scene, plan=plan())


def corrupt(directory) -> Path:
    """Truncate the capture's first frame to 2000 bytes (a DNG cut short in a copy)."""
    frame = sorted((Path(directory) / "frames").glob("*.dng"))[0]
    frame.write_bytes(frame.read_bytes()[:2000])
    return frame


def assert_same_result(batch_json, fit_json, relative: float = RELATIVE) -> None:
    """Two RESULT.json files (and their RESULT.npz) hold the same fit: every number within
    ``relative`` (of the larger magnitude), everything else equal; provenance and timings aside."""
    a, b = (json.loads(Path(p).read_text()) for p in (batch_json, fit_json))
    for key in VOLATILE:
        a.pop(key), b.pop(key)
    _same(a, b, relative, "RESULT")
    with np.load(Path(batch_json).with_suffix(".npz")) as x, np.load(Path(fit_json).with_suffix(".npz")) as y:
        assert sorted(x.files) == sorted(y.files)
        for name in x.files:
            tolerance = relative if x[name].dtype == np.float64 else 4 * float(np.finfo(np.float32).eps)
            np.testing.assert_allclose(x[name], y[name], rtol=tolerance, atol=0, err_msg=name)


def _same(a, b, relative, where) -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), (where, sorted(a), sorted(b))
        for key in a:
            _same(a[key], b[key], relative, f"{where}.{key}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b)):
            _same(x, y, relative, f"{where}[{k}]")
    elif isinstance(a, float) and not isinstance(a, bool):
        assert isinstance(b, (int, float)), where
        assert math.isclose(a, b, rel_tol=relative, abs_tol=ABSOLUTE), (where, a, b)
    else:
        assert a == b, (where, a, b)
