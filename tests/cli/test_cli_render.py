"""``shadowfit render``: outputs, grid convention, errors (shadowfit.cli)."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import render
import shadowfit.cli
from shadowfit.cli import main
from formats.scene_file import load_scene

REPO = Path(__file__).resolve().parents[2]
INTENSITY = 12.5  # W/sr
LAMP = np.array([0.3, -0.2, 1.0])  # m, off-centre so that a transposed grid would show
ALBEDO, PATCH_ALBEDO = 0.8, 0.95


def _point_scene(**top):
    return {"light": {"shape": "point", "position": LAMP.tolist(), "intensity": INTENSITY},
            "receiver": {"albedo": ALBEDO,
                         "patches": [{"center": [-0.5, 0.5], "size": [0.5, 0.5], "albedo": PATCH_ALBEDO}]},
            "grid": {"x_range": [-1.0, 1.0], "y_range": [-0.5, 1.5], "n": [8, 5]}, **top}


def _write_scene(folder, data, name="scene.json"):
    path = folder / name
    path.write_text(json.dumps(data))
    return path


def _point_irradiance(points):
    """Closed form E = I cos(theta) / d^2 [W/m^2] on the plane z = 0 under the lamp."""
    offset = LAMP - points
    distance = np.linalg.norm(offset, axis=-1)
    return INTENSITY * offset[..., 2] / distance**3


def _run(capsys, *argv):
    status = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return status, out, err


# --- success -----------------------------------------------------------------------


def test_grid_render_writes_named_arrays_with_the_grid_convention(tmp_path, capsys):
    scene = _write_scene(tmp_path, _point_scene())
    status, out, err = _run(capsys, "render", scene, "-o", tmp_path / "out.npz")
    assert (status, err) == (0, "")
    with np.load(tmp_path / "out.npz") as result:
        assert sorted(result.files) == ["irradiance", "points", "radiance", "x", "y"]
        points, x, y = result["points"], result["x"], result["y"]
        irradiance, radiance = result["irradiance"], result["radiance"]
    assert points.shape == (5, 8, 3) and irradiance.shape == radiance.shape == (5, 8)
    assert x.shape == (8,) and y.shape == (5,) and irradiance.dtype == np.float64
    np.testing.assert_allclose(x, -1.0 + (np.arange(8) + 0.5) * 2.0 / 8, rtol=0, atol=1e-15)
    np.testing.assert_allclose(y, -0.5 + (np.arange(5) + 0.5) * 2.0 / 5, rtol=0, atol=1e-15)
    for j in range(5):
        for i in range(8):
            np.testing.assert_allclose(points[j, i], [x[i], y[j], 0.0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(irradiance, _point_irradiance(points), rtol=1e-12)
    brightest = np.unravel_index(np.argmax(irradiance), irradiance.shape)
    assert brightest == (0, 5)  # (j, i) of the cell centre (0.375, -0.3) nearest the lamp's foot (0.3, -0.2)
    in_patch = (np.abs(points[..., 0] + 0.5) <= 0.25) & (np.abs(points[..., 1] - 0.5) <= 0.25)
    assert in_patch.any() and not in_patch.all()
    rho = np.where(in_patch, PATCH_ALBEDO, ALBEDO)
    np.testing.assert_allclose(radiance, rho / np.pi * irradiance, rtol=1e-12)
    assert str(tmp_path / "out.npz") in out and "irradiance E min" in out and out.count("\n") == 1


def test_default_scene(tmp_path, capsys):
    status, out, _ = _run(capsys, "render", "--default", "-o", tmp_path / "default.npz")
    assert status == 0 and "128 x 128 points" in out
    with np.load(tmp_path / "default.npz") as result:
        irradiance = result["irradiance"]
    assert irradiance.shape == (128, 128)
    # the light is centred above the origin, which is the corner shared by the 4 central cells
    np.testing.assert_allclose(irradiance[63:65, 63:65], irradiance.max(), rtol=1e-12)


def test_grid_option_overrides_the_scene_grid(tmp_path, capsys):
    scene = _write_scene(tmp_path, _point_scene())
    assert _run(capsys, "render", scene, "-o", tmp_path / "out.npz", "--grid", -1, 1, 0, 2, 3, 4)[0] == 0
    with np.load(tmp_path / "out.npz") as result:
        assert result["points"].shape == (4, 3, 3)
        np.testing.assert_allclose(result["x"], [-2 / 3, 0, 2 / 3], atol=1e-15)
        np.testing.assert_allclose(result["y"], [0.25, 0.75, 1.25, 1.75], atol=1e-15)


def test_points_file_keeps_its_shape(tmp_path, capsys):
    points = np.zeros((2, 4, 3))
    points[..., 0] = np.linspace(-1, 1, 8).reshape(2, 4)
    np.save(tmp_path / "points.npy", points)
    scene = _write_scene(tmp_path, _point_scene())
    status, _, _ = _run(capsys, "render", scene, "--points", tmp_path / "points.npy", "-o", tmp_path / "out.npz")
    assert status == 0
    with np.load(tmp_path / "out.npz") as result:
        assert sorted(result.files) == ["irradiance", "points", "radiance"]
        np.testing.assert_array_equal(result["points"], points)
        np.testing.assert_allclose(result["irradiance"], _point_irradiance(points), rtol=1e-12)


def test_float32(tmp_path, capsys):
    scene = _write_scene(tmp_path, _point_scene())
    assert _run(capsys, "render", scene, "-o", tmp_path / "out.npz", "--dtype", "float32")[0] == 0
    with np.load(tmp_path / "out.npz") as result:
        assert {result[name].dtype for name in result.files} == {np.dtype(np.float32)}
        np.testing.assert_allclose(result["irradiance"], _point_irradiance(result["points"].astype(float)), rtol=1e-5)


def test_png_is_written(tmp_path, capsys):
    scene = _write_scene(tmp_path, _point_scene())
    status, out, _ = _run(capsys, "render", scene, "-o", tmp_path / "out.npz", "--png", tmp_path / "out.png")
    assert status == 0 and "out.png" in out
    assert (tmp_path / "out.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.npz", "out.png", "scene.json"]


def test_existing_output_is_replaced(tmp_path, capsys):
    (tmp_path / "out.npz").write_bytes(b"old")
    scene = _write_scene(tmp_path, _point_scene())
    assert _run(capsys, "render", scene, "-o", tmp_path / "out.npz", "--grid", -1, 1, -1, 1, 2, 2)[0] == 0
    with np.load(tmp_path / "out.npz") as result:
        assert result["irradiance"].shape == (2, 2)


def test_help_runs_as_a_module():
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    result = subprocess.run([sys.executable, "-m", "shadowfit", "render", "--help"], cwd=REPO, env=env,
                            capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 0, result.stderr
    for text in ("--grid X0 X1 Y0 Y1 NX NY", "--points P.npy", "--png OUT.png", "--dtype", "--default",
                 "W/(m^2 sr)", "W/m^2", "[m]"):
        assert text in result.stdout


def test_help_returns_zero(capsys):
    assert main(["render", "--help"]) == 0
    assert "usage: shadowfit render" in capsys.readouterr().out


# --- errors ------------------------------------------------------------------------


def _bad_npy(folder):
    (folder / "points.npy").write_bytes(b"not an npy file")
    return folder / "points.npy"


def _write_text(path, text):
    path.write_text(text)
    return path


def _npy(folder, array):
    np.save(folder / "points.npy", array)
    return folder / "points.npy"


SCENE = "SCENE"  # placeholder for a valid scene file in the case table
ERRORS = {
    "bad scene": (lambda d: [_write_scene(d, _point_scene(light={"shape": "rect", "center": [0, 0, 1],
                  "normal": [0, 0, -1], "u_axis": [1, 0, 0], "size": [-0.01, 1], "radiance": 1}))],
                  "light.size[0] must be > 0 m, got -0.01"),
    "missing scene file": (lambda d: [d / "nope.json"], "scene file not found"),
    "malformed JSON": (lambda d: [_write_text(d / "scene.json", "{\n oops")],
                       "invalid JSON at line 2, column 2"),
    "solid angle needs a rect": (lambda d: [SCENE, "--method", "mc-solid-angle"],
                                 "--method mc-solid-angle needs a rect light, got a PointLight"),
    "unknown method": (lambda d: [SCENE, "--method", "magic"], "invalid choice: 'magic'"),
    "samples not positive": (lambda d: [SCENE, "--method", "mc-uniform", "--samples", "0"],
                             "--samples must be a positive integer, got '0'"),
    "seed not an integer": (lambda d: [SCENE, "--seed", "x"], "--seed must be an integer in [0, 2^32), got 'x'"),
    "output directory missing": (lambda d: [SCENE, "-o", d / "missing" / "out.npz"],
                                 "output directory " + os.sep + "missing does not exist"),
    "output is a directory": (lambda d: [SCENE, "-o", d], "is a directory"),
    "png directory missing": (lambda d: [SCENE, "--png", d / "missing" / "out.png"], "does not exist"),
    "png same as output": (lambda d: [SCENE, "--png", d.parent / "out.npz"], "name the same file"),
    "unreadable points": (lambda d: [SCENE, "--points", _bad_npy(d)], "is not a readable .npy array"),
    "missing points": (lambda d: [SCENE, "--points", d / "nope.npy"], "--points file not found"),
    "points shape": (lambda d: [SCENE, "--points", _npy(d, np.zeros((4, 2)))], "must have shape (..., 3)"),
    "points not finite": (lambda d: [SCENE, "--points", _npy(d, np.full((2, 3), np.nan))], "must be finite"),
    "points off the plane": (lambda d: [SCENE, "--points", _npy(d, np.array([[0.0, 0.0, 0.1]]))],
                             "must lie on the receiver plane"),
    "png with points": (lambda d: [SCENE, "--points", _npy(d, np.zeros((1, 3))), "--png", d / "out.png"],
                        "--png needs a grid"),
    "grid count not an integer": (lambda d: [SCENE, "--grid", -1, 1, -1, 1, 4.5, 4],
                                  "--grid NX must be a positive integer, got '4.5'"),
    "grid range decreasing": (lambda d: [SCENE, "--grid", 1, -1, -1, 1, 4, 4], "--grid.x_range must be increasing"),
    "grid and points": (lambda d: [SCENE, "--grid", -1, 1, -1, 1, 4, 4, "--points", _npy(d, np.zeros((1, 3)))],
                        "not allowed with argument"),
    "scene and default": (lambda d: [SCENE, "--default"], "give either SCENE.json or --default, not both"),
    "no scene": (lambda d: [], "a scene is required"),
    "bad dtype": (lambda d: [SCENE, "--dtype", "float16"], "invalid choice: 'float16'"),
    "unknown option": (lambda d: [SCENE, "--colour"], "unrecognized arguments: --colour"),
}


@pytest.mark.parametrize("case", sorted(ERRORS))
def test_bad_input_exits_2_with_one_line_and_no_output(tmp_path, capsys, case):
    make_args, message = ERRORS[case]
    inputs = tmp_path / "inputs"
    inputs.mkdir()
    _write_scene(inputs, _point_scene(), "good.json")
    args = [inputs / "good.json" if a == SCENE else a for a in make_args(inputs)]
    if "-o" not in args:
        args += ["-o", tmp_path / "out.npz"]
    before = sorted(inputs.iterdir())
    status, out, err = _run(capsys, "render", *args)
    assert status == 2 and out == ""
    assert len(err.splitlines()) == 1 and err.startswith("shadowfit: error: ")
    assert message in err.replace(str(inputs), "")
    assert not (tmp_path / "out.npz").exists() and not (tmp_path / "out.png").exists()
    assert sorted(inputs.iterdir()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["inputs"]


def test_no_command_exits_2(capsys):
    status, _, err = _run(capsys)
    assert status == 2 and err == "shadowfit: error: the following arguments are required: COMMAND\n"


def test_failure_while_writing_the_png_leaves_no_file(tmp_path, capsys, monkeypatch):
    class BrokenFigure:
        def savefig(self, handle, format):
            handle.write(b"partial")
            raise OSError("No space left on device")

    monkeypatch.setattr(shadowfit.cli, "radiance_figure", lambda *args: BrokenFigure())
    (tmp_path / "out.npz").write_bytes(b"old")
    scene = _write_scene(tmp_path, _point_scene())
    status, _, err = _run(capsys, "render", scene, "-o", tmp_path / "out.npz", "--png", tmp_path / "out.png")
    assert status == 2 and err == "shadowfit: error: No space left on device\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.npz", "scene.json"]
    assert (tmp_path / "out.npz").read_bytes() == b"old"



# --- occluders and estimators ---------------------------------------------------------

SHADOW_SCENE = {
    "light": {"shape": "rect", "center": [0, 0, 1], "normal": [0, 0, -1], "u_axis": [1, 0, 0],
              "size": [0.5, 0.5], "radiance": 100},
    "receiver": {"albedo": 0.8},
    "occluders": [{"type": "quad", "center": [0, 0, 0.5], "normal": [0, 0, 1], "u_axis": [1, 0, 0],
                   "size": [0.3, 0.3]}],
    "grid": {"x_range": [-0.6, 0.6], "y_range": [-0.6, 0.6], "n": [6, 6]},
}


def test_analytic_render_of_an_occluded_scene_matches_the_library(tmp_path, capsys):
    scene_path = _write_scene(tmp_path, SHADOW_SCENE)
    status, _, err = _run(capsys, "render", scene_path, "-o", tmp_path / "out.npz")
    assert status == 0, err
    with np.load(tmp_path / "out.npz") as out:
        scene, grid = load_scene(scene_path)
        expected = render.irradiance(scene, jnp.asarray(out["points"]))
        np.testing.assert_allclose(out["irradiance"], np.asarray(expected), rtol=1e-14)
        free = render.irradiance(dataclasses.replace(scene, occluders=()), jnp.asarray(out["points"]))
        assert np.any(out["irradiance"] < 0.9 * np.asarray(free))  # the shadow is there


def test_monte_carlo_methods_are_seeded_and_agree_with_analytic(tmp_path, capsys):
    scene_path = _write_scene(tmp_path, SHADOW_SCENE)
    _run(capsys, "render", scene_path, "-o", tmp_path / "exact.npz")
    outputs = {}
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        status, _, err = _run(capsys, "render", scene_path, "-o", tmp_path / f"{name}.npz",
                              "--method", "mc-stratified", "--samples", "4096", "--seed", str(seed))
        assert status == 0, err
        with np.load(tmp_path / f"{name}.npz") as out:
            outputs[name] = out["irradiance"]
    np.testing.assert_array_equal(outputs["a"], outputs["b"])
    assert np.any(outputs["a"] != outputs["c"])
    with np.load(tmp_path / "exact.npz") as out:
        np.testing.assert_allclose(outputs["a"], out["irradiance"], atol=0.02 * out["irradiance"].max())
