# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""``liteloc-map --bag``: the synthetic scene written as a robot bag and read back."""

import json
import logging

import cv2
from liteloc_ros import mapfile
from liteloc_ros.camera import Camera
from liteloc_ros.datasets import Frame, load_dataset
from liteloc_ros.datasets.rosbag import BagConf, BagError, conf_from_args, read_bag
from liteloc_ros.datasets.rosbag_writer import (DEPTH_TOPIC, drift, image_stamps,
                                                T_BASE_LINK, T_LINK_OPTICAL, write_robot_bag)
from liteloc_ros.datasets.synthetic import generate_scene
from liteloc_ros.geometry import (camera_center, invert_pose, make_pose, rotation_angle_deg,
                                  rotmat_to_quat, so3_exp)
from liteloc_ros.mapping import init_points, pipeline
import numpy as np
import pytest
import torch

IMAGES = '/camera/image_raw'
START = 1_700_000_000_000_000_000


@pytest.fixture(scope='module')
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp('bagscene')
    generate_scene(root / 'scene', seed=1, n_train=16, n_test=2, width=160, height=120)
    return root, load_dataset(root / 'scene').split('train')


@pytest.fixture(scope='module')
def bag(scene):
    root, frames = scene
    return write_robot_bag(frames, root / 'robot', depth=True, odometry=True)


def _keep_all(path, **kw) -> BagConf:
    return BagConf(path, IMAGES, **{'keyframe_distance': 0, 'keyframe_angle': 0,
                                    'blur_threshold': 0, **kw})


def _max_error(got, frames) -> float:
    return max(float(np.abs(g.T_cw - f.T_cw).max()) for g, f in zip(got, frames))


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_tf_chain_poses_equal_the_ground_truth(scene, tmp_path, storage):
    _, frames = scene
    path = write_robot_bag(frames, tmp_path / 'bag', storage=storage, start_ns=START)
    ds, meta = read_bag(_keep_all(path), tmp_path / 'out')
    assert [f.name for f in ds.frames] == [f'frame-{i:06d}' for i in range(len(frames))]
    assert _max_error(ds.frames, frames) < 1e-9
    cam = ds.frames[0].camera
    assert cam.size == frames[0].camera.size and not cam.has_distortion
    np.testing.assert_allclose(cam.K, frames[0].camera.K, atol=1e-12)
    assert all(f.image_path.is_file() and f.image_path.suffix == '.jpg' for f in ds.frames)
    assert meta['image_topic'] == IMAGES + '/compressed'          # found by itself
    assert meta['camera_info_topic'] == '/camera/camera_info'
    assert meta['pose_source']['tf_chain'] == ['map', 'odom', 'base_link', 'camera_link',
                                               'camera_optical_frame']
    assert meta['kept'][3] == {'name': 'frame-000003',
                               'stamp_ns': image_stamps(4, 10.0, START)[3]}


def test_the_bag_is_a_real_robot_layout(scene, bag, tmp_path):
    # the static mounting is not the identity and /tf stamps miss the image stamps
    assert rotation_angle_deg(T_BASE_LINK[:3, :3]) > 5 and np.linalg.norm(T_LINK_OPTICAL[:3, 3])
    from rosbags.highlevel import AnyReader
    with AnyReader([bag]) as reader:
        tf_stamps = {t for c, t, _ in reader.messages() if c.topic == '/tf'}
        image_times = {t for c, t, _ in reader.messages() if c.topic.endswith('compressed')}
    assert tf_stamps and not tf_stamps & image_times


def test_pose_topic_and_tum_file_compose_with_tf(scene, bag, tmp_path):
    _, frames = scene
    stamps = image_stamps(len(frames), 10.0, START)
    # Odometry: base_link in odom, composed with the static base_link -> camera mounting
    ds, meta = read_bag(_keep_all(bag, pose_topic='/odom', map_frame='odom'), tmp_path / 'a')
    T_odom_cam = [invert_pose(drift((s - START) * 1e-9)) @ invert_pose(f.T_cw)
                  for s, f in zip(stamps, frames)]
    for got, T in zip(ds.frames, T_odom_cam):
        np.testing.assert_allclose(invert_pose(got.T_cw), T, atol=1e-9)
    assert meta['pose_source']['pose_frame'] == 'base_link'          # Odometry's child
    # the same odometry with --map-frame map: TF's map -> odom takes it into the map
    ds, meta = read_bag(_keep_all(bag, pose_topic='/odom'), tmp_path / 'a2')
    assert _max_error(ds.frames, frames) < 1e-9 and meta['pose_source']['frame_id'] == 'odom'
    # TUM file of the camera in the map (default pose frame: the camera)
    tum = tmp_path / 'traj.txt'
    lines = ['# stamp tx ty tz qx qy qz qw']
    for s, f in zip(stamps, frames):
        T = invert_pose(f.T_cw)
        w, x, y, z = rotmat_to_quat(T[:3, :3])
        lines.append(f'{s // 10**9}.{s % 10**9:09d} ' + ' '.join(
            f'{v:.17g}' for v in (*T[:3, 3], x, y, z, w)))
    tum.write_text('\n'.join(lines) + '\n')
    ds, meta = read_bag(_keep_all(bag, poses_tum=tum), tmp_path / 'b')
    assert _max_error(ds.frames, frames) < 1e-9
    assert meta['pose_source']['kind'] == 'tum'


def test_keyframe_blur_and_tolerance_rules(scene, tmp_path, caplog):
    _, frames = scene
    path = write_robot_bag(frames, tmp_path / 'bag', tf_gaps=[5], blur=[3, 9])
    ds, meta = read_bag(_keep_all(path, blur_threshold=0.3), tmp_path / 'o1')
    names = [f.name for f in ds.frames]
    assert 'frame-000005' not in names                        # no /tf within 0.05 s
    assert 'frame-000003' not in names and 'frame-000009' not in names     # blurred
    assert meta['dropped'] == {'no_pose': 1, 'blurred': 2, 'keyframe': 0}
    # a tolerance wider than the /tf gap keeps the frame, interpolated across the gap
    ds, meta = read_bag(_keep_all(path, pose_tolerance=0.1), tmp_path / 'o2')
    assert meta['dropped']['no_pose'] == 0 and _max_error(ds.frames[:5], frames[:5]) < 1e-9
    # keyframes: each kept frame moved or turned enough since the last kept one, each dropped
    # one did not
    caplog.set_level(logging.INFO)
    conf = BagConf(path, IMAGES, keyframe_distance=0.9, keyframe_angle=40.0, blur_threshold=0,
                   pose_tolerance=0.1)
    ds, meta = read_bag(conf, tmp_path / 'o3')
    kept = {f.name for f in ds.frames}
    assert 0 < meta['dropped']['keyframe'] == len(frames) - len(kept)
    last = frames[0]
    for i, f in enumerate(frames[1:], 1):
        moved = np.linalg.norm(camera_center(f.T_cw) - camera_center(last.T_cw))
        turned = rotation_angle_deg(f.T_cw[:3, :3] @ last.T_cw[:3, :3].T)
        name = f'frame-{i:06d}'
        assert (name in kept) == (moved >= 0.9 or turned >= 40.0), name
        last = f if name in kept else last
    assert 'dropped 0 with no pose within 0.1 s, 0 blurred' in caplog.text
    assert f"{meta['dropped']['keyframe']} by keyframe distance 0.9 m" in caplog.text


def test_depth_is_placed_by_tf(scene, tmp_path):
    _, frames = scene
    ds, meta = read_bag(_keep_all(write_robot_bag(frames, tmp_path / 'reg', depth=True),
                                  depth_topic=DEPTH_TOPIC), tmp_path / 'o1')
    assert meta['frames_with_depth'] == len(frames)
    f = ds.frames[2]
    assert f.depth_camera is None and f.T_color_depth is None                # registered
    from liteloc_ros.datasets import read_depth
    np.testing.assert_allclose(read_depth(f), read_depth(frames[2]), atol=1e-6)
    T_cd = make_pose(so3_exp([0.0, 0.05, 0.0]), [0.025, 0.0, 0.0])
    path = write_robot_bag(frames, tmp_path / 'apart', depth=True,
                           depth_frame='depth_optical_frame', T_color_depth=T_cd)
    ds, _ = read_bag(_keep_all(path, depth_topic=DEPTH_TOPIC), tmp_path / 'o2')
    for f in ds.frames:
        np.testing.assert_allclose(f.T_color_depth, T_cd, atol=1e-9)
        assert f.depth_camera == f.camera


def _cli_error(capsys, args) -> str:
    capsys.readouterr()
    assert pipeline.cli(args) == 2
    err = capsys.readouterr().err                   # progress bars, then the error line
    lines = [x for x in err.replace('\r', '\n').splitlines() if x.startswith('liteloc-map:')]
    assert len(lines) == 1 and 'Traceback' not in err, err
    return lines[0]


def test_bad_input_is_one_line_and_exit_status_2(scene, bag, tmp_path, capsys):
    _, frames = scene
    out = tmp_path / 'm.liteloc'
    base = ['--bag', str(bag), '--out', str(out), '--work-dir', str(tmp_path / 'w')]
    msg = _cli_error(capsys, base + ['--image-topic', '/nope'])
    assert "'/nope' is not in the bag" in msg and '/camera/camera_info [' in msg
    msg = _cli_error(capsys, base + ['--image-topic', IMAGES, '--camera-info-topic', '/ci'])
    assert "CameraInfo topic '/ci' is not in the bag" in msg
    msg = _cli_error(capsys, base + ['--image-topic', DEPTH_TOPIC])
    assert "unsupported image encoding '16UC1'" in msg
    msg = _cli_error(capsys, base + ['--image-topic', IMAGES, '--map-frame', 'world'])
    assert "frame 'world' is not in the TF tree" in msg
    broken = write_robot_bag(frames, tmp_path / 'broken', drop_edges=['base_link'])
    msg = _cli_error(capsys, ['--bag', str(broken), '--out', str(out), '--image-topic', IMAGES])
    assert "chain up from 'camera_optical_frame' ends at 'base_link'" in msg
    no_map = write_robot_bag(frames, tmp_path / 'no_map', drop_edges=['odom'], odometry=True)
    msg = _cli_error(capsys, ['--bag', str(no_map), '--out', str(out), '--image-topic', IMAGES,
                              '--pose-topic', '/odom'])
    assert "gives poses in 'odom', not in --map-frame 'map'" in msg
    tum = tmp_path / 'far.txt'
    tum.write_text('12.5 0 0 0 0 0 0 1\n13.5 0 0 0 0 0 0 1\n')
    msg = _cli_error(capsys, base + ['--image-topic', IMAGES, '--poses-tum', str(tum)])
    assert 'has a pose within 0.05 s' in msg
    tum.write_text('12.5 0 0 0 0 0 0 1\n13.5 0 0 x 0 0 0 1\n')
    msg = _cli_error(capsys, base + ['--image-topic', IMAGES, '--poses-tum', str(tum)])
    assert f'{tum}:2' in msg
    msg = _cli_error(capsys, base + ['--image-topic', IMAGES, '--pose-topic', '/tf'])
    assert "pose topic '/tf' has type tf2_msgs/msg/TFMessage" in msg
    msg = _cli_error(capsys, ['--bag', str(tmp_path / 'none'), '--out', str(out),
                              '--image-topic', IMAGES])
    assert 'bag not found' in msg
    assert not out.exists()
    with pytest.raises(BagError, match='keyframe-distance'):
        BagConf(bag, IMAGES, keyframe_distance=-1.0)


def test_every_bag_flag_reaches_the_conf(tmp_path):
    args = pipeline.build_parser().parse_args([
        '--bag', 'b', '--out', 'm', '--image-topic', '/i', '--camera-info-topic', '/c',
        '--map-frame', 'odom', '--camera-frame', 'cam', '--pose-topic', '/p',
        '--pose-frame', 'base', '--keyframe-distance', '0.1', '--keyframe-angle', '2',
        '--blur-threshold', '0.5', '--pose-tolerance', '0.02', '--depth-topic', '/d'])
    c = conf_from_args(args)
    assert (str(c.bag), c.image_topic, c.camera_info_topic, c.map_frame, c.camera_frame,
            c.pose_topic, c.pose_frame, c.keyframe_distance, c.keyframe_angle,
            c.blur_threshold, c.pose_tolerance, c.depth_topic) == (
        'b', '/i', '/c', 'odom', 'cam', '/p', 'base', 0.1, 2.0, 0.5, 0.02, '/d')
    with pytest.raises(SystemExit):       # argparse: the two pose sources exclude each other
        pipeline.build_parser().parse_args(['--bag', 'b', '--out', 'm', '--pose-topic', '/p',
                                            '--poses-tum', 't'])


@pytest.mark.slow
def test_map_from_bag_end_to_end(scene, bag, tmp_path):
    out = tmp_path / 'bag.liteloc'
    rc = pipeline.cli(['--bag', str(bag), '--image-topic', IMAGES, '--out', str(out),
                       '--conf', 'fast', '--steps', '150', '--keyframe-distance', '0',
                       '--keyframe-angle', '0', '--blur-threshold', '0',
                       '--depth-topic', DEPTH_TOPIC])
    assert rc == 0
    m = mapfile.load_map(out)
    assert m.meta['preset'] == 'fast' and m.meta['dataset']['format'] == 'rosbag'
    b = m.meta['bag']
    assert b['bag'] == str(bag.resolve()) and b['image_topic'] == IMAGES + '/compressed'
    assert b['pose_source']['kind'] == 'tf' and len(b['kept']) == 16
    assert b['depth_topic'] == DEPTH_TOPIC and b['frames_with_depth'] == 16
    assert m.meta['dataset']['train_frames'] == 16 and m.field.num > 0
    r = json.loads((tmp_path / 'bag_report.json').read_text())       # the map's report
    assert r['frames']['source'] == 'rosbag' and r['frames']['kept'] == 16
    assert r['frames']['dropped'] == b['dropped'] and r['frames']['input'] == b['images']
    assert (tmp_path / 'bag_report.png').stat().st_size > 0


class _FlatCache:
    """Stand-in descriptor cache: one constant 4-D descriptor map per frame."""

    backbone = {'dim': 4}

    def grid_camera(self, frame):
        return frame.camera.scaled(frame.camera.width // 8, frame.camera.height // 8)

    def load(self, name):
        return torch.ones(4, 8, 8)


def test_depth_init_uses_the_depth_camera_extrinsic(tmp_path):
    cam = Camera.pinhole(64, 64, 50.0, 50.0, 32.0, 32.0)
    cv2.imwrite(str(tmp_path / 'd.png'), np.full((64, 64), 2000, np.uint16))     # 2 m
    T_cd = make_pose(np.eye(3), [0.1, 0.0, 0.0])      # depth camera 10 cm right of colour
    frame = Frame(name='f', image_path=tmp_path / 'i.png', camera=cam, T_cw=np.eye(4),
                  split='train', depth_path=tmp_path / 'd.png', depth_camera=cam,
                  T_color_depth=T_cd)
    pts, feats = init_points.from_depth([frame], _FlatCache(),
                                        init_points.InitConf(depth_pixel_step=1))
    assert len(pts) > 0 and np.allclose(pts[:, 2], 2.0)
    # depth pixel centres see x_d = (u - 32) / 50 * 2 in [-1.26, 1.26] m, 4 cm apart; in the
    # colour (= world) frame x = x_d + 0.1, kept where the colour camera sees it (x < 1.28)
    assert pts[:, 0].min() == pytest.approx(-1.16, abs=1e-6)
    assert pts[:, 0].max() == pytest.approx(1.24, abs=1e-6)
