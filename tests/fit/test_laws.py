"""Law checks (fit/laws.py): against closed forms, on estimator statistics, and end to end on
synthetic series captures written through DNG.

Independent truths: the coaxial disk's irradiance E = pi L R^2 / (R^2 + d^2)
(so delta = (R/d)^2 / (1 + (R/d)^2), below 1 % beyond d = R sqrt(99)); the
pulls of the power-law exponent over many noise draws (mean 0, spread 1);
series captures whose truth is known: n = 2 in the far field, Lambert's
cosine law for a Lambertian receiver, and cos^1.3 for the deliberately
non-Lambertian one (plan.receiver_cosine_exponent).
"""

from __future__ import annotations

import copy
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fit import laws
from fit.capture_file import load_capture
from render.scene import DiskLight, Scene, default_receiver
from shadowfit.cli import main
from tests.fit import synthetic

jax.config.update("jax_enable_x64", True)

DISTANCE_OFFSETS_M = [0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 12.0, 16.0]
TILTS_DEG = [15.0, 30.0, 45.0]


def _series_plan(**extra):
    plan = copy.deepcopy(synthetic.PLAN)
    plan["hot_pixel_fraction"] = 0.0
    plan.update(extra)
    return plan


@pytest.fixture(scope="module")
def lambertian_series(tmp_path_factory):
    """The light moved out to 17 m, and the receiver tilted: rho E of a Lambertian receiver."""
    directory = tmp_path_factory.mktemp("laws") / "lambertian"
    plan = _series_plan(series={
        "light_distance": {"offsets_m": DISTANCE_OFFSETS_M, "exposures_s": [0.004, 0.016, 0.064]},
        "receiver_tilt": {"angles_deg": TILTS_DEG, "exposures_s": [0.002, 0.004]},
        "light_tilt": {"angles_deg": TILTS_DEG, "exposures_s": [0.002, 0.004]}})
    synthetic.write(directory, seed=3, plan=plan)
    return directory, laws.check_laws(load_capture(directory))


@pytest.fixture(scope="module")
def non_lambertian_series(tmp_path_factory):
    """A receiver whose outgoing radiance goes as cos^1.3 of the angle of incidence."""
    directory = tmp_path_factory.mktemp("laws") / "cos13"
    plan = _series_plan(receiver_cosine_exponent=1.3, series={
        "light_distance": {"offsets_m": [0.5, 2.0, 8.0], "exposures_s": [0.004, 0.016, 0.064]},
        "receiver_tilt": {"angles_deg": TILTS_DEG, "exposures_s": [0.002, 0.004]}})
    synthetic.write(directory, seed=4, plan=plan)
    return laws.check_laws(load_capture(directory))


def _disk_scene(radius):
    light = DiskLight(center=jnp.array([0.0, 0.0, 1.0]), normal=jnp.array([0.0, 0.0, -1.0]),
                      radius=jnp.asarray(radius), radiance=jnp.asarray(1.0))
    return Scene(light=light, receiver=default_receiver(jnp.float64))


@pytest.mark.parametrize("radius", [0.05, 0.25, 1.0])
def test_coaxial_disk_deviation_matches_the_closed_form(radius):
    scene = _disk_scene(radius)
    origin = np.zeros(3)
    for distance in (0.3 * radius, radius, 3.0 * radius, 30.0 * radius):
        ratio = (radius / distance) ** 2
        expected = ratio / (1.0 + ratio)
        got = laws.deviation(laws.axis_scene(scene, origin, distance), origin, 1.0)
        assert got == pytest.approx(expected, rel=1e-9, abs=1e-13)


@pytest.mark.parametrize("radius", [0.05, 0.25, 1.0])
def test_one_percent_distance_of_a_disk_is_r_sqrt_99(radius):
    distance = laws.distance_for_deviation(_disk_scene(radius), np.zeros(3), 1.0)
    assert distance == pytest.approx(radius * math.sqrt(99.0), rel=1e-8)
    assert laws.largest_dimension(_disk_scene(radius)) == pytest.approx(2.0 * radius)
    # the five-times rule (5 diameters = 10 R) is 0.5 % beyond the exact 1 % distance (9.95 R)
    assert 5.0 * 2.0 * radius / distance == pytest.approx(10.0 / math.sqrt(99.0), rel=1e-8)


def test_power_law_exponent_pulls_have_unit_spread():
    rng = np.random.default_rng(11)
    distances = np.array([3.0, 5.0, 8.0, 13.0, 17.0])
    relative_error = np.array([0.002, 0.003, 0.004, 0.006, 0.01])
    pulls = []
    for _ in range(4000):
        values = 7.0 * distances**-2.0 * (1.0 + relative_error * rng.standard_normal(len(distances)))
        (_, b), covariance, _ = laws.weighted_line(np.log(distances), np.log(values), relative_error)
        pulls.append((-b - 2.0) / math.sqrt(covariance[1, 1]))
    pulls = np.array(pulls)
    assert abs(pulls.mean()) < 4.0 / math.sqrt(len(pulls))
    assert abs(pulls.std() - 1.0) < 4.0 / math.sqrt(2.0 * len(pulls))


def test_far_field_exponent_is_two_within_its_uncertainty(lambertian_series):
    _, document = lambertian_series
    check = document["inverse_square"]
    power = check["power_law"]
    assert power is not None and power["frames"] >= 2
    far = [p["distance_m"] for p in check["points"] if p["far_field"]]
    assert min(far) > 5.0  # the finite size is invisible only far out at this precision
    assert abs(power["n"] - 2.0) <= 3.0 * power["standard_error"]
    assert power["standard_error"] < 0.05
    assert not check["violation"]


def test_near_field_deviation_is_detected_where_the_finite_source_predicts_it(lambertian_series):
    _, document = lambertian_series
    points = document["inverse_square"]["points"]
    predicted_visible = [p for p in points if p["finite_source_deviation"] > 5.0 * p["standard_error"] / p["value"]]
    invisible = [p for p in points if p["far_field"]]
    assert len(predicted_visible) >= 4 and len(invisible) >= 2
    assert all(p["deviation_detected"] for p in predicted_visible)
    assert not any(p["deviation_detected"] for p in invisible)
    # the finite-source model explains every pose, near field included
    assert all(abs(p["pull_finite_source"]) < 3.5 for p in points)


def test_finite_source_fit_recovers_the_light_size(lambertian_series):
    _, document = lambertian_series
    check = document["inverse_square"]
    source = check["finite_source"]
    assert source["size_fitted"] and source["size_resolved"]
    size, error = np.array(source["size_m"]), np.array(source["size_standard_error_m"])
    assert np.all(np.abs(size - 0.5) <= 3.0 * error)
    assert source["p_value"] > laws.VIOLATION_P
    # the 1 % distance of the fitted square lies below the five-times rule on its diagonal
    assert 0.0 < check["distance_1_percent_m"] < check["five_times_rule_m"]
    assert check["largest_dimension_m"] == pytest.approx(math.sqrt(2.0) * size[0])


def test_lambertian_receiver_obeys_the_cosine_law(lambertian_series):
    _, document = lambertian_series
    receiver = next(c for c in document["cosine"] if c["series"] == "receiver_tilt")
    assert receiver["m_physics"] == pytest.approx(1.0, abs=1e-6)  # the light vector's cosine law
    assert abs(receiver["m"] - 1.0) <= 3.0 * receiver["standard_error"]
    assert receiver["standard_error"] < 0.05
    assert not receiver["violation"]
    light = next(c for c in document["cosine"] if c["series"] == "light_tilt")
    assert abs(light["pull"]) <= 3.0 and not light["violation"]
    assert document["violations"] == []


def test_non_lambertian_receiver_is_flagged(non_lambertian_series):
    receiver = next(c for c in non_lambertian_series["cosine"] if c["series"] == "receiver_tilt")
    assert receiver["violation"]
    assert abs(receiver["m"] - 1.3) <= 3.0 * receiver["standard_error"]
    assert (receiver["m"] - receiver["m_physics"]) / receiver["standard_error"] > 3.0
    assert any("Cosine law FAILED" in v for v in non_lambertian_series["violations"])
    assert not non_lambertian_series["inverse_square"]["violation"]  # on the light's axis cos = 1


def test_cli_writes_laws_json(lambertian_series, tmp_path, capsys):
    directory, _ = lambertian_series
    output = tmp_path / "LAWS.json"
    assert main(["laws", str(directory), "-o", str(output)]) == 0
    document = json.loads(output.read_text())
    assert document["kind"] == "shadowfit.laws" and document["format_version"] == 1
    assert document["provenance"]["command_line"]
    assert "inverse-square law holds" in capsys.readouterr().out


def test_cli_refuses_a_capture_without_series(tmp_path, capsys):
    directory = tmp_path / "plain"
    synthetic.write(directory, seed=0)
    output = tmp_path / "LAWS.json"
    assert main(["laws", str(directory), "-o", str(output)]) == 2
    error = capsys.readouterr().err.strip().splitlines()[-1]  # after the progress line
    assert error.startswith("shadowfit: error:") and "no light_distance" in error
    assert not output.exists()


@pytest.mark.parametrize("option", [["--target", "0.1"], ["--radius", "-1"]])
def test_cli_refuses_bad_options(lambertian_series, tmp_path, capsys, option):
    directory, _ = lambertian_series
    assert main(["laws", str(directory), "-o", str(tmp_path / "L.json"), *option]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and error.startswith("shadowfit: error: --")
    assert not (tmp_path / "L.json").exists()
