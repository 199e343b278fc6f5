# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of the up direction an IMU gives a camera: orientation, accelerometer, mount, stamps."""

from geometry_msgs.msg import TransformStamped
from liteloc_ros.geometry import make_pose, rotmat_to_quat, so3_exp
from liteloc_ros.localization.upright import roll_deg, rz, up_roll
from liteloc_ros.ros.convert import make_header
from liteloc_ros.ros.frames import Frames
from liteloc_ros.ros.gravity import Gravity, GRAVITY_MPS2, imu_up
from liteloc_ros.ros.params import PARAMETERS, rigid_from_xyz_quat, settings_from
from liteloc_ros.ros.transforms import matrix_to_transform
import numpy as np
import pytest
from sensor_msgs.msg import Imu
from tf2_msgs.msg import TFMessage

UP = np.array([0.0, 0.0, 1.0])
#: An optical frame on a base (REP 103): z forward along base x, x right, y down.
T_BASE_CAM = rigid_from_xyz_quat([0.2, 0.0, 0.5, -0.5, 0.5, -0.5, 0.5])
STAMP = 5 * 10**9


def _imu(R_world_imu=None, accel=None, frame='imu_link', stamp=STAMP) -> Imu:
    """Return an Imu message with an orientation (``R_world_imu``) or only an acceleration."""
    msg = Imu(header=make_header(stamp, frame))
    if R_world_imu is None:
        msg.orientation_covariance[0] = -1.0
    else:
        w, x, y, z = rotmat_to_quat(R_world_imu)
        msg.orientation.w, msg.orientation.x, msg.orientation.y, msg.orientation.z = \
            float(w), float(x), float(y), float(z)
    if accel is None:
        msg.linear_acceleration_covariance[0] = -1.0
    else:
        a = msg.linear_acceleration
        a.x, a.y, a.z = (float(v) for v in accel)
    return msg


def _frames(**params) -> Frames:
    defaults = {spec.name: spec.default for spec in PARAMETERS}
    return Frames(settings_from(dict(defaults, map='m.liteloc', **params)))


def test_up_from_orientation_or_accelerometer():
    R = so3_exp([0.3, -0.2, 0.7])                        # the IMU's attitude in a z-up frame
    up, why = imu_up(_imu(R_world_imu=R))
    np.testing.assert_allclose(up, R.T @ UP, atol=1e-9)
    assert why == ''
    # no orientation: an IMU at rest measures +1 g along up
    up, why = imu_up(_imu(accel=GRAVITY_MPS2 * (R.T @ UP)))
    np.testing.assert_allclose(up, R.T @ UP, atol=1e-9)
    # an IMU that accelerates tells no up; neither does one that reports nothing
    up, why = imu_up(_imu(accel=[0.0, 0.0, 14.0]))
    assert up is None and 'accelerates' in why
    up, why = imu_up(_imu())
    assert up is None and 'neither' in why
    bad = _imu(R_world_imu=R)
    bad.orientation.w = float('nan')
    with pytest.raises(ValueError, match='quaternion'):
        imu_up(bad)
    with pytest.raises(ValueError, match='finite'):
        imu_up(_imu(accel=[0.0, float('inf'), 9.8]))


@pytest.mark.parametrize('roll', [0.0, 35.0, -90.0, 160.0])
def test_imu_in_base_frame_gives_the_roll_of_the_camera(roll):
    # a base tilted a little, its camera rolled about the optical axis by the mount
    T_world_base = make_pose(so3_exp([0.02, -0.03, 1.1]), [1.0, 2.0, 0.0])
    T_base_cam = T_BASE_CAM @ make_pose(rz(roll).T, np.zeros(3))
    T_cw = np.linalg.inv(T_world_base @ T_base_cam)
    gravity = Gravity(_frames(base_frame='base_link'), 0.05, 'base_link')
    gravity.add(_imu(R_world_imu=T_world_base[:3, :3], frame='base_link'))
    up, why = gravity.up_in_camera('camera_optical', STAMP + 10**7, T_base_cam)
    assert why == ''
    np.testing.assert_allclose(up, T_cw[:3, :3] @ UP, atol=1e-9)
    assert up_roll(up) == pytest.approx(roll_deg(T_cw, UP), abs=1e-6)
    assert gravity.diagnostics()['imu_up_frames'] == '1'


def test_imu_mount_from_tf_and_stale_samples():
    frames = _frames()
    T_cam_imu = make_pose(so3_exp([1.2, 0.1, -0.4]), [0.0, 0.05, 0.0])
    gravity = Gravity(frames, 0.05, '')
    R = so3_exp([0.1, 0.0, 0.3])
    gravity.add(_imu(R_world_imu=R))
    up, why = gravity.up_in_camera('camera_optical', STAMP, None)
    assert up is None and 'waiting for the Imu mount camera_optical -> imu_link' in why
    t = TransformStamped(header=make_header(0, 'camera_optical'), child_frame_id='imu_link',
                         transform=matrix_to_transform(T_cam_imu))
    assert frames.add_transforms(TFMessage(transforms=[t]), static=True) == []
    up, why = gravity.up_in_camera('camera_optical', STAMP, None)
    np.testing.assert_allclose(up, T_cam_imu[:3, :3] @ R.T @ UP, atol=1e-9)
    # an IMU in the image's own frame needs no mount
    gravity.add(_imu(R_world_imu=R, frame='camera_optical', stamp=STAMP + 10**8))
    up, _ = gravity.up_in_camera('camera_optical', STAMP + 10**8, None)
    np.testing.assert_allclose(up, R.T @ UP, atol=1e-9)
    # no sample near the image's stamp: no up, and the reason says the roll is searched
    up, why = gravity.up_in_camera('camera_optical', STAMP + 10**9, None)
    assert up is None and 'no Imu sample within 0.050 s' in why
    values = gravity.diagnostics()
    assert values['imu_up_frames'] == '2' and values['imu_missed_frames'] == '2'
    with pytest.raises(ValueError, match='frame_id'):
        gravity.add(_imu(R_world_imu=R, frame=''))
