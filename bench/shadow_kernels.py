"""Benchmark: the renderer with and without the boundary-arc kernel where occluders' cones meet.

``render.irradiance`` on a 512 x 512 grid of scenes with several occluders,
in two configurations, each traced and compiled into its own program, then
called in turn, one call of each at a time, so that both see the same
(shared, noisy) machine:

  * ``careful``: the points where two occluders' cones can meet go to the
    careful clipping kernel (inclusion-exclusion; the code before
    render/arc_shadow.py);
  * ``arcs``: they go to the boundary-arc kernel first (the default), the
    careful kernel only where it refuses.

Prints the machine and a table of warm medians and first-call (compile)
times, writes JSON with every call's time; the
largest difference of each configuration's E from the first's is printed
relative to the largest E.

    python bench/shadow_kernels.py [--grid 512] [--repeats 10] [--scenes overlapping three]
                                   [--out bench/results/shadow_kernels.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # a script at the edge: float64 must be available
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import render  # noqa: E402
from render import examples, shadow  # noqa: E402
from render.scene import QuadOccluder, box_from_corners  # noqa: E402
from bench.speed_vs_error import warm_median  # noqa: E402

CONFIGS = {"careful": False, "arcs": True}


def three_occluders():
    """The overlapping blockers, a third quad rotated between them and a box below: four occluders."""
    base = examples.overlapping_blockers()
    z = jnp.array([0.0, 0.0, 1.0])
    third = QuadOccluder(center=jnp.array([0.0, -0.1, 0.42]), normal=z, u_axis=jnp.array([0.6, 0.8, 0.0]),
                         size=jnp.array([0.22, 0.3]))
    box = box_from_corners(jnp.array([-0.2, -0.25, 0.2]), jnp.array([0.05, -0.05, 0.35]))
    return dataclasses.replace(base, occluders=base.occluders + (third, box))


def scene_named(name):
    return three_occluders() if name == "three" else examples.PENUMBRA_SCENES[name]()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grid", type=int, default=512, help="points per side of the receiver grid")
    parser.add_argument("--repeats", type=int, default=10, help="warm runs of each configuration, interleaved")
    parser.add_argument("--scenes", nargs="+", default=["overlapping", "three"],
                        choices=["three"] + sorted(examples.PENUMBRA_SCENES),
                        help="'three': the overlapping blockers plus a third quad and a box")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "shadow_kernels.json"))
    args = parser.parse_args()
    s = (np.arange(args.grid) + 0.5) / args.grid * 2 - 1
    x, y = np.meshgrid(s, s)
    points = jnp.asarray(np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=-1))
    count = points.shape[0]
    machine = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
               "cpus": os.cpu_count(), "jax": jax.__version__, "backend": jax.default_backend()}
    runs = []
    for name in args.scenes:
        scene = scene_named(name)
        programs, reference = {}, None
        for config, arcs in CONFIGS.items():
            # Each configuration is traced (the switch is read then) and compiled into its own program.
            shadow.ARC_KERNEL = arcs
            fn = jax.jit(lambda scene, points: render.irradiance(scene, points))
            start = time.perf_counter()
            e = np.asarray(jax.block_until_ready(fn(scene, points)))
            first = time.perf_counter() - start
            reference = e if reference is None else reference
            programs[config] = (fn, first, float(np.max(np.abs(e - reference)) / np.max(np.abs(reference))))
        # Warm calls interleaved one by one, so that every configuration sees the same machine.
        times = {config: [] for config in programs}
        for _ in range(args.repeats):
            for config, (fn, _, _) in programs.items():
                start = time.perf_counter()
                jax.block_until_ready(fn(scene, points))
                times[config].append(time.perf_counter() - start)
        for config, (fn, first, difference) in programs.items():
            warm = statistics.median(times[config])
            runs.append({"scene": name, "config": config, "first_s": first, "warm_s": warm,
                         "warm_runs_s": times[config], "difference": difference})
            print(f"{name:<12} {config:<15} first {first:6.1f} s  warm {warm:.4f} s", flush=True)
    shadow.ARC_KERNEL = True
    peak_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    print(f"\nmachine: {machine['processor']}, {machine['cpus']} CPUs, {machine['platform']}, jax {machine['jax']} "
          f"({machine['backend']}), float64, {count} points, warm medians of {args.repeats} calls interleaved "
          f"across the configurations; peak resident memory {peak_gb:.2f} GB")
    print(f"{'scene':<12} {'configuration':<15} {'warm s':>8} {'M points/s':>11} {'speed-up':>9} "
          f"{'first s':>8} {'max diff':>9}")
    summary = []
    for name in args.scenes:
        base = None
        for config in CONFIGS:
            mine = [r for r in runs if r["scene"] == name and r["config"] == config]
            if not mine:
                continue
            warm, first, diff = mine[0]["warm_s"], mine[0]["first_s"], mine[0]["difference"]
            base = warm if base is None else base
            summary.append({"scene": name, "config": config, "warm_s": warm, "first_s": first,
                            "points_per_s": count / warm, "speedup": base / warm, "difference": diff})
            print(f"{name:<12} {config:<15} {warm:>8.4f} {count / warm / 1e6:>11.2f} {base / warm:>8.2f}x "
                  f"{first:>8.1f} {diff:>9.1e}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "grid": args.grid, "repeats": args.repeats,
                               "peak_rss_gb": peak_gb, "summary": summary, "runs": runs},
                              indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
