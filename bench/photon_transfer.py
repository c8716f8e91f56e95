"""Benchmark: the photon-transfer estimate's accuracy against frame size and frames (fit.photon_transfer).

Each row: --seeds noise seeds of one pose drawn through the project's sensor model
(render.sensor.simulate_raw: Poisson shot noise, Gaussian read noise, rounding, clipping; gain
1.5 e-/DN, read noise 3 e-, 14 bits, black 512 DN) from a test chart (a black strip, a smooth
gradient, a row of uniform patches, one that clips in the 8 ms frame) with PRNU 1 % and 0.1 %
fixed-offset hot pixels, no valid mask; the chart scales with the frame, so its histogram is the
same at every size. Reported: the mean error of the gain and of the read noise over the seeds
(with its standard error), their scatter, the mean reported standard error, the pulls' mean and
spread, and the time of one estimate (site gains included). Then, with --capture, the same over
seeds of a data_synth capture (128 x 96 px, a reference patch, an occluder's silhouette and soft
shadow, PRNU 1 %, fixed-offset and dark-current hot pixels, 1-2-4-8 ms) loaded with
fit.capture_file.load_capture (the rendering's compilation is not timed). Prints the machine and
the table, writes JSON.

    python bench/photon_transfer.py [--seeds 30] [--capture-seeds 20] [--no-capture]
        [--out bench/results/photon_transfer.json]
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # a script at the edge: the data_synth capture renders in float64

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fit.photon_transfer import estimate_from_capture, estimate_gain  # noqa: E402
from render.sensor import Sensor, simulate_raw  # noqa: E402

GAIN, READ, BLACK, WHITE = 1.5, 3.0, 512.0, 16383.0  # e-/DN, e-, DN, DN
PRNU = 0.01  # [1]
HOT_FRACTION = 0.001  # [1]: fixed-offset hot pixels, offsets U(0.1, 0.5) (white - black) as data_synth
ROWS = (  # (ny, nx, exposures [ms], label)
    (48, 64, (1.0, 2.0, 4.0, 8.0), "1-2-4-8 ms"),
    (96, 128, (4.0, 4.0), "4-4 ms (one repeat)"),
    (96, 128, (2.0, 6.0), "2-6 ms"),
    (96, 128, (1.0, 2.0, 4.0, 8.0), "1-2-4-8 ms"),
    (96, 128, (1.0, 1.0, 2.0, 2.0, 4.0, 4.0, 8.0, 8.0), "1-2-4-8 ms, each twice"),
    (192, 256, (1.0, 2.0, 4.0, 8.0), "1-2-4-8 ms"),
    (384, 512, (1.0, 2.0, 4.0, 8.0), "1-2-4-8 ms"),
)
SENSOR = Sensor(responsivity=jnp.ones(3), gain=jnp.asarray(GAIN), read_noise=jnp.asarray(READ),
                black_level=jnp.asarray(BLACK), white_level=jnp.asarray(WHITE), bit_depth=14)
_draw = jax.jit(simulate_raw)


def chart(ny: int, nx: int) -> np.ndarray:
    """Mean photo-electrons per millisecond [e-/ms], (ny, nx): tests/fit/test_photon_transfer.py's
    chart (128 x 96 px) scaled to the frame."""
    rows, columns = np.mgrid[0:ny, 0:nx]
    y, x = rows * (96.0 / ny), columns * (128.0 / nx)  # in the 128 x 96 chart's pixels
    rate = 150.0 + 1800.0 * (x / 128.0) ** 2
    for k, level in enumerate((25.0, 300.0, 700.0, 1300.0, 4000.0)):
        rate = np.where((y >= 60) & (y < 88) & (x >= 10 + 23 * k) & (x < 30 + 23 * k), level, rate)
    return np.where(x < 6, 0.0, rate)


def frames(seed: int, ny: int, nx: int, exposures_ms):
    rng = np.random.default_rng([seed, 7])
    rate = chart(ny, nx) * np.maximum(1.0 + PRNU * rng.standard_normal((ny, nx)), 0.0)
    hot = rng.choice(ny * nx, int(round(HOT_FRACTION * ny * nx)), replace=False)
    offset = np.round(rng.uniform(0.1, 0.5, hot.size) * (WHITE - BLACK))
    raws = []
    for k, t in enumerate(exposures_ms):
        raw = np.array(_draw(jax.random.fold_in(jax.random.PRNGKey(seed), k), SENSOR, jnp.asarray(rate * t)))
        raw.reshape(-1)[hot] = np.minimum(raw.reshape(-1)[hot] + offset, WHITE)
        raws.append(raw)
    raw = np.stack(raws)
    return raw - BLACK, np.asarray(exposures_ms) * 1e-3, np.zeros(len(exposures_ms), int), raw >= WHITE - 2.0


def summarise(results, seconds) -> dict:
    gain = np.array([r.gain_e_per_dn for r in results])
    gain_se = np.array([r.gain_stderr_e_per_dn for r in results])
    read = np.array([r.read_noise_e for r in results])
    read_se = np.array([r.read_noise_stderr_e for r in results])
    n = len(results)
    return {
        "seeds": n,
        "gain_error_mean": float(gain.mean() / GAIN - 1.0), "gain_error_mean_se": float(gain.std(ddof=1) / GAIN / np.sqrt(n)),
        "gain_scatter": float(gain.std(ddof=1) / GAIN), "gain_stderr_mean": float(gain_se.mean() / GAIN),
        "gain_largest_error": float(np.abs(gain / GAIN - 1.0).max()),
        "gain_pull_mean": float(((gain - GAIN) / gain_se).mean()), "gain_pull_sd": float(((gain - GAIN) / gain_se).std(ddof=1)),
        "read_error_mean": float(read.mean() / READ - 1.0), "read_error_mean_se": float(read.std(ddof=1) / READ / np.sqrt(n)),
        "read_scatter": float(read.std(ddof=1) / READ), "read_stderr_mean": float(read_se.mean() / READ),
        "read_pull_mean": float(((read - READ) / read_se).mean()), "read_pull_sd": float(((read - READ) / read_se).std(ddof=1)),
        "seconds_per_estimate": float(np.median(seconds)),
    }


def capture_rows(seeds: int) -> dict:
    from fit.capture_file import load_capture
    from tests.fit.test_photon_transfer import CAPTURE_OCCLUDER
    from tests.fit.synthetic import PLAN, SCENE, write

    nx, ny = 128, 96
    scene = copy.deepcopy(SCENE)
    scene["occluders"] = [CAPTURE_OCCLUDER]
    plan = copy.deepcopy(PLAN)
    pitch = 4.8e-6 * 96 / nx
    plan["camera"].update(sensor_size_m=[nx * pitch, ny * pitch], resolution=[nx, ny])
    plan["exposures_s"] = [0.001, 0.002, 0.004, 0.008]
    plan["sensor"] = {"prnu_rms": PRNU, "f_number": 3.0, "gain_e_per_dn": GAIN, "read_noise_e": READ}
    plan["hot_pixel_fraction"] = 0.002
    plan["dark_current_hot_pixel_fraction"] = 0.003
    plan["dark_current_hot_pixel_rate_e_per_s"] = [2e5, 2e6]
    plan["rendering"] = {"path": "supersampled", "smooth_samples": 2, "edge_samples": 16}
    results, seconds = [], []
    with tempfile.TemporaryDirectory() as root:
        for seed in range(seeds):
            capture = load_capture(write(Path(root) / f"seed{seed}", seed=seed, scene=scene, plan=plan))
            start = time.perf_counter()
            results.append(estimate_from_capture(capture))
            seconds.append(time.perf_counter() - start)
    return {"label": "data_synth capture, 1-2-4-8 ms", "ny": ny, "nx": nx, "frames": 4, **summarise(results, seconds)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=30)
    parser.add_argument("--capture-seeds", type=int, default=20)
    parser.add_argument("--no-capture", action="store_true")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "photon_transfer.json"))
    args = parser.parse_args(argv)
    machine = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
               "cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__}
    print(f"machine: {machine['processor']}, {machine['cpus']} CPUs, {machine['platform']}, python "
          f"{machine['python']}, numpy {machine['numpy']}")
    rows = []
    for ny, nx, exposures, label in ROWS:
        results, seconds = [], []
        for seed in range(args.seeds):
            data = frames(seed, ny, nx, exposures)
            start = time.perf_counter()
            results.append(estimate_gain(*data, cfa_pattern="RGGB"))
            seconds.append(time.perf_counter() - start)
        rows.append({"label": label, "ny": ny, "nx": nx, "frames": len(exposures), **summarise(results, seconds)})
        print_row(rows[-1])
    if not args.no_capture:
        rows.append(capture_rows(args.capture_seeds))
        print_row(rows[-1])
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "gain_e_per_dn": GAIN, "read_noise_e": READ, "prnu_rms": PRNU,
                               "rows": rows}, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


def print_row(row: dict) -> None:
    print(f"{row['nx']:4d} x {row['ny']:3d} px, {row['label']:<30s} ({row['seeds']} seeds): "
          f"gain {100 * row['gain_error_mean']:+.2f} +- {100 * row['gain_error_mean_se']:.2f} %, scatter "
          f"{100 * row['gain_scatter']:.2f} %, stated {100 * row['gain_stderr_mean']:.2f} %, largest "
          f"{100 * row['gain_largest_error']:.2f} %, pulls {row['gain_pull_mean']:+.2f} / {row['gain_pull_sd']:.2f}; "
          f"read noise {100 * row['read_error_mean']:+.2f} +- {100 * row['read_error_mean_se']:.2f} %, scatter "
          f"{100 * row['read_scatter']:.2f} %, stated {100 * row['read_stderr_mean']:.2f} %, pulls "
          f"{row['read_pull_mean']:+.2f} / {row['read_pull_sd']:.2f}; {row['seconds_per_estimate']:.2f} s",
          flush=True)


if __name__ == "__main__":
    sys.exit(main())
