"""Benchmark: end-to-end fit time and warm solve time, against scipy and optimistix on the same residuals.

A synthetic capture (the example scene of examples/data, a 4-exposure
bracket, no occluder) is written at the chosen resolution and loaded with
the chosen binning (default: 1024 x 1024 px binned 2 x 2, i.e. 4 frames of
512 x 512 values, the issue's goal); then, in one run on the same machine:

* load: reading the DNGs, building the masks, binning;
* first fit: start + compile + solve (shadowfit's jaxopt Levenberg-Marquardt);
* warm fit: the same fit again (compiled), median of --repeats, in float64
  and in float32;
* scipy.optimize.least_squares 'trf' and 'lm' and optimistix's
  LevenbergMarquardt (if installed) on the same jitted whitened residuals
  and Jacobian, from the same start, warm, median of --repeats;
* the largest relative difference of each optimum from shadowfit's float64 one.

Prints a table and writes JSON.

    python bench/fit_speed.py [--resolution 1024 1024] [--binning 2] [--free radiance,size,albedo]
                              [--repeats 3] [--out bench/results/fit_speed.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # a script at the edge: float64 must be available

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402

import data_synth  # noqa: E402
import fit  # noqa: E402
from fit import fitter, model  # noqa: E402
from fit.evaluate import WholeProgram  # noqa: E402
from formats.scene_file import scene_from_dict  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PITCH = 4.8e-6  # m
FOCAL_PER_PX = 0.75e-3 / 96  # m per px of width: the example plan's field of view at any resolution


def capture_at(resolution, directory: Path) -> Path:
    scene_data = json.loads((ROOT / "examples" / "data" / "scene.json").read_text())
    plan = json.loads((ROOT / "examples" / "data" / "plan.json").read_text())
    nx, ny = resolution
    plan["camera"].update(resolution=[nx, ny], sensor_size_m=[nx * PITCH, ny * PITCH],
                          focal_length_m=FOCAL_PER_PX * nx)
    scene, _ = scene_from_dict(scene_data)
    setup = data_synth.prepare(scene, data_synth.plan_from_dict(plan))
    return data_synth.write_capture(directory / f"capture_{nx}x{ny}", setup, seed=0, plan_data=plan, force=True)


def say(message):
    print(f"[fit_speed] {message}", file=sys.stderr, flush=True)


def timed(function, repeats):
    times, value = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        value = function()
        times.append(time.perf_counter() - start)
    return statistics.median(times), value


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--resolution", nargs=2, type=int, default=[1024, 1024], metavar=("NX", "NY"))
    parser.add_argument("--binning", type=int, default=2)
    parser.add_argument("--free", default="radiance,size,albedo")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "fit_speed.json"))
    args = parser.parse_args(argv)
    free = tuple(args.free.split(","))

    with tempfile.TemporaryDirectory() as tmp:
        say(f"writing a {args.resolution[0]} x {args.resolution[1]} px capture")
        directory = capture_at(tuple(args.resolution), Path(tmp))
        say("loading")
        load_s, capture = timed(lambda: fit.load_capture(directory, binning=args.binning), 1)
        say("first fit (compiles)")
        start = time.perf_counter()
        first = fit.fit_capture(capture, free)
        first_s = time.perf_counter() - start
        say(f"first fit {time.perf_counter() - start:.1f} s; warm fits")
        warm_s, warm = timed(lambda: fit.fit_capture(capture, free), args.repeats)
        say(f"warm fit {warm_s:.2f} s; float32")
        start = time.perf_counter()
        fit.fit_capture(capture, free, dtype=jnp.float32)
        first32_s = time.perf_counter() - start
        warm32_s, warm32 = timed(lambda: fit.fit_capture(capture, free, dtype=jnp.float32), args.repeats)

        scenes = fitter.scenes_from_capture(capture)
        layout = model.layout_for(free, scenes[0])
        residual, jacobian, _ = fitter._functions(layout, tuple(int(p) for p in capture.pose),
                                                  capture.pixel_mapping, "lm",
                                                  fitter.MAX_ITERATIONS)
        data = warm.observations  # the final weights of shadowfit's fit: every solver sees the same problem
        arguments = (data, scenes, jnp.asarray(model.light_center(scenes[0].light)), capture.camera, capture.sensor)
        theta0 = fitter.initial_theta(layout, scenes, WholeProgram(residual, jacobian, arguments))
        r = lambda t: np.asarray(residual(jnp.asarray(t), *arguments))  # noqa: E731
        j = lambda t: np.asarray(jacobian(jnp.asarray(t), *arguments))  # noqa: E731
        rows = [("shadowfit fit_capture (start scan + 2 LM solves)", warm_s, warm.theta, warm.solution.iterations),
                ("shadowfit fit_capture, float32 model", warm32_s, warm32.theta, warm32.solution.iterations)]
        say("scipy and optimistix")
        for method in ("trf", "lm"):
            seconds, solution = timed(lambda: scipy.optimize.least_squares(
                r, theta0, jac=j, method=method, xtol=1e-12, ftol=1e-12, gtol=1e-12), args.repeats)
            rows.append((f"scipy least_squares '{method}'", seconds, solution.x, solution.nfev))
        try:
            import optimistix

            solver = optimistix.LevenbergMarquardt(rtol=1e-10, atol=1e-10)
            fn = lambda t, a: residual(t, *a)  # noqa: E731
            run = jax.jit(lambda t0, a: optimistix.least_squares(fn, solver, t0, args=a, max_steps=200).value)
            run(jnp.asarray(theta0), arguments).block_until_ready()  # compile
            seconds, value = timed(lambda: np.asarray(run(jnp.asarray(theta0), arguments)), args.repeats)
            rows.append(("optimistix LevenbergMarquardt (jitted)", seconds, value, None))
        except ImportError:
            rows.append(("optimistix (not installed)", None, None, None))

    print(f"capture {args.resolution[0]} x {args.resolution[1]} px binned {args.binning} x {args.binning}: "
          f"{len(capture.signal)} frames of {capture.signal.shape[2]} x {capture.signal.shape[1]} values, "
          f"{warm.used} fitted, {layout.size} parameters ({', '.join(free)}); "
          f"{platform.processor() or platform.machine()}")
    print(f"load {load_s:.2f} s; first fit (start + compile + solve) {first_s:.1f} s "
          f"[start {first.timings_s['start']:.2f} s, compile and solve {first.timings_s['compile_and_solve']:.1f} s]; "
          f"first float32 fit {first32_s:.1f} s")
    print(f"{'solver':42s} {'warm s':>8s} {'max rel diff':>13s} {'iter/nfev':>9s}")
    table = []
    for name, seconds, theta, count in rows:
        diff = None if theta is None else float(np.max(np.abs(np.asarray(theta) - warm.theta) /
                                                       np.maximum(np.abs(warm.theta), 1e-3)))
        shown = "-" if seconds is None else f"{seconds:8.3f}"
        print(f"{name:42s} {shown:>8s} {('-' if diff is None else f'{diff:.1e}'):>13s} {str(count or '-'):>9s}")
        table.append({"solver": name, "warm_s": seconds, "max_relative_difference": diff, "iterations": count})
    result = {"resolution": args.resolution, "binning": args.binning, "free": list(free),
              "frames": len(capture.signal), "values": warm.used,
              "parameters": layout.size, "load_s": load_s, "first_fit_s": first_s,
              "first_fit_timings_s": first.timings_s, "warm_fit_s": warm_s, "first_float32_fit_s": first32_s,
              "warm_float32_fit_s": warm32_s, "solvers": table,
              "machine": platform.platform(), "jax": jax.__version__}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
