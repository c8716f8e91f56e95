"""Printed ArUco markers found in raw frames: the pixel-to-receiver homography and the pixels to leave out.

The receiver carries square ArUco markers at known places (a marker layout,
``docs/markers.md``; the format and the corner convention are
:mod:`formats.marker_layout`'). This module finds them in a frame and turns
them into what the fitter needs:

* :func:`grey_image`: a raw Bayer mosaic made grey. The receiver and the
  printed black are grey, so every CFA site sees the same picture through
  its own gain; the four sites' gains are estimated robustly (the median
  ratio of each site to its 2 x 2 cell's mean) and divided out, giving a
  full-resolution grey image with nothing interpolated.
* :func:`detect_markers`: ``cv2.aruco.ArucoDetector`` (OpenCV's maintained
  implementation) finds and decodes the markers in an 8-bit copy; each
  corner is then refined on the float image by fitting the four outer edges
  of the black border as straight lines (sub-pixel edge positions by the
  area method, see :func:`refine_corners`) and intersecting them.
* :func:`marker_homography`: the homography from all corners (normalised
  DLT, then Gauss-Newton on the pixel reprojection error), its reprojection
  errors, and a residual test that drops a wrong or badly refined marker.
  Fewer than 4 markers is a :class:`MarkerError` naming the frame.
* :func:`marker_mask`: the pixels whose square touches a marker (plus a
  margin), to be left out of the fit.
* :func:`combine_frames` / :func:`pose_markers`: a pose's frames share one
  geometry, so they are combined (exposure-weighted mean of the unclipped
  values) before the detection.

Pixel coordinates follow the project's (and OpenCV's) convention: the centre
of the pixel in row j, column i is (x, y) = (i, j).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import scipy.optimize
import scipy.spatial

from formats.marker_layout import MarkerLayout, corners_st, layout_from_dict
from render.bayer import CFA_PATTERNS

MIN_MARKERS = 4  # a homography from markers needs at least this many
OUTLIER_RESIDUAL_PX = 0.5  # px: a marker whose largest corner residual exceeds this is dropped (while > 4 remain)
GAIN_SIGNAL_FRACTION = 0.3  # [1] of the 99th percentile: 2 x 2 cells darker than this do not set the CFA gains
DETECTION_PERCENTILE = 99.5  # percent: the grey level mapped to 255 in the detector's 8-bit image
EDGE_END_CELLS = 1.0  # cells at each end of a side left out of its line fit (the corners' neighbourhoods)
PSF_REACH_SIGMAS = 2.5  # sigmas: how far a Gaussian PSF spreads an edge (0.6 % of the step beyond)
LEVEL_GAP_PX = 0.5  # px: margin for the line's error, beyond a pixel's reach across the edge
LEVEL_BAND_PX = 1.0  # px: the narrowest band the black and white levels are read from
MAX_WINDOW_PX = 4.0  # px: the edge profile's half-length at most (more only adds noise)
REFINE_ITERATIONS = 3  # line fits per marker, each centred on the last one's lines
CLIP_SIGMA = 4.0  # robust sigmas: edge points and level pixels farther off are dropped
MIN_EDGE_POINTS = 4  # sub-pixel edge points a side needs for its line
REFINEMENTS = ("lines", "cornersubpix", "opencv")
CORNERSUBPIX_CRITERIA = (3, 100, 1e-4)  # cv2.TERM_CRITERIA_EPS + MAX_ITER, 100 iterations, 1e-4 px
DEFAULT_MASK_MARGIN_PX = 1.0  # px: beyond the pixel square, for PSF and corner error


class MarkerError(ValueError):
    """Markers cannot give a homography for a frame; the message is one line naming the frame."""


@dataclasses.dataclass(frozen=True)
class Detection:
    """One marker found in a frame.

    Attributes:
        id: its dictionary id.
        corners_px: corners (x, y) [px], (4, 2), in the layout's corner order
            (OpenCV's: top-left, top-right, bottom-right, bottom-left of the
            marker image).
        edge_rms_px: rms [px] of the sub-pixel edge points about the four
            fitted lines (the refinement's quality; NaN without line refinement).
        detector_corners_px: OpenCV's own corners [px], (4, 2), before refinement.
        cell_px: the narrowest width [px] of the black border in the image
            (the line refinement needs about 3 + 5 sigma_psf px, docs/markers.md).
    """

    id: int
    corners_px: np.ndarray
    edge_rms_px: float
    detector_corners_px: np.ndarray
    cell_px: float


@dataclasses.dataclass(frozen=True)
class MarkerFit:
    """The pixel-to-receiver homography of a frame from its markers.

    Attributes:
        receiver_from_pixel: H (3, 3), (s, t, 1) ~ H (x, y, 1): pixels [px]
            to receiver-plane (s, t) [m]; H[2, 2] = 1.
        pixel_from_receiver: its inverse, (3, 3), H[2, 2] = 1.
        ids: the markers used, in the layout's order.
        rejected_ids: markers found but dropped by the residual test.
        missing_ids: markers of the layout not found.
        residuals_px: reprojection error [px] of every used corner, (len(ids), 4):
            |pixel_from_receiver(layout corner) - detected corner|.
        rms_px, max_px: their rms and largest value [px].
        frame: the label the fit was made for.
    """

    receiver_from_pixel: np.ndarray
    pixel_from_receiver: np.ndarray
    ids: tuple[int, ...]
    rejected_ids: tuple[int, ...]
    missing_ids: tuple[int, ...]
    residuals_px: np.ndarray
    rms_px: float
    max_px: float
    frame: str


def as_layout(layout) -> MarkerLayout:
    """A :class:`formats.marker_layout.MarkerLayout`, or a parsed ``markers`` JSON object checked into one."""
    return layout if isinstance(layout, MarkerLayout) else layout_from_dict(layout)


# --- grey image -----------------------------------------------------------------------------------


def cfa_gains(mosaic_dn, black_level_dn, white_level_dn=None) -> np.ndarray:
    """Relative gains [1] of the four CFA sites, (2, 2) by position in the 2 x 2 cell (mean 1).

    For each 2 x 2 cell whose mean is above GAIN_SIGNAL_FRACTION of the 99th
    percentile and that holds no clipped sample, each site's value over the
    cell's mean; a site's gain is the median of that ratio. On a grey scene
    the ratio is the site's gain everywhere except in the few cells across an
    edge, which the median ignores.
    """
    values = np.asarray(mosaic_dn, np.float64) - float(black_level_dn)
    ny, nx = values.shape
    cells = values[: ny - ny % 2, : nx - nx % 2].reshape(ny // 2, 2, nx // 2, 2).transpose(1, 3, 0, 2)
    mean = cells.mean(axis=(0, 1))
    good = mean > GAIN_SIGNAL_FRACTION * np.percentile(mean, 99.0)
    if white_level_dn is not None:
        good &= np.all(cells < float(white_level_dn) - float(black_level_dn), axis=(0, 1))
    if not good.any():
        raise ValueError("cfa_gains: no 2 x 2 cell is bright and unclipped; cannot equalise the CFA sites")
    gains = np.array([[np.median(cells[a, b][good] / mean[good]) for b in range(2)] for a in range(2)])
    return gains / gains.mean()


def grey_image(mosaic_dn, black_level_dn, cfa_pattern: str, white_level_dn=None) -> np.ndarray:
    """A full-resolution grey image [DN above black, in the sites' mean gain] from a raw Bayer mosaic.

    Each CFA site's black-subtracted values are divided by its gain
    (:func:`cfa_gains`), so a grey scene gives a flat mosaic; nothing is
    interpolated, every pixel keeps its own square (the edge positions stay
    where the pixels put them).

    Args:
        mosaic_dn: raw values [DN], (ny, nx), any real dtype.
        black_level_dn: black level [DN].
        cfa_pattern: "RGGB", "BGGR", "GRBG" or "GBRG" (checked; the gains are
            estimated per site whatever the colours).
        white_level_dn: clipping level [DN], or None: clipped cells are then
            not recognised when the gains are estimated.

    Returns:
        float64 (ny, nx).
    """
    if cfa_pattern not in CFA_PATTERNS:
        raise ValueError(f"cfa_pattern must be one of {', '.join(CFA_PATTERNS)}, got {cfa_pattern!r}")
    values = np.asarray(mosaic_dn, np.float64) - float(black_level_dn)
    gains = cfa_gains(mosaic_dn, black_level_dn, white_level_dn)
    grey = values.copy()
    for a in range(2):
        for b in range(2):
            grey[a::2, b::2] /= gains[a, b]
    return grey


def combine_frames(mosaics, exposures_s, black_level_dn, white_level_dn) -> np.ndarray:
    """Frames of one pose (one geometry, several exposures) as one mosaic [DN] at the longest exposure.

    Per pixel, black + t_max sum_f (v_f - black) / sum_f t_f over the frames
    where it is below the white level (the exposure-weighted mean of its rate:
    the brackets add their signal and a clipped frame drops out); a pixel
    clipped in every frame keeps the white level. float64 (ny, nx).
    """
    stack = np.stack([np.asarray(m, np.float64) for m in mosaics])
    times = np.asarray(exposures_s, np.float64).reshape(-1, 1, 1)
    if stack.shape[0] != times.shape[0]:
        raise ValueError(f"combine_frames: {stack.shape[0]} mosaics but {times.shape[0]} exposure times")
    unclipped = stack < float(white_level_dn)
    total_time = np.sum(np.where(unclipped, times, 0.0), axis=0)
    signal = np.sum(np.where(unclipped, stack - float(black_level_dn), 0.0), axis=0)
    rate = signal / np.where(total_time > 0.0, total_time, 1.0)
    return np.where(total_time > 0.0, float(black_level_dn) + rate * float(times.max()), float(white_level_dn))


# --- detection ------------------------------------------------------------------------------------


def detector_image(grey: np.ndarray) -> np.ndarray:
    """The 8-bit image handed to the detector: grey / its DETECTION_PERCENTILE percentile x 255, clipped."""
    top = float(np.percentile(grey, DETECTION_PERCENTILE))
    scale = 255.0 / top if top > 0.0 else 1.0
    return np.clip(np.rint(grey * scale), 0, 255).astype(np.uint8)


def detect_markers(mosaic_dn, black_level_dn, cfa_pattern: str, layout, white_level_dn=None,
                   refinement: str = "lines", psf_sigma_px: float = 0.0) -> list[Detection]:
    """Find the layout's markers in a raw mosaic.

    Args:
        mosaic_dn: raw values [DN], (ny, nx) (a frame, or :func:`combine_frames`).
        black_level_dn, white_level_dn: [DN] (white: None if unknown).
        cfa_pattern: the Bayer pattern.
        layout: a :class:`formats.marker_layout.MarkerLayout` or its JSON object.
        refinement: how the corners are made sub-pixel: "lines" (default, the
            most accurate: docs/markers.md), "cornersubpix" (``cv2.cornerSubPix``
            on the float grey image) or "opencv" (the detector's own
            ``CORNER_REFINE_SUBPIX`` on its 8-bit image).
        psf_sigma_px: a known Gaussian PSF sigma [px]: the line refinement
            reads the black and white levels that much farther from the edge.

    Returns:
        One :class:`Detection` per marker found whose id is in the layout,
        sorted by id (an id found twice gives two detections; see
        :func:`marker_homography`).
    """
    import cv2

    layout = as_layout(layout)
    if refinement not in REFINEMENTS:
        raise ValueError(f"refinement must be one of {', '.join(REFINEMENTS)}, got {refinement!r}")
    grey = grey_image(mosaic_dn, black_level_dn, cfa_pattern, white_level_dn)
    parameters = cv2.aruco.DetectorParameters()
    parameters.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, layout.dictionary)),
                                       parameters)
    found, ids, _ = detector.detectMarkers(detector_image(grey))
    wanted = set(layout.ids)
    detections = []
    for corners, marker_id in zip(found, [] if ids is None else ids.ravel()):
        if int(marker_id) not in wanted:
            continue
        start = np.asarray(corners, np.float64).reshape(4, 2)
        rms = math.nan
        if refinement == "lines":
            refined, rms = refine_corners(grey, start, layout.cells_per_side, psf_sigma_px)
        elif refinement == "cornersubpix":
            refined = _corner_subpix(grey, start, layout.cells_per_side)
        else:
            refined = start
        if refined is None:  # the edges could not be fitted (too close to the frame's border)
            continue
        detections.append(Detection(int(marker_id), refined, float(rms), start,
                                    border_width(refined, layout.cells_per_side)))
    return sorted(detections, key=lambda d: d.id)


def border_width(corners, cells: int) -> float:
    """The narrowest width [px] of a marker's one-cell border in the image: each side's distance to the
    opposite side's corners, over the cells per side."""
    corners = np.asarray(corners, np.float64)
    widths = []
    for k in range(4):
        start, end = corners[k], corners[(k + 1) % 4]
        tangent = (end - start) / max(float(np.linalg.norm(end - start)), 1e-300)
        normal = np.array([-tangent[1], tangent[0]])
        widths.extend(abs((corners[(k + j) % 4] - start) @ normal) for j in (2, 3))
    return float(min(widths)) / cells


def _corner_subpix(grey: np.ndarray, corners: np.ndarray, cells: int) -> np.ndarray:
    import cv2

    side = np.mean(np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1))
    half = max(2, int(round(0.5 * side / cells)))  # half a cell: the window sees one corner only
    image = np.ascontiguousarray(grey, np.float32)
    points = np.ascontiguousarray(corners, np.float32).reshape(-1, 1, 2)
    return cv2.cornerSubPix(image, points, (half, half), (-1, -1), CORNERSUBPIX_CRITERIA).reshape(4, 2).astype(
        np.float64)


# --- sub-pixel corners from the border's edges ------------------------------------------------------


def refine_corners(grey: np.ndarray, corners: np.ndarray, cells: int, psf_sigma_px: float = 0.0):
    """Corners [px] (4, 2) refined by fitting the four outer edges of the black border as lines.

    For each side, away from its ends (EDGE_END_CELLS cells), the edge is
    crossed by short profiles along the image axis closest to its normal
    (one per pixel column, or row). The white and black levels W(x, y) and
    B(x, y) are planes fitted to the marker's whole ring: the pixels just
    outside the edges (the quiet zone) and just inside (the border), from
    LEVEL_GAP_PX beyond a pixel's reach across the edge (its half-extent
    along the normal plus PSF_REACH_SIGMAS sigma_psf) to one cell minus that
    reach. The edge's position on a profile follows from the area method:
    the black length of a window [w0 - 1/2, w1 + 1/2] is the sum of the
    pixels' black fractions (W - v) / (W - B), which is exact for a straight
    edge under pixel-square integration and any symmetric PSF (a pixel
    column averages the edge's position over its width, and a straight
    edge's position is linear along it). A line is fitted to the positions
    (CLIP_SIGMA clipping: hot pixels, a scratch), and adjacent lines are
    intersected. REFINE_ITERATIONS passes, each centred on the last one's lines.

    Args:
        grey: the grey image (:func:`grey_image`), (ny, nx).
        corners: starting corners [px], (4, 2), in the layout's order.
        cells: cells per marker side (n + 2).
        psf_sigma_px: known PSF sigma [px].

    Returns:
        (corners (4, 2), rms [px] of the edge points about their lines), or
        (None, nan) when a side has too few usable profiles.
    """
    corners = np.asarray(corners, np.float64)
    rms = math.nan
    for _ in range(REFINE_ITERATIONS):
        sides = [_Side(grey.shape, corners, k, cells, psf_sigma_px) for k in range(4)]
        if any(side.columns.size < MIN_EDGE_POINTS for side in sides):
            return None, math.nan
        fitted = _side_lines(grey, sides)
        if fitted is None:
            return None, math.nan
        new = np.empty_like(corners)
        for k in range(4):
            point = np.cross(fitted[k - 1][0], fitted[k][0])  # corner k: the end of side k - 1, the start of side k
            if abs(point[2]) < 1e-12:
                return None, math.nan
            new[k] = point[:2] / point[2]
        corners = new
        rms = float(np.sqrt(np.mean(np.square([f[1] for f in fitted]))))
    return corners, rms


class _Side:
    """Side k of a marker (corner k to corner k + 1) in the (u, w) frame of its profiles.

    w is the image axis closest to the side's normal (y for a near-horizontal
    side), u the other; ``columns`` are the integer u of the profiles and
    ``line_w`` the current line's w there.
    """

    def __init__(self, shape, corners, k, cells, psf_sigma_px):
        start, end = corners[k], corners[(k + 1) % 4]
        direction = end - start
        length = float(np.linalg.norm(direction))
        tangent = direction / max(length, 1e-300)
        normal = np.array([-tangent[1], tangent[0]])
        far_side = 0.5 * (corners[(k + 2) % 4] + corners[(k + 3) % 4])
        across = (far_side - start) @ normal
        if across > 0.0:
            normal = -normal  # outwards: the white quiet zone; inside is the black border
        cell = abs(across) / cells  # the border's width [px] across this edge (perspective: not length / cells)
        reach = 0.5 * (abs(normal[0]) + abs(normal[1])) + PSF_REACH_SIGMAS * psf_sigma_px  # a pixel's reach across
        self.gap = reach + LEVEL_GAP_PX  # nearer than this to the edge, a pixel may straddle it
        self.far = max(self.gap + LEVEL_BAND_PX, cell - self.gap)  # farther inside, it may touch the next cell
        self.window = float(np.clip(self.far, self.gap, MAX_WINDOW_PX + reach))
        self.axis_w = 1 if abs(normal[1]) >= abs(normal[0]) else 0
        self.axis_u = 1 - self.axis_w
        ny, nx = shape
        self.n_u, self.n_w = (nx, ny) if self.axis_w == 1 else (ny, nx)
        self.outward = 1.0 if normal[self.axis_w] > 0.0 else -1.0  # the white side's sign along w
        self.cos = abs(normal[self.axis_w])
        slope = tangent[self.axis_w] / tangent[self.axis_u]
        skip = EDGE_END_CELLS * length / cells
        u_start, u_end = sorted((start[self.axis_u] + tangent[self.axis_u] * skip,
                                 end[self.axis_u] - tangent[self.axis_u] * skip))
        columns = np.arange(math.ceil(u_start), math.floor(u_end) + 1)
        self.columns = columns[(columns >= 0) & (columns < self.n_u)]
        self.line_w = start[self.axis_w] + slope * (self.columns - start[self.axis_u])

    def _image(self, grey):
        return grey if self.axis_w == 1 else grey.T

    def _xy(self, u, w):
        return (u, w) if self.axis_w == 1 else (w, u)

    def band(self, grey, side):
        """(x, y, value, u) of the pixels gap .. far from the edge, on the white (side +1) or black (-1) side."""
        image = self._image(grey)
        reach = int(math.ceil(self.far / self.cos)) + 1
        rows = np.rint(self.line_w)[:, None].astype(int) + np.arange(-reach, reach + 1)[None, :]
        u = np.broadcast_to(self.columns[:, None], rows.shape)
        distance = (rows - self.line_w[:, None]) * self.cos * self.outward * side  # > 0 on the chosen side
        selected = (rows >= 0) & (rows < self.n_w) & (distance >= self.gap) & (distance <= self.far)
        x, y = self._xy(u[selected], rows[selected])
        return x.astype(float), y.astype(float), image[rows[selected], u[selected]], u[selected].astype(float)

    def line(self, grey, white, black):
        """(homogeneous line (3,) a x + b y + c = 0, rms [px] of the edge points about it), or None.

        ``white``, ``black``: the levels, functions of (x, y, u) [px].
        """
        image = self._image(grey)
        half = self.window / self.cos
        positions, used = [], []
        for u, w_line in zip(self.columns, self.line_w):
            w0, w1 = math.ceil(w_line - half), math.floor(w_line + half)
            if w0 < 0 or w1 >= self.n_w or w1 - w0 < 1:
                continue
            w = np.arange(w0, w1 + 1)
            x, y = self._xy(np.full(w.shape, u, float), w.astype(float))
            level_w, level_b = white(x, y, float(u)), black(x, y, float(u))
            contrast = level_w - level_b
            if not np.all(contrast > 0.0):
                continue
            dark = np.sum((level_w - image[w, u]) / contrast)  # the black length of the window [px]
            positions.append(w0 - 0.5 + dark if self.outward > 0.0 else w1 + 0.5 - dark)
            used.append(u)
        if len(used) < MIN_EDGE_POINTS:
            return None
        u, w = np.asarray(used, np.float64), np.asarray(positions)
        keep = np.ones(u.size, bool)
        for _ in range(3):
            coefficients = np.polyfit(u[keep], w[keep], 1)
            residual = w - np.polyval(coefficients, u)
            spread = 1.4826 * np.median(np.abs(residual[keep] - np.median(residual[keep])))
            new_keep = np.abs(residual) <= CLIP_SIGMA * max(spread, 1e-6)
            if new_keep.sum() < MIN_EDGE_POINTS or np.array_equal(new_keep, keep):
                break
            keep = new_keep
        slope, intercept = np.polyfit(u[keep], w[keep], 1)
        rms = float(np.sqrt(np.mean(np.square(w[keep] - (intercept + slope * u[keep])))) * self.cos)
        line = np.zeros(3)  # w = intercept + slope u  ->  slope u - w + intercept = 0, in (x, y)
        line[self.axis_u], line[self.axis_w], line[2] = slope, -1.0, intercept
        return line, rms


def _side_lines(grey, sides):
    """Each side's (line, rms) (see :meth:`_Side.line`), or None.

    The levels: a plane over the marker's whole ring (white and black each),
    which fixes the gradient across the edges (a side's own band is too
    narrow to tell it), plus per side a correction linear along the side
    (the plane cannot follow the illumination's curvature over the marker).
    """
    levels = []
    for side_sign in (+1, -1):
        bands = [side.band(grey, side_sign) for side in sides]
        plane = _level_plane(bands)
        if plane is None:
            return None
        corrections = []
        for side, (x, y, v, u) in zip(sides, bands):
            correction = _robust_fit(np.stack([np.ones_like(u), u], axis=1), v - _plane(plane, x, y))
            if correction is None:
                return None
            corrections.append(correction)
        levels.append((plane, corrections))
    (white, white_fix), (black, black_fix) = levels
    fitted = []
    for side, wf, bf in zip(sides, white_fix, black_fix):
        result = side.line(grey, lambda x, y, u, p=white, c=wf: _plane(p, x, y) + c[0] + c[1] * u,
                           lambda x, y, u, p=black, c=bf: _plane(p, x, y) + c[0] + c[1] * u)
        if result is None:
            return None
        fitted.append(result)
    return fitted


def _robust_fit(design, values):
    """Least-squares coefficients of values ~ design, with CLIP_SIGMA clipping; None if under-determined."""
    keep = np.ones(values.size, bool)
    coefficients = None
    for _ in range(3):
        if keep.sum() < design.shape[1] + 1:
            return None
        coefficients, *_ = np.linalg.lstsq(design[keep], values[keep], rcond=None)
        residual = values - design @ coefficients
        spread = 1.4826 * np.median(np.abs(residual[keep]))
        new_keep = np.abs(residual) <= CLIP_SIGMA * max(spread, 1e-12)
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return coefficients


def _level_plane(bands):
    """Coefficients (c0, cx, cy) of a plane fitted to the pixels of ``bands`` [(x, y, v), ...] (clipped), or None."""
    x = np.concatenate([b[0] for b in bands])
    y = np.concatenate([b[1] for b in bands])
    v = np.concatenate([b[2] for b in bands])
    return _robust_fit(np.stack([np.ones_like(x), x, y], axis=1), v)


def _plane(coefficients, x, y):
    return coefficients[0] + coefficients[1] * x + coefficients[2] * y


# --- homography -----------------------------------------------------------------------------------


def _apply(homography, points):
    mapped = points @ homography[:, :2].T + homography[:, 2]
    return mapped[..., :2] / mapped[..., 2:]


def _fit_pixel_from_receiver(st: np.ndarray, px: np.ndarray) -> np.ndarray:
    """H (3, 3) with px ~ H st: normalised DLT, then least squares on the pixel residuals (float64)."""
    from render.camera import homography_from_correspondences

    start = np.asarray(homography_from_correspondences(st, px), np.float64)
    start = start / start[2, 2]

    def residuals(h):
        return (_apply(np.append(h, 1.0).reshape(3, 3), st) - px).ravel()

    solution = scipy.optimize.least_squares(residuals, start.ravel()[:8], method="lm", x_scale="jac")
    return np.append(solution.x, 1.0).reshape(3, 3)


def marker_homography(detections, layout, frame_label: str, distortion=None) -> MarkerFit:
    """The pixel-to-receiver homography of a frame from its detected markers.

    All corners of the markers found are fitted together. A marker whose
    largest corner residual exceeds OUTLIER_RESIDUAL_PX is dropped, the worst
    first, while more than MIN_MARKERS remain (a wrong id or a corner pulled
    by a scratch or a shadow edge); an id found twice keeps its better copy.

    Args:
        detections: from :func:`detect_markers`.
        layout: the :class:`formats.marker_layout.MarkerLayout` (or its JSON object).
        frame_label: names the frame in messages, e.g. "frames/frame_003.dng".
        distortion: a lens distortion (:mod:`fit.lens`), or None: with one, the detected
            (sensor) corners are undistorted first, and the homography and its residuals are
            those of the ideal image.

    Returns:
        :class:`MarkerFit`.

    Raises:
        MarkerError: fewer than MIN_MARKERS of the layout's markers found, e.g.
            ``frames/frame_003.dng: 3 of 8 markers found (ids 0, 2, 5); a
            homography needs at least 4 markers``.
    """
    layout = as_layout(layout)
    receiver_corners = dict(zip(layout.ids, corners_st(layout)))
    candidates = [d for d in detections if d.id in receiver_corners]
    found = sorted({d.id for d in candidates})
    if len(found) < MIN_MARKERS:
        listed = f" (ids {', '.join(str(i) for i in found)})" if found else ""
        raise MarkerError(f"{frame_label}: {len(found)} of {len(layout.ids)} markers found{listed}; "
                          f"a homography needs at least {MIN_MARKERS} markers")
    if distortion is not None:  # the ideal image's corners, once
        from fit import lens

        ideal = {id(d): lens.undistort_pixels(distortion, d.corners_px) for d in candidates}
    else:
        ideal = {id(d): d.corners_px for d in candidates}
    rejected = []
    while True:
        st = np.concatenate([receiver_corners[d.id] for d in candidates])
        px = np.concatenate([ideal[id(d)] for d in candidates])
        pixel_from_receiver = _fit_pixel_from_receiver(st, px)
        errors = np.linalg.norm(_apply(pixel_from_receiver, st) - px, axis=1).reshape(-1, 4)
        worst = int(np.argmax(errors.max(axis=1)))
        duplicated = [k for k, d in enumerate(candidates) if sum(e.id == d.id for e in candidates) > 1]
        if duplicated:  # keep the copy of a repeated id that agrees best with the fit
            drop = max(duplicated, key=lambda k: errors[k].max())
            candidates = candidates[:drop] + candidates[drop + 1:]
            continue
        if errors[worst].max() > OUTLIER_RESIDUAL_PX and len(candidates) > MIN_MARKERS:
            rejected.append(candidates[worst].id)
            candidates = candidates[:worst] + candidates[worst + 1:]
            continue
        break
    order = np.argsort([layout.ids.index(d.id) for d in candidates])
    errors = errors[order]
    receiver_from_pixel = np.linalg.inv(pixel_from_receiver)
    receiver_from_pixel = receiver_from_pixel / receiver_from_pixel[2, 2]
    used = tuple(candidates[k].id for k in order)
    return MarkerFit(
        receiver_from_pixel=receiver_from_pixel, pixel_from_receiver=pixel_from_receiver, ids=used,
        rejected_ids=tuple(sorted(rejected)), missing_ids=tuple(i for i in layout.ids if i not in found),
        residuals_px=errors, rms_px=float(np.sqrt(np.mean(errors**2))), max_px=float(errors.max()),
        frame=frame_label)


def pose_markers(mosaics, exposures_s, black_level_dn, white_level_dn, cfa_pattern: str, layout,
                 label: str, psf_sigma_px: float = 0.0, distortion=None) -> tuple[MarkerFit, list[Detection]]:
    """Detect the markers of one pose in its combined frames (:func:`combine_frames`) and fit the homography.

    Args:
        mosaics, exposures_s: the pose's frames [DN] and exposure times [s].
        label: names the pose's frames in messages, e.g.
            "frames/frame_002.dng, frames/frame_003.dng".
        distortion: the lens's, or None (:func:`marker_homography`).

    Returns:
        (:class:`MarkerFit`, the detections).
    """
    combined = combine_frames(mosaics, exposures_s, black_level_dn, white_level_dn)
    detections = detect_markers(combined, black_level_dn, cfa_pattern, layout, None, psf_sigma_px=psf_sigma_px)
    return marker_homography(detections, layout, label, distortion), detections


# --- mask -----------------------------------------------------------------------------------------


def marker_mask(receiver_from_pixel, layout, shape, margin_px: float = DEFAULT_MASK_MARGIN_PX,
                distortion=None) -> np.ndarray:
    """Pixels whose square, grown by ``margin_px`` on every side, touches a marker's square.

    The marker square (border included) maps to a quadrilateral in the image
    (a homography keeps lines straight); a pixel's square [i - 1/2 - m,
    i + 1/2 + m] x [j - 1/2 - m, j + 1/2 + m] meets it exactly when the
    pixel's centre lies in their Minkowski sum, the convex hull of the
    quadrilateral's corners shifted by (+-(1/2 + m), +-(1/2 + m)).

    Args:
        receiver_from_pixel: H (3, 3) from :func:`marker_homography`.
        layout: the marker layout.
        shape: (ny, nx) of the frame.
        margin_px: m [px] >= 0: the PSF's reach and the corners' uncertainty.
        distortion: a lens distortion (:mod:`fit.lens`), or None. With one, H maps the ideal
            image, and a pixel is tested at its undistorted centre with its square grown by
            the footprints' largest reach (:func:`fit.lens.largest_reach`): conservative.

    Returns:
        bool (ny, nx), True where the pixel is to be left out of the fit.
    """
    layout = as_layout(layout)
    if not margin_px >= 0.0:
        raise ValueError(f"margin_px must be >= 0 px, got {margin_px!r}")
    ny, nx = shape
    pixel_from_receiver = np.linalg.inv(np.asarray(receiver_from_pixel, np.float64))
    reach = 0.5 + float(margin_px)
    centres = None
    if distortion is not None:
        from fit import lens

        grid_x, grid_y = np.meshgrid(np.arange(nx, dtype=np.float64), np.arange(ny, dtype=np.float64))
        ideal_x, ideal_y, footprint = lens.ideal_footprints(distortion, grid_x, grid_y)
        centres = np.stack([ideal_x, ideal_y], axis=-1)
        reach = reach * lens.largest_reach(footprint)
    shifts = reach * np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    mask = np.zeros((ny, nx), bool)
    for square in corners_st(layout):
        quad = _apply(pixel_from_receiver, square)
        hull = scipy.spatial.ConvexHull((quad[:, None, :] + shifts[None]).reshape(-1, 2))
        if centres is not None:  # every pixel's ideal centre against the hull (the lens moves them)
            points = centres.reshape(-1, 2)
            mask |= np.all(points @ hull.equations[:, :2].T + hull.equations[:, 2] <= 1e-9, axis=1).reshape(ny, nx)
            continue
        low = np.maximum(np.floor(hull.points.min(axis=0)).astype(int), 0)
        high = np.minimum(np.ceil(hull.points.max(axis=0)).astype(int), [nx - 1, ny - 1])
        if np.any(high < low):
            continue
        x, y = np.meshgrid(np.arange(low[0], high[0] + 1), np.arange(low[1], high[1] + 1), indexing="xy")
        points = np.stack([x.ravel(), y.ravel()], axis=1).astype(float)
        inside = np.all(points @ hull.equations[:, :2].T + hull.equations[:, 2] <= 1e-9, axis=1)
        mask[low[1]:high[1] + 1, low[0]:high[0] + 1] |= inside.reshape(x.shape)
    return mask
