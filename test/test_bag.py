# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""``liteloc-bag from-dataset``: bags that an independent reader (rosbags) reads back."""

import json
import os
from pathlib import Path
import threading

from liteloc_ros.datasets import load_dataset, read_image
from liteloc_ros.datasets.synthetic import generate_scene
from liteloc_ros.geometry import invert_pose, quat_to_rotmat
from liteloc_ros.localization.results import LocalizationResult
from liteloc_ros.ros import bag as bagtool
from liteloc_ros.ros import node_eval
from liteloc_ros.ros.convert import compressed_to_rgb
from liteloc_ros.ros.node import LocalizerNode
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions
from rosbags.rosbag2 import Reader
from rosbags.typesys import get_typestore, Stores
from sensor_msgs.msg import CompressedImage, Image
import yaml

START = 1_700_000_000_000_000_000
N_TEST = 4


@pytest.fixture(scope='module')
def scene(tmp_path_factory) -> Path:
    """Generate a tiny synthetic 7-Scenes-layout dataset: 4 test frames of 64x48."""
    return generate_scene(tmp_path_factory.mktemp('scene'), n_train=2, n_test=N_TEST,
                          width=64, height=48)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_from_dataset_reads_back(scene, tmp_path, storage):
    out = bagtool.from_dataset(scene, tmp_path / 'bag', storage=storage, rate=5.0,
                               start_ns=START)
    frames = load_dataset(scene).split('test')
    meta = yaml.safe_load((out / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['version'] == 9 and meta['storage_identifier'] == storage
    assert bagtool.bag_frame_names(out) == [f.name for f in frames]
    typestore = get_typestore(Stores.ROS2_JAZZY)
    with Reader(out) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics == {'/camera/image_raw': 'sensor_msgs/msg/Image',
                          '/camera/camera_info': 'sensor_msgs/msg/CameraInfo',
                          '/liteloc/ground_truth': 'geometry_msgs/msg/PoseStamped'}
        assert all(c.msgcount == N_TEST for c in reader.connections)
        assert reader.message_count == 3 * N_TEST
        seen = {t: [] for t in topics}
        for conn, t, data in reader.messages():
            msg = typestore.deserialize_cdr(data, conn.msgtype)
            assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == t
            seen[conn.topic].append((t, msg))
    for topic, items in seen.items():
        assert [t for t, _ in items] == [START + i * 200_000_000 for i in range(N_TEST)], topic
    for frame, (_, img), (_, info), (_, gt) in zip(frames, seen['/camera/image_raw'],
                                                   seen['/camera/camera_info'],
                                                   seen['/liteloc/ground_truth']):
        assert (img.encoding, img.width, img.height, img.step) == ('rgb8', 64, 48, 192)
        np.testing.assert_array_equal(img.data.reshape(48, 64, 3), read_image(frame.image_path))
        K = info.k.reshape(3, 3)
        np.testing.assert_allclose(K[:2, 2] + 0.5, frame.camera.K[:2, 2])  # ROS pixel centres
        np.testing.assert_allclose(K[0, 0], frame.camera.K[0, 0])
        assert info.distortion_model == 'plumb_bob' and (info.width, info.height) == (64, 48)
        assert gt.header.frame_id == 'map'
        T_wc = invert_pose(frame.T_cw)            # ground truth is the camera in the map
        p, q = gt.pose.position, gt.pose.orientation
        np.testing.assert_allclose([p.x, p.y, p.z], T_wc[:3, 3], atol=1e-12)
        np.testing.assert_allclose(quat_to_rotmat([q.w, q.x, q.y, q.z]), T_wc[:3, :3],
                                   atol=1e-9)


def test_from_dataset_cli_and_errors(scene, tmp_path, caplog):
    out = tmp_path / 'cli_bag'
    argv = ['from-dataset', str(scene), str(out), '--storage', 'sqlite3', '--rate', '2',
            '--limit', '2']
    assert bagtool.main(argv) == 0
    with Reader(out) as reader:
        assert reader.message_count == 6
        assert reader.duration == 500_000_000 + 1     # two frames, 0.5 s apart
    assert bagtool.main(argv) == 1                    # never overwrites
    assert 'exists' in caplog.text
    assert bagtool.main(['from-dataset', str(tmp_path / 'nope'), str(tmp_path / 'b2')]) == 1
    with pytest.raises(ValueError, match='rate'):
        bagtool.from_dataset(scene, tmp_path / 'b3', rate=0.0)


def test_restamp_rewrites_only_the_stamp(scene, tmp_path):
    out = bagtool.from_dataset(scene, tmp_path / 'bag', start_ns=START, limit=1)
    with Reader(out) as reader:
        conn = next(c for c in reader.connections if c.topic == '/camera/image_raw')
        _, _, data = next(reader.messages([conn]))
    new = bagtool._restamp(bytes(data), 12_345_678_901_234)
    a, b = deserialize_message(bytes(data), Image), deserialize_message(new, Image)
    assert (b.header.stamp.sec, b.header.stamp.nanosec) == (12_345, 678_901_234)
    assert bytes(a.data) == bytes(b.data) and a.header.frame_id == b.header.frame_id
    assert len(new) == len(data)


class GroundTruthLocalizer:
    """Localizer stand-in that knows the answers: ground truth moved by 1 cm (or fails)."""

    def __init__(self, frames, fail_every: int = 0) -> None:
        self.poses = {read_image(f.image_path).tobytes(): f.T_cw for f in frames}
        self.fail_every = fail_every
        self.calls = 0

    def localize(self, image, camera, prior_T_cw=None, up=None) -> LocalizationResult:
        self.calls += 1
        T_cw = self.poses[image.tobytes()].copy()
        T_cw[:3, 3] += [0.01, 0.0, 0.0]           # the camera centre moves by exactly 1 cm
        if self.fail_every and self.calls % self.fail_every == 0:
            return LocalizationResult(False, 'scripted failure', None, None, 'none')
        return LocalizationResult(True, '', T_cw, np.eye(6) * 1e-4, 'dense',
                                  times={'total': 0.01, 'render': 0.004})


def test_replay_eval_attached_to_a_running_node(scene, tmp_path, monkeypatch):
    """replay-eval through real topics, attached to an in-process node (its localizer scripted)."""
    domain = 90 + os.getpid() % 10
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    frames = load_dataset(scene).split('test')
    bag = bagtool.from_dataset(scene, tmp_path / 'bag', rate=10.0)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
    loc = GroundTruthLocalizer(frames, fail_every=4)
    node = LocalizerNode(localizer=loc, context=ctx,
                         parameter_overrides=[Parameter('image_qos', value='reliable')])
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        summary = bagtool.replay_eval(bag, attach=True, loop=2, out=tmp_path / 'r.json',
                                      plots=tmp_path / 'plots', startup_timeout=20.0)
    finally:
        executor.shutdown()
        thread.join()
        node.stop_worker()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert summary['frames_sent'] == 2 * N_TEST and summary['queries'] == 2 * N_TEST
    assert summary['frames_dropped'] == 0
    assert summary['frames_failed'] == 2 and summary['successes'] == 2 * N_TEST - 2
    assert summary['median_t_cm'] == pytest.approx(1.0, abs=1e-6)
    assert summary['median_r_deg'] == pytest.approx(0.0, abs=1e-4)
    assert summary['recall']['2cm2deg'] == pytest.approx(6 / 8)
    assert 0.0 < summary['latency_median_s'] < 1.0
    assert summary['latency_p95_s'] >= summary['latency_median_s']
    assert summary['node_exit_status'] is None
    saved = json.loads((tmp_path / 'r.json').read_text())
    names = [f['name'] for f in saved['frames']]
    assert names == [f.name for f in frames] * 2
    assert [f['loop'] for f in saved['frames']] == [0] * N_TEST + [1] * N_TEST
    failed = [f for f in saved['frames'] if f['status'] == 'LOST']
    assert len(failed) == 2 and failed[0]['reason'] == 'scripted failure'
    assert failed[0]['t_err_cm'] is None
    assert (tmp_path / 'plots' / 'error_cdf.png').is_file()
    assert 'median error 1.00 cm' in node_eval.format_summary(summary)


@pytest.mark.parametrize('codec', ['jpeg', 'png'])
def test_from_dataset_compressed_reads_back(scene, tmp_path, codec):
    out = bagtool.from_dataset(scene, tmp_path / 'bag', rate=5.0, start_ns=START,
                               compressed=codec)
    frames = load_dataset(scene).split('test')
    typestore = get_typestore(Stores.ROS2_JAZZY)
    with Reader(out) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics['/camera/image_raw/compressed'] == 'sensor_msgs/msg/CompressedImage'
        assert '/camera/image_raw' not in topics
        images = [typestore.deserialize_cdr(d, c.msgtype) for c, _, d in reader.messages()
                  if c.topic == '/camera/image_raw/compressed']
    assert len(images) == N_TEST and images[0].format == f'rgb8; {codec} compressed bgr8'
    for frame, msg in zip(frames, images):
        rgb = compressed_to_rgb(CompressedImage(format=msg.format, data=bytes(msg.data)))
        diff = np.abs(rgb.astype(int) - read_image(frame.image_path)).mean()
        assert diff == 0 if codec == 'png' else diff < 6
    argv = ['from-dataset', str(scene), str(tmp_path / 'cli'), '--compressed', '--limit', '1']
    assert bagtool.main(argv) == 0
    with Reader(tmp_path / 'cli') as reader:
        assert {c.topic for c in reader.connections} >= {'/camera/image_raw/compressed'}


def test_replay_eval_compressed_base_frame_attached(scene, tmp_path, monkeypatch):
    """A compressed bag, a node publishing base_link: scored against the moved ground truth."""
    domain = 90 + (os.getpid() + 5) % 10
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    frames = load_dataset(scene).split('test')
    bag = bagtool.from_dataset(scene, tmp_path / 'bag', rate=10.0, compressed='png')
    base = [0.3, 0.0, 0.4, -0.5, 0.5, -0.5, 0.5]
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
    node = LocalizerNode(localizer=GroundTruthLocalizer(frames), context=ctx,
                         parameter_overrides=[Parameter('image_qos', value='reliable'),
                                              Parameter('image_transport', value='compressed'),
                                              Parameter('base_frame', value='base_link'),
                                              Parameter('base_from_camera', value=base)])
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        summary = bagtool.replay_eval(bag, attach=True, startup_timeout=20.0,
                                      node_params=['base_frame:=base_link',
                                                   f'base_from_camera:={base}'])
    finally:
        executor.shutdown()
        thread.join()
        node.stop_worker()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert summary['conf']['image_topic'] == '/camera/image_raw/compressed'
    assert summary['conf']['scored_frame'] == 'base'
    assert summary['successes'] == N_TEST
    # the camera centre moves by 1 cm with its rotation kept: the base moves by 1 cm too
    assert summary['median_t_cm'] == pytest.approx(1.0, abs=1e-6)
    cov = summary['covariance']
    assert cov['queries'] == N_TEST and cov['position']['coverage_95'] == 1.0
    assert 'covariance:' in node_eval.format_summary(summary)


def test_process_cpu_s_reads_this_process_and_none_for_a_missing_one():
    busy = sum(i * i for i in range(200_000))          # burn a little CPU first
    used = node_eval.process_cpu_s(os.getpid())
    assert busy > 0 and used is not None and used > 0
    assert node_eval.process_cpu_s(2 ** 22 + 12345) is None
