"""Lens-calibration photos: a flat printed ArUco board photographed from several poses.

:func:`write_calibration_photos` photographs a marker board (a layout in the
format of :mod:`formats.marker_layout`; :func:`calibration_board_layout` is
the default: 5 x 4 DICT_4X4_50 markers of 0.04 m on a white sheet) through a
plan's camera (intrinsics and ``camera.distortion``) and sensor (gain, read
noise, PRNU, black level, CFA, hot pixels, relative illumination) and writes
one DNG per pose, with the EXIF :mod:`data_synth.photo_example` writes.

Each photo is a capture of its own, made by :func:`data_synth.capture.prepare`
and :func:`data_synth.capture.render_frames`: the board is the receiver
(the plane z = 0, normal +z, s along x; albedo ``paper_albedo``, the layout's
black cells ``black_albedo``), lit by a point light on its normal
LIGHT_DISTANCE_M away, so the irradiance is uniform to (board size /
distance)^2 ~ 1e-7 over the board; the camera moves around the board. The
rendering is the supersampled path with the plan's sample counts, so the
marker edges are area averages over each sensor pixel square. The irradiance
is set so that the paper sits at ``white_fraction`` of the black-to-white
range in the brightest channel on the optical axis.

The true pose of each photo is returned in OpenCV's convention (what
``cv2.calibrateCamera`` estimates): a board point (s, t, 0) [m] has camera
coordinates R (s, t, 0) + t_vec, camera x right, y down, z forward.
"""

from __future__ import annotations

import dataclasses
import datetime
import fractions
import math
import os
import shutil
import tempfile
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from data_synth import markers as markers_module
from data_synth.capture import (FramePlan, build_camera, build_distortion, build_sensor, dng_metadata, prepare,
                                render_frames, sensor_pixels)
from data_synth.dng import write_dng
from data_synth.photo_example import FIRST_SHOT, LENS_MODEL, SECONDS_BETWEEN_SHOTS
from data_synth.plan import CapturePlan, PlanError
from data_synth.series import rotation_matrix
from formats.directories import replace_directory
from formats.marker_layout import MarkerLayout, layout_from_dict
from render.camera import project
from render.scene import PointLight, Scene, default_receiver, receiver_points

BOARD_DICTIONARY = "DICT_4X4_50"
BOARD_COLUMNS, BOARD_ROWS = 5, 4  # markers along s and t
BOARD_MARKER_SIDE_M = 0.04  # m
BOARD_PITCH_M = 0.06  # m: marker centre spacing (0.02 m gaps, 3 cells; the quiet zone needs 1)
PAPER_ALBEDO = 0.8  # [1]: white paper
INK_ALBEDO = 0.04  # [1]: printed black
WHITE_FRACTION = 0.5  # [1] of the black-to-white range: the paper's level (brightest channel, optical axis)
LIGHT_DISTANCE_M = 1000.0  # m: the point light on the board's normal
FRAME_INDEX_OFFSET = 1 << 20  # noise key of photo k: fold_in(seed, offset + k), far from any capture frame number
FILL_ITERATIONS = 6  # distance updates that bring the board's image to the asked fill
FILE_PATTERN = "CAL_{:04d}.dng"


@dataclasses.dataclass(frozen=True)
class BoardView:
    """Where the camera looks at the board from.

    Attributes:
        tilt_deg: angle [deg] between the board's normal and the direction
            from the board's centre to the camera (the board's tilt as seen).
        azimuth_deg: direction [deg] of that tilt on the board, from s towards t.
        roll_deg: the camera's turn [deg] about its optical axis.
        fill: fraction [1] of the frame's width or height (whichever is
            tighter) that the board's markers with their quiet zones span.
    """

    tilt_deg: float
    azimuth_deg: float
    roll_deg: float = 0.0
    fill: float = 0.8


DEFAULT_VIEWS = (BoardView(25.0, 0.0, 0.0), BoardView(35.0, 90.0, 10.0), BoardView(45.0, 180.0, -10.0),
                 BoardView(30.0, 270.0, 5.0), BoardView(40.0, 45.0, -5.0), BoardView(20.0, 225.0, 15.0))


@dataclasses.dataclass(frozen=True)
class BoardPose:
    """The true pose of one calibration photo.

    Attributes:
        file: the photo's file name in the directory.
        rotation: R [1], (3, 3): camera coordinates of the board's axes (s, t, normal).
        translation_m: t_vec [m], (3,): the board's origin in camera coordinates.
        camera_position_m, camera_look_at_m, camera_up: the camera's look-at in board coordinates [m].
        corners_px: the markers' true corners (M, 4, 2) [px], sensor positions (the distortion
            applied), in the layout's order and corner convention.
    """

    file: str
    rotation: np.ndarray
    translation_m: np.ndarray
    camera_position_m: np.ndarray
    camera_look_at_m: np.ndarray
    camera_up: np.ndarray
    corners_px: np.ndarray


@dataclasses.dataclass(frozen=True)
class CalibrationPhotos:
    """What :func:`write_calibration_photos` wrote.

    Attributes:
        directory: the directory.
        files: the DNG names, one per view.
        poses: the true pose of each.
        layout: the board.
        exposure_time_s: [s].
        irradiance_w_per_m2: E [W/m^2] on the board.
    """

    directory: Path
    files: tuple[str, ...]
    poses: tuple[BoardPose, ...]
    layout: MarkerLayout
    exposure_time_s: float
    irradiance_w_per_m2: float


def calibration_board_layout(columns: int = BOARD_COLUMNS, rows: int = BOARD_ROWS,
                             side_m: float = BOARD_MARKER_SIDE_M, pitch_m: float = BOARD_PITCH_M,
                             dictionary: str = BOARD_DICTIONARY, black_albedo: float = INK_ALBEDO) -> MarkerLayout:
    """A grid of ``columns`` x ``rows`` markers (ids 0, 1, ... row by row from the top, +t) centred on
    the board's origin, ``pitch_m`` apart, unrotated."""
    placements = []
    for row in range(rows):
        for column in range(columns):
            s = (column - 0.5 * (columns - 1)) * pitch_m
            t = (0.5 * (rows - 1) - row) * pitch_m
            placements.append({"id": row * columns + column, "center_st_m": [s, t], "rotation_deg": 0.0})
    return layout_from_dict({"dictionary": dictionary, "side_m": side_m, "black_albedo": black_albedo,
                             "placements": placements}, "calibration board")


def board_irradiance(plan: CapturePlan, exposure_time_s: float, paper_albedo: float = PAPER_ALBEDO,
                     white_fraction: float = WHITE_FRACTION) -> float:
    """E [W/m^2] that puts the paper (albedo rho) at ``white_fraction`` of the black-to-white range in
    the brightest channel on the optical axis: E = pi f (W - B) g / (rho k_max t)."""
    s = plan.sensor
    k_max = float(np.max(np.asarray(build_sensor(plan).responsivity)))
    return math.pi * white_fraction * (s.white_level_dn - s.black_level_dn) * s.gain_e_per_dn / (
        paper_albedo * k_max * exposure_time_s)


def board_scene(irradiance_w_per_m2: float, paper_albedo: float = PAPER_ALBEDO, dtype=jnp.float64) -> Scene:
    """The board (the receiver z = 0) under a point light on its normal with irradiance E [W/m^2] at
    the origin."""
    light = PointLight(position=jnp.asarray([0.0, 0.0, LIGHT_DISTANCE_M], dtype),
                       intensity=jnp.asarray(irradiance_w_per_m2 * LIGHT_DISTANCE_M**2, dtype))
    return Scene(light=light, receiver=default_receiver(dtype, paper_albedo), occluders=())


def view_plan(plan: CapturePlan, layout: MarkerLayout, view: BoardView, exposure_time_s: float) -> CapturePlan:
    """The plan of one photo: the plan's camera and sensor, moved to ``view`` at the distance that makes
    the board fill ``view.fill`` of the frame; one exposure, the board's markers, supersampled."""
    tilt, azimuth = math.radians(view.tilt_deg), math.radians(view.azimuth_deg)
    direction = np.array([math.sin(tilt) * math.cos(azimuth), math.sin(tilt) * math.sin(azimuth), math.cos(tilt)])
    up = rotation_matrix(-direction, math.radians(view.roll_deg)) @ np.array([0.0, 1.0, 0.0])
    c = plan.camera
    half_width = np.max(np.abs(markers_module.quiet_zone_st(layout)))
    distance = half_width / (0.5 * view.fill) * c.focal_length_m / min(c.sensor_size_m)  # first guess [m]
    rendering = dataclasses.replace(plan.rendering, path="supersampled")
    base = dataclasses.replace(plan, exposures_s=(float(exposure_time_s),), series=(), fiducials_st_m=np.zeros((0, 2)),
                               dark_frames_s=(), unknown=None, write_tiff=False, receiver_cosine_exponent=1.0,
                               rendering=rendering, markers=layout)

    def at(distance_m):
        camera = dataclasses.replace(c, position=distance_m * direction, look_at=np.zeros(3), up=up)
        return dataclasses.replace(base, camera=camera)

    for _ in range(FILL_ITERATIONS):
        distance *= _fill(at(distance), layout) / view.fill
    return at(distance)


def _fill(plan: CapturePlan, layout: MarkerLayout) -> float:
    """The larger of the board's image width / nx and height / ny (sensor positions of the quiet zones)."""
    camera = build_camera(plan)
    st = jnp.asarray(markers_module.quiet_zone_st(layout).reshape(-1, 2))
    pixels, _ = project(camera, receiver_points(default_receiver(), st[:, 0], st[:, 1]))
    pixels = np.asarray(sensor_pixels(build_distortion(plan, camera), pixels))
    span = pixels.max(axis=0) - pixels.min(axis=0)
    return float(max(span[0] / plan.camera.resolution[0], span[1] / plan.camera.resolution[1]))


def write_calibration_photos(directory, plan: CapturePlan, layout: MarkerLayout | None = None,
                             poses=DEFAULT_VIEWS, exposure_time_s: float | None = None, seed: int = 0,
                             paper_albedo: float = PAPER_ALBEDO, white_fraction: float = WHITE_FRACTION,
                             force: bool = False) -> CalibrationPhotos:
    """Photograph the board from every view and write the DNGs, atomically.

    Args:
        directory: the directory to create (missing parents are created).
        plan: the capture plan whose camera and sensor take the photos.
        layout: the board (None: :func:`calibration_board_layout`); its ``black_albedo`` is the ink.
        poses: :class:`BoardView` s, one photo each.
        exposure_time_s: t [s] (None: the plan's first exposure).
        seed: the noise seed; the sensor's fixed patterns (PRNU, hot pixels) are those of a capture
            with the same seed, each photo's noise its own (frame index FRAME_INDEX_OFFSET + k).
        paper_albedo: rho [1] of the sheet.
        white_fraction: the paper's level [1] of the black-to-white range (sets the irradiance).
        force: replace ``directory`` if it exists.

    Returns:
        :class:`CalibrationPhotos`.

    Raises:
        FileExistsError: ``directory`` exists and ``force`` is False.
        PlanError: a view whose board does not fit in the frame, or bad arguments.
    """
    layout = calibration_board_layout() if layout is None else layout
    exposure = float(plan.exposures_s[0] if exposure_time_s is None else exposure_time_s)
    if not exposure > 0.0:
        raise PlanError(f"exposure_time_s must be > 0 s, got {exposure!r}")
    if not 0.0 < white_fraction < 1.0:
        raise PlanError(f"white_fraction must be in (0, 1), got {white_fraction!r}")
    if not layout.black_albedo < paper_albedo <= 1.0:
        raise PlanError(f"paper_albedo must be in ({layout.black_albedo:g}, 1] (above the ink), got {paper_albedo!r}")
    views = tuple(poses)
    if not views:
        raise PlanError("poses must list at least one BoardView, got none")
    target = Path(directory)
    if target.exists() and not force:
        raise FileExistsError(f"output directory exists: {target} (give force=True to replace it)")
    irradiance = board_irradiance(plan, exposure, paper_albedo, white_fraction)
    scene = board_scene(irradiance, paper_albedo)
    setups = []
    for k, view in enumerate(views):
        try:
            setup = prepare(scene, view_plan(plan, layout, view, exposure))
        except PlanError as error:
            raise PlanError(f"poses[{k}] (tilt {view.tilt_deg:g} deg, azimuth {view.azimuth_deg:g} deg): "
                            f"{error}") from None
        name = FILE_PATTERN.format(k + 1)
        setups.append(dataclasses.replace(setup, frames=(FramePlan(FRAME_INDEX_OFFSET + k, 0, exposure, name),)))
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.partial-", dir=target.parent))
    os.chmod(staging, 0o755)
    try:
        for k, setup in enumerate(setups):
            for frame, mosaic in render_frames(setup, seed):
                write_dng(str(staging / frame.file), mosaic, photo_metadata(setup, exposure, k))
        replace_directory(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return CalibrationPhotos(directory=target, files=tuple(s.frames[0].file for s in setups),
                             poses=tuple(_board_pose(s) for s in setups), layout=layout, exposure_time_s=exposure,
                             irradiance_w_per_m2=irradiance)


def photo_metadata(setup, exposure_time_s: float, shot: int):
    """The DNG tags of a photo with the EXIF of a real camera (as :mod:`data_synth.photo_example` writes
    them): exposure as a rational, f-number, focal length, focal-plane resolution, date and time."""
    c = setup.plan.camera
    (nx, ny), (width, height) = c.resolution, c.sensor_size_m
    when = FIRST_SHOT + datetime.timedelta(seconds=SECONDS_BETWEEN_SHOTS * shot)
    return dataclasses.replace(
        dng_metadata(setup, float(exposure_time_s)),
        exposure_time_s=fractions.Fraction(exposure_time_s).limit_denominator(1_000_000),
        f_number=float(setup.plan.sensor.f_number), focal_length_m=float(c.focal_length_m),
        focal_plane_resolution_px_per_m=(nx / width, ny / height), exposure_program=1,
        datetime_original=when.isoformat(timespec="seconds"), lens_model=LENS_MODEL)


def _board_pose(setup) -> BoardPose:
    rotation = np.asarray(setup.camera.world_from_camera, np.float64).T  # camera_from_board (the board is the world)
    position = np.asarray(setup.camera.position, np.float64)
    c = setup.plan.camera
    return BoardPose(file=setup.frames[0].file, rotation=rotation, translation_m=-rotation @ position,
                     camera_position_m=position, camera_look_at_m=np.asarray(c.look_at, np.float64),
                     camera_up=np.asarray(c.up, np.float64), corners_px=np.asarray(setup.marker_pixels[0]))
