# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Turned cameras: a query image turned about its optical axis, and its pose turned back.

The descriptors are not invariant to roll, so a query is described upright: its image is
warped by the homography ``K Rz K^-1`` of a rotation ``Rz`` about the optical axis (exact for
any pinhole ``K``, unlike a rotation of the pixels), which makes it the image of a camera
``c'`` with ``R_c'c = Rz`` at the same centre. A pose found for ``c'`` is turned back by
``Rz^T``; the world-frame covariance is the same for both cameras.

The turn comes from a pose (its roll against the map's up) or from the up direction measured
in the camera (gravity from an IMU), which are the same thing: the up vector in camera axes.
"""

from dataclasses import replace
from typing import Optional

import cv2
import numpy as np

from .results import Estimate, LocalizationResult
from ..camera import Camera
from ..geometry import make_pose


def rz(angle_deg: float) -> np.ndarray:
    """Rotation about the optical axis (z) by ``angle_deg``: the image turns by it (x to y)."""
    a = np.deg2rad(angle_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


#: An up direction closer than this to the optical axis (degrees) tells no roll: the camera
#: looks straight up or down, and the image has no upright.
MIN_UP_TILT_DEG = 15.0


def roll_deg(T_cw: np.ndarray, up: np.ndarray) -> float:
    """
    Roll of a camera against the map's up: the turn :func:`turn_image` must apply to upright it.

    :param T_cw: world-to-camera pose
    :param up: the map's unit up vector (world)
    :return: degrees in (-180, 180]; 0 when the up vector projects onto the image's -v axis
    """
    return roll_of_up(T_cw[:3, :3] @ up)


def roll_of_up(up_cam: np.ndarray) -> float:
    """Return the roll (:func:`roll_deg`) of a camera seeing up along ``up_cam`` (its axes)."""
    return float(np.degrees(np.arctan2(-up_cam[0], -up_cam[1])))


def up_roll(up_cam) -> Optional[float]:
    """
    Roll of a camera from a measured up direction in its axes (gravity's opposite, e.g. an IMU).

    :param up_cam: 3-vector, any non-zero length
    :return: degrees as :func:`roll_deg`; None when ``up_cam`` is within
        :data:`MIN_UP_TILT_DEG` of the optical axis
    :raises ValueError: when it is not a finite non-zero 3-vector
    """
    u = np.asarray(up_cam, dtype=np.float64)
    if u.shape != (3,) or not np.all(np.isfinite(u)) or not np.linalg.norm(u) > 0:
        raise ValueError(f'up must be a finite non-zero 3-vector, got {up_cam!r}')
    u = u / np.linalg.norm(u)
    if np.hypot(u[0], u[1]) < np.sin(np.radians(MIN_UP_TILT_DEG)):
        return None
    return roll_of_up(u)


def turn_image(image: np.ndarray, camera: Camera, angle_deg: float) -> np.ndarray:
    """
    Warp an image into the one camera ``R_c'c = rz(angle_deg)`` takes from the same centre.

    :param image: ``[H, W, 3]`` image of the pinhole ``camera`` (undistorted)
    :param camera: its intrinsics; the turned image has the same ones
    :param angle_deg: the turn
    :return: the warped image, black where the turned view leaves the original one
    """
    K = camera.K
    H = K @ rz(angle_deg) @ np.linalg.inv(K)
    # K's pixel centres are at +0.5; OpenCV's at integers: shift in and out
    S = np.array([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1.0]])
    Hc = np.linalg.inv(S) @ H @ S
    return cv2.warpPerspective(image, Hc, (camera.width, camera.height), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def turn_back(T_c2w: np.ndarray, angle_deg: float) -> np.ndarray:
    """World-to-camera pose of the original camera from that of the turned one."""
    return make_pose(rz(angle_deg).T, np.zeros(3)) @ T_c2w


def turn_pixels(uv: Optional[np.ndarray], camera: Camera, angle_deg: float
                ) -> Optional[np.ndarray]:
    """Pixels of the turned image mapped back to the original image (None stays None)."""
    if uv is None or not len(uv):
        return uv
    K = camera.K
    H = K @ rz(angle_deg).T @ np.linalg.inv(K)
    p = np.hstack([uv, np.ones((len(uv), 1))]) @ H.T
    return p[:, :2] / p[:, 2:]


def turn_pose(T_cw: Optional[np.ndarray], angle_deg: float) -> Optional[np.ndarray]:
    """Return the pose of the turned camera (``R_c'c = rz(angle_deg)``) at the same centre."""
    if T_cw is None or not angle_deg:
        return T_cw
    return make_pose(rz(angle_deg), np.zeros(3)) @ T_cw


def turn_estimate_back(est: Estimate, camera: Camera, angle_deg: float) -> Estimate:
    """Return an estimate found in the turned ``camera`` for the camera it was turned from."""
    if not angle_deg:
        return est
    return replace(est, T_cw=turn_back(est.T_cw, angle_deg),
                   inliers_2d=turn_pixels(est.inliers_2d, camera, angle_deg))


def turn_result_back(result: LocalizationResult, camera: Camera, angle_deg: float) -> None:
    """Express a result found in the turned ``camera`` for the camera of the image (in place)."""
    result.turn_deg = float(angle_deg)
    if not angle_deg:
        return
    if result.T_cw is not None:
        result.T_cw = turn_back(result.T_cw, angle_deg)
    result.inliers_uv = turn_pixels(result.inliers_uv, camera, angle_deg)
    for att in result.attempts:
        att.T_start = turn_back(att.T_start, angle_deg)
