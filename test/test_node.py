# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The ``localizer`` node through real rclpy topics.

In-process tests inject a scripted localizer (frame dropping, prior hand-over, parameters);
end-to-end tests run the node as its own process on a small real map built from a tiny
synthetic scene, and send it good and bad frames.
"""

import hashlib
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import cv2
from diagnostic_msgs.msg import DiagnosticStatus
from lifecycle_msgs.srv import ChangeState, GetState
from liteloc_msgs.msg import LocalizationStatus
from liteloc_msgs.srv import LoadMap
from liteloc_ros.camera import Camera
from liteloc_ros.datasets import load_dataset, read_image
from liteloc_ros.geometry import invert_pose, make_pose, pose_error, pose_to_ros, so3_exp
from liteloc_ros.localization import LocalizerConfig
from liteloc_ros.localization.config import get_field
from liteloc_ros.ros import params as params_module
from liteloc_ros.ros.convert import (camera_to_info, make_header, pose_from_msg, pose_to_msg,
                                     rgb_to_compressed)
from liteloc_ros.ros.demo import CONFS, prepare_map
from liteloc_ros.ros.environment import config_path, ros_environment
from liteloc_ros.ros.node import LatestSlot, LocalizerNode
from liteloc_ros.ros.params import (CONFIG_PARAMETERS, localizer_config, PARAMETERS,
                                    rigid_from_xyz_quat, StartupError)
from liteloc_ros.ros.transforms import transform_to_matrix
from nav_msgs.msg import Odometry
from node_harness import CAM, DOMAINS, Harness, next_stamp, RGB, ScriptedLocalizer
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.signals import SignalHandlerOptions
from std_srvs.srv import Trigger
import yaml

REPO = Path(__file__).resolve().parents[1]
_stamp = next_stamp


def _info(camera: Camera, stamp: int):
    return camera_to_info(camera, make_header(stamp, 'cam'))


# --- in-process: node logic with a scripted localizer -----------------------------------------


def test_parameter_table_matches_yaml():
    """config/localizer.yaml lists every parameter with its default, and nothing else."""
    conf = yaml.safe_load(config_path('localizer.yaml').read_text())['/**']['ros__parameters']
    assert conf == {spec.name: spec.default for spec in PARAMETERS}
    for spec in PARAMETERS:
        d = spec.descriptor()
        assert d.description and d.name == spec.name
        assert d.read_only == (spec.when == 'start')
    when = {spec.name: spec.when for spec in PARAMETERS}
    assert when['map'] == 'configure' and when['autostart'] == 'start'
    assert when['dense_iterations'] == 'runtime'


def test_config_table_maps_node_parameters_onto_the_config():
    """Every row of the table names a node parameter and a config field; defaults agree."""
    defaults = {spec.name: spec.default for spec in PARAMETERS}
    assert {row.param for row in CONFIG_PARAMETERS} == \
        {'dense_iterations', 'condense_k', 'prior_mode', 'device', 'tracking_max_gap_s',
         'retrieval', 'per_view_matching', 'roll_search'}
    for row in CONFIG_PARAMETERS:
        assert row.param in defaults
        get_field(LocalizerConfig(), row.path)        # raises on an unknown path
    assert localizer_config(defaults) == LocalizerConfig()
    cfg = localizer_config(dict(defaults, dense_iterations=2, condense_k=64, prior_mode='never'))
    assert (cfg.dense.iters, cfg.dense.condense.enabled, cfg.dense.condense.k,
            cfg.prior.mode) == (2, True, 64, 'never')
    assert localizer_config(dict(defaults, tracking_max_gap_s=2.5)).tracking.max_gap_s == 2.5
    off = localizer_config(dict(defaults, condense_k=0), base=cfg)
    assert off.dense.condense.enabled is False and off.dense.condense.k == 64
    with pytest.raises(ValueError, match='dense.condense.k'):
        localizer_config(dict(defaults, condense_k=2))
    # the fallbacks of far and turned views can be switched off, and on again
    bare = localizer_config(dict(defaults, retrieval=False, roll_search=False,
                                 per_view_matching=False))
    assert not bare.retrieval.enabled and bare.roll.hypotheses == ()
    assert not bare.views.enabled
    again = localizer_config(defaults, base=bare)
    assert again == LocalizerConfig()


def test_config_table_is_documented():
    """The params module's docstring shows exactly the rows of ``CONFIG_PARAMETERS``."""
    lines = params_module.__doc__.split('\n')
    rules = [i for i, line in enumerate(lines) if line.startswith('====')]
    assert len(rules) == 3
    rows = [line.split(None, 2) for line in lines[rules[1] + 1:rules[2]]]
    assert rows == [[r.param, r.path, r.doc] for r in CONFIG_PARAMETERS]


def test_latest_slot_drops_older_items():
    slot = LatestSlot()
    assert slot.get(timeout=0.01) is None
    assert not slot.put(1)
    assert slot.put(2) and slot.put(3)
    assert slot.get(timeout=0.01) == 3 and slot.dropped == 2
    slot.close()
    assert slot.get(timeout=10.0) is None


def test_scripted_pose_status_and_distortion(scripted):
    harness, loc, node = scripted()
    stamp = _stamp()
    harness.send(RGB, CAM, stamp)
    status = harness.status_for(stamp, 10.0)
    assert status.status == LocalizationStatus.OK and status.sparse_inliers == 99
    assert status.pose_source == LocalizationStatus.SOURCE_SPARSE
    pose = harness.pose_for(stamp, 5.0)
    assert pose.header.frame_id == 'map'
    assert pose_error(pose_from_msg(pose), loc.T_cw)[0] < 1e-6
    np.testing.assert_allclose(np.reshape(pose.pose.covariance, (6, 6)), loc.covariance)
    image, camera, prior = loc.calls[-1]
    assert image.shape == (24, 32, 3) and prior is None
    np.testing.assert_allclose(camera.dist, CAM.dist)     # distortion reaches the localizer
    np.testing.assert_allclose(camera.K, CAM.K)


def test_scripted_rejects_bad_input_and_keeps_serving(scripted):
    harness, loc, node = scripted()
    stamp = _stamp()
    harness.send(RGB, None, stamp)        # no CameraInfo yet
    assert harness.status_for(stamp, 5.0).status == LocalizationStatus.NO_CAMERA_INFO
    bad = {
        'encoding': lambda m: setattr(m, 'encoding', '16UC1'),
        'short': lambda m: setattr(m, 'data', bytes(m.data)[:-5]),
        'empty': lambda m: setattr(m, 'data', b''),
    }
    for why, tweak in bad.items():
        stamp = _stamp()
        harness.send(RGB, CAM, stamp, tweak)
        status = harness.status_for(stamp, 5.0)
        assert status.status == LocalizationStatus.BAD_INPUT, why
        assert status.reason, why
    stamp = _stamp()
    harness.send(RGB[:12, :16].copy(), CAM, stamp)        # size disagrees with CameraInfo
    status = harness.status_for(stamp, 5.0)
    assert status.status == LocalizationStatus.BAD_INPUT and '16x12' in status.reason
    stamp = _stamp()
    harness.send(RGB, CAM, stamp)
    assert harness.status_for(stamp, 5.0).status == LocalizationStatus.OK
    assert len(loc.calls) == 1 and node.stats()['bad_input'] == 5


def test_scripted_prior_timeout_and_bad_prior(scripted):
    harness, loc, node = scripted(prior_timeout_s=0.5)
    prior_T = make_pose(so3_exp([0.0, 0.1, 0.0]), [0.1, 0.2, 0.3])
    stamp = _stamp()
    harness.prior_pub.publish(pose_to_msg(prior_T, None, make_header(stamp, 'map')))
    time.sleep(0.1)
    harness.send(RGB, CAM, stamp + 200_000_000)       # 0.2 s after the prior: used
    harness.status_for(stamp + 200_000_000, 5.0)
    assert pose_error(loc.calls[-1][2], prior_T)[0] < 1e-6
    harness.send(RGB, CAM, stamp + 900_000_000)       # 0.9 s after: too old
    harness.status_for(stamp + 900_000_000, 5.0)
    assert loc.calls[-1][2] is None
    for why, q in (('NaN', [float('nan'), 0.0, 0.0, 1.0]), ('norm', [0.0, 0.0, 0.5, 0.5])):
        s = _stamp()
        msg = pose_to_msg(prior_T, None, make_header(s, 'map'))
        o = msg.pose.pose.orientation
        o.x, o.y, o.z, o.w = q
        harness.prior_pub.publish(msg)
        status = harness.status_for(s, 5.0)
        assert status.status == LocalizationStatus.BAD_INPUT and why in status.reason
        harness.send(RGB, CAM, s + 1)
        assert harness.status_for(s + 1, 5.0).status == LocalizationStatus.OK
        assert loc.calls[-1][2] is None          # the rejected prior is not used
    s = _stamp()
    harness.prior_pub.publish(pose_to_msg(prior_T, None, make_header(s, 'odom')))
    assert 'map frame' in harness.status_for(s, 5.0).reason


def test_scripted_drops_to_latest_frame(scripted):
    harness, loc, node = scripted(delay=0.4)
    harness.info_pub.publish(_info(CAM, 0))
    time.sleep(0.1)
    stamps = [_stamp() for _ in range(6)]
    for s in stamps:
        harness.send(RGB, None, s)
        time.sleep(0.03)
    last = harness.status_for(stamps[-1], 10.0)
    assert last.status == LocalizationStatus.OK
    stats = node.stats()
    # the first frame is taken at once; the others replace each other while it runs
    assert stats['processed'] + stats['dropped'] == len(stamps)
    assert stats['dropped'] >= 3 and last.frames_dropped == stats['dropped']
    assert len(loc.calls) == stats['processed'] <= 3


def test_scripted_diagnostics(scripted):
    harness, loc, node = scripted(diagnostics_period_s=0.1)
    stamp = _stamp()
    harness.send(RGB, CAM, stamp)
    harness.status_for(stamp, 5.0)
    status = harness.diagnostic(lambda s, v: v.get('processed') == '1', 10.0)
    values = {kv.key: kv.value for kv in status.values}
    assert status.level == DiagnosticStatus.OK and status.name == 'localizer: localization'
    assert values['dropped'] == '0' and values['failed'] == '0' and values['received'] == '1'
    assert float(values['last_latency_s']) > 0


def test_scripted_runtime_parameters(scripted):
    harness, loc, node = scripted()
    loc.config = LocalizerConfig()
    ok = node.set_parameters([Parameter('dense_iterations', value=2),
                              Parameter('condense_k', value=0),
                              Parameter('prior_mode', value='never')])
    assert all(r.successful for r in ok)
    assert (loc.config.dense.iters, loc.config.dense.condense.enabled,
            loc.config.prior.mode) == (2, False, 'never')
    assert not node.set_parameters([Parameter('prior_mode', value='sometimes')])[0].successful
    assert not node.set_parameters([Parameter('condense_k', value=2)])[0].successful
    assert not node.set_parameters([Parameter('map', value='/other.liteloc')])[0].successful
    assert loc.config.prior.mode == 'never'


def test_invalid_choice_is_a_startup_error():
    ctx = Context()
    rclpy.init(context=ctx, domain_id=next(DOMAINS),
               signal_handler_options=SignalHandlerOptions.NO)
    try:
        with pytest.raises(StartupError, match='image_qos'):
            LocalizerNode(localizer=ScriptedLocalizer(), context=ctx,
                          parameter_overrides=[Parameter('image_qos', value='fast')])
    finally:
        rclpy.try_shutdown(context=ctx)


# --- end to end: the node as its own process on a small real map ------------------------------
@pytest.fixture(scope='module')
def real_map(request):
    """
    Build a tiny synthetic scene and its real map (cached per source version by pytest).

    ``LITELOC_TEST_MAP_DIR`` names a prepared ``liteloc-demo --size tiny`` work directory to
    use instead.
    """
    if os.environ.get('LITELOC_TEST_MAP_DIR'):
        return prepare_map(Path(os.environ['LITELOC_TEST_MAP_DIR']), CONFS['tiny'])
    key = hashlib.sha1()           # what the map depends on: not the ROS layer or localization
    for src in sorted((REPO / 'liteloc_ros').rglob('*.py')):
        if not {'ros', 'localization'} & set(src.relative_to(REPO).parts):
            key.update(src.read_bytes())
    root = request.config.cache.mkdir(f'liteloc_tiny_map_{key.hexdigest()[:12]}')
    return prepare_map(root, CONFS['tiny'])


@pytest.fixture(scope='module')
def node_proc(real_map, tmp_path_factory):
    """Start the node process (params file + -p overrides), with a harness and test frames."""
    params = tmp_path_factory.mktemp('params') / 'params.yaml'
    params.write_text(yaml.safe_dump({'/**': {'ros__parameters': {
        'dense_iterations': 2, 'prior_timeout_s': 2.5, 'condense_k': 64, 'tracking': False}}}))
    domain = next(DOMAINS)
    env = ros_environment()
    env['ROS_DOMAIN_ID'] = str(domain)
    cmd = [sys.executable, '-m', 'liteloc_ros.ros.node', '--ros-args', '--params-file',
           str(params), '-p', f'map:={real_map.map_file}', '-p', 'condense_k:=256']
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, env=env)
    harness = Harness(domain)
    try:
        harness.wait_matched(120.0, proc)
        harness.started = t0
        yield proc, harness, load_dataset(real_map.scene).split('test')
    finally:
        harness.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _frame_rgb(frame) -> np.ndarray:
    return read_image(frame.image_path)


PRIOR_OFFSET = make_pose(so3_exp([0.0, 0.02, 0.0]), [0.03, 0.0, 0.0])


def _send_good(harness: Harness, frame, stamp: int) -> None:
    """
    Send a frame with a prior a few cm / ~1 deg off its ground truth, 1 ms before it.

    With the prior (``prior_mode`` auto) the dense stage starts from it whenever the sparse
    pose fails, so these checks of "the node keeps serving" do not hinge on the sparse stage
    of a map trained for two minutes.
    """
    harness.prior_pub.publish(pose_to_msg(PRIOR_OFFSET @ frame.T_cw, None,
                                          make_header(stamp - 1_000_000, 'map')))
    time.sleep(0.1)
    harness.send(_frame_rgb(frame), frame.camera, stamp)


def test_e2e_no_camera_info_yet(node_proc):
    proc, harness, frames = node_proc
    stamp = _stamp()
    harness.send(_frame_rgb(frames[0]), None, stamp)
    status = harness.status_for(stamp, 10.0)
    assert status.status == LocalizationStatus.NO_CAMERA_INFO and 'CameraInfo' in status.reason


def test_e2e_parameters_from_file_and_cli(node_proc):
    proc, harness, frames = node_proc
    client = AsyncParameterClient(harness.node, 'localizer')
    assert client.wait_for_services(10.0)
    names = ['dense_iterations', 'prior_timeout_s', 'condense_k', 'image_topic', 'map_frame']
    future = client.get_parameters(names)
    harness.wait_for(future.done, 10.0, 'parameters')
    values = list(future.result().values)
    assert values[0].integer_value == 2             # params file
    assert values[1].double_value == 2.5            # params file
    assert values[2].integer_value == 256           # -p overrides the file
    assert values[3].string_value == 'camera/image_raw' and values[4].string_value == 'map'


def test_e2e_localizes_test_frames(node_proc):
    proc, harness, frames = node_proc
    errors = []
    for frame in frames[:2]:              # no prior: sparse stage, then dense refinement
        stamp = _stamp()
        harness.send(_frame_rgb(frame), frame.camera, stamp)
        status = harness.status_for(stamp, 120.0)
        assert status.status == LocalizationStatus.OK, status.reason
        assert status.pose_source == LocalizationStatus.SOURCE_DENSE
        assert status.sparse_inliers > 0 and status.dense_inliers > 0
        assert status.time_total > 0 and status.latency > 0
        pose = harness.pose_for(stamp, 5.0)
        assert pose.header.frame_id == 'map'
        assert np.all(np.diag(np.reshape(pose.pose.covariance, (6, 6))) > 0)
        errors.append(pose_error(pose_from_msg(pose), frame.T_cw))
    t_err = max(e[0] for e in errors)
    r_err = max(e[1] for e in errors)
    assert t_err < 20.0 and r_err < 3.0, errors


BAD_INPUTS = {
    'encoding': lambda m: setattr(m, 'encoding', 'yuv422'),
    'short': lambda m: setattr(m, 'data', bytes(m.data)[:-7]),
    'empty': lambda m: setattr(m, 'data', b''),
    'size': lambda m: (setattr(m, 'width', m.width // 2), setattr(m, 'step', m.step // 2),
                       setattr(m, 'data', bytes(m.data)[:m.step * m.height])),
}


@pytest.mark.parametrize('kind', sorted(BAD_INPUTS))
def test_e2e_bad_image_then_good_frame(node_proc, kind):
    proc, harness, frames = node_proc
    frame = frames[0]
    stamp = _stamp()
    harness.send(_frame_rgb(frame), frame.camera, stamp, BAD_INPUTS[kind])
    status = harness.status_for(stamp, 10.0)
    assert status.status == LocalizationStatus.BAD_INPUT and status.reason
    stamp = _stamp()
    _send_good(harness, frame, stamp)
    status = harness.status_for(stamp, 120.0)
    assert status.status == LocalizationStatus.OK, status.reason
    assert proc.poll() is None


@pytest.mark.parametrize('q, why', [([float('nan'), 0.0, 0.0, 1.0], 'NaN'),
                                    ([0.0, 0.3, 0.0, 0.3], 'norm')])
def test_e2e_bad_prior_then_good_frame(node_proc, q, why):
    proc, harness, frames = node_proc
    frame = frames[1]
    stamp = _stamp()
    msg = pose_to_msg(frame.T_cw, None, make_header(stamp, 'map'))
    o = msg.pose.pose.orientation
    o.x, o.y, o.z, o.w = q
    harness.prior_pub.publish(msg)
    status = harness.status_for(stamp, 10.0)
    assert status.status == LocalizationStatus.BAD_INPUT and why in status.reason
    stamp = _stamp()
    _send_good(harness, frame, stamp)
    assert harness.status_for(stamp, 120.0).status == LocalizationStatus.OK


def _distort(rgb: np.ndarray, camera: Camera, dist: np.ndarray) -> np.ndarray:
    """Render what a lens with OpenCV distortion ``dist`` would have seen (same ``K``)."""
    h, w = rgb.shape[:2]
    K_cv = camera.K.copy()
    K_cv[:2, 2] -= 0.5                    # OpenCV pixel centres (docs/conventions.md)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    pts = np.stack([u.ravel(), v.ravel()], 1)[:, None]
    und = cv2.undistortPoints(pts, K_cv, dist, P=K_cv).reshape(h, w, 2).astype(np.float32)
    return cv2.remap(rgb, und[..., 0], und[..., 1], cv2.INTER_LINEAR)


def test_e2e_camera_info_distortion_is_honoured(node_proc):
    proc, harness, frames = node_proc
    frame = frames[0]
    dist = np.array([-0.12, 0.03, 0.0005, -0.0005, 0.0])
    camera = Camera(frame.camera.width, frame.camera.height, frame.camera.K, dist)
    stamp = _stamp()
    harness.prior_pub.publish(pose_to_msg(PRIOR_OFFSET @ frame.T_cw, None,
                                          make_header(stamp - 1_000_000, 'map')))
    time.sleep(0.1)
    harness.send(_distort(_frame_rgb(frame), frame.camera, dist), camera, stamp)
    status = harness.status_for(stamp, 120.0)
    assert status.status == LocalizationStatus.OK, status.reason
    t_err, r_err = pose_error(pose_from_msg(harness.pose_for(stamp, 5.0)), frame.T_cw)
    assert t_err < 20.0 and r_err < 3.0


def test_e2e_load_map_service(node_proc, real_map, tmp_path):
    """~/load_map: a missing path and a non-map fail and keep the map; the real one loads."""
    proc, harness, frames = node_proc
    garbage = tmp_path / 'garbage.liteloc'
    garbage.write_bytes(b'not a map')
    for path, why in ((tmp_path / 'missing.liteloc', 'does not exist'),
                      (garbage, 'cannot load map')):
        response = harness.call(LoadMap, '/localizer/load_map', LoadMap.Request(path=str(path)))
        assert not response.success and why in response.message
        assert str(real_map.map_file) in response.message          # the old map stays
    stamp = _stamp()
    _send_good(harness, frames[0], stamp)
    assert harness.status_for(stamp, 120.0).status == LocalizationStatus.OK
    response = harness.call(LoadMap, '/localizer/load_map',
                            LoadMap.Request(path=str(real_map.map_file)), timeout=120.0)
    assert response.success, response.message
    stamp = _stamp()
    _send_good(harness, frames[1], stamp)
    assert harness.status_for(stamp, 120.0).status == LocalizationStatus.OK
    assert proc.poll() is None


def _set_tracking(harness: Harness, value: bool) -> None:
    client = AsyncParameterClient(harness.node, 'localizer')
    assert client.wait_for_services(10.0)
    future = client.set_parameters([Parameter('tracking', value=value)])
    harness.wait_for(future.done, 10.0, 'set tracking')
    assert all(r.successful for r in future.result().results)


def test_e2e_tracking_mode_relocalize_and_fallback_reasons(node_proc):
    """Tracking seeds a frame from the last pose; ~/relocalize and a gap fall back, saying why."""
    proc, harness, frames = node_proc
    _set_tracking(harness, True)
    try:
        rgb, camera = _frame_rgb(frames[0]), frames[0].camera
        base = _stamp() + 500 * 1_000_000_000      # far from the priors of earlier tests
        stamps = [base + k * 100_000_000 for k in range(3)]       # 10 Hz
        statuses = []
        for stamp in stamps:
            harness.send(rgb, camera, stamp)
            statuses.append(harness.status_for(stamp, 120.0))
        first, second, third = statuses
        assert first.status == LocalizationStatus.OK, first.reason
        assert first.mode == LocalizationStatus.MODE_SINGLE_SHOT
        assert 'no pose to track' in first.fallback_reason and first.sparse_inliers > 0
        for status in (second, third):
            assert status.status == LocalizationStatus.OK, status.reason
            assert status.mode == LocalizationStatus.MODE_TRACKING
            assert status.fallback_reason == '' and status.sparse_inliers == 0
            assert status.dense_inliers > 0
        pose = harness.pose_for(stamps[-1], 5.0)
        t_err, r_err = pose_error(pose_from_msg(pose), frames[0].T_cw)
        assert t_err < 20.0 and r_err < 3.0

        response = harness.call(Trigger, '/localizer/relocalize', Trigger.Request())
        assert response.success
        stamp = stamps[-1] + 100_000_000
        harness.send(rgb, camera, stamp)
        status = harness.status_for(stamp, 120.0)
        assert status.mode == LocalizationStatus.MODE_SINGLE_SHOT
        assert 'relocalize' in status.fallback_reason and status.sparse_inliers > 0

        stamp = base + 1000 * 1_000_000_000            # a gap far beyond tracking.max_gap_s
        harness.send(rgb, camera, stamp)
        status = harness.status_for(stamp, 120.0)
        assert status.mode == LocalizationStatus.MODE_SINGLE_SHOT
        assert 'max_gap_s' in status.fallback_reason
    finally:
        _set_tracking(harness, False)
    assert proc.poll() is None


def test_e2e_sigterm_exits_cleanly(node_proc):
    proc, harness, frames = node_proc
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(60.0) == 0


# --- end to end: managed by lifecycle services, compressed images, base frame, map -> odom ---
BASE_FROM_CAMERA = [0.2, 0.0, 0.5, -0.5, 0.5, -0.5, 0.5]    # optical frame -> base_link (REP 103)


@pytest.fixture(scope='module')
def managed_proc(real_map):
    """Start a node process with autostart:=false, for a lifecycle manager to drive."""
    domain = next(DOMAINS)
    env = ros_environment()
    env['ROS_DOMAIN_ID'] = str(domain)
    cmd = [sys.executable, '-m', 'liteloc_ros.ros.node', '--ros-args',
           '-p', 'autostart:=false', '-p', 'image_transport:=compressed',
           '-p', 'base_frame:=base_link', '-p', f'base_from_camera:={BASE_FROM_CAMERA}',
           '-p', 'publish_tf:=true', '-p', 'dense_iterations:=2', '-p', 'condense_k:=256',
           '-p', 'diagnostics_period_s:=0.2']
    proc = subprocess.Popen(cmd, env=env)
    harness = Harness(domain)
    try:
        yield proc, harness, load_dataset(real_map.scene).split('test')
    finally:
        harness.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _transition(harness: Harness, label: str) -> bool:
    request = ChangeState.Request()
    request.transition.label = label
    return harness.call(ChangeState, '/localizer/change_state', request, timeout=120.0).success


def _state(harness: Harness, timeout: float = 30.0) -> str:
    return harness.call(GetState, '/localizer/get_state', GetState.Request(),
                        timeout=timeout).current_state.label


def _odometry(stamp: int, T_odom_base: np.ndarray):
    msg = Odometry(header=make_header(stamp, 'odom'), child_frame_id='base_link')
    p, q = pose_to_ros(invert_pose(T_odom_base))
    msg.pose.pose.position.x, msg.pose.pose.position.y, msg.pose.pose.position.z = p
    o = msg.pose.pose.orientation
    o.x, o.y, o.z, o.w = q
    return msg


def test_e2e_managed_compressed_base_frame_map_to_odom(managed_proc, real_map):
    """
    A lifecycle manager's sequence over real services, then a compressed frame localized.

    configure fails on a bad map (the reason on /diagnostics, the node unconfigured and its map
    writable), succeeds on the real one; activate; a JPEG frame gives the base_link pose and
    map -> odom on /tf; deactivate drops the subscriptions; cleanup; shutdown.
    """
    proc, harness, frames = managed_proc
    assert _state(harness, timeout=120.0) == 'unconfigured'        # waits for the process
    client = AsyncParameterClient(harness.node, 'localizer')
    assert client.wait_for_services(10.0)

    def set_map(path) -> bool:
        future = client.set_parameters([Parameter('map', value=str(path))])
        harness.wait_for(future.done, 10.0, 'set map')
        return future.result().results[0].successful
    assert set_map('/nonexistent/scene.liteloc')
    assert not _transition(harness, 'configure')
    diag = harness.diagnostic(lambda s, v: 'configure failed' in s.message, 10.0)
    assert diag.level == DiagnosticStatus.ERROR and 'does not exist' in diag.message
    assert _state(harness) == 'unconfigured'
    assert set_map(real_map.map_file)
    assert _transition(harness, 'configure') and _state(harness) == 'inactive'
    assert not set_map('/other.liteloc')                 # configured: map is read-only now
    assert _transition(harness, 'activate') and _state(harness) == 'active'
    harness.wait_matched(30.0, proc, image_pub=harness.compressed_pub)

    frame = frames[0]
    stamp = _stamp()
    T_odom_base = make_pose(so3_exp([0.0, 0.0, 0.3]), [1.0, -0.5, 0.0])
    for dt in (-50_000_000, 50_000_000):
        harness.odom_pub.publish(_odometry(stamp + dt, T_odom_base))
    harness.prior_pub.publish(pose_to_msg(PRIOR_OFFSET @ frame.T_cw, None,
                                          make_header(stamp - 1_000_000, 'map')))
    time.sleep(0.2)
    harness.info_pub.publish(camera_to_info(frame.camera, make_header(stamp, 'cam')))
    time.sleep(0.05)
    harness.compressed_pub.publish(rgb_to_compressed(_frame_rgb(frame),
                                                     make_header(stamp, 'cam')))
    status = harness.status_for(stamp, 120.0)
    assert status.status == LocalizationStatus.OK and not status.reason, status.reason
    pose = harness.pose_for(stamp, 5.0)
    T_base_cam = rigid_from_xyz_quat(BASE_FROM_CAMERA)
    T_map_base_gt = invert_pose(frame.T_cw) @ invert_pose(T_base_cam)
    T_map_base = invert_pose(pose_from_msg(pose))
    t_err, r_err = pose_error(invert_pose(T_map_base), invert_pose(T_map_base_gt))
    assert t_err < 25.0 and r_err < 3.0
    assert np.linalg.eigvalsh(np.reshape(pose.pose.covariance, (6, 6))).min() > 0
    _, tf = harness.wait_for(lambda: harness.tf and harness.tf[-1], 10.0, 'map -> odom')
    assert tf.child_frame_id == 'odom'
    T_map_odom = transform_to_matrix(tf.transform)
    np.testing.assert_allclose(T_map_odom @ T_odom_base, T_map_base, atol=1e-6)

    assert _transition(harness, 'deactivate') and _state(harness) == 'inactive'
    harness.wait_for(lambda: harness.compressed_pub.get_subscription_count() == 0, 10.0,
                     'the image subscription to go')
    assert _transition(harness, 'cleanup') and _state(harness) == 'unconfigured'
    assert _transition(harness, 'shutdown') and _state(harness) == 'finalized'
    assert proc.poll() is None


@pytest.mark.parametrize('args, message', [
    (['-p', 'map:=/nonexistent/scene.liteloc'], 'does not exist'),
    ([], "'map' is required"),
    (['-p', 'map:={garbage}'], 'cannot load map'),
    (['-p', 'map:={garbage}', '-p', 'dense_iterations:=99'], 'dense_iterations'),
    (['-p', 'map:={garbage}', '-p', 'base_frame:=base_link', '-p',
      'base_from_camera:=[0.0, 0.0, 0.0, 0.0, 0.0, 0.5, 0.5]'], 'not a rigid transform'),
    (['-p', 'map:={garbage}', '-p', 'base_frame:=base_link', '-p',
      'base_from_camera:=[0.0, .nan, 0.0, 0.0, 0.0, 0.0, 1.0]'], 'NaN'),
    (['-p', 'map:={garbage}', '-p', 'publish_tf:=true'], 'publish_tf needs base_frame'),
])
def test_missing_map_exits_nonzero(tmp_path, args, message):
    garbage = tmp_path / 'garbage.liteloc'
    garbage.write_bytes(b'not a map')
    args = [a.format(garbage=garbage) for a in args]
    env = ros_environment()
    env['ROS_DOMAIN_ID'] = str(next(DOMAINS))
    proc = subprocess.run([sys.executable, '-m', 'liteloc_ros.ros.node', '--ros-args'] + args,
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert message in proc.stderr
