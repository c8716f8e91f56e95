"""The fiducial homography's uncertainty, carried into the fitted parameters' covariance.

With ``camera.pixel_mapping: "fiducials"`` each pose's pixel-to-receiver map is a homography
estimated from measured points (printed markers' corners found in the image, or typed
positions). Their measurement error makes the map uncertain, and with a few hundred thousand
values the fit's statistical errors become small enough (0.03 % of a light's size on the photo
example) that a map off by a tenth of a pixel far from the markers moves the optimum by many of
them. So the covariance reported is

    Sigma_theta = (J^T J)^-1 + sum_p sum_i d_pi d_pi^T,

the second term the homographies' share: for pose p, the covariance of its homography's eight
parameters h (pixel_from_receiver, H_33 = 1) from its points' residuals,
Sigma_h = s^2 (A^T A)^-1 (A = d pixel / d h at the points, s^2 = the residuals' sum of squares
over 2 n - 8: the points' scatter, the same in x and y), is split into its principal axes
sqrt(lambda_i) v_i, and d_pi is the optimum's shift when h moves by one of them: one Gauss-Newton
step of the problem with that homography from the optimum (the linear response, exact to first
order in the small shift).

A pose whose points determine the homography exactly (4 points, or a residual scatter below
``EXACT_RMS_PX``: computed positions, as the synthetic plans' fiducials) contributes nothing.

References:
    R. Hartley and A. Zisserman, Multiple View Geometry in Computer Vision, 2nd ed. (2004),
    section 5.2 (covariance of an estimated homography by forward propagation).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from fit import evaluate

EXACT_RMS_PX = 1e-6  # px: fiducials that fit a homography this well are computed, not measured


@dataclasses.dataclass(frozen=True)
class HomographyFit:
    """A pose's pixel_from_receiver homography from its fiducials, with its parameters' covariance."""

    pixel_from_receiver: np.ndarray
    covariance: np.ndarray  # (8, 8), of H's entries row-major without H_33 [px/m, px/m, px, ...]
    rms_px: float
    points: int


def _project(h8, st):
    H = np.append(h8, 1.0).reshape(3, 3)
    q = np.c_[st, np.ones(len(st))] @ H.T
    return q[:, :2] / q[:, 2:]


def homography_fit(receiver_st_m, pixel_xy) -> HomographyFit:
    """Least-squares pixel_from_receiver homography of points (s, t) [m] -> (x, y) [px] and the
    covariance of its 8 parameters from the residual scatter (zero with no redundancy)."""
    import scipy.optimize

    st = np.asarray(receiver_st_m, np.float64)
    px = np.asarray(pixel_xy, np.float64)
    from skimage.transform import ProjectiveTransform

    start = ProjectiveTransform.from_estimate(st, px).params
    start = start / start[2, 2]
    solution = scipy.optimize.least_squares(lambda h: (_project(h, st) - px).ravel(), start.ravel()[:8],
                                            method="lm", x_scale="jac")
    h = solution.x
    residuals = (_project(h, st) - px).ravel()
    n = len(st)
    dof = 2 * n - 8
    rms = float(np.sqrt(np.mean(residuals**2)))
    if dof <= 0 or rms < EXACT_RMS_PX:
        return HomographyFit(np.append(h, 1.0).reshape(3, 3), np.zeros((8, 8)), rms, n)
    jacobian = solution.jac
    variance = float(residuals @ residuals) / dof
    covariance = variance * np.linalg.pinv(jacobian.T @ jacobian)
    return HomographyFit(np.append(h, 1.0).reshape(3, 3), covariance, rms, n)


def pose_homography_fits(document, distortion=None) -> list[HomographyFit]:
    """Every pose's :class:`HomographyFit` from capture.json's ``poses[p].fiducials``; with a lens
    ``distortion`` (:mod:`fit.lens`) of their undistorted pixels, as the loader fits them."""
    from fit import lens

    out = []
    for pose in document["poses"]:
        fiducials = pose.get("fiducials") or []
        out.append(homography_fit([f["receiver_st_m"] for f in fiducials],
                                  lens.undistort_pixels(distortion, [f["pixel_xy"] for f in fiducials])))
    return out


def mapping_covariance(problem, theta, homographies, fits) -> tuple[np.ndarray, list]:
    """(the homographies' share of theta's covariance (P, P), per pose the rms [px] and the optimum's
    shift per principal axis) for a :class:`fit.evaluate.PoseByPose` problem at its optimum theta.

    ``homographies``: the problem's receiver_from_pixel maps (P, 3, 3); ``fits``: each pose's
    :class:`HomographyFit` (its covariance is for pixel_from_receiver)."""
    theta = np.asarray(theta, np.float64)
    size = theta.size
    share = np.zeros((size, size))
    report = []
    normal, gradient, _ = problem.normal_equations(theta)
    base_step = evaluate.gauss_newton_step(normal, gradient)
    per_pose = {}
    for p, fit in enumerate(fits):
        shifts = []
        if p not in problem._frames or not np.any(fit.covariance):
            report.append({"pose": p, "fiducial_rms_px": fit.rms_px, "points": fit.points, "contributes": False})
            continue
        if p not in per_pose:
            per_pose[p] = problem.pose_normal_equations(theta, p)
        pose_normal, pose_gradient, _ = per_pose[p]
        eigenvalues, vectors = np.linalg.eigh(0.5 * (fit.covariance + fit.covariance.T))
        pixel_from_receiver = np.linalg.inv(np.asarray(homographies[p], np.float64))
        pixel_from_receiver = pixel_from_receiver / pixel_from_receiver[2, 2]
        for value, vector in zip(eigenvalues, vectors.T):
            if value <= 0.0:
                continue
            moved = pixel_from_receiver.ravel()[:8] + np.sqrt(value) * vector
            perturbed = np.array(homographies, np.float64)
            perturbed[p] = np.linalg.inv(np.append(moved, 1.0).reshape(3, 3))
            other = problem.with_homographies(perturbed)
            moved_normal, moved_gradient, _ = other.pose_normal_equations(theta, p)
            step = evaluate.gauss_newton_step(normal - pose_normal + moved_normal,
                                              gradient - pose_gradient + moved_gradient)
            shift = -(step - base_step)  # theta moves by -step
            share += np.outer(shift, shift)
            shifts.append(shift)
        report.append({"pose": p, "fiducial_rms_px": fit.rms_px, "points": fit.points, "contributes": True,
                       "directions": len(shifts)})
    return share, report
