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
(whatever its frame count), and only for the values some frame of it weights,
and memory holds one pose's (N, P) tangents, not the (F N, P) Jacobian. The
rendering runs in chunks of CHUNK values (OCCLUDED_CHUNK with occluders) through one compiled program per fit
structure, shared by every pose (the poses' scenes are its arguments), every
chunk and every capture size or binning: a capture of another shape compiles
nothing new. The contraction runs in float64 in NumPy, also for a float32 model.

Of the footprint model, only the irradiance at the footprints' nodes depends on
theta (the light and the albedo): the camera rays, the nodes' receiver points
and the coverage of patches and silhouettes are computed once per pose
(:meth:`PoseByPose.pose_geometry`, :func:`render.measurement.footprint_geometry`),
and every evaluation renders the irradiance and its tangents at those points
only.

Near an optimum the last Gauss-Newton steps are chord steps: normal equations
at a theta within ``CHORD_SIGMA`` standard errors of the theta whose tangents
are kept render only the radiance (the residuals stay exact) and reuse those
tangents (:meth:`PoseByPose.normal_equations`).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from fit import model
from render import psf
from render.measurement import FootprintGeometry, footprint_geometry, footprint_radiance_from

CHUNK = 2048  # values per call of a compiled chunk program: every capture size runs the same programs
# ... where a pose's scene has occluders: below render.shadow.LEAN_MIN_POINTS nodes per call the shadow
# is the careful kernel's on the penumbra points alone (the fused kernel runs on all of a call's slots
# once one point needs it); measured on the 320 x 240 blocker capture's warm fit: 1.37 s against 1.63 s
# at 2048 (2.30 s at 4096); the unoccluded 1024 x 1024 capture's: 9.3 s against 7.6 s at 2048.
OCCLUDED_CHUNK = 1024
CANONICAL_RESOLUTION = 8192  # px: the chunk programs see every camera as one of this resolution (see canonical_view)
MEMO_SIZE = 2  # radiances of every value a problem keeps, by theta (the outlier loop asks twice at one theta)
# [standard errors]: normal equations at a theta this close to where the kept tangents were rendered reuse
# them (the chord method: the residuals exact at theta, the Jacobian from that nearby point); see
# PoseByPose.normal_equations. 0: every theta renders its own.
CHORD_SIGMA = 0.1
_PROGRAMS: dict = {}


def canonical_view(camera, homography=None, dtype=jnp.float64):
    """(camera', (dx, dy), homography'): the same rays from a camera of resolution
    CANONICAL_RESOLUTION^2, whose pixel (x + dx, y + dy) is the given camera's pixel (x, y).

    A pinhole camera's resolution is static in its pytree (a compiled program is specialised to
    it), while its rays depend only on (x - c_x) / f_x with f_x = f n_x / w and c_x = (n_x - 1) / 2.
    Widening the sensor with the resolution (w' = w R / n_x) keeps f_x, and the principal point
    moves by d_x = (R - n_x) / 2: a translation, exact in floating point for the half-integer
    shifts. Footprints keep their width in pixels. A fiducial homography (pixel -> receiver) is
    composed with the inverse shift. A camera wider than R is returned as it is, and so is every
    camera of a float32 model: coordinates near R / 2 would carry float32's 5e-4 px spacing there.
    """
    nx, ny = camera.resolution
    if max(nx, ny) > CANONICAL_RESOLUTION or jnp.dtype(dtype) != jnp.float64:
        return camera, (0.0, 0.0), homography
    r = CANONICAL_RESOLUTION
    sensor = camera.sensor_size * jnp.asarray([r / nx, r / ny], camera.sensor_size.dtype)
    wide = dataclasses.replace(camera, sensor_size=sensor, resolution=(r, r))
    shift = (0.5 * (r - nx), 0.5 * (r - ny))
    if homography is not None:
        back = jnp.asarray([[1.0, 0.0, -shift[0]], [0.0, 1.0, -shift[1]], [0.0, 0.0, 1.0]], homography.dtype)
        homography = homography @ back
    return wide, shift, homography


def programs(layout: model.ParameterLayout, mapping: str, measurement: model.Measurement):
    """(geometry, radiance, tangents), jitted, of one chunk of values (CHUNK, or OCCLUDED_CHUNK) of one pose, compiled
    once per structure (the free parameters, the pixel mapping, the measurement kind and node
    order; and the scene's pytree structure, its dtype), shared by every pose, every chunk and every
    capture size and binning.

    The footprint model splits in two (:func:`render.measurement.footprint_geometry`): what does
    not depend on theta (the nodes' receiver points, the coefficients that turn their irradiance and
    the albedos into the footprint mean: the camera rays, the patches' and silhouettes' coverage),
    ``geometry(scene, camera, x, y, st, homography, width_px, shape)`` -> (points, coefficients, valid),
    computed once per pose; and the rest, per evaluation: ``radiance(theta, scene, base_center,
    points, coefficients)`` -> L (CHUNK,) and ``tangents(...)`` -> (L, dL/dtheta (CHUNK, P)), before
    any PSF, which render only the irradiance at the nodes. ``shape``: None, or the footprints'
    shapes (CHUNK, 2, 2) of a distorting lens (another structure: compiled apart).

    The centre model has no geometry program (None): ``radiance(theta, scene, base_center, camera,
    x, y, st, homography, width_px)`` renders the values' rays themselves.

    The free parameters are the light's (emission, size, radius, position) and the receiver's
    albedo (:func:`fit.model.apply`): nothing the geometry depends on."""
    key = (layout.names, tuple(sorted((k, (s.start, s.stop)) for k, s in layout.slices.items())), layout.point,
           mapping, measurement.kind, measurement.order)
    if key not in _PROGRAMS:
        footprint = measurement.kind == "footprint"

        def view(fitted, per_value):
            """The radiance the chunk's values see in the fitted scene."""
            if footprint:
                points, coefficients = per_value
                return footprint_radiance_from(FootprintGeometry(points, coefficients, None), fitted)
            camera, x, y, st, homography, width_px = per_value
            return model.value_radiance(fitted, camera, x, y, st, homography, mapping, measurement.kind,
                                        measurement.order, width_px)

        def radiance(theta, scene, base_center, *per_value):
            theta = theta.astype(base_center.dtype)  # the solver's float64 theta in a float32 model
            return view(model.apply(theta, layout, scene, base_center), per_value)

        emission, albedo, geometric = linear_columns(layout)

        def tangents(theta, scene, base_center, *per_value):
            theta = theta.astype(base_center.dtype)

            def seen(t):  # (L, B): B = L with the receiver's albedo 1 and its patches' 0 (dL / d rho)
                fitted = model.apply(t, layout, scene, base_center)
                receiver = fitted.receiver
                albedos = jnp.stack([receiver.albedo, jnp.ones_like(receiver.albedo)])
                patches = jnp.stack([receiver.patch_albedos, jnp.zeros_like(receiver.patch_albedos)])

                def with_albedos(rho, patch_rho):
                    painted = dataclasses.replace(receiver, albedo=rho, patch_albedos=patch_rho)
                    return view(dataclasses.replace(fitted, receiver=painted), per_value)

                # the irradiance does not depend on the albedos: vmap leaves it unbatched (computed once)
                return jax.vmap(with_albedos)(albedos, patches)

            if geometric:
                basis = jnp.eye(theta.shape[0], dtype=theta.dtype)[np.asarray(geometric)]
                # the primal does not depend on the direction: vmap leaves it unbatched (computed once)
                value, derivative = jax.vmap(lambda d: jax.jvp(seen, (theta,), (d,)), out_axes=(None, 2))(basis)
            else:
                value = seen(theta)
                derivative = jnp.zeros(value.shape + (0,), value.dtype)
            columns = [None] * theta.shape[0]
            for j, i in enumerate(geometric):
                columns[i] = derivative[0, :, j]
            if emission is not None:  # L is proportional to the emission, fitted as its log
                columns[emission] = value[0]
            if albedo is not None:  # L = rho B + (the patches' part), rho the logistic of theta
                rho = jax.nn.sigmoid(theta[albedo])
                columns[albedo] = value[1] * (rho * (1.0 - rho))
            return value[0], jnp.stack(columns, axis=1)

        geometry = None
        if footprint:
            def geometry(scene, camera, x, y, homography, width_px, shape=None):
                g = footprint_geometry(scene, camera, x, y, width_px, measurement.order,
                                       None if mapping == "camera" else homography, shape)
                return g.points, g.coefficients, g.valid

            geometry = jax.jit(geometry)
        _PROGRAMS[key] = (geometry, jax.jit(radiance), jax.jit(tangents))
    return _PROGRAMS[key]


def linear_columns(layout: model.ParameterLayout) -> tuple:
    """(emission index, albedo index, geometric indices) of theta's entries.

    The radiance a value sees is proportional to the light's emission (radiance, or the point
    model's intensity; fitted as logs, so its column of dL/dtheta is L itself) and linear in the
    albedos (L = rho B + the patches' part, B the radiance with the receiver's albedo 1 and the
    patches' 0; fitted as a logit: rho (1 - rho) B). Only the geometric entries (size, radius,
    position) need forward-mode tangents through the renderer."""
    emission = albedo = None
    geometric = []
    for name in layout.names:
        indices = range(layout.slices[name].start, layout.slices[name].stop)
        if name in ("radiance", "intensity"):
            emission = indices[0]
        elif name == "albedo":
            albedo = indices[0]
        else:
            geometric.extend(indices)
    return emission, albedo, tuple(geometric)


@functools.partial(jax.jit, static_argnames=("margin",))
def _blurred(image, sigma_px, margin: int):
    """The PSF of :func:`render.psf.gaussian_psf` on one padded image (H, W) -> (ny, nx) flattened."""
    return psf.gaussian_psf(image, sigma_px, margin).reshape(-1)


def by_chunks(function, count: int, per_value: tuple, chunk: int = CHUNK):
    """Concatenated outputs of ``function(*per_value_chunk)`` over fixed-size chunks of ``count``
    values; each array of ``per_value`` has the values on axis 0 and is padded with its last value,
    so that the compiled function sees one shape whatever the count. Outputs: arrays or tuples of
    arrays with the values on axis 0 (NumPy, cut to ``count``)."""
    if count == 0:
        empty = function(*[np.repeat(a[:1] if len(a) else np.zeros((1,) + a.shape[1:], a.dtype), chunk, axis=0)
                           for a in per_value])
        if isinstance(empty, tuple):
            return tuple(np.asarray(e)[:0] for e in empty)
        return np.asarray(empty)[:0]
    outputs = []
    for start in range(0, count, chunk):
        stop = min(start + chunk, count)
        pieces = []
        for array in per_value:
            piece = array[start:stop]
            if stop - start < chunk:
                piece = np.concatenate([piece, np.repeat(piece[-1:], chunk - (stop - start), axis=0)])
            pieces.append(piece)
        outputs.append(function(*pieces))
    if isinstance(outputs[0], tuple):
        return tuple(np.concatenate([np.asarray(o[k]) for o in outputs])[:count] for k in range(len(outputs[0])))
    return np.concatenate([np.asarray(o) for o in outputs])[:count]


def map_values(capture, p: int, function, coordinates=None) -> np.ndarray:
    """``function(camera, x, y, homography, shape)`` over every value of pose p of a capture,
    (ny, nx): in fixed chunks, on the canonical view of its camera (:func:`canonical_view`;
    homography None with the camera mapping), so that captures of any size share its compilation.
    x, y are the values' centres in the ideal image and ``shape`` their footprints' shapes
    (CHUNK, 2, 2) with a lens distortion, else None (:meth:`fit.capture_file.Capture.ideal_values`).
    ``coordinates``: sensor (x, y) [px] arrays (ny, nx) in place of the values' own centres."""
    homographies = capture.homographies
    camera, (dx, dy), homography = canonical_view(
        capture.camera, None if homographies is None else jnp.asarray(homographies[p]))
    x, y, footprint = capture.ideal_values(*(() if coordinates is None else coordinates))
    size = np.shape(x)
    per_value = (np.ravel(x) + dx, np.ravel(y) + dy) + (() if footprint is None else (footprint.reshape(-1, 2, 2),))

    def call(xs, ys, shape=None):
        return function(camera, jnp.asarray(xs), jnp.asarray(ys), homography, None if shape is None else jnp.asarray(shape))

    return by_chunks(call, int(np.size(x)), per_value).reshape(size)


@dataclasses.dataclass
class PoseByPose:
    """The whitened least-squares problem of a fit, evaluated pose by pose in fixed-size chunks (see
    the module docstring). A residual or normal-equation evaluation renders only the values some
    frame of the pose weights (all of them, and the PSF's margin, where a PSF blurs them);
    :meth:`predicted` renders every value.

    Attributes:
        layout, mapping, measurement: the fit's structure.
        data: the observations (their weights are the problem's; :meth:`reweighted` replaces them).
        scenes, base_center, camera, sensor: the model's fixed inputs (in the model's dtype).
        frame_pose: each frame's pose index.
        progress: optional callable(done, total) after each pose of an evaluation.
        memo: ``"radiances"``: the radiances of every value at the last few theta (:meth:`radiance`);
            ``"tangents"``: their tangents at ``"tangents_at"``, the last theta of a normal-equation
            evaluation; shared with the problem's reweighted copies (neither depends on the weights).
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
    memo: dict = dataclasses.field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        self._geometry, self._radiance, self._tangents = programs(self.layout, self.mapping, self.measurement)
        self._geometries = {}  # pose -> its values' footprint geometry (points, coefficients, valid), NumPy
        self._chunk = OCCLUDED_CHUNK if any(scene.occluders for scene in self.scenes) else CHUNK
        self._width = jnp.asarray(self.measurement.width_px, self.data.x.dtype)
        self._camera, self._shift, _ = canonical_view(self.camera, dtype=self.data.x.dtype)
        self._poses = sorted(set(self.frame_pose))
        self._frames = {p: [f for f, q in enumerate(self.frame_pose) if q == p] for p in self._poses}
        self._dtype = self.data.x.dtype
        self._response = np.asarray(self.data.response, np.float64) / float(self.sensor.gain)  # c_n
        self._exposure = np.asarray(self.data.exposure, np.float64)
        self._weight = np.asarray(self.data.weight, np.float64)
        self._scale = self._weight * self._response[None, :] * self._exposure[:, None]  # a_fn [1 / (W m^-2 sr^-1)]
        self._weights_squared = {}  # pose p -> A_p, sum over its frames of a_fn^2 (N,)
        self._weighted = (None, {})  # (theta, pose -> the weighted values' radiance): see radiance()
        fiducial_footprints = self.mapping == "fiducials" and self.measurement.kind == "footprint"
        self._homography = {p: (canonical_view(self.camera, self.data.homographies[p], self._dtype)[2]
                                if fiducial_footprints else jnp.eye(3, dtype=self._dtype)) for p in self._poses}
        self._whitened_signal = self._weight * np.asarray(self.data.signal, np.float64)  # b_fn
        self._psf = self.measurement.kind == "footprint" and self.measurement.psf_sigma_px > 0.0
        x, y = np.asarray(self.data.x), np.asarray(self.data.y)
        self._count = x.size
        if self._psf:
            self._coordinates = (np.asarray(self.data.psf_x), np.asarray(self.data.psf_y))
            shape = self.data.psf_footprint_shape
        else:
            self._coordinates = (x, y)
            shape = self.data.footprint_shape
        self._footprint_shape = None if shape is None else np.asarray(shape)
        # the values each pose's residuals need: those a frame of the pose weights (with a PSF, all)
        self._rendered = {p: (np.arange(self._coordinates[0].size) if self._psf
                              else np.flatnonzero((self._weight[self._frames[p]] > 0).any(axis=0)))
                          for p in self._poses}

    @property
    def size(self) -> int:
        return self.layout.size

    @property
    def observations(self) -> model.Observations:
        return self.data

    def reweighted(self, weight) -> "PoseByPose":
        """The same problem with other weights 1 / sigma (F, N)."""
        data = dataclasses.replace(self.data, weight=jnp.asarray(weight, self.data.weight.dtype))
        other = dataclasses.replace(self, data=data)
        other._geometries = self._geometries  # the geometry does not depend on the weights either
        return other

    def _inputs(self, p: int, index) -> tuple:
        """Per-value inputs (x, y, receiver (s, t)[, footprint shape]) of the values ``index`` of pose
        p, in the model dtype."""
        x, y = self._coordinates
        x, y = x + self._shift[0], y + self._shift[1]
        st = self.data.receiver_st
        if self.mapping == "fiducials" and self.measurement.kind == "center":
            st = np.asarray(st[p])[index]
        else:
            st = np.zeros((index.size, 2))
        inputs = (x[index].astype(self._dtype), y[index].astype(self._dtype), st.astype(self._dtype))
        if self._footprint_shape is not None:
            inputs = inputs + (self._footprint_shape[index].astype(self._dtype),)
        return inputs

    def _pose_call(self, program, theta, p: int, index):
        theta = jnp.asarray(theta)
        scene = self.scenes[p]
        if self._geometry is None:  # the centre model: the values' rays
            homography = self._homography[p]

            def call(x, y, st):
                return program(theta, scene, self.base_center, self._camera, jnp.asarray(x), jnp.asarray(y),
                               jnp.asarray(st), homography, self._width)

            return by_chunks(call, index.size, self._inputs(p, index)[:3], self._chunk)
        points, coefficients = self.pose_geometry(p)

        def call(points, coefficients):
            return program(theta, scene, self.base_center, jnp.asarray(points), jnp.asarray(coefficients))

        if index.size < points.shape[0]:  # (index is sorted and unique: all of them is every value, in order)
            points, coefficients = points[index], coefficients[index]
        return by_chunks(call, index.size, (points, coefficients), self._chunk)

    def pose_geometry(self, p: int) -> tuple[np.ndarray, np.ndarray]:
        """(points (M, n, n, 3) [m], coefficients (M, S, n, n) [1/sr]) of every value of pose p (with a
        PSF, of its padded grid): the footprint model's part that theta does not change
        (:func:`render.measurement.footprint_geometry`), computed on first use and kept (also by
        the problem's reweighted copies)."""
        return self._pose_geometry(p)[:2]

    def pose_valid(self, p: int) -> np.ndarray:
        """(M,) bool: the values of pose p (with a PSF, of its padded grid) whose footprint the model
        treats exactly (``valid`` of :func:`render.measurement.footprint_geometry`), from the kept
        geometry; every value for the centre model."""
        if self._geometry is None:
            return np.ones(self._coordinates[0].size, bool)
        return self._pose_geometry(p)[2]

    def _pose_geometry(self, p: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if p not in self._geometries:
            homography = self._homography[p]
            scene = self.scenes[p]

            def call(x, y, st, shape=None):
                return self._geometry(scene, self._camera, jnp.asarray(x), jnp.asarray(y), homography, self._width,
                                      None if shape is None else jnp.asarray(shape))

            everything = np.arange(self._coordinates[0].size)
            self._geometries[p] = by_chunks(call, everything.size, self._inputs(p, everything), self._chunk)
        return self._geometries[p]

    def _seen(self, theta, p: int, everything: bool, tangents: bool):
        """(L (N,), dL (N, P) or None) of pose p, float64: the PSF applied; values not rendered are 0."""
        index = np.arange(self._coordinates[0].size) if everything or self._psf else self._rendered[p]
        out = self._pose_call(self._tangents if tangents else self._radiance, theta, p, index)
        value, derivative = out if tangents else (out, None)
        if self._psf:
            margin = model.psf_radius_px(self.measurement.psf_sigma_px)
            ny, nx = self.measurement.grid
            shape = (ny + 2 * margin, nx + 2 * margin)
            sigma = self.measurement.psf_sigma_px

            def blur(image):
                return np.asarray(_blurred(jnp.asarray(image.reshape(shape)), sigma, margin), np.float64)

            value = blur(value)
            if derivative is not None:
                derivative = np.stack([blur(derivative[:, k]) for k in range(derivative.shape[1])], axis=1)
            return value, derivative
        full = np.zeros(self._count)
        full[index] = value
        if derivative is None:
            return full, None
        full_derivative = np.zeros((self._count, derivative.shape[1]))
        full_derivative[index] = derivative
        return full, full_derivative

    def radiance(self, theta, everything: bool = True) -> dict:
        """pose -> L (N,) [W/(m^2 sr)], float64 (``everything=False``: the weighted values, others 0 or,
        where every value's radiance at theta is kept, theirs; kept for the last theta by this problem
        alone (its weights say which values it holds), for the chord step of :meth:`normal_equations`
        at the same theta)."""
        key = np.asarray(theta, np.float64).tobytes()
        out = {}
        for k, p in enumerate(self._poses):
            out[p] = self._pose_radiance(theta, key, p, everything)
            self._report(k)
        return out

    def _pose_radiance(self, theta, key: bytes, p: int, everything: bool) -> np.ndarray:
        """Pose p's radiance at theta (``key``, its bytes) as :meth:`radiance` gives it: kept, or
        rendered and kept (every value's in ``memo``, the weighted values' on this problem alone)."""
        kept = self.memo.get("radiances", {}).get(key, {})
        weighted = self._weighted[1] if self._weighted[0] == key else {}
        if p in kept:
            return kept[p]
        if not everything and p in weighted:
            return weighted[p]
        value = self._seen(theta, p, everything, tangents=False)[0]
        if everything:
            self._remember(key, p, value)
        else:
            self._weighted = (key, {**weighted, p: value})
        return value

    def _remember(self, key: bytes, p: int, value) -> None:
        """Keep pose p's radiance of every value at the theta of ``key`` (the last MEMO_SIZE thetas)."""
        radiances = self.memo.setdefault("radiances", {})
        if key not in radiances:
            while len(radiances) >= MEMO_SIZE:
                radiances.pop(next(iter(radiances)))
            radiances[key] = {}
        radiances[key][p] = value

    def _tangents_at(self, theta, p: int):
        """(L (N,), dL (N, P)) of every value of pose p at theta, float64: rendered, or kept from the
        last theta they were rendered at. They do not depend on the weights, so that a reweighted
        copy of the problem (the outlier loop's next round, which starts where the last one ended)
        contracts them with its own weights without rendering them again. Kept in ``memo``, which
        a problem with other inputs (:meth:`with_homographies`) does not share."""
        key = np.asarray(theta, np.float64).tobytes()
        if self.memo.get("tangents_at") != key:
            self.memo["tangents_at"], self.memo["tangents"] = key, {}
        kept = self.memo["tangents"]
        if p not in kept:
            kept[p] = self._seen(theta, p, everything=True, tangents=True)
        return kept[p]

    def predicted(self, theta, with_tangents: bool = False) -> np.ndarray:
        """Predicted black-subtracted DN of every value and frame, masked ones too, (F, N).

        ``with_tangents``: where this theta's radiances are not known yet, render them with their
        tangents (:meth:`_tangents_at`, kept), for a normal-equation evaluation at the same theta
        that follows (the outlier loop's refit): one rendering of the values instead of two."""
        if with_tangents:
            key = np.asarray(theta, np.float64).tobytes()
            known = self.memo.get("radiances", {}).get(key, {})
            for p in self._poses:
                if p not in known:
                    self._remember(key, p, self._tangents_at(theta, p)[0])
        seen = self.radiance(theta)
        return np.stack([self._response * self._exposure[f] * seen[p] for f, p in enumerate(self.frame_pose)])

    def residuals(self, theta) -> np.ndarray:
        """Whitened residuals (measured - predicted) / sigma, masked values 0, flattened (F N,), float64."""
        seen = self.radiance(theta, everything=False)
        return np.stack([self._whitened_signal[f] - self._scale[f] * seen[p]
                         for f, p in enumerate(self.frame_pose)]).ravel()

    def normal_equations(self, theta):
        """(J^T J (P, P), J^T r (P,), residuals (F N,)) at theta, float64; J = d residuals / d theta.

        The residuals are always theta's own. J is too, unless the tangents kept from the last
        rendering (:meth:`_tangents_at`, at theta_J) lie within ``CHORD_SIGMA`` standard errors of
        theta (per parameter, from their own J^T J with this problem's weights): then theta renders
        only its radiance and J is theta_J's (the chord method, as the last Gauss-Newton steps near
        an optimum take them). The optimum J(theta_J)^T r(theta) = 0 then differs from the exact one
        by about |J(theta_J) - J(theta)| / |J| standard errors, the Jacobian's relative change over
        a tenth of a standard error. Measured on the blocker capture of
        tests/fit/test_coarse_to_fine.py: optima within 9e-5 standard errors of those of exact
        Jacobians (the convergence test's tolerance is 1e-3), standard errors within 6e-5, and the
        exact Gauss-Newton step left at the optimum within the strict tolerance."""
        reuse = self._tangents_near(theta)
        normal = np.zeros((self.size, self.size))
        gradient = np.zeros(self.size)
        residuals = np.empty(self._weight.shape)
        for k, p in enumerate(self._poses):
            pose_normal, pose_gradient, residuals[self._frames[p]] = self.pose_normal_equations(theta, p, reuse)
            normal += pose_normal
            gradient += pose_gradient
            self._report(k)
        return normal, gradient, residuals.ravel()

    def _tangents_near(self, theta) -> bool:
        """The kept tangents (every pose's) were rendered at another theta within ``CHORD_SIGMA``
        standard errors of this one (see :meth:`normal_equations`)."""
        at, kept = self.memo.get("tangents_at"), self.memo.get("tangents", {})
        if CHORD_SIGMA <= 0 or at is None or at == np.asarray(theta, np.float64).tobytes() \
                or any(p not in kept for p in self._poses):
            return False
        normal = sum(self._curvature(p, kept[p][1]) for p in self._poses)
        if not np.all(np.isfinite(normal)):
            return False
        sigma = np.sqrt(np.maximum(np.diag(np.linalg.pinv(normal)), 0.0))
        return bool(np.all(np.abs(np.asarray(theta, np.float64) - np.frombuffer(at)) <= CHORD_SIGMA * sigma))

    def _curvature(self, p: int, derivative) -> np.ndarray:
        """dL_p^T diag(A_p) dL_p (P, P): pose p's share of J^T J with this problem's weights."""
        if p not in self._weights_squared:
            self._weights_squared[p] = np.sum(self._scale[self._frames[p]] ** 2, axis=0)  # A_p
        return derivative.T @ (self._weights_squared[p][:, None] * derivative)

    def pose_normal_equations(self, theta, p: int, reuse_tangents: bool = False):
        """Pose p's share of :meth:`normal_equations`: (J_p^T J_p (P, P), J_p^T r_p (P,), its frames'
        residuals (F_p, N)), float64. ``reuse_tangents``: J_p from the kept tangents (the chord
        step of :meth:`normal_equations`), the radiance rendered at theta."""
        # every value, masked ones too (a few more than the residuals need): the prediction at this
        # theta, which the outlier test and the reweighting ask for next, is then known
        key = np.asarray(theta, np.float64).tobytes()
        if reuse_tangents:  # the weighted values' radiance suffices (the residuals of the others are 0)
            derivative = self.memo["tangents"][p][1]
            value = self._pose_radiance(theta, key, p, everything=False)
        else:
            value, derivative = self._tangents_at(theta, p)
            self._remember(key, p, value)
        frames = self._frames[p]
        scale = self._scale[frames]
        residuals = self._whitened_signal[frames] - scale * value
        normal = self._curvature(p, derivative)
        gradient = -(derivative.T @ np.sum(scale * residuals, axis=0))  # -dL^T U_p
        return normal, gradient, residuals

    def with_homographies(self, homographies) -> "PoseByPose":
        """The same problem with other fiducial homographies (pixel -> receiver, (P, 3, 3)); its own memo."""
        data = dataclasses.replace(self.data, homographies=jnp.asarray(homographies, self.data.x.dtype))
        return dataclasses.replace(self, data=data, memo={})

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

    def predicted(self, theta, with_tangents: bool = False) -> np.ndarray:
        """Predicted signal (F, N); ``with_tangents`` is :class:`PoseByPose`'s hint, of no use here."""
        data = self.observations
        unit = dataclasses.replace(data, weight=jnp.ones_like(data.weight))  # residual = measured - predicted
        difference = np.asarray(self.residual_fun(jnp.asarray(theta), unit, *self.data[1:]),
                                np.float64).reshape(data.signal.shape)
        return np.asarray(data.signal, np.float64) - difference

    def reweighted(self, weight) -> "WholeProgram":
        data = dataclasses.replace(self.observations, weight=jnp.asarray(weight, self.observations.weight.dtype))
        return WholeProgram(self.residual_fun, self.jacobian_fun, (data,) + self.data[1:])
