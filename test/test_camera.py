# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of liteloc_ros.camera: projection, unprojection, scaling, undistortion, equality."""

import cv2
from liteloc_ros.camera import _undistort_maps, Camera, camera_mismatch, camera_record
import numpy as np
import pytest

DIST = np.array([-0.12, 0.03, 0.001, -0.0005, 0.0])


def random_points(n=500, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform([-1.0, -0.8, 1.0], [1.0, 0.8, 5.0], size=(n, 3))
    return X


@pytest.mark.parametrize('dist', [np.zeros(0), DIST])
def test_project_unproject_round_trip(dist):
    cam = Camera(640, 480, np.array([[500.0, 0, 321.5], [0, 505.0, 239.0], [0, 0, 1]]), dist)
    X = random_points()
    uv, valid = cam.project(X)
    assert valid.all() and uv.shape == (len(X), 2)
    back = cam.unproject(uv, X[:, 2])
    np.testing.assert_allclose(back, X, atol=1e-5)
    rays = cam.unproject(uv)
    np.testing.assert_allclose(rays[:, 2], 1.0)
    np.testing.assert_allclose(rays[:, :2], X[:, :2] / X[:, 2:], atol=1e-6)


def test_pinhole_projection_values_and_validity():
    cam = Camera.pinhole(640, 480, 500, 400, 320, 240)
    uv, valid = cam.project([[0, 0, 2], [0.2, -0.3, 2], [0, 0, -1]])
    np.testing.assert_allclose(uv[0], [320, 240])
    np.testing.assert_allclose(uv[1], [370, 180])
    assert valid.tolist() == [True, True, False]
    assert not cam.has_distortion
    assert cam.size == (640, 480)


def test_distortion_moves_points_outward_with_negative_k1():
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    ideal = Camera(640, 480, K)
    barrel = Camera(640, 480, K, [-0.2, 0, 0, 0])
    assert barrel.has_distortion
    assert not Camera(640, 480, K, np.zeros(4)).has_distortion
    X = np.array([[0.5, 0.4, 1.0]])
    r_ideal = np.linalg.norm(ideal.project(X)[0] - K[:2, 2])
    r_barrel = np.linalg.norm(barrel.project(X)[0] - K[:2, 2])
    assert r_barrel < r_ideal
    assert barrel.undistorted() == ideal


def test_scaled_keeps_rays():
    cam = Camera(640, 480, np.array([[500.0, 0, 320.5], [0, 500.0, 240.5], [0, 0, 1]]), DIST)
    small = cam.scaled(160, 120)
    assert small.size == (160, 120)
    np.testing.assert_allclose(small.K[:2], cam.K[:2] / 4)
    X = random_points(seed=1)
    np.testing.assert_allclose(small.project(X)[0], cam.project(X)[0] / 4, atol=1e-9)
    # Under the +0.5 pixel-centre convention, the image centre maps to the image centre.
    c = Camera.pinhole(640, 480, 500, 500, 320, 240).scaled(320, 240)
    np.testing.assert_allclose(c.K[:2, 2], [160, 120])


def test_undistort_image_matches_point_undistortion():
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    cam = Camera(320, 240, K, [-0.25, 0.05, 0, 0])
    img = np.zeros((240, 320), np.uint8)
    # A bright 3x3 spot centred on a distorted location of a known 3D point.
    X = np.array([[0.3, 0.2, 1.0]])
    u, v = cam.project(X)[0][0]
    i, j = int(v), int(u)
    img[i - 1:i + 2, j - 1:j + 2] = 255
    out = cam.undistort_image(img).astype(float)
    ys, xs = np.nonzero(out > 0)
    w = out[ys, xs]
    centre = np.array([np.sum((xs + 0.5) * w), np.sum((ys + 0.5) * w)]) / w.sum()
    expected = cam.undistorted().project(X)[0][0]
    # The spot is centred on pixel (j, i) i.e. (j + 0.5, i + 0.5), not exactly on (u, v).
    spot = cam.undistorted().project(cam.unproject([[j + 0.5, i + 0.5]]))[0][0]
    np.testing.assert_allclose(centre, spot, atol=0.5)
    assert np.linalg.norm(centre - expected) < 1.5
    assert cam.undistorted().undistort_image(img) is img


def test_undistort_image_is_opencvs_undistort_with_the_tables_kept():
    """The remap tables are computed once per camera; the image is cv2.undistort's."""
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    cam = Camera(320, 240, K, [-0.25, 0.05, 0.001, -0.002, 0.01])
    img = np.random.default_rng(0).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    K_cv = K.copy()
    K_cv[:2, 2] -= 0.5
    expected = cv2.undistort(img, K_cv, cam.dist)
    first = cam.undistort_image(img)
    assert np.abs(first.astype(int) - expected.astype(int)).max() <= 1
    hits = _undistort_maps.cache_info().hits
    again = Camera(320, 240, K.copy(), cam.dist.copy()).undistort_image(img)   # an equal camera
    assert _undistort_maps.cache_info().hits == hits + 1
    np.testing.assert_array_equal(again, first)


def test_invalid_cameras_rejected():
    with pytest.raises(ValueError):
        Camera(640, 480, np.eye(2))
    with pytest.raises(ValueError):
        Camera(0, 480, np.eye(3))
    with pytest.raises(ValueError):
        Camera(640, 480, np.diag([-1.0, 1.0, 1.0]))
    with pytest.raises(ValueError):
        Camera(640, 480, np.eye(3), [0.1, 0.2, 0.3])


def test_equality_and_hash():
    a = Camera.pinhole(640, 480, 500, 500, 320, 240)
    b = Camera.pinhole(640, 480, 500, 500, 320, 240)
    assert a == b and hash(a) == hash(b)
    assert a != Camera.pinhole(640, 480, 501, 500, 320, 240)
    assert a != Camera(640, 480, a.K, [0.1, 0, 0, 0])
    assert len({a, b}) == 1


def test_unproject_converges_at_strongly_distorted_corners():
    cam = Camera(640, 480, np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]),
                 [-0.3, 0.1, 0, 0, 0])
    u, v = np.meshgrid(np.linspace(0, 640, 17), np.linspace(0, 480, 13))
    uv = np.stack([u, v], -1).reshape(-1, 2)
    np.testing.assert_allclose(cam.project(cam.unproject(uv))[0], uv, atol=1e-6)


def test_field_of_view_and_record():
    cam = Camera.pinhole(640, 480, 525.0, 525.0, 320.0, 240.0)
    fov_x, fov_y = cam.fov_deg
    assert fov_x == pytest.approx(2 * np.degrees(np.arctan(320 / 525)))
    assert fov_y == pytest.approx(2 * np.degrees(np.arctan(240 / 525)))
    off = Camera.pinhole(640, 480, 525.0, 525.0, 300.0, 240.0)     # off-centre: both sides
    assert off.fov_deg[0] == pytest.approx(np.degrees(np.arctan(300 / 525) +
                                                      np.arctan(340 / 525)))
    record = camera_record([cam, cam.scaled(320, 240), off])
    assert record['count'] == 3 and record['sizes'] == [[320, 240], [640, 480]]
    assert record['aspect'] == pytest.approx([4 / 3, 4 / 3])
    assert record['fov_x_deg'][0] < record['fov_x_deg'][1]
    with pytest.raises(ValueError):
        camera_record([])


def test_camera_mismatch():
    cam = Camera.pinhole(640, 480, 525.0, 525.0, 320.0, 240.0)
    record = camera_record([cam])
    assert camera_mismatch(cam, record, 0.1) == ''
    assert camera_mismatch(cam.scaled(1280, 960), record, 0.1) == ''   # resolution alone: ok
    assert camera_mismatch(cam, None, 0.1) == ''                       # nothing to compare
    assert camera_mismatch(Camera.pinhole(640, 480, 500.0, 500.0, 320.0, 240.0), record,
                           0.1) == ''                                  # 4 % wider: tolerated
    wide = Camera.pinhole(640, 480, 300.0, 300.0, 320.0, 240.0)
    message = camera_mismatch(wide, record, 0.1)
    assert 'horizontal field of view' in message and 'vertical field of view' in message
    assert 'aspect' not in message and '10 %' in message
    cropped = Camera.pinhole(640, 360, 525.0, 525.0, 320.0, 180.0)     # 16:9 crop
    message = camera_mismatch(cropped, record, 0.1)
    assert 'aspect ratio 1.78' in message and 'horizontal' not in message
