# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of liteloc_ros.datasets.synthetic: determinism, layout, colour/depth/pose consistency."""

import cv2
from liteloc_ros.datasets import load_dataset, read_depth, read_image
from liteloc_ros.datasets.synthetic import generate_scene
from liteloc_ros.geometry import camera_center, invert_pose, make_pose, so3_exp
import numpy as np
import pytest

SMALL = {'n_train': 8, 'n_test': 3, 'width': 160, 'height': 120}


@pytest.fixture(scope='module')
def scene(tmp_path_factory):
    return generate_scene(tmp_path_factory.mktemp('synthetic') / 'scene', seed=3, **SMALL)


def test_deterministic_bytes(scene, tmp_path):
    again = generate_scene(tmp_path / 'again', seed=3, **SMALL)
    files = sorted(p.relative_to(scene) for p in scene.rglob('*') if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob('*') if p.is_file())
    assert len(files) == 3 * (8 + 3) + 5
    for rel in files:
        assert (scene / rel).read_bytes() == (again / rel).read_bytes(), rel
    other = generate_scene(tmp_path / 'other', seed=4, **SMALL)
    assert ((other / 'seq-01' / 'frame-000000.color.png').read_bytes()
            != (scene / 'seq-01' / 'frame-000000.color.png').read_bytes())


def test_loads_as_7scenes(scene):
    ds = load_dataset(scene)
    assert ds.format == '7scenes'
    train, test = ds.split('train'), ds.split('test')
    assert len(train) == 8 and len(test) == 3
    f = train[0]
    assert f.name == 'seq-01/frame-000000'
    assert f.camera.size == (160, 120)
    np.testing.assert_allclose(f.camera.K, [[525 / 4, 0, 80], [0, 525 / 4, 60], [0, 0, 1]])
    assert f.depth_camera is None                  # registered depth
    img, depth = read_image(f.image_path), read_depth(f)
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    assert depth.shape == (120, 160) and depth.dtype == np.float32
    assert np.all(depth > 0.1) and np.all(depth < 8.0)   # closed room: every pixel hits
    assert img.std() > 20                              # textured, not flat
    # Test views lie between training views, off the training path.
    c_train = np.array([camera_center(t.T_cw) for t in train])
    for t in test:
        dist = np.linalg.norm(c_train - camera_center(t.T_cw), axis=1)
        assert 0.04 < dist.min() < 1.0


def _reproject(fa, fb, T_cw_b):
    """Colour difference of A's pixels seen in B through A's depth, and a visibility mask."""
    img_a = read_image(fa.image_path).astype(np.float32)
    img_b = read_image(fb.image_path).astype(np.float32)
    depth_a, depth_b = read_depth(fa), read_depth(fb)
    h, w = depth_a.shape
    i, j = np.mgrid[0:h, 0:w]
    uv = np.stack([j.ravel() + 0.5, i.ravel() + 0.5], 1)
    X_a = fa.camera.unproject(uv, depth_a.ravel())
    T_ba = T_cw_b @ invert_pose(fa.T_cw)
    X_b = X_a @ T_ba[:3, :3].T + T_ba[:3, 3]
    uv_b, front = fb.camera.project(X_b)
    # cv2.remap samples at integer pixel centres: subtract 0.5 (pixel centres at +0.5).
    mx = (uv_b[:, 0] - 0.5).astype(np.float32).reshape(h, w)
    my = (uv_b[:, 1] - 0.5).astype(np.float32).reshape(h, w)
    inside = front.reshape(h, w) & (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
    z_seen = cv2.remap(depth_b, mx, my, cv2.INTER_NEAREST)
    visible = inside & (np.abs(z_seen - X_b[:, 2].reshape(h, w)) < 0.01 + 0.01 * z_seen)
    col_b = cv2.remap(img_b, mx, my, cv2.INTER_LINEAR)
    diff = np.abs(col_b - img_a).mean(-1)
    return diff, visible


def test_depth_pose_consistency(scene):
    ds = load_dataset(scene)
    train = ds.split('train')
    for a, b in ((0, 1), (3, 4), (7, 0)):
        fa, fb = train[a], train[b]
        diff, visible = _reproject(fa, fb, fb.T_cw)
        assert visible.mean() > 0.3, (a, b)
        assert np.median(diff[visible]) < 6.0, (a, b)
        assert np.mean(diff[visible] < 20.0) > 0.85, (a, b)
        # The check has power: a 1 degree rotation error of B's pose breaks it.
        T_wrong = make_pose(so3_exp(np.radians([0.0, 1.0, 0.0])), [0, 0, 0]) @ fb.T_cw
        diff_w, vis_w = _reproject(fa, fb, T_wrong)
        assert np.median(diff_w[visible]) > 2 * np.median(diff[visible]), (a, b)


def test_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError):
        generate_scene(tmp_path, n_train=0)
    with pytest.raises(ValueError):
        generate_scene(tmp_path, width=4)
