# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Message conversions of ``liteloc_ros.ros.convert``: no rclpy, no ROS context."""

import cv2
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from liteloc_msgs.msg import LocalizationStatus
from liteloc_ros.camera import Camera
from liteloc_ros.geometry import make_pose, pose_error, so3_exp
from liteloc_ros.localization.results import LocalizationResult
from liteloc_ros.ros.convert import (camera_from_info, camera_to_info, compressed_to_rgb,
                                     error_status, image_to_rgb, make_header, ns_to_stamp,
                                     point_cloud, pose_from_msg, pose_stamped, pose_to_msg,
                                     result_to_status, rgb_to_compressed, rgb_to_image,
                                     stamp_to_ns)
import numpy as np
import pytest
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

RNG = np.random.default_rng(0)
RGB = RNG.integers(0, 256, size=(5, 7, 3), dtype=np.uint8)


def _image(encoding: str, pixels: np.ndarray, pad: int = 0) -> Image:
    h, w = pixels.shape[:2]
    rows = pixels.reshape(h, -1)
    padded = np.concatenate([rows, np.full((h, pad), 77, np.uint8)], axis=1)
    return Image(height=h, width=w, encoding=encoding, step=padded.shape[1],
                 data=padded.tobytes())


@pytest.mark.parametrize('pad', [0, 3])
@pytest.mark.parametrize('encoding, pixels', [
    ('rgb8', RGB),
    ('bgr8', RGB[:, :, ::-1]),
    ('rgba8', np.concatenate([RGB, np.full((5, 7, 1), 9, np.uint8)], axis=2)),
    ('bgra8', np.concatenate([RGB[:, :, ::-1], np.full((5, 7, 1), 9, np.uint8)], axis=2)),
])
def test_colour_encodings(encoding, pixels, pad):
    rgb = image_to_rgb(_image(encoding, np.ascontiguousarray(pixels), pad))
    assert rgb.dtype == np.uint8 and rgb.flags['C_CONTIGUOUS']
    np.testing.assert_array_equal(rgb, RGB)


@pytest.mark.parametrize('pad', [0, 1])
def test_mono8(pad):
    gray = RGB[:, :, 0].copy()
    rgb = image_to_rgb(_image('mono8', gray, pad))
    assert rgb.shape == (5, 7, 3)
    for c in range(3):
        np.testing.assert_array_equal(rgb[:, :, c], gray)


def test_big_endian_flag_is_irrelevant_for_8_bit():
    msg = _image('bgr8', np.ascontiguousarray(RGB[:, :, ::-1]))
    msg.is_bigendian = 1
    np.testing.assert_array_equal(image_to_rgb(msg), RGB)


@pytest.mark.parametrize('encoding', ['rgb16', '16UC1', 'yuv422', 'bayer_rggb8', '32FC1', ''])
def test_unsupported_encodings(encoding):
    msg = _image('rgb8', RGB)
    msg.encoding = encoding
    with pytest.raises(ValueError, match='unsupported image encoding'):
        image_to_rgb(msg)


def test_short_long_empty_and_bad_step():
    msg = _image('rgb8', RGB)
    msg.data = msg.data[:-1]
    with pytest.raises(ValueError, match='expected step'):
        image_to_rgb(msg)
    msg = _image('rgb8', RGB)
    msg.data = bytes(msg.data) + b'\0'
    with pytest.raises(ValueError, match='expected step'):
        image_to_rgb(msg)
    msg = _image('rgb8', RGB)
    msg.data = b''
    with pytest.raises(ValueError, match='has 0 bytes'):
        image_to_rgb(msg)
    with pytest.raises(ValueError, match='empty image'):
        image_to_rgb(Image(encoding='rgb8'))
    msg = _image('rgb8', RGB)
    msg.step = 7 * 3 - 1
    with pytest.raises(ValueError, match='shorter than a row'):
        image_to_rgb(msg)


def test_rgb_to_image_round_trip():
    header = make_header(1_500_000_123, 'cam')
    msg = rgb_to_image(RGB, header)
    assert (msg.encoding, msg.width, msg.height, msg.step) == ('rgb8', 7, 5, 21)
    assert msg.header.frame_id == 'cam' and stamp_to_ns(msg.header.stamp) == 1_500_000_123
    np.testing.assert_array_equal(image_to_rgb(msg), RGB)
    with pytest.raises(ValueError):
        rgb_to_image(RGB[:, :, 0], header)


def test_stamps():
    assert stamp_to_ns(ns_to_stamp(12_345_678_901)) == 12_345_678_901
    assert ns_to_stamp(2_000_000_001).sec == 2
    with pytest.raises(ValueError):
        ns_to_stamp(-1)


def _info(model: str, d, K=(500.0, 0, 319.5, 0, 510.0, 239.5, 0, 0, 1), w=640, h=480):
    return CameraInfo(width=w, height=h, distortion_model=model, d=list(d), k=list(K))


def test_camera_info_pinhole_half_pixel_shift():
    cam = camera_from_info(_info('plumb_bob', [0.0] * 5))
    assert cam.size == (640, 480) and not cam.has_distortion
    np.testing.assert_allclose(cam.K, [[500, 0, 320], [0, 510, 240], [0, 0, 1]])
    cam = camera_from_info(_info('', []))
    assert cam.dist.size == 0


@pytest.mark.parametrize('model, d', [
    ('plumb_bob', [0.1, -0.05, 0.001, 0.002, 0.01]),
    ('plumb_bob', [0.1, -0.05, 0.001, 0.002]),
    ('rational_polynomial', [0.1, -0.05, 0.001, 0.002, 0.01, 0.02, -0.01, 0.003]),
])
def test_camera_info_distortion(model, d):
    cam = camera_from_info(_info(model, d))
    assert cam.has_distortion
    np.testing.assert_allclose(cam.dist, d)
    # the distortion is OpenCV's: a distorted pixel unprojects to its undistorted ray
    ray = np.array([[0.3, -0.2, 1.0]])
    uv, _ = cam.project(ray)
    np.testing.assert_allclose(cam.unproject(uv), ray, atol=1e-6)
    back = camera_from_info(camera_to_info(cam, make_header(0, 'cam')))
    np.testing.assert_allclose(back.K, cam.K)
    np.testing.assert_allclose(back.dist[:len(d)], d)


@pytest.mark.parametrize('model, d, match', [
    ('equidistant', [0.1, 0.0, 0.0, 0.0], 'unsupported distortion model'),
    ('plumb_bob', [0.1, 0.2, 0.3], 'with 3 coefficients'),
    ('rational_polynomial', [0.1] * 5, 'with 5 coefficients'),
    ('', [0.1, 0.0, 0.0, 0.0, 0.0], 'without a distortion model'),
])
def test_camera_info_bad_distortion(model, d, match):
    with pytest.raises(ValueError, match=match):
        camera_from_info(_info(model, d))


def test_camera_info_uncalibrated():
    with pytest.raises(ValueError, match='uncalibrated'):
        camera_from_info(_info('plumb_bob', [0.0] * 5, K=[0.0] * 9))


def test_camera_info_binning_and_roi():
    info = _info('plumb_bob', [0.0] * 5)
    info.binning_x = info.binning_y = 2
    cam = camera_from_info(info)
    assert cam.size == (320, 240)
    np.testing.assert_allclose(cam.K, [[250, 0, 160], [0, 255, 120], [0, 0, 1]])
    info = _info('plumb_bob', [0.0] * 5)
    info.roi.x_offset, info.roi.y_offset, info.roi.width, info.roi.height = 100, 50, 200, 100
    cam = camera_from_info(info)
    assert cam.size == (200, 100)
    np.testing.assert_allclose(cam.K[:2, 2], [220, 190])


def test_camera_to_info_models():
    cam = Camera.pinhole(640, 480, 525, 525, 320, 240)
    info = camera_to_info(cam, make_header(0, 'cam'))
    assert info.distortion_model == 'plumb_bob' and list(info.d) == [0.0] * 5
    np.testing.assert_allclose(np.reshape(info.k, (3, 3))[:2, 2], [319.5, 239.5])
    np.testing.assert_allclose(np.reshape(info.p, (3, 4))[:, :3], np.reshape(info.k, (3, 3)))
    cam8 = Camera(640, 480, cam.K, np.full(8, 0.01))
    assert camera_to_info(cam8, make_header(0, 'c')).distortion_model == 'rational_polynomial'
    with pytest.raises(ValueError):
        camera_to_info(Camera(640, 480, cam.K, np.full(12, 0.01)), make_header(0, 'c'))


def _pose() -> np.ndarray:
    return make_pose(so3_exp([0.3, -0.5, 0.2]), [0.4, -1.2, 2.5])


def test_pose_round_trip_and_covariance():
    T_cw = _pose()
    cov = np.diag([1e-4, 2e-4, 3e-4, 1e-5, 2e-5, 3e-5])
    cov[0, 1] = cov[1, 0] = 5e-5
    msg = pose_to_msg(T_cw, cov, make_header(42, 'map'))
    assert msg.header.frame_id == 'map' and stamp_to_ns(msg.header.stamp) == 42
    np.testing.assert_allclose(np.reshape(msg.pose.covariance, (6, 6)), cov)
    # the message is the camera in the map: its position is the camera centre
    c = -T_cw[:3, :3].T @ T_cw[:3, 3]
    p = msg.pose.pose.position
    np.testing.assert_allclose([p.x, p.y, p.z], c)
    t_err, r_err = pose_error(pose_from_msg(msg), T_cw)
    assert t_err < 1e-9 and r_err < 1e-6
    unknown = pose_to_msg(T_cw, None, make_header(0, 'map'))
    np.testing.assert_allclose(np.reshape(unknown.pose.covariance, (6, 6)), -np.eye(6))
    with pytest.raises(ValueError):
        pose_to_msg(T_cw, np.eye(3), make_header(0, 'map'))
    # an EKF cannot fuse these: never published
    singular = np.diag([1e-4, 1e-4, 0.0, 1e-5, 1e-5, 1e-5])
    for bad, why in ((np.zeros((6, 6)), 'positive definite'), (singular, 'positive definite'),
                     (np.full((6, 6), np.nan), 'finite'), (np.triu(np.ones((6, 6))), 'symmetric')):
        with pytest.raises(ValueError, match=why):
            pose_to_msg(T_cw, bad, make_header(0, 'map'))
    ps = pose_stamped(T_cw, make_header(7, 'map'))
    assert isinstance(ps, PoseStamped)
    assert pose_error(pose_from_msg(ps), T_cw)[0] < 1e-9


def test_bad_prior_poses():
    msg = pose_to_msg(_pose(), None, make_header(0, 'map'))
    msg.pose.pose.orientation.w = float('nan')
    with pytest.raises(ValueError, match='NaN'):
        pose_from_msg(msg)
    msg = PoseWithCovarianceStamped()
    msg.pose.pose.orientation.x = msg.pose.pose.orientation.w = 1.0
    with pytest.raises(ValueError, match='norm'):
        pose_from_msg(msg)


def test_error_status():
    msg = error_status(make_header(5, 'cam'), LocalizationStatus.BAD_INPUT, 'why', 0.25, 3)
    assert msg.status == LocalizationStatus.BAD_INPUT and msg.reason == 'why'
    assert msg.pose_source == LocalizationStatus.SOURCE_NONE
    assert msg.frames_dropped == 3 and msg.latency == pytest.approx(0.25)
    assert msg.header.frame_id == 'cam'


def test_result_to_status():
    times = {'descriptors': 0.05, 'detection': 0.01, 'sparse_matching': 0.02,
             'sparse_pnp': 0.003, 'render': 0.2, 'coarse_match': 0.04, 'fine_match': 0.06,
             'clustering': 0.1, 'dense_pnp': 0.01, 'total': 0.5}
    ok = LocalizationResult(success=True, reason='', T_cw=_pose(), covariance=np.eye(6),
                            source='dense', sparse_inliers=120, dense_inliers=800,
                            dense_matches=20000, condensed_matches=1024, times=times,
                            dense_iterations=3)
    msg = result_to_status(ok, make_header(9, 'cam'), 0.6, 2)
    assert msg.dense_iterations == 3
    assert msg.status == LocalizationStatus.OK and msg.reason == ''
    assert msg.pose_source == LocalizationStatus.SOURCE_DENSE
    assert (msg.sparse_inliers, msg.dense_inliers, msg.dense_matches,
            msg.condensed_matches) == (120, 800, 20000, 1024)
    assert msg.time_render == pytest.approx(0.2) and msg.time_total == pytest.approx(0.5)
    assert msg.time_clustering == pytest.approx(0.1)
    assert msg.latency == pytest.approx(0.6) and msg.frames_dropped == 2
    lost = LocalizationResult(success=False, reason='too few inliers', T_cw=None,
                              covariance=None, source='none', sparse_inliers=3,
                              dense_inliers=0, dense_matches=0, condensed_matches=0,
                              times={'total': 0.1})
    msg = result_to_status(lost, make_header(9, 'cam'), 0.2, 0)
    assert msg.status == LocalizationStatus.LOST and msg.reason == 'too few inliers'
    assert msg.pose_source == LocalizationStatus.SOURCE_NONE and msg.time_render == 0.0


SMOOTH = np.clip(np.add.outer(np.arange(24) * 9, np.arange(32) * 7)[:, :, None]
                 + np.array([0, 40, 90]), 0, 255).astype(np.uint8)


@pytest.mark.parametrize('codec', ['jpeg', 'png'])
def test_compressed_round_trip(codec):
    msg = rgb_to_compressed(SMOOTH, make_header(5, 'cam'), codec)
    assert isinstance(msg, CompressedImage) and msg.format == f'rgb8; {codec} compressed bgr8'
    assert stamp_to_ns(msg.header.stamp) == 5 and msg.header.frame_id == 'cam'
    rgb = compressed_to_rgb(msg)
    assert rgb.shape == SMOOTH.shape and rgb.dtype == np.uint8 and rgb.flags['C_CONTIGUOUS']
    if codec == 'png':
        np.testing.assert_array_equal(rgb, SMOOTH)
    else:
        assert np.abs(rgb.astype(int) - SMOOTH).mean() < 3      # colours are not swapped
    msg.format = ''                                             # the payload decides
    assert compressed_to_rgb(msg).shape == SMOOTH.shape


def test_compressed_grey_alpha_and_bad_payloads():
    grey = SMOOTH[:, :, 1]
    ok, buf = cv2.imencode('.png', grey)
    rgb = compressed_to_rgb(CompressedImage(format='png', data=buf.tobytes()))
    np.testing.assert_array_equal(rgb, np.repeat(grey[:, :, None], 3, axis=2))
    ok, buf = cv2.imencode('.png', np.dstack([SMOOTH[:, :, ::-1], np.full((24, 32), 7, np.uint8)]))
    np.testing.assert_array_equal(compressed_to_rgb(CompressedImage(format='png',
                                                                    data=buf.tobytes())), SMOOTH)
    ok, buf = cv2.imencode('.png', grey.astype(np.uint16) * 100)
    with pytest.raises(ValueError, match='8-bit'):
        compressed_to_rgb(CompressedImage(format='png', data=buf.tobytes()))
    good = bytes(rgb_to_compressed(SMOOTH, make_header(0, 'c')).data)
    for fmt, data, why in (('jpeg', good[:40], 'corrupt'), ('jpeg', b'', 'no data'),
                           ('jpeg', b'\x00' * 100, 'corrupt'),
                           ('16UC1; compressedDepth png', good, 'unsupported'),
                           ('theora', good, 'unsupported')):
        with pytest.raises(ValueError, match=why):
            compressed_to_rgb(CompressedImage(format=fmt, data=data))
    with pytest.raises(ValueError, match='codec'):
        rgb_to_compressed(SMOOTH, make_header(0, 'c'), 'webp')


def test_point_cloud_fields_and_data():
    xyz = np.arange(12, dtype=np.float64).reshape(4, 3)
    msg = point_cloud(xyz, [0.1, 0.2, 0.3, 0.4], make_header(3, 'map'))
    assert (msg.width, msg.height, msg.point_step, msg.row_step) == (4, 1, 16, 64)
    assert [(f.name, f.offset) for f in msg.fields] == [('x', 0), ('y', 4), ('z', 8),
                                                        ('intensity', 12)]
    data = np.frombuffer(bytes(msg.data), '<f4').reshape(4, 4)
    np.testing.assert_allclose(data[:, :3], xyz)
    np.testing.assert_allclose(data[:, 3], [0.1, 0.2, 0.3, 0.4], rtol=1e-6)
    with pytest.raises(ValueError, match='intensities'):
        point_cloud(xyz, [0.1], make_header(3, 'map'))
