# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of liteloc_ros.geometry: quaternions, SO(3), pose errors, recall, ROS poses."""

from liteloc_ros.geometry import (camera_center, invert_pose, make_pose, pose_error, pose_from_ros,
                                  pose_to_ros, project_to_so3, quat_to_rotmat, recall,
                                  rotation_angle_deg, rotmat_to_quat, skew, so3_exp)
import numpy as np
import pytest
import torch


def random_rotations(n, seed=0):
    rng = np.random.default_rng(seed)
    return [quat_to_rotmat(q) for q in rng.normal(size=(n, 4))]


def test_quaternion_round_trip():
    rng = np.random.default_rng(1)
    for q in rng.normal(size=(200, 4)):
        R = quat_to_rotmat(q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        q2 = rotmat_to_quat(R)
        assert q2[0] >= 0 and np.linalg.norm(q2) == pytest.approx(1.0)
        qn = q / np.linalg.norm(q)
        np.testing.assert_allclose(q2, qn if qn[0] >= 0 else -qn, atol=1e-10)
        np.testing.assert_allclose(quat_to_rotmat(q2), R, atol=1e-12)


def test_quaternion_known_values_and_branches():
    # 90 degrees about z maps x to y; wxyz order.
    R = quat_to_rotmat([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    # 180 degree rotations hit the non-trace branches of Shepperd's method.
    for axis in np.eye(3):
        R = so3_exp(np.pi * axis)
        np.testing.assert_allclose(quat_to_rotmat(rotmat_to_quat(R)), R, atol=1e-12)
    with pytest.raises(ValueError):
        quat_to_rotmat([0, 0, 0, 0])
    with pytest.raises(ValueError):
        quat_to_rotmat([np.nan, 0, 0, 1])


def test_quaternion_tensors_batched_and_differentiable():
    q = np.random.default_rng(2).normal(size=(5, 2, 4))
    qt = torch.tensor(q, requires_grad=True)
    R = quat_to_rotmat(qt)
    assert R.shape == (5, 2, 3, 3) and R.dtype == torch.float64
    for i, j in np.ndindex(5, 2):
        np.testing.assert_allclose(R[i, j].detach().numpy(), quat_to_rotmat(q[i, j]),
                                   atol=1e-12)
    R.sum().backward()
    assert qt.grad is not None and bool(torch.isfinite(qt.grad).all())
    # a tensor quaternion of zero norm is clamped, not an error (training may pass through it)
    assert bool(torch.isfinite(quat_to_rotmat(torch.zeros(4))).all())


def test_so3_exp_skew_and_angle():
    rng = np.random.default_rng(2)
    v, w = rng.normal(size=3), rng.normal(size=3)
    np.testing.assert_allclose(skew(v) @ w, np.cross(v, w), atol=1e-12)
    for angle in (1e-8, 0.3, 2.0, np.pi - 1e-6):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = so3_exp(angle * axis)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert rotation_angle_deg(R) == pytest.approx(np.degrees(angle), abs=1e-6)
        np.testing.assert_allclose(R @ axis, axis, atol=1e-12)


def test_project_to_so3_fixes_scaled_rotation():
    for R in random_rotations(20, seed=3):
        noisy = 0.99995 * R + 1e-4 * np.random.default_rng(4).normal(size=(3, 3))
        P = project_to_so3(noisy)
        np.testing.assert_allclose(P @ P.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(P) == pytest.approx(1.0)
        assert rotation_angle_deg(P @ R.T) < 0.05
    # A reflection is turned into a proper rotation.
    assert np.linalg.det(project_to_so3(np.diag([1.0, 1.0, -1.0]))) == pytest.approx(1.0)


def test_invert_pose_and_camera_center():
    R = random_rotations(1, seed=5)[0]
    T = make_pose(R, [1.0, -2.0, 0.5])
    np.testing.assert_allclose(invert_pose(T) @ T, np.eye(4), atol=1e-12)
    c = camera_center(T)
    np.testing.assert_allclose(T[:3, :3] @ c + T[:3, 3], 0, atol=1e-12)
    np.testing.assert_allclose(invert_pose(T)[:3, 3], c, atol=1e-12)


def test_pose_error_units():
    R = random_rotations(1, seed=6)[0]
    T_gt = make_pose(R, [0.2, 0.1, 3.0])
    # Move the camera centre by 3 cm along world x and rotate by 2 degrees.
    T_wc = invert_pose(T_gt)
    T_wc[:3, 3] += [0.03, 0.0, 0.0]
    T_wc[:3, :3] = T_wc[:3, :3] @ so3_exp(np.radians(2.0) * np.array([0.0, 1.0, 0.0]))
    cm, deg = pose_error(invert_pose(T_wc), T_gt)
    assert cm == pytest.approx(3.0, abs=1e-9)
    assert deg == pytest.approx(2.0, abs=1e-9)
    assert pose_error(T_gt, T_gt) == pytest.approx((0.0, 0.0), abs=1e-6)


def test_recall_counts_failures_as_inf():
    t = [1.0, 3.0, 1.5, np.inf]
    r = [1.0, 1.0, 3.0, np.inf]
    out = recall(t, r)
    assert out['5cm5deg'] == pytest.approx(0.75)
    assert out['2cm2deg'] == pytest.approx(0.25)
    assert out['10cm10deg'] == pytest.approx(0.75)
    assert recall([], []) == {'5cm5deg': 0.0, '2cm2deg': 0.0, '10cm10deg': 0.0}
    assert recall([0.5], [0.5], thresholds=[(0.25, 1)]) == {'0.25cm1deg': 0.0}


def test_ros_pose_round_trip():
    rng = np.random.default_rng(7)
    for R in random_rotations(20, seed=8):
        T_cw = make_pose(R, rng.normal(size=3))
        p, q = pose_to_ros(T_cw)
        np.testing.assert_allclose(p, camera_center(T_cw), atol=1e-12)
        assert np.linalg.norm(q) == pytest.approx(1.0)
        # xyzw order: w is last and the rotation is the camera's orientation in the map.
        np.testing.assert_allclose(quat_to_rotmat([q[3], *q[:3]]), R.T, atol=1e-12)
        np.testing.assert_allclose(pose_from_ros(p, q), T_cw, atol=1e-12)


def test_pose_from_ros_rejects_bad_input():
    with pytest.raises(ValueError, match='NaN'):
        pose_from_ros([0, np.nan, 0], [0, 0, 0, 1])
    with pytest.raises(ValueError, match='NaN'):
        pose_from_ros([0, 0, 0], [0, 0, np.inf, 1])
    with pytest.raises(ValueError, match='norm'):
        pose_from_ros([0, 0, 0], [0, 0, 0, 2])
    with pytest.raises(ValueError, match='norm'):
        pose_from_ros([0, 0, 0], [0, 0, 0, 0])
    with pytest.raises(ValueError):
        pose_from_ros([0, 0], [0, 0, 0, 1])
    # Slightly off unit (float32 messages) is accepted.
    T = pose_from_ros([1, 2, 3], [0, 0, 0, 1.0004])
    np.testing.assert_allclose(camera_center(T), [1, 2, 3], atol=1e-12)
