"""Lens calibration from photographs of a flat marker board: OpenCV's ``calibrateCamera``, honestly reported.

A flat board of printed markers (a :class:`formats.marker_layout.MarkerLayout`)
is photographed in several tilted poses. Every detected marker corner pairs a
board-plane point (s, t) [m] (z = 0) with its sensor pixel (x, y) [px]; from
those pairs ``cv2.calibrateCameraExtended`` fits the intrinsics and the
Brown-Conrady distortion in OpenCV's parameterisation (k1, k2, p1, p2, k3),
the one :mod:`render.distortion` uses, together with each view's pose, by
Levenberg-Marquardt on the pixel reprojection error.

* :func:`calibrate_lens`: views -> :class:`LensCalibration` (focal length,
  coefficients, their standard errors and covariance, reprojection rms).
* :func:`board_views`: raw Bayer frames of the board -> views, via
  :func:`fit.markers.detect_markers`.

Choices the camera model fixes. The renderer's pinhole camera
(:mod:`render.camera`) puts the principal point at the image centre
((nx - 1) / 2, (ny - 1) / 2) [px] and usually has square pixels, so by
default both are held (``CALIB_FIX_PRINCIPAL_POINT`` with that start,
``CALIB_FIX_ASPECT_RATIO`` with fx / fy = 1): the free intrinsic is one focal
length f [px]. ``model`` picks the free coefficients (:data:`MODELS`); the
others are held at exactly 0.

Pixel convention. OpenCV's pixel coordinates put the centre of the pixel in
column i, row j at (x, y) = (i, j) (its principal-point default is
((w - 1) / 2, (h - 1) / 2), and ``cv2.aruco`` corners are reported in it),
which is the project's convention (:mod:`fit.markers`, :mod:`render.camera`),
so coordinates pass between them unchanged.
``tests/fit/test_lens_calibration.py`` checks that :func:`render.distortion.distort`
of the result reproduces ``cv2.projectPoints``.

Standard errors. OpenCV's ``stdDeviationsIntrinsics`` are
sqrt(diag((J^T J)^-1) sigma^2) with sigma^2 = sum |e|^2 / (2 N - P), the residual
variance per coordinate over N points and P free parameters (intrinsics and
6 per view): they are scaled by the residuals already, and the tests check
them against the scatter of repeated noisy simulations (pulls over 30 seeds
have a spread within [0.6, 1.6]). With ``square_pixels`` OpenCV frees fy
only and reports 0 for fx; fx = fy exactly, so its error is fy's. The
covariance of the free intrinsics is computed here the same way from the
Jacobian of ``cv2.projectPoints`` at the solution (OpenCV does not return it);
its diagonal agrees with OpenCV's errors.

What one view determines (measured by bench/lens_calibration.py; docs/lens_calibration.md). With
the principal point and the aspect ratio fixed, one tilted view of a plane determines f (through
the plane's perspective, Zhang's constraints: :mod:`fit.intrinsics`), k1, k2 and p1, p2: at 30 deg
tilt and 0.1 px corner noise on a 640 x 480 camera (f = 500 px, 80 corners) f to 0.5 px, k1 to
0.0035, k2 to 0.008 (radial2; with p1, p2 free f to 0.76 px), the f error growing as 1 / tilt
towards a frontal view (10 px at 5 deg). A view facing the camera determines no f at all (f and the
distance trade exactly): its normal matrix is singular and :func:`calibrate_lens` refuses it
(MIN_RCOND). k3 is where one view fails: there it is uncertain by 0.09 (0.018 at 0.02 px noise) and
takes k2 with it (0.053 against 0.008 without k3), more than the coefficients of a typical lens,
so "radial3" needs at least :data:`MIN_VIEWS_RADIAL3` views and :data:`SINGLE_VIEW_MODELS` lists
the models fewer views may fit. (k3 stays the weakest term with many views too: k2 to 0.018 with
10 views at 0.1 px, against 0.002 in "radial2"; fit it only if the residuals ask for it.)

References:
    Z. Zhang, "A flexible new technique for camera calibration", IEEE TPAMI 22 (2000) 1330-1334.
    OpenCV, "Camera calibration and 3D reconstruction" (calib3d module documentation):
    ``calibrateCameraExtended``, its flags and ``stdDeviationsIntrinsics``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np

from fit.intrinsics import IntrinsicsError, focal_from_homographies
from fit.markers import MIN_MARKERS, as_layout, detect_markers
from formats.marker_layout import corners_st

# model -> the free coefficients, in OpenCV's order (k1, k2, p1, p2, k3)
MODELS = {
    "none": (),
    "radial1": ("k1",),
    "radial2": ("k1", "k2"),
    "radial3": ("k1", "k2", "k3"),
    "radial2_tangential": ("k1", "k2", "p1", "p2"),
}
COEFFICIENTS = ("k1", "k2", "p1", "p2", "k3")  # OpenCV's order of distCoeffs
SINGLE_VIEW_MODELS = ("none", "radial1", "radial2", "radial2_tangential")  # one tilted view determines these
MIN_VIEWS_RADIAL3 = 3  # views: k3 needs this many (module docstring)
MIN_POINTS_PER_VIEW = 4  # points: OpenCV's minimum per view (a plane's homography)
MAX_RMS_PX = 1.0  # px: a calibration whose reprojection rms exceeds this is refused (a wrong pairing, a bad model)
MIN_RCOND = 1e-12  # [1]: reciprocal condition of the column-scaled normal matrix below this: a parameter is undetermined
FALLBACK_FOCAL_PER_WIDTH = 1.0  # [1]: f = this x nx [px] (a 53 deg horizontal field) when the homographies give none
MAX_ITERATIONS = 200  # Levenberg-Marquardt iterations of calibrateCamera
CRITERIA_EPS = 1e-12  # relative parameter change that ends the iterations
JACOBIAN_COLUMNS = {"fx": 6, "fy": 7, "cx": 8, "cy": 9, "k1": 10, "k2": 11, "p1": 12, "p2": 13, "k3": 14}  # projectPoints'
_STD_INDEX = {"fx": 0, "fy": 1, "cx": 2, "cy": 3, "k1": 4, "k2": 5, "p1": 6, "p2": 7, "k3": 8}  # stdDeviationsIntrinsics


class LensCalibrationError(ValueError):
    """The views cannot give a lens calibration; the message is one line."""


@dataclasses.dataclass(frozen=True)
class LensCalibration:
    """A lens calibration from marker-board views.

    Attributes:
        focal_px: (fx, fy) [px].
        principal_point_px: (cx, cy) [px].
        k1, k2, p1, p2, k3: the distortion coefficients [1] (OpenCV's; :mod:`render.distortion`);
            those the model holds are exactly 0.
        focal_standard_error_px: standard errors [px] of (fx, fy) (with square pixels both are fy's).
        principal_point_standard_error_px: [px], (0, 0) when the principal point is fixed.
        coefficient_standard_errors: standard errors [1] of (k1, k2, p1, p2, k3), 0 where held.
        free_parameters: the names of the free intrinsics, e.g. ("f", "k1", "k2") ("f": fx = fy).
        covariance: covariance of ``free_parameters`` (P, P) [px^2, px, 1], from the Jacobian
            at the solution scaled by the residual variance.
        rms_px: reprojection rms [px] over all points, sqrt(sum |e|^2 / N) (OpenCV's).
        view_rms_px: the same for each view.
        view_labels: the views' labels.
        views, points: how many.
        image_size_px: (nx, ny) [px].
        model: the model name (:data:`MODELS`).
        flags: the ``cv2.CALIB_*`` flags used (an int).
        flag_names: their names.
    """

    focal_px: tuple[float, float]
    principal_point_px: tuple[float, float]
    k1: float
    k2: float
    p1: float
    p2: float
    k3: float
    focal_standard_error_px: tuple[float, float]
    principal_point_standard_error_px: tuple[float, float]
    coefficient_standard_errors: tuple[float, float, float, float, float]
    free_parameters: tuple[str, ...]
    covariance: np.ndarray
    rms_px: float
    view_rms_px: tuple[float, ...]
    view_labels: tuple[str, ...]
    views: int
    points: int
    image_size_px: tuple[int, int]
    model: str
    flags: int
    flag_names: tuple[str, ...]

    @property
    def coefficients(self) -> tuple[float, float, float, float, float]:
        """(k1, k2, p1, p2, k3) [1], OpenCV's distCoeffs order."""
        return (self.k1, self.k2, self.p1, self.p2, self.k3)

    def camera_matrix(self) -> np.ndarray:
        """K (3, 3) [px], float64."""
        (fx, fy), (cx, cy) = self.focal_px, self.principal_point_px
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def lens_distortion(self, dtype=np.float64):
        """The :class:`render.distortion.LensDistortion` of this calibration, in float ``dtype``."""
        import jax.numpy as jnp

        from render.distortion import LensDistortion

        return LensDistortion(focal_px=jnp.asarray(self.focal_px, dtype),
                              principal_point_px=jnp.asarray(self.principal_point_px, dtype),
                              radial=jnp.asarray([self.k1, self.k2, self.k3], dtype),
                              tangential=jnp.asarray([self.p1, self.p2], dtype))

    def as_dict(self) -> dict:
        """The calibration as a JSON object (floats, ints, strings and lists)."""
        return {
            "model": self.model, "focal_px": list(self.focal_px), "principal_point_px": list(self.principal_point_px),
            "coefficients": dict(zip(COEFFICIENTS, self.coefficients)),
            "standard_errors": {"focal_px": list(self.focal_standard_error_px),
                                "principal_point_px": list(self.principal_point_standard_error_px),
                                **dict(zip(COEFFICIENTS, self.coefficient_standard_errors))},
            "free_parameters": list(self.free_parameters), "covariance": self.covariance.tolist(),
            "rms_px": self.rms_px, "view_rms_px": dict(zip(self.view_labels, self.view_rms_px)),
            "views": self.views, "points": self.points, "image_size_px": list(self.image_size_px),
            "flags": self.flags, "flag_names": list(self.flag_names),
        }


def model_flags(model: str, fix_principal_point: bool = True, square_pixels: bool = True) -> tuple[int, tuple[str, ...]]:
    """The ``cv2.CALIB_*`` flags (an int and the names) of a model, with CALIB_USE_INTRINSIC_GUESS."""
    import cv2

    if model not in MODELS:
        raise LensCalibrationError(f"model must be one of {', '.join(MODELS)}, got {model!r}")
    free = MODELS[model]
    names = ["CALIB_USE_INTRINSIC_GUESS"]
    if fix_principal_point:
        names.append("CALIB_FIX_PRINCIPAL_POINT")
    if square_pixels:
        names.append("CALIB_FIX_ASPECT_RATIO")
    names += [f"CALIB_FIX_{k.upper()}" for k in ("k1", "k2", "k3") if k not in free]
    if "p1" not in free:
        names.append("CALIB_ZERO_TANGENT_DIST")
    flags = 0
    for name in names:
        flags |= int(getattr(cv2, name))
    return flags, tuple(names)


def _free_parameters(model: str, fix_principal_point: bool, square_pixels: bool) -> tuple[str, ...]:
    focal = ("f",) if square_pixels else ("fx", "fy")
    centre = () if fix_principal_point else ("cx", "cy")
    return focal + centre + tuple(k for k in COEFFICIENTS if k in MODELS[model])


def _checked_views(views) -> list[tuple[np.ndarray, np.ndarray, str]]:
    if len(views) == 0:
        raise LensCalibrationError("views: none given; a lens calibration needs at least 1 view of the board")
    checked = []
    for n, view in enumerate(views):
        if len(view) != 3:
            raise LensCalibrationError(f"views[{n}] must be (object_st [m], image_px [px], label), got {len(view)} items")
        object_st, image_px, label = np.asarray(view[0], np.float64), np.asarray(view[1], np.float64), str(view[2])
        if object_st.ndim != 2 or object_st.shape[1] != 2 or image_px.shape != object_st.shape:
            raise LensCalibrationError(f"{label}: object_st and image_px must both be (M, 2), got {object_st.shape} m "
                                       f"and {image_px.shape} px")
        if not (np.all(np.isfinite(object_st)) and np.all(np.isfinite(image_px))):
            raise LensCalibrationError(f"{label}: object_st [m] and image_px [px] must be finite")
        if object_st.shape[0] < MIN_POINTS_PER_VIEW:
            raise LensCalibrationError(f"{label}: {object_st.shape[0]} points; a view needs at least "
                                       f"{MIN_POINTS_PER_VIEW}")
        checked.append((object_st, image_px, label))
    return checked


def initial_focal(views, image_size, principal_point) -> float:
    """A starting f [px]: Zhang's estimate from the views' homographies (:mod:`fit.intrinsics`), or
    FALLBACK_FOCAL_PER_WIDTH x nx when they give none (every view facing the camera)."""
    import cv2

    homographies = []
    for object_st, image_px, _ in views:
        h, _ = cv2.findHomography(object_st, image_px, 0)
        if h is not None and np.all(np.isfinite(h)):
            homographies.append(h)
    try:
        focal = focal_from_homographies(homographies, principal_point, image_size_px=image_size).focal_px
    except (IntrinsicsError, ValueError):
        focal = math.nan
    return focal if math.isfinite(focal) and focal > 0.0 else FALLBACK_FOCAL_PER_WIDTH * float(image_size[0])


def _jacobian_covariance(views, rvecs, tvecs, camera, distortion, free, square_pixels, aspect):
    """(covariance of the free intrinsics, reciprocal condition of the column-scaled normal matrix,
    residuals (N, 2) [px]) at the solution, from cv2.projectPoints' Jacobian."""
    import cv2

    count = len(views)
    blocks, residuals = [], []
    intrinsic_count = len(free)
    for v, ((object_st, image_px, _), rvec, tvec) in enumerate(zip(views, rvecs, tvecs)):
        points = np.column_stack([object_st, np.zeros(len(object_st))])
        projected, jacobian = cv2.projectPoints(points, rvec, tvec, camera, distortion)
        residuals.append(projected.reshape(-1, 2) - image_px)
        block = np.zeros((jacobian.shape[0], intrinsic_count + 6 * count))
        for c, name in enumerate(free):
            if name == "f":  # fx = aspect fy, fy free
                block[:, c] = aspect * jacobian[:, JACOBIAN_COLUMNS["fx"]] + jacobian[:, JACOBIAN_COLUMNS["fy"]]
            else:
                block[:, c] = jacobian[:, JACOBIAN_COLUMNS[name]]
        block[:, intrinsic_count + 6 * v: intrinsic_count + 6 * v + 6] = jacobian[:, :6]
        blocks.append(block)
    j = np.concatenate(blocks)
    residuals = np.concatenate(residuals)
    normal = j.T @ j
    scale = np.sqrt(np.diag(normal))
    if not np.all(scale > 0.0):
        return None, 0.0, residuals
    eigen = np.linalg.eigvalsh(normal / np.outer(scale, scale))
    rcond = float(eigen[0] / eigen[-1]) if eigen[-1] > 0 else 0.0
    if rcond < MIN_RCOND:
        return None, rcond, residuals
    dof = residuals.size - normal.shape[0]
    variance = float(np.sum(residuals**2)) / dof
    covariance = np.linalg.inv(normal)[:intrinsic_count, :intrinsic_count] * variance
    return covariance, rcond, residuals


def calibrate_lens(views, image_size, *, model: str = "radial2", fix_principal_point: bool = True,
                   square_pixels: bool = True, initial_focal_px: float | None = None,
                   max_rms_px: float = MAX_RMS_PX) -> LensCalibration:
    """Intrinsics and distortion from views of a flat board (``cv2.calibrateCameraExtended``).

    Args:
        views: a list of (object_st, image_px, label): the board-plane points (s, t) [m], (M_i, 2)
            (z = 0), their sensor pixels (x, y) [px], (M_i, 2), in the project's and OpenCV's
            convention (pixel (i, j)'s centre at (i, j)), and a label naming the view in messages.
        image_size: (nx, ny) [px].
        model: which coefficients are free (:data:`MODELS`): "none", "radial1" (k1), "radial2"
            (k1, k2; default), "radial3" (k1, k2, k3), "radial2_tangential" (k1, k2, p1, p2).
        fix_principal_point: hold (cx, cy) at ((nx - 1) / 2, (ny - 1) / 2) [px] (the renderer's camera
            requires it); else it is fitted from that start.
        square_pixels: hold fx / fy = 1 (CALIB_FIX_ASPECT_RATIO).
        initial_focal_px: the starting f [px]; None: :func:`initial_focal`.
        max_rms_px: the largest acceptable reprojection rms [px].

    Returns:
        :class:`LensCalibration`.

    Raises:
        LensCalibrationError: too few points (under MIN_POINTS_PER_VIEW in a view, or fewer coordinates
            than free parameters plus one); fewer than MIN_VIEWS_RADIAL3 views with a model outside SINGLE_VIEW_MODELS; an
            undetermined parameter (e.g. every view facing the camera); a non-finite result; a
            reprojection rms above ``max_rms_px`` (naming the worst view).
    """
    import cv2

    flags, flag_names = model_flags(model, fix_principal_point, square_pixels)
    try:
        nx, ny = (int(n) for n in image_size)
    except (TypeError, ValueError):
        raise LensCalibrationError(f"image_size must be (nx, ny) [px], got {image_size!r}") from None
    if nx < 1 or ny < 1 or (nx, ny) != tuple(image_size):
        raise LensCalibrationError(f"image_size must be two positive integers (nx, ny) [px], got {tuple(image_size)}")
    views = _checked_views(views)
    if len(views) < MIN_VIEWS_RADIAL3 and model not in SINGLE_VIEW_MODELS:
        labels = ", ".join(v[2] for v in views)
        raise LensCalibrationError(f"views: {len(views)} view(s) ({labels}) do not determine model {model!r} (k3 "
                                   f"needs at least {MIN_VIEWS_RADIAL3} tilted views); use one of "
                                   f"{', '.join(SINGLE_VIEW_MODELS)} or add views")
    free = _free_parameters(model, fix_principal_point, square_pixels)
    points = sum(len(v[0]) for v in views)
    parameters = len(free) + 6 * len(views)
    if 2 * points <= parameters:
        raise LensCalibrationError(f"views: {points} points give {2 * points} coordinates for {parameters} free "
                                   f"parameters ({len(free)} intrinsics and 6 per view); add points or views")
    centre = ((nx - 1) / 2.0, (ny - 1) / 2.0)
    if initial_focal_px is None:
        focal = initial_focal(views, (nx, ny), centre)
    else:
        focal = float(initial_focal_px)
        if not (math.isfinite(focal) and focal > 0.0):
            raise LensCalibrationError(f"initial_focal_px must be a finite f > 0 px, got {initial_focal_px!r}")
    camera = np.array([[focal, 0.0, centre[0]], [0.0, focal, centre[1]], [0.0, 0.0, 1.0]])
    object_points = [np.column_stack([o, np.zeros(len(o))]).astype(np.float32) for o, _, _ in views]
    image_points = [i.astype(np.float32).reshape(-1, 1, 2) for _, i, _ in views]
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, MAX_ITERATIONS, CRITERIA_EPS)
    try:
        (_, camera, distortion, rvecs, tvecs, std_intrinsics, _, _) = cv2.calibrateCameraExtended(
            object_points, image_points, (nx, ny), camera, np.zeros(5), flags=flags, criteria=criteria)
    except cv2.error as error:
        message = " ".join(str(error).split())
        raise LensCalibrationError(f"views: cv2.calibrateCameraExtended failed: {message[-200:]}") from None
    distortion = np.asarray(distortion, np.float64).ravel()[:5]
    std = np.asarray(std_intrinsics, np.float64).ravel()
    if not (np.all(np.isfinite(camera)) and np.all(np.isfinite(distortion)) and np.all(np.isfinite(std[:9]))):
        raise LensCalibrationError(f"views: the calibration is not finite (f = {camera[0, 0]:.6g} px, "
                                   f"coefficients {np.array2string(distortion, precision=4)})")
    aspect = camera[0, 0] / camera[1, 1]
    covariance, rcond, residuals = _jacobian_covariance(views, rvecs, tvecs, camera, distortion, free,
                                                        square_pixels, aspect)
    if covariance is None:
        raise LensCalibrationError(f"views: the {len(views)} view(s) do not determine {', '.join(free)} (normal "
                                   f"matrix reciprocal condition {rcond:.2g} < {MIN_RCOND:g}); tilt the board "
                                   f"(20 to 45 deg) in several views")
    errors = np.sum(residuals**2, axis=1)
    split = np.cumsum([len(v[0]) for v in views])[:-1]
    view_rms = tuple(float(np.sqrt(np.mean(e))) for e in np.split(errors, split))
    rms = float(np.sqrt(np.mean(errors)))
    if not rms <= max_rms_px:
        worst = int(np.argmax(view_rms))
        raise LensCalibrationError(f"{views[worst][2]}: reprojection rms {view_rms[worst]:.3g} px (all views "
                                   f"{rms:.3g} px) exceeds {max_rms_px:g} px; a wrong corner pairing or model "
                                   f"{model!r} too simple for the lens")
    fy_error = float(std[_STD_INDEX["fy"]])
    focal_error = (abs(aspect) * fy_error, fy_error) if square_pixels else (float(std[0]), fy_error)
    return LensCalibration(
        focal_px=(float(camera[0, 0]), float(camera[1, 1])), principal_point_px=(float(camera[0, 2]), float(camera[1, 2])),
        k1=float(distortion[0]), k2=float(distortion[1]), p1=float(distortion[2]), p2=float(distortion[3]),
        k3=float(distortion[4]), focal_standard_error_px=focal_error,
        principal_point_standard_error_px=(float(std[2]), float(std[3])),
        coefficient_standard_errors=tuple(float(std[_STD_INDEX[k]]) for k in COEFFICIENTS),
        free_parameters=free, covariance=covariance, rms_px=rms, view_rms_px=view_rms,
        view_labels=tuple(v[2] for v in views), views=len(views), points=points, image_size_px=(nx, ny),
        model=model, flags=flags, flag_names=flag_names)


# --- views from raw frames of the board --------------------------------------------------------------


class BoardViews(NamedTuple):
    """Views of a marker board (for :func:`calibrate_lens`) and the frames left out.

    Attributes:
        views: (object_st (M, 2) [m], image_px (M, 2) [px], label) per usable frame.
        dropped: (label, reason) per frame left out.
    """

    views: list
    dropped: list


def board_views(frames, layout, *, refinement: str = "lines", psf_sigma_px: float = 0.0,
                min_markers: int = MIN_MARKERS) -> BoardViews:
    """Detect the layout's markers in raw frames of the board and pair their corners with the layout's.

    Args:
        frames: a list of (mosaic_dn (ny, nx) [DN], black_level_dn [DN], white_level_dn [DN] or None,
            cfa_pattern, label).
        layout: the board's :class:`formats.marker_layout.MarkerLayout` (or its JSON object).
        refinement, psf_sigma_px: passed to :func:`fit.markers.detect_markers`.
        min_markers: a frame with fewer distinct markers found is dropped.

    Returns:
        :class:`BoardViews`: each usable frame's detected corners (x, y) [px] with the layout's corners
        (s, t) [m] (4 per marker, in the layout's corner order, markers by id); an id found twice is
        ambiguous and left out.

    Raises:
        LensCalibrationError: no frame gives a view (the message lists why each was dropped).
    """
    layout = as_layout(layout)
    layout_corners = dict(zip(layout.ids, corners_st(layout)))
    views, dropped = [], []
    for frame in frames:
        mosaic_dn, black_level_dn, white_level_dn, cfa_pattern, label = frame
        detections = detect_markers(mosaic_dn, black_level_dn, cfa_pattern, layout, white_level_dn,
                                    refinement=refinement, psf_sigma_px=psf_sigma_px)
        ids = [d.id for d in detections]
        unique = [d for d in detections if ids.count(d.id) == 1 and d.id in layout_corners]
        if len(unique) < min_markers:
            listed = f" (ids {', '.join(str(d.id) for d in unique)})" if unique else ""
            dropped.append((str(label), f"{len(unique)} of {len(layout.ids)} markers found{listed}; a view needs "
                                        f"at least {min_markers}"))
            continue
        object_st = np.concatenate([layout_corners[d.id] for d in unique])
        image_px = np.concatenate([np.asarray(d.corners_px, np.float64) for d in unique])
        views.append((object_st, image_px, str(label)))
    if not views:
        reasons = "; ".join(f"{label}: {reason}" for label, reason in dropped) or "no frames given"
        raise LensCalibrationError(f"board_views: no frame gives a view of the board ({reasons})")
    return BoardViews(views, dropped)
