# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Dataset readers on the real research data (located by ``conftest.py``), and the convention proof.

The proof: SIFT matches between neighbouring views must obey the epipolar geometry of the
ground-truth poses and intrinsics as read (median Sampson error below 2 px), while the same
matches under a wrong convention (poses inverted) must not.
"""

import logging

import cv2
from liteloc_ros.datasets import load_dataset, read_depth, read_image
from liteloc_ros.geometry import invert_pose, skew
import numpy as np
import pytest

pytestmark = pytest.mark.shared
logger = logging.getLogger(__name__)

STRECHA = ['Herz-Jesus-P8', 'castle-P19', 'entry-P10', 'fountain-P11']
_SIFT_CACHE = {}


def sift(frame):
    """SIFT keypoints (pixel centres at +0.5) and descriptors of a frame, cached."""
    key = str(frame.image_path)
    if key not in _SIFT_CACHE:
        grey = cv2.cvtColor(read_image(frame.image_path), cv2.COLOR_RGB2GRAY)
        kps, desc = cv2.SIFT_create(nfeatures=2000).detectAndCompute(grey, None)
        # OpenCV keypoints put pixel centres at integers; ours are at +0.5.
        _SIFT_CACHE[key] = (np.array([k.pt for k in kps]) + 0.5, desc)
    return _SIFT_CACHE[key]


def sampson_errors(f1, f2, invert=False):
    """Sampson distances (px) of ratio-test SIFT matches under the ground-truth geometry."""
    x1, d1 = sift(f1)
    x2, d2 = sift(f2)
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    good = [m for m, n in knn if m.distance < 0.75 * n.distance]
    h1 = np.c_[x1[[m.queryIdx for m in good]], np.ones(len(good))]
    h2 = np.c_[x2[[m.trainIdx for m in good]], np.ones(len(good))]
    T1, T2 = f1.T_cw, f2.T_cw
    if invert:
        T1, T2 = invert_pose(T1), invert_pose(T2)
    T21 = T2 @ invert_pose(T1)
    E = skew(T21[:3, 3]) @ T21[:3, :3]
    F = np.linalg.inv(f2.camera.K).T @ E @ np.linalg.inv(f1.camera.K)
    Fx1, Ftx2 = h1 @ F.T, h2 @ F
    num = np.abs(np.sum(h2 * Fx1, 1))
    den = np.sqrt(Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2)
    return num / den


def test_shared_7scenes_redkitchen_loads(shared_data):
    root = shared_data('7scenes', 'redkitchen')
    ds = load_dataset(root)
    assert ds.format == '7scenes'
    train, test = ds.split('train'), ds.split('test')
    assert len(train) == 630 and len(test) == 70
    assert train[0].name == 'seq-01/frame-000000' and test[0].name == 'seq-03/frame-000000'
    for f in ds.frames:
        R = f.T_cw[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
        assert f.image_path.is_file() and f.depth_path.is_file()
        np.testing.assert_allclose(f.camera.K, [[525, 0, 320], [0, 525, 240], [0, 0, 1]])
        np.testing.assert_allclose(f.depth_camera.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    # Poses agree with the raw files up to the SO(3) projection.
    raw = np.loadtxt(root / 'seq-01' / 'frame-000000.pose.txt')
    np.testing.assert_allclose(invert_pose(train[0].T_cw)[:3, 3], raw[:3, 3], atol=1e-12)
    np.testing.assert_allclose(invert_pose(train[0].T_cw)[:3, :3], raw[:3, :3], atol=1e-3)
    img, depth = read_image(train[0].image_path), read_depth(train[0])
    assert img.shape == (480, 640, 3)
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    valid = depth[depth > 0]
    assert valid.size > 0.5 * depth.size and 0.3 < np.median(valid) < 5.0


@pytest.mark.parametrize('scene', STRECHA)
def test_shared_strecha_scene_loads(shared_data, scene):
    root = shared_data('strecha', scene)
    ds = load_dataset(root)
    assert ds.format == 'colmap' and ds.points3d is None
    lines = (root / 'sparse' / '0' / 'images.txt').read_text().splitlines()
    n_images = sum(1 for s in lines if s.strip() and not s.startswith('#'))
    assert len(ds.frames) == n_images
    test_names = (root / 'list_test.txt').read_text().split()
    assert sorted(f.name for f in ds.split('test')) == sorted(test_names)
    assert len(ds.split('train')) == n_images - len(test_names)
    img = read_image(ds.frames[0].image_path)
    for f in ds.frames:
        assert f.image_path.is_file()
        assert f.camera.size == (img.shape[1], img.shape[0]) == (768, 512)
        R = f.T_cw[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


@pytest.mark.slow
def test_shared_7scenes_epipolar_sampson(shared_data):
    train = load_dataset(shared_data('7scenes', 'redkitchen')).split('train')
    errors, wrong = [], []
    for i in (0, 125, 250, 375, 500):
        e = sampson_errors(train[i], train[i + 10])
        logger.info('redkitchen %d-%d: %d matches, median Sampson %.2f px', i, i + 10, len(e),
                    np.median(e))
        assert len(e) > 50
        errors.append(e)
        wrong.append(sampson_errors(train[i], train[i + 10], invert=True))
    assert np.median(np.concatenate(errors)) < 2.0
    assert np.median(np.concatenate(wrong)) > 4.0


@pytest.mark.slow
@pytest.mark.parametrize('scene', STRECHA)
def test_shared_strecha_epipolar_sampson(shared_data, scene):
    frames = load_dataset(shared_data('strecha', scene)).frames
    errors, wrong = [], []
    for f1, f2 in zip(frames[:-1], frames[1:]):
        e = sampson_errors(f1, f2)
        logger.info('%s %s-%s: %d matches, median Sampson %.2f px', scene, f1.name, f2.name,
                    len(e), np.median(e))
        assert len(e) > 50
        errors.append(e)
        wrong.append(sampson_errors(f1, f2, invert=True))
    assert np.median(np.concatenate(errors)) < 2.0
    assert np.median(np.concatenate(wrong)) > 4.0
