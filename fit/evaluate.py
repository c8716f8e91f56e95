"""The fit's least-squares problem evaluated pose by pose: residuals and normal equations, never the Jacobian.

A value n of frame f (pose p) has the whitened residual

    r_fn = w_fn (s_fn - c_n t_f L_pn(theta)) = b_fn - a_fn L_pn(theta),

with s the measured DN, w = 1 / sigma, c_n = k_c a / g its response per gain,
t_f the exposure time and L_pn the radiance the value sees in its pose
(:func:`fit.model.seen_radiance`); a_fn = w_fn c_n t_f and b_fn = w_fn s_fn do
not depend on theta. The Jacobian of the frames of one pose is therefore
-a_fn dL_pn / dtheta, and the normal equations need, per pose, only two
vectors over its values:

    J^T J = sum_p dL_p^T diag(A_p) dL_p,     A_pn = sum_{f in p} a_fn^2,
    J^T r = -sum_p dL_p^T U_p,               U_pn = sum_{f in p} a_fn r_fn.

So one pose's radiance and its P tangents are rendered once per evaluation
(whatever its frame count), by one compiled program shared by every pose (the
poses' scenes are its arguments), and memory holds one pose's (N, P) tangents,
not the (F N, P) Jacobian. The contraction runs in float64 in NumPy, also for a
float32 model.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from fit import model

_PROGRAMS: dict = {}


def programs(layout: model.ParameterLayout, mapping: str, measurement: model.Measurement):
    """(radiance, tangents), jitted, of one pose: ``radiance(theta, scene, base_center, camera, view)``
    -> L (N,) and ``tangents(...)`` -> (L (N,), dL/dtheta (N, P)); compiled once per structure (the
    free parameters, the pixel mapping, the measurement model), shared by every pose and capture of it."""
    key = (layout.names, tuple(sorted((k, (s.start, s.stop)) for k, s in layout.slices.items())), layout.point,
           mapping, measurement)
    if key not in _PROGRAMS:
        def radiance(theta, scene, base_center, camera, view):
            theta = theta.astype(view.x.dtype)  # the solver's float64 theta in a float32 model
            fitted = model.apply(theta, layout, scene, base_center)
            return model.seen_radiance(fitted, camera, view, 0, mapping, measurement)

        def tangents(theta, scene, base_center, camera, view):
            theta = theta.astype(view.x.dtype)
            basis = jnp.eye(theta.shape[0], dtype=theta.dtype)

            def along(direction):
                return jax.jvp(lambda t: radiance(t, scene, base_center, camera, view), (theta,), (direction,))

            # the primal does not depend on the direction: vmap leaves it unbatched (computed once)
            value, derivative = jax.vmap(along, out_axes=(None, 1))(basis)
            return value, derivative

        _PROGRAMS[key] = (jax.jit(radiance), jax.jit(tangents))
    return _PROGRAMS[key]


def pose_view(data: model.Observations, pose: int) -> model.Observations:
    """The part of the observations one pose's rendering needs, as pose 0 of a one-pose Observations
    (coordinates, responses, its receiver (s, t) or homography; no signal or weights)."""
    empty = jnp.zeros((0,), data.x.dtype)
    st = data.receiver_st
    homographies = data.homographies
    return dataclasses.replace(
        data, signal=empty, weight=empty, exposure=empty,
        receiver_st=st[pose:pose + 1] if st is not None and st.ndim == 3 else st,
        homographies=homographies[pose:pose + 1] if homographies is not None and homographies.ndim == 3
        else homographies)


@dataclasses.dataclass
class PoseByPose:
    """The whitened least-squares problem of a fit, evaluated pose by pose (see the module docstring).

    Attributes:
        layout, mapping, measurement: the fit's structure.
        data: the observations (their weights are the problem's; :meth:`reweighted` replaces them).
        scenes, base_center, camera, sensor: the model's fixed inputs (in the model's dtype).
        frame_pose: each frame's pose index.
        progress: optional callable(done, total) after each pose of an evaluation.
    """

    layout: model.ParameterLayout
    mapping: str
    measurement: model.Measurement
    data: model.Observations
    scenes: tuple
    base_center: jax.Array
    camera: object
    sensor: object
    frame_pose: tuple
    progress: object = None

    def __post_init__(self):
        self._radiance, self._tangents = programs(self.layout, self.mapping, self.measurement)
        self._poses = sorted(set(self.frame_pose))
        self._views = {p: pose_view(self.data, p) for p in self._poses}
        self._frames = {p: [f for f, q in enumerate(self.frame_pose) if q == p] for p in self._poses}
        response = np.asarray(self.data.response, np.float64) / float(self.sensor.gain)
        exposure = np.asarray(self.data.exposure, np.float64)
        self._weight = np.asarray(self.data.weight, np.float64)
        self._scale = self._weight * response[None, :] * exposure[:, None]  # a_fn [1 / (W m^-2 sr^-1)]
        self._whitened_signal = self._weight * np.asarray(self.data.signal, np.float64)  # b_fn

    @property
    def size(self) -> int:
        return self.layout.size

    @property
    def observations(self) -> model.Observations:
        return self.data

    def reweighted(self, weight) -> "PoseByPose":
        """The same problem with other weights 1 / sigma (F, N)."""
        data = dataclasses.replace(self.data, weight=jnp.asarray(weight, self.data.weight.dtype))
        return dataclasses.replace(self, data=data)

    def radiance(self, theta) -> dict:
        """pose -> L (N,) [W/(m^2 sr)], float64."""
        out = {}
        for k, p in enumerate(self._poses):
            out[p] = np.asarray(self._radiance(jnp.asarray(theta), self.scenes[p], self.base_center, self.camera,
                                               self._views[p]), np.float64)
            self._report(k)
        return out

    def predicted(self, theta) -> np.ndarray:
        """Predicted black-subtracted DN of every value and frame, masked ones too, (F, N)."""
        seen = self.radiance(theta)
        response = np.asarray(self.data.response, np.float64) / float(self.sensor.gain)
        exposure = np.asarray(self.data.exposure, np.float64)
        return np.stack([response * exposure[f] * seen[p] for f, p in enumerate(self.frame_pose)])

    def residuals(self, theta) -> np.ndarray:
        """Whitened residuals (measured - predicted) / sigma, masked values 0, flattened (F N,), float64."""
        return self._residuals(self.radiance(theta)).ravel()

    def _residuals(self, seen: dict) -> np.ndarray:
        return np.stack([self._whitened_signal[f] - self._scale[f] * seen[p] for f, p in enumerate(self.frame_pose)])

    def normal_equations(self, theta):
        """(J^T J (P, P), J^T r (P,), residuals (F N,)) at theta, float64; J = d residuals / d theta."""
        normal = np.zeros((self.size, self.size))
        gradient = np.zeros(self.size)
        residuals = np.empty(self._weight.shape)
        for k, p in enumerate(self._poses):
            value, derivative = self._tangents(jnp.asarray(theta), self.scenes[p], self.base_center, self.camera,
                                               self._views[p])
            value = np.asarray(value, np.float64)
            derivative = np.asarray(derivative, np.float64)
            frames = self._frames[p]
            scale = self._scale[frames]
            residuals[frames] = self._whitened_signal[frames] - scale * value
            curvature = np.sum(scale**2, axis=0)  # A_p
            normal += derivative.T @ (curvature[:, None] * derivative)
            gradient -= derivative.T @ np.sum(scale * residuals[frames], axis=0)  # -dL^T U_p
            self._report(k)
        return normal, gradient, residuals.ravel()

    def _report(self, k: int) -> None:
        if self.progress is not None:
            self.progress(k + 1, len(self._poses))


def spectrum(normal) -> tuple[np.ndarray, np.ndarray]:
    """(singular values s descending, right singular vectors as rows (P, P)) of a Jacobian J from its
    normal matrix J^T J = V diag(s^2) V^T (eigenvalues that round below 0 count as 0)."""
    normal = np.asarray(normal, np.float64)
    eigenvalues, vectors = np.linalg.eigh(0.5 * (normal + normal.T))
    order = np.argsort(eigenvalues)[::-1]
    return np.sqrt(np.maximum(eigenvalues[order], 0.0)), vectors[:, order].T


def gauss_newton_step(normal, gradient) -> np.ndarray:
    """The Gauss-Newton step (J^T J)^+ J^T r (subtract it from theta), solved on the Jacobi-scaled
    normal matrix (its diagonal 1), least-squares where it is singular (a degenerate direction gets
    no step: the minimum-norm solution, as a least-squares solve on J itself would give)."""
    normal = np.asarray(normal, np.float64)
    diagonal = np.diag(normal)
    scale = np.where(diagonal > 0.0, 1.0 / np.sqrt(np.where(diagonal > 0.0, diagonal, 1.0)), 0.0)
    scaled = normal * np.outer(scale, scale)
    step, *_ = np.linalg.lstsq(scaled, scale * np.asarray(gradient, np.float64), rcond=1e-13)
    return scale * step


class WholeProgram:
    """The fit's problem as one compiled residual function of every frame and its materialized
    Jacobian (F N, P): what jaxopt's solvers need (``solver`` other than "lm"); memory grows with
    values x frames x parameters. Same interface as :class:`PoseByPose`."""

    def __init__(self, residual_fun, jacobian_fun, args):
        from fit.solvers import MaterializedProblem

        self._problem = MaterializedProblem(residual_fun, jacobian_fun, tuple(args))
        self.residual_fun, self.jacobian_fun = residual_fun, jacobian_fun

    @property
    def data(self) -> tuple:
        """The residual function's data arguments (observations, scenes, base centre, camera, sensor)."""
        return self._problem.data

    @property
    def observations(self) -> model.Observations:
        return self._problem.data[0]

    def residuals(self, theta) -> np.ndarray:
        return self._problem.residuals(theta)

    def normal_equations(self, theta):
        return self._problem.normal_equations(theta)

    def predicted(self, theta) -> np.ndarray:
        data = self.observations
        unit = dataclasses.replace(data, weight=jnp.ones_like(data.weight))  # residual = measured - predicted
        difference = np.asarray(self.residual_fun(jnp.asarray(theta), unit, *self.data[1:]),
                                np.float64).reshape(data.signal.shape)
        return np.asarray(data.signal, np.float64) - difference

    def reweighted(self, weight) -> "WholeProgram":
        data = dataclasses.replace(self.observations, weight=jnp.asarray(weight, self.observations.weight.dtype))
        return WholeProgram(self.residual_fun, self.jacobian_fun, (data,) + self.data[1:])
