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

"""Frames of ``liteloc_ros.ros.transforms`` and ``params.rigid_from_xyz_quat``: no rclpy."""

from geometry_msgs.msg import Transform
from liteloc_ros.geometry import invert_pose, make_pose, pose_to_ros, rotation_angle_deg, so3_exp
from liteloc_ros.ros.convert import make_header
from liteloc_ros.ros.params import rigid_from_xyz_quat, StartupError
from liteloc_ros.ros.transforms import (base_pose, interpolate_pose, map_to_odom,
                                        matrix_to_transform, odometry_sample, PoseBuffer,
                                        transform_to_matrix)
from nav_msgs.msg import Odometry
import numpy as np
import pytest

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


def test_pose_buffer_lookup():
    buf = PoseBuffer(horizon_ns=10_000_000_000)
    assert buf.lookup(0, 100)[1] == 'no odometry received yet'
    T0 = make_pose(np.eye(3), [0.0, 0.0, 0.0])
    T1 = make_pose(so3_exp([0.0, 0.0, 0.1]), [1.0, 0.0, 0.0])
    buf.add(2_000_000_000, T1)                  # out of order on purpose
    buf.add(1_000_000_000, T0)
    T, why = buf.lookup(1_250_000_000, tolerance_ns=1_000_000_000)
    assert why == '' and T[0, 3] == pytest.approx(0.25)
    T, _ = buf.lookup(2_000_000_000, tolerance_ns=0)
    np.testing.assert_array_equal(T, T1)                                  # exact sample
    T, _ = buf.lookup(1_400_000_000, tolerance_ns=500_000_000)           # only T0 near
    np.testing.assert_array_equal(T, T0)
    T, _ = buf.lookup(2_050_000_000, tolerance_ns=100_000_000)           # held, not extrapolated
    np.testing.assert_array_equal(T, T1)
    T, why = buf.lookup(3_000_000_000, tolerance_ns=100_000_000)
    assert T is None and 'within 0.100 s' in why and '1.000 s away' in why
    buf.add(15_000_000_000, T0)                                           # horizon: old ones go
    assert len(buf) == 1
    buf.clear()
    assert len(buf) == 0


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
