"""Command-line interface: ``shadowfit render``, ``synth``, ``fit``, ``batch``, ``laws``, ``report`` and ``demo``.

The CLI parses arguments, loads the scene, calls the renderer and writes the
results; it holds no physics. Every user error becomes one line
``shadowfit: error: ...`` on stderr and exit status 2, with no output written.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import render
from shadowfit.output import radiance_figure, staged_outputs
from shadowfit.scene_file import SceneError, grid_from_dict, load_default_scene, load_scene

PROG = "shadowfit"
USAGE_ERROR = 2  # exit status for bad input, as argparse uses
DTYPES = {"float64": np.float64, "float32": np.float32}
ON_PLANE_TOLERANCE = 1e-6  # [1], allowed distance of --points from the receiver plane,
# relative to max(1 m, largest distance of a point from the receiver origin)

RENDER_DESCRIPTION = """\
Render irradiance E [W/m^2] and outgoing radiance L_out [W/(m^2 sr)] on the
diffuse receiver plane of a scene, at the cell centres of a grid (default:
the scene file's "grid") or at given world points (--points).

Output .npz arrays:
  points      world coordinates [m] of the evaluation points, shape (..., 3);
              for a grid (ny, nx, 3), indexed [j, i]
  irradiance  E [W/m^2], shape (...)
  radiance    L_out = rho E / pi [W/(m^2 sr)], shape (...)
  x, y        (grids only) receiver-plane cell-centre coordinates [m],
              shapes (nx,) and (ny,): points[j, i] lies at (x[i], y[j])
"""

RENDER_EPILOG = """\
Grid convention: x[i] = X0 + (i + 0.5)(X1 - X0)/NX, y[j] = Y0 + (j + 0.5)(Y1 - Y0)/NY.
Scene file format: docs/scene.md. Exit status: 0 on success, 2 on bad input.
"""


def _capture_error():
    from fit.capture_file import CaptureError

    return CaptureError


class _CliError(Exception):
    """A user-facing CLI failure (bad arguments or inputs); reported as one line."""


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose errors raise instead of printing usage and exiting."""

    def error(self, message):
        raise _CliError(message)


def build_parser() -> argparse.ArgumentParser:
    """The ``shadowfit`` argument parser with its subcommands."""
    parser = _Parser(prog=PROG, description="Differentiable area-light and soft-shadow renderer and fitter: "
                     "calibrate area lights from photos (synthesise captures, fit, check the inverse-square "
                     "and cosine laws, report).")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    render_parser = commands.add_parser(
        "render", help="render irradiance and radiance of a scene to an .npz file",
        description=RENDER_DESCRIPTION, epilog=RENDER_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    render_parser.add_argument(
        "scene", nargs="?", metavar="SCENE.json",
        help="scene JSON file (lengths in m, radiance in W/(m^2 sr), intensity in W/sr); "
        "omit it and give --default for the embedded default scene",
    )
    render_parser.add_argument(
        "--default", action="store_true",
        help="use the embedded default scene: a 0.5 m x 0.5 m light of 100 W/(m^2 sr) 1 m above "
        "the receiver, albedo 0.8 with a 0.2 m reference patch of albedo 0.95, "
        "128 x 128 grid over [-1.5, 1.5]^2 m",
    )
    render_parser.add_argument(
        "-o", "--output", required=True, metavar="OUT.npz",
        help="output .npz file (written atomically; its directory must exist)",
    )
    where = render_parser.add_mutually_exclusive_group()
    where.add_argument(
        "--grid", nargs=6, metavar=("X0", "X1", "Y0", "Y1", "NX", "NY"),
        help="evaluate at the NX x NY cell centres of [X0, X1] x [Y0, Y1] in receiver-plane "
        "coordinates [m] (overrides the scene's grid); NX, NY positive integers",
    )
    where.add_argument(
        "--points", metavar="P.npy",
        help=".npy array of world points [m] on the receiver plane, shape (..., 3)",
    )
    render_parser.add_argument(
        "--png", metavar="OUT.png",
        help="also write a false-colour PNG of L_out [W/(m^2 sr)] over the grid "
        "(axes in m, y upward); not with --points",
    )
    render_parser.add_argument(
        "--dtype", choices=tuple(DTYPES), default="float64",
        help="floating precision of the scene, points and results (default: float64)",
    )
    render_parser.add_argument(
        "--method", choices=METHODS, default="analytic",
        help="estimator: analytic (exact, noise-free soft shadows; default) or Monte Carlo with shadow "
        "rays: mc-uniform (i.i.d. area samples), mc-stratified (jittered grid), mc-sobol (scrambled "
        "Sobol), mc-solid-angle (spherical-rectangle sampling; rect lights only)",
    )
    render_parser.add_argument(
        "--samples", type=_positive_int("--samples"), default=1024, metavar="N",
        help="Monte Carlo samples per point (default 1024; ignored by analytic)",
    )
    render_parser.add_argument(
        "--seed", type=_seed, default=0, metavar="S",
        help="Monte Carlo seed (default 0); the same seed gives the same result",
    )
    render_parser.set_defaults(handler=_render)
    _add_synth(commands)
    _add_capture(commands)
    _add_fit(commands)
    _add_batch(commands)
    _add_laws(commands)
    _add_report(commands)
    _add_demo(commands)
    return parser


FIT_DESCRIPTION = """\
Fit a capture directory (capture.json + raw frames, e.g. from `shadowfit
synth`): the light's emission and size and the receiver's albedo by default,
jointly over every frame and exposure, each pixel weighted by the sensor's
noise model (shot plus read noise); clipped and hot pixels left out. Reports
values with standard errors, what the data cannot determine (and fits the
combination they can), and whether an area or a point light is supported.
"""

FIT_EPILOG = """\
Free parameters: radiance [W/(m^2 sr)], size [m] (rect), radius [m] (disk),
albedo [1], position [m] (the light's centre), intensity [W/sr] (point model).
Exit status: 0 on success (also when a fit did not converge: RESULT.json says
so), 2 on bad input or when memory runs out (one line on stderr, nothing
written).
Compiled programs are cached in ~/.cache/shadowfit/jax ($XDG_CACHE_HOME),
so a later fit of the same structure skips most compilation; set
SHADOWFIT_JAX_CACHE=DIR to move the cache or =off to disable it, and delete
the directory to clear it.
"""


def _add_fit(commands) -> None:
    fit_parser = commands.add_parser("fit", help="fit a capture directory and write RESULT.json",
                                     description=FIT_DESCRIPTION, epilog=FIT_EPILOG,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    fit_parser.add_argument("capture", metavar="DIR", help="capture directory (docs/capture.md)")
    fit_parser.add_argument("-o", "--output", required=True, metavar="RESULT.json",
                            help="result file (written atomically; its directory must exist); the images "
                            "the report shows go beside it, with the suffix .npz (docs/report.md)")
    fit_parser.add_argument("--truth", metavar="truth.json", help="also report the truth and pulls (estimate - true) / sigma")
    _add_fit_options(fit_parser)
    fit_parser.set_defaults(handler=_fit)


def _add_fit_options(fit_parser) -> None:
    """The options of a fit, shared by ``fit`` and ``batch`` (:func:`fit_options` reads them)."""
    fit_parser.add_argument("--free", metavar="NAMES",
                            help="comma-separated free parameters (default: radiance,size,albedo for a rect light)")
    fit_parser.add_argument("--solver", choices=("lm", "jaxopt-lm", "gn", "lbfgsb"), default="lm",
                            help="lm: Levenberg-Marquardt on the normal equations around the compiled model "
                            "(default; jaxopt's eager loop adds about 0.3 s per iteration); jaxopt-lm, gn, lbfgsb: "
                            "jaxopt's Levenberg-Marquardt, Gauss-Newton and L-BFGS-B")
    fit_parser.add_argument("--no-model-selection", action="store_true",
                            help="fit only the given model (no point-model comparison)")
    fit_parser.add_argument("--noise-unknown", action="store_true",
                            help="the sensor's gain and read noise are known only up to a factor: scale the "
                            "covariance by the reduced chi^2 (default: capture.json's noise model is calibrated)")
    fit_parser.add_argument("--noise-known-exactly", action="store_true",
                            help="where the fit's chi2/dof exceeds what the noise allows (a model_mismatch "
                            "verdict), keep the standard errors of the noise model instead of scaling them by "
                            "sqrt(chi2/dof) (default: scale them)")
    fit_parser.add_argument("--measurement", choices=("footprint", "center"), default="footprint",
                            help="footprint (default): each value is the average of the radiance over its pixel's "
                            "square (binned: its block's), with the capture's PSF; center: the centre ray only, "
                            "the model before footprints, biased where patch borders or silhouettes are in view "
                            "(for comparison; docs/result.md)")
    fit_parser.add_argument("--scene", metavar="SCENE.json",
                            help="the scene to fit (docs/scene.md), in place of capture.json's; only for a "
                            "capture with one pose. Its values are the fixed values and the free ones' defaults")
    fit_parser.add_argument("--binning", default="auto", metavar="B",
                            help="sum B x B pixel blocks (B even, or 1 for none): about B^2 times faster; blocks "
                            "with an edge inside are left out (docs/result.md). Default auto: 1 when poses x "
                            "pixels is at most 160000 values per model evaluation, else the smallest even B "
                            "within it (the default capture: 8); the chosen B is printed")
    fit_parser.add_argument("--starts", type=int, default=1, metavar="N",
                            help="solve from N starts (the closed-form one and N - 1 random ones off by up to "
                            "3x) and keep the best; RESULT.json says how many reached it (default 1)")
    fit_parser.add_argument("--poses", metavar="LIST",
                            help="fit only the frames of these poses: comma-separated indices into capture.json's "
                            "poses, or 'base' for pose 0 (default: every pose; each pose's geometry is its own "
                            "model evaluation)")
    fit_parser.add_argument("--seed", type=int, default=0, help="seed of the random starts (default 0)")
    fit_parser.add_argument("--float32", action="store_true",
                            help="evaluate the model in float32 (faster; converged within 3e-2 standard errors "
                            "instead of 1e-3)")


BATCH_DESCRIPTION = """\
Fit many capture directories, each as `shadowfit fit` would (the same
RESULT.json and RESULT.npz), on Dask distributed: a LocalCluster of worker
processes on this machine (--workers N, default one per core), or an existing
Dask cluster (--scheduler ADDRESS: `dask scheduler` and `dask worker` started
by hand, or by dask-jobqueue on Slurm or PBS; docs/batch.md). Workers keep
their compiled fit programs between captures: captures of one structure
compile once per worker.

  OUTDIR/LABEL/RESULT.json, RESULT.npz   each capture's fit (LABEL: its path
                                         below the captures' common parent)
  OUTDIR/LABEL/BATCH.json                its inputs' hash, results' hashes,
                                         wall time, worker, compilations
  OUTDIR/summary.csv, summary.json       one row per capture: status (ok,
                                         model_mismatch, not_converged,
                                         failed, pending), model, each value
                                         with its standard error, chi2/dof,
                                         iterations, wall time, worker, the
                                         reason of a failure; rewritten
                                         atomically as results arrive
  OUTDIR/logs/worker-HOST-PID.log        each worker's start/done lines

A bad capture is a failed row; it never stops the batch. A worker that dies
(killed, out of memory) has its task run again on another worker, up to
--allowed-failures deaths; then the capture is a failed row. --resume keeps
the captures whose RESULT.json is complete and matches their inputs (the
capture's files and the fit options, by SHA-256) and fits the rest.
Progress (done, failed, running, time left) and the dashboard address go to
stderr.
"""

BATCH_EPILOG = """\
Exit status: 0 when every capture was fitted (model_mismatch and
not_converged rows included: their RESULT.json says so), 1 when any capture
failed (the table says why), 2 on bad input (a missing directory, a non-empty
OUTDIR without --resume or --force, a bad option: one line on stderr, nothing
written), 130 when interrupted (the table holds what finished; --resume goes
on). The fit options are those of `shadowfit fit` (see shadowfit fit --help).
"""


def _add_batch(commands) -> None:
    batch = commands.add_parser("batch", help="fit many capture directories on Dask (a local cluster or yours)",
                                description=BATCH_DESCRIPTION, epilog=BATCH_EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    batch.add_argument("captures", nargs="+", metavar="DIR", help="capture directories (docs/capture.md)")
    batch.add_argument("-o", "--output", required=True, metavar="OUTDIR",
                       help="output directory (created; must be empty unless --resume or --force)")
    where = batch.add_mutually_exclusive_group()
    where.add_argument("--workers", type=_positive_int("--workers"), metavar="N",
                       help="worker processes of the local cluster (default: one per CPU core)")
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="use the running Dask cluster whose scheduler is at ADDRESS (tcp://host:8786); "
                       "its workers must see the capture directories and OUTDIR at the same paths")
    batch.add_argument("--resume", action="store_true",
                       help="keep the captures already fitted into OUTDIR with the same inputs, fit the rest")
    batch.add_argument("--force", action="store_true", help="fit every capture again, whatever OUTDIR holds")
    batch.add_argument("--with-truth", action="store_true",
                       help="compare with each capture's own DIR/truth.json where it has one (truth and pulls, as "
                       "shadowfit fit --truth DIR/truth.json)")
    batch.add_argument("--allowed-failures", type=int, default=None, metavar="N",
                       help="worker deaths a capture's task survives before it is a failed row (default 3, "
                       "Dask's; local cluster only: a running scheduler keeps its own setting)")
    _add_fit_options(batch)
    batch.set_defaults(handler=_batch)


SYNTH_DESCRIPTION = """\
Photograph a scene with a synthetic camera: render the receiver through a
pinhole camera and a raw sensor model (shot and read noise, quantisation,
clipping, RGGB-type Bayer mosaic, hot pixels), and write a capture directory:

  DIR/frames/frame_NNN.dng   one uncompressed 16-bit Bayer DNG per frame
                             (readable by LibRaw/rawpy, dcraw, Adobe tools)
  DIR/capture.json           what the experimenter knows: camera, sensor,
                             exposures, series poses, fiducials, the scene
                             with its unknown fields set to null
  DIR/truth.json             every true parameter (for comparisons only)
  DIR/flat_field.npy         the flat-field map, if the plan has one

The directory is written atomically (a temporary sibling renamed into
place): on any error nothing is left behind. The same inputs and seed give
byte-identical files.
"""

SYNTH_EPILOG = """\
Plan and capture formats: docs/capture.md; scene format: docs/scene.md.
Exit status: 0 on success, 2 on bad input (one line on stderr, nothing written).
"""


def _add_synth(commands) -> None:
    synth = commands.add_parser(
        "synth", help="write a synthetic DNG capture directory of a scene",
        description=SYNTH_DESCRIPTION, epilog=SYNTH_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    synth.add_argument("scene", nargs="?", metavar="SCENE.json",
                       help="scene JSON file; omit it and give --default for the embedded default capture scene")
    synth.add_argument("--plan", metavar="PLAN.json",
                       help="capture plan JSON (camera, sensor, exposures [s], series, fiducials); "
                       "required with SCENE.json, the embedded default plan with --default")
    synth.add_argument("--default", action="store_true",
                       help="use the embedded default capture scene (0.5 m x 0.5 m light of 100 W/(m^2 sr) "
                       "1 m above the receiver, a black 0.25 m plate 0.25 m above it) and, unless --plan is "
                       "given, the default plan (1024 x 768 px RGGB 14-bit camera; 19 frames: a 4-exposure "
                       "bracket, light-distance, light-tilt and receiver-tilt series)")
    synth.add_argument("-o", "--output", required=True, metavar="DIR",
                       help="capture directory to create (must not exist unless --force)")
    synth.add_argument("--seed", type=_seed, default=0, metavar="S",
                       help="noise seed, an integer in [0, 2^32) (default 0)")
    synth.add_argument("--force", action="store_true", help="replace DIR if it exists")
    synth.add_argument("--tiff", action="store_true",
                       help="also write a linear 16-bit TIFF copy of every frame (as the plan's write_tiff)")
    synth.set_defaults(handler=_synth)


CAPTURE_DESCRIPTION = """\
Your own photos (docs/photos.md).

  capture init PHOTOS... --geometry SETUP.json -o DIR
      reads each RAW file's exposure, ISO, f-number, focal length, make and
      model, size, CFA pattern and levels (LibRaw and the EXIF, which must
      agree); groups the frames into poses as SETUP.json lists them;
      calibrates the lens (focal length and distortion, OpenCV's
      calibrateCamera) from photos of a printed marker board where
      SETUP.json's lens lists them; finds the printed ArUco markers in every
      pose (the pixel-to-receiver homography of the undistorted corners and
      its reprojection error); estimates the gain and read
      noise by photon transfer unless SETUP.json gives them; and writes a
      capture directory that `shadowfit fit` accepts, with the responsivity
      null unless SETUP.json gives it (the emission is then fitted in camera
      units, DN/s).
  capture example -o DIR
      writes the shipped synthetic example: photos/ (DNGs with a real
      camera's EXIF, rendered markers, a barrel-distorting lens, PRNU and
      dark current, and six photos of a calibration board), SETUP.json and
      truth.json.

Exit status: 0 on success, 2 on bad input (one line naming the file or the
field, nothing written).
"""


def _add_capture(commands) -> None:
    capture = commands.add_parser("capture", help="make a capture directory from your RAW photos (capture init)",
                                  description=CAPTURE_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    actions = capture.add_subparsers(dest="action", metavar="ACTION", required=True, parser_class=_Parser)
    init = actions.add_parser("init", help="RAW photos + SETUP.json -> a capture directory",
                              description=CAPTURE_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    init.add_argument("photos", nargs="+", metavar="PHOTO", help="RAW files (light, dark and lens-calibration frames), e.g. photos/*.dng")
    init.add_argument("--geometry", required=True, metavar="SETUP.json",
                      help="what you measured: the light, receiver, patches, occluders, markers and which photo "
                      "belongs to which pose (docs/photos.md)")
    init.add_argument("-o", "--output", required=True, metavar="DIR", help="capture directory to create")
    init.add_argument("--force", action="store_true", help="replace DIR if it exists")
    init.set_defaults(handler=_capture_init)
    example = actions.add_parser("example", help="write the shipped synthetic photo example",
                                 description=CAPTURE_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    example.add_argument("-o", "--output", required=True, metavar="DIR", help="example folder to create")
    example.add_argument("--seed", type=_seed, default=0, metavar="S", help="noise seed (default 0)")
    example.add_argument("--force", action="store_true", help="replace DIR if it exists")
    example.set_defaults(handler=_capture_example)


def _capture_init(args) -> int:
    """``capture init``: :func:`shadowfit.capture_init.init_capture`."""
    from fit.markers import MarkerError
    from fit.photon_transfer import PhotonTransferError
    from formats.raw_metadata import RawFileError
    from formats.setup_file import SetupError
    from shadowfit.capture_init import InitError, init_capture

    say = lambda message: print(f"{PROG}: capture init: {message}", file=sys.stderr, flush=True)  # noqa: E731
    try:
        document = init_capture(args.photos, args.geometry, args.output, force=args.force, say=say)
    except (InitError, SetupError, RawFileError, MarkerError, PhotonTransferError) as error:
        raise _CliError(str(error)) from None
    print(f"{PROG}: wrote {args.output}: {len(document['frames'])} frames in {len(document['poses'])} poses, "
          f"capture.json (markers detected, gain {document['sensor']['gain_e_per_dn']:.4g} e-/DN, responsivity "
          f"{'null: camera units' if document['sensor']['responsivity'] is None else 'given'})")
    return 0


def _capture_example(args) -> int:
    """``capture example``: :func:`data_synth.photo_example.write_photo_example`."""
    from data_synth.photo_example import write_photo_example

    if Path(args.output).exists() and not args.force:
        raise _CliError(f"-o/--output {args.output} exists (give --force to replace it)")
    print(f"{PROG}: capture example: rendering the example photos (about 30 s)", file=sys.stderr, flush=True)
    directory = write_photo_example(args.output, seed=args.seed, force=args.force)
    print(f"{PROG}: wrote {directory}: photos/, SETUP.json, truth.json; next: {PROG} capture init "
          f"{directory}/photos/*.dng --geometry {directory}/SETUP.json -o CAPTURE")
    return 0


LAWS_DESCRIPTION = """\
Check the inverse-square and cosine laws on a capture's series (docs/laws.md).
rho E (albedo x irradiance, pi L_out) is measured at one receiver point, the
target (default: where the base pose's light axis meets the receiver), from
a weighted quadratic surface fitted to every usable value within a small
radius, in every pose.

  light_distance series: the exact finite-source model (the renderer, with
    the light's size fitted when capture.json leaves it unknown), the
    distance beyond which the inverse-square law holds within 1 % (against
    the five-times rule), E ~ d^-n fitted on the far-field poses (n = 2),
    and which poses deviate from d^-2.
  receiver_tilt / light_tilt series: E ~ cos^m(theta) fitted (m with its
    standard error) and compared with the exact model's m.

A violation is flagged where data and physics disagree by more than 3
standard errors (e.g. a non-Lambertian receiver, uncorrected vignetting).
"""


def _add_laws(commands) -> None:
    laws = commands.add_parser("laws", help="check the inverse-square and cosine laws on a capture's series",
                               description=LAWS_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter,
                               epilog="Exit status: 0 on success (also when a law is violated: LAWS.json says so), "
                               "2 on bad input (one line on stderr, nothing written).")
    laws.add_argument("capture", metavar="DIR", help="capture directory with series poses (docs/capture.md)")
    laws.add_argument("-o", "--output", required=True, metavar="LAWS.json",
                      help="law-check file (written atomically; its directory must exist)")
    laws.add_argument("--target", metavar="S,T", help="the receiver point (s, t) [m] to measure at "
                      "(default: where the base pose's light axis meets the receiver)")
    laws.add_argument("--radius", type=float, metavar="R", help="radius [m] of the region fitted around the "
                      "target (default: a tenth of the light's distance, inside the target's albedo patch)")
    laws.set_defaults(handler=_laws)


REPORT_DESCRIPTION = """\
Write a calibration report from a fit (docs/report.md): DIR/report.html, one
self-contained HTML file with every figure embedded; the figures also as
DIR/figures/*.png; the numbers as DIR/report.json. It shows the measured and
predicted images, the residuals in sigma units, a penumbra profile, the
parameters with uncertainties (truth and pulls with --truth), correlations,
identifiability, model selection, the law checks (--laws), the speed-against-
error benchmark (--bench) and the provenance.
"""


def _add_report(commands) -> None:
    report = commands.add_parser("report", help="write a calibration report (HTML, PNG, JSON) from RESULT.json",
                                 description=REPORT_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="Exit status: 0 on success, 2 on bad input (one line on stderr, "
                                 "nothing written).")
    report.add_argument("result", metavar="RESULT.json", nargs="?", help="a fit's result (shadowfit fit), with its "
                        "images sidecar beside it")
    report.add_argument("--batch", metavar="OUTDIR", help="instead of RESULT.json: the batch report of a shadowfit "
                        "batch output directory (its summary.json): the table and each fitted parameter across the "
                        "captures with error bars, and the pulls where the captures had truth files (docs/batch.md)")
    report.add_argument("--series", metavar="SERIES.csv", help="with --batch: plot against a value per capture "
                        "instead of the capture order; a CSV file with the header capture,NAME and one row per "
                        "capture (its directory, relative or absolute, or its label)")
    report.add_argument("--laws", metavar="LAWS.json", help="law checks to include (shadowfit laws)")
    report.add_argument("--truth", metavar="truth.json", help="the truth of a synthetic capture: adds truth and "
                        "pulls")
    report.add_argument("--bench", metavar="BENCH.json", help="speed-against-error benchmark results "
                        "(bench/speed_vs_error.py writes bench/results/speed_vs_error.json)")
    report.add_argument("-o", "--output", required=True, metavar="DIR", help="report directory to create "
                        "(must not exist unless --force)")
    report.add_argument("--force", action="store_true", help="replace DIR if it exists")
    report.set_defaults(handler=_report)


DEMO_DESCRIPTION = """\
The whole path on the embedded default, in one command: synthesise the
default capture scene (a 0.5 m square light of 100 W/(m^2 sr) 1 m above
the receiver, a black plate casting a soft shadow) with the demo plan
(128 x 96 px RGGB; an exposure bracket, a light-distance series out to 17 m,
light-tilt and receiver-tilt series) as DNG frames; fit the base pose's
bracket; check the inverse-square and cosine laws on the series; write the
calibration report. Prints the report's path and each fitted value's pull
against the truth.

  DIR/capture/      the synthetic capture (frames/*.dng, capture.json, truth.json)
  DIR/RESULT.json   the fit (and RESULT.npz, its images)
  DIR/LAWS.json     the law checks
  DIR/report/       report.html, figures/*.png, report.json
"""


def _add_demo(commands) -> None:
    demo = commands.add_parser("demo", help="synthesise, fit, check the laws and report on the embedded default",
                               description=DEMO_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter,
                               epilog="Exit status: 0 on success, 1 if a fitted value lies more than 3 standard "
                               "errors from the truth, 2 on bad input.")
    demo.add_argument("-o", "--output", default="out/demo", metavar="DIR",
                      help="output directory (default out/demo; must not exist unless --force)")
    demo.add_argument("--force", action="store_true", help="replace DIR if it exists")
    demo.add_argument("--seed", type=_seed, default=0, metavar="S", help="noise seed (default 0)")
    demo.set_defaults(handler=_demo)


CACHE_ENVIRONMENT = "SHADOWFIT_JAX_CACHE"  # a directory, or "off"
CACHE_MIN_COMPILE_S = 0.0  # [s]: programs that compile faster than this are not cached (0: every one)


def compilation_cache_dir() -> Path | None:
    """Where the command line keeps JAX's persistent compilation cache: ``$SHADOWFIT_JAX_CACHE``
    if set ("off" or empty: no cache), else ``$XDG_CACHE_HOME/shadowfit/jax`` (default
    ``~/.cache/shadowfit/jax``). Never inside a capture or output directory; deleting it only
    costs the next run its compilation."""
    value = os.environ.get(CACHE_ENVIRONMENT)
    if value is not None:
        return None if value.strip().lower() in ("", "off", "none", "0") else Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "shadowfit" / "jax"


def use_compilation_cache() -> None:
    """Turn on JAX's persistent compilation cache (:func:`compilation_cache_dir`) unless the process
    has chosen one already (a test session, a script): the key is the program, the compile options
    and the jax/jaxlib versions, so a hit cannot change a result, only skip a compilation."""
    if jax.config.jax_compilation_cache_dir:
        return
    directory = compilation_cache_dir()
    if directory is None:
        return
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_S)


def main(argv=None) -> int:
    """Run the ``shadowfit`` command line.

    Args:
        argv: arguments without the program name; ``sys.argv[1:]`` if None.

    Returns:
        Exit status: 0 on success (and for ``--help``), 2 on bad input.
    """
    jax.config.update("jax_enable_x64", True)  # the CLI computes in float64 unless --dtype says otherwise
    use_compilation_cache()
    try:
        argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
        args = build_parser().parse_args(argv)
        args.command_line = [PROG, *argv]  # for the outputs' provenance
        return args.handler(args)
    except SystemExit as exit_:  # --help
        return exit_.code if isinstance(exit_.code, int) else USAGE_ERROR
    except (_CliError, SceneError, OSError, _capture_error()) as error:
        message = " ".join(str(error).split()) or type(error).__name__
        print(f"{PROG}: error: {message}", file=sys.stderr)
        return USAGE_ERROR
    except MemoryError:
        print(f"{PROG}: error: {OUT_OF_MEMORY}", file=sys.stderr)
        return USAGE_ERROR
    except jax.errors.JaxRuntimeError as error:
        if "RESOURCE_EXHAUSTED" not in str(error):
            raise
        print(f"{PROG}: error: {OUT_OF_MEMORY}", file=sys.stderr)
        return USAGE_ERROR


OUT_OF_MEMORY = ("out of memory (host or accelerator): nothing was written; bin the frames (--binning B, "
                 "fewer values per pose), fit fewer poses (--poses), or use a smaller plan")


def _render(args) -> int:
    """The ``render`` subcommand."""
    output, png = _output_paths(args)
    dtype = DTYPES[args.dtype]
    scene, grid = _load(args, dtype)
    if args.points is not None:
        grid = None
        points = _load_points(args.points, scene.receiver)
        points = jnp.asarray(points, dtype)
    else:
        if args.grid is not None:
            grid = _grid_argument(args.grid)
        points = grid.points(scene.receiver)
    irradiance, radiance = _render_scene(scene, points, args.method, args.samples, args.seed)
    arrays = {"points": np.asarray(points), "irradiance": irradiance, "radiance": radiance}
    if grid is not None:
        x, y = grid.coordinates(dtype)
        arrays.update(x=np.asarray(x), y=np.asarray(y))
    with staged_outputs() as stage:
        stage.npz(output, arrays)
        if png is not None:
            stage.png(png, radiance_figure(radiance, grid.x_range, grid.y_range))
    written = f"{output}" + (f" and {png}" if png is not None else "")
    shape = " x ".join(str(n) for n in irradiance.shape) or "1"
    print(f"{PROG}: wrote {written} ({shape} points); irradiance E min {irradiance.min():.6g} W/m^2, "
          f"max {irradiance.max():.6g} W/m^2")
    return 0


def _synth(args) -> int:
    """The ``synth`` subcommand."""
    import dataclasses

    from data_synth.capture import prepare, write_capture
    from data_synth.plan import DEFAULT_CAPTURE_SCENE_PATH, load_default_plan, load_plan
    from shadowfit.progress import ProgressBar

    if args.default and args.scene is not None:
        raise _CliError("give either SCENE.json or --default, not both")
    if not args.default and args.scene is None:
        raise _CliError("a scene is required: give SCENE.json or --default")
    if args.plan is None and not args.default:
        raise _CliError("--plan PLAN.json is required with SCENE.json")
    output = Path(args.output)
    if output.exists() and not args.force:
        raise _CliError(f"-o/--output {output} exists (give --force to replace it)")
    scene, _ = load_scene(DEFAULT_CAPTURE_SCENE_PATH if args.default else args.scene, jnp.float64)
    plan, plan_data = load_default_plan() if args.plan is None else load_plan(args.plan)
    if args.tiff:
        plan = dataclasses.replace(plan, write_tiff=True)
        plan_data = {**plan_data, "write_tiff": True}  # truth.json records the plan as run
    setup = prepare(scene, plan)
    nx, ny = setup.camera.resolution
    poses = len(setup.poses)
    print(f"{PROG}: synth: {len(setup.frames)} frames of {nx} x {ny} px in {poses} pose{'s' if poses > 1 else ''}, "
          f"seed {args.seed}", file=sys.stderr)
    write_capture(output, setup, args.seed, plan_data, force=args.force, progress=ProgressBar(f"{PROG}: synth"))
    sensor = plan.sensor
    print(f"{PROG}: wrote {output}: {len(setup.frames)} DNG frames ({nx} x {ny} px, {sensor.cfa_pattern}, "
          f"{sensor.bit_depth}-bit), capture.json, truth.json")
    return 0


def _fit(args) -> int:
    """The ``fit`` subcommand: :func:`shadowfit.pipeline.fit_directory`, then a summary on stdout."""
    from fit.model import UNITS
    from shadowfit.pipeline import FitInputError, fit_directory
    from shadowfit.progress import ProgressBar

    output = _file_output(args.output)
    options = fit_options(args)
    say = lambda message: print(f"{PROG}: fit: {message}", file=sys.stderr, flush=True)  # noqa: E731
    try:
        outcome = fit_directory(args.capture, output, options, command_line=args.command_line, say=say,
                                pose_progress=ProgressBar(f"{PROG}: fit: poses", transient=True))
    except FitInputError as error:
        raise _CliError(str(error)) from None
    analysis, sidecar = outcome.analysis, outcome.sidecar
    result = analysis.result
    state = "converged" if result.converged else "DID NOT CONVERGE"
    if result.model_mismatch is not None:
        state += " but the model does not describe the data"
    print(f"{PROG}: wrote {output}: {analysis.model} model, {state} in {result.solution.iterations} iterations, "
          f"chi2/dof = {result.reduced_chi2:.4g}; its images (for shadowfit report): {sidecar}")
    if result.model_mismatch is not None:
        print(f"{PROG}: {result.model_mismatch['message']}")
    if result.outliers is not None and result.outliers.count:
        print(f"  outliers: {result.outliers.count} values left out beyond {result.outliers.threshold_sigma:g} sigma "
              f"({int(result.outliers.hot_pixels.sum())} pixels in every frame), listed in RESULT.json")
    parameters = outcome.document["parameters"]
    for name in result.layout.names:
        values = ", ".join(f"{v:.6g} +- {e:.2g}" for v, e in zip(result.values[name], result.standard_errors[name]))
        unit = parameters.get(name, {}).get("unit", UNITS[name])
        note = " (camera units, green channel)" if parameters.get(name, {}).get("camera_units") else ""
        print(f"  {name} = {values} {unit}{note}")
    camera = outcome.document.get("camera_units") or {}
    for name in ("radiance", "intensity"):
        if name in camera:
            per_channel = ", ".join(f"{c} {v:.6g} +- {e:.2g}" for c, v, e in
                                    zip(camera[name]["channels"], camera[name]["value"], camera[name]["standard_error"]))
            print(f"  {name} per channel: {per_channel} {camera[name]['unit']}")
    for name, entry in outcome.document.get("combinations", analysis.combinations).items():
        print(f"  {name} = {entry['value']:.6g} +- {entry['standard_error']:.2g} {entry['unit']}")
    for verdict in analysis.verdicts:
        print(f"  note: {verdict.message}")
    return 0


def fit_options(args):
    """The fit options (:class:`shadowfit.pipeline.FitOptions`) of parsed ``fit`` or ``batch`` arguments."""
    from shadowfit.pipeline import FitOptions

    free = None if args.free is None else tuple(n.strip() for n in args.free.split(",") if n.strip())
    return FitOptions(free=free, solver=args.solver, truth=getattr(args, "truth", None),
                      model_selection=not args.no_model_selection, noise_unknown=args.noise_unknown,
                      noise_known_exactly=args.noise_known_exactly, measurement=args.measurement, scene=args.scene,
                      binning=_binning_argument(args.binning), starts=args.starts,
                      poses=None if args.poses is None else tuple(_pose_list(args.poses)), seed=args.seed,
                      float32=args.float32)


def _batch(args) -> int:
    """The ``batch`` subcommand: :func:`fit.batch.fit_many`; exit 1 when any capture failed."""
    from fit.batch import ALLOWED_FAILURES, BatchInputError, fit_many

    options = fit_options(args)
    if options.starts < 1:
        raise _CliError(f"--starts must be >= 1, got {options.starts}")
    if args.allowed_failures is not None and args.allowed_failures < 0:
        raise _CliError(f"--allowed-failures must be >= 0, got {args.allowed_failures}")
    if args.allowed_failures is not None and args.scheduler is not None:
        raise _CliError("--allowed-failures applies to the local cluster; a running scheduler keeps its own "
                        "distributed.scheduler.allowed-failures")
    if args.scene is not None and not Path(args.scene).is_file():
        raise _CliError(f"--scene file not found: {args.scene}")
    try:
        outcome = fit_many(args.captures, args.output, options, workers=args.workers, scheduler=args.scheduler,
                           resume=args.resume, force=args.force, truth_from_capture=args.with_truth,
                           allowed_failures=ALLOWED_FAILURES if args.allowed_failures is None else args.allowed_failures,
                           command_line=args.command_line)
    except BatchInputError as error:
        raise _CliError(str(error)) from None
    except KeyboardInterrupt:
        print(f"{PROG}: batch: interrupted; {Path(args.output) / 'summary.csv'} holds what finished "
              f"(--resume goes on)", file=sys.stderr)
        return 130
    for row in outcome.rows:
        if row["status"] == "failed":
            print(f"  failed: {row['directory']}: {row['reason']}")
    tally = ", ".join(f"{n} {s}" for s, n in outcome.counts.items() if n)
    print(f"{PROG}: batch: {len(outcome.rows)} captures ({tally}) in {outcome.wall_s:.0f} s; "
          f"table: {Path(args.output) / 'summary.csv'}")
    return 1 if outcome.failed else 0


def _binning_argument(text) -> int | None:
    """``--binning``: "auto" (None) or 1 or an even whole number of pixels."""
    if str(text).strip() == "auto":
        return None
    try:
        value = int(text)
    except ValueError:
        value = None
    if value is None or (value != 1 and (value < 2 or value % 2)):
        raise _CliError(f"--binning must be auto, 1 or an even number of pixels (whole 2 x 2 Bayer cells), "
                        f"got {text} px")
    return value


def _pose_list(text: str) -> list[int]:
    """``--poses``: "base" or comma-separated pose indices."""
    if text.strip() == "base":
        return [0]
    try:
        poses = [int(item) for item in text.split(",") if item.strip()]
    except ValueError:
        raise _CliError(f"--poses must be 'base' or comma-separated pose indices, got {text!r}") from None
    if not poses:
        raise _CliError(f"--poses must name at least one pose, got {text!r}")
    return poses


def _laws(args) -> int:
    """The ``laws`` subcommand."""
    from fit.capture_file import load_capture
    from shadowfit.pipeline import laws_output
    from shadowfit.provenance import provenance

    output = _file_output(args.output)
    target = None
    if args.target is not None:
        try:
            target = [float(v) for v in args.target.split(",")]
        except ValueError:
            target = []
        if len(target) != 2 or not all(np.isfinite(target)):
            raise _CliError(f"--target must be two numbers S,T in m, got {args.target!r}")
    if args.radius is not None and not (np.isfinite(args.radius) and args.radius > 0):
        raise _CliError(f"--radius must be > 0 m, got {args.radius} m")
    say = lambda message: print(f"{PROG}: laws: {message}", file=sys.stderr, flush=True)  # noqa: E731
    say(f"loading {args.capture}")
    capture = load_capture(args.capture)
    document = laws_output(capture, output, provenance(args.command_line), target, args.radius, progress=say)
    print(f"{PROG}: wrote {output}")
    checks = ([document["inverse_square"]] if document["inverse_square"] else []) + document["cosine"]
    for check in checks:
        prefix = ("VIOLATION: " if check["violation"] else
                  "INCONCLUSIVE: " if check.get("outcome") == "inconclusive" else "")
        print(f"  {prefix}{check['verdict']}")
    return 0


def _report(args) -> int:
    """The ``report`` subcommand."""
    from reports import ReportInputError, build_report, check_output_directory, load_inputs, write_report
    from shadowfit.provenance import provenance

    output = Path(args.output)
    if (args.batch is None) == (args.result is None):
        raise _CliError("give either RESULT.json or --batch OUTDIR")
    if args.batch is not None:
        return _batch_report(args, output)
    if args.series is not None:
        raise _CliError("--series goes with --batch OUTDIR")
    try:
        check_output_directory(output, args.force)  # before any work
        inputs = load_inputs(args.result, laws_path=args.laws, truth_path=args.truth, bench_path=args.bench)
        paths = write_report(build_report(inputs, provenance=provenance(args.command_line)), output, force=args.force)
    except ReportInputError as error:
        raise _CliError(str(error)) from None
    print(f"{PROG}: wrote {paths.get('html', output / 'report.html')}")
    return 0


def _batch_report(args, output: Path) -> int:
    """``report --batch OUTDIR``: :func:`reports.batch.build_batch_report` of OUTDIR/summary.json."""
    from reports import ReportInputError, check_output_directory, write_report
    from reports.batch import build_batch_report, load_series, load_summary
    from shadowfit.provenance import provenance

    for option in ("laws", "truth", "bench"):
        if getattr(args, option) is not None:
            raise _CliError(f"--{option} goes with RESULT.json, not --batch (the batch table has each capture's pulls)")
    try:
        check_output_directory(output, args.force)
        summary = load_summary(args.batch)
        series = None if args.series is None else load_series(args.series, summary["rows"])
        report = build_batch_report(summary, series, provenance=provenance(args.command_line))
        paths = write_report(report, output, force=args.force)
    except ReportInputError as error:
        raise _CliError(str(error)) from None
    print(f"{PROG}: wrote {paths['html']}")
    return 0


def _demo(args) -> int:
    """The ``demo`` subcommand."""
    from shadowfit.pipeline import DEMO_PULL_LIMIT, run_demo

    output = Path(args.output)
    if output.exists() and not args.force:
        raise _CliError(f"-o/--output {output} exists (give --force to replace it)")
    clock = time.perf_counter()
    outcome = run_demo(output, force=args.force, seed=args.seed, command_line=args.command_line)
    elapsed = time.perf_counter() - clock
    print(f"{PROG}: demo: wrote {outcome.directory} in {elapsed:.0f} s "
          f"({', '.join(f'{k} {v:.0f} s' for k, v in outcome.timings_s.items())})")
    for name, values in outcome.pulls.items():
        print(f"  {name}: pull against the truth {', '.join(f'{p:+.2f}' for p in values)} sigma")
    for violation in outcome.violations:
        print(f"  law check: {violation}")
    print(f"{PROG}: demo: report: {outcome.report}")
    if not outcome.within_truth:
        print(f"{PROG}: demo: a fitted value lies more than {DEMO_PULL_LIMIT:g} standard errors from the truth",
              file=sys.stderr)
        return 1
    return 0


def _file_output(path) -> Path:
    """An output file path whose directory exists and that is not a directory."""
    output = Path(path)
    if output.is_dir():
        raise _CliError(f"-o/--output {output} is a directory, expected a file path")
    if not output.parent.is_dir():
        raise _CliError(f"-o/--output: output directory {output.parent} does not exist")
    return output


def _output_paths(args) -> tuple[Path, Path | None]:
    """Check the output targets before any work is done."""
    if args.png is not None and args.points is not None:
        raise _CliError("--png needs a grid and cannot be used with --points")
    paths = [Path(args.output)] + ([Path(args.png)] if args.png is not None else [])
    for option, path in zip(("-o/--output", "--png"), paths):
        if path.is_dir():
            raise _CliError(f"{option} {path} is a directory, expected a file path")
        if not path.parent.is_dir():
            raise _CliError(f"{option}: output directory {path.parent} does not exist")
    if len(paths) == 2 and paths[0].resolve() == paths[1].resolve():
        raise _CliError(f"-o/--output and --png name the same file {paths[0]}")
    return paths[0], (paths[1] if len(paths) == 2 else None)


def _load(args, dtype):
    if args.default and args.scene is not None:
        raise _CliError("give either SCENE.json or --default, not both")
    if args.default:
        return load_default_scene(dtype)
    if args.scene is None:
        raise _CliError("a scene is required: give SCENE.json or --default")
    return load_scene(args.scene, dtype)


def _grid_argument(values):
    """Grid from ``--grid X0 X1 Y0 Y1 NX NY`` strings."""
    names = ("X0", "X1", "Y0", "Y1", "NX", "NY")
    numbers = []
    for name, text in zip(names, values):
        try:
            numbers.append(float(text) if name[0] != "N" else int(text))
        except ValueError:
            kind = "a number in m" if name[0] != "N" else "a positive integer"
            raise _CliError(f"--grid {name} must be {kind}, got {text!r}") from None
    x0, x1, y0, y1, nx, ny = numbers
    return grid_from_dict({"x_range": [x0, x1], "y_range": [y0, y1], "n": [nx, ny]}, "--grid")


def _load_points(path, receiver) -> np.ndarray:
    """World points [m], shape (..., 3), from an .npy file, checked to lie on the receiver."""
    try:
        points = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise _CliError(f"--points file not found: {path}") from None
    except (OSError, ValueError, EOFError) as error:
        raise _CliError(f"--points {path} is not a readable .npy array: {error}") from None
    if not isinstance(points, np.ndarray):
        points.close()
        raise _CliError(f"--points {path} must be a single .npy array, got an .npz archive")
    if not (np.issubdtype(points.dtype, np.floating) or np.issubdtype(points.dtype, np.integer)):
        raise _CliError(f"--points {path} must hold real numbers in m, got dtype {points.dtype}")
    if points.ndim < 1 or points.shape[-1] != 3 or points.size == 0:
        raise _CliError(f"--points {path} must have shape (..., 3) with at least one point, got {points.shape}")
    points = points.astype(np.float64)
    if not np.all(np.isfinite(points)):
        raise _CliError(f"--points {path} must be finite, got {np.count_nonzero(~np.isfinite(points))} NaN/inf values")
    offset = points - np.asarray(receiver.origin, np.float64)
    height = np.abs(offset @ np.asarray(receiver.normal, np.float64))  # m
    tolerance = ON_PLANE_TOLERANCE * max(1.0, float(np.linalg.norm(offset, axis=-1).max()))  # m
    if height.max() > tolerance:
        raise _CliError(
            f"--points {path} must lie on the receiver plane (within {tolerance:.3g} m), "
            f"got a point {height.max():.3g} m off it"
        )
    return points


METHODS = ("analytic", "mc-uniform", "mc-stratified", "mc-sobol", "mc-solid-angle")


def _render_scene(scene, points, method="analytic", samples=1024, seed=0) -> tuple[np.ndarray, np.ndarray]:
    """Irradiance E [W/m^2] and radiance L_out [W/(m^2 sr)], E computed once, in one jitted call."""
    if method == "analytic":
        def estimate(scene, points):
            return render.irradiance(scene, points)
    else:
        mc_method = method.removeprefix("mc-")
        if mc_method == "solid-angle" and not isinstance(scene.light, render.RectLight):
            raise _CliError(f"--method {method} needs a rect light, got a {type(scene.light).__name__}")
        key = jax.random.key(seed)

        def estimate(scene, points):
            return render.irradiance_mc(scene, points, mc_method, samples, key)

    def both(scene, points):
        irradiance = estimate(scene, points)
        return irradiance, render.radiance_from_irradiance(scene, points, irradiance)

    irradiance, radiance = jax.jit(both)(scene, points)
    return np.asarray(irradiance), np.asarray(radiance)


def _positive_int(name):
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a positive integer, got {text!r}") from None
        if value <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be a positive integer, got {text!r}")
        return value
    return parse


def _seed(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seed must be an integer in [0, 2^32), got {text!r}") from None
    if not 0 <= value < 2**32:
        raise argparse.ArgumentTypeError(f"--seed must be an integer in [0, 2^32), got {text!r}")
    return value
