"""The example script under examples/ runs (in this process, sharing the compiled fit) and recovers the truth."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "fit_synthetic_stacks.py"


def test_example_fits_three_stacks(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("fit_synthetic_stacks", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    summaries = module.main(tmp_path)
    assert len(summaries) == 3 and all(s["converged"] for s in summaries)
    for s in summaries:
        value, error = (np.array(a) for a in s["radiance"])
        assert abs(value[0] - 100.0) < 4.5 * error[0]
    assert "stack 2: converged True" in capsys.readouterr().out
