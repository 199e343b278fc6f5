# Copyright 2026 The liteloc_ros Authors
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""
The ``localizer`` node through real rclpy topics.

In-process tests inject a scripted localizer (frame dropping, prior hand-over, parameters);
end-to-end tests run the node as its own process on a small real map built from a tiny
synthetic scene, and send it good and bad frames.
"""

import hashlib
import itertools
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time
from typing import Callable, List, Optional

import cv2
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseWithCovarianceStamped
from liteloc_msgs.msg import LocalizationStatus
from liteloc_ros.camera import Camera
from liteloc_ros.datasets import load_dataset, read_image
from liteloc_ros.geometry import make_pose, pose_error, so3_exp
from liteloc_ros.localization import LocalizationResult, LocalizerConfig
from liteloc_ros.localization.config import get_field
from liteloc_ros.ros import node as node_module
from liteloc_ros.ros.convert import (camera_to_info, make_header, pose_from_msg, pose_to_msg,
                                     rgb_to_image, stamp_to_ns)
from liteloc_ros.ros.demo import CONFS, prepare_map
from liteloc_ros.ros.environment import config_path, ros_environment, use_shm_profile
from liteloc_ros.ros.node import (CONFIG_PARAMETERS, LatestSlot, localizer_config, LocalizerNode,
                                  PARAMETERS, StartupError)
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import CameraInfo, Image
import yaml

REPO = Path(__file__).resolve().parents[1]
DOMAINS = itertools.count(40 + os.getpid() % 20 * 3)
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
use_shm_profile()


class Harness:
    """A test-side rclpy node in its own context: publishes inputs, collects outputs."""

    def __init__(self, domain_id: int) -> None:
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('liteloc_test', context=self.context)
        self.statuses: List[LocalizationStatus] = []
        self.poses: List[PoseWithCovarianceStamped] = []
        self.cond = threading.Condition()
        self.hosted: List[LocalizerNode] = []
        n = self.node
        self.image_pub = n.create_publisher(Image, '/camera/image_raw', 10)
        self.info_pub = n.create_publisher(CameraInfo, '/camera/camera_info', 10)
        self.prior_pub = n.create_publisher(PoseWithCovarianceStamped, '/liteloc/prior_pose', 10)
        n.create_subscription(LocalizationStatus, '/liteloc/status', self._on(self.statuses), 100)
        n.create_subscription(PoseWithCovarianceStamped, '/liteloc/pose', self._on(self.poses),
                              QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                                         durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(n)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def host(self, node: LocalizerNode) -> LocalizerNode:
        """Spin a node under test in this context (it is stopped and destroyed by close)."""
        self.hosted.append(node)
        self.executor.add_node(node)
        return node

    def _on(self, sink: list) -> Callable:
        def callback(msg) -> None:
            with self.cond:
                sink.append(msg)
                self.cond.notify_all()
        return callback

    def wait_for(self, predicate: Callable[[], bool], timeout: float, what: str) -> None:
        """Wait until ``predicate()`` holds (checked under the lock)."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f'timed out waiting for {what}')
                self.cond.wait(min(left, 0.1))

    def wait_matched(self, timeout: float, proc: Optional[subprocess.Popen] = None) -> None:
        """Wait until the node subscribes to all inputs and publishes statuses and poses."""
        deadline = time.monotonic() + timeout
        while not (self.image_pub.get_subscription_count() and
                   self.info_pub.get_subscription_count() and
                   self.prior_pub.get_subscription_count() and
                   self.node.count_publishers('/liteloc/status') and
                   self.node.count_publishers('/liteloc/pose')):
            assert proc is None or proc.poll() is None, f'node exited ({proc.returncode})'
            assert time.monotonic() < deadline, 'node did not come up'
            time.sleep(0.05)
        time.sleep(0.2)    # let the reverse direction (status, pose) match as well

    def status_for(self, stamp_ns: int, timeout: float) -> LocalizationStatus:
        """Wait for the status whose header stamp is ``stamp_ns``."""
        def find():
            return next((s for s in self.statuses if stamp_to_ns(s.header.stamp) == stamp_ns),
                        None)
        self.wait_for(lambda: find() is not None, timeout, f'status of {stamp_ns}')
        return find()

    def pose_for(self, stamp_ns: int, timeout: float) -> PoseWithCovarianceStamped:
        """Wait for the pose whose header stamp is ``stamp_ns``."""
        def find():
            return next((p for p in self.poses if stamp_to_ns(p.header.stamp) == stamp_ns),
                        None)
        self.wait_for(lambda: find() is not None, timeout, f'pose of {stamp_ns}')
        return find()

    def send(self, rgb: np.ndarray, camera: Optional[Camera], stamp: int,
             tweak: Optional[Callable[[Image], None]] = None) -> None:
        """Publish a CameraInfo (unless ``camera`` is None) and then an image, same stamp."""
        if camera is not None:
            self.info_pub.publish(camera_to_info(camera, make_header(stamp, 'cam')))
            time.sleep(0.02)
        msg = rgb_to_image(rgb, make_header(stamp, 'cam'))
        if tweak is not None:
            tweak(msg)
        self.image_pub.publish(msg)

    def close(self) -> None:
        """Executor first, then the workers and nodes, then the context."""
        self.executor.shutdown()
        self.thread.join()
        for node in self.hosted:
            node.stop_worker()
            node.destroy_node()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


STAMPS = itertools.count(1_000_000_000_000_000_000, 1_000_000_000)


def _stamp() -> int:
    return next(STAMPS)


def _info(camera: Camera, stamp: int) -> CameraInfo:
    return camera_to_info(camera, make_header(stamp, 'cam'))


# --- in-process: node logic with a scripted localizer -----------------------------------------
class ScriptedLocalizer:
    """Localizer stand-in: returns a fixed pose after ``delay`` s and records its inputs."""

    def __init__(self, delay: float = 0.0) -> None:
        self.delay = delay
        self.calls = []
        self.T_cw = make_pose(so3_exp([0.1, 0.2, -0.1]), [0.5, -0.2, 1.5])

    def localize(self, image, camera, prior_T_cw=None) -> LocalizationResult:
        self.calls.append((image.shape, camera, prior_T_cw))
        time.sleep(self.delay)
        return LocalizationResult(success=True, reason='', T_cw=self.T_cw,
                                  covariance=np.eye(6) * 1e-4, source='sparse',
                                  sparse_inliers=99, times={'total': self.delay})


CAM = Camera(32, 24, np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]]),
             np.array([0.05, -0.01, 0.001, 0.0, 0.0]))
RGB = np.random.default_rng(1).integers(0, 256, (24, 32, 3), dtype=np.uint8)


@pytest.fixture
def scripted():
    """Make a :class:`LocalizerNode` around a :class:`ScriptedLocalizer`, with a harness."""
    harnesses = []

    def make(delay: float = 0.0, **overrides):
        harness = Harness(next(DOMAINS))
        harnesses.append(harness)
        loc = ScriptedLocalizer(delay)
        node = harness.host(LocalizerNode(
            localizer=loc, context=harness.context,
            parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()]))
        harness.wait_matched(10.0)
        return harness, loc, node
    yield make
    for harness in harnesses:
        harness.close()


def test_parameter_table_matches_yaml():
    """config/localizer.yaml lists every parameter with its default, and nothing else."""
    conf = yaml.safe_load(config_path('localizer.yaml').read_text())['/**']['ros__parameters']
    assert conf == {spec.name: spec.default for spec in PARAMETERS}
    for spec in PARAMETERS:
        d = spec.descriptor()
        assert d.description and d.name == spec.name
    assert next(s for s in PARAMETERS if s.name == 'map').read_only


def test_config_table_maps_node_parameters_onto_the_config():
    """Every row of the table names a node parameter and a config field; defaults agree."""
    defaults = {spec.name: spec.default for spec in PARAMETERS}
    assert {row.param for row in CONFIG_PARAMETERS} == \
        {'dense_iterations', 'condense_k', 'prior_mode', 'device'}
    for row in CONFIG_PARAMETERS:
        assert row.param in defaults
        get_field(LocalizerConfig(), row.path)        # raises on an unknown path
    assert localizer_config(defaults) == LocalizerConfig()
    cfg = localizer_config(dict(defaults, dense_iterations=2, condense_k=64, prior_mode='never'))
    assert (cfg.dense.iters, cfg.dense.condense.enabled, cfg.dense.condense.k,
            cfg.prior.mode) == (2, True, 64, 'never')
    off = localizer_config(dict(defaults, condense_k=0), base=cfg)
    assert off.dense.condense.enabled is False and off.dense.condense.k == 64
    with pytest.raises(ValueError, match='dense.condense.k'):
        localizer_config(dict(defaults, condense_k=2))


def test_config_table_is_documented():
    """The node module's docstring shows exactly the rows of ``CONFIG_PARAMETERS``."""
    lines = node_module.__doc__.split('\n')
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
    np.testing.assert_allclose(np.reshape(pose.pose.covariance, (6, 6)), np.eye(6) * 1e-4)
    shape, camera, prior = loc.calls[-1]
    assert shape == (24, 32, 3) and prior is None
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
    arrays = []
    harness.node.create_subscription(DiagnosticArray, '/diagnostics', harness._on(arrays), 10)
    stamp = _stamp()
    harness.send(RGB, CAM, stamp)
    harness.status_for(stamp, 5.0)

    def processed():
        for array in arrays:
            values = {kv.key: kv.value for kv in array.status[0].values}
            if values.get('processed') == '1':
                return array.status[0], values
        return None
    harness.wait_for(lambda: processed() is not None, 10.0, 'diagnostics')
    status, values = processed()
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
    key = hashlib.sha1()
    for src in sorted((REPO / 'liteloc_ros').rglob('*.py')):
        if 'tools' not in src.parts and src.name != 'node.py':
            key.update(src.read_bytes())
    root = request.config.cache.mkdir(f'liteloc_tiny_map_{key.hexdigest()[:12]}')
    return prepare_map(root, CONFS['tiny'])


@pytest.fixture(scope='module')
def node_proc(real_map, tmp_path_factory):
    """Start the node process (params file + -p overrides), with a harness and test frames."""
    params = tmp_path_factory.mktemp('params') / 'params.yaml'
    params.write_text(yaml.safe_dump({'/**': {'ros__parameters': {
        'dense_iterations': 2, 'prior_timeout_s': 2.5, 'condense_k': 64}}}))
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
    assert values[3].string_value == '/camera/image_raw' and values[4].string_value == 'map'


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


def test_e2e_sigterm_exits_cleanly(node_proc):
    proc, harness, frames = node_proc
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(60.0) == 0


@pytest.mark.parametrize('args, message', [
    (['-p', 'map:=/nonexistent/scene.liteloc'], 'does not exist'),
    ([], "'map' is required"),
    (['-p', 'map:={garbage}'], 'cannot load map'),
    (['-p', 'map:={garbage}', '-p', 'dense_iterations:=99'], 'dense_iterations'),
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
