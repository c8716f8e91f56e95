"""Fitting light emission, size and albedo to capture directories (issue 5, in progress).

Public surface so far: :func:`load_capture` (capture directories, DNG
through rawpy, TIFF, NPZ; clipped and hot-pixel masks), :func:`fit_capture`
(free parameters by name, closed-form start, jaxopt Levenberg-Marquardt,
covariance), :func:`result_document` (RESULT.json).
"""

from fit.capture_file import Capture, CaptureError, load_capture
from fit.fitter import FitResult, default_free, fit_capture
from fit.result_file import result_document

__all__ = ["Capture", "CaptureError", "FitResult", "default_free", "fit_capture", "load_capture", "result_document"]
