"""Benchmark: fit speed on the captures of the fit-speed issue, each row in its own process.

Rows (``--rows``, comma-separated; default every row but ``solvers``):

* ``small``: a 320 x 240 px, 3-frame, one-pose capture with one blocker in view (radiance,
  size, albedo free), rendered by data_synth's supersampled path (tests/fit/realistic.py's plan
  at that resolution). In one process: the first fit (compilation included) and the warm fit
  (median of --repeats); then ``shadowfit fit`` (with model selection) twice in fresh processes
  sharing a new, empty compilation cache: the first-ever run and a repeated one.
* ``default``: the embedded default capture (``shadowfit synth --default``: 1024 x 768 px,
  19 frames, 12 poses; ``--default-capture DIR`` reuses one), fitted as the CLI does
  (``--binning auto``: 8 x 8 blocks), first and warm, in one process.
* ``large``: 1024 x 1024 px, 4 frames, one pose, no occluder (the example scene's plan at that
  resolution), no binning, first and warm.
* ``demo``: ``shadowfit demo`` in a fresh process with an empty compilation cache (cold).
* ``solvers``: the direct LM against jaxopt's LM on the same problem (the ``small`` capture at
  --solver-binning), warm, iterations and the largest difference of the optima in standard errors.

Every row prints the machine, cold and warm seconds, the solver iterations (coarse + full
resolution evaluations) and the peak resident memory of its process (``ru_maxrss``); the table
goes to stdout and the rows to JSON (``--out``). Timings are measured, never asserted: the goals
of the issue are printed beside them.

    python bench/fit_speed.py [--rows small,default,large,demo] [--repeats 3]
                              [--default-capture DIR] [--out bench/results/fit_speed.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ROWS = ("small", "default", "large", "demo", "solvers")
DEFAULT_ROWS = ("small", "default", "large", "demo")
GOALS = {"small": "warm <= 0.5 s; repeated CLI run <= 10 s; first run: compile <= 30 s",
         "default": "warm <= 10 s; peak RSS <= 4 GB", "large": "warm <= 5 s",
         "demo": "<= 45 s cold at >= 512 x 384 px", "solvers": "jaxopt default where within 1.5x"}
MEASURE = """
import resource, subprocess, sys, time
start = time.perf_counter()
code = subprocess.run(sys.argv[1:]).returncode
wall = time.perf_counter() - start
peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
print(f"MEASURED {code} {wall} {peak}", file=sys.stderr)
sys.exit(code)
"""


def say(message):
    print(f"[fit_speed] {message}", file=sys.stderr, flush=True)


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9


def measured(command: list[str], env=None) -> dict:
    """Run ``command`` in a fresh process: exit status, wall time [s], peak RSS [GB]."""
    process = subprocess.run([sys.executable, "-c", MEASURE, *command], stderr=subprocess.PIPE, text=True, env=env)
    lines = process.stderr.splitlines()
    code, wall, peak_kb = next(line for line in lines if line.startswith("MEASURED")).split()[1:]
    if int(code) != 0:
        sys.stderr.write("\n".join(lines[-20:]) + "\n")
    return {"command": " ".join(command), "exit_status": int(code), "wall_s": float(wall),
            "peak_rss_gb": int(peak_kb) * 1024 / 1e9}


# ------------------------------------------------------------------ captures

def small_capture(directory: Path) -> Path:
    from tests.fit import realistic
    from tests.fit.synthetic import write

    return write(directory / "small_320x240", seed=0, scene=realistic.scene(),
                 plan=realistic.plan(resolution=(320, 240)))


def large_capture(directory: Path) -> Path:
    import data_synth
    from formats.scene_file import scene_from_dict

    scene_data = json.loads((ROOT / "examples" / "data" / "scene.json").read_text())
    plan = json.loads((ROOT / "examples" / "data" / "plan.json").read_text())
    nx = ny = 1024
    pitch, focal_per_px = 4.8e-6, 0.75e-3 / 96  # the example plan's field of view at this resolution
    plan["camera"].update(resolution=[nx, ny], sensor_size_m=[nx * pitch, ny * pitch], focal_length_m=focal_per_px * nx)
    scene, _ = scene_from_dict(scene_data)
    setup = data_synth.prepare(scene, data_synth.plan_from_dict(plan))
    return data_synth.write_capture(directory / "large_1024x1024", setup, seed=0, plan_data=plan, force=True)


# ------------------------------------------------------------------ in-process rows (run as children)

def timed_fits(capture, free, repeats: int) -> dict:
    """First and warm fit of one capture: seconds, iterations, evaluations, the optimum."""
    import fit
    from fit import evaluate

    counts = {"normal_equations": 0, "residuals": 0, "predicted": 0}
    for name in counts:
        original = getattr(evaluate.PoseByPose, name)

        def counted(self, *a, _original=original, _key=name, **k):
            counts[_key] += 1
            return _original(self, *a, **k)

        setattr(evaluate.PoseByPose, name, counted)
    start = time.perf_counter()
    fit.fit_capture(capture, free)  # the first fit: compilation included
    first_s = time.perf_counter() - start
    warm_times = []
    for _ in range(repeats):
        for key in counts:
            counts[key] = 0
        start = time.perf_counter()
        warm = fit.fit_capture(capture, free)
        warm_times.append(time.perf_counter() - start)
    return {"first_s": first_s, "warm_s": statistics.median(warm_times), "warm_all_s": warm_times,
            "evaluations_per_warm_fit": dict(counts), "timings_s": warm.timings_s,
            "coarse_binning": warm.data.get("coarse_binning"), "binning": warm.data.get("binning"),
            "used_values": warm.used, "converged": warm.converged, "reduced_chi2": warm.reduced_chi2,
            "values": {k: v.tolist() for k, v in warm.values.items()},
            "standard_errors": {k: v.tolist() for k, v in warm.standard_errors.items()}}


def child(row: str, capture_dir: str, repeats: int) -> dict:
    import fit

    free = ("radiance", "size", "albedo")
    if row in ("small", "large"):
        capture = fit.load_capture(capture_dir)
        out = timed_fits(capture, free, repeats)
    elif row == "default":  # binned as the CLI's --binning auto bins it
        from fit.binning import auto_binning
        from fit.capture_file import binned

        raw = fit.load_capture(capture_dir)
        factor = auto_binning(raw.signal.shape[1:], len(set(int(p) for p in raw.pose)))
        capture = raw if factor == 1 else binned(raw, factor)
        del raw
        out = timed_fits(capture, free, repeats)
    elif row == "solvers":
        out = solver_comparison(capture_dir, repeats)
    else:
        raise ValueError(row)
    out["peak_rss_gb"] = peak_rss_gb()
    return out


def solver_comparison(capture_dir: str, repeats: int) -> dict:
    """The direct LM and jaxopt's LM from the same start on the same (binned) problem, warm."""
    import numpy as np

    import fit
    from fit import fitter, model
    from fit.solvers import solve

    capture = fit.load_capture(capture_dir, binning=4)
    free = ("radiance", "size", "albedo")
    reference = fit.fit_capture(capture, free, coarse=1)
    scenes = fitter.scenes_from_capture(capture)
    layout = model.layout_for(free, scenes[0])
    measured_by = fitter.measurement_of(capture)
    data = reference.observations
    rows = {}
    for solver in ("lm", "jaxopt-lm"):
        problem, compiled = fitter.least_squares(layout, capture, scenes, data, measured_by, solver)
        theta0 = fitter.initial_theta(layout, scenes, problem)
        solve(problem, theta0, solver, compiled)  # compile
        times, solution = [], None
        for _ in range(repeats):
            start = time.perf_counter()
            solution = solve(problem, theta0, solver, compiled)
            times.append(time.perf_counter() - start)
        sigma = np.sqrt(np.diag(reference.covariance_theta))
        rows[solver] = {"warm_s": statistics.median(times), "iterations": solution.iterations,
                        "max_difference_sigma": float(np.max(np.abs(solution.theta - reference.theta) / sigma)),
                        "converged": solution.converged}
    rows["values"] = int(np.count_nonzero(np.asarray(data.weight)))
    return rows


# ------------------------------------------------------------------ driver

def run_child(row: str, capture_dir: Path, repeats: int) -> dict:
    with tempfile.NamedTemporaryFile(suffix=".json") as handle:
        command = [sys.executable, __file__, "--child", row, "--capture", str(capture_dir),
                   "--repeats", str(repeats), "--child-out", handle.name]
        done = subprocess.run(command, cwd=ROOT)
        if done.returncode != 0:
            return {"error": f"exit {done.returncode}"}
        return json.loads(Path(handle.name).read_text())


def cli_runs(capture_dir: Path, scratch: Path) -> dict:
    """``shadowfit fit`` twice in fresh processes sharing a new compilation cache: first-ever, repeated."""
    shadowfit = str(Path(sys.executable).with_name("shadowfit"))
    env = dict(os.environ, SHADOWFIT_JAX_CACHE=str(scratch / "jax-cache"))
    runs = {}
    for name in ("first_ever", "repeated"):
        result = scratch / f"RESULT-{name}.json"
        runs[name] = measured([shadowfit, "fit", str(capture_dir), "-o", str(result), "--truth",
                               str(capture_dir / "truth.json")], env=env)
        if result.exists():
            document = json.loads(result.read_text())
            runs[name]["model"] = document.get("model")
            runs[name]["timings_s"] = document.get("timings_s")
    return runs


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", default=",".join(DEFAULT_ROWS), help=f"comma-separated, of {', '.join(ROWS)}")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--default-capture", help="a `shadowfit synth --default` capture to reuse")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "fit_speed.json"))
    parser.add_argument("--child", choices=ROWS, help=argparse.SUPPRESS)
    parser.add_argument("--capture", help=argparse.SUPPRESS)
    parser.add_argument("--child-out", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    import jax

    jax.config.update("jax_enable_x64", True)  # a script at the edge: float64 must be available
    if args.child:
        Path(args.child_out).write_text(json.dumps(child(args.child, args.capture, args.repeats)))
        return 0
    rows = [r for r in args.rows.split(",") if r]
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        parser.error(f"unknown rows {unknown}; known: {', '.join(ROWS)}")
    machine = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
               "cpus": os.cpu_count(), "python": platform.python_version()}
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp)
        if "small" in rows or "solvers" in rows:
            say("writing the 320 x 240 px capture")
            small = small_capture(scratch)
        if "small" in rows:
            say("small: in-process fits")
            results["small"] = run_child("small", small, args.repeats)
            say("small: shadowfit fit, twice, fresh processes, one new compilation cache")
            results["small"]["cli"] = cli_runs(small, scratch)
        if "solvers" in rows:
            say("solvers")
            results["solvers"] = run_child("solvers", small, args.repeats)
        if "default" in rows:
            capture = Path(args.default_capture) if args.default_capture else scratch / "default"
            if not args.default_capture:
                say("default: shadowfit synth --default (about 5 minutes)")
                shadowfit = str(Path(sys.executable).with_name("shadowfit"))
                synth = measured([shadowfit, "synth", "--default", "-o", str(capture)])
                if synth["exit_status"] != 0:
                    results["default"] = {"error": "synth failed"}
            if "default" not in results:
                say("default: in-process fits")
                results["default"] = run_child("default", capture, args.repeats)
        if "large" in rows:
            say("large: writing the 1024 x 1024 px capture")
            large = large_capture(scratch)
            say("large: in-process fits")
            results["large"] = run_child("large", large, args.repeats)
        if "demo" in rows:
            say("demo: shadowfit demo, fresh process, empty compilation cache")
            shadowfit = str(Path(sys.executable).with_name("shadowfit"))
            env = dict(os.environ, SHADOWFIT_JAX_CACHE=str(scratch / "demo-cache"))
            results["demo"] = {"cold": measured([shadowfit, "demo", "-o", str(scratch / "demo"), "--force"], env=env)}
    print(f"machine: {machine['processor']}, {machine['cpus']} CPUs, {machine['platform']}, python {machine['python']}")
    print(f"{'row':<9} {'first s':>8} {'warm s':>8} {'evals (ne/res/pred)':>20} {'coarse':>6} {'peak GB':>8}  goal")
    for row in rows:
        entry = results.get(row, {})
        if "error" in entry or row in ("demo", "solvers"):
            continue
        counts = entry["evaluations_per_warm_fit"]
        print(f"{row:<9} {entry['first_s']:>8.1f} {entry['warm_s']:>8.2f} "
              f"{counts['normal_equations']:>8}/{counts['residuals']}/{counts['predicted']:<6}"
              f" {str(entry['coarse_binning']):>6} {entry['peak_rss_gb']:>8.2f}  {GOALS[row]}")
    if "small" in results and "cli" in results["small"]:
        for name, run in results["small"]["cli"].items():
            print(f"small, shadowfit fit ({name.replace('_', ' ')}, fresh process): {run['wall_s']:.1f} s wall, "
                  f"exit {run['exit_status']}, peak {run['peak_rss_gb']:.2f} GB, model {run.get('model')}")
    if "demo" in results:
        run = results["demo"]["cold"]
        print(f"demo (cold, fresh process and cache): {run['wall_s']:.1f} s, exit {run['exit_status']}, "
              f"peak {run['peak_rss_gb']:.2f} GB  goal: {GOALS['demo']}")
    if "solvers" in results and "error" not in results["solvers"]:
        entry = results["solvers"]
        for solver in ("lm", "jaxopt-lm"):
            print(f"solver {solver:<10} warm {entry[solver]['warm_s']:.2f} s, {entry[solver]['iterations']} iterations, "
                  f"optimum within {entry[solver]['max_difference_sigma']:.1e} sigma ({entry['values']} values)")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    previous = json.loads(out.read_text()) if out.exists() else {}
    previous.get("rows", {}).update(results)
    document = {"machine": machine, "date": time.strftime("%Y-%m-%d %H:%M"), "goals": GOALS,
                "rows": previous.get("rows", results)}
    out.write_text(json.dumps(document, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
