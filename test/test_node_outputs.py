# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
What the node publishes, through real topics: base-frame poses, map -> odom, compressed input.

A scripted localizer returns a known camera pose, so every output can be checked exactly.
"""

import time

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import TransformStamped
from liteloc_msgs.msg import LocalizationStatus
from liteloc_ros.camera import Camera, camera_record
from liteloc_ros.geometry import interpolate_pose, invert_pose, make_pose, pose_to_ros, so3_exp
from liteloc_ros.localization.covariance import attached_frame_covariance
from liteloc_ros.ros.convert import camera_to_info, make_header, pose_from_msg, rgb_to_compressed
from liteloc_ros.ros.params import rigid_from_xyz_quat
from liteloc_ros.ros.transforms import matrix_to_transform, transform_to_matrix
from nav_msgs.msg import Odometry
from node_harness import CAM, next_stamp, RGB, ScriptedLocalizer
import numpy as np
import pytest
from tf2_msgs.msg import TFMessage

BASE_FROM_CAMERA = [0.25, -0.05, 0.6, -0.5, 0.5, -0.5, 0.5]
T_BASE_CAM = rigid_from_xyz_quat(BASE_FROM_CAMERA)
TF_PARAMS = {'base_frame': 'base_link', 'base_from_camera': BASE_FROM_CAMERA, 'publish_tf': True,
             'tf_rate': 20.0, 'transform_tolerance': 0.5, 'odom_tolerance_s': 0.1}


def _odometry(stamp: int, T_odom_base: np.ndarray, child: str = 'base_link') -> Odometry:
    msg = Odometry(header=make_header(stamp, 'odom'), child_frame_id=child)
    p, q = pose_to_ros(invert_pose(T_odom_base))
    msg.pose.pose.position.x, msg.pose.pose.position.y, msg.pose.pose.position.z = p
    o = msg.pose.pose.orientation
    o.x, o.y, o.z, o.w = q
    return msg


def _tf(stamp: int, T_odom_base: np.ndarray) -> TFMessage:
    t = TransformStamped(header=make_header(stamp, 'odom'), child_frame_id='base_link',
                         transform=matrix_to_transform(T_odom_base))
    return TFMessage(transforms=[t])


def _latest_map_odom(harness, after_ns: int):
    """Wait for a map -> odom received after ``after_ns`` (wall clock)."""
    return harness.wait_for(lambda: next((t for r, t in reversed(harness.tf) if r > after_ns),
                                         None), 10.0, 'map -> odom on /tf')


def test_base_frame_pose_and_covariance(scripted):
    harness, loc, node = scripted(base_frame='base_link', base_from_camera=BASE_FROM_CAMERA)
    stamp = next_stamp()
    harness.send(RGB, CAM, stamp)
    pose = harness.pose_for(stamp, 10.0)
    assert pose.header.frame_id == 'map'
    T_map_base = invert_pose(pose_from_msg(pose))
    T_map_cam = invert_pose(loc.T_cw)
    np.testing.assert_allclose(T_map_base, T_map_cam @ invert_pose(T_BASE_CAM), atol=1e-9)
    # the camera's optical centre is base_from_camera's translation in base coordinates
    np.testing.assert_allclose(invert_pose(T_map_base)[:3] @ np.append(T_map_cam[:3, 3], 1),
                               BASE_FROM_CAMERA[:3], atol=1e-9)
    cov = np.reshape(pose.pose.covariance, (6, 6))
    expected = attached_frame_covariance(loc.covariance, T_map_cam[:3, 3], T_map_base[:3, 3])
    np.testing.assert_allclose(cov, expected, rtol=1e-9, atol=1e-15)
    assert np.linalg.eigvalsh(cov).min() > 0


def test_map_to_odom_from_odometry_interpolated(scripted):
    # a long tolerance so that a delivery delayed by a loaded machine still reads as future-dated
    harness, loc, node = scripted(**{**TF_PARAMS, 'transform_tolerance': 5.0})
    stamp = next_stamp()
    T_a = make_pose(so3_exp([0.0, 0.0, 0.2]), [1.0, 0.5, 0.0])
    T_b = make_pose(so3_exp([0.0, 0.0, 0.3]), [1.2, 0.6, 0.0])
    harness.odom_pub.publish(_odometry(stamp - 40_000_000, T_a))
    harness.odom_pub.publish(_odometry(stamp + 60_000_000, T_b))
    time.sleep(0.2)
    t0 = time.time_ns()
    harness.send(RGB, CAM, stamp)
    status = harness.status_for(stamp, 10.0)
    assert status.status == LocalizationStatus.OK and status.reason == ''
    T_map_base = invert_pose(pose_from_msg(harness.pose_for(stamp, 5.0)))
    tf = _latest_map_odom(harness, t0)
    assert (tf.header.frame_id, tf.child_frame_id) == ('map', 'odom')
    T_odom_base = interpolate_pose(T_a, T_b, 0.4)
    np.testing.assert_allclose(transform_to_matrix(tf.transform) @ T_odom_base, T_map_base,
                               atol=1e-6)
    # republished at tf_rate, stamped now + transform_tolerance (AMCL's convention); 5 of
    # them take 0.25 s at 20 Hz, waited for up to 5 s so that a loaded machine reads the same
    t1 = time.time_ns()
    deadline, recent = time.monotonic() + 5.0, []
    while len(recent) < 5 and time.monotonic() < deadline:
        time.sleep(0.05)
        recent = [(r, t) for r, t in list(harness.tf) if r > t1]
    assert len(recent) >= 5
    for received, t in recent:
        stamp_ns = t.header.stamp.sec * 10**9 + t.header.stamp.nanosec
        assert 4.0e9 < stamp_ns - received <= 5.0e9


def test_map_to_odom_prefers_tf_and_reports_missing_odometry(scripted):
    harness, loc, node = scripted(**TF_PARAMS)
    stamp = next_stamp()
    harness.send(RGB, CAM, stamp)                       # nothing received yet: no correction
    status = harness.status_for(stamp, 10.0)
    assert status.status == LocalizationStatus.OK
    assert 'no map -> odom update' in status.reason and 'odom' in status.reason
    assert not harness.tf
    T_tf = make_pose(so3_exp([0.0, 0.0, -0.4]), [3.0, 0.0, 0.0])
    T_odom_msg = make_pose(np.eye(3), [9.0, 9.0, 0.0])
    stamp = next_stamp()
    harness.tf_pub.publish(_tf(stamp, T_tf))
    harness.odom_pub.publish(_odometry(stamp, T_odom_msg))
    time.sleep(0.2)
    t0 = time.time_ns()
    harness.send(RGB, CAM, stamp)
    assert harness.status_for(stamp, 10.0).reason == ''
    T_map_base = invert_pose(pose_from_msg(harness.pose_for(stamp, 5.0)))
    tf = _latest_map_odom(harness, t0)
    np.testing.assert_allclose(transform_to_matrix(tf.transform) @ T_tf, T_map_base, atol=1e-6)
    # odometry only, too far from the next stamp: no new correction, and the reason
    stamp = next_stamp()
    harness.odom_pub.publish(_odometry(stamp - 500_000_000, T_odom_msg))
    time.sleep(0.2)
    harness.send(RGB, CAM, stamp)
    status = harness.status_for(stamp, 10.0)
    assert status.status == LocalizationStatus.OK
    assert 'no map -> odom update' in status.reason and 'tolerance 0.100 s' in status.reason
    # the first diagnostics after that frame (those sent between the frames have no note):
    # still the last correction from /tf, and why there is no new one
    after = len(harness.diagnostics)
    harness.wait_for(lambda: len(harness.diagnostics) > after, 10.0, 'diagnostics')
    values = {kv.key: kv.value for kv in harness.diagnostics[after].status[0].values}
    assert values['map_to_odom'] == 'published' and values['odom_source'] == 'tf'
    assert 'tolerance 0.100 s' in values['map_to_odom_note']


@pytest.mark.parametrize('kind, why', [('nan', 'NaN'), ('child', "child_frame_id 'wheel'"),
                                       ('frame', "frame_id 'world'"), ('tf_nan', 'on /tf')])
def test_bad_odometry_is_reported_and_the_node_keeps_serving(scripted, kind, why):
    harness, loc, node = scripted(**TF_PARAMS)
    stamp = next_stamp()
    T = make_pose(np.eye(3), [1.0, 0.0, 0.0])
    if kind == 'tf_nan':
        msg = _tf(stamp, T)
        msg.transforms[0].transform.translation.x = float('nan')
        harness.tf_pub.publish(msg)
    else:
        msg = _odometry(stamp, T, child='wheel' if kind == 'child' else 'base_link')
        if kind == 'nan':
            msg.pose.pose.orientation.w = float('nan')
        if kind == 'frame':
            msg.header.frame_id = 'world'
        harness.odom_pub.publish(msg)
    status = harness.status_for(stamp, 10.0)
    assert status.status == LocalizationStatus.BAD_INPUT and why in status.reason
    stamp = next_stamp()
    harness.odom_pub.publish(_odometry(stamp, T))
    time.sleep(0.1)
    harness.send(RGB, CAM, stamp)
    status = harness.status_for(stamp, 10.0)
    assert status.status == LocalizationStatus.OK and status.reason == ''


@pytest.mark.parametrize('codec', ['jpeg', 'png'])
def test_compressed_images(scripted, codec):
    harness, loc, node = scripted(image_transport='compressed', image_pub='compressed')
    assert harness.image_pub.get_subscription_count() == 0       # raw topic not subscribed
    smooth = np.clip(np.cumsum(RGB.astype(int), axis=1) // 12, 0, 255).astype(np.uint8)
    stamp = next_stamp()
    harness.info_pub.publish(camera_to_info(CAM, make_header(stamp, 'cam')))
    time.sleep(0.05)
    harness.compressed_pub.publish(rgb_to_compressed(smooth, make_header(stamp, 'cam'), codec))
    assert harness.status_for(stamp, 10.0).status == LocalizationStatus.OK
    image = loc.calls[-1][0]
    if codec == 'png':
        np.testing.assert_array_equal(image, smooth)
    else:
        assert np.abs(image.astype(int) - smooth).mean() < 8
    for payload, fmt, reason in ((b'\xff\xd8\xff\xe0garbage', 'jpeg', 'corrupt'),
                                 (b'', 'png', 'no data'),
                                 (bytes(rgb_to_compressed(smooth, make_header(0, 'c')).data),
                                  '16UC1; compressedDepth png', 'unsupported')):
        stamp = next_stamp()
        msg = rgb_to_compressed(smooth, make_header(stamp, 'cam'), codec)
        msg.data, msg.format = payload, fmt
        harness.compressed_pub.publish(msg)
        status = harness.status_for(stamp, 10.0)
        assert status.status == LocalizationStatus.BAD_INPUT and reason in status.reason
    stamp = next_stamp()
    harness.compressed_pub.publish(rgb_to_compressed(RGB[:12], make_header(stamp, 'cam'), codec))
    assert '32x12' in harness.status_for(stamp, 10.0).reason      # size vs CameraInfo
    stamp = next_stamp()
    harness.compressed_pub.publish(rgb_to_compressed(smooth, make_header(stamp, 'cam'), codec))
    assert harness.status_for(stamp, 10.0).status == LocalizationStatus.OK


def test_camera_mismatch_is_reported_once(scripted):
    record = camera_record([CAM])
    loc = ScriptedLocalizer(meta={'cameras': record})
    harness, _, node = scripted(localizer=loc, diagnostics_period_s=0.1)
    stamp = next_stamp()
    harness.send(RGB, CAM, stamp)                            # the map's own camera: silent
    assert harness.status_for(stamp, 10.0).reason == ''
    wide = Camera(32, 24, np.array([[12.0, 0, 16], [0, 12.0, 12], [0, 0, 1]]))
    stamps = [next_stamp() for _ in range(3)]
    for s in stamps:
        harness.send(RGB, wide, s)
        status = harness.status_for(s, 10.0)
        assert status.status == LocalizationStatus.OK
        assert 'field of view' in status.reason and 'map' in status.reason
    diag = harness.diagnostic(lambda s, v: 'camera_mismatch' in v, 10.0)
    assert diag.level == DiagnosticStatus.WARN and 'horizontal field of view' in diag.message
    assert len(node._mismatch_logged) == 1                   # logged once, not per frame
    stamp = next_stamp()
    harness.send(RGB, CAM, stamp)                            # back to the right camera
    assert harness.status_for(stamp, 10.0).reason == ''
