"""Synthetic captures for the fitting tests, written through data_synth and DNG.

The frames are rendered by the supersampled path (each pixel the average of the centre-ray
radiance over 4 x 4 midpoints, 32 x 32 jittered samples where the pixel holds an edge), a more
faithful and independent path than the fit's footprint model. Every fit in tests/fit shares one structure (4 frames of 96 x 64 px, free
radiance, size, albedo and light position), so its solver compiles once
per test process.
"""

from __future__ import annotations

import copy
import dataclasses

import jax.numpy as jnp
import numpy as np

from data_synth.capture import illumination_map, pose_electron_rate, prepare, prnu_gain, write_capture
from data_synth.plan import plan_from_dict
from render.bayer import cfa_channels
from formats.scene_file import scene_from_dict

NX, NY = 96, 64  # px
PITCH = 4.8e-6  # m
FREE = ("radiance", "size", "albedo", "position")
SCENE = {
    "light": {"shape": "rect", "center": [0.0, 0.0, 1.0], "normal": [0.0, 0.0, -1.0], "u_axis": [1.0, 0.0, 0.0],
              "size": [0.5, 0.5], "radiance": 100.0},
    "receiver": {"albedo": 0.8, "patches": [{"center": [0.0, 0.0], "size": [0.2, 0.2], "albedo": 0.95}]},
}
PLAN = {
    "camera": {"position": [0.0, -2.0, 1.2], "look_at": [0.0, 0.2, 0.0], "up": [0.0, 0.0, 1.0],
               "focal_length_m": 0.75e-3, "sensor_size_m": [NX * PITCH, NY * PITCH], "resolution": [NX, NY]},
    "exposures_s": [0.001, 0.002, 0.004, 0.008],
    "hot_pixel_fraction": 0.001,
    "fiducials_st_m": [[-0.4, -0.3], [0.4, -0.3], [0.4, 0.5], [-0.4, 0.5]],
    # Pixels integrate over their square (data_synth.realistic), not the fit's own model.
    "rendering": {"path": "supersampled", "smooth_samples": 4, "edge_samples": 32},
}


def write(directory, seed=0, scene=None, plan=None):
    """Synthesise a capture of ``scene`` (default SCENE) with ``plan`` (default PLAN) into ``directory``."""
    scene_dict = copy.deepcopy(SCENE if scene is None else scene)
    plan_dict = copy.deepcopy(PLAN if plan is None else plan)
    built, _ = scene_from_dict(scene_dict)
    setup = prepare(built, plan_from_dict(plan_dict))
    return write_capture(directory, setup, seed=seed, plan_data=plan_dict, force=True)


def noise_free(capture, seed=0, scene=None, plan=None):
    """The loaded ``capture`` (written by :func:`write` with these arguments) with every unclipped value
    replaced by its expected black-subtracted DN: the same rendering (the same jittered samples, PSF
    and PRNU map as the seed's frames) without shot, read or quantisation noise, and without dark
    signal (the loader masks the hot pixels and subtracts the dark level). Fitting it measures the
    fit's systematic error against the synthesis path alone (an Asimov data set)."""
    built, _ = scene_from_dict(copy.deepcopy(SCENE if scene is None else scene))
    setup = prepare(built, plan_from_dict(copy.deepcopy(PLAN if plan is None else plan)))
    nx, ny = setup.camera.resolution
    channel = jnp.asarray(cfa_channels(setup.plan.sensor.cfa_pattern, (ny, nx)))
    illumination, _ = illumination_map(setup)
    gain = prnu_gain(setup, seed)
    gain_e_per_dn = float(setup.plan.sensor.gain_e_per_dn)
    rates = {}
    expected = []
    for frame in setup.frames:
        if frame.pose not in rates:
            rate, _ = pose_electron_rate(setup, frame.pose, seed, channel, illumination)
            rates[frame.pose] = rate * (1.0 if gain is None else gain)
        expected.append(rates[frame.pose] * frame.exposure_time_s / gain_e_per_dn)
    return dataclasses.replace(capture, signal=np.where(capture.clipped, capture.signal, np.stack(expected)))
