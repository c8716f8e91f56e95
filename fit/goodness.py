"""Honest goodness of fit: does the model describe its data, and where does it not?

With the noise model right and the model right, chi^2 of the whitened
residuals over dof degrees of freedom has mean dof and standard deviation
sqrt(2 dof), so the reduced chi^2 lies within 1 +- 5 sqrt(2 / dof) but for
a 5-sigma fluctuation (probability 3e-7). Beyond that limit the fit carries
a ``model_mismatch`` verdict: the model lacks a structure the frames have
(a non-Lambertian receiver, a wrong PSF, a wrong geometry, an unmodelled
reflection), or the noise model is wrong. Its standard errors are then
those of a perfect model and too small; they are scaled by
sqrt(reduced chi^2) (the usual remedy, exact when the excess is white
noise, a lower bound when it is structured), unless the user says the noise
is known exactly.

Where: the used values are grouped into regions (the patch borders, the
occluders' silhouettes and penumbrae as seen in the frame, and a grid of
image cells) and each region's excess chi^2 is tested,
z = (sum r^2 - n) / sqrt(2 n); regions with z beyond ``REGION_Z`` are
listed, largest first.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

MISMATCH_SIGMA = 5.0  # [1]: reduced chi^2 beyond 1 + MISMATCH_SIGMA sqrt(2 / dof) is a mismatch
REGION_Z = 5.0  # [1]: a region whose excess chi^2 is this many of its standard deviations is listed
GRID_CELLS = 4  # image cells per side for the "where"
EDGE_RADIUS_PX = 2  # [px]: values this close to a patch border or silhouette belong to that region


def mismatch_limit(dof: int) -> float:
    """The largest reduced chi^2 the noise allows: 1 + MISMATCH_SIGMA sqrt(2 / dof)."""
    return 1.0 + MISMATCH_SIGMA * math.sqrt(2.0 / max(dof, 1))


def region_excess(r2: np.ndarray, members: np.ndarray) -> dict | None:
    """Excess chi^2 of one region: values, mean r^2 and z = (sum r^2 - n) / sqrt(2 n)."""
    n = int(np.count_nonzero(members))
    if n == 0:
        return None
    total = float(np.sum(r2[members]))
    return {"values": n, "mean_r2": total / n, "z": (total - n) / math.sqrt(2.0 * n)}


def near(label: np.ndarray, radius: int) -> np.ndarray:
    """(ny, nx) bool: pixels within ``radius`` px (Chebyshev) of a change of ``label``."""
    change = np.zeros(label.shape, bool)
    change[:, 1:] |= label[:, 1:] != label[:, :-1]
    change[:, :-1] |= label[:, 1:] != label[:, :-1]
    change[1:, :] |= label[1:, :] != label[:-1, :]
    change[:-1, :] |= label[1:, :] != label[:-1, :]
    return ndimage.binary_dilation(change, structure=np.ones((3, 3), bool), iterations=radius) | change


def where_mismatched(whitened: np.ndarray, used: np.ndarray, image_shape, regions: dict) -> list[dict]:
    """The regions whose residuals carry the excess, largest z first.

    Args:
        whitened: (F, N) whitened residuals (0 where unused).
        used: (F, N) bool.
        image_shape: (ny, nx) of a frame.
        regions: name -> (ny, nx) bool maps (per pose maps or'ed), e.g.
            "patch borders", "occluder silhouettes", "penumbra".
    """
    ny, nx = image_shape
    r2 = np.where(used, whitened, 0.0) ** 2
    found = []
    named = {name: np.broadcast_to(member.reshape(1, -1), used.shape) & used for name, member in regions.items()}
    for name, members in named.items():
        entry = region_excess(r2, members)
        if entry is not None:
            found.append({"region": name, **entry})
    rows = np.linspace(0, ny, GRID_CELLS + 1).astype(int)
    columns = np.linspace(0, nx, GRID_CELLS + 1).astype(int)
    cell = np.zeros((ny, nx), bool)
    for i in range(GRID_CELLS):
        for j in range(GRID_CELLS):
            cell[:] = False
            cell[rows[i]:rows[i + 1], columns[j]:columns[j + 1]] = True
            entry = region_excess(r2, np.broadcast_to(cell.reshape(1, -1), used.shape) & used)
            if entry is not None:
                found.append({"region": "image cell", "box_px": [int(columns[j]), int(rows[i]),
                                                                 int(columns[j + 1]), int(rows[i + 1])], **entry})
    return sorted((e for e in found if e["z"] > REGION_Z), key=lambda e: -e["z"])


def verdict(chi2: float, dof: int, where: list[dict] | None, scaled: bool) -> dict | None:
    """The RESULT.json ``model_mismatch`` entry, or None when the reduced chi^2 is within the limit.

    Args:
        chi2, dof: of the fit (after outlier handling).
        where: :func:`where_mismatched`'s regions.
        scaled: whether the standard errors were scaled by sqrt(reduced chi^2).
    """
    reduced = chi2 / max(dof, 1)
    limit = mismatch_limit(dof)
    if reduced <= limit:
        return None
    places = ", ".join(e["region"] if e["region"] != "image cell" else f"image cell {e['box_px']}"
                       for e in (where or [])[:3]) or "spread over the frame (no region stands out)"
    message = (f"MODEL MISMATCH: chi2/dof = {reduced:.4g} exceeds {limit:.4g}, the most the noise allows "
               f"(1 + {MISMATCH_SIGMA:g} sqrt(2/dof), dof = {dof}); the model lacks a structure the frames have; "
               f"largest excess: {places}; "
               + (f"standard errors scaled by sqrt(chi2/dof) = {math.sqrt(reduced):.3g}" if scaled
                  else "standard errors NOT scaled (--noise-known-exactly)"))
    return {"reduced_chi2": reduced, "limit": limit, "excess": reduced - 1.0, "dof": dof,
            "errors_scaled_by": math.sqrt(reduced) if scaled else 1.0, "where": where or [], "message": message}
