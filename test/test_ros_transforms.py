# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Frames of ``liteloc_ros.ros.transforms`` and ``params.rigid_from_xyz_quat``: no rclpy."""

import math

from geometry_msgs.msg import Transform, TransformStamped
from liteloc_ros.geometry import (interpolate_pose, invert_pose, make_pose, pose_to_ros,
                                  rotation_angle_deg, so3_exp)
from liteloc_ros.ros.convert import make_header
from liteloc_ros.ros.params import camera_mount, rigid_from_xyz_quat, StartupError
from liteloc_ros.ros.transforms import (base_pose, fill_unknown, GATE_SIGMAS, gate_widening,
                                        map_to_odom, matrix_to_transform, odometry_sample,
                                        pose_variances, transform_edges, transform_to_matrix)
from nav_msgs.msg import Odometry
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from tf2_msgs.msg import TFMessage

RNG = np.random.default_rng(3)


def _random_pose() -> np.ndarray:
    return make_pose(so3_exp(RNG.normal(size=3)), RNG.normal(size=3))


def test_base_pose_and_map_to_odom_compose():
    T_map_cam, T_base_cam, T_odom_base = _random_pose(), _random_pose(), _random_pose()
    T_map_base = base_pose(T_map_cam, T_base_cam)
    np.testing.assert_allclose(T_map_base @ T_base_cam, T_map_cam, atol=1e-12)
    T_map_odom = map_to_odom(T_map_base, T_odom_base)
    np.testing.assert_allclose(T_map_odom @ T_odom_base, T_map_base, atol=1e-12)


def test_rigid_from_xyz_quat():
    # REP 103 optical frame (z forward, x right, y down) inside a base_link (x forward, z up)
    T = rigid_from_xyz_quat([0.1, 0.2, 0.3, -0.5, 0.5, -0.5, 0.5])
    np.testing.assert_allclose(T[:3, 3], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], [1, 0, 0], atol=1e-12)   # optical z
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, -1, 0], atol=1e-12)  # optical x
    np.testing.assert_allclose(rigid_from_xyz_quat([0, 0, 0, 0, 0, 0, 1.0000001]), np.eye(4),
                               atol=1e-6)
    for values, why in (([0, 0, 0, 0, 0, 0, 2.0], 'norm 2'), ([0, 0, 0, 0, 0, 0, 0.0], 'norm 0'),
                        ([0, np.inf, 0, 0, 0, 0, 1.0], 'NaN or infinite'),
                        ([0, 0, 0, 1.0], '7 values')):
        with pytest.raises(StartupError, match=why):
            rigid_from_xyz_quat(values)


def test_interpolate_pose():
    T_a = make_pose(so3_exp([0.0, 0.0, 0.2]), [0.0, 0.0, 0.0])
    T_b = make_pose(so3_exp([0.0, 0.0, 0.6]), [1.0, 2.0, 0.0])
    np.testing.assert_allclose(interpolate_pose(T_a, T_b, 0.0), T_a, atol=1e-12)
    np.testing.assert_allclose(interpolate_pose(T_a, T_b, 1.0), T_b, atol=1e-12)
    mid = interpolate_pose(T_a, T_b, 0.25)
    np.testing.assert_allclose(mid[:3, 3], [0.25, 0.5, 0.0])
    np.testing.assert_allclose(mid[:3, :3], so3_exp([0.0, 0.0, 0.3]), atol=1e-12)
    # near-opposite rotations take the short way round
    T_c = make_pose(so3_exp([0.0, 0.0, 3.1]), [0, 0, 0])
    T_d = make_pose(so3_exp([0.0, 0.0, -3.1]), [0, 0, 0])
    half = interpolate_pose(T_c, T_d, 0.5)
    assert rotation_angle_deg(half[:3, :3] @ so3_exp([0, 0, np.pi]).T) < 1e-6


def _odometry(T_odom_base, frame='odom', child='base_link') -> Odometry:
    msg = Odometry(header=make_header(7, frame), child_frame_id=child)
    p, q = pose_to_ros(invert_pose(T_odom_base))
    msg.pose.pose.position.x, msg.pose.pose.position.y, msg.pose.pose.position.z = p
    o = msg.pose.pose.orientation
    o.x, o.y, o.z, o.w = q
    return msg


def test_odometry_sample_and_transforms():
    T = _random_pose()
    stamp, got = odometry_sample(_odometry(T), 'odom', 'base_link')
    assert stamp == 7
    np.testing.assert_allclose(got, T, atol=1e-12)
    odometry_sample(_odometry(T, frame='/odom', child='/base_link'), 'odom', 'base_link')
    odometry_sample(_odometry(T, frame=''), 'odom', 'base_link')          # empty frame: ok
    with pytest.raises(ValueError, match="child_frame_id 'wheel'"):
        odometry_sample(_odometry(T, child='wheel'), 'odom', 'base_link')
    with pytest.raises(ValueError, match="frame_id 'world'"):
        odometry_sample(_odometry(T, frame='world'), 'odom', 'base_link')
    bad = _odometry(T)
    bad.pose.pose.position.y = float('nan')
    with pytest.raises(ValueError, match='NaN'):
        odometry_sample(bad, 'odom', 'base_link')
    np.testing.assert_allclose(transform_to_matrix(matrix_to_transform(T)), T, atol=1e-12)
    t = Transform()
    t.rotation.w = 0.5
    with pytest.raises(ValueError, match='norm'):
        transform_to_matrix(t)


def _rviz_covariance(var_xy=0.25, var_yaw=(math.pi / 12) ** 2):
    cov = np.zeros((6, 6))
    cov[0, 0] = cov[1, 1] = var_xy
    cov[5, 5] = var_yaw
    return cov.reshape(-1).tolist()


def test_initial_pose_unknown_components_come_from_the_reference():
    """Zero variances (RViz's z, roll, pitch) are taken from the last pose, not forced to 0."""
    var = pose_variances(_rviz_covariance())
    np.testing.assert_allclose(var, [0.25, 0.25, 0, 0, 0, (math.pi / 12) ** 2])
    given = make_pose(Rotation.from_euler('z', 0.7).as_matrix(), [2.0, -1.0, 0.0])
    ref = make_pose(Rotation.from_euler('ZYX', [-0.2, 0.05, 0.1]).as_matrix(), [9.0, 9.0, 0.3])
    got = fill_unknown(given, var, ref)
    np.testing.assert_allclose(got[:3, 3], [2.0, -1.0, 0.3], atol=1e-12)
    yaw, pitch, roll = Rotation.from_matrix(got[:3, :3]).as_euler('ZYX')
    np.testing.assert_allclose([roll, pitch, yaw], [0.1, 0.05, 0.7], atol=1e-12)
    np.testing.assert_array_equal(fill_unknown(given, var, None), given)
    full = np.full(6, 1e-3)                             # all known: the given pose stays
    np.testing.assert_allclose(fill_unknown(given, full, ref), given, atol=1e-12)
    with pytest.raises(ValueError, match='negative'):
        pose_variances([-1.0] + [0.0] * 35)
    with pytest.raises(ValueError, match='36'):
        pose_variances([0.0] * 6)


def test_gate_widening_uses_only_the_known_standard_deviations():
    dt, dr = gate_widening(pose_variances(_rviz_covariance()))
    assert dt == pytest.approx(GATE_SIGMAS * math.sqrt(0.5))
    assert dr == pytest.approx(GATE_SIGMAS * 15.0)
    assert gate_widening(np.zeros(6)) == (0.0, 0.0)      # unknown: today's fixed gates


def test_transform_edges_and_camera_mount_choice():
    T = _random_pose()
    good = TransformStamped(header=make_header(5, '/base_link'), child_frame_id='camera_link',
                            transform=matrix_to_transform(T))
    bad = TransformStamped(header=make_header(6, 'odom'), child_frame_id='base_footprint')
    bad.transform.rotation.w = 0.5
    (p, c, stamp, got, err), (_, _, _, none, why) = transform_edges(
        TFMessage(transforms=[good, bad]))
    assert (p, c, stamp, err) == ('base_link', 'camera_link', 5, '')
    np.testing.assert_allclose(got, T, atol=1e-12)
    assert none is None and 'odom -> base_footprint rejected' in why and 'norm' in why
    assert camera_mount('auto', np.eye(4)) == 'tf'
    assert camera_mount('auto', T) == 'parameter'
    assert camera_mount('tf', T) == 'tf' and camera_mount('parameter', np.eye(4)) == 'parameter'
