"""Benchmark: float32 against float64 on random hard scenes, values and gradients, per regime.

Rect lights with sides from 1e-5 m to 100 m (log-uniform, each side on its own), heights
from 1e-4 m to 1000 m, tilts up to 89.9 degrees, every second scene with a quad occluder
between the light and the receiver; 64 receiver points per scene, drawn in one of five ways
(near the light's foot, around it, up to 300 light sizes away, under the light's corners a
hair off, on the extensions of its edges up to 1000 edge lengths away). For each scene the
irradiance and its Jacobian with respect to the light's size and centre and the occluder's
centre (forward mode, as the fits take it) are evaluated in float32 and, on the same
float32-rounded inputs, in float64. Prints
the count of non-finite float32 values and gradient entries, and per regime (sliver light,
light near the receiver, grazing tilt, far field, occluded) the median and 99th percentile
of the float32 errors: values relative to the unoccluded E at the point and relative to the
scene's peak unoccluded E (what a fit of the whole image sees), gradients relative to the
largest float64 entry of their column in the scene. Writes JSON.

    python bench/float32_sweep.py [--scenes 300] [--seed 0] [--out bench/results/float32_sweep.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # a script at the edge: float64 must be available

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import render  # noqa: E402
from tests.render.random_scenes import irradiance_and_jacobian, random_case  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="bench/results/float32_sweep.json")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    run = jax.jit(irradiance_and_jacobian)
    free_run = jax.jit(lambda scene, points: render.irradiance(dataclasses.replace(scene, occluders=()), points))
    stats: dict[str, dict[str, list]] = {}
    nonfinite_values = nonfinite_gradients = entries = 0
    start = time.perf_counter()
    for k in range(args.scenes):
        scene, points, regimes = random_case(rng, occluded=bool(k % 2))
        # The float64 reference sees the float32-rounded scene and points: the error is the renderer's own.
        scene32 = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32), scene)
        points32 = jnp.asarray(points, jnp.float32)
        scene = jax.tree_util.tree_map(lambda a: a.astype(jnp.float64), scene32)
        points64 = points32.astype(jnp.float64)
        e64, g64 = run(scene, points64)
        e32, g32 = run(scene32, points32)
        free = np.asarray(free_run(scene, points64))
        g64 = np.concatenate([np.asarray(g).reshape(64, -1) for g in g64], axis=1)
        g32 = np.concatenate([np.asarray(g, np.float64).reshape(64, -1) for g in g32], axis=1)
        if not scene.occluders:
            g64, g32 = g64[:, :5], g32[:, :5]
        nonfinite_values += int(np.sum(~np.isfinite(np.asarray(e32))))
        nonfinite_gradients += int(np.sum(~np.isfinite(g32)))
        entries += g32.size
        lit = free > 0
        difference = np.abs(np.asarray(e32, np.float64) - np.asarray(e64))
        value_error = difference[lit] / free[lit]
        peak_error = difference[lit] / np.max(free)
        column_scale = np.max(np.abs(g64), axis=0)
        used = column_scale > 0
        gradient_error = (np.abs(g32 - g64)[:, used] / column_scale[used]).ravel()
        for regime in regimes or ["ordinary"]:
            entry = stats.setdefault(regime, {"scenes": 0, "value": [], "peak": [], "gradient": []})
            entry["scenes"] += 1
            entry["value"].extend(value_error[np.isfinite(value_error)].tolist())
            entry["peak"].extend(peak_error[np.isfinite(peak_error)].tolist())
            entry["gradient"].extend(gradient_error[np.isfinite(gradient_error)].tolist())
    seconds = time.perf_counter() - start
    table = {}
    print(f"{args.scenes} scenes x 64 points in {seconds:.0f} s; float32 non-finite: {nonfinite_values} values, "
          f"{nonfinite_gradients} of {entries} gradient entries")
    print(f"{'regime':52} {'scenes':>6} {'value med':>10} {'value p99':>10} {'/peak p99':>10} {'/peak max':>10} "
          f"{'grad med':>10} {'grad p99':>10}")
    for regime, entry in sorted(stats.items()):
        row = {"scenes": entry["scenes"]}
        for key in ("value", "peak", "gradient"):
            data = np.asarray(entry[key]) if entry[key] else np.zeros(1)
            row[f"{key}_median"], row[f"{key}_p99"] = float(np.median(data)), float(np.percentile(data, 99))
            row[f"{key}_max"] = float(np.max(data))
        table[regime] = row
        print(f"{regime:52} {row['scenes']:6d} {row['value_median']:10.1e} {row['value_p99']:10.1e} "
              f"{row['peak_p99']:10.1e} {row['peak_max']:10.1e} {row['gradient_median']:10.1e} {row['gradient_p99']:10.1e}")
    meta = {"machine": platform.platform(), "processor": platform.processor(), "cpus": os.cpu_count(),
            "jax": jax.__version__, "backend": jax.default_backend(), "scenes": args.scenes, "seed": args.seed,
            "seconds": seconds}
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"meta": meta, "nonfinite_values": nonfinite_values, "nonfinite_gradient_entries": nonfinite_gradients,
                   "gradient_entries": entries, "regimes": table}, f, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
