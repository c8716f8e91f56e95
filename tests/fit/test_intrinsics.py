"""The focal length in pixels from markers' homographies (Zhang's constraints) against known cameras."""

from __future__ import annotations

import numpy as np
import pytest

from fit.intrinsics import IntrinsicsError, focal_from_homographies
from formats.scene_file import scene_from_dict
from render.camera import intrinsic_matrix, look_at, receiver_homography

RECEIVER = scene_from_dict({"light": {"shape": "point", "position": [0.0, 0.0, 1.0], "intensity": 1.0},
                            "receiver": {"albedo": 0.5}})[0].receiver


def _homography(position, target, focal_m, resolution=(640, 480), pitch=3e-6):
    camera = look_at(position, target, [0.0, 0.0, 1.0], focal_m, [resolution[0] * pitch, resolution[1] * pitch],
                     resolution)
    return np.asarray(receiver_homography(camera, RECEIVER), np.float64), float(intrinsic_matrix(camera)[0, 0])


@pytest.mark.parametrize("position", [[0.0, -1.2, 1.4], [0.5, -2.0, 1.0], [-1.0, -0.3, 2.0], [0.2, -3.0, 0.6]])
@pytest.mark.parametrize("focal_m", [2e-3, 8e-3])
def test_exact_homographies_give_the_focal_length(position, focal_m):
    h, fx = _homography(position, [0.0, 0.2, 0.0], focal_m)
    estimate = focal_from_homographies([h], (319.5, 239.5), image_size_px=(640, 480))
    assert estimate.focal_px == pytest.approx(fx, rel=1e-9)
    assert np.isnan(estimate.standard_error_px)  # no covariance given


def test_two_poses_combine():
    h1, fx = _homography([0.0, -1.2, 1.4], [0.0, 0.2, 0.0], 4e-3)
    h2, _ = _homography([0.8, -1.0, 1.0], [0.0, 0.0, 0.0], 4e-3)
    estimate = focal_from_homographies([h1, h2], (319.5, 239.5), [np.zeros((8, 8))] * 2, (640, 480))
    assert estimate.focal_px == pytest.approx(fx, rel=1e-9) and estimate.poses == 2
    assert estimate.standard_error_px == 0.0


def test_a_receiver_facing_the_camera_is_refused():
    camera = look_at([0.0, 0.0, 2.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], 4e-3, [1.92e-3, 1.44e-3], (640, 480))
    h = np.asarray(receiver_homography(camera, RECEIVER), np.float64)  # looking straight down: no perspective
    with pytest.raises(IntrinsicsError, match="do not determine the focal length"):
        focal_from_homographies([h], (319.5, 239.5), image_size_px=(640, 480))
