# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Robust absolute camera pose (PnP-RANSAC) from 2D-3D correspondences.

Backends: ``'poselib'`` (LO-RANSAC with P3P and a Cauchy-loss refinement, STDLoc's choice),
``'opencv'`` (``solvePnPRansac`` with AP3P, then Levenberg-Marquardt on the inliers) and
``'pycolmap'`` (``estimate_and_refine_absolute_pose``). ``'auto'`` is ``'poselib'`` with
``min_iters=50``: as accurate as the others and the fastest once outliers dominate
(``bench/pnp.py``; numbers in ``docs/decisions/localization.md``).

Chance consensus grows with the number of matches, so ``min_inliers`` should grow with the
match count.

Pixels follow the +0.5 pixel-centre convention (``docs/conventions.md``), as do poselib's and
COLMAP's. The pinhole equations ``u = fx x / z + cx`` hold in any pixel convention as long as
the points and ``K`` share it, so the OpenCV backend needs no half-pixel shift either: it is
given our points with our ``K``.

Whatever the backend, the returned inliers are recomputed here from the final pose
(reprojection error below ``threshold_px`` and positive depth), so results are comparable.

Every backend's RANSAC is seeded (poselib's ``seed`` 0, COLMAP's ``random_seed`` 0; OpenCV's
RANSAC starts its own generator from a fixed state), so a pose is a function of the
correspondences alone, whatever ran before it.
"""

from dataclasses import dataclass
import logging
from typing import Optional, Tuple

import cv2
import numpy as np

from ..camera import Camera
from ..geometry import make_pose

logger = logging.getLogger(__name__)

BACKENDS = ('poselib', 'opencv', 'pycolmap')


@dataclass
class PnPResult:
    """
    Outcome of :func:`estimate_pose`.

    :param success: whether a pose with at least ``min_inliers`` inliers was found.
    :param T_cw: 4x4 float64 world-to-camera pose; ``None`` when ``success`` is false.
    :param inliers: ``[N]`` bool, correspondences consistent with ``T_cw`` (all false on
        failure).
    :param num_inliers: ``inliers.sum()`` (on failure: the count of the rejected pose, if any).
    :param reason: ``''`` on success, else a human-readable cause.
    """

    success: bool
    T_cw: Optional[np.ndarray]
    inliers: np.ndarray
    num_inliers: int
    reason: str = ''


def reprojection_errors(T_cw: np.ndarray, points2d: np.ndarray, points3d: np.ndarray,
                        K: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """
    Pinhole reprojection errors in pixels.

    :param T_cw: 4x4 world-to-camera pose.
    :param points2d: ``[N, 2]`` observed pixels.
    :param points3d: ``[N, 3]`` world points.
    :param K: 3x3 intrinsics.
    :return: ``(errors [N], in_front [N] bool)``; points behind the camera get ``inf``.
    """
    X = points3d @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = X[:, 2]
    in_front = z > 1e-9
    zs = np.where(in_front, z, 1.0)
    uv = np.stack([K[0, 0] * X[:, 0] / zs + K[0, 1] * X[:, 1] / zs + K[0, 2],
                   K[1, 1] * X[:, 1] / zs + K[1, 2]], axis=1)
    err = np.linalg.norm(uv - points2d, axis=1)
    return np.where(in_front, err, np.inf), in_front


def _poselib(p2d, p3d, camera, threshold_px, max_iters, min_iters, confidence, refine):
    import poselib  # optional dependency: only this backend needs it
    fx, fy, cx, cy = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]
    cam = {'model': 'PINHOLE', 'width': camera.width, 'height': camera.height,
           'params': [fx, fy, cx, cy]}
    ransac = {'max_reproj_error': float(threshold_px), 'max_iterations': int(max_iters),
              'min_iterations': int(min(min_iters, max_iters)), 'success_prob': float(confidence),
              'seed': 0}
    bundle = {} if refine else {'max_iterations': 0}
    pose, _ = poselib.estimate_absolute_pose(p2d, p3d, cam, ransac, bundle)
    return make_pose(pose.R, pose.t)


def _opencv(p2d, p3d, camera, threshold_px, max_iters, min_iters, confidence, refine):
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        p3d, p2d, camera.K, None, iterationsCount=int(max_iters),
        reprojectionError=float(threshold_px), confidence=float(confidence),
        flags=cv2.SOLVEPNP_AP3P)
    if not ok or inl is None or len(inl) < 4:
        return None
    if refine:
        idx = inl.reshape(-1)
        rvec, tvec = cv2.solvePnPRefineLM(p3d[idx], p2d[idx], camera.K, None, rvec, tvec)
    return make_pose(cv2.Rodrigues(rvec)[0], tvec.reshape(3))


def _pycolmap(p2d, p3d, camera, threshold_px, max_iters, min_iters, confidence, refine):
    import pycolmap  # optional dependency: only this backend needs it
    fx, fy, cx, cy = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]
    cam = pycolmap.Camera(model='PINHOLE', width=camera.width, height=camera.height,
                          params=[fx, fy, cx, cy])
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.max_error = float(threshold_px)
    opts.ransac.max_num_trials = int(max_iters)
    opts.ransac.min_num_trials = int(min(min_iters, max_iters))
    opts.ransac.confidence = float(confidence)
    opts.ransac.min_inlier_ratio = 0.01
    opts.ransac.random_seed = 0
    if refine:
        out = pycolmap.estimate_and_refine_absolute_pose(p2d, p3d, cam, opts)
    else:
        out = pycolmap.estimate_absolute_pose(p2d, p3d, cam, opts)
    if out is None:
        return None
    return np.vstack([out['cam_from_world'].matrix(), [0.0, 0.0, 0.0, 1.0]])


_SOLVERS = {'poselib': _poselib, 'opencv': _opencv, 'pycolmap': _pycolmap}


def _failure(n: int, reason: str, num_inliers: int = 0) -> PnPResult:
    logger.debug('PnP failed: %s', reason)
    return PnPResult(False, None, np.zeros(n, dtype=bool), int(num_inliers), reason)


def estimate_pose(points2d: np.ndarray, points3d: np.ndarray, camera: Camera, *,
                  threshold_px: float = 12.0, max_iters: int = 10000, min_iters: int = 50,
                  confidence: float = 0.9999, min_inliers: int = 20, refine: bool = True,
                  backend: str = 'auto') -> PnPResult:
    """
    Robust camera pose from 2D-3D correspondences; never raises on bad data.

    :param points2d: ``[N, 2]`` pixels (+0.5 pixel-centre convention) in ``camera``'s image;
        with a distorted ``camera`` they are undistorted first.
    :param points3d: ``[N, 3]`` world points.
    :param camera: intrinsics of the query image.
    :param threshold_px: RANSAC inlier threshold (reprojection error, pixels).
    :param max_iters: maximum RANSAC iterations.
    :param min_iters: minimum RANSAC iterations (poselib, pycolmap).
    :param confidence: RANSAC success probability for the adaptive stopping rule.
    :param min_inliers: fewest inliers for a pose to count as found (at least 4 in any case).
    :param refine: non-linear refinement of the pose on the inliers.
    :param backend: ``'auto'`` (poselib), ``'poselib'``, ``'opencv'`` or ``'pycolmap'``.
    :return: a :class:`PnPResult`; ``success`` is false, with a ``reason``, for fewer than 4
        usable correspondences, non-finite input, a degenerate (collinear) inlier set, too
        few inliers or a backend failure.
    :raises ValueError: for an unknown backend or mis-shaped arrays (programming errors).
    """
    name = 'poselib' if backend == 'auto' else backend
    if name not in _SOLVERS:
        raise ValueError(f'unknown PnP backend {backend!r}; choose from {("auto",) + BACKENDS}')
    p2d = np.asarray(points2d, dtype=np.float64).reshape(-1, 2)
    p3d = np.asarray(points3d, dtype=np.float64).reshape(-1, 3)
    if len(p2d) != len(p3d):
        raise ValueError(f'{len(p2d)} 2D points but {len(p3d)} 3D points')
    n = len(p2d)
    finite = np.all(np.isfinite(p2d), axis=1) & np.all(np.isfinite(p3d), axis=1)
    if finite.sum() < 4:
        return _failure(n, f'{int(finite.sum())} finite correspondences, PnP needs at least 4')
    if camera.has_distortion:
        p2d = p2d.copy()
        p2d[finite] = camera.unproject(p2d[finite])[:, :2] @ camera.K[:2, :2].T + camera.K[:2, 2]
        camera = camera.undistorted()
    idx = np.flatnonzero(finite)
    sub2d, sub3d = np.ascontiguousarray(p2d[idx]), np.ascontiguousarray(p3d[idx])
    try:
        T_cw = _SOLVERS[name](sub2d, sub3d, camera, threshold_px, max_iters, min_iters,
                              confidence, refine)
    except (RuntimeError, ValueError, cv2.error) as e:
        return _failure(n, f'{name} failed: {e}')
    if T_cw is None or not np.all(np.isfinite(T_cw)):
        return _failure(n, f'{name} found no pose')
    R = T_cw[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        return _failure(n, f'{name} returned an invalid rotation')
    err, _ = reprojection_errors(T_cw, sub2d, sub3d, camera.K)
    inl_sub = err < threshold_px
    count = int(inl_sub.sum())
    if count < max(4, min_inliers):
        return _failure(n, f'{count} inliers, fewer than min_inliers={max(4, min_inliers)}',
                        count)
    pts = sub3d[inl_sub]
    sv = np.linalg.svd(pts - pts.mean(0), compute_uv=False)
    if sv[1] <= 1e-6 * max(sv[0], 1e-12):
        return _failure(n, 'inlier 3D points are collinear (pose is not determined)', count)
    inliers = np.zeros(n, dtype=bool)
    inliers[idx[inl_sub]] = True
    return PnPResult(True, T_cw, inliers, count, '')


def estimate_pose_ratio(points2d: np.ndarray, points3d: np.ndarray, camera: Camera,
                        threshold_px: float, min_inliers: int, min_ratio: float,
                        max_iters: int = 10000, min_iters: int = 50,
                        backend: str = 'auto') -> PnPResult:
    """
    :func:`estimate_pose` that also fails below ``min_ratio`` inliers per correspondence.

    Both localization stages gate their PnP this way: a pose that explains only a small share
    of its matches is more often wrong than imprecise.

    :return: the result; ``success`` false with a ``reason`` below the ratio
    """
    res = estimate_pose(points2d, points3d, camera, threshold_px=threshold_px,
                        max_iters=max_iters, min_iters=min_iters, min_inliers=min_inliers,
                        backend=backend)
    if res.success and res.num_inliers < min_ratio * len(points2d):
        res.success = False
        res.reason = (f'{res.num_inliers} inliers of {len(points2d)} matches, below the ratio '
                      f'{min_ratio}')
    return res
