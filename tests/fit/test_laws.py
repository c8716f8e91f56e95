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
import dataclasses
import json
import math
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render
from data_synth.capture import prepare, write_capture
from data_synth.plan import plan_from_dict
from fit import laws
from fit.capture_file import load_capture, receiver_coordinates
from fit.fitter import scenes_from_capture
from render.scene import DiskLight, Scene, default_receiver
from shadowfit.cli import main
from formats.scene_file import scene_from_dict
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
    assert light["size_source"] == "distance_series" and light["outcome"] == "pass"
    assert document["violations"] == [] and document["inconclusive"] == []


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


# --- a light-tilt series whose light's size capture.json leaves unknown (no distance series) --------

TILT_LIGHT_SIZE_M = 0.2  # a 0.2 m square 1 m above the receiver: its finite-source m is 0.971, not 1
TILT_RADIANCE = 600.0  # W/(m^2 sr)
TILT_ALBEDO = 0.8
LIGHT_TILTS_DEG = [10.0, 20.0, 30.0, 40.0, 50.0, 60.0]


def _tilt_scene():
    scene = copy.deepcopy(synthetic.SCENE)
    scene["light"].update(size=[TILT_LIGHT_SIZE_M, TILT_LIGHT_SIZE_M], radiance=TILT_RADIANCE)
    scene["receiver"] = {"albedo": TILT_ALBEDO}  # uniform: the region may be as wide as the bias test needs
    return scene


def _write_emitter_series(directory, seed, emitter_exponent):
    """A light-tilt series of a light whose radiance goes as cos^(mu - 1) of the angle of emission
    (intensity as cos^mu; mu = 1: Lambertian), towards the target in the far-field sense: each pose's
    light radiance is scaled by cos(tilt)^(mu - 1), the tilt being the angle of emission towards the
    target (on the base pose's light axis) when the light turns about its centre."""
    plan = _series_plan(series={"light_tilt": {"angles_deg": LIGHT_TILTS_DEG, "exposures_s": [0.002, 0.004]}})
    built, _ = scene_from_dict(_tilt_scene())
    setup = prepare(built, plan_from_dict(plan))
    poses = []
    for pose in setup.poses:
        factor = math.cos(math.radians(pose.value or 0.0)) ** (emitter_exponent - 1.0)
        light = dataclasses.replace(pose.scene.light, radiance=pose.scene.light.radiance * factor)
        poses.append(dataclasses.replace(pose, scene=dataclasses.replace(pose.scene, light=light)))
    write_capture(directory, dataclasses.replace(setup, poses=tuple(poses)), seed=seed, plan_data=plan, force=True)
    return directory


@pytest.fixture(scope="module")
def lambertian_tilt(tmp_path_factory):
    directory = _write_emitter_series(tmp_path_factory.mktemp("laws") / "tilt", seed=5, emitter_exponent=1.0)
    return directory, laws.check_laws(load_capture(directory))


@pytest.fixture(scope="module")
def cos13_emitter_tilt(tmp_path_factory):
    directory = _write_emitter_series(tmp_path_factory.mktemp("laws") / "emitter", seed=12, emitter_exponent=1.3)
    return laws.check_laws(load_capture(directory))


def _true_light_m(document):
    """m of the exact Lambertian model with the true size, weighted as the check weights the data."""
    capture = load_capture(document["capture"])
    scenes = scenes_from_capture(capture)
    st = np.asarray(document["target"]["receiver_st_m"])
    index = [0] + [p for p, v in enumerate(document["poses"]) if v["series"] == "light_tilt"]
    factor = TILT_LIGHT_SIZE_M / laws.largest_dimension(scenes[0]) * math.sqrt(2.0)  # placeholder: a square
    points = [laws.world_point(scenes[p], st) for p in index]
    exact = np.array([laws.unit_irradiance(scenes[p], x, factor) for p, x in zip(index, points)])
    cosines = np.array([laws.geometry(scenes[p], x)[2] for p, x in zip(index, points)])
    poses = [document["poses"][p] for p in index]
    relative = np.array([p["standard_error"] / p["value"] for p in poses])
    return float(laws.weighted_line(np.log(cosines), np.log(exact), relative)[0][1])


def test_lambertian_light_tilt_with_unknown_size_is_no_violation(lambertian_tilt):
    """The user's case: the point-source limit would flag m = 0.97 as a violation; the size fitted from
    the series explains it, but the series cannot tell it from a cos^0.97 emitter: inconclusive."""
    _, document = lambertian_tilt
    light = document["cosine"][0]
    assert light["series"] == "light_tilt" and light["size_source"] == "tilt_series"
    assert (1.0 - light["m"]) / light["standard_error"] > 3.0  # the point-source law is off ...
    true_m = _true_light_m(document)
    assert abs(light["m"] - true_m) <= 3.0 * light["standard_error"]  # ... as the true 0.2 m light's is
    assert abs(light["m_physics"] - true_m) <= 3.0 * light["m_physics_standard_error"]
    size, error = light["light_size"]["size_m"][0], light["light_size"]["size_standard_error_m"][0]
    assert abs(size - TILT_LIGHT_SIZE_M) <= 3.0 * error
    assert abs(light["pull"]) <= 3.0 and not light["violation"]
    assert light["outcome"] == "inconclusive" and light["m_physics_standard_error"] > abs(light["m"] - 1.0) / 3.0
    assert abs(light["emitter_exponent"]["size_correlation"]) > 0.9  # the degeneracy the rule names
    assert document["violations"] == [] and document["inconclusive"] == [light["verdict"]]


def test_light_tilt_with_the_size_known_passes(lambertian_tilt, tmp_path):
    directory, _ = lambertian_tilt
    known = tmp_path / "known"
    shutil.copytree(directory, known)
    capture_json = json.loads((known / "capture.json").read_text())
    capture_json["unknown"].remove("light.size")
    for scene in [capture_json["scene"]] + [pose["scene"] for pose in capture_json["poses"]]:
        scene["light"]["size"] = [TILT_LIGHT_SIZE_M, TILT_LIGHT_SIZE_M]
    (known / "capture.json").write_text(json.dumps(capture_json))
    document = laws.check_laws(load_capture(known))
    light = document["cosine"][0]
    assert light["size_source"] == "capture" and light["m_physics_standard_error"] == 0.0
    assert light["m_physics"] == pytest.approx(_true_light_m(document), abs=1e-9)
    assert abs(light["pull"]) <= 3.0 and light["outcome"] == "pass"


def test_cos13_emitter_is_a_violation(cos13_emitter_tilt):
    """No Lambertian light of any size gives m > 1: the cos^1.3 emitter is flagged, size unknown."""
    light = cos13_emitter_tilt["cosine"][0]
    assert light["size_source"] == "tilt_series"
    expected = _true_light_m(cos13_emitter_tilt) + 0.3  # the 0.2 m light's finite-source m times cos^0.3
    assert abs(light["m"] - expected) <= 3.0 * light["standard_error"]
    assert light["pull"] > 3.0 and light["violation"] and light["outcome"] == "violation"
    assert light["m_physics"] == pytest.approx(1.0, abs=1e-3)  # the best Lambertian: the point limit
    assert any("Cosine law FAILED" in v for v in cos13_emitter_tilt["violations"])


STRONG_CURVATURE_RADIUS_M = 0.3  # a region 0.3 of the light's distance wide at 60 degrees of tilt


@pytest.mark.parametrize("radius, method", [(STRONG_CURVATURE_RADIUS_M, "exact_shape"), (None, "quadratic")])
def test_rho_e_estimator_bias_on_noise_free_values(lambertian_tilt, radius, method):
    """On the exact model's noise-free radiance at the capture's own values (the true scene), the
    quadratic's constant term is biased by many standard errors over a wide region, the exact shape's
    amplitude is not; the rule picks the exact shape there and the quadratic over the default region,
    and the method it picks has |bias| < 0.1 standard errors."""
    directory, document = lambertian_tilt
    capture = load_capture(directory)
    truth = scenes_from_capture(capture, {"light.size": [TILT_LIGHT_SIZE_M] * 2, "light.radiance": TILT_RADIANCE,
                                          "receiver.albedo": TILT_ALBEDO})
    pose = max(range(len(truth)), key=lambda p: document["poses"][p]["series_value"] or 0.0)  # 60 degrees
    scene, target = truth[pose], laws.target_st(truth[0])
    radius = laws.region_radius(truth[0], target) if radius is None else radius
    st = receiver_coordinates(capture, truth)[pose]
    region = laws.region_values(capture, pose, st, target, radius, np.all(np.isfinite(st), axis=-1))
    radiance_at = jax.jit(render.radiance)
    radiance = np.asarray(radiance_at(scene, jnp.asarray(laws.world_point(scene, region.st))))
    true_value = float(radiance_at(scene, jnp.asarray(laws.world_point(scene, target))[None])[0])
    shape = laws.exact_shape(scene, 1.0)
    bias = {}
    for forced in ("quadratic", "exact_shape"):
        value, error, _, _, predicted = laws.local_value(region, radiance, target, shape, method=forced)
        bias[forced] = (value - true_value) / error
    value, error, _, chosen, predicted = laws.local_value(region, radiance, target, shape)
    assert chosen == method
    assert abs((value - true_value) / error) < laws.QUADRATIC_BIAS_SIGMA
    assert predicted == pytest.approx(bias["quadratic"], rel=0.1, abs=0.01)  # the rule predicts the bias
    if method == "exact_shape":
        assert abs(bias["quadratic"]) > 10.0 * laws.QUADRATIC_BIAS_SIGMA
        assert abs(bias["exact_shape"]) < 1e-3
