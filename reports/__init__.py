"""Calibration reports of fit results: what was measured, what was fitted, how sure we are, whether
the physics held (docs/report.md).

Formats results only: no fitting, no rendering, no JAX. ::

    inputs = load_inputs("RESULT.json", laws_path="LAWS.json")
    report = build_report(inputs, provenance={"command_line": sys.argv})
    paths = write_report(report, "report_dir", force=False)
"""

from reports.calibration import Report, build_report, check_output_directory, write_report
from reports.inputs import DisplayImages, ReportInputError, ReportInputs, load_inputs

__all__ = ["DisplayImages", "Report", "ReportInputError", "ReportInputs", "build_report", "check_output_directory",
           "load_inputs", "write_report"]
