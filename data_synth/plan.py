"""Capture plans: what to photograph, with which camera and sensor (JSON in, checked dataclasses out).

A plan says where the camera is, what sensor it has, which exposures to take
and which series to record (the light at several distances or tilts, the
receiver at several tilts). Every problem is a :class:`PlanError` whose one
line names the field path, the value and the unit, e.g.
``plan.exposures_s[1] must be > 0 s, got 0``. The format is documented in
``docs/capture.md``.
"""

from __future__ import annotations

import dataclasses
import numbers
from pathlib import Path

import numpy as np

from data_synth.markers import MarkerLayout, layout_from_dict
from render import distortion
from render.bayer import CFA_PATTERNS
from render.sensor import max_dn
from formats import fields
from formats.fields import SceneError

FORMAT_VERSION = 1
DEFAULT_PLAN_PATH = Path(__file__).resolve().parent / "data" / "default_plan.json"  # package data
DEFAULT_CAPTURE_SCENE_PATH = Path(__file__).resolve().parent / "data" / "default_capture_scene.json"
MIN_RESOLUTION = 22  # px: LibRaw refuses smaller frames
SERIES_KINDS = {"light_distance": ("offsets_m", "m"), "light_tilt": ("angles_deg", "deg"),
                "receiver_tilt": ("angles_deg", "deg")}
RELATIVE_ILLUMINATION = ("cos4", "none")
MAX_BIT_DEPTH = 16  # bits: DNG frames are stored as 16-bit samples
MAX_TILT_DEG = 89.0  # deg: |tilt| at or beyond the grazing limit is refused
UNKNOWN_FIELDS = ("light.radiance", "light.size", "light.radius", "light.intensity", "receiver.albedo")
RENDERING_PATHS = ("center", "supersampled", "monte_carlo")
MONTE_CARLO_METHODS = ("sobol", "stratified", "uniform")  # render.montecarlo methods for any light shape
MAX_SMOOTH_SAMPLES = 64  # per side: 64^2 = 4096 samples per pixel is already far below any noise
MAX_EDGE_SAMPLES = 256  # per side: 65536 samples per edge pixel
MAX_MONTE_CARLO_SAMPLES = 65536  # light samples per footprint point
MAX_MONTE_CARLO_PIXELS = 128 * 96  # px: the demo camera; the Monte Carlo path costs ~N light samples per point
MAX_PSF_SIGMA_PX = 8.0  # px: bounds the rendered margin, ceil(4 sigma) px on every side
DEFAULT_DARK_CURRENT_RATE_E_PER_S = (2.0e4, 2.0e5)  # e-/s: hot pixels of a warm CMOS sensor (see docs/capture.md)
MAX_PRNU_RMS = 0.5  # [1]: the gain map 1 + prnu_rms z (z standard normal) must stay positive in practice
DISTORTION_KEYS = distortion.COEFFICIENT_NAMES  # OpenCV's order (render.distortion)
NO_DISTORTION = (0.0, 0.0, 0.0, 0.0, 0.0)


class PlanError(SceneError):
    """A capture plan is malformed; the message is one line naming the field."""


@dataclasses.dataclass(frozen=True)
class CameraPlan:
    """A pinhole camera aimed with look-at (see :func:`render.camera.look_at`).

    Attributes:
        position, look_at, up: float64 arrays (3,) [m] (up: a direction).
        focal_length_m: focal length f [m].
        sensor_size_m: (width, height) [m].
        resolution: (nx, ny) [px], both even (Bayer cells).
        distortion: lens distortion (k1, k2, p1, p2, k3) [1], OpenCV's order and
            convention on the camera's own intrinsics (:mod:`render.distortion`);
            all zero (the default): the ideal pinhole camera.
    """

    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray
    focal_length_m: float
    sensor_size_m: tuple[float, float]
    resolution: tuple[int, int]
    distortion: tuple[float, float, float, float, float] = NO_DISTORTION

    @property
    def has_distortion(self) -> bool:
        """True when any distortion coefficient is non-zero."""
        return any(k != 0.0 for k in self.distortion)

    @property
    def distortion_dict(self) -> dict:
        """The coefficients as {"k1": .., "k2": .., "p1": .., "p2": .., "k3": ..} [1]."""
        return dict(zip(DISTORTION_KEYS, self.distortion))

    @property
    def pixel_area_m2(self) -> float:
        """Pixel area (w / nx)(h / ny) [m^2] (pixels may be non-square)."""
        return (self.sensor_size_m[0] / self.resolution[0]) * (self.sensor_size_m[1] / self.resolution[1])


@dataclasses.dataclass(frozen=True)
class SensorPlan:
    """Sensor, optics and spectral set-up.

    Attributes:
        cfa_pattern: Bayer pattern, one of :data:`render.bayer.CFA_PATTERNS`.
        bit_depth: ADC bits, 1 to 16.
        black_level_dn, white_level_dn: [DN].
        gain_e_per_dn: conversion gain g [e-/DN].
        read_noise_e: read noise sigma_r [e-].
        iso: ISO speed written to the files [1].
        f_number: N [1].
        peak_quantum_efficiency: eta [1].
        spectral_sensitivities: colour-science camera data set name.
        illuminant: colour-science illuminant name (the light's spectrum).
        relative_illumination: "cos4" or "none".
        flat_field_falloff: a [1] of the extra radial vignetting map
            1 - a (r / r_corner)^2 (0: none).
        prnu_rms: photo-response non-uniformity [1]: every pixel's light
            signal is multiplied by a fixed gain 1 + prnu_rms z, z standard
            normal (drawn once per seed); 0: none.
        psf_sigma_px: standard deviation [px] of a Gaussian lens PSF that
            blurs the radiance image (0: none).
        make, model: strings written to the files.
    """

    cfa_pattern: str = "RGGB"
    bit_depth: int = 14
    black_level_dn: float = 512.0
    white_level_dn: float | None = None
    gain_e_per_dn: float = 1.5
    read_noise_e: float = 3.0
    iso: int = 100
    f_number: float = 4.0
    peak_quantum_efficiency: float = 0.5
    spectral_sensitivities: str = "Nikon 5100 (NPL)"
    illuminant: str = "LED-B3"
    relative_illumination: str = "cos4"
    flat_field_falloff: float = 0.0
    prnu_rms: float = 0.0
    psf_sigma_px: float = 0.0
    make: str = "shadowfit"
    model: str = "synthetic"


@dataclasses.dataclass(frozen=True)
class SeriesPlan:
    """One series: a geometry change repeated over values, each with a bracket.

    Attributes:
        kind: "light_distance" (values: offsets [m] away from the receiver
            along the light's normal), "light_tilt" or "receiver_tilt"
            (values: angles [deg]).
        values: the offsets or angles.
        exposures_s: exposure times [s] taken at every value (the plan's
            bracket where the series gives none).
    """

    kind: str
    values: tuple[float, ...]
    exposures_s: tuple[float, ...] | None


@dataclasses.dataclass(frozen=True)
class RenderingPlan:
    """How each pixel's radiance is computed (numerics only; the physics is in the sensor section).

    Attributes:
        path: "center" (the radiance at the pixel centre, the fitter's model
            before footprints), "supersampled" (the default: the average over
            the pixel square, see :mod:`data_synth.realistic`) or
            "monte_carlo" (as "supersampled", with the irradiance of every
            footprint point from :func:`render.montecarlo.irradiance_mc`).
        smooth_samples: S [1]: an S x S grid of midpoints per pixel.
        edge_samples: E [1]: pixels whose S x S samples (or those of the
            lattice cells around them) see different things get E x E
            stratified-jittered samples.
        monte_carlo_method: a :mod:`render.montecarlo` method.
        monte_carlo_samples: light samples N [1] per footprint point.
    """

    path: str = "supersampled"
    smooth_samples: int = 4
    edge_samples: int = 32
    monte_carlo_method: str = "sobol"
    monte_carlo_samples: int = 256


@dataclasses.dataclass(frozen=True)
class CapturePlan:
    """A checked capture plan.

    Attributes:
        camera: the camera.
        sensor: sensor and optics.
        exposures_s: the bracket at the scene's own geometry [s].
        series: further series, in the fixed order light_distance,
            light_tilt, receiver_tilt (whatever their order in the file).
        fiducials_st_m: receiver-plane fiducial points (s, t) [m], shape (F, 2).
        hot_pixel_fraction: fraction [1] of pixels that are hot with a fixed
            offset (the same DN in every frame).
        dark_current_hot_pixel_fraction: fraction [1] of pixels with a
            large dark current: their excess signal is rate * t.
        dark_current_hot_pixel_rate_e_per_s: (low, high) [e-/s]: the rates
            are log-uniform in this range.
        dark_frames_s: exposure times [s] of the lens-capped dark frames.
        rendering: how the radiance of a pixel is computed.
        unknown: scene fields the experimenter does not know (written as
            null in capture.json); None: the light's emission and size and
            the receiver's albedo (see :func:`data_synth.capture.unknown_fields`).
        write_tiff: also write linear 16-bit TIFF copies of the frames.
        markers: ArUco markers printed on the receiver (docs/markers.md), or
            None. They are rendered but not part of capture.json's scene.
        receiver_cosine_exponent: m [1]; 1 is a Lambertian receiver. Otherwise
            a deliberately non-Lambertian one, to test the cosine-law check:
            its outgoing radiance is multiplied by cos(theta_c)^(m - 1),
            theta_c the angle of incidence from the light's centre (for a
            point light the reflected radiance then goes as cos^m).
        description: free text.
    """

    camera: CameraPlan
    sensor: SensorPlan
    exposures_s: tuple[float, ...]
    series: tuple[SeriesPlan, ...] = ()
    fiducials_st_m: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2)))
    hot_pixel_fraction: float = 0.0
    dark_current_hot_pixel_fraction: float = 0.0
    dark_current_hot_pixel_rate_e_per_s: tuple[float, float] = DEFAULT_DARK_CURRENT_RATE_E_PER_S
    dark_frames_s: tuple[float, ...] = ()
    rendering: RenderingPlan = RenderingPlan()
    unknown: tuple[str, ...] | None = None
    write_tiff: bool = False
    receiver_cosine_exponent: float = 1.0
    description: str = ""
    markers: MarkerLayout | None = None


def load_plan(path) -> tuple[CapturePlan, dict]:
    """Read and check a plan JSON file.

    Returns:
        (plan, data): the checked plan and the parsed JSON it came from.

    Raises:
        PlanError: file missing or unreadable, invalid JSON (with line and
            column) or an invalid plan; the message starts with the file name.
    """
    data = fields.read_json(path, "plan", PlanError)
    try:
        return plan_from_dict(data), data
    except PlanError as error:
        raise PlanError(f"{path}: {error}") from None


def load_default_plan() -> tuple[CapturePlan, dict]:
    """The embedded default plan ``data_synth/data/default_plan.json``."""
    return load_plan(DEFAULT_PLAN_PATH)


def plan_from_dict(data) -> CapturePlan:
    """Check a parsed plan and build a :class:`CapturePlan`.

    Raises:
        PlanError: naming the first offending field, its value and unit.
    """
    try:
        return _plan(data)
    except PlanError:
        raise
    except SceneError as error:
        raise PlanError(str(error)) from None


def _plan(data) -> CapturePlan:
    fields.object_keys(data, "plan", required=("camera", "exposures_s"),
                       optional=("format_version", "description", "sensor", "series", "fiducials_st_m",
                                 "hot_pixel_fraction", "unknown", "write_tiff",
                                 "receiver_cosine_exponent", "dark_current_hot_pixel_fraction",
                                 "dark_current_hot_pixel_rate_e_per_s", "dark_frames", "rendering", "markers"))
    if "format_version" in data:
        version = data["format_version"]
        if isinstance(version, bool) or version != FORMAT_VERSION:
            raise PlanError(f"plan.format_version must be {FORMAT_VERSION}, got {fields.show(version)}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise PlanError(f"plan.description must be a string, got {fields.show(description)}")
    series = data.get("series", {})
    fields.object_keys(series, "plan.series", required=(), optional=tuple(SERIES_KINDS))
    fiducials = fields.list_of(data.get("fiducials_st_m", []), "plan.fiducials_st_m")
    fiducials_st = np.array([fields.vector(p, f"plan.fiducials_st_m[{k}]", 2, "m")
                             for k, p in enumerate(fiducials)]).reshape(-1, 2)
    hot = fields.number(data.get("hot_pixel_fraction", 0.0), "plan.hot_pixel_fraction", "")
    if not 0.0 <= hot < 1.0:
        raise PlanError(f"plan.hot_pixel_fraction must be in [0, 1), got {fields.show(data['hot_pixel_fraction'])}")
    dark_hot = fields.number(data.get("dark_current_hot_pixel_fraction", 0.0),
                             "plan.dark_current_hot_pixel_fraction", "")
    if not 0.0 <= dark_hot < 1.0 - hot:
        raise PlanError(f"plan.dark_current_hot_pixel_fraction must be in [0, 1 - hot_pixel_fraction) = "
                        f"[0, {1.0 - hot:g}), got {fields.show(data['dark_current_hot_pixel_fraction'])}")
    rates = _rate_range(data.get("dark_current_hot_pixel_rate_e_per_s", list(DEFAULT_DARK_CURRENT_RATE_E_PER_S)),
                        "plan.dark_current_hot_pixel_rate_e_per_s")
    dark_frames = _exposures(data["dark_frames"], "plan.dark_frames", allow_empty=True) if "dark_frames" in data else ()
    camera = _camera(data["camera"], "plan.camera")
    rendering = _rendering(data.get("rendering", {}), "plan.rendering", camera)
    unknown = tuple(_unknown(data["unknown"])) if "unknown" in data else None
    write_tiff = data.get("write_tiff", False)
    if not isinstance(write_tiff, bool):
        raise PlanError(f"plan.write_tiff must be true or false, got {fields.show(write_tiff)}")
    exponent = fields.number(data.get("receiver_cosine_exponent", 1.0), "plan.receiver_cosine_exponent", "")
    if not 0.0 < exponent <= 10.0:
        raise PlanError(f"plan.receiver_cosine_exponent must be in (0, 10], got {fields.show(exponent)}")
    bracket = _exposures(data["exposures_s"], "plan.exposures_s")
    listed = [_series(kind, series[kind], f"plan.series.{kind}") for kind in SERIES_KINDS if kind in series]
    markers = layout_from_dict(data["markers"], "plan.markers") if "markers" in data else None
    return CapturePlan(
        camera=camera,
        sensor=_sensor(data.get("sensor", {}), "plan.sensor"),
        exposures_s=bracket,
        series=tuple(s if s.exposures_s else dataclasses.replace(s, exposures_s=bracket) for s in listed),
        fiducials_st_m=fiducials_st, hot_pixel_fraction=hot, dark_current_hot_pixel_fraction=dark_hot,
        dark_current_hot_pixel_rate_e_per_s=rates, dark_frames_s=dark_frames, rendering=rendering, unknown=unknown,
        write_tiff=write_tiff, receiver_cosine_exponent=exponent, description=description, markers=markers,
    )


def _camera(data, path) -> CameraPlan:
    fields.object_keys(data, path, required=("position", "look_at", "focal_length_m", "sensor_size_m", "resolution"),
                       optional=("up", "distortion"))
    position = fields.vector(data["position"], f"{path}.position", 3, "m")
    target = fields.vector(data["look_at"], f"{path}.look_at", 3, "m")
    up = fields.vector(data.get("up", [0.0, 0.0, 1.0]), f"{path}.up", 3, "1")
    view = target - position
    if not np.linalg.norm(view) > 0.0:
        raise PlanError(f"{path}.look_at must differ from {path}.position, got {fields.show(data['look_at'])} m")
    sine = np.linalg.norm(np.cross(view, up)) / (np.linalg.norm(view) * max(np.linalg.norm(up), 1e-300))
    if not sine > 1e-6:
        raise PlanError(f"{path}.up must not be parallel to the view direction look_at - position, "
                        f"got {fields.show(data.get('up', [0.0, 0.0, 1.0]))}")
    focal = fields.positive(data["focal_length_m"], f"{path}.focal_length_m", "m")
    size = fields.positive_vector(data["sensor_size_m"], f"{path}.sensor_size_m", 2, "m")
    items = fields.sequence(data["resolution"], f"{path}.resolution", 2, "even integers in px")
    resolution = tuple(_integer(v, f"{path}.resolution[{k}]", "px", low=MIN_RESOLUTION) for k, v in enumerate(items))
    for k, n in enumerate(resolution):
        if n % 2:
            raise PlanError(f"{path}.resolution[{k}] must be even (whole 2 x 2 Bayer cells), got {n} px")
    camera = CameraPlan(position=position, look_at=target, up=up, focal_length_m=focal,
                        sensor_size_m=(float(size[0]), float(size[1])), resolution=resolution)
    if "distortion" in data:
        camera = dataclasses.replace(camera, distortion=_distortion(data["distortion"], f"{path}.distortion", camera))
    return camera


def _distortion(data, path, camera: CameraPlan) -> tuple[float, ...]:
    """The coefficients (k1, k2, p1, p2, k3) [1], checked to give an invertible map over the frame
    (:func:`render.distortion.invertibility_problem`)."""
    fields.object_keys(data, path, required=(), optional=DISTORTION_KEYS)
    coefficients = tuple(fields.number(data.get(key, 0.0), f"{path}.{key}", "") for key in DISTORTION_KEYS)
    if not any(coefficients):
        return NO_DISTORTION
    shown = ", ".join(f"{key}={value:g}" for key, value in zip(DISTORTION_KEYS, coefficients))
    (w, h), f = camera.sensor_size_m, camera.focal_length_m
    focal_px = (f * camera.resolution[0] / w, f * camera.resolution[1] / h)
    problem = distortion.invertibility_problem(coefficients, focal_px, camera.resolution)
    if problem is not None:
        raise PlanError(f"{path} must be invertible over the frame: {problem}, got {shown}")
    return coefficients


def _sensor(data, path) -> SensorPlan:
    from data_synth import spectral  # colour-science loads lazily, only where a plan is checked

    defaults = SensorPlan()
    names = [f.name for f in dataclasses.fields(SensorPlan)]
    fields.object_keys(data, path, required=(), optional=names)
    merged = {name: data.get(name, getattr(defaults, name)) for name in names}
    pattern = merged["cfa_pattern"]
    if pattern not in CFA_PATTERNS:
        raise PlanError(f"{path}.cfa_pattern must be one of {', '.join(CFA_PATTERNS)}, got {fields.show(pattern)}")
    bits = merged["bit_depth"]
    if isinstance(bits, bool) or not isinstance(bits, numbers.Integral) or not 1 <= bits <= MAX_BIT_DEPTH:
        raise PlanError(f"{path}.bit_depth must be an integer from 1 to {MAX_BIT_DEPTH} bits "
                        f"(DNG frames hold 16-bit samples), got {fields.show(bits)}")
    top = max_dn(int(bits))
    black = fields.nonnegative(merged["black_level_dn"], f"{path}.black_level_dn", "DN")
    white = float(top) if merged["white_level_dn"] is None else fields.number(
        merged["white_level_dn"], f"{path}.white_level_dn", "DN")
    if not white <= top:
        raise PlanError(f"{path}.white_level_dn must be <= {top} DN (2^{bits} - 1 for {bits} bits), "
                        f"got {fields.show(merged['white_level_dn'])}")
    if not black < white:
        raise PlanError(f"{path}.black_level_dn must be < the white level {white:g} DN, "
                        f"got {fields.show(merged['black_level_dn'])}")
    for name in ("black_level_dn", "white_level_dn"):
        value = black if name == "black_level_dn" else white
        if value != int(value):
            raise PlanError(f"{path}.{name} must be a whole number of DN, got {fields.show(merged[name])}")
    qe = fields.positive(merged["peak_quantum_efficiency"], f"{path}.peak_quantum_efficiency", "")
    if qe > 1.0:
        raise PlanError(f"{path}.peak_quantum_efficiency must be in (0, 1], got {fields.show(qe)}")
    falloff = fields.number(merged["flat_field_falloff"], f"{path}.flat_field_falloff", "")
    if not 0.0 <= falloff < 1.0:
        raise PlanError(f"{path}.flat_field_falloff must be in [0, 1), got {fields.show(falloff)}")
    prnu = fields.number(merged["prnu_rms"], f"{path}.prnu_rms", "")
    if not 0.0 <= prnu <= MAX_PRNU_RMS:
        raise PlanError(f"{path}.prnu_rms must be in [0, {MAX_PRNU_RMS:g}] (a fraction of the signal), "
                        f"got {fields.show(merged['prnu_rms'])}")
    psf = fields.number(merged["psf_sigma_px"], f"{path}.psf_sigma_px", "px")
    if not 0.0 <= psf <= MAX_PSF_SIGMA_PX:
        raise PlanError(f"{path}.psf_sigma_px must be in [0, {MAX_PSF_SIGMA_PX:g}] px, "
                        f"got {fields.show(merged['psf_sigma_px'])} px")
    if merged["relative_illumination"] not in RELATIVE_ILLUMINATION:
        raise PlanError(f"{path}.relative_illumination must be one of {', '.join(RELATIVE_ILLUMINATION)}, "
                        f"got {fields.show(merged['relative_illumination'])}")
    if merged["spectral_sensitivities"] not in spectral.camera_names():
        raise PlanError(f"{path}.spectral_sensitivities must be one of {', '.join(spectral.camera_names())}, "
                        f"got {fields.show(merged['spectral_sensitivities'])}")
    if merged["illuminant"] not in spectral.illuminant_names():
        raise PlanError(f"{path}.illuminant must be a colour-science illuminant (e.g. D65, A, LED-B3), "
                        f"got {fields.show(merged['illuminant'])}")
    for name in ("make", "model"):
        if not isinstance(merged[name], str) or not merged[name].isascii():
            raise PlanError(f"{path}.{name} must be an ASCII string, got {fields.show(merged[name])}")
    return SensorPlan(
        cfa_pattern=pattern, bit_depth=int(bits), black_level_dn=black, white_level_dn=white,
        gain_e_per_dn=fields.positive(merged["gain_e_per_dn"], f"{path}.gain_e_per_dn", "e-/DN"),
        read_noise_e=fields.nonnegative(merged["read_noise_e"], f"{path}.read_noise_e", "e-"),
        iso=_integer(merged["iso"], f"{path}.iso", "", low=1, high=65535),
        f_number=fields.positive(merged["f_number"], f"{path}.f_number", ""),
        peak_quantum_efficiency=qe, spectral_sensitivities=merged["spectral_sensitivities"],
        illuminant=merged["illuminant"], relative_illumination=merged["relative_illumination"],
        flat_field_falloff=falloff, prnu_rms=prnu, psf_sigma_px=psf, make=merged["make"], model=merged["model"],
    )


def _rendering(data, path, camera: CameraPlan) -> RenderingPlan:
    defaults = RenderingPlan()
    names = [f.name for f in dataclasses.fields(RenderingPlan)]
    fields.object_keys(data, path, required=(), optional=names)
    merged = {name: data.get(name, getattr(defaults, name)) for name in names}
    if merged["path"] not in RENDERING_PATHS:
        raise PlanError(f"{path}.path must be one of {', '.join(RENDERING_PATHS)}, got {fields.show(merged['path'])}")
    smooth = _integer(merged["smooth_samples"], f"{path}.smooth_samples", "samples per side", low=1,
                      high=MAX_SMOOTH_SAMPLES)
    edge = _integer(merged["edge_samples"], f"{path}.edge_samples", "samples per side", low=1, high=MAX_EDGE_SAMPLES)
    if merged["monte_carlo_method"] not in MONTE_CARLO_METHODS:
        raise PlanError(f"{path}.monte_carlo_method must be one of {', '.join(MONTE_CARLO_METHODS)}, "
                        f"got {fields.show(merged['monte_carlo_method'])}")
    samples = _integer(merged["monte_carlo_samples"], f"{path}.monte_carlo_samples", "light samples", low=1,
                       high=MAX_MONTE_CARLO_SAMPLES)
    nx, ny = camera.resolution
    if merged["path"] == "monte_carlo" and nx * ny > MAX_MONTE_CARLO_PIXELS:
        raise PlanError(f"{path}.path \"monte_carlo\" is limited to {MAX_MONTE_CARLO_PIXELS} px (it is slow), "
                        f"got {nx} x {ny} = {nx * ny} px; use \"supersampled\"")
    return RenderingPlan(path=merged["path"], smooth_samples=smooth, edge_samples=edge,
                         monte_carlo_method=merged["monte_carlo_method"], monte_carlo_samples=samples)


def _rate_range(value, path) -> tuple[float, float]:
    items = fields.sequence(value, path, 2, "numbers in e-/s (low, high)")
    low, high = (fields.positive(v, f"{path}[{k}]", "e-/s") for k, v in enumerate(items))
    if not low <= high:
        raise PlanError(f"{path} must be (low, high) with low <= high, got {fields.show(value)} e-/s")
    return (low, high)


def _series(kind, data, path) -> SeriesPlan:
    key, unit = SERIES_KINDS[kind]
    fields.object_keys(data, path, required=(key,), optional=("exposures_s",))
    items = fields.list_of(data[key], f"{path}.{key}")
    if not items:
        raise PlanError(f"{path}.{key} must list at least one value in {unit}, got []")
    values = tuple(fields.number(v, f"{path}.{key}[{k}]", unit) for k, v in enumerate(items))
    for k, value in enumerate(values):
        if unit == "deg" and not abs(value) < MAX_TILT_DEG:
            raise PlanError(f"{path}.{key}[{k}] must be within +-{MAX_TILT_DEG:g} deg, got {fields.show(items[k])}")
    exposures = _exposures(data["exposures_s"], f"{path}.exposures_s") if "exposures_s" in data else None
    return SeriesPlan(kind=kind, values=values, exposures_s=exposures)


def _exposures(value, path, allow_empty=False) -> tuple[float, ...]:
    items = fields.list_of(value, path)
    if not items and not allow_empty:
        raise PlanError(f"{path} must list at least one exposure time in s, got []")
    return tuple(fields.positive(v, f"{path}[{k}]", "s") for k, v in enumerate(items))


def _unknown(value):
    items = fields.list_of(value, "plan.unknown")
    for k, item in enumerate(items):
        if item not in UNKNOWN_FIELDS:
            raise PlanError(f"plan.unknown[{k}] must be one of {', '.join(UNKNOWN_FIELDS)}, got {fields.show(item)}")
    return items


def _integer(value, path, unit, low=None, high=None) -> int:
    unit_text = f" {unit}" if unit else ""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise PlanError(f"{path} must be an integer{unit_text}, got {fields.show(value)}")
    if (low is not None and value < low) or (high is not None and value > high):
        bounds = f"from {low} to {high}" if high is not None else f">= {low}"
        raise PlanError(f"{path} must be an integer {bounds}{unit_text}, got {fields.show(value)}")
    return int(value)
