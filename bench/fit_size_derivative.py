"""Benchmark: the 320 x 240 capture's fit with the light's size derivative by the boundary
integral (render/boundary_derivative.py) and by the clipping kernel's own derivative, alternating
in one process (--rounds times each), so that both see the same machine.

Switching clears JAX's caches and the fit's compiled programs, so each round's first fit
compiles again. Prints the machine, a table (first fit, median warm fit) and the largest
difference of the two optima in standard errors; writes JSON.

    python bench/fit_size_derivative.py [--rounds 2] [--repeats 2] [--out bench/results/fit_size_derivative.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=2, help="rounds of each derivative, alternating")
    parser.add_argument("--repeats", type=int, default=2, help="warm fits per round (the median is reported)")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "fit_size_derivative.json"))
    args = parser.parse_args()

    import jax

    jax.config.update("jax_enable_x64", True)  # a script at the edge: float64 must be available
    import numpy as np

    import fit
    from fit import evaluate
    from render import boundary_derivative
    from bench.fit_speed import small_capture

    boundary_rule = boundary_derivative._is_zero
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        capture = fit.load_capture(str(small_capture(Path(tmp))))
        for _ in range(args.rounds):
            for mode in ("boundary integral", "clipping kernel"):
                # the clipping kernel's derivative: the custom jvp's fallback, taken when the rule sees
                # tangents beyond the size
                boundary_derivative._is_zero = boundary_rule if mode == "boundary integral" else (lambda tree: False)
                evaluate._PROGRAMS.clear()
                jax.clear_caches()
                start = time.perf_counter()
                fit.fit_capture(capture)
                first = time.perf_counter() - start
                warm = []
                for _ in range(args.repeats):
                    start = time.perf_counter()
                    result = fit.fit_capture(capture)
                    warm.append(time.perf_counter() - start)
                rows.append({"derivative": mode, "first_s": first, "warm_s": statistics.median(warm),
                             "theta": np.asarray(result.theta).tolist(),
                             "standard_errors": np.sqrt(np.diag(result.covariance_theta)).tolist()})
                print(f"[fit_size_derivative] {mode}: first {first:.1f} s, warm {statistics.median(warm):.2f} s",
                      file=sys.stderr, flush=True)
    boundary_derivative._is_zero = boundary_rule
    thetas = {r["derivative"]: np.asarray(r["theta"]) for r in rows}
    sigma = np.asarray(rows[0]["standard_errors"])
    difference = float(np.max(np.abs(thetas["boundary integral"] - thetas["clipping kernel"]) / sigma))
    machine = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
               "cpus": os.cpu_count(), "jax": jax.__version__, "backend": jax.default_backend()}
    print(f"machine: {machine['processor']}, {machine['cpus']} CPUs, {machine['platform']}, jax {machine['jax']} "
          f"({machine['backend']}), float64; 320 x 240 px, 3 frames, a blocker; radiance, size, albedo free")
    print(f"{'derivative':<18} {'first s':>8} {'warm s':>8}")
    for r in rows:
        print(f"{r['derivative']:<18} {r['first_s']:>8.1f} {r['warm_s']:>8.2f}")
    print(f"largest difference of the optima: {difference:.1e} standard errors")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "rows": rows, "optimum_difference_sigma": difference}, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
