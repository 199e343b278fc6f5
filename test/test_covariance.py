# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Tests of the pose covariance model against finite differences and Monte Carlo.

``PIXELS`` turns the map-error term off where a test is about pixel noise alone.
"""

from liteloc_ros.camera import Camera
from liteloc_ros.geometry import camera_center, invert_pose, make_pose, so3_exp
from liteloc_ros.localization.covariance import (attached_frame_covariance, consistency,
                                                 covariance_bounds, pose_covariance,
                                                 pose_error_vector, pose_jacobian)
from liteloc_ros.localization.pnp import estimate_pose
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

CAMERA = Camera.pinhole(640, 480, 500.0, 500.0, 320.0, 240.0)
PIXELS = {'map_sigma_px': 0.0, 'decoupling': 0.0}


def _scene(seed: int, n: int, noise_px: float = 1.0, region: float = 1.0):
    """Points seen at pixels inside the central ``region`` fraction of the image."""
    rng = np.random.default_rng(seed)
    T_cw = make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    half = 0.5 * region * np.array([640.0, 480.0])
    uv = rng.uniform(np.array([320.0, 240.0]) - half, np.array([320.0, 240.0]) + half, (n, 2))
    X_w = (CAMERA.unproject(uv, rng.uniform(2.0, 4.0, n)) - T_cw[:3, 3]) @ T_cw[:3, :3]
    obs = uv + rng.normal(scale=noise_px, size=uv.shape)
    return T_cw, obs, X_w, uv


def _perturb(T_cw: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Apply ``(dc, dtheta)`` to the camera pose in the world frame; returns ``T_cw``."""
    T_wc = invert_pose(T_cw)
    R_wc = so3_exp(delta[3:]) @ T_wc[:3, :3]
    return invert_pose(make_pose(R_wc, T_wc[:3, 3] + delta[:3]))


def _delta(T_est: np.ndarray, T_ref: np.ndarray) -> np.ndarray:
    """Return the ``(dc, dtheta)`` that moves ``T_ref`` to ``T_est``."""
    R = invert_pose(T_est)[:3, :3] @ invert_pose(T_ref)[:3, :3].T
    return np.concatenate([camera_center(T_est) - camera_center(T_ref),
                           Rotation.from_matrix(R).as_rotvec()])


def test_jacobian_matches_finite_differences():
    T_cw, _, X_w, uv = _scene(0, 20)
    J = pose_jacobian(T_cw, X_w, CAMERA.K)
    eps = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        up, _ = CAMERA.project(X_w @ _perturb(T_cw, d)[:3, :3].T + _perturb(T_cw, d)[:3, 3])
        dn, _ = CAMERA.project(X_w @ _perturb(T_cw, -d)[:3, :3].T + _perturb(T_cw, -d)[:3, 3])
        np.testing.assert_allclose(J[:, :, k], (up - dn) / (2 * eps), rtol=1e-4, atol=1e-3)


def test_symmetric_psd_and_order():
    T_cw, obs, X_w, _ = _scene(1, 100)
    cov = pose_covariance(T_cw, obs, X_w, CAMERA)
    assert cov.shape == (6, 6)
    np.testing.assert_array_equal(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() > 0
    # depth 2-4 m, 1 px noise, f = 500: position sigmas of millimetres to centimetres
    assert 1e-4 < np.sqrt(np.diag(pose_covariance(T_cw, obs, X_w, CAMERA, **PIXELS))[:3]).max() \
        < 0.05
    # the map's own error dominates: a few centimetres, whatever the number of points
    assert 0.005 < np.sqrt(np.diag(cov)[:3]).max() < 0.2


def _trace_pos(cov: np.ndarray) -> float:
    return float(np.trace(cov[:3, :3]))


def test_shrinks_with_more_points_and_grows_with_noise():
    T_cw, obs, X_w, _ = _scene(2, 400)
    few = pose_covariance(T_cw, obs[:25], X_w[:25], CAMERA, **PIXELS)
    many = pose_covariance(T_cw, obs, X_w, CAMERA, **PIXELS)
    assert _trace_pos(many) < 0.2 * _trace_pos(few)      # ~1/16 expected
    _, noisy, _, _ = _scene(2, 400, noise_px=4.0)
    assert _trace_pos(pose_covariance(T_cw, noisy, X_w, CAMERA, **PIXELS)) > \
        8 * _trace_pos(many)


def test_map_error_does_not_average_out():
    """More matches in the same cells do not shrink the map term; more cells do."""
    T_cw, obs, X_w, _ = _scene(2, 400, noise_px=0.0)
    kw = {'min_sigma_px': 1e-6, 'decoupling': 0.0}
    dense = pose_covariance(T_cw, obs, X_w, CAMERA, **kw)
    sparse = pose_covariance(T_cw, obs[:100], X_w[:100], CAMERA, **kw)
    assert _trace_pos(dense) > 0.4 * _trace_pos(sparse)          # not ~1/4 as for noise
    coarse = pose_covariance(T_cw, obs, X_w, CAMERA, cell_px=320.0, **kw)
    assert _trace_pos(coarse) > 3 * _trace_pos(dense)            # fewer independent cells
    assert _trace_pos(pose_covariance(T_cw, obs, X_w, CAMERA, map_sigma_px=10.0, **kw)) == \
        pytest.approx(_trace_pos(pose_covariance(T_cw, obs, X_w, CAMERA, map_sigma_px=5.0,
                                                 **kw)) * 4, rel=1e-6)


def test_grows_when_points_are_clustered():
    T_cw, obs, X_w, _ = _scene(3, 200)
    wide = pose_covariance(T_cw, obs, X_w, CAMERA)
    Tn, obs_n, X_n, _ = _scene(3, 200, region=0.2)
    narrow = pose_covariance(Tn, obs_n, X_n, CAMERA)
    assert _trace_pos(narrow) > 3 * _trace_pos(wide)
    assert np.trace(narrow[3:, 3:]) > 3 * np.trace(wide[3:, 3:])


def test_degenerate_inputs():
    T_cw, obs, X_w, uv = _scene(4, 10)
    np.testing.assert_array_equal(pose_covariance(T_cw, obs[:3], X_w[:3], CAMERA),
                                  np.eye(6) * 1e4)
    # noise-free points: the residual floor keeps the covariance away from zero
    for kw in ({}, PIXELS):
        exact = pose_covariance(T_cw, uv, X_w, CAMERA, **kw)
        assert np.linalg.eigvalsh(exact).min() > 0
    # collinear points leave directions unconstrained, capped at max_variance
    line = np.outer(np.linspace(-1, 1, 30), [1.0, 0.2, 0.1]) + camera_center(T_cw) + \
        3 * T_cw[2, :3]
    uv_line, _ = CAMERA.project(line @ T_cw[:3, :3].T + T_cw[:3, 3])
    cov = pose_covariance(T_cw, uv_line, line, CAMERA, max_variance=100.0)
    assert np.linalg.eigvalsh(cov).max() == pytest.approx(100.0, rel=1e-6)
    with pytest.raises(ValueError):
        pose_covariance(T_cw, obs, X_w[:-1], CAMERA)
    with pytest.raises(ValueError, match='decoupling'):
        pose_covariance(T_cw, obs, X_w, CAMERA, decoupling=1.5)


def test_matches_monte_carlo_pnp():
    T_gt, _, X_w, uv = _scene(5, 60)
    rng = np.random.default_rng(6)
    deltas, predicted = [], []
    for _ in range(300):
        obs = uv + rng.normal(size=uv.shape)
        res = estimate_pose(obs, X_w, CAMERA, threshold_px=6.0, min_inliers=4)
        assert res.success
        deltas.append(_delta(res.T_cw, T_gt))
        predicted.append(pose_covariance(res.T_cw, obs[res.inliers], X_w[res.inliers], CAMERA,
                                         **PIXELS))
    emp = np.cov(np.array(deltas).T)
    pred = np.mean(predicted, axis=0)
    ratio = np.diag(emp) / np.diag(pred)
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio
    # the whole matrix, not only its diagonal: whitened empirical covariance ~ identity
    L = np.linalg.cholesky(pred)
    whitened = np.linalg.solve(L, np.linalg.solve(L, emp).T)
    eig = np.linalg.eigvalsh(whitened)
    assert eig.min() > 0.5 and eig.max() < 2.0, eig


def test_attached_frame_covariance_matches_monte_carlo():
    """Samples of the camera pose, moved to a rigidly attached frame, have the predicted spread."""
    rng = np.random.default_rng(11)
    T_cw = make_pose(so3_exp([0.3, -0.2, 0.5]), [0.2, -0.4, 1.0])
    T_base_cam = make_pose(so3_exp([-1.2, 1.2, -1.2]), [0.3, -0.1, 0.8])
    A = rng.normal(size=(6, 6))
    cov = A @ A.T * 1e-5 + np.diag([4e-4, 1e-4, 9e-4, 2e-5, 1e-5, 5e-5])
    T_wc = invert_pose(T_cw)
    T_wb = T_wc @ invert_pose(T_base_cam)
    deltas = rng.multivariate_normal(np.zeros(6), cov, size=40000)
    samples = []
    for d in deltas:
        T_wb_s = invert_pose(_perturb(T_cw, d)) @ invert_pose(T_base_cam)
        R = T_wb_s[:3, :3] @ T_wb[:3, :3].T
        samples.append(np.concatenate([T_wb_s[:3, 3] - T_wb[:3, 3],
                                       Rotation.from_matrix(R).as_rotvec()]))
    emp = np.cov(np.array(samples).T)
    pred = attached_frame_covariance(cov, T_wc[:3, 3], T_wb[:3, 3])
    np.testing.assert_array_equal(pred, pred.T)
    scale = np.sqrt(np.outer(np.diag(pred), np.diag(pred)))
    assert np.abs(emp - pred).max() < 0.05 * scale.max()
    L = np.linalg.cholesky(pred)
    eig = np.linalg.eigvalsh(np.linalg.solve(L, np.linalg.solve(L, emp).T))
    assert eig.min() > 0.95 and eig.max() < 1.05, eig
    # the identity mounting changes nothing; the rotation block never changes
    np.testing.assert_allclose(attached_frame_covariance(cov, T_wc[:3, 3], T_wc[:3, 3]), cov)
    np.testing.assert_allclose(pred[3:, 3:], cov[3:, 3:])


def test_pose_error_vector_is_the_perturbation():
    T_gt = make_pose(so3_exp([0.4, -0.1, 0.2]), [0.3, 0.2, -1.0])
    delta = np.array([0.02, -0.01, 0.03, 0.004, -0.002, 0.01])
    np.testing.assert_allclose(pose_error_vector(_perturb(T_gt, delta), T_gt), delta, atol=1e-12)
    np.testing.assert_allclose(pose_error_vector(T_gt, T_gt), np.zeros(6), atol=1e-15)
    flip = _perturb(T_gt, np.array([0, 0, 0, np.pi, 0, 0]))           # 180 degrees
    assert np.linalg.norm(pose_error_vector(flip, T_gt)[3:]) == pytest.approx(np.pi)


def test_consistency_of_gaussian_errors():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(6, 6))
    cov = A @ A.T + np.eye(6)
    errors = rng.multivariate_normal(np.zeros(6), cov, size=4000)
    report = consistency(errors, [cov] * len(errors))
    assert report['queries'] == 4000
    for name in ('pose', 'position', 'rotation'):
        assert report[name]['coverage_95'] == pytest.approx(0.95, abs=0.015)
        assert report[name]['median_nees'] == pytest.approx(
            report[name]['expected_median_nees'], rel=0.06)
    over = consistency(errors, [cov / 100] * len(errors))          # 10x too confident
    assert over['pose']['coverage_95'] < 0.01 and over['pose']['median_nees'] > 400
    bad = consistency(errors[:2], [np.zeros((6, 6))] * 2)           # not positive definite
    assert bad['pose']['coverage_95'] == 0.0
    assert consistency(np.zeros((0, 6)), np.zeros((0, 6, 6)))['pose']['median_nees'] is None


def _cell_offsets(uv: np.ndarray, rng, sigma_px: float, cell: float = 80.0) -> np.ndarray:
    """Offsets of ``sigma_px`` shared by all pixels of a ``cell`` x ``cell`` cell."""
    cells = np.floor(uv / cell).astype(int)
    keys, labels = np.unique(cells[:, 0] * 1000 + cells[:, 1], return_inverse=True)
    return rng.normal(scale=sigma_px, size=(len(keys), 2))[labels.reshape(-1)]


def test_map_term_matches_monte_carlo_of_cell_offsets():
    """Matches displaced per cell, then PnP: the map term predicts the spread of the poses."""
    T_gt, _, X_w, uv = _scene(7, 300)
    rng = np.random.default_rng(8)
    s = 3.0
    kw = {'min_sigma_px': 1e-6, 'decoupling': 0.0, 'max_variance': 1e6}
    deltas = []
    for _ in range(300):
        obs = uv + _cell_offsets(uv, rng, s)
        res = estimate_pose(obs, X_w, CAMERA, threshold_px=50.0, min_inliers=4)
        assert res.success and res.num_inliers == len(uv)
        deltas.append(_delta(res.T_cw, T_gt))
    emp = np.cov(np.array(deltas).T)
    # the map term alone: the same inputs with and without it (the residual part cancels)
    pred = pose_covariance(T_gt, uv, X_w, CAMERA, map_sigma_px=s, **kw) - \
        pose_covariance(T_gt, uv, X_w, CAMERA, map_sigma_px=0.0, **kw)
    L = np.linalg.cholesky(pred)
    eig = np.linalg.eigvalsh(np.linalg.solve(L, np.linalg.solve(L, emp).T))
    assert eig.min() > 0.6 and eig.max() < 1.6, eig
    # the residuals of one draw see part of it too: the cluster sandwich alone is consistent
    obs = uv + _cell_offsets(uv, rng, s)
    res = estimate_pose(obs, X_w, CAMERA, threshold_px=50.0, min_inliers=4)
    seen = pose_covariance(res.T_cw, obs, X_w, CAMERA, map_sigma_px=0.0, **kw)
    assert 0.1 < np.trace(seen[:3, :3]) / np.trace(emp[:3, :3]) < 3.0


def test_decoupling_shrinks_only_the_cross_blocks():
    T_cw, obs, X_w, _ = _scene(9, 200)
    full = pose_covariance(T_cw, obs, X_w, CAMERA, decoupling=0.0)
    half = pose_covariance(T_cw, obs, X_w, CAMERA, decoupling=0.5)
    np.testing.assert_allclose(half[:3, :3], full[:3, :3], rtol=1e-9)
    np.testing.assert_allclose(half[3:, 3:], full[3:, 3:], rtol=1e-9)
    np.testing.assert_allclose(half[:3, 3:], 0.5 * full[:3, 3:], rtol=1e-9, atol=1e-18)
    block = pose_covariance(T_cw, obs, X_w, CAMERA, decoupling=1.0)
    assert np.all(block[:3, 3:] == 0) and np.linalg.eigvalsh(block).min() > 0


def test_covariance_bounds_are_the_worst_95_percent_semi_axes():
    rng = np.random.default_rng(4)
    Q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    pos = Q @ np.diag([0.01 ** 2, 0.02 ** 2, 0.05 ** 2]) @ Q.T
    rot = np.diag(np.radians([0.5, 1.0, 2.0]) ** 2)
    cov = np.zeros((6, 6))
    cov[:3, :3], cov[3:, 3:] = pos, rot
    m, deg = covariance_bounds(cov)
    assert m == pytest.approx(np.sqrt(7.8147) * 0.05)
    assert deg == pytest.approx(np.sqrt(7.8147) * 2.0)
    # the 95 % ellipsoid's semi-axis: along that axis alone it holds 99.5 % of the errors
    e = rng.multivariate_normal(np.zeros(3), pos, 20000) @ Q[:, 2]
    assert np.mean(np.abs(e) <= m) > 0.99
    cov[0, 0] = np.inf
    assert covariance_bounds(cov)[0] == np.inf
