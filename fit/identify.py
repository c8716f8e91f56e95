"""Identifiability: which parameter combinations the data cannot determine, named in words.

The whitened Jacobian J at the optimum (columns: the fitted coordinates,
logs and logits, so that directions are comparable) has singular values
s_i and right singular vectors v_i. Along v_i the standard error is 1 / s_i;
a direction whose standard error exceeds ``UNRESOLVED_SIGMA`` (or whose s_i
is below ``SINGULAR_RTOL`` times the largest, numerically singular) is not
determined by the data. The parameters with large components in it are
named, and the known degeneracies get their physical reading and remedy:

* radiance and albedo: the receiver's radiance depends only on rho L
  wherever no patch of known albedo is seen;
* radiance and size: in the far field E depends only on the intensity
  I = L A, so the size is not resolved.
"""

from __future__ import annotations

import dataclasses

import numpy as np

UNRESOLVED_SIGMA = 0.5  # [1]: standard error of a fitted-coordinate direction (log units) beyond which it is unresolved
SINGULAR_RTOL = 1e-9  # [1]: singular values below this times the largest are treated as zero
COMPONENT_THRESHOLD = 0.25  # [1]: |v_k| above this names parameter k as part of a direction

PRODUCT_MESSAGE = ("albedo and radiance enter only as their product here: add a reference patch of known albedo, "
                   "give a calibrated camera gain, or fix one; the product albedo x radiance is fitted instead")
INTENSITY_MESSAGE = ("radiance and size enter only as the intensity I = L A here (far field): the data do not "
                     "resolve the light's size; the point model's intensity is fitted instead")


@dataclasses.dataclass(frozen=True)
class Verdict:
    """One unresolved direction.

    Attributes:
        kind: "product" (albedo x radiance), "intensity" (radiance x size) or "unresolved".
        parameters: the parameter names involved.
        standard_error: 1 / s along the direction [fitted-coordinate units].
        message: in words, with the remedy.
    """

    kind: str
    parameters: tuple[str, ...]
    standard_error: float
    message: str


def diagnose(layout, normal) -> list[Verdict]:
    """The unresolved directions of a whitened problem for ``layout``, from its normal matrix
    J^T J (P, P) (the singular values and right singular vectors of the Jacobian J are the square
    roots of its eigenvalues and its eigenvectors: :func:`fit.evaluate.spectrum`)."""
    from fit.evaluate import spectrum

    normal = np.asarray(normal, np.float64)
    if normal.shape[0] == 0:
        return []
    singular, vt = spectrum(normal)
    largest = singular[0] if singular.size else 0.0
    owner = []
    for name in layout.names:
        owner += [name] * (layout.slices[name].stop - layout.slices[name].start)
    verdicts = []
    for s, v in zip(singular, vt):
        sigma = np.inf if s <= SINGULAR_RTOL * largest else 1.0 / s
        if sigma <= UNRESOLVED_SIGMA:
            continue
        names = tuple(dict.fromkeys(owner[k] for k in np.flatnonzero(np.abs(v) > COMPONENT_THRESHOLD)))
        involved = set(names)
        if {"radiance", "albedo"} <= involved and not ({"size", "radius"} & involved):
            verdicts.append(Verdict("product", names, float(sigma), PRODUCT_MESSAGE))
        elif "radiance" in involved and ({"size", "radius"} & involved):
            verdicts.append(Verdict("intensity", names, float(sigma), INTENSITY_MESSAGE))
        else:
            listed = ", ".join(names) or "a combination of all parameters"
            verdicts.append(Verdict("unresolved", names, float(sigma),
                                    f"the data do not determine {listed} (standard error {sigma:.3g} in fitted "
                                    f"coordinates): fix it or add data that constrain it"))
    unique = {}
    for verdict in verdicts:  # one verdict per kind and parameter set (the weakest direction's error)
        key = (verdict.kind, verdict.parameters)
        if key not in unique or verdict.standard_error > unique[key].standard_error:
            unique[key] = verdict
    return list(unique.values())
