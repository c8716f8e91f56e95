"""Benchmark: ``shadowfit synth --default`` then ``shadowfit fit``, with wall time and peak memory.

Runs the two commands a user runs on the embedded default capture (1024 x 768 px, 19 frames in
12 poses, an occluder, hot pixels and dark frames), each in its own process, and records for each
its wall time and peak resident memory (the process and its children, ``ru_maxrss``), then the
fit's pulls (estimate - true) / standard error from RESULT.json (``--truth``). The fit runs with
its defaults (``--binning auto``: 8 x 8 blocks on this capture) unless ``--binning`` is given.
Prints a table and writes JSON; exits 1 when the fit fails, its peak memory exceeds
``--memory-limit-gb`` or a pull exceeds ``--pull-limit``.

    python bench/default_capture_fit.py [--capture DIR (reuse a synthesised capture)] [--binning B]
                                        [--out bench/results/default_capture_fit.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MEASURE = """
import resource, subprocess, sys, time
start = time.perf_counter()
code = subprocess.run(sys.argv[1:]).returncode
wall = time.perf_counter() - start
peak = max(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
print(f"MEASURED {code} {wall} {peak}", file=sys.stderr)
sys.exit(code)
"""


def measured(command: list[str]) -> dict:
    """Run ``command`` in a fresh measuring process: exit status, wall time [s], peak RSS [GB]."""
    process = subprocess.run([sys.executable, "-c", MEASURE, *command], stderr=subprocess.PIPE, text=True)
    lines = process.stderr.splitlines()
    sys.stderr.write("\n".join(line for line in lines if not line.startswith("MEASURED")) + "\n")
    code, wall, peak_kb = next(line for line in lines if line.startswith("MEASURED")).split()[1:]
    return {"command": " ".join(command), "exit_status": int(code), "wall_s": float(wall),
            "peak_rss_gb": int(peak_kb) * 1024 / 1e9}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--capture", help="a capture directory synthesised before (skips the synth step)")
    parser.add_argument("--binning", help="passed to shadowfit fit (default: its own, auto)")
    parser.add_argument("--memory-limit-gb", type=float, default=4.0)
    parser.add_argument("--pull-limit", type=float, default=3.0)
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "default_capture_fit.json"))
    args = parser.parse_args(argv)
    shadowfit = str(Path(sys.executable).with_name("shadowfit"))
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        capture = Path(args.capture) if args.capture else Path(scratch) / "default"
        if not args.capture:
            rows.append(("synth --default", measured([shadowfit, "synth", "--default", "-o", str(capture)])))
        result_path = Path(scratch) / "RESULT.json"
        command = [shadowfit, "fit", str(capture), "-o", str(result_path), "--truth", str(capture / "truth.json")]
        if args.binning:
            command += ["--binning", args.binning]
        rows.append(("fit", measured(command)))
        document = json.loads(result_path.read_text()) if result_path.exists() else {}
    pulls = {name: entry.get("pull") for name, entry in document.get("parameters", {}).items()}
    for name, entry in document.get("combinations", {}).items():
        pulls[name] = entry.get("pull")
    flat = [abs(p) for v in pulls.values() if v is not None for p in (v if isinstance(v, list) else [v])]
    print(f"\n{'step':<18} {'exit':>4} {'wall [s]':>9} {'peak RSS [GB]':>14}")
    for name, row in rows:
        print(f"{name:<18} {row['exit_status']:>4} {row['wall_s']:>9.1f} {row['peak_rss_gb']:>14.2f}")
    print(f"model: {document.get('model')}; converged: {document.get('converged')}; chi2/dof: "
          f"{document.get('reduced_chi2')}; pulls: {pulls}")
    fit_row = rows[-1][1]
    ok = (fit_row["exit_status"] == 0 and fit_row["peak_rss_gb"] < args.memory_limit_gb and flat
          and max(flat) < args.pull_limit)
    out = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()},
           "date": time.strftime("%Y-%m-%d"), "steps": {name: row for name, row in rows},
           "fit": {"binning": document.get("data", {}).get("binning"), "used": document.get("data", {}).get("used"),
                   "reduced_chi2": document.get("reduced_chi2"), "converged": document.get("converged"),
                   "model_mismatch": document.get("model_mismatch"), "pulls": pulls},
           "limits": {"memory_gb": args.memory_limit_gb, "pull": args.pull_limit}, "passed": bool(ok)}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}; {'PASSED' if ok else 'FAILED'} (peak < {args.memory_limit_gb} GB, |pull| < "
          f"{args.pull_limit})")
    return 0 if ok else 1


if __name__ == "__main__":
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    sys.exit(main())
