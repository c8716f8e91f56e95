"""The report's figures: each a pure function of arrays or parsed JSON to a matplotlib Figure.

Figures are made with ``matplotlib.figure.Figure`` on an Agg canvas (no
pyplot, no global state), with constrained layout, axes labelled with units,
and sized to be read at 100 dpi. :func:`figure_png` encodes one.
"""

from __future__ import annotations

import io
import math

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
import matplotlib
from matplotlib.figure import Figure

from reports.html import Png, format_measurement, format_pull, is_finite

DPI = 100  # dots per inch of the PNGs
MAX_PNG_BYTES = 200_000  # above this a PNG is re-encoded with a colour palette
PALETTE_SIZES = (256, 128, 64)  # colours tried in turn until the PNG fits MAX_PNG_BYTES
MASKED_GREY = "0.6"  # colour of values the fit did not use
RESIDUAL_LIMIT = 5.0  # [sigma]: colour limits of the residual map
HISTOGRAM_LIMIT = 6.0  # [sigma]: range of the residual histogram
HISTOGRAM_BINS = 60
IMAGE_PERCENTILE = 99.9  # [%]: upper colour limit of the radiance images, over used values
ONE_PERCENT = 0.01  # [1]: the inverse-square tolerance band drawn on the deviation panel
MIN_COSINE = 0.1  # [1]: cos(angle) above which the Lambert curve fixes its normalisation
ANNOTATE_MAX = 16  # correlation matrices up to this size get their numbers printed

RADIANCE_LABEL = "radiance L [W/(m² sr)]"


def new_figure(width_in: float, height_in: float) -> Figure:
    """An empty Figure on an Agg canvas with constrained layout (sizes in inches)."""
    figure = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def figure_png(figure: Figure, dpi: int = DPI, max_bytes: int = MAX_PNG_BYTES) -> Png:
    """The figure as PNG bytes and its size in pixels; where larger than ``max_bytes`` (a noisy image
    panel compresses badly in full colour) re-encoded with a palette of 256, then 128, then 64
    colours until it fits (the last is kept even if it does not)."""
    from PIL import Image  # matplotlib's own dependency

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi)
    data = buffer.getvalue()
    with Image.open(io.BytesIO(data)) as image:
        width, height = image.size
        rgb = image.convert("RGB")
    for colours in PALETTE_SIZES:
        if len(data) <= max_bytes:
            break
        buffer = io.BytesIO()
        rgb.quantize(colors=colours, method=Image.Quantize.MEDIANCUT).save(buffer, format="PNG", optimize=True)
        data = buffer.getvalue()
    return Png(data=data, width=width, height=height)


def _colormap(name: str):
    cmap = matplotlib.colormaps[name]
    return cmap.with_extremes(bad=MASKED_GREY)


def _masked(values: np.ndarray, used: np.ndarray) -> np.ma.MaskedArray:
    return np.ma.masked_where(~used | ~np.isfinite(values), values)


# --- images --------------------------------------------------------------------------------------

def radiance_images_figure(measured_radiance, predicted_radiance, used, label: str = RADIANCE_LABEL) -> Figure:
    """Measured and predicted receiver radiance side by side, on one colour scale.

    Args:
        measured_radiance: (ny, nx) measured L_out [W/(m^2 sr)].
        predicted_radiance: (ny, nx) the fit's L_out [W/(m^2 sr)].
        used: (ny, nx) bool, values the fit used; the others are drawn grey.
    """
    used = np.asarray(used, bool)
    shown = np.concatenate([np.asarray(a, float)[used & np.isfinite(a)] for a in (measured_radiance, predicted_radiance)])
    vmax = float(np.percentile(shown, IMAGE_PERCENTILE)) if shown.size else 1.0
    vmin = min(0.0, float(np.min(shown))) if shown.size else 0.0
    vmax = vmax if vmax > vmin else vmin + 1.0
    ny, nx = used.shape
    figure = new_figure(10.0, max(3.0, min(6.0, 4.6 * ny / nx + 0.9)))
    axes = figure.subplots(1, 2, sharex=True, sharey=True)
    for ax, values, title in zip(axes, (measured_radiance, predicted_radiance), ("measured", "predicted by the fit")):
        image = ax.imshow(_masked(np.asarray(values, float), used), cmap=_colormap("viridis"), vmin=vmin, vmax=vmax,
                          interpolation="nearest", origin="upper")
        ax.set_title(title)
        ax.set_xlabel("image column [value]")
    axes[0].set_ylabel("image row [value]")
    figure.colorbar(image, ax=axes, label=label, shrink=0.9)
    return figure


def residual_map_figure(whitened, used, limit: float = RESIDUAL_LIMIT) -> Figure:
    """(measured - predicted) / sigma of one frame on a diverging scale, limits +-``limit`` [sigma]."""
    used = np.asarray(used, bool)
    ny, nx = used.shape
    figure = new_figure(6.4, max(3.0, min(6.0, 5.0 * ny / nx + 0.8)))
    ax = figure.subplots()
    image = ax.imshow(_masked(np.asarray(whitened, float), used), cmap=_colormap("RdBu_r"), vmin=-limit, vmax=limit,
                      interpolation="nearest", origin="upper")
    ax.set_xlabel("image column [value]")
    ax.set_ylabel("image row [value]")
    ax.set_title(f"whitened residual, grey: not used (colour clipped at ±{limit:g} σ)")
    figure.colorbar(image, ax=ax, label="(measured − predicted) / σ [1]", extend="both")
    return figure


def residual_histogram_figure(residuals, limit: float = HISTOGRAM_LIMIT, bins: int = HISTOGRAM_BINS) -> Figure:
    """Histogram of whitened residuals [1] as a density, with the N(0, 1) density and the mean and
    standard deviation printed; residuals beyond +-``limit`` are counted in the title."""
    residuals = np.asarray(residuals, float)
    residuals = residuals[np.isfinite(residuals)]
    figure = new_figure(6.4, 3.8)
    ax = figure.subplots()
    inside = residuals[np.abs(residuals) <= limit]
    if residuals.size:
        weights = np.full(inside.shape, 1.0 / (residuals.size * (2 * limit / bins)))
        ax.hist(inside, bins=bins, range=(-limit, limit), weights=weights, color="#4a6fa5", alpha=0.75,
                label=f"{residuals.size} used values")
    x = np.linspace(-limit, limit, 400)
    ax.plot(x, np.exp(-0.5 * x ** 2) / math.sqrt(2 * math.pi), color="k", lw=1.5, label="N(0, 1)")
    ax.set_yscale("log")
    ax.set_ylim(bottom=max(0.5 / max(residuals.size, 1) / (2 * limit / bins), 1e-7))
    ax.set_xlim(-limit, limit)
    ax.set_xlabel("(measured − predicted) / σ [1]")
    ax.set_ylabel("probability density [1]")
    if residuals.size:
        outside = residuals.size - inside.size
        ax.set_title(f"mean {residuals.mean():+.3f}, std {residuals.std():.3f}; {outside} beyond ±{limit:g} σ")
    else:
        ax.set_title("no used values")
    ax.legend(loc="upper right", fontsize=9)
    return figure


def penumbra_profile_figure(s_m, measured_radiance, radiance_error, predicted_radiance, used, row: int,
                            label: str = RADIANCE_LABEL) -> Figure:
    """One image row across the penumbra: measured radiance with error bars and the fit, against s.

    Args:
        s_m: (n,) receiver coordinate s [m] of each value of the row (NaN where none).
        measured_radiance: (n,) measured L_out [W/(m^2 sr)].
        radiance_error: (n,) its standard deviation [W/(m^2 sr)].
        predicted_radiance: (n,) the fit's L_out [W/(m^2 sr)].
        used: (n,) bool, values the fit used (only these are drawn as measurements).
        row: the image row, for the title.
    """
    s_m, measured, error, predicted = (np.asarray(a, float) for a in (s_m, measured_radiance, radiance_error,
                                                                      predicted_radiance))
    used = np.asarray(used, bool) & np.isfinite(s_m) & np.isfinite(measured)
    curve = np.isfinite(s_m) & np.isfinite(predicted)
    order = np.argsort(s_m[curve])
    figure = new_figure(8.0, 5.0)
    top, bottom = figure.subplots(2, 1, sharex=True, height_ratios=[3, 1])
    top.errorbar(s_m[used], measured[used], yerr=error[used], fmt="o", ms=2.5, lw=0.8, color="#4a6fa5",
                 ecolor="#9db3d4", label="measured (used values)")
    top.plot(s_m[curve][order], predicted[curve][order], color="#c0392b", lw=1.4, label="fit")
    top.set_ylabel(label)
    top.set_title(f"image row {row}: the steepest predicted penumbra among used values")
    top.legend(fontsize=9)
    pull = (measured - predicted) / error
    good = used & np.isfinite(pull)
    bottom.axhline(0.0, color="k", lw=0.8)
    bottom.plot(s_m[good], pull[good], "o", ms=2.5, color="#4a6fa5")
    bottom.set_ylabel("residual [σ]")
    bottom.set_xlabel("receiver s [m]")
    return figure


# --- the fit's numbers ---------------------------------------------------------------------------

def correlation_figure(labels, matrix) -> Figure:
    """The correlation matrix [1] as a heatmap on -1..1 with each coefficient printed (null: grey)."""
    values = np.array([[np.nan if v is None else v for v in row] for row in matrix], float).reshape(len(labels), len(labels))
    n = len(labels)
    side = min(9.0, max(4.0, 0.65 * n + 2.2))
    figure = new_figure(side + 1.0, side)
    ax = figure.subplots()
    image = ax.imshow(np.ma.masked_invalid(values), cmap=_colormap("RdBu_r"), vmin=-1.0, vmax=1.0)
    ax.set_xticks(range(n), labels, rotation=45, ha="right")
    ax.set_yticks(range(n), labels)
    if n <= ANNOTATE_MAX:
        for i in range(n):
            for j in range(n):
                v = values[i, j]
                ax.text(j, i, "n/a" if not np.isfinite(v) else f"{v:+.2f}", ha="center", va="center",
                        fontsize=9 if n <= 8 else 7, color="white" if np.isfinite(v) and abs(v) > 0.6 else "black")
    ax.set_title("correlation of the fitted coordinates")
    figure.colorbar(image, ax=ax, label="correlation coefficient [1]", shrink=0.85)
    return figure


# --- the law checks ------------------------------------------------------------------------------

def _points(points, abscissa):
    rows = [p for p in points if is_finite(p.get(abscissa)) and is_finite(p.get("value"))]
    x = np.array([p[abscissa] for p in rows], float)
    y = np.array([p["value"] for p in rows], float)
    e = np.array([p["standard_error"] if is_finite(p.get("standard_error")) else 0.0 for p in rows], float)
    return rows, x, y, e


def _curve(values):
    return np.array([np.nan if v is None else v for v in values], float)


def _loglog_interp(x, xs, ys):
    good = np.isfinite(xs) & np.isfinite(ys) & (xs > 0) & (ys > 0)
    order = np.argsort(xs[good])
    return np.exp(np.interp(np.log(x), np.log(xs[good][order]), np.log(ys[good][order]), left=np.nan, right=np.nan))


def inverse_square_figure(inverse_square: dict, quantity_label: str) -> Figure:
    """The inverse-square check: value against distance (log-log) and the deviation from 1/d^2.

    Upper panel: the measured values with error bars (filled: far field), the fitted power law,
    the finite-source model, its inverse-square asymptote, and vertical lines at the distance of
    1 % deviation and at five times the light's largest dimension. Lower panel: 1 - E d^2 / I,
    the relative deviation from the inverse-square asymptote, measured and as the finite source
    predicts it.

    Args:
        inverse_square: LAWS.json's ``inverse_square`` object (docs/report.md).
        quantity_label: y-axis label of the value, with its unit.
    """
    rows, d, value, error = _points(inverse_square["points"], "distance_m")
    curves = inverse_square["curves"]
    dc = _curve(curves["distance_m"])
    asymptote = _curve(curves["inverse_square"])
    power_law = inverse_square["power_law"] or {}  # null: not fitted (fewer than two far-field poses)
    n_text = format_measurement(power_law.get("n"), power_law.get("standard_error"))
    figure = new_figure(8.0, 6.4)
    top, bottom = figure.subplots(2, 1, sharex=True, height_ratios=[2.2, 1])
    far = np.array([bool(p.get("far_field", True)) for p in rows], bool)
    for mask, face, label in ((far, "#1f4e8c", "measured (far field)"), (~far, "white", "measured (near field)")):
        if mask.any():
            top.errorbar(d[mask], value[mask], yerr=error[mask], fmt="o", ms=5, mfc=face, mec="#1f4e8c",
                         ecolor="#1f4e8c", lw=1, label=label, zorder=3)
    top.plot(dc, _curve(curves["finite_source"]), color="#c0392b", lw=1.6, label="finite source (fitted)")
    top.plot(dc, asymptote, color="k", lw=1, ls="--", label="inverse square I/d²")
    if curves.get("power_law") is not None:
        top.plot(dc, _curve(curves["power_law"]), color="#27ae60", lw=1.2, ls=":", label=f"power law d^−n, n = {n_text}")
    for key, style, text in (("distance_1_percent_m", "-.", "1 % from inverse square"),
                             ("five_times_rule_m", ":", "5 × largest dimension")):
        where = inverse_square.get(key)
        if is_finite(where) and where > 0:
            for ax in (top, bottom):
                ax.axvline(where, color="0.35", ls=style, lw=1)
            top.plot([], [], color="0.35", ls=style, lw=1, label=f"{text}: {where:.3g} m")
    top.set_xscale("log")
    top.set_yscale("log")
    top.set_ylabel(quantity_label)
    pull = power_law.get("pull")
    if is_finite(power_law.get("n")):
        title = f"inverse square: n = {n_text}"
        title += f" (2 expected, pull {format_pull(pull)})" if is_finite(pull) else " (2 expected)"
    else:
        title = "inverse square: n not fitted (fewer than two far-field distances)"
    violation = bool(inverse_square.get("violation"))
    top.set_title(title + ("  — VIOLATION" if violation else ""), color="#8b0000" if violation else "black")
    top.legend(fontsize=8, loc="best")
    top.grid(True, which="both", alpha=0.25)
    expected = _loglog_interp(d, dc, asymptote)
    bottom.axhspan(-ONE_PERCENT, ONE_PERCENT, color="0.9", label="±1 %")
    bottom.axhline(0.0, color="k", lw=0.8)
    bottom.plot(dc, 1.0 - _curve(curves["finite_source"]) / asymptote, color="#c0392b", lw=1.4,
                label="finite source")
    bottom.errorbar(d, 1.0 - value / expected, yerr=error / expected, fmt="o", ms=4, color="#1f4e8c", lw=1,
                    label="measured")
    bottom.set_xlabel("distance d [m]")
    bottom.set_ylabel("1 − E d²/I [1]")
    bottom.legend(fontsize=8, loc="best")
    bottom.grid(True, which="both", alpha=0.25)
    return figure


def lambert_scale(angle_deg, lambert) -> float:
    """The amplitude A of a Lambert curve A cos(angle): the median of lambert / cos(angle) where
    cos(angle) > MIN_COSINE (NaN where none)."""
    angle = np.radians(_curve(angle_deg))
    cosine = np.cos(angle)
    ratio = _curve(lambert) / cosine
    good = (cosine > MIN_COSINE) & np.isfinite(ratio)
    return float(np.median(ratio[good])) if good.any() else float("nan")


def cosine_figure(series_list, quantity_label: str) -> Figure:
    """The cosine checks, one panel per series: value / A against angle, with Lambert's cos,
    the fitted cos^m and the physics curve (on ``curves.physics_angle_deg`` where given, else on
    ``curves.angle_deg``); A is the amplitude of the Lambert curve, so all are normalised alike
    (see :func:`lambert_scale`).

    Args:
        series_list: LAWS.json's ``cosine`` list (docs/report.md).
        quantity_label: the name of the value, for the y-axis label.
    """
    n = max(len(series_list), 1)
    figure = new_figure(min(5.0 * n, 12.0), 4.4)
    axes = np.atleast_1d(figure.subplots(1, n, squeeze=False)[0])
    for ax, series in zip(axes, series_list):
        curves = series["curves"]
        angle = _curve(curves["angle_deg"])
        scale = lambert_scale(curves["angle_deg"], curves["lambert"])
        scale = scale if np.isfinite(scale) and scale != 0 else 1.0
        _, x, y, e = _points(series["points"], "angle_deg")
        ax.plot(angle, _curve(curves["lambert"]) / scale, color="k", ls="--", lw=1, label="Lambert cos θ")
        ax.plot(angle, _curve(curves["cosine_power"]) / scale, color="#27ae60", lw=1.3,
                label=f"fitted cos^m θ, m = {format_measurement(series.get('m'), series.get('standard_error'))}")
        physics_angle = _curve(curves.get("physics_angle_deg", curves["angle_deg"]))
        ax.plot(physics_angle, _curve(curves["physics"]) / scale, color="#c0392b", lw=1.4,
                marker="." if "physics_angle_deg" in curves else None,
                label=f"physics (m = {series.get('m_physics') if series.get('m_physics') is not None else 'n/a'})")
        ax.errorbar(x, y / scale, yerr=e / scale, fmt="o", ms=5, color="#1f4e8c", lw=1, label="measured", zorder=3)
        name = series["series"].replace("_", " ")
        title = f"{name}: m = {format_measurement(series.get('m'), series.get('standard_error'))}"
        if is_finite(series.get("pull")):
            title += f" (pull {format_pull(series['pull'])})"
        violation = bool(series.get("violation"))
        ax.set_title(title + ("  — VIOLATION" if violation else ""), color="#8b0000" if violation else "black",
                     fontsize=10)
        ax.set_xlabel("angle θ [deg]")
        ax.set_ylabel(f"{quantity_label} / A [1]")
        ax.grid(True, alpha=0.25)
        ax.legend(fontsize=8, loc="lower left")
    return figure


# --- the benchmark -------------------------------------------------------------------------------

def speed_vs_error_figure(bench: dict) -> Figure:
    """Time per receiver point against relative RMS error (log-log), one line per Monte Carlo
    estimator and one panel per scene; the exact estimator's time per point as a vertical line.

    Args:
        bench: bench/results/speed_vs_error.json as written by bench/speed_vs_error.py.
    """
    scenes = list(bench["scenes"])
    figure = new_figure(min(5.5 * len(scenes), 12.0), 4.6)
    axes = figure.subplots(1, len(scenes), squeeze=False)[0]
    cpus = (bench.get("machine") or {}).get("cpu_count")
    for ax, name in zip(axes, scenes):
        data = bench["scenes"][name]
        for method, rows in data["monte_carlo"].items():
            pairs = [(r["seconds_per_point"], r["relative_rms_error"]) for r in rows
                     if is_finite(r.get("seconds_per_point")) and is_finite(r.get("relative_rms_error"))
                     and r["seconds_per_point"] > 0 and r["relative_rms_error"] > 0]
            if pairs:
                t, e = zip(*pairs)
                ax.plot(t, e, "o-", ms=4, label=f"Monte Carlo, {method}")
        exact = (data.get("exact_grid") or {}).get("exact") or {}
        if is_finite(exact.get("points_per_s")) and exact["points_per_s"] > 0:
            ax.axvline(1.0 / exact["points_per_s"], color="k", ls="--", lw=1.2,
                       label="exact estimator (error: rounding only)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("warm time per receiver point [s]")
        ax.set_ylabel("relative RMS error [1]")
        ax.set_title(f"{name}" + (f" ({cpus}-core CPU)" if cpus else ""))
        ax.grid(True, which="both", alpha=0.25)
        ax.legend(fontsize=8, loc="lower left")
    return figure
