"""The steps the CLI runs, as functions: fit a capture, check the laws, write the report, the demo.

Each step takes loaded inputs and writes its outputs atomically; the CLI
(:mod:`shadowfit.cli`) parses arguments, checks paths and prints. The demo
chains them on the embedded default scene and demo plan.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import jax.numpy as jnp

from shadowfit.output import replace_directory, staged_outputs
from shadowfit.progress import ProgressBar
from shadowfit.provenance import provenance

DEMO_PLAN_PATH = Path(__file__).resolve().parent.parent / "data_synth" / "data" / "demo_plan.json"
DEMO_SEED = 0
DEMO_PULL_LIMIT = 3.0  # [standard errors]: the demo's fitted values must lie this close to the truth
PROG = "shadowfit"


def read_truth(path) -> dict:
    """A parsed truth.json; ValueError with one line if unreadable or not one."""
    try:
        truth = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"--truth {path}: cannot read ({error})") from None
    if not isinstance(truth, dict) or truth.get("kind") != "shadowfit.truth":
        raise ValueError(f"--truth {path}: not a truth.json (kind must be \"shadowfit.truth\")")
    return truth


def fit_outputs(capture, analysis, output: Path, truth: dict | None, run_provenance: dict,
                capture_label: str | None = None) -> tuple[dict, Path]:
    """Write RESULT.json and its images sidecar (same stem, .npz) together, atomically.

    ``capture_label``: the capture directory as RESULT.json records it (default: where it was read).

    Returns:
        (the RESULT document, the sidecar's path).
    """
    from fit.result_file import analysis_document, images_arrays

    document = analysis_document(analysis, capture_label or str(capture.directory), truth, run_provenance,
                                 camera_units=capture.camera_units)
    images, arrays = images_arrays(capture, analysis)
    sidecar = output.with_suffix(".npz")
    document["images"] = {"file": sidecar.name, **images}
    with staged_outputs() as stage:
        stage.json(output, document)
        stage.npz(sidecar, arrays)
    return document, sidecar


class FitInputError(ValueError):
    """Bad input to a fit (an option, the truth file, the poses): one line naming the field and the value."""


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """The options of ``shadowfit fit`` (and of each capture of ``shadowfit batch``), as values.

    Field by field the command line's options (``shadowfit fit --help``): ``free`` the free
    parameters' names (None: the light's default set), ``binning`` None for auto or B [px],
    ``poses`` None for every pose or a list of pose indices, ``scene`` a scene file's path,
    ``truth`` a truth.json's path, ``float32`` the model's dtype.
    """

    free: tuple | None = None
    solver: str = "lm"
    truth: str | None = None
    model_selection: bool = True
    noise_unknown: bool = False
    noise_known_exactly: bool = False
    measurement: str = "footprint"
    scene: str | None = None
    binning: int | None = None
    starts: int = 1
    poses: tuple | None = None
    seed: int = 0
    float32: bool = False


@dataclasses.dataclass(frozen=True)
class FitOutcome:
    """What :func:`fit_directory` wrote: the RESULT document and the analysis, the images sidecar's
    path, the binning used."""

    document: dict
    analysis: object
    sidecar: Path
    binning: int


def fit_directory(capture_dir, output, options: FitOptions = FitOptions(), command_line=None, say=None,
                  pose_progress=None) -> FitOutcome:
    """Fit one capture directory and write RESULT.json and RESULT.npz at ``output`` atomically: the
    whole of ``shadowfit fit`` but the printing (the command and ``shadowfit batch`` both call it, so
    they write the same files).

    Runs in the caller's precision (the CLI and the batch workers enable float64).

    Args:
        capture_dir: the capture directory (docs/capture.md).
        output: RESULT.json's path (its directory must exist).
        options: :class:`FitOptions`.
        command_line: for the provenance (default ``sys.argv``).
        say: ``say(message)`` for progress lines (default: none).
        pose_progress: a ``(done, total)`` callback over the poses of one model evaluation (used where
            the capture has several poses).

    Raises:
        FitInputError: a bad option or truth file; fit.capture_file.CaptureError: a bad capture;
        OSError: unreadable files.
    """
    from fit.analysis import analyse
    from fit.binning import AUTO_RENDERED_VALUES, auto_binning
    from fit.capture_file import binned, load_capture, select_poses, with_scene
    from fit.outliers import OutlierError
    from shadowfit.scene_file import load_scene, scene_to_dict

    say = (lambda message: None) if say is None else say
    output = Path(output)
    truth = None
    if options.truth is not None:
        try:
            truth = read_truth(options.truth)
        except ValueError as error:
            raise FitInputError(str(error)) from None
    if options.starts < 1:
        raise FitInputError(f"--starts must be >= 1, got {options.starts}")
    scene = None if options.scene is None else scene_to_dict(load_scene(options.scene, jnp.float64)[0])
    say(f"loading {capture_dir}")
    capture = load_capture(capture_dir)
    if options.poses is not None:
        capture = select_poses(capture, list(options.poses))
    if scene is not None:
        capture = with_scene(capture, scene)
    binning = options.binning
    if binning is None:
        poses = len(set(int(p) for p in capture.pose))
        binning = auto_binning(capture.signal.shape[1:], poses)
        if binning > 1:
            say(f"binning {binning} x {binning} px (auto: {poses} poses of {capture.signal.shape[2]} x "
                f"{capture.signal.shape[1]} px exceed {AUTO_RENDERED_VALUES} values per model evaluation; "
                f"--binning 1 fits every pixel, slower)")
    if binning > 1:
        capture = binned(capture, binning)
    say(f"{len(capture.signal)} frames of {capture.signal.shape[2]} x {capture.signal.shape[1]} values"
        f"{f' ({binning} x {binning} px each)' if binning > 1 else ''}, "
        f"{int(capture.usable.sum())} usable ({int(capture.clipped.sum())} clipped, {int(capture.hot.sum())} hot)")
    if options.measurement == "center" and capture.psf_sigma_px > 0.0:
        raise FitInputError(f"--measurement center has no PSF, but capture.json gives optics.psf_sigma_px = "
                            f"{capture.psf_sigma_px:g} px; use the footprint model (the default)")
    try:
        analysis = analyse(capture, options.free, options.solver, select_model=options.model_selection,
                           progress=say, noise_known=not options.noise_unknown,
                           noise_known_exactly=options.noise_known_exactly,
                           pose_progress=pose_progress if len(set(int(p) for p in capture.pose)) > 1 else None,
                           starts=options.starts, seed=options.seed,
                           dtype=jnp.float32 if options.float32 else jnp.float64, measurement=options.measurement)
    except OutlierError as error:
        raise FitInputError(str(error)) from None
    except ValueError as error:  # a free parameter the scene does not have
        raise FitInputError(f"--free: {error}") from None
    run = provenance(command_line, seed=options.seed, dtype="float32" if options.float32 else "float64",
                     truth_seed=None if truth is None else truth.get("seed"))
    document, sidecar = fit_outputs(capture, analysis, output, truth, run)
    return FitOutcome(document=document, analysis=analysis, sidecar=sidecar, binning=binning)


def laws_output(capture, output: Path, run_provenance: dict, target=None, radius_m=None, progress=None,
                capture_label: str | None = None) -> dict:
    """Check the laws on a capture's series and write LAWS.json atomically; returns the document.

    ``capture_label``: the capture directory as LAWS.json records it (default: where it was read).
    """
    from fit.laws import check_laws
    from fit.result_file import json_safe

    document = json_safe({**check_laws(capture, target, radius_m, progress), "provenance": run_provenance})
    if capture_label is not None:
        document["capture"] = capture_label
    with staged_outputs() as stage:
        stage.json(output, document)
    return document


def pulls(document: dict) -> dict:
    """name -> list of pulls (value - true) / sigma in a RESULT document (parameters and combinations)."""
    out = {name: entry["pull"] if isinstance(entry["pull"], list) else [entry["pull"]]
           for name, entry in document.get("parameters", {}).items() if entry.get("pull") is not None}
    out.update({name: [entry["pull"]] for name, entry in document.get("combinations", {}).items()
                if entry.get("pull") is not None})
    return out


@dataclasses.dataclass(frozen=True)
class DemoOutcome:
    """What the demo wrote and found: paths, the fitted values' pulls against the truth, the law
    checks' violations, and seconds per step."""

    directory: Path
    report: Path
    pulls: dict
    violations: list
    timings_s: dict

    @property
    def within_truth(self) -> bool:
        return all(abs(p) <= DEMO_PULL_LIMIT for values in self.pulls.values() for p in values)


def run_demo(directory, force: bool = False, seed: int = DEMO_SEED, stream=None, command_line=None) -> DemoOutcome:
    """The whole path on the embedded default: synthesise the default capture scene with the demo
    plan (DNG frames), fit its base pose, check the laws on its series, write the report.

    Everything is written into a temporary sibling of ``directory`` and renamed into place at the
    end: an error leaves nothing. Runs in float64: the caller enables ``jax_enable_x64`` (the CLI
    does).

    Args:
        directory: where to write (``capture/``, ``RESULT.json``, ``RESULT.npz``, ``LAWS.json``,
            ``report/``). Must not exist unless ``force``.
        force: replace an existing ``directory``.
        seed: the synthetic noise seed.
        stream: where progress goes (default stderr).
        command_line: for the outputs' provenance (default ``sys.argv``).

    Raises:
        FileExistsError: ``directory`` exists and not ``force``.
    """
    from data_synth.capture import prepare, write_capture
    from data_synth.plan import DEFAULT_CAPTURE_SCENE_PATH, load_plan
    from fit.analysis import analyse
    from fit.capture_file import load_capture, select_poses
    from shadowfit.scene_file import load_scene

    stream = sys.stderr if stream is None else stream
    directory = Path(directory)
    if directory.exists() and not force:
        raise FileExistsError(f"-o {directory} exists (give --force to replace it)")
    directory.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
    say = lambda step, message: print(f"{PROG}: demo [{step}/4] {message}", file=stream, flush=True)  # noqa: E731
    timings, clock = {}, time.perf_counter()
    command = provenance(command_line, seed=seed)
    try:
        scene, _ = load_scene(DEFAULT_CAPTURE_SCENE_PATH, jnp.float64)
        plan, plan_data = load_plan(DEMO_PLAN_PATH)
        setup = prepare(scene, plan)
        nx, ny = setup.camera.resolution
        say(1, f"synthesising the default scene: {len(setup.frames)} DNG frames of {nx} x {ny} px in "
               f"{len(setup.poses)} poses, seed {seed}")
        capture_dir = staging / "capture"
        write_capture(capture_dir, setup, seed, plan_data,
                      progress=ProgressBar(f"{PROG}: demo [1/4] synth", stream))
        truth = read_truth(capture_dir / "truth.json")
        timings["synth"] = time.perf_counter() - clock

        clock = time.perf_counter()
        capture = load_capture(capture_dir)
        base = select_poses(capture, [0])
        say(2, f"fitting the base pose ({len(base.signal)} frames; compiling the model takes most of it)")
        fit_bar = ProgressBar(f"{PROG}: demo [2/4] fit", stream)
        fits_started = []

        def fit_progress(message):  # analyse reports each fit it starts: area, (refit,) point
            fit_bar(min(len(fits_started), 2), 3, message)
            fits_started.append(message)

        analysis = analyse(base, progress=fit_progress)
        final_capture = str(directory / "capture")  # where the files are once the demo is done
        document, _ = fit_outputs(base, analysis, staging / "RESULT.json", truth, command, final_capture)
        fit_bar(3, 3, "done")
        timings["fit"] = time.perf_counter() - clock

        clock = time.perf_counter()
        say(3, "checking the inverse-square and cosine laws on the series")
        laws = laws_output(capture, staging / "LAWS.json", command, progress=lambda message: say(3, message),
                           capture_label=final_capture)
        timings["laws"] = time.perf_counter() - clock

        clock = time.perf_counter()
        say(4, "writing the calibration report")
        from reports import build_report, load_inputs, write_report

        bench = Path("bench/results/speed_vs_error.json")
        inputs = load_inputs(staging / "RESULT.json", laws_path=staging / "LAWS.json",
                             truth_path=capture_dir / "truth.json", bench_path=bench if bench.is_file() else None)
        inputs = dataclasses.replace(inputs, files={  # the paths the files will have once in place
            role: {**entry, "path": str(entry["path"]).replace(os.path.abspath(staging), os.path.abspath(directory))}
            for role, entry in inputs.files.items()})
        write_report(build_report(inputs, provenance=command), staging / "report")
        timings["report"] = time.perf_counter() - clock
        replace_directory(staging, directory)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return DemoOutcome(directory=directory, report=directory / "report" / "report.html", pulls=pulls(document),
                       violations=list(laws.get("violations", [])), timings_s=timings)
