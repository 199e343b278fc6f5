# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""``liteloc-bag live-eval``: the drifting odometry, the Nav2 scoring, and a live nav2 stream."""

from dataclasses import replace
import json
import os
from pathlib import Path
from types import SimpleNamespace

from liteloc_ros.datasets.synthetic import generate_scene
from liteloc_ros.geometry import make_pose, rotation_angle_deg, rotmat_to_quat, so3_exp
from liteloc_ros.mapping import pipeline
from liteloc_ros.ros import bag as bagtool
from liteloc_ros.ros import live
import numpy as np
import pytest

T0 = 1_700_000_000_000_000_000
N_TEST = 24


def _rz(deg: float) -> np.ndarray:
    return so3_exp([0.0, 0.0, np.radians(deg)])


def test_base_trajectory_interpolates_between_send_times():
    poses = [np.eye(4), make_pose(_rz(90), [1, 0, 0]), make_pose(_rz(90), [1, 2, 0])]
    odo = live.DriftingOdometry([T0, T0 + 10**9, T0 + 3 * 10**9], poses)
    half = odo.base_in_map(T0 + 500_000_000)
    np.testing.assert_allclose(half[:3, 3], [0.5, 0, 0], atol=1e-12)
    np.testing.assert_allclose(half[:3, :3], _rz(45), atol=1e-12)
    mid = odo.base_in_map(T0 + 2 * 10**9)                    # halfway through the 2nd segment
    np.testing.assert_allclose(mid, make_pose(_rz(90), [1, 1, 0]), atol=1e-12)
    np.testing.assert_allclose(odo.base_in_map(T0 - 10**9), poses[0])      # stands still
    np.testing.assert_allclose(odo.base_in_map(T0 + 9 * 10**9), poses[2])
    np.testing.assert_allclose(odo.base_in_map(T0 + 10**9), poses[1], atol=1e-12)
    with pytest.raises(ValueError, match='increase'):
        live.DriftingOdometry([T0, T0], poses[:2])
    with pytest.raises(ValueError, match='one pose per time'):
        live.DriftingOdometry([T0], poses)


def test_odometry_drifts_from_the_map_while_the_frames_play():
    poses = [make_pose(_rz(30), [2, 1, 0.5]), make_pose(_rz(60), [3, 1, 0.5])]
    odo = live.DriftingOdometry([T0, T0 + 4 * 10**9], poses, drift=(0.02, -0.01, 0.0, 1.0))
    np.testing.assert_allclose(odo.map_from_odom(T0 - 10**9), np.eye(4))
    np.testing.assert_allclose(odo.map_from_odom(T0 + 2 * 10**9),
                               make_pose(_rz(2), [0.04, -0.02, 0]), atol=1e-12)
    # the drift stops with the robot after the last frame
    np.testing.assert_allclose(odo.map_from_odom(T0 + 9 * 10**9),
                               odo.map_from_odom(T0 + 4 * 10**9))
    for t in (T0, T0 + 1_234_567_890, T0 + 4 * 10**9):
        np.testing.assert_allclose(odo.map_from_odom(t) @ odo.odom_from_base(t),
                                   odo.base_in_map(t), atol=1e-12)
    assert live.pose_gap(odo.odom_from_base(T0), poses[0]) == pytest.approx((0, 0), abs=1e-9)
    cm, deg = live.pose_gap(odo.odom_from_base(T0 + 4 * 10**9), poses[1])
    assert deg == pytest.approx(4.0)
    assert cm > 0
    with pytest.raises(ValueError, match='drift'):
        live.DriftingOdometry([T0], poses[:1], drift=(0.1, 0.0))


class _FakePublisher:
    """Keeps what is published."""

    def __init__(self) -> None:
        self.sent = []

    def publish(self, msg) -> None:
        self.sent.append(msg)


class _FakeClient:
    """Stands in for the ROS client: a fixed map -> odom, as the node would have published."""

    def __init__(self, T_map_odom) -> None:
        self.tf_pub = _FakePublisher()
        self.T = T_map_odom

    def latest_map_odom(self):
        return self.T, self.T


def test_nav2_composition_is_scored_against_the_base_at_each_tick():
    poses = [make_pose(np.eye(3), [0, 0, 0]), make_pose(np.eye(3), [1, 0, 0])]
    odo = live.DriftingOdometry([T0, T0 + 10 * 10**9], poses, drift=(0.03, 0.0, 0.0, 0.0))
    fix = T0 + 2 * 10**9                              # the node's last fix: exact at that stamp
    client = _FakeClient(odo.map_from_odom(fix))
    streamer = live._OdometryStreamer(client, odo, 50.0, (T0, T0 + 10 * 10**9))
    streamer._tick(T0 + 5 * 10**9)
    streamer._tick(T0 + 11 * 10**9)                   # outside the play: published, not scored
    assert streamer.published == 2 and len(client.tf_pub.sent) == 2
    t = client.tf_pub.sent[0].transforms[0]
    assert (t.header.frame_id, t.child_frame_id) == ('odom', 'base_link')
    assert (t.header.stamp.sec, t.header.stamp.nanosec) == (1_700_000_005, 0)
    assert len(streamer.errors) == 1
    nav_cm, nav_deg, odom_cm, odom_deg, held_cm = streamer.errors[0]
    assert nav_cm == pytest.approx(3 * 3.0)           # 3 s of 3 cm/s drift since the fix
    assert odom_cm == pytest.approx(5 * 3.0)          # 5 s since the start
    assert held_cm == pytest.approx(nav_cm) and nav_deg == odom_deg == pytest.approx(0)


def test_camera_mount_is_rep103():
    T_base_link, T_link_optical = live.camera_mount()
    R = T_link_optical[:3, :3]
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0])     # optical z: forward
    np.testing.assert_allclose(R @ [1, 0, 0], [0, -1, 0])    # optical x: right
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, -1])    # optical y: down
    np.testing.assert_allclose(rotmat_to_quat(R), [0.5, -0.5, 0.5, -0.5])   # wxyz
    np.testing.assert_allclose(T_base_link[:3, 3], live.MOUNT_XYZ)
    assert 0 < rotation_angle_deg(T_base_link[:3, :3]) < 10


def test_schedule_plays_forward_and_back():
    assert live.schedule(3, 7) == [(0, 0), (1, 0), (2, 0), (1, 1), (0, 1), (1, 2), (2, 2)]
    assert live.schedule(4, 4) == [(0, 0), (1, 0), (2, 0), (3, 0)]
    assert live.schedule(1, 3) == [(0, 0), (0, 1), (0, 2)]
    with pytest.raises(ValueError):
        live.schedule(0, 1)


def test_live_eval_cli_flags_reach_the_function(monkeypatch, tmp_path):
    seen = {}

    def fake(dataset, map_path, **kwargs):
        seen.update(kwargs, dataset=dataset, map_path=map_path)
        return {'node_exit_status': 0}
    monkeypatch.setattr(live, 'live_eval', fake)
    monkeypatch.setattr(live, 'format_live_summary', lambda s: 'summary')
    argv = ['live-eval', str(tmp_path), '--map', 'm.liteloc', '--config', 'plain', '--rate',
            '5', '--stride', '2', '--split', 'train', '--limit', '9', '--duration', '30',
            '--odom-rate', '25', '--drift', '0.1', '0', '0', '2', '--jpeg-quality', '80',
            '--out', 'o.json', '--attach', '-p', 'a:=1', '-p', 'b:=x',
            '--startup-timeout', '12']
    assert bagtool.main(argv) == 0
    assert seen == {'dataset': tmp_path, 'map_path': Path('m.liteloc'), 'config': 'plain',
                    'rate': 5.0, 'stride': 2, 'split': 'train', 'limit': 9, 'duration': 30.0,
                    'odom_rate': 25.0, 'drift': (0.1, 0.0, 0.0, 2.0), 'jpeg_quality': 80,
                    'node_params': ['a:=1', 'b:=x'], 'attach': True, 'out': Path('o.json'),
                    'startup_timeout': 12.0}


def test_live_eval_rejects_bad_arguments_before_starting_anything(tmp_path):
    with pytest.raises(ValueError, match='config'):
        live.live_eval(tmp_path, 'm', config='nope')
    with pytest.raises(ValueError, match='needs a map'):
        live.live_eval(tmp_path)
    with pytest.raises(ValueError, match='positive'):
        live.live_eval(tmp_path, 'm', rate=0.0)


@pytest.fixture(scope='module')
def mapped_scene(tmp_path_factory):
    """Build a synthetic scene (32 train, 24 test views of 160x120) and a real map, ~10 s."""
    root = generate_scene(tmp_path_factory.mktemp('scene'), seed=0, n_train=32,
                          n_test=N_TEST, width=160, height=120)
    c = pipeline.get_conf('fast')
    conf = replace(c, descriptors=replace(c.descriptors, long_side=160),
                   train=replace(c.train, steps=150, densify_start=40, densify_every=40,
                                 checkpoint_every=50, grad_threshold=2e-5),
                   landmarks=replace(c.landmarks, num_anchors=2048, max_views=32),
                   detector=replace(c.detector, steps=80, max_views=32))
    return root, pipeline.main(conf, root, tmp_path_factory.mktemp('map') / 'scene.liteloc')


@pytest.mark.ros
@pytest.mark.slow
def test_live_eval_nav2_stream_keeps_answering(mapped_scene, tmp_path, monkeypatch):
    """
    The node, started as a process, answers a live nav2 stream: poses, map -> odom, ticks.

    The stream plays at 2 Hz: the node drops a frame that comes while it is busy, so the share
    answered measures the machine as much as the node. At the former 8 Hz, beside other jobs
    on the shared 2-core machine (load 10), it answered 7 of 24 (17 dropped) and failed the
    80% bound, as it did in two fresh-clone suite runs side by side; at 2 Hz under load 9 it
    answered 22 and 24 of 24 (3 runs, all passed). The 80% bound stays. The node may take
    300 s to subscribe (``live_eval``'s default): once, in a fresh clone (numba's cache still
    empty) under load 10, it took over the former 120 s.
    """
    monkeypatch.setenv('ROS_DOMAIN_ID', str(110 + os.getpid() % 10))
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    scene, map_path = mapped_scene
    summary = live.live_eval(scene, map_path, config='nav2', rate=2.0, odom_rate=50.0,
                             out=tmp_path / 'live.json', startup_timeout=300.0,
                             drain_timeout=20.0)
    print('live nav2 stream:', summary['answered'], 'answered', summary['status_counts'])
    assert summary['node_exit_status'] == 0
    assert summary['frames_sent'] == N_TEST
    assert summary['answered'] >= 0.8 * N_TEST, summary['status_counts']
    assert summary['poses'] >= 3, summary['status_counts']
    assert summary['conf']['scored_frame'] == 'base'
    nav = summary['nav2_pose']
    assert nav['map_odom_received'] > 0 and nav['first_fix_s'] is not None
    assert nav['ticks'] > 0 and nav['odom_ticks_published'] >= nav['ticks']
    assert nav['odom_only_p95_cm'] > 0
    assert set(summary['stage_times']) >= {'total'}
    saved = json.loads((tmp_path / 'live.json').read_text())
    assert len(saved['frames']) == N_TEST and saved['nav2_pose'] == nav


def test_longest_gap_counts_stream_time_without_a_pose():
    def rec(t_s, ok):
        return SimpleNamespace(stamp_ns=int(t_s * 1e9), success=ok)
    # posed at 0, 0.1, 0.5; refused until the end at 1.4: the tail is the longest gap
    records = [rec(0.0, True), rec(0.1, True), rec(0.2, False), rec(0.5, True),
               rec(1.0, False), rec(1.4, False)]
    assert live.longest_gap_s(records) == pytest.approx(0.9)
    assert live.longest_gap_s(records[:4]) == pytest.approx(0.4)
    assert live.longest_gap_s([rec(0.0, False), rec(2.0, False)]) == pytest.approx(2.0)
    assert live.longest_gap_s([]) is None
