"""Benchmark: analytic irradiance throughput and compile time; exact disk shadows.

For a rectangle and a disk light 1 m up and the rectangle 5 m up (the polygon
kernel's far field) over 256^2 and 1024^2 receiver grids, in
float32 and float64: the compile time of the jitted irradiance and the warm
throughput (points per second, median of repeated runs). Then the disk light
with one blocker (render.examples.disk_light_blocker) on a 512^2 grid over
[-1, 1]^2 m: the exact shadow (render.disk_shadow) and the equal-area 32-gon
approximation side by side, both dtypes, and the exact shadow's largest error
against the independent polar quadrature of tests/render/reference.py on
--reference-points penumbra points (relative to E). Prints tables and writes JSON.

    python bench/irradiance_throughput.py [--repeats 7] [--reference-points 200]
        [--out bench/results/irradiance_throughput.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # a script at the edge: float64 must be available

import jax.numpy as jnp  # noqa: E402

import render  # noqa: E402
from render.scene import DiskLight, RectLight, Scene, default_receiver, receiver_points  # noqa: E402


def make_scene(kind: str, dtype) -> Scene:
    """"rect", "disk": 1 m above the 3 m x 3 m grid; "rect-far": the rectangle 5 m up, where every
    point is in the polygon kernel's far field (the light's radius below 0.1 of its distance).
    "rect-far" runs the program compiled for "rect" (one program holds both branches), so its
    compile time reads as about 0."""
    receiver = default_receiver(dtype)
    if kind in ("rect", "rect-far"):
        light = RectLight(
            center=jnp.array([0.1, -0.05, 5.0 if kind == "rect-far" else 1.0], dtype),
            normal=jnp.array([0.0, 0.0, -1.0], dtype),
            u_axis=jnp.array([1.0, 0.0, 0.0], dtype), size=jnp.array([0.5, 0.3], dtype),
            radiance=jnp.asarray(100.0, dtype),
        )
    else:
        light = DiskLight(
            center=jnp.array([0.1, -0.05, 1.0], dtype), normal=jnp.array([0.0, 0.0, -1.0], dtype),
            radius=jnp.asarray(0.25, dtype), radiance=jnp.asarray(100.0, dtype),
        )
    return Scene(light, receiver)


def grid_points(n: int, dtype, receiver):
    centres = (jnp.arange(n, dtype=dtype) + 0.5) * (3.0 / n) - 1.5
    s, t = jnp.meshgrid(centres, centres)
    return receiver_points(receiver, s, t)


def timed(fn, scene, points, repeats: int) -> tuple[float, list]:
    """(compile seconds, warm seconds of each of ``repeats`` runs) of a jitted fn(scene, points)."""
    t0 = time.perf_counter()
    compiled = fn.lower(scene, points).compile()
    compile_s = time.perf_counter() - t0
    compiled(scene, points).block_until_ready()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        compiled(scene, points).block_until_ready()
        times.append(time.perf_counter() - t0)
    return compile_s, times


def measure(kind: str, n: int, dtype, repeats: int) -> dict:
    scene = make_scene(kind, dtype)
    points = grid_points(n, dtype, scene.receiver)
    compile_s, times = timed(jax.jit(render.irradiance), scene, points, repeats)
    median = statistics.median(times)
    return {
        "light": kind, "grid": n, "dtype": jnp.dtype(dtype).name, "points": n * n,
        "compile_s": compile_s, "median_s": median, "min_s": min(times),
        "points_per_s": n * n / median,
    }


def disk_shadow_rows(repeats: int, reference_points: int) -> tuple[list, dict]:
    """The disk light with one blocker: exact against the 32-gon, throughput; accuracy."""
    import numpy as np

    from render import examples

    rows = []
    for dtype in (jnp.float32, jnp.float64):
        scene = jax.tree_util.tree_map(lambda a: a.astype(dtype), examples.disk_light_blocker())
        centres = (jnp.arange(512, dtype=dtype) + 0.5) * (2.0 / 512) - 1.0
        s, t = jnp.meshgrid(centres, centres)
        points = jnp.stack([s.ravel(), t.ravel(), jnp.zeros_like(s.ravel())], axis=-1)
        for label, sides in (("exact", None), ("32-gon", 32)):
            compile_s, times = timed(jax.jit(functools.partial(render.irradiance, disk_shadow_sides=sides)), scene,
                                     points, repeats)
            median = statistics.median(times)
            rows.append({"case": f"disk + blocker, {label}", "dtype": jnp.dtype(dtype).name, "points": 512 * 512,
                         "compile_s": compile_s, "median_s": median, "points_per_s": 512 * 512 / median})
    # Accuracy of the exact shadow (float64) against the polar quadrature.
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.render.reference
    from render.shadow import occluder_corners
    from tests.render.reference import disk_blocked_polar

    scene = examples.disk_light_blocker()
    rng = np.random.default_rng(0)
    candidates = jnp.asarray(np.c_[rng.uniform(-1.0, 1.0, (20000, 2)), np.zeros(20000)])
    fn = jax.jit(render.irradiance)
    e = np.asarray(fn(scene, candidates))
    free = np.asarray(fn(dataclasses.replace(scene, occluders=()), candidates))
    inside = np.flatnonzero((e > 0) & (e < free * (1 - 1e-9)))
    chosen = rng.choice(inside, min(reference_points, inside.size), replace=False)
    light = scene.light
    corners = [np.asarray(occluder_corners(o)) for o in scene.occluders]
    blocked = np.array([float(light.radiance) * disk_blocked_polar(light.center, light.normal, float(light.radius),
                                                                   corners, np.asarray(candidates[i]), [0.0, 0.0, 1.0])
                        for i in chosen])
    error = np.abs((free[chosen] - e[chosen]) - blocked) / e[chosen]
    approx = np.asarray(jax.jit(functools.partial(render.irradiance, disk_shadow_sides=32))(scene, candidates[chosen]))
    accuracy = {"points": int(chosen.size), "max_relative_error_exact": float(np.max(error)),
                "median_relative_error_exact": float(np.median(error)),
                "max_relative_error_32gon": float(np.max(np.abs(approx - e[chosen]) / e[chosen])),
                "min_e_over_free": float(np.min(e[chosen] / free[chosen]))}
    return rows, accuracy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7, help="warm runs per case (median reported)")
    parser.add_argument("--grids", type=int, nargs="+", default=[256, 1024], help="grid side lengths")
    parser.add_argument("--reference-points", type=int, default=200,
                        help="penumbra points of the disk-shadow accuracy check")
    parser.add_argument("--out", default="bench/results/irradiance_throughput.json", help="JSON output path")
    args = parser.parse_args()

    rows = [
        measure(kind, n, dtype, args.repeats)
        for kind in ("rect", "rect-far", "disk")
        for dtype in (jnp.float32, jnp.float64)
        for n in args.grids
    ]
    print(f"{'light':8} {'dtype':8} {'grid':>6} {'compile [s]':>12} {'median [ms]':>12} {'Mpoints/s':>10}")
    for r in rows:
        print(f"{r['light']:8} {r['dtype']:8} {r['grid']:>6} {r['compile_s']:12.3f} "
              f"{1e3 * r['median_s']:12.2f} {r['points_per_s'] / 1e6:10.2f}")
    disk_rows, accuracy = disk_shadow_rows(args.repeats, args.reference_points)
    print(f"\n{'case':26} {'dtype':8} {'compile [s]':>12} {'median [ms]':>12} {'Mpoints/s':>10}   (512^2 grid)")
    for r in disk_rows:
        print(f"{r['case']:26} {r['dtype']:8} {r['compile_s']:12.3f} {1e3 * r['median_s']:12.2f} "
              f"{r['points_per_s'] / 1e6:10.3f}")
    print(f"exact disk shadow against the polar quadrature on {accuracy['points']} penumbra points "
          f"(E / E_free down to {accuracy['min_e_over_free']:.3f}): largest |error| / E "
          f"{accuracy['max_relative_error_exact']:.1e} (median {accuracy['median_relative_error_exact']:.1e}); "
          f"32-gon: {accuracy['max_relative_error_32gon']:.1e}   (goal: exact to 1e-12, >= 1 M points/s)")
    meta = {
        "machine": platform.platform(), "processor": platform.processor(), "cpus": os.cpu_count(),
        "jax": jax.__version__, "backend": jax.default_backend(), "repeats": args.repeats,
    }
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"meta": meta, "results": rows, "disk_shadow": disk_rows, "disk_shadow_accuracy": accuracy}, f,
                  indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
