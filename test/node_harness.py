# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Test-side ROS plumbing shared by the node tests (not a test module).

:class:`Harness` is an rclpy node in its own context and domain, on localhost discovery,
spun by a multi-threaded executor: it publishes the node's inputs, collects its outputs and
calls its services, and can host an in-process :class:`LocalizerNode`.
:class:`ScriptedLocalizer` stands in for the localizer.
"""

import itertools
import os
import threading
import time
from typing import Any, Callable, Dict, List, Optional

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from liteloc_msgs.msg import LocalizationStatus
from liteloc_ros.camera import Camera
from liteloc_ros.geometry import make_pose, so3_exp
from liteloc_ros.localization import LocalizationResult
from liteloc_ros.ros.convert import camera_to_info, make_header, rgb_to_image, stamp_to_ns
from liteloc_ros.ros.environment import use_shm_profile
from liteloc_ros.ros.node import LocalizerNode
from nav_msgs.msg import Odometry
import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, Imu
from tf2_msgs.msg import TFMessage

DOMAINS = itertools.count(40 + os.getpid() % 20 * 3)
STAMPS = itertools.count(1_000_000_000_000_000_000, 1_000_000_000)
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
use_shm_profile()

CAM = Camera(32, 24, np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]]),
             np.array([0.05, -0.01, 0.001, 0.0, 0.0]))
RGB = np.random.default_rng(1).integers(0, 256, (24, 32, 3), dtype=np.uint8)


def next_stamp() -> int:
    """Return a fresh image stamp (ns), one second after the previous one."""
    return next(STAMPS)


class Harness:
    """A test-side rclpy node in its own context: publishes inputs, collects outputs."""

    def __init__(self, domain_id: int) -> None:
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('liteloc_test', context=self.context)
        self.statuses: List[LocalizationStatus] = []
        self.poses: List[PoseWithCovarianceStamped] = []
        self.tf: List[Any] = []
        self.diagnostics: List[DiagnosticArray] = []
        self.cond = threading.Condition()
        self.hosted: List[LocalizerNode] = []
        n = self.node
        self.image_pub = n.create_publisher(Image, '/camera/image_raw', 10)
        self.compressed_pub = n.create_publisher(CompressedImage, '/camera/image_raw/compressed',
                                                 10)
        self.info_pub = n.create_publisher(CameraInfo, '/camera/camera_info', 10)
        self.prior_pub = n.create_publisher(PoseWithCovarianceStamped, '/liteloc/prior_pose', 10)
        self.odom_pub = n.create_publisher(Odometry, '/odom', 10)
        self.imu_pub = n.create_publisher(Imu, '/imu/data', 10)
        self.tf_pub = n.create_publisher(TFMessage, '/tf', QoSProfile(depth=100))
        n.create_subscription(LocalizationStatus, '/liteloc/status', self._on(self.statuses), 100)
        n.create_subscription(PoseWithCovarianceStamped, '/liteloc/pose', self._on(self.poses),
                              QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                                         durability=DurabilityPolicy.TRANSIENT_LOCAL))
        n.create_subscription(TFMessage, '/tf', self._on_tf, QoSProfile(depth=100))
        n.create_subscription(DiagnosticArray, '/diagnostics', self._on(self.diagnostics), 100)
        self.executor = MultiThreadedExecutor(num_threads=4, context=self.context)
        self.executor.add_node(n)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        """
        Spin until the executor shuts down, on through rclpy's destruction race.

        A lifecycle transition run on one of the executor's worker threads destroys entities
        (subscriptions, publishers and their QoS event handlers) while the spinning thread may
        be adding them to its wait set; rclpy 7.1 then raises ``InvalidHandle`` there. The
        next wait set no longer holds them, so a host of several threads spins on.
        """
        while True:
            try:
                self.executor.spin()
                return
            except _rclpy.InvalidHandle:
                continue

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

    def _on_tf(self, msg: TFMessage) -> None:
        with self.cond:
            for t in msg.transforms:
                if t.header.frame_id == 'map':          # only what the node publishes
                    self.tf.append((time.time_ns(), t))
            self.cond.notify_all()

    def wait_for(self, predicate: Callable[[], Any], timeout: float, what: str) -> Any:
        """Wait until ``predicate()`` is truthy (checked under the lock); return its value."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                value = predicate()
                if value:
                    return value
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f'timed out waiting for {what}')
                self.cond.wait(min(left, 0.1))

    def wait_matched(self, timeout: float, proc=None, image_pub=None) -> None:
        """Wait until the node subscribes to all inputs and publishes statuses and poses."""
        image_pub = image_pub or self.image_pub
        deadline = time.monotonic() + timeout
        while not (image_pub.get_subscription_count() and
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
        return self.wait_for(lambda: next((s for s in self.statuses
                                           if stamp_to_ns(s.header.stamp) == stamp_ns), None),
                             timeout, f'status of {stamp_ns}')

    def pose_for(self, stamp_ns: int, timeout: float) -> PoseWithCovarianceStamped:
        """Wait for the pose whose header stamp is ``stamp_ns``."""
        return self.wait_for(lambda: next((p for p in self.poses
                                           if stamp_to_ns(p.header.stamp) == stamp_ns), None),
                             timeout, f'pose of {stamp_ns}')

    def diagnostic(self, predicate: Callable[[Any, Dict[str, str]], bool],
                   timeout: float) -> Any:
        """Wait for a ``/diagnostics`` status ``s`` with ``predicate(s, values)``."""
        def find():
            for array in self.diagnostics:
                for s in array.status:
                    if predicate(s, {kv.key: kv.value for kv in s.values}):
                        return s
            return None
        return self.wait_for(find, timeout, 'a diagnostics status')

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

    def call(self, srv_type: Any, name: str, request: Any, timeout: float = 30.0) -> Any:
        """Call a service and wait for its response (the client is made and destroyed here)."""
        client = self.node.create_client(srv_type, name)
        try:
            assert client.wait_for_service(timeout_sec=timeout), f'no service {name}'
            future = client.call_async(request)
            self.wait_for(future.done, timeout, f'the response of {name}')
            return future.result()
        finally:
            self.node.destroy_client(client)

    def close(self) -> None:
        """Executor first, then the workers and nodes, then the context."""
        self.executor.shutdown()
        self.thread.join()
        for node in self.hosted:
            node.stop_worker()
            node.destroy_node()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


class ScriptedLocalizer:
    """
    Localizer stand-in: returns a fixed pose after ``delay`` s and records its inputs.

    :param delay: seconds each call takes.
    :param meta: map metadata exposed as ``map.meta`` (e.g. a ``cameras`` record).
    :param name: told apart in tests that swap maps.
    """

    def __init__(self, delay: float = 0.0, meta: Optional[Dict[str, Any]] = None,
                 name: str = 'scripted') -> None:
        self.delay = delay
        self.name = name
        self.calls = []
        self.ups = []                       # the up direction each call was given
        self.T_cw = make_pose(so3_exp([0.1, 0.2, -0.1]), [0.5, -0.2, 1.5])
        self.covariance = np.diag([1e-4, 2e-4, 3e-4, 1e-5, 2e-5, 3e-5])
        if meta is not None:
            self.map = type('Map', (), {'meta': meta})()

    def localize(self, image, camera, prior_T_cw=None, up=None) -> LocalizationResult:
        self.calls.append((image, camera, prior_T_cw))
        self.ups.append(up)
        time.sleep(self.delay)
        return LocalizationResult(success=True, reason='', T_cw=self.T_cw,
                                  covariance=self.covariance.copy(), source='sparse',
                                  sparse_inliers=99, times={'total': self.delay})


def make_scripted(harnesses: List[Harness], delay: float = 0.0, image_pub: str = 'raw',
                  localizer: Optional[Any] = None, factory: Optional[Callable] = None,
                  **overrides: Any):
    """
    Start a harness and a :class:`LocalizerNode` around a :class:`ScriptedLocalizer`.

    :param harnesses: the harness is appended here (the fixture closes them).
    :param delay: the scripted localizer's delay.
    :param image_pub: which image publisher to wait on: ``'raw'`` or ``'compressed'``.
    :param localizer: localizer to inject instead of a new :class:`ScriptedLocalizer`.
    :param factory: ``localizer_factory`` of the node; with a factory and no ``localizer``
        nothing is injected and every map comes from the factory.
    :param overrides: parameter values.
    :return: ``(harness, localizer, node)``.
    """
    harness = Harness(next(DOMAINS))
    harnesses.append(harness)
    loc = localizer
    if loc is None and factory is None:
        loc = ScriptedLocalizer(delay)
    node = harness.host(LocalizerNode(
        localizer=loc, localizer_factory=factory, context=harness.context,
        parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()]))
    if node.configured and overrides.get('autostart', True):
        pub = harness.compressed_pub if image_pub == 'compressed' else harness.image_pub
        harness.wait_matched(10.0, image_pub=pub)
    return harness, loc, node
