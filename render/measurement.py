"""The measurement model: what each raw pixel records of a scene.

A pixel at pixel coordinates (x, y) looks along its ray to the receiver
plane. Where the line of sight reaches the receiver it sees the receiver's
outgoing radiance L_out = rho E / pi; where an occluder hides the receiver it
sees the occluder, which is black (radiance 0). The sensor then records

    mu_e = k_c L t a(x, y)

mean photo-electrons (see :mod:`render.sensor`) with the relative
illumination a = cos^4(theta) * F(x, y): the natural falloff of an ideal
lens off the optical axis, times a flat-field map F (1 where absent).

This module is shared by :mod:`data_synth`, which draws noisy frames from it,
and :mod:`fit`, which fits the scene to measured frames through it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from render.camera import PinholeCamera, cos4_falloff, pixel_to_receiver
from render.irradiance import radiance
from render.raytrace import visible
from render.scene import Scene
from render.sensor import Sensor, mean_electrons

Array = jax.Array


def pixel_radiance(scene: Scene, camera: PinholeCamera, x, y) -> tuple[Array, Array]:
    """Radiance seen by pixels [W/(m^2 sr)], and where they see the receiver.

    Args:
        scene: the scene (the light itself is assumed out of the view; see
            :func:`data_synth.capture` for the check).
        camera: the camera.
        x, y: pixel coordinates [px], broadcastable arrays.

    Returns:
        (radiance, seen): L_out where the pixel's line of sight reaches the
        receiver unobstructed, else 0; and the boolean ``seen`` mask.
    """
    _, points, hits = pixel_to_receiver(camera, scene.receiver, x, y)
    points = jnp.where(hits[..., None], points, scene.receiver.origin)  # finite stand-in where the ray misses
    origin = jnp.broadcast_to(camera.position, points.shape)
    seen = hits & visible(scene.occluders, origin, points)
    return jnp.where(seen, radiance(scene, points), 0.0), seen


def radial_flat_field(camera: PinholeCamera, x, y, falloff) -> Array:
    """A smooth vignetting map F = 1 - a (r / r_corner)^2 [1].

    Args:
        camera: the camera (its image centre and corner distance).
        x, y: pixel coordinates [px].
        falloff: a [1], 0 <= a < 1: F is 1 at the image centre and 1 - a at
            the corners.
    """
    nx, ny = camera.resolution
    cx, cy = 0.5 * (nx - 1), 0.5 * (ny - 1)
    corner_squared = cx**2 + cy**2
    return 1.0 - falloff * ((x - cx) ** 2 + (y - cy) ** 2) / corner_squared


def relative_illumination(camera: PinholeCamera, x, y, cos4: bool = True, flat_field=None) -> Array:
    """Relative illumination a = cos^4(theta) F [1] of pixels (1 on the optical axis).

    Args:
        camera: the camera.
        x, y: pixel coordinates [px].
        cos4: include the cos^4 falloff (static switch).
        flat_field: None, or a map F [1] broadcastable to x (e.g. a measured
            flat field, or :func:`radial_flat_field`).
    """
    factor = cos4_falloff(camera, x, y) if cos4 else jnp.ones_like(jnp.asarray(x, dtype=camera.position.dtype))
    return factor if flat_field is None else factor * flat_field


def expected_electrons(scene: Scene, camera: PinholeCamera, sensor: Sensor, x, y, channel, exposure_time,
                       illumination=1.0) -> Array:
    """Mean photo-electrons mu_e = k_c L t a of pixels [e-].

    Args:
        scene, camera, sensor: the set-up.
        x, y: pixel coordinates [px].
        channel: colour-channel index of each pixel (0, 1, 2 = R, G, B).
        exposure_time: t [s].
        illumination: relative illumination a [1] (see
            :func:`relative_illumination`).
    """
    radiance_seen, _ = pixel_radiance(scene, camera, x, y)
    return mean_electrons(sensor, radiance_seen, exposure_time, channel, illumination)
