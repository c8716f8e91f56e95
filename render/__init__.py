"""Pure-JAX physics: irradiance and radiance from area lights on a diffuse receiver.

Units are SI throughout: lengths [m], radiance L [W/(m^2 sr)], irradiance
E [W/m^2], intensity I [W/sr], albedo rho [1]. Every function jits, vmaps
and differentiates; the float dtype follows the inputs.

The measurement model, shared by :mod:`data_synth` and :mod:`fit`:
:mod:`render.camera` (pinhole camera, homographies, cos^4 falloff),
:mod:`render.sensor` (shot and read noise, quantisation, clipping),
:mod:`render.bayer` (colour-filter arrays) and :mod:`render.measurement`
(what each raw pixel records of a scene).
"""

from render.camera import PinholeCamera, look_at
from render.irradiance import (
    DISK_SHADOW_SIDES,
    disk_shadow_error_bound,
    irradiance,
    radiance,
    radiance_from_irradiance,
)
from render.montecarlo import irradiance_mc, irradiance_mc_with_error
from render.coverage import square_overlap
from render.measurement import (FootprintGeometry, footprint_geometry, footprint_radiance, footprint_radiance_from,
                                pixel_radiance, shadow_kink_in_footprint)
from render.psf import gaussian_psf, psf_radius_px
from render.raytrace import segment_visible, visible
from render.sensor import Sensor
from render.scene import (
    BoxOccluder,
    PolygonOccluder,
    DiskLight,
    PointLight,
    PolygonLight,
    QuadOccluder,
    Receiver,
    RectLight,
    Scene,
    albedo_at,
    box_face_normals,
    box_faces,
    box_from_corners,
    default_receiver,
    rect_vertices,
    rectangle_corners,
    receiver_points,
)

__all__ = [
    "irradiance", "disk_shadow_error_bound", "DISK_SHADOW_SIDES", "radiance", "radiance_from_irradiance", "Scene", "RectLight", "DiskLight", "PolygonLight", "PointLight",
    "Receiver", "QuadOccluder", "PolygonOccluder", "BoxOccluder", "box_from_corners", "box_faces",
    "box_face_normals", "default_receiver", "receiver_points", "albedo_at",
    "rect_vertices", "rectangle_corners",
    "irradiance_mc", "irradiance_mc_with_error", "visible", "segment_visible",
    "PinholeCamera", "look_at", "Sensor", "pixel_radiance", "footprint_radiance", "shadow_kink_in_footprint",
    "FootprintGeometry", "footprint_geometry", "footprint_radiance_from",
    "square_overlap",
    "gaussian_psf", "psf_radius_px",
]
