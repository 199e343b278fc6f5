# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of liteloc_ros.datasets on tiny generated files: every reader, detection, errors."""

import json
import logging
import re

import cv2
from liteloc_ros.camera import Camera
from liteloc_ros.datasets import Dataset, DatasetError, Frame, load_dataset, read_depth, read_image
from liteloc_ros.geometry import (camera_center, invert_pose, make_pose, quat_to_rotmat,
                                  rotmat_to_quat, so3_exp)
import numpy as np
import pytest


def write_image(path, w=8, h=6, value=100):
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.full((h, w, 3), value, np.uint8)
    img[0, 0] = (255, 0, 0)       # BGR blue at the top-left
    assert cv2.imwrite(str(path), img)


def random_pose(seed):
    rng = np.random.default_rng(seed)
    return make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3))


def assert_error(match_file, match_line, fn, *args, **kwargs):
    with pytest.raises(DatasetError) as info:
        fn(*args, **kwargs)
    msg = str(info.value)
    assert str(match_file) in msg, msg
    if match_line is not None:
        assert re.search(rf'{re.escape(str(match_file))}:{match_line}\b', msg), msg
    return msg


# ---------------------------------------------------------------- common form and image I/O

def test_read_image_and_depth(tmp_path):
    write_image(tmp_path / 'a.png')
    img = read_image(tmp_path / 'a.png')
    assert img.shape == (6, 8, 3) and img.dtype == np.uint8
    assert img[0, 0].tolist() == [0, 0, 255]          # converted to RGB
    assert_error(tmp_path / 'missing.png', None, read_image, tmp_path / 'missing.png')
    (tmp_path / 'bad.png').write_bytes(b'not an image')
    assert_error(tmp_path / 'bad.png', None, read_image, tmp_path / 'bad.png')

    depth = np.array([[0, 1000], [2500, 65535]], np.uint16)
    cv2.imwrite(str(tmp_path / 'd.png'), depth)
    cam = Camera.pinhole(2, 2, 1, 1, 1, 1)
    f = Frame('x', tmp_path / 'a.png', cam, np.eye(4), 'train', tmp_path / 'd.png')
    d = read_depth(f)
    assert d.dtype == np.float32
    np.testing.assert_allclose(d, [[0, 1.0], [2.5, 65.535]], rtol=1e-6)
    assert read_depth(Frame('y', tmp_path / 'a.png', cam, np.eye(4), 'test')) is None
    f.depth_path = tmp_path / 'a.png'                 # three channels
    assert_error(tmp_path / 'a.png', None, read_depth, f)


def test_frame_and_dataset_validation(tmp_path):
    cam = Camera.pinhole(8, 6, 5, 5, 4, 3)
    with pytest.raises(ValueError):
        Frame('x', tmp_path, cam, np.eye(3), 'train')
    with pytest.raises(ValueError):
        Frame('x', tmp_path, cam, np.eye(4), 'val')
    frames = [Frame(str(i), tmp_path, cam, np.eye(4), s) for i, s in
              enumerate(['train', 'test', 'train'])]
    ds = Dataset(tmp_path, 'colmap', frames)
    assert [f.name for f in ds.split('train')] == ['0', '2'] and len(ds) == 3
    with pytest.raises(ValueError):
        ds.split('val')


def test_unknown_layout_and_format(tmp_path):
    assert_error(tmp_path, None, load_dataset, tmp_path)
    assert_error(tmp_path / 'nope', None, load_dataset, tmp_path / 'nope')
    with pytest.raises(ValueError):
        load_dataset(tmp_path, format='kitti')


# ---------------------------------------------------------------- 7-Scenes

def make_7scenes(root, n=3, ext='png', depth=True):
    poses = {}
    for seq, split in (('seq-01', 'train'), ('seq-02', 'test')):
        for k in range(n):
            stem = root / seq / f'frame-{k:06d}'
            write_image(stem.with_name(stem.name + f'.color.{ext}'), 640, 480)
            T_cw = random_pose(k + 10 * (split == 'test'))
            T_wc = invert_pose(T_cw)
            T_wc[:3, :3] *= 0.99995                # as the real files: slightly scaled
            np.savetxt(f'{stem}.pose.txt', T_wc)
            if depth:
                cv2.imwrite(f'{stem}.depth.png', np.full((480, 640), 1500, np.uint16))
            poses[f'{seq}/frame-{k:06d}'] = T_cw
    (root / 'TrainSplit.txt').write_text('sequence1\n')
    (root / 'TestSplit.txt').write_text('Sequence2\n'.lower())
    return poses


def test_7scenes_reader(tmp_path):
    poses = make_7scenes(tmp_path)
    ds = load_dataset(tmp_path)
    assert ds.format == '7scenes' and ds.points3d is None
    assert [f.name for f in ds.split('train')] == [f'seq-01/frame-{k:06d}' for k in range(3)]
    assert len(ds.split('test')) == 3
    for f in ds.frames:
        R = f.T_cw[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(f.T_cw, poses[f.name], atol=1e-4)
        np.testing.assert_allclose(camera_center(f.T_cw), camera_center(poses[f.name]),
                                   atol=1e-12)
        np.testing.assert_allclose(f.camera.K, [[525, 0, 320], [0, 525, 240], [0, 0, 1]])
        np.testing.assert_allclose(f.depth_camera.K[0, 0], 585)
        assert f.depth_scale == 0.001
    np.testing.assert_allclose(read_depth(ds.frames[0]), 1.5)


def test_7scenes_intrinsics_files_override_and_registered(tmp_path):
    make_7scenes(tmp_path, n=1, ext='jpg', depth=False)
    K = np.array([[500.0, 0, 321], [0, 501, 239], [0, 0, 1]])
    np.savetxt(tmp_path / 'camera-intrinsics-color.txt', K)
    np.savetxt(tmp_path / 'camera-intrinsics-depth.txt', np.diag([580.0, 580, 1]))
    ds = load_dataset(tmp_path, format='7scenes')
    f = ds.frames[0]
    assert f.image_path.suffix == '.jpg' and f.depth_path is None
    np.testing.assert_allclose(f.camera.K, K)
    assert f.depth_camera.K[0, 0] == 580
    (tmp_path / 'registered_depth.txt').write_text('yes\n')
    assert load_dataset(tmp_path).frames[0].depth_camera is None
    cam = Camera.pinhole(640, 480, 600, 600, 320, 240)
    assert load_dataset(tmp_path, camera=cam).frames[0].camera == cam


def test_7scenes_default_intrinsics_scale_with_image_size(tmp_path):
    make_7scenes(tmp_path, n=1)
    for p in tmp_path.glob('seq-*/*.color.png'):
        write_image(p, 320, 240)
    np.testing.assert_allclose(load_dataset(tmp_path).frames[0].camera.K,
                               [[262.5, 0, 160], [0, 262.5, 120], [0, 0, 1]])


def test_7scenes_errors(tmp_path):
    make_7scenes(tmp_path, n=2)
    pose = tmp_path / 'seq-01' / 'frame-000001.pose.txt'
    good = pose.read_text()
    lines = good.splitlines()
    pose.write_text('\n'.join(lines[:2] + ['1 2 x 4'] + lines[3:]) + '\n')
    assert_error(pose, 3, load_dataset, tmp_path)
    pose.write_text('\n'.join(lines[:3]) + '\n')
    assert_error(pose, 4, load_dataset, tmp_path)
    pose.write_text('\n'.join(lines[:3] + ['1 2 3']) + '\n')
    assert_error(pose, 4, load_dataset, tmp_path)
    pose.write_text('\n'.join(lines[:3] + ['0 0 0 2']) + '\n')
    assert_error(pose, 4, load_dataset, tmp_path)
    pose.write_text('\n'.join(lines[:1] + ['nan 0 0 0'] + lines[2:]) + '\n')
    assert_error(pose, 2, load_dataset, tmp_path)
    pose.write_text(good)

    (tmp_path / 'TestSplit.txt').write_text('sequence2\nseq2\n')
    assert_error(tmp_path / 'TestSplit.txt', 2, load_dataset, tmp_path)
    (tmp_path / 'TestSplit.txt').write_text('\nsequence7\n')
    assert_error(tmp_path / 'TestSplit.txt', 2, load_dataset, tmp_path)
    (tmp_path / 'TestSplit.txt').unlink()
    msg = assert_error(tmp_path / 'TestSplit.txt', None, load_dataset, tmp_path)
    assert 'seq-02' in msg
    (tmp_path / 'TestSplit.txt').write_text('sequence2\n')

    (tmp_path / 'seq-02' / 'frame-000000.color.png').unlink()
    assert_error(tmp_path / 'seq-02' / 'frame-000000.color', None, load_dataset, tmp_path)
    np.savetxt(tmp_path / 'camera-intrinsics-depth.txt', np.eye(3)[:2])
    assert_error(tmp_path / 'camera-intrinsics-depth.txt', 3, load_dataset, tmp_path)


# ---------------------------------------------------------------- COLMAP

def colmap_text(root, wrap=False, cameras=None, points=True):
    """Write a COLMAP text model in root/sparse/0 and images in root/images."""
    model = root / 'sparse' / '0'
    model.mkdir(parents=True)
    num = (lambda v: f'np.float64({float(v)!r})') if wrap else (lambda v: repr(float(v)))
    cameras = cameras or [
        'SIMPLE_PINHOLE 8 6 5.0 4.0 3.0', 'PINHOLE 8 6 5.0 6.0 4.0 3.0',
        'SIMPLE_RADIAL 8 6 5.0 4.0 3.0 0.01', 'RADIAL 8 6 5.0 4.0 3.0 0.01 -0.02',
        'OPENCV 8 6 5.0 6.0 4.0 3.0 0.01 -0.02 0.001 0.002']
    lines = ['# Camera list with one line of data per camera:']
    for i, c in enumerate(cameras, 1):
        tok = c.split()
        lines.append(' '.join([str(i)] + tok[:3] + [num(float(v)) for v in tok[3:]]))
    (model / 'cameras.txt').write_text('\n'.join(lines) + '\n')
    lines = ['# Image list with two lines of data per image:', '#   IMAGE_ID, ...']
    poses = {}
    for i in range(1, len(cameras) + 1):
        T = random_pose(i)
        q, t = rotmat_to_quat(T[:3, :3]), T[:3, 3]
        name = f'im{i}.png'
        poses[name] = T
        vals = ' '.join(num(v) for v in [*(2 * q), *t])    # quaternion need not be unit
        lines += [f'{i} {vals} {i} {name}', '1.0 2.0 7 3.0 4.0 -1' if i == 2 else '']
        write_image(root / 'images' / name)
    (model / 'images.txt').write_text('\n'.join(lines) + '\n')
    pts = ['# 3D point list', '7 1.0 2.0 3.0 10 20 30 0.5 2 0'] if points else ['# none']
    (model / 'points3D.txt').write_text('\n'.join(pts) + '\n')
    return model, poses


@pytest.mark.parametrize('wrap', [False, True])
def test_colmap_text_reader(tmp_path, wrap, caplog):
    model, poses = colmap_text(tmp_path, wrap=wrap)
    (tmp_path / 'list_test.txt').write_text('im2.png\n\nim5.png\n')
    with caplog.at_level(logging.WARNING):
        ds = load_dataset(tmp_path)
    assert (sum('np.float64' in r.message for r in caplog.records) == 2) == wrap
    assert ds.format == 'colmap'
    assert [f.name for f in ds.split('test')] == ['im2.png', 'im5.png']
    for f in ds.frames:
        np.testing.assert_allclose(f.T_cw, poses[f.name], atol=1e-12)
        assert f.image_path == tmp_path / 'images' / f.name
    cams = [f.camera for f in ds.frames]
    np.testing.assert_allclose(cams[0].K, [[5, 0, 4], [0, 5, 3], [0, 0, 1]])
    assert not cams[0].has_distortion
    np.testing.assert_allclose(cams[1].K, [[5, 0, 4], [0, 6, 3], [0, 0, 1]])
    np.testing.assert_allclose(cams[2].dist, [0.01, 0, 0, 0])
    np.testing.assert_allclose(cams[3].dist, [0.01, -0.02, 0, 0])
    np.testing.assert_allclose(cams[4].dist, [0.01, -0.02, 0.001, 0.002])
    np.testing.assert_allclose(ds.points3d, [[1, 2, 3]])
    # The model directory itself, with the images found next to it.
    assert len(load_dataset(model, format='colmap').frames) == 5


def test_colmap_binary_reader(tmp_path):
    pycolmap = pytest.importorskip('pycolmap')
    model, poses = colmap_text(tmp_path / 'text')
    rec = pycolmap.Reconstruction(str(model))
    binary = tmp_path / 'bin'
    (binary / 'sparse').mkdir(parents=True)
    rec.write_binary(str(binary / 'sparse'))
    (binary / 'images').symlink_to(tmp_path / 'text' / 'images')
    ds = load_dataset(binary)
    ref = load_dataset(tmp_path / 'text')
    assert [f.name for f in ds.frames] == [f.name for f in ref.frames]
    for a, b in zip(ds.frames, ref.frames):
        np.testing.assert_allclose(a.T_cw, b.T_cw, atol=1e-9)
        assert a.camera == b.camera
    np.testing.assert_allclose(ds.points3d, ref.points3d)


def test_colmap_empty_points_give_none(tmp_path):
    colmap_text(tmp_path, points=False)
    assert load_dataset(tmp_path).points3d is None


def test_colmap_errors(tmp_path):
    model, _ = colmap_text(tmp_path)
    cams = model / 'cameras.txt'
    good = cams.read_text()
    cams.write_text(good.replace('PINHOLE 8 6 5.0 6.0', 'PINHOLE 8 6 5.0 abc', 1))
    assert_error(cams, 3, load_dataset, tmp_path)
    cams.write_text(good.replace('OPENCV', 'FISHEYE'))
    msg = assert_error(cams, 6, load_dataset, tmp_path)
    assert 'FISHEYE' in msg
    cams.write_text(good + '9 PINHOLE 8 6 1 2 3\n')
    assert_error(cams, 7, load_dataset, tmp_path)
    cams.write_text(good)

    images = model / 'images.txt'
    good = images.read_text()
    lines = good.splitlines()
    bad = lines[4].split()
    bad[8] = '42'
    images.write_text('\n'.join(lines[:4] + [' '.join(bad)] + lines[5:]) + '\n')
    msg = assert_error(images, 5, load_dataset, tmp_path)
    assert '42' in msg
    images.write_text('\n'.join(lines[:4] + ['2 0.5 0.5'] + lines[5:]) + '\n')
    assert_error(images, 5, load_dataset, tmp_path)
    images.write_text(good)

    (tmp_path / 'images' / 'im3.png').unlink()
    assert_error(images, 7, load_dataset, tmp_path)
    write_image(tmp_path / 'images' / 'im3.png')
    (tmp_path / 'list_test.txt').write_text('im1.png\nim9.png\n')
    assert_error(tmp_path / 'list_test.txt', 2, load_dataset, tmp_path)


# ---------------------------------------------------------------- Cambridge

def make_cambridge(root, nvm=False, w=48, h=27):
    header = 'Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n'
    poses = {}
    for split, seeds in (('train', (1, 2, 3)), ('test', (4,))):
        rows = []
        for s in seeds:
            T = random_pose(s)
            c, q = camera_center(T), rotmat_to_quat(T[:3, :3])
            name = f'seq{s}/frame{s:05d}.png'
            write_image(root / name, w, h)
            poses[name] = T
            rows.append(' '.join([name] + [f'{v:.12f}' for v in [*c, *q]]))
        (root / f'dataset_{split}.txt').write_text(header + '\n'.join(rows) + '\n')
    if nvm:
        lines = ['NVM_V3 ', '', '3']
        for s, f in ((1, 1600.0), (2, 1700.0), (3, 1650.0)):
            lines.append(f'seq{s}/frame{s:05d}.jpg {f} 1 0 0 0 0 0 0 1e-8 0')
        (root / 'reconstruction.nvm').write_text('\n'.join(lines) + '\n0\n')
    return poses


def test_cambridge_reader_default_intrinsics(tmp_path):
    poses = make_cambridge(tmp_path)
    ds = load_dataset(tmp_path)
    assert ds.format == 'cambridge'
    assert len(ds.split('train')) == 3 and [f.name for f in ds.split('test')] == [
        'seq4/frame00004.png']
    for f in ds.frames:
        np.testing.assert_allclose(f.T_cw, poses[f.name], atol=1e-9)
        np.testing.assert_allclose(f.camera.K, [[1670 / 40, 0, 24], [0, 1670 / 40, 13.5],
                                                [0, 0, 1]])


def test_cambridge_nvm_intrinsics(tmp_path):
    make_cambridge(tmp_path, nvm=True, w=1920, h=1080)
    ds = load_dataset(tmp_path)
    f1, f2, f3, f4 = ds.frames
    assert f1.camera.K[0, 0] == 1600 and f2.camera.K[0, 0] == 1700
    np.testing.assert_allclose(f1.camera.dist, [-1e-8 * 1600 ** 2, 0, 0, 0])
    assert f4.camera.K[0, 0] == 1650 and not f4.camera.has_distortion   # median, not in NVM
    np.testing.assert_allclose(f1.camera.K[:2, 2], [960, 540])


def test_cambridge_errors(tmp_path):
    make_cambridge(tmp_path, nvm=True)
    path = tmp_path / 'dataset_train.txt'
    lines = path.read_text().splitlines()
    path.write_text('\n'.join(lines[:4] + [lines[4] + ' 7'] + lines[5:]) + '\n')
    assert_error(path, 5, load_dataset, tmp_path)
    path.write_text('\n'.join(lines[:5] + [lines[5].replace('.', ',', 2)]) + '\n')
    assert_error(path, 6, load_dataset, tmp_path)
    path.write_text('\n'.join(lines[:3] + ['missing.png 0 0 0 1 0 0 0']) + '\n')
    msg = assert_error(path, 4, load_dataset, tmp_path)
    assert 'missing.png' in msg
    path.write_text('\n'.join(lines) + '\n')
    nvm = tmp_path / 'reconstruction.nvm'
    nvm.write_text(nvm.read_text().replace('1700.0', 'f'))
    assert_error(nvm, 5, load_dataset, tmp_path)
    nvm.write_text('NVM_V3\n\n5\na.jpg 1 1 0 0 0 0 0 0 0 0\n')
    assert_error(nvm, 5, load_dataset, tmp_path)


# ---------------------------------------------------------------- NeRF

def nerf_frame(name, T_cw):
    T_wc_gl = invert_pose(T_cw) @ np.diag([1.0, -1.0, -1.0, 1.0])
    return {'file_path': name, 'transform_matrix': T_wc_gl.tolist()}


def test_nerf_blender_style(tmp_path):
    poses = {}
    for split, seeds in (('train', (1, 2)), ('test', (3,))):
        frames = []
        for s in seeds:
            write_image(tmp_path / split / f'r_{s}.png', 40, 30)
            poses[f'{split}/r_{s}'] = random_pose(s)
            frames.append(nerf_frame(f'./{split}/r_{s}', poses[f'{split}/r_{s}']))
        (tmp_path / f'transforms_{split}.json').write_text(
            json.dumps({'camera_angle_x': 2 * np.arctan(20 / 50.0), 'frames': frames}))
    ds = load_dataset(tmp_path)
    assert ds.format == 'nerf'
    assert [f.name for f in ds.split('train')] == ['train/r_1', 'train/r_2']
    assert [f.name for f in ds.split('test')] == ['test/r_3']
    for f in ds.frames:
        np.testing.assert_allclose(f.T_cw, poses[f.name], atol=1e-12)
        np.testing.assert_allclose(f.camera.K, [[50, 0, 20], [0, 50, 15], [0, 0, 1]])
        assert f.image_path.suffix == '.png'


def test_nerf_axes_flip_is_opencv(tmp_path):
    # OpenGL camera at the origin looking down world -z (its +z points backwards).
    write_image(tmp_path / 'a.jpg')
    (tmp_path / 'transforms.json').write_text(json.dumps({
        'fl_x': 10, 'fl_y': 11, 'cx': 4.5, 'cy': 3.25, 'w': 8, 'h': 6,
        'k1': 0.1, 'frames': [{'file_path': 'a.jpg', 'transform_matrix': np.eye(4).tolist()}]}))
    f = load_dataset(tmp_path).frames[0]
    assert f.split == 'train' and f.camera.dist[0] == 0.1
    np.testing.assert_allclose(f.camera.K, [[10, 0, 4.5], [0, 11, 3.25], [0, 0, 1]])
    uv, valid = f.camera.undistorted().project((f.T_cw @ [0, 0, -2.0, 1])[None, :3])
    assert valid[0]
    np.testing.assert_allclose(uv[0], [4.5, 3.25])
    # World +y (OpenGL up) appears above the centre: smaller v.
    uv, _ = f.camera.undistorted().project((f.T_cw @ [0, 0.5, -2.0, 1])[None, :3])
    assert uv[0, 1] < 3.25


def test_nerf_errors(tmp_path):
    write_image(tmp_path / 'a.png')
    path = tmp_path / 'transforms.json'
    path.write_text('{"fl_x": 10,\n "frames": [\n  {"file_path": "a"\n  }\n  oops]}')
    assert_error(path, 5, load_dataset, tmp_path)
    frame = {'file_path': 'a', 'transform_matrix': np.eye(4).tolist()}
    path.write_text(json.dumps({'frames': [frame]}))
    msg = assert_error(path, None, load_dataset, tmp_path)
    assert 'frames[0]' in msg
    path.write_text(json.dumps({'fl_x': 'ten', 'frames': [frame]}))
    assert_error(path, None, load_dataset, tmp_path)
    path.write_text(json.dumps({'fl_x': 10, 'frames': [frame, {**frame, 'file_path': 'b'}]}))
    msg = assert_error(path, None, load_dataset, tmp_path)
    assert 'frames[1]' in msg
    bad = {**frame, 'transform_matrix': [[1, 0], [0, 1]]}
    path.write_text(json.dumps({'fl_x': 10, 'frames': [bad]}))
    assert_error(path, None, load_dataset, tmp_path)


def test_quaternion_helpers_consistent_with_readers():
    # COLMAP / Cambridge quaternions are world-to-camera (w, x, y, z).
    T = random_pose(5)
    np.testing.assert_allclose(quat_to_rotmat(rotmat_to_quat(T[:3, :3])), T[:3, :3],
                               atol=1e-12)
