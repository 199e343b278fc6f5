# Copyright 2026 The liteloc_ros Authors
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""
6x6 covariance of a PnP pose from its inlier reprojection residuals (Gauss-Newton).

Parameters, in ROS ``PoseWithCovariance`` order: ``(x, y, z, rot_x, rot_y, rot_z)``, the
camera centre in the world frame (metres) and a rotation of the camera about the fixed world
axes (radians). A perturbation ``delta = (dc, dtheta)`` moves the camera pose ``T_wc = (R, c)``
to ``(exp([dtheta]_x) R, c + dc)``, so this is the covariance of ``geometry.pose_to_ros``'s
camera-in-map pose expressed in the map frame.

With ``J`` the ``[2N, 6]`` Jacobian of the pixel residuals at ``delta = 0`` and
``sigma^2 = sum r^2 / (2N - 6)``, the covariance is ``sigma^2 (J^T J)^-1``. The inverse is taken
on the eigenvalues of ``J^T J / sigma^2`` clamped from below at ``1 / max_variance``, so the
result is symmetric positive semi-definite and directions the points do not constrain get
(up to) ``max_variance`` instead of a blow-up. Few or clustered inliers give a large result.
"""

import logging

import numpy as np

from ..camera import Camera
from ..geometry import camera_center

logger = logging.getLogger(__name__)


def pose_jacobian(T_cw: np.ndarray, points3d: np.ndarray,
                  K: np.ndarray) -> np.ndarray:
    """
    Jacobian of pinhole projections with respect to the world-frame pose perturbation.

    :param T_cw: 4x4 world-to-camera pose.
    :param points3d: ``[N, 3]`` world points (in front of the camera).
    :param K: 3x3 intrinsics.
    :return: ``[N, 2, 6]``: d(u, v) / d(dc_x, dc_y, dc_z, dtheta_x, dtheta_y, dtheta_z).
    """
    R = T_cw[:3, :3]
    v = points3d - camera_center(T_cw)            # world-frame ray from the camera centre
    X = v @ R.T                                    # camera-frame points
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    # d(u, v) / dX_cam for u = (fx x + s y) / z + cx, v = fy y / z + cy
    fx, s, fy = K[0, 0], K[0, 1], K[1, 1]
    d_proj = np.zeros((len(X), 2, 3))
    d_proj[:, 0, 0] = fx / z
    d_proj[:, 0, 1] = s / z
    d_proj[:, 0, 2] = -(fx * x + s * y) / z ** 2
    d_proj[:, 1, 1] = fy / z
    d_proj[:, 1, 2] = -fy * y / z ** 2
    # X_cam = R exp(-[dtheta]_x) (X_w - c - dc): dX/ddc = -R, dX/ddtheta = R [v]_x
    d_cam = np.zeros((len(X), 3, 6))
    d_cam[:, :, :3] = -R
    v_x = np.zeros((len(v), 3, 3))                # [v]_x of every ray, as geometry.skew
    v_x[:, 0, 1], v_x[:, 0, 2], v_x[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    v_x[:, 1, 0], v_x[:, 2, 0], v_x[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    d_cam[:, :, 3:] = R @ v_x
    return d_proj @ d_cam


def pose_covariance(T_cw: np.ndarray, points2d: np.ndarray, points3d: np.ndarray,
                    camera: Camera, *, min_sigma_px: float = 0.3,
                    max_variance: float = 1e4) -> np.ndarray:
    """
    Covariance of the camera pose in the world frame from the final PnP inliers.

    :param T_cw: 4x4 world-to-camera pose (the PnP estimate).
    :param points2d: ``[N, 2]`` inlier pixels (+0.5 convention); undistorted first when
        ``camera`` has distortion.
    :param points3d: ``[N, 3]`` inlier world points.
    :param camera: intrinsics of the query image.
    :param min_sigma_px: floor of the residual standard deviation (pixels), so that a
        perfect fit does not claim a perfect pose; the default is the standard deviation of
        integer-pixel quantisation.
    :param max_variance: variance (m^2 or rad^2) given to unconstrained directions; also the
        result when fewer than 4 usable points remain.
    :return: ``[6, 6]`` float64 covariance, ``(x, y, z, rot_x, rot_y, rot_z)`` order.
    """
    p2d = np.asarray(points2d, dtype=np.float64).reshape(-1, 2)
    p3d = np.asarray(points3d, dtype=np.float64).reshape(-1, 3)
    if len(p2d) != len(p3d):
        raise ValueError(f'{len(p2d)} 2D points but {len(p3d)} 3D points')
    if camera.has_distortion and len(p2d):
        p2d = camera.unproject(p2d)[:, :2] @ camera.K[:2, :2].T + camera.K[:2, 2]
    K = camera.K
    X = p3d @ T_cw[:3, :3].T + T_cw[:3, 3]
    keep = (X[:, 2] > 1e-9) & np.all(np.isfinite(p2d), 1) & np.all(np.isfinite(p3d), 1)
    n = int(keep.sum())
    if n < 4:
        logger.debug('pose covariance from %d points: unconstrained', n)
        return np.eye(6) * max_variance
    X, p2d, p3d = X[keep], p2d[keep], p3d[keep]
    uv = np.stack([(K[0, 0] * X[:, 0] + K[0, 1] * X[:, 1]) / X[:, 2] + K[0, 2],
                   K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]], axis=1)
    r = uv - p2d
    sigma2 = max(float(np.sum(r ** 2)) / (2 * n - 6), min_sigma_px ** 2)
    J = pose_jacobian(T_cw, p3d, K).reshape(-1, 6)
    info = J.T @ J / sigma2
    w, V = np.linalg.eigh(0.5 * (info + info.T))
    w = np.maximum(w, 1.0 / max_variance)
    cov = (V / w) @ V.T
    return 0.5 * (cov + cov.T)
