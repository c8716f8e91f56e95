"""Realistic radiance images: pixels integrate over their square, the lens blurs.

The fitter's measurement model (:func:`render.measurement.pixel_radiance`)
samples the radiance at each pixel centre. A real pixel records the average
over its footprint, so data drawn from the centre sampler share the
fitter's own approximation (the "inverse crime"). This module renders the
footprint average by brute force, independently of any footprint model the
fitter may carry:

* **Smooth pixels**: the mean of the centre sampler over the S x S
  midpoints (i - 1/2 + (a + 1/2)/S, j - 1/2 + (b + 1/2)/S), a, b = 0 .. S-1,
  of pixel (i, j).
* **Edge pixels**: each sample is labelled by what it sees (which reference
  patch, the bare receiver, or nothing: an occluder or a ray that misses
  the plane), as in :mod:`fit.binning`. The samples of all pixels form one
  lattice of spacing 1/S px; a pixel is an edge pixel when any lattice cell
  overlapping its square has corners with different labels. A straight edge
  (a patch border, an occluder's projected silhouette: pinhole projection
  keeps lines straight; a lens distortion bends them by far less than a
  cell, 1/S px, over a cell) that crosses a pixel's square crosses one of those
  cells' interiors and so separates its corners: no straight edge through a
  pixel is missed. (A silhouette corner, or a patch, smaller than a cell can
  be.) Edge pixels are re-rendered with E x E stratified-jittered samples
  (one uniform point in each cell of an E x E grid over the square), the
  jitter from NumPy ``SeedSequence([seed, JITTER_STREAM, pose])``.
* **PSF** (``psf_sigma_px`` > 0): the averaged radiance image, rendered with a
  margin of ceil(4 sigma) px beyond the frame (pixel coordinates outside
  [0, nx) are valid rays), is blurred by
  ``scipy.ndimage.gaussian_filter(sigma, truncate=4)`` and cropped, so the
  border pixels see the scene beyond the frame.
* **Printed markers** (``markers``, :mod:`data_synth.markers`): a sample on a
  black cell of an ArUco marker sees ``black_albedo`` instead of the
  receiver's albedo and has its own label (-3), so the marker edges are edge
  pixels and get the E x E average like a patch border (the cells may be
  turned by any angle, which the receiver's axis-aligned patches cannot).
* **Lens distortion** (``distortion``, :mod:`render.distortion`): every
  sample (x, y) is a sensor position; its line of sight is the ideal
  camera's ray through ``undistort(x, y)``, so the footprint average is
  taken over the sensor's pixel square (uniform in sensor coordinates).
* **Monte Carlo** (``path="monte_carlo"``): the same footprint sampling, with
  the irradiance of every footprint point from
  :func:`render.montecarlo.irradiance_mc` instead of the exact
  :func:`render.irradiance.irradiance`; radiance rho/pi E where the camera
  sees the point, as in :func:`render.measurement.pixel_radiance`.

The measured residual errors are in :data:`STATED_ERROR` (and truth.json).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.ndimage

from data_synth.markers import MarkerRaster, black_at
from data_synth.plan import RenderingPlan
from render.camera import PinholeCamera, pixel_to_receiver
from render.distortion import LensDistortion, undistort
from render.irradiance import radiance_from_irradiance
from render.measurement import pixel_radiance
from render.montecarlo import irradiance_mc
from render.raytrace import visible
from render.scene import Scene, albedo_at

JITTER_STREAM = 4  # seed-sequence word of the edge pixels' jitter (hot pixels use 1 and 2, PRNU 3)
MONTE_CARLO_STREAM = 0x4D43  # fold_in data of the Monte Carlo keys; far above any frame number
PSF_TRUNCATE = 4.0  # standard deviations: the Gaussian kernel's radius, and the rendered margin
CHUNK_POINTS = 2**18  # footprint points per call at most; every call of a pose has one shape (one compilation)
CURVATURE_TOLERANCE = 2e-5  # [1] of the pose's largest radiance: estimated midpoint-rule error that flags a pixel
NOT_SEEN = -2.0  # label of a sample that sees an occluder or misses the receiver plane
BARE_RECEIVER = -1.0  # label of a sample on the receiver outside every patch (patch k has label k)
MARKER_BLACK = -3.0  # label of a sample on a black cell of a printed marker (data_synth.markers)

# Measured (see docs/capture.md, "Rendering") on the default capture scene through the demo camera
# (128 x 96 px, the default plan's field of view: about 6 mm of receiver per pixel), poses base,
# light_distance 12 m and light_tilt 45 deg, against S = 16 / E = 128. "smooth": the largest |error| over
# pixels that are not edge pixels (bounded by CURVATURE_TOLERANCE: measured 2.0e-5 for S = 2, 1.8e-5 for
# S = 4); "edge": rms and largest |error| over edge pixels (the jitter: measured rms 2e-4 to 1.0e-3, largest
# 5.4e-3). Both relative to the pose's largest pixel radiance. The centre sample, for comparison: largest
# error 0.25 to 0.41, rms 9e-3 to 2e-2.
STATED_ERROR = {
    "smooth_samples_2": {"max": 2.5e-5},
    "smooth_samples_4": {"max": 2.5e-5},
    "edge_samples_32": {"rms": 1.0e-3, "max": 6e-3},
    "scale": "fraction of the pose's largest pixel radiance",
    "reference": "S = 16 midpoints, E = 128 jittered edge samples; default capture scene, demo camera (128 x 96 px)",
}


def stated_error(smooth_samples: int, edge_samples: int) -> dict:
    """The measured error of S x S midpoints and E x E jittered edge samples (None where not measured)."""
    smooth = STATED_ERROR.get(f"smooth_samples_{smooth_samples}")
    edge = STATED_ERROR.get(f"edge_samples_{edge_samples}")
    return {"smooth_max": None if smooth is None else smooth["max"],
            "edge_rms": None if edge is None else edge["rms"], "edge_max": None if edge is None else edge["max"],
            "scale": STATED_ERROR["scale"], "reference": STATED_ERROR["reference"]}


@dataclasses.dataclass(frozen=True)
class PoseRadiance:
    """One pose's radiance image and how it was made.

    Attributes:
        radiance: L [W/(m^2 sr)] per pixel, shape (ny, nx): the footprint
            average, blurred by the PSF if there is one.
        edge_pixels: pixels of the rendered grid (the frame and its margin)
            re-rendered with E x E samples.
        edges: which pixels of the frame were, shape (ny, nx).
    """

    radiance: np.ndarray
    edge_pixels: int
    edges: np.ndarray


def psf_margin(psf_sigma_px: float) -> int:
    """Pixels [px] rendered beyond each side of the frame for a Gaussian PSF of ``psf_sigma_px``."""
    return int(math.ceil(PSF_TRUNCATE * psf_sigma_px)) if psf_sigma_px > 0.0 else 0


def label_receiver(scene: Scene):
    """The receiver with its albedos replaced by labels: -1 outside the patches, k on patch k."""
    receiver = scene.receiver
    dtype = receiver.origin.dtype
    return dataclasses.replace(receiver, albedo=jnp.asarray(BARE_RECEIVER, dtype),
                               patch_albedos=jnp.arange(receiver.patch_albedos.shape[0], dtype=dtype))


@functools.partial(jax.jit, static_argnames=("exponent", "mc_method", "mc_samples"))
def sample_radiance(scene: Scene, camera: PinholeCamera, x, y, light_center, key, exponent: float = 1.0,
                    mc_method: str | None = None, mc_samples: int = 0, markers: MarkerRaster | None = None,
                    distortion: LensDistortion | None = None):
    """Radiance [W/(m^2 sr)] and label of the lines of sight through (sensor) pixel coordinates (x, y) [px].

    Args:
        scene, camera: the pose.
        x, y: pixel coordinates [px], arrays of one shape.
        light_center: the light's centre [m], (3,): the direction of incidence
            of the non-Lambertian receiver (see
            :func:`data_synth.capture.non_lambertian_factor`).
        key: jax.random key of the Monte Carlo estimator (unused otherwise).
        exponent: the receiver's cosine exponent m [1] (static).
        mc_method: None for the exact irradiance, else a
            :mod:`render.montecarlo` method (static).
        mc_samples: light samples per point for ``mc_method`` (static).
        markers: printed markers (:func:`data_synth.markers.marker_raster`),
            or None: their black cells have the albedo ``black_albedo``
            instead of the receiver's.
        distortion: the lens distortion, or None: (x, y) are sensor
            positions and the ray is the ideal camera's through
            ``undistort(x, y)``.

    Returns:
        (L, label): L as :func:`render.measurement.pixel_radiance` gives it
        (times cos(theta_c)^(m - 1)); label -2 where the receiver is not
        seen, -1 on the bare receiver, k on patch k, -3 on a marker's black.
    """
    receiver = scene.receiver
    if distortion is not None:
        x, y = undistort(distortion, x, y)
    st, points, hits = pixel_to_receiver(camera, receiver, x, y)
    points = jnp.where(hits[..., None], points, receiver.origin)
    if mc_method is None:
        radiance, seen = pixel_radiance(scene, camera, x, y)
    else:
        seen = hits & visible(scene.occluders, jnp.broadcast_to(camera.position, points.shape), points)
        irradiance = irradiance_mc(scene, points, mc_method, mc_samples, key)
        radiance = jnp.where(seen, radiance_from_irradiance(scene, points, irradiance), 0.0)
    if exponent != 1.0:
        to_light = light_center - points
        cosine = (to_light @ receiver.normal) / jnp.sqrt(jnp.sum(to_light * to_light, axis=-1))
        lit = hits & (cosine > 0.0)
        radiance = radiance * jnp.where(lit, jnp.where(lit, cosine, 1.0) ** (exponent - 1.0), 1.0)
    label = jnp.where(seen, albedo_at(label_receiver(scene), points), NOT_SEEN)
    if markers is not None:  # printed black: the albedo rho replaced by black_albedo (markers avoid the patches)
        black = seen & black_at(markers, jnp.where(hits[..., None], st, 0.0))
        rho = albedo_at(receiver, points)
        radiance = jnp.where(black, radiance * (markers.black_albedo / jnp.where(rho > 0.0, rho, 1.0)), radiance)
        label = jnp.where(black, MARKER_BLACK, label)
    return radiance, label


def edge_mask(labels: np.ndarray, samples: int) -> np.ndarray:
    """Pixels whose square overlaps a lattice cell with disagreeing corners.

    Args:
        labels: sample labels on the lattice, shape (ny S, nx S); sample
            (b, a) of pixel (j, i) at [j S + b, i S + a].
        samples: S.

    Returns:
        (ny, nx) bool. The outermost pixels see only the cells inside the
        lattice (the caller renders a ring of pixels beyond what it needs).
    """
    rows, cols = labels.shape
    ny, nx = rows // samples, cols // samples
    corners = (labels[:-1, :-1], labels[1:, :-1], labels[:-1, 1:], labels[1:, 1:])
    cell = np.zeros((rows + 1, cols + 1), bool)  # cell[k + 1, l + 1]: the cell with corner (k, l)
    cell[1:rows, 1:cols] = np.any([c != corners[0] for c in corners[1:]], axis=0)
    # pixel (j, i) overlaps cells k = j S - 1 .. j S + S - 1, i.e. cell rows j S .. j S + S
    by_row = cell[:rows].reshape(ny, samples, cols + 1).any(axis=1) | cell[samples::samples][:ny]
    return by_row[:, :cols].reshape(ny, nx, samples).any(axis=2) | by_row[:, samples::samples][:, :nx]


def curved_mask(values: np.ndarray, samples: int, tolerance: float) -> np.ndarray:
    """Pixels where the S x S midpoint rule may be off by more than ``tolerance`` of the largest value.

    The midpoint rule's error over a pixel is (L_xx + L_yy) / (24 S^2) in pixel
    units; the lattice's second differences d2 = L[k-1] - 2 L[k] + L[k+1]
    (spacing 1/S) estimate L'' / S^2, so a pixel is flagged where any of its
    samples has (|d2_x| + |d2_y|) / 24 > tolerance max(L). This catches steep
    penumbrae (the boundary of an umbra, the nearly hard shadow of a far
    light), where the radiance bends within a pixel.

    Args:
        values: sample radiances on the lattice, shape (ny S, nx S).
        samples: S.
        tolerance: [1], relative to the largest sample.

    Returns:
        (ny, nx) bool.
    """
    rows, cols = values.shape
    curvature = np.zeros_like(values)
    curvature[1:-1, :] += np.abs(values[:-2, :] - 2.0 * values[1:-1, :] + values[2:, :])
    curvature[:, 1:-1] += np.abs(values[:, :-2] - 2.0 * values[:, 1:-1] + values[:, 2:])
    flagged = curvature / 24.0 > tolerance * max(float(values.max()), np.finfo(float).tiny)
    return flagged.reshape(rows // samples, samples, cols // samples, samples).any(axis=(1, 3))


def render_pose(scene: Scene, camera: PinholeCamera, rendering: RenderingPlan, psf_sigma_px: float = 0.0,
                exponent: float = 1.0, seed: int = 0, pose: int = 0, light_center=None,
                markers: MarkerRaster | None = None, distortion: LensDistortion | None = None) -> PoseRadiance:
    """A pose's radiance image through the plan's rendering path and PSF.

    Args:
        scene, camera: the pose.
        rendering: the plan's rendering section. ``path="center"`` takes one
            sample per pixel at its centre and no edge pixels (the PSF still
            applies).
        psf_sigma_px: Gaussian PSF sigma [px]; 0 for none.
        exponent: the receiver's cosine exponent m [1].
        seed, pose: select the jitter and Monte Carlo streams.
        light_center: the light's centre [m] (needed when exponent != 1).
        markers: printed markers on the receiver, or None (see :func:`sample_radiance`).
        distortion: the lens distortion, or None (see :func:`sample_radiance`).

    Returns:
        :class:`PoseRadiance`.
    """
    nx, ny = camera.resolution
    center = rendering.path == "center"
    smooth = 1 if center else rendering.smooth_samples
    margin = psf_margin(psf_sigma_px)
    pad = margin + (0 if center else 1)  # one ring more for the edge test of the last pixels needed
    dtype = camera.position.dtype
    light_center = jnp.zeros(3, dtype) if light_center is None else jnp.asarray(light_center, dtype)
    mc = (rendering.monte_carlo_method, rendering.monte_carlo_samples) if rendering.path == "monte_carlo" else (None, 0)
    base_key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), MONTE_CARLO_STREAM), pose)
    calls = iter(range(1 << 30))

    def sample(x, y):
        key = jax.random.fold_in(base_key, next(calls))
        value, label = sample_radiance(scene, camera, jnp.asarray(x, dtype), jnp.asarray(y, dtype), light_center,
                                       key, exponent=float(exponent), mc_method=mc[0], mc_samples=mc[1],
                                       markers=markers, distortion=distortion)
        return np.asarray(value, np.float64), np.asarray(label)

    columns = np.arange(-pad, nx + pad, dtype=np.float64)
    rows = np.arange(-pad, ny + pad, dtype=np.float64)
    grid_x, grid_y = np.meshgrid(columns, rows, indexing="xy")
    gy, gx = grid_x.shape
    total = np.zeros((gy, gx))
    labels = np.empty((gy * smooth, gx * smooth))
    samples_seen = np.empty((gy * smooth, gx * smooth))  # every sample's radiance, on the lattice
    offsets = (np.arange(smooth) + 0.5) / smooth - 0.5
    chunk = min(CHUNK_POINTS, _power_of_two(gx * gy))
    for b, dy in enumerate(offsets):
        for a, dx in enumerate(offsets):
            value, label = _in_chunks(sample, grid_x + dx, grid_y + dy, chunk)
            total += value
            labels[b::smooth, a::smooth] = label
            samples_seen[b::smooth, a::smooth] = value
    radiance = total / smooth**2
    if center:
        edges = np.zeros((gy, gx), bool)
    else:
        edges = edge_mask(labels, smooth) | curved_mask(samples_seen, smooth, CURVATURE_TOLERANCE)
    count = int(edges.sum())
    if count:
        radiance[edges] = _edge_radiance(sample, grid_x[edges], grid_y[edges], rendering.edge_samples,
                                         np.random.default_rng(np.random.SeedSequence([seed, JITTER_STREAM, pose])),
                                         max(chunk, _power_of_two(rendering.edge_samples**2)))
    if psf_sigma_px > 0.0:
        radiance = scipy.ndimage.gaussian_filter(radiance, psf_sigma_px, truncate=PSF_TRUNCATE, mode="nearest")
    return PoseRadiance(radiance=radiance[pad:pad + ny, pad:pad + nx], edge_pixels=count,
                        edges=edges[pad:pad + ny, pad:pad + nx])


def _power_of_two(n: int) -> int:
    return 1 << max(n - 1, 0).bit_length()


def _in_chunks(sample, x: np.ndarray, y: np.ndarray, chunk: int):
    """sample(x, y) over flat chunks of exactly ``chunk`` points (the last one padded), reshaped back."""
    shape = x.shape
    x, y = x.ravel(), y.ravel()
    n = x.size
    values, labels = [], []
    for start in range(0, n, chunk):
        xs, ys = x[start:start + chunk], y[start:start + chunk]
        short = chunk - xs.size
        if short:  # one compiled shape: pad with the last point
            xs, ys = np.concatenate([xs, np.full(short, xs[-1])]), np.concatenate([ys, np.full(short, ys[-1])])
        value, label = sample(xs, ys)
        values.append(value[:chunk - short])
        labels.append(label[:chunk - short])
    return np.concatenate(values).reshape(shape), np.concatenate(labels).reshape(shape)


def _edge_radiance(sample, x: np.ndarray, y: np.ndarray, samples: int, rng: np.random.Generator,
                   chunk: int) -> np.ndarray:
    """Mean radiance of pixels centred at (x, y) [px], (K,), over E x E stratified-jittered samples."""
    strata = np.arange(samples)
    jitter = rng.random((x.size, 2, samples, samples))
    sx = x[:, None, None] - 0.5 + (strata[None, None, :] + jitter[:, 0]) / samples
    sy = y[:, None, None] - 0.5 + (strata[None, :, None] + jitter[:, 1]) / samples
    value, _ = _in_chunks(sample, sx, sy, chunk)
    per_pixel = samples * samples
    return value.reshape(x.size, per_pixel).mean(axis=1)
