# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""The node's ``imu_topic``: gravity reaches the localizer in camera axes, through real topics."""

from liteloc_msgs.msg import LocalizationStatus
from liteloc_ros.geometry import rotmat_to_quat, so3_exp
from liteloc_ros.ros.convert import make_header
from liteloc_ros.ros.params import rigid_from_xyz_quat
from liteloc_ros.ros.transforms import stamp_to_ns
from node_harness import CAM, next_stamp, RGB
import numpy as np
from sensor_msgs.msg import Imu

BASE_FROM_CAMERA = [0.25, -0.05, 0.6, -0.5, 0.5, -0.5, 0.5]
T_BASE_CAM = rigid_from_xyz_quat(BASE_FROM_CAMERA)
IMU_PARAMS = {'base_frame': 'base_link', 'base_from_camera': BASE_FROM_CAMERA,
              'imu_topic': '/imu/data', 'imu_tolerance_s': 0.05}


def _imu(stamp: int, R_world_base: np.ndarray) -> Imu:
    msg = Imu(header=make_header(stamp, 'base_link'))
    w, x, y, z = (float(v) for v in rotmat_to_quat(R_world_base))
    msg.orientation.w, msg.orientation.x, msg.orientation.y, msg.orientation.z = w, x, y, z
    return msg


def test_imu_gravity_reaches_the_localizer_in_camera_axes(scripted):
    harness, loc, node = scripted(**IMU_PARAMS)
    # no IMU sample yet: the frame is localized, and its status says the roll is searched
    stamp = next_stamp()
    harness.send(RGB, CAM, stamp)
    status = harness.status_for(stamp, 10.0)
    assert status.status == LocalizationStatus.OK
    assert 'no Imu sample within 0.050 s' in status.reason
    assert loc.ups[-1] is None
    # a base pitched and rolled a little: the up in the optical frame, by the mount
    R_world_base = so3_exp([0.05, -0.1, 0.8])
    stamp = next_stamp()
    harness.imu_pub.publish(_imu(stamp - 20_000_000, R_world_base))
    harness.wait_for(lambda: node._gravity.up_in_camera('camera', stamp, T_BASE_CAM)[0]
                     is not None, 5.0, 'the Imu sample')
    harness.send(RGB, CAM, stamp)
    status = harness.status_for(stamp, 10.0)
    assert status.status == LocalizationStatus.OK and status.reason == ''
    np.testing.assert_allclose(loc.ups[-1], T_BASE_CAM[:3, :3].T @ R_world_base.T @ [0, 0, 1],
                               atol=1e-9)


def test_malformed_imu_is_reported_and_the_node_keeps_serving(scripted):
    harness, loc, node = scripted(**IMU_PARAMS)
    bad_stamp = next_stamp()
    bad = _imu(bad_stamp, np.eye(3))
    bad.orientation.w = float('nan')
    harness.imu_pub.publish(bad)
    status = harness.status_for(bad_stamp, 10.0)
    assert status.status == LocalizationStatus.BAD_INPUT and 'Imu rejected' in status.reason
    stamp = next_stamp()
    harness.send(RGB, CAM, stamp)
    assert harness.status_for(stamp, 10.0).status == LocalizationStatus.OK
    assert loc.ups[-1] is None
    assert stamp_to_ns(harness.pose_for(stamp, 5.0).header.stamp) == stamp
