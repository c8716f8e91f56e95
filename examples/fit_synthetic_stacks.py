"""Fit several synthetic capture stacks from Python and print the results with their errors.

Run:  .venv/bin/python examples/fit_synthetic_stacks.py [WORKDIR]

It writes three small captures of the same scene (noise seeds 0, 1, 2) with
data_synth, loads each as a user's photo stack would be loaded (DNG through
rawpy), fits the light's radiance and size and the receiver's albedo, and
prints value +- standard error against the truth.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # a script's choice: fit in float64

import data_synth  # noqa: E402
import fit  # noqa: E402
import fit.model  # noqa: E402
from formats.scene_file import scene_from_dict  # noqa: E402

HERE = Path(__file__).resolve().parent
FREE = ("radiance", "size", "albedo", "position")


def main(workdir=None) -> list[dict]:
    """Synthesise, load and fit three stacks; return one summary dict per stack."""
    scene_data = json.loads((HERE / "data" / "scene.json").read_text())
    plan, plan_data = data_synth.load_plan(HERE / "data" / "plan.json")
    scene, _ = scene_from_dict(scene_data)
    setup = data_synth.prepare(scene, plan)
    workdir = Path(workdir or tempfile.mkdtemp(prefix="shadowfit-example-"))
    summaries = []
    for seed in range(3):
        directory = data_synth.write_capture(workdir / f"stack{seed}", setup, seed=seed, plan_data=plan_data,
                                             force=True)
        capture = fit.load_capture(directory)
        result = fit.fit_capture(capture, FREE)
        truth = json.loads((directory / "truth.json").read_text())
        summary = {"stack": str(directory), "converged": result.converged}
        for name in FREE:
            value, error = result.values[name], result.standard_errors[name]
            summary[name] = (value.tolist(), error.tolist())
            shown = ", ".join(f"{v:.5g} +- {e:.2g}" for v, e in zip(value, error))
            print(f"stack {seed}: {name:9s} = {shown} {fit.model.UNITS[name]}")
        print(f"stack {seed}: converged {result.converged}, chi2/dof {result.reduced_chi2:.3f}, "
              f"true radiance {truth['scene']['light']['radiance']}, size {truth['scene']['light']['size']}, "
              f"albedo {truth['scene']['receiver']['albedo']}")
        summaries.append(summary)
    return summaries


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else None)
