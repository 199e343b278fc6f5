# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of robust PnP: exact recovery, outliers, failure modes, every backend."""

import cv2
from liteloc_ros.camera import Camera
from liteloc_ros.geometry import make_pose, pose_error, so3_exp
from liteloc_ros.localization.pnp import BACKENDS, estimate_pose, reprojection_errors
import numpy as np
import pytest

CAMERA = Camera.pinhole(640, 480, 500.0, 510.0, 321.0, 239.0)


def _problem(seed: int, n: int, outlier_ratio: float = 0.0, noise_px: float = 0.0,
             camera: Camera = CAMERA):
    rng = np.random.default_rng(seed)
    T_cw = make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    uv = rng.uniform([0, 0], [camera.width, camera.height], size=(n, 2))
    X_cam = camera.undistorted().unproject(uv, rng.uniform(1.0, 6.0, size=n))
    X_w = (X_cam - T_cw[:3, 3]) @ T_cw[:3, :3]
    if camera.has_distortion:
        uv, _ = camera.project(X_cam)
    obs = uv + rng.normal(scale=noise_px, size=uv.shape)
    out = rng.random(n) < outlier_ratio
    obs[out] = rng.uniform([0, 0], [camera.width, camera.height], size=(out.sum(), 2))
    return obs, X_w, T_cw, out


@pytest.mark.parametrize('backend', ('auto',) + BACKENDS)
def test_exact_recovery(backend):
    p2d, p3d, T_gt, _ = _problem(0, 200)
    res = estimate_pose(p2d, p3d, CAMERA, threshold_px=2.0, backend=backend)
    assert res.success, res.reason
    assert res.reason == ''
    dt, dr = pose_error(res.T_cw, T_gt)
    assert dt < 1e-4 and dr < 1e-5
    assert res.inliers.all() and res.num_inliers == 200
    err, _ = reprojection_errors(res.T_cw, p2d, p3d, CAMERA.K)
    assert err.max() < 1e-4


@pytest.mark.parametrize('backend', BACKENDS)
def test_half_outliers(backend):
    p2d, p3d, T_gt, out = _problem(1, 1000, outlier_ratio=0.5, noise_px=1.0)
    res = estimate_pose(p2d, p3d, CAMERA, threshold_px=6.0, backend=backend)
    assert res.success, res.reason
    dt, dr = pose_error(res.T_cw, T_gt)
    assert dt < 1.0 and dr < 0.1       # depths 1-6 m: well below a centimetre
    assert res.inliers[~out].mean() > 0.99
    assert (~out[res.inliers]).mean() > 0.97
    assert res.num_inliers == res.inliers.sum()


def test_refine_flag_and_determinism():
    p2d, p3d, T_gt, _ = _problem(2, 500, outlier_ratio=0.3, noise_px=1.0)
    a = estimate_pose(p2d, p3d, CAMERA, threshold_px=6.0)
    b = estimate_pose(p2d, p3d, CAMERA, threshold_px=6.0)
    np.testing.assert_array_equal(a.T_cw, b.T_cw)
    raw = estimate_pose(p2d, p3d, CAMERA, threshold_px=6.0, refine=False)
    assert raw.success
    assert pose_error(raw.T_cw, T_gt)[0] < 5.0


@pytest.mark.parametrize('backend', BACKENDS)
def test_every_backend_gives_the_same_pose_whatever_ran_before(backend):
    """Each backend's RANSAC is seeded: moving OpenCV's generator between calls changes nothing."""
    p2d, p3d, _, _ = _problem(2, 500, outlier_ratio=0.6, noise_px=1.0)
    a = estimate_pose(p2d, p3d, CAMERA, threshold_px=6.0, backend=backend, refine=False)
    cv2.setRNGSeed(12345)
    cv2.randu(np.zeros(100), 0.0, 1.0)
    b = estimate_pose(p2d, p3d, CAMERA, threshold_px=6.0, backend=backend, refine=False)
    np.testing.assert_array_equal(a.T_cw, b.T_cw)


def test_distorted_camera():
    cam = Camera(640, 480, CAMERA.K, np.array([-0.2, 0.05, 0.001, -0.001]))
    p2d, p3d, T_gt, _ = _problem(3, 300, camera=cam)
    res = estimate_pose(p2d, p3d, cam, threshold_px=1.0)
    assert res.success, res.reason
    assert pose_error(res.T_cw, T_gt)[0] < 1e-3
    # ignoring the distortion would be wrong by far more
    naive = estimate_pose(p2d, p3d, cam.undistorted(), threshold_px=1.0, min_inliers=4)
    assert not naive.success or pose_error(naive.T_cw, T_gt)[0] > 1e-2


@pytest.mark.parametrize('backend', BACKENDS)
def test_random_correspondences_fail(backend):
    rng = np.random.default_rng(4)
    p2d = rng.uniform([0, 0], [640, 480], size=(500, 2))
    p3d = rng.uniform(-3, 3, size=(500, 3)) + [0, 0, 5]
    res = estimate_pose(p2d, p3d, CAMERA, threshold_px=12.0, min_inliers=20, backend=backend)
    assert not res.success
    assert res.T_cw is None and not res.inliers.any()
    assert 'inliers' in res.reason


def test_too_few_and_invalid_points():
    p2d, p3d, _, _ = _problem(5, 10)
    for n in (0, 1, 3):
        res = estimate_pose(p2d[:n], p3d[:n], CAMERA)
        assert not res.success and res.T_cw is None and 'at least 4' in res.reason
        assert res.inliers.shape == (n,)
    bad = p3d.copy()
    bad[:8] = np.nan
    res = estimate_pose(p2d, bad, CAMERA, min_inliers=4)
    assert not res.success and 'finite' in res.reason
    # 10 exact points pass with min_inliers <= 10, and fail above it
    assert estimate_pose(p2d, p3d, CAMERA, min_inliers=10, threshold_px=1.0).success
    res = estimate_pose(p2d, p3d, CAMERA, min_inliers=11, threshold_px=1.0)
    assert not res.success and res.num_inliers == 10


def test_degenerate_collinear_points():
    rng = np.random.default_rng(6)
    T_cw = make_pose(np.eye(3), [0.0, 0.0, 4.0])
    X_w = np.outer(rng.uniform(-1, 1, 50), [1.0, 0.5, 0.2])
    uv, _ = CAMERA.project(X_w @ T_cw[:3, :3].T + T_cw[:3, 3])
    res = estimate_pose(uv, X_w, CAMERA, min_inliers=4)
    assert not res.success and res.T_cw is None


def test_programming_errors_raise():
    p2d, p3d, _, _ = _problem(7, 20)
    with pytest.raises(ValueError, match='backend'):
        estimate_pose(p2d, p3d, CAMERA, backend='magic')
    with pytest.raises(ValueError, match='3D points'):
        estimate_pose(p2d, p3d[:-1], CAMERA)
