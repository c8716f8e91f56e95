"""Benchmark: a rectangle light's irradiance and its derivatives in the light's size, warm.

The value and both size derivatives (vmap of jvp, as a fit computes them) on a grid of receiver
points of the penumbra scenes, through ``render.irradiance`` (the boundary integral of
render/boundary_derivative.py) and through the clipping kernel's own derivative (the earlier
path), side by side in one process; also the value alone. Prints the machine and a table, writes
JSON; the largest difference of the two Jacobians relative to their scale is printed beside.

    python bench/size_jacobian.py [--grid 256] [--repeats 5] [--scenes rotated overlapping tilted-box]
                                  [--out bench/results/size_jacobian.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # a script at the edge: float64 must be available
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import render  # noqa: E402
from render import examples, shadow  # noqa: E402
from render.scene import rectangle_corners  # noqa: E402
from bench.speed_vs_error import warm_median  # noqa: E402


def clipping_kernel(scene, points):
    light = scene.light
    offsets = rectangle_corners(jnp.zeros_like(light.center), light.normal, light.u_axis, light.size)
    return shadow.occluded_polygon_irradiance(light.center, offsets, light.radiance, points, scene.receiver.normal,
                                              tuple(scene.occluders))


def with_size(scene, size):
    return dataclasses.replace(scene, light=dataclasses.replace(scene.light, size=size))


def jacobian(function):
    def run(scene, points):
        size = scene.light.size
        return jax.vmap(lambda d: jax.jvp(lambda s: function(with_size(scene, s), points), (size,), (d,)),
                        out_axes=(None, 0))(jnp.eye(2, dtype=size.dtype))
    return jax.jit(run)


def timed(fn, args, repeats):
    """(output, compile-and-first-run seconds, median warm seconds)."""
    first, warm = warm_median(fn, args, repeats)
    return fn(*args), first, warm


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grid", type=int, default=256, help="points per side of the receiver grid")
    parser.add_argument("--repeats", type=int, default=5, help="warm runs (the median is reported)")
    parser.add_argument("--scenes", nargs="+", default=["rotated", "overlapping", "tilted-box"],
                        choices=sorted(examples.PENUMBRA_SCENES))
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "size_jacobian.json"))
    args = parser.parse_args()
    s = np.linspace(-0.9, 0.9, args.grid) + 1e-4  # off the scenes' symmetry lines
    x, y = np.meshgrid(s, s)
    points = jnp.asarray(np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=-1))
    count = points.shape[0]
    machine = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
               "cpus": os.cpu_count(), "jax": jax.__version__, "backend": jax.default_backend()}
    rows = []
    for name in args.scenes:
        scene = examples.PENUMBRA_SCENES[name]()
        _, value_first, value_warm = timed(jax.jit(render.irradiance), (scene, points), args.repeats)
        (v_new, d_new), new_first, new_warm = timed(jacobian(render.irradiance), (scene, points), args.repeats)
        (v_old, d_old), old_first, old_warm = timed(jacobian(clipping_kernel), (scene, points), args.repeats)
        difference = float(jnp.max(jnp.abs(d_new - d_old)) / jnp.max(jnp.abs(d_old)))
        rows.append({"scene": name, "points": count, "value_warm_s": value_warm, "value_compile_s": value_first,
                     "boundary_warm_s": new_warm, "boundary_first_s": new_first,
                     "clipping_warm_s": old_warm, "clipping_first_s": old_first,
                     "jacobian_difference": difference})
    print(f"machine: {machine['processor']}, {machine['cpus']} CPUs, {machine['platform']}, jax {machine['jax']} "
          f"({machine['backend']}), float64, {count} points, warm medians of {args.repeats}")
    print(f"{'scene':<12} {'value s':>8} {'value+dE/dsize s':>17} {'via clipping s':>15} {'ratio':>6} "
          f"{'first s (new/old)':>18} {'max diff':>9}")
    for r in rows:
        print(f"{r['scene']:<12} {r['value_warm_s']:>8.3f} {r['boundary_warm_s']:>17.3f} {r['clipping_warm_s']:>15.3f} "
              f"{r['clipping_warm_s'] / r['boundary_warm_s']:>6.1f} "
              f"{r['boundary_first_s']:>8.1f} / {r['clipping_first_s']:<7.1f} {r['jacobian_difference']:>9.1e}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "grid": args.grid, "repeats": args.repeats, "rows": rows},
                              indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
