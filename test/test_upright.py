# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of turned cameras: the roll against the map's up, the image turn and the way back."""

from liteloc_ros.camera import Camera
from liteloc_ros.geometry import make_pose
from liteloc_ros.localization.upright import (MIN_UP_TILT_DEG, roll_deg, rz, turn_back,
                                              turn_image, turn_pixels, up_roll)
import numpy as np
import pytest

CAM = Camera.pinhole(64, 48, 50.0, 52.0, 30.5, 25.0)
UP = np.array([0.0, 0.0, 1.0])               # the world's up: z


def _upright_pose(yaw_deg=30.0):
    """Return a camera looking horizontally with its image's -v axis along the world's up."""
    a = np.deg2rad(yaw_deg)
    forward = np.array([np.cos(a), np.sin(a), 0.0])
    down = -UP
    right = np.cross(down, forward)
    R_wc = np.stack([right, down, forward], axis=1)
    return make_pose(R_wc.T, -R_wc.T @ np.array([0.3, -0.2, 1.1]))


@pytest.mark.parametrize('roll', [0.0, 20.0, -45.0, 90.0, 179.0])
def test_roll_is_the_turn_that_uprights_the_camera(roll):
    T = _upright_pose()
    rolled = turn_back(T, roll)            # the camera rolled by -roll about its axis
    assert roll_deg(T, UP) == pytest.approx(0.0, abs=1e-9)
    turn = roll_deg(rolled, UP)
    # turning the rolled camera by its roll gives the upright one back
    upright = make_pose(rz(turn), np.zeros(3)) @ rolled
    np.testing.assert_allclose(upright, T, atol=1e-9)
    assert turn == pytest.approx(roll, abs=1e-9)


@pytest.mark.parametrize('roll', [0.0, 30.0, -120.0])
def test_measured_up_gives_the_pose_s_roll(roll):
    T = turn_back(_upright_pose(40.0), roll)
    up_cam = T[:3, :3] @ UP
    assert up_roll(3.7 * up_cam) == pytest.approx(roll_deg(T, UP), abs=1e-9)
    assert up_roll(up_cam) == pytest.approx(roll, abs=1e-9)
    # a camera looking (almost) straight up has no upright
    tilt = np.radians(MIN_UP_TILT_DEG - 1.0)
    assert up_roll([np.sin(tilt), 0.0, -np.cos(tilt)]) is None
    for bad in ([0.0, 0.0, 0.0], [1.0, np.nan, 0.0], [1.0, 0.0]):
        with pytest.raises(ValueError, match='up'):
            up_roll(bad)


def test_turn_back_undoes_the_turn_and_keeps_the_centre():
    T = _upright_pose(-70.0)
    turned = make_pose(rz(33.0), np.zeros(3)) @ T
    np.testing.assert_allclose(turn_back(turned, 33.0), T, atol=1e-12)
    c = -T[:3, :3].T @ T[:3, 3]
    c2 = -turned[:3, :3].T @ turned[:3, 3]
    np.testing.assert_allclose(c, c2, atol=1e-12)


def test_turned_image_is_the_turned_camera_s_view():
    # a bright dot seen by the original camera lands where the turned camera projects it
    X = np.array([0.21, -0.13, 1.0])            # a point in the original camera's frame
    uv = CAM.K @ X
    uv = uv[:2] / uv[2]
    img = np.zeros((CAM.height, CAM.width, 3), np.uint8)
    u, v = np.floor(uv).astype(int)             # the pixel whose area holds the point
    img[v - 1:v + 2, u - 1:u + 2] = 255
    turned = turn_image(img, CAM, 40.0)
    X2 = rz(40.0) @ X                           # the same point in the turned camera
    uv2 = CAM.K @ X2
    uv2 = uv2[:2] / uv2[2]
    ys, xs = np.nonzero(turned[..., 0] > 64)
    w = turned[ys, xs, 0].astype(float)
    centroid = np.array([np.average(xs, weights=w), np.average(ys, weights=w)]) + 0.5
    centre = np.array([u, v, 0.0]) + 0.5         # the dot's centroid, in K's convention
    moved = CAM.K @ rz(40.0) @ np.linalg.solve(CAM.K, centre + [0, 0, 0.5])
    np.testing.assert_allclose(centroid, moved[:2] / moved[2], atol=0.15)
    # and its pixels map back onto the original ones
    np.testing.assert_allclose(turn_pixels(uv2[None], CAM, 40.0)[0], uv, atol=1e-9)
    assert turn_pixels(None, CAM, 40.0) is None
