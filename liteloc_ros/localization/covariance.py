# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
6x6 covariance of a PnP pose: pixel noise, plus the map's own error that no residual shows.

Parameters, in ROS ``PoseWithCovariance`` order: ``(x, y, z, rot_x, rot_y, rot_z)``, the
camera centre in the world frame (metres) and a rotation of the camera about the fixed world
axes (radians). A perturbation ``delta = (dc, dtheta)`` moves the camera pose ``T_wc = (R, c)``
to ``(exp([dtheta]_x) R, c + dc)``, so this is the covariance of ``geometry.pose_to_ros``'s
camera-in-map pose expressed in the map frame.

The model (:func:`pose_covariance`). The pose is the least-squares fit of the inliers, so
``delta = H^-1 J^T eps`` with ``J`` the ``[2N, 6]`` Jacobian, ``H = J^T J`` and ``eps`` the
pixel errors of the matches, and ``cov = H^-1 Var(J^T eps) H^-1`` (a sandwich). Two parts of
``eps`` are modelled:

1. What the residuals show, spatially correlated: the image is cut into square cells of
   :data:`CELL_PX` pixels (for a 640 px long side), the length beyond which residuals of the
   dense stage stop being correlated (measured on redkitchen training views: correlation
   0.49 within 10 px, 0.11 at 40-80 px, 0.03 at 80-160 px). ``Var(J^T eps)`` is estimated
   cluster-robustly, ``sum_c g_c g_c^T`` with ``g_c = J_c^T r_c`` over the cells (the
   cluster sandwich; it reduces to ``sigma^2 H`` for independent noise), plus the pixel floor
   ``min_sigma_px^2 H`` so that a perfect fit does not claim a perfect pose.
2. What they cannot show: the map itself is off (its geometry and features against the true
   scene and the ground-truth frame), an error that the pose absorbs and the residuals
   therefore hide. It is modelled as an independent offset of ``map_sigma_px`` pixels (for
   a 640 px long side) shared by all matches of a cell: ``sum_c s^2 (sum_i J_i)^T
   (sum_i J_i)``. Unlike pixel noise it does not shrink with more matches, only with more
   cells covered. Its size is not observable in one image: :data:`MAP_SIGMA_PX` was fitted,
   with :data:`DECOUPLING`, on the 40 redkitchen training views seq-01 frames 0, 16, ... 624
   (localized against the default redkitchen map; no query of any reported split), by
   asking the 95 % ellipsoids of the 6-D pose and of position and rotation to cover 95 % of
   those views' errors. On those views the map error is 3 to 4 times the pixel noise's
   effect; the Gauss-Newton sigma alone was 16 times too small.

The pixel structure ties position and rotation errors tightly (the ``x`` translation /
``y`` rotation ambiguity of a camera); the map's errors are not tied that strongly (a part of
them is a 6-DoF misregistration of the map against the ground-truth frame), so the
position-rotation blocks of the result are scaled by ``1 - DECOUPLING`` (a convex blend with
the block diagonal: it stays positive definite). Finally the eigenvalues are clamped to
``[MIN_VARIANCE, max_variance]``: the result is always symmetric positive definite, and
directions the points do not constrain get (up to) ``max_variance`` instead of a blow-up.
Few or clustered inliers give a large result.
"""

import logging
import math
from typing import Any, Dict, Sequence, Tuple

import numpy as np

from ..camera import Camera
from ..geometry import camera_center, skew, so3_log

logger = logging.getLogger(__name__)

#: Long side (pixels) that :data:`CELL_PX` and :data:`MAP_SIGMA_PX` refer to.
REFERENCE_LONG_SIDE = 640.0
#: Cell size of the correlated-error model, pixels for a 640 px long side.
CELL_PX = 80.0
#: Map error: pixel offset shared by the matches of a cell (640 px long side); fitted (see
#: the module docstring).
MAP_SIGMA_PX = 5.3
#: Fraction by which the position-rotation cross-covariance is shrunk; fitted with
#: :data:`MAP_SIGMA_PX`.
DECOUPLING = 0.9
#: Smallest eigenvalue of a returned covariance (m^2 or rad^2).
MIN_VARIANCE = 1e-14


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


def _cells(uv: np.ndarray, size: float) -> np.ndarray:
    """Cell index of every pixel for square cells of ``size`` pixels."""
    cells = np.floor(uv / size).astype(np.int64)
    _, labels = np.unique(cells[:, 0] * (1 << 20) + cells[:, 1], return_inverse=True)
    return labels.reshape(-1)


def pose_covariance(T_cw: np.ndarray, points2d: np.ndarray, points3d: np.ndarray,
                    camera: Camera, *, min_sigma_px: float = 0.3, max_variance: float = 1e4,
                    map_sigma_px: float = MAP_SIGMA_PX, cell_px: float = CELL_PX,
                    decoupling: float = DECOUPLING) -> np.ndarray:
    """
    Covariance of the camera pose in the world frame from the final PnP inliers.

    The model and where its constants come from: the module docstring.

    :param T_cw: 4x4 world-to-camera pose (the PnP estimate).
    :param points2d: ``[N, 2]`` inlier pixels (+0.5 convention); undistorted first when
        ``camera`` has distortion.
    :param points3d: ``[N, 3]`` inlier world points.
    :param camera: intrinsics of the image the pixels are in.
    :param min_sigma_px: pixel-noise floor (standard deviation, pixels), so that a perfect
        fit does not claim a perfect pose; the default is integer-pixel quantisation.
    :param max_variance: largest variance (m^2 or rad^2) of any direction, the one given
        to directions the points do not constrain; also the result (times identity) when
        fewer than 4 usable points remain.
    :param map_sigma_px: the map's own error, pixels shared by the matches of a cell, for a
        640 px long side (0: pixel noise only).
    :param cell_px: cell size, pixels for a 640 px long side.
    :param decoupling: fraction in ``[0, 1]`` by which position-rotation covariances are
        shrunk.
    :return: ``[6, 6]`` float64 symmetric positive definite covariance, ``(x, y, z, rot_x,
        rot_y, rot_z)`` order.
    :raises ValueError: different numbers of 2D and 3D points, or a ``decoupling`` outside
        ``[0, 1]``.
    """
    p2d = np.asarray(points2d, dtype=np.float64).reshape(-1, 2)
    p3d = np.asarray(points3d, dtype=np.float64).reshape(-1, 3)
    if len(p2d) != len(p3d):
        raise ValueError(f'{len(p2d)} 2D points but {len(p3d)} 3D points')
    if not 0.0 <= decoupling <= 1.0:
        raise ValueError(f'decoupling must be in [0, 1], got {decoupling}')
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
    J = pose_jacobian(T_cw, p3d, K)                       # [n, 2, 6]
    A = J.reshape(-1, 6)
    H = A.T @ A
    scale = max(camera.width, camera.height) / REFERENCE_LONG_SIDE
    labels = _cells(p2d, cell_px * scale)
    G = int(labels.max()) + 1
    g = np.zeros((G, 6))                                   # J_c^T r_c per cell
    np.add.at(g, labels, np.einsum('nki,nk->ni', J, r))
    Jc = np.zeros((G, 2, 6))                               # sum of J_i per cell
    np.add.at(Jc, labels, J)
    meat = g.T @ g * (G / (G - 1) * (n - 1) / max(n - 6, 1) if G > 1 else 1.0)
    meat += min_sigma_px ** 2 * H
    meat += (map_sigma_px * scale) ** 2 * np.einsum('cki,ckj->ij', Jc, Jc)
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    w = np.maximum(w, w.max() * 1e-15 if w.max() > 0 else 1.0)
    H_inv = (V / w) @ V.T
    cov = H_inv @ meat @ H_inv
    cov[:3, 3:] *= 1.0 - decoupling
    cov[3:, :3] *= 1.0 - decoupling
    w, V = np.linalg.eigh(0.5 * (cov + cov.T))
    cov = (V * np.clip(w, MIN_VARIANCE, max_variance)) @ V.T
    return 0.5 * (cov + cov.T)


def attached_frame_covariance(cov: np.ndarray, camera_centre: np.ndarray,
                              frame_origin: np.ndarray) -> np.ndarray:
    """
    Covariance of the pose of a frame rigidly attached to the camera (e.g. a robot base).

    Both poses use this module's parameters (world-frame position, rotation about the fixed
    world axes). A camera perturbation ``(dc, dtheta)`` rotates the attached frame by the
    same ``dtheta`` and moves its origin ``p`` by ``dc + dtheta x (p - c)``, so the result
    is ``A cov A^T`` with ``A = [[I, -[p - c]_x], [0, I]]``.

    :param cov: ``[6, 6]`` covariance of the camera pose.
    :param camera_centre: camera centre ``c`` in the world.
    :param frame_origin: origin ``p`` of the attached frame in the world.
    :return: ``[6, 6]`` covariance of the attached frame's pose (symmetric).
    """
    a = np.asarray(frame_origin, dtype=np.float64) - np.asarray(camera_centre, dtype=np.float64)
    A = np.eye(6)
    A[:3, 3:] = -skew(a)
    out = A @ np.asarray(cov, dtype=np.float64) @ A.T
    return 0.5 * (out + out.T)


#: chi-square quantiles used by :func:`consistency`: dof -> (95 % quantile, median).
CHI2 = {6: (12.5916, 5.3481), 3: (7.8147, 2.3660)}


def covariance_bounds(cov: np.ndarray) -> Tuple[float, float]:
    """
    95 % bounds of a pose covariance: ``(camera-centre radius in m, rotation angle in deg)``.

    Each is the semi-axis of the 95 % ellipsoid of its 3x3 block along its worst direction
    (``sqrt(chi2_3(0.95) * largest eigenvalue)``), what a gate on "is this pose pinned down"
    compares with a tolerance.

    :param cov: ``[6, 6]`` covariance in :func:`pose_covariance`'s order.
    :return: the two bounds (inf for a block that is not finite).
    """
    cov = np.asarray(cov, dtype=np.float64)
    out = []
    for sl in (slice(0, 3), slice(3, 6)):
        block = cov[sl, sl]
        if not np.all(np.isfinite(block)):
            out.append(math.inf)
            continue
        out.append(math.sqrt(CHI2[3][0] * max(float(np.linalg.eigvalsh(block)[-1]), 0.0)))
    return out[0], math.degrees(out[1])


def pose_error_vector(T_est: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """
    6-D error of an estimated pose in this module's parameters (ROS ``PoseWithCovariance``).

    ``e = [c_est - c_gt; log(R_est R_gt^T)]`` with ``c`` the frame's origin in the world and
    ``R`` its orientation (frame -> world), so ``e`` is the perturbation ``(dc, dtheta)`` that
    moves the true pose onto the estimate and ``e^T cov^-1 e`` is its NEES.

    :param T_est: estimated 4x4 world-to-frame pose (``T_cw`` for a camera).
    :param T_gt: true 4x4 world-to-frame pose.
    :return: ``[6]`` (metres, radians).
    """
    R_est, R_gt = T_est[:3, :3].T, T_gt[:3, :3].T
    c_est, c_gt = camera_center(T_est), camera_center(T_gt)
    return np.concatenate([c_est - c_gt, so3_log(R_est @ R_gt.T)])


def _nees(e: np.ndarray, cov: np.ndarray) -> float:
    try:
        L = np.linalg.cholesky(0.5 * (cov + cov.T))
    except np.linalg.LinAlgError:
        return float('inf')                         # not positive definite: inconsistent
    z = np.linalg.solve(L, e)
    return float(z @ z)


def consistency(errors: Sequence[Sequence[float]],
                covariances: Sequence[Any]) -> Dict[str, Any]:
    """
    How well reported covariances describe actual errors (coverage and NEES).

    For the 6-D error and for its position and rotation blocks on their own: the fraction of
    errors inside the 95 % ellipsoid of their covariance (``NEES <= chi2_dof(0.95)``: 12.59
    for 6 dof, 7.81 for 3) and the median NEES (5.35 and 2.37 expected). A covariance that is
    not positive definite counts as outside.

    :param errors: ``[N, 6]`` :func:`pose_error_vector` values.
    :param covariances: ``[N, 6, 6]`` reported covariances, same order.
    :return: ``{'queries': N, 'pose'|'position'|'rotation': {'coverage_95': fraction,
        'median_nees': value, 'expected_median_nees': value}}``; values are None when N = 0.
    """
    errors = np.asarray(errors, dtype=np.float64).reshape(-1, 6)
    covs = np.asarray(covariances, dtype=np.float64).reshape(-1, 6, 6)
    out = {'queries': int(len(errors))}
    for name, sl in (('pose', slice(0, 6)), ('position', slice(0, 3)),
                     ('rotation', slice(3, 6))):
        dof = sl.stop - sl.start
        q95, median = CHI2[dof]
        nees = np.array([_nees(e[sl], c[sl, sl]) for e, c in zip(errors, covs)])
        out[name] = {'coverage_95': float(np.mean(nees <= q95)) if len(nees) else None,
                     'median_nees': float(np.median(nees)) if len(nees) else None,
                     'expected_median_nees': median}
    return out
