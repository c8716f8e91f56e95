"""Benchmark: speed against error of the exact and the Monte Carlo estimators.

On penumbra scenes (render.examples: a blocker rotated about the vertical,
two overlapping blockers at different heights, ...), for each Monte Carlo
estimator and N = 4 .. 65536 samples per point: the warm time per receiver
point and the relative RMS error against the exact estimator, over receiver
points drawn from the penumbra (0.05 E_free < E < 0.98 E_free). The exact
estimator is timed on a 512^2 receiver grid over [-1, 1]^2 m (float64,
warm), next to the unoccluded closed form and to the same scene with extra
occluders that cannot shadow any point (the saving of modelling only what
the scene needs). Prints the tables, the time each estimator needs to reach
relative RMS errors of 1e-2, 1e-3 and 1e-4 (interpolated in log-log;
marked '~' where extrapolated along the last four points' slope), writes
JSON and a log-log PNG (error against time per point).

    python bench/speed_vs_error.py [--scenes rotated overlapping] [--repeats 3]
        [--max-samples 65536] [--out bench/results/speed_vs_error.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)  # a script at the edge: float64 must be available

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import render  # noqa: E402
from render import examples, polygon, shadow  # noqa: E402
from render.montecarlo import irradiance_mc  # noqa: E402
from render.scene import QuadOccluder, box_from_corners  # noqa: E402

METHODS = ("uniform", "stratified", "sobol", "solid-angle")
TARGETS = (1e-2, 1e-3, 1e-4)
GRID = 512


def warm_median(fn, args, repeats):
    """(compile-and-first-run seconds, median warm seconds)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times)


def grid_points(n):
    centres = (np.arange(n) + 0.5) * (2.0 / n) - 1.0
    x, y = np.meshgrid(centres, centres)
    return jnp.asarray(np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=-1))


def penumbra_points(scene, count, seed=0):
    rng = np.random.default_rng(seed)
    candidates = jnp.asarray(np.c_[rng.uniform(-1.0, 1.0, (20000, 2)), np.zeros(20000)])
    exact = jax.jit(render.irradiance)
    e = np.asarray(exact(scene, candidates))
    free = np.asarray(exact(dataclasses.replace(scene, occluders=()), candidates))
    inside = np.flatnonzero((e > 0.05 * free) & (e < 0.98 * free))
    chosen = rng.choice(inside, min(count, inside.size), replace=False)
    return candidates[chosen], e[chosen]


def unreachable_occluders():
    """Occluders that cannot shadow any receiver point: behind the light, far aside."""
    z = jnp.array([0.0, 0.0, 1.0])
    behind = QuadOccluder(center=jnp.array([0.0, 0.0, 1.6]), normal=z, u_axis=jnp.array([1.0, 0.0, 0.0]),
                          size=jnp.array([1.0, 1.0]))
    aside = box_from_corners(jnp.array([4.0, 4.0, 0.1]), jnp.array([4.5, 4.4, 0.5]))
    return (behind, aside)


def exact_timings(scene, repeats):
    points = grid_points(GRID)
    fn = jax.jit(render.irradiance)
    rows = {}
    for label, variant in (("unoccluded closed form", dataclasses.replace(scene, occluders=())),
                           ("exact", scene),
                           ("exact + 2 unreachable occluders",
                            dataclasses.replace(scene, occluders=scene.occluders + unreachable_occluders()))):
        first, warm = warm_median(fn, (variant, points), repeats)
        rows[label] = {"first_call_s": first, "warm_s": warm, "points": GRID * GRID,
                       "points_per_s": GRID * GRID / warm}
    # The saving of culling: every point and occluder through the clipping kernel.
    light = scene.light
    offsets = render.rectangle_corners(jnp.zeros(3), light.normal, light.u_axis, light.size)

    def unculled(scene, points):
        light = scene.light
        return shadow.occluded_polygon_irradiance(light.center, offsets, light.radiance, points,
                                                  scene.receiver.normal, scene.occluders, cull=False)

    first, warm = warm_median(jax.jit(unculled), (scene, points), repeats)
    rows["exact without culling"] = {"first_call_s": first, "warm_s": warm, "points": GRID * GRID,
                                     "points_per_s": GRID * GRID / warm}

    # The fused kernel's saving: every needed point through the careful kernel.
    def careful_only(scene, points):
        light = scene.light
        free = polygon.polygon_irradiance(light.center, offsets, light.radiance, points, scene.receiver.normal)
        return shadow.subtract_shadows(free, light.center, offsets, offsets, light.radiance, points,
                                       scene.receiver.normal, scene.occluders, lean_chunk=0)

    first, warm = warm_median(jax.jit(careful_only), (scene, points), repeats)
    rows["exact, careful kernel only"] = {"first_call_s": first, "warm_s": warm, "points": GRID * GRID,
                                          "points_per_s": GRID * GRID / warm}
    rows["fused_vs_careful_max_abs_difference_over_max"] = float(
        np.max(np.abs(np.asarray(jax.jit(careful_only)(scene, points)) - np.asarray(fn(scene, points))))
        / np.max(np.abs(np.asarray(fn(scene, points)))))
    same = np.array_equal(np.asarray(fn(scene, points)),
                          np.asarray(fn(dataclasses.replace(scene, occluders=scene.occluders + unreachable_occluders()),
                                        points)))
    e32 = np.asarray(fn(jax.tree_util.tree_map(lambda a: a.astype(jnp.float32), scene), points.astype(jnp.float32)))
    e64 = np.asarray(fn(scene, points))
    free = np.asarray(fn(dataclasses.replace(scene, occluders=()), points))
    lit = e64 > 0.05 * free
    rows["float32_vs_float64_relative_rms"] = float(np.sqrt(np.mean(((e32[lit] - e64[lit]) / e64[lit]) ** 2)))
    rows["unreachable_occluders_bitwise_identical"] = bool(same)
    return rows


def mc_curve(scene, method, sizes, repeats, points_budget):
    rows = []
    for n in sizes:
        count = int(np.clip(points_budget // n, 64, 4096))
        points, truth = penumbra_points(scene, count, seed=1)
        key = jax.random.key(7)

        def fn(scene, points, n=n):
            return irradiance_mc(scene, points, method, n, key)

        _, warm = warm_median(fn, (scene, points), repeats)
        e = np.asarray(fn(scene, points))
        error = float(np.sqrt(np.mean(((e - truth) / truth) ** 2)))
        rows.append({"samples": n, "points": int(points.shape[0]), "warm_s": warm,
                     "seconds_per_point": warm / points.shape[0], "relative_rms_error": error})
        print(f"  {method:12s} N={n:6d}  {warm / points.shape[0] * 1e6:10.3f} us/point  rel RMS {error:.3e}",
              flush=True)
    return rows


def time_to_reach(rows, target):
    """Seconds per point to reach a relative RMS error, and whether extrapolated."""
    t = np.log([r["seconds_per_point"] for r in rows])
    e = np.log([r["relative_rms_error"] for r in rows])
    goal = np.log(target)
    for k in range(len(rows) - 1):
        if (e[k] - goal) * (e[k + 1] - goal) <= 0 and e[k] != e[k + 1]:
            w = (goal - e[k]) / (e[k + 1] - e[k])
            return float(np.exp(t[k] + w * (t[k + 1] - t[k]))), False
    slope = np.polyfit(e[-4:], t[-4:], 1)[0] if len(rows) >= 4 else -2.0
    anchor = -1 if goal < e[-1] else 0
    return float(np.exp(t[anchor] + slope * (goal - e[anchor]))), True


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(results["scenes"])
    fig, axes = plt.subplots(1, len(scenes), figsize=(6 * len(scenes), 4.6), squeeze=False)
    for ax, name in zip(axes[0], scenes):
        data = results["scenes"][name]
        for method, rows in data["monte_carlo"].items():
            ax.loglog([r["seconds_per_point"] for r in rows], [r["relative_rms_error"] for r in rows],
                      "o-", label=f"mc-{method}")
        exact = data["exact_grid"]["exact"]
        floor = max(data["exact_grid"]["float32_vs_float64_relative_rms"], 1e-16)
        ax.loglog([1 / exact["points_per_s"]], [1e-15], "k*", markersize=14, label="exact (float64: rounding)")
        ax.axhline(floor, color="grey", lw=0.8, ls=":", label="exact in float32, rel RMS vs float64")
        for target in TARGETS:
            ax.axhline(target, color="lightgrey", lw=0.6)
        ax.set_xlabel("warm time per receiver point [s]")
        ax.set_ylabel("relative RMS error on the penumbra")
        ax.set_title(f"{name} ({results['machine']['cpu_count']}-core CPU, float64)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="+", default=["rotated", "overlapping"],
                        choices=sorted(examples.PENUMBRA_SCENES), help="penumbra scenes (render.examples)")
    parser.add_argument("--repeats", type=int, default=3, help="warm runs per case (median reported)")
    parser.add_argument("--max-samples", type=int, default=65536, help="largest N (powers of 4 from 4)")
    parser.add_argument("--points-budget", type=int, default=2**22,
                        help="samples x points per Monte Carlo case (points clipped to [64, 4096])")
    parser.add_argument("--out", default="bench/results/speed_vs_error.json", help="JSON path (PNG beside it)")
    args = parser.parse_args()

    sizes = [4**k for k in range(1, 20) if 4**k <= args.max_samples]
    results = {
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "cpu_count": os.cpu_count(), "jax": jax.__version__, "backend": jax.default_backend(),
                    "device": str(jax.devices()[0])},
        "repeats": args.repeats, "grid": GRID, "scenes": {},
    }
    for name in args.scenes:
        scene = examples.PENUMBRA_SCENES[name]()
        print(f"scene {name}: exact estimator on {GRID}^2 points", flush=True)
        grid_rows = exact_timings(scene, args.repeats)
        mc = {}
        for method in METHODS:
            mc[method] = mc_curve(scene, method, sizes, args.repeats, args.points_budget)
        reach = {method: {str(t): dict(zip(("seconds_per_point", "extrapolated"), time_to_reach(rows, t)))
                          for t in TARGETS} for method, rows in mc.items()}
        results["scenes"][name] = {"exact_grid": grid_rows, "monte_carlo": mc, "time_to_reach": reach}

    for name, data in results["scenes"].items():
        print(f"\n== {name}: exact estimator, {GRID}^2 grid, float64, warm median of {args.repeats}")
        print(f"{'case':34s} {'first call [s]':>15s} {'warm [ms]':>10s} {'M points/s':>11s}")
        for label in ("unoccluded closed form", "exact", "exact, careful kernel only", "exact without culling",
                      "exact + 2 unreachable occluders"):
            r = data["exact_grid"][label]
            print(f"{label:34s} {r['first_call_s']:15.2f} {r['warm_s'] * 1e3:10.1f} {r['points_per_s'] / 1e6:11.3f}")
        print(f"unreachable occluders leave E bitwise identical: "
              f"{data['exact_grid']['unreachable_occluders_bitwise_identical']}; "
              f"float32 exact vs float64, rel RMS: {data['exact_grid']['float32_vs_float64_relative_rms']:.2e}")
        exact_per_point = 1 / data["exact_grid"]["exact"]["points_per_s"]
        print(f"\n{'estimator':16s}" + "".join(f"{'t(' + format(t, '.0e') + ') [us/pt]':>22s}" for t in TARGETS)
              + f"{'x exact at 1e-3':>18s}")
        print(f"{'exact':16s}" + "".join(f"{exact_per_point * 1e6:22.3f}" for _ in TARGETS) + f"{1.0:18.1f}")
        for method, reach in data["time_to_reach"].items():
            cells = "".join(f"{('~' if reach[str(t)]['extrapolated'] else '') + format(reach[str(t)]['seconds_per_point'] * 1e6, '.3f'):>22s}"
                            for t in TARGETS)
            ratio = reach["0.001"]["seconds_per_point"] / exact_per_point
            print(f"{'mc-' + method:16s}{cells}{ratio:18.1f}")

    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as handle:
        json.dump(results, handle, indent=2)
    png = os.path.splitext(args.out)[0] + ".png"
    plot(results, png)
    print(f"\nwrote {args.out} and {png}")


if __name__ == "__main__":
    main()
