"""Benchmark: the accuracy each lens-calibration setup gives (fit.lens_calibration.calibrate_lens).

Synthetic truth from ``cv2.projectPoints``: a 5 x 4 board of 0.04 m markers (80 corners, 0.06 m
pitch) at 0.34 m from a 640 x 480 camera, f = 500 px, principal point at the image centre,
k1 = -0.12, k2 = 0.03, in up to 10 poses tilted 20 to 35 deg (the tests' poses), Gaussian corner
noise 0.02 px (fit.markers' line refinement) or 0.1 px. For each number of views x noise x model,
over --seeds seeds: the rms error of f, k1, k2 against the truth, the median stated standard
error, the median reprojection rms and the time of one calibration. The rule-refused setups
(radial3 from fewer than 3 views) are listed as refused. Then the single fixed view (a tripod that
never moves, one board pose): the same against the board's tilt, and, calling OpenCV directly past
the rule, what radial3 would give from one view. Prints the machine and the tables, writes JSON.

    python bench/lens_calibration.py [--seeds 50] [--out bench/results/lens_calibration.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "fit"))

import cv2  # noqa: E402

from fit import lens_calibration as lc  # noqa: E402
from test_lens_calibration import FOCAL, K1, K2, NX, NY, POSES_DEG, make_views  # noqa: E402  (the tests' board and poses)

VIEW_COUNTS = (1, 3, 6, 10)
NOISES_PX = (0.02, 0.1)
TILTS_DEG = (5, 10, 20, 30, 45)


def summary(results, seconds):
    f = np.array([r.focal_px[1] for r in results])
    k = np.array([r.coefficients for r in results])
    errors = np.array([[r.focal_standard_error_px[1], *r.coefficient_standard_errors] for r in results])
    return {"f_rms_error_px": float(np.sqrt(np.mean((f - FOCAL) ** 2))),
            "k1_rms_error": float(np.sqrt(np.mean((k[:, 0] - K1) ** 2))),
            "k2_rms_error": float(np.sqrt(np.mean((k[:, 1] - K2) ** 2))),
            "f_stated_px": float(np.median(errors[:, 0])), "k1_stated": float(np.median(errors[:, 1])),
            "k2_stated": float(np.median(errors[:, 2])),
            "k3_rms_error": float(np.sqrt(np.mean(k[:, 4] ** 2))), "k3_stated": float(np.median(errors[:, 5])),
            "reprojection_rms_px": float(np.median([r.rms_px for r in results])),
            "ms_per_calibration": 1e3 * seconds / len(results)}


def run(views_of_seed, model, seeds):
    results, start = [], time.perf_counter()
    for seed in range(seeds):
        results.append(lc.calibrate_lens(views_of_seed(seed), (NX, NY), model=model, max_rms_px=math.inf))
    return summary(results, time.perf_counter() - start)


def single_view_radial3(tilt_deg, noise_px, seeds):
    """k1, k2, k3 scatter of radial3 from one view, by OpenCV directly (calibrate_lens refuses it)."""
    flags, _ = lc.model_flags("radial3")
    values = []
    for seed in range(seeds):
        st, px, _ = make_views(1, noise_px, seed, poses=((tilt_deg, 0, 0),))[0]
        camera = np.array([[FOCAL, 0.0, (NX - 1) / 2], [0.0, FOCAL, (NY - 1) / 2], [0.0, 0.0, 1.0]])
        out = cv2.calibrateCameraExtended([np.column_stack([st, np.zeros(len(st))]).astype(np.float32)],
                                          [px.astype(np.float32)], (NX, NY), camera, np.zeros(5), flags=flags,
                                          criteria=(3, lc.MAX_ITERATIONS, lc.CRITERIA_EPS))
        values.append([out[1][1, 1], *np.ravel(out[2])[[0, 1, 4]]])
    values = np.array(values)
    truth = np.array([FOCAL, K1, K2, 0.0])
    return dict(zip(("f_rms_error_px", "k1_rms_error", "k2_rms_error", "k3_rms_error"),
                    np.sqrt(np.mean((values - truth) ** 2, axis=0)).tolist()))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=50)
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "lens_calibration.json"))
    args = parser.parse_args()
    machine = f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.processor() or platform.platform()}"
    print(f"machine: {machine}; OpenCV {cv2.__version__}; {args.seeds} seeds")
    rows = []
    print(f"{'views':>5} {'noise px':>8} {'model':>18} | {'f rms px':>8} {'stated':>7} | {'k1 rms':>7} {'stated':>7} | "
          f"{'k2 rms':>7} {'stated':>7} | {'reproj px':>9} {'ms':>6}")
    for views in VIEW_COUNTS:
        for noise in NOISES_PX:
            for model in lc.MODELS:
                row = {"views": views, "noise_px": noise, "model": model}
                try:
                    row.update(run(lambda seed: make_views(views, noise, seed), model, args.seeds))
                except lc.LensCalibrationError as error:
                    row["refused"] = str(error)
                    print(f"{views:>5} {noise:>8} {model:>18} | refused: {str(error)[:60]}")
                    rows.append(row)
                    continue
                rows.append(row)
                print(f"{views:>5} {noise:>8} {model:>18} | {row['f_rms_error_px']:>8.3f} {row['f_stated_px']:>7.3f} | "
                      f"{row['k1_rms_error']:>7.4f} {row['k1_stated']:>7.4f} | {row['k2_rms_error']:>7.4f} "
                      f"{row['k2_stated']:>7.4f} | {row['reprojection_rms_px']:>9.3f} {row['ms_per_calibration']:>6.1f}")
    print("\none fixed view (tripod): radial2 and radial2_tangential against the board's tilt about x")
    single = []
    for model in ("radial2", "radial2_tangential"):
        for noise in NOISES_PX:
            for tilt in TILTS_DEG:
                row = {"model": model, "noise_px": noise, "tilt_deg": tilt}
                row.update(run(lambda seed: make_views(1, noise, seed, poses=((tilt, 0, 0),)), model, args.seeds))
                single.append(row)
                print(f"{model:>18} noise {noise:>4} px tilt {tilt:>2} deg | f {row['f_rms_error_px']:>7.3f} px "
                      f"(stated {row['f_stated_px']:.3f}) | k1 {row['k1_rms_error']:.4f} ({row['k1_stated']:.4f}) | "
                      f"k2 {row['k2_rms_error']:.4f} ({row['k2_stated']:.4f})")
        try:
            lc.calibrate_lens(make_views(1, 0.02, 0, poses=((0, 0, 10),)), (NX, NY), model=model)
            facing = "calibrated"
        except lc.LensCalibrationError as error:
            facing = str(error)
        single.append({"model": model, "tilt_deg": 0, "refused": facing})
        print(f"{model:>18} facing the camera (tilt 0): {facing}")
    radial3 = []
    for noise in NOISES_PX:
        row = {"noise_px": noise, "tilt_deg": 30, **single_view_radial3(30, noise, args.seeds)}
        radial3.append(row)
        print(f"radial3 from one view (OpenCV directly), tilt 30 deg, noise {noise} px: "
              f"f {row['f_rms_error_px']:.3f} px, k1 {row['k1_rms_error']:.4f}, k2 {row['k2_rms_error']:.4f}, "
              f"k3 {row['k3_rms_error']:.4f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "opencv": cv2.__version__, "seeds": args.seeds,
                               "camera": {"nx": NX, "ny": NY, "focal_px": FOCAL, "k1": K1, "k2": K2},
                               "poses_deg": [list(p) for p in POSES_DEG], "rows": rows, "single_view": single,
                               "single_view_radial3": radial3}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
