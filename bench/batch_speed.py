"""Benchmark: 12 captures of one structure fitted by ``shadowfit batch`` on 2 workers against 12
sequential ``shadowfit fit`` runs, in one run of this script.

The captures: 12 noise seeds of one rect-light scene (radiance, size and albedo free), 64 x 48 px,
two exposures, rendered on data_synth's centre path (tests/batch/captures.py's plan at that
resolution), written once into a temporary directory. Both ways fit every capture with the
same options (``--no-model-selection``); each starts from its own new, empty JAX compilation cache
(``SHADOWFIT_JAX_CACHE``), so neither profits from the other's compilations:

* ``sequential``: ``shadowfit fit DIR -o RESULT.json`` once per capture, one process after the
  other (a script looping over directories). The first run compiles; the later ones load the
  compiled programs from the persistent cache the first one filled.
* ``batch``: ``shadowfit batch DIR... -o OUTDIR --workers 2`` (a LocalCluster of 2 processes);
  each worker compiles (or loads) once and keeps the programs for its later captures.

Printed: the machine, a table of wall times (and per capture), the batch's compilations per
worker (from its summary), and whether every RESULT.json holds the same numbers both ways; the
rows go to ``--out`` (default bench/results/batch_speed.json). Timings are measured, not asserted.

    python bench/batch_speed.py [--captures 12] [--workers 2] [--out bench/results/batch_speed.json]
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
NX, NY = 64, 48  # px
OPTIONS = ("--no-model-selection",)
RELATIVE = 1e-12  # [1]: the same values both ways


def say(message):
    print(f"[batch_speed] {message}", file=sys.stderr, flush=True)


def write_captures(root: Path, count: int) -> list:
    """``count`` seeds of the rect-light scene at NX x NY px (x64 on: data_synth renders in float64)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, str(ROOT))
    from tests.batch.captures import plan
    from tests.fit.synthetic import write

    scaled = copy.deepcopy(plan())
    pitch = 4.8e-6 * 96 / NX
    scaled["camera"].update(sensor_size_m=[NX * pitch, NY * pitch], resolution=[NX, NY])
    scaled["exposures_s"] = [t * (NX / 96) ** 2 for t in (0.002, 0.008)]
    return [write(root / f"capture_{k:02d}", seed=100 + k, plan=scaled) for k in range(count)]


def timed(argv, cache: Path) -> tuple[float, subprocess.CompletedProcess]:
    environment = {**os.environ, "SHADOWFIT_JAX_CACHE": str(cache)}
    start = time.perf_counter()
    process = subprocess.run(argv, capture_output=True, text=True, env=environment, cwd=ROOT)
    return time.perf_counter() - start, process


def same_numbers(a, b) -> bool:
    if isinstance(a, dict):
        return isinstance(b, dict) and sorted(a) == sorted(b) and all(same_numbers(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(same_numbers(x, y) for x, y in zip(a, b))
    if isinstance(a, float):
        return isinstance(b, (int, float)) and math.isclose(a, b, rel_tol=RELATIVE, abs_tol=1e-15)
    return a == b


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--captures", type=int, default=12)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "batch_speed.json"))
    args = parser.parse_args(argv)
    machine = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
               "cpus": os.cpu_count(), "python": platform.python_version()}
    with tempfile.TemporaryDirectory(prefix="batch_speed.") as temporary:
        root = Path(temporary)
        say(f"writing {args.captures} captures of {NX} x {NY} px")
        directories = write_captures(root / "captures", args.captures)
        say(f"sequential: {args.captures} x shadowfit fit")
        sequential_s, per_capture = 0.0, []
        (root / "sequential").mkdir()
        for directory in directories:
            seconds, process = timed([str(BIN / "shadowfit"), "fit", str(directory), "-o",
                                      str(root / "sequential" / f"{directory.name}.json"), *OPTIONS],
                                     root / "cache-sequential")
            if process.returncode != 0:
                say(process.stderr[-2000:])
                return 1
            per_capture.append(seconds)
            sequential_s += seconds
            say(f"  {directory.name}: {seconds:.1f} s")
        say(f"batch: shadowfit batch --workers {args.workers}")
        batch_s, process = timed([str(BIN / "shadowfit"), "batch", *map(str, directories), "-o", str(root / "batch"),
                                  "--workers", str(args.workers), *OPTIONS], root / "cache-batch")
        if process.returncode != 0:
            say(process.stderr[-2000:])
            return 1
        summary = json.loads((root / "batch" / "summary.json").read_text())
        same = True
        for directory in directories:
            a = json.loads((root / "batch" / directory.name / "RESULT.json").read_text())
            b = json.loads((root / "sequential" / f"{directory.name}.json").read_text())
            for document in (a, b):
                document.pop("provenance"), document.pop("timings_s"), document.pop("images")
            same = same and same_numbers(a, b)
    later = sorted(row["wall_s"] for row in summary["rows"] if row["programs_compiled"] == 0)
    workers = {}
    for row in summary["rows"]:
        entry = workers.setdefault(row["worker"], {"captures": 0, "programs_compiled": 0, "fit_s": 0.0})
        entry["captures"] += 1
        entry["programs_compiled"] += row["programs_compiled"]
        entry["fit_s"] += row["wall_s"]
    rows = [
        {"way": "sequential shadowfit fit", "captures": args.captures, "wall_s": sequential_s,
         "per_capture_s": sequential_s / args.captures, "first_s": per_capture[0],
         "later_median_s": sorted(per_capture[1:])[len(per_capture[1:]) // 2] if len(per_capture) > 1 else None},
        {"way": f"shadowfit batch --workers {args.workers}", "captures": args.captures, "wall_s": batch_s,
         "per_capture_s": batch_s / args.captures, "workers": workers,
         "later_median_s": later[len(later) // 2] if later else None,
         "statuses": summary["counts"]},
    ]
    print(f"machine: {machine['processor']}, {machine['cpus']} CPUs, {machine['platform']}, python {machine['python']}")
    print(f"{args.captures} captures of {NX} x {NY} px, one structure (rect light: radiance, size, albedo), "
          f"{' '.join(OPTIONS)}; each way with its own empty compilation cache")
    print("| way | wall [s] | per capture [s] |")
    print("|---|---|---|")
    for row in rows:
        print(f"| {row['way']} | {row['wall_s']:.1f} | {row['per_capture_s']:.2f} |")
    print(f"speed-up: {sequential_s / batch_s:.2f}x; sequential: first run {per_capture[0]:.1f} s, later runs "
          f"median {rows[0]['later_median_s']:.1f} s")
    if later:
        print(f"batch: a worker's later captures (nothing compiled) took median {rows[1]['later_median_s']:.1f} s "
              f"each, 2 at a time")
    for worker, entry in workers.items():
        print(f"  worker {worker}: {entry['captures']} captures, {entry['programs_compiled']} fit programs compiled, "
              f"{entry['fit_s']:.1f} s fitting")
    print(f"every RESULT.json the same both ways (to {RELATIVE:g} relative): {same}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "date_utc": time.strftime("%Y-%m-%d", time.gmtime()),
                               "nx": NX, "ny": NY, "options": list(OPTIONS), "rows": rows, "same_results": same},
                              indent=2) + "\n")
    print(f"wrote {out}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
