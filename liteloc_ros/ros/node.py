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
The ``localizer`` node: camera images in, camera poses in the map frame out.

Topics (names are parameters): images and ``CameraInfo`` in (sensor-data QoS unless
``image_qos`` is ``reliable``), an optional prior pose in; ``PoseWithCovarianceStamped`` out
(RELIABLE + TRANSIENT_LOCAL, depth 1, so late joiners get the last pose),
``liteloc_msgs/LocalizationStatus`` for every frame that is processed or rejected, and a
periodic ``diagnostic_msgs/DiagnosticArray`` on ``/diagnostics``.

Localization runs on a worker thread fed by a latest-only slot of length 1: a frame that
arrives while another waits replaces it and is counted as dropped, so nothing queues up.
Malformed input is answered at once with a ``BAD_INPUT`` / ``NO_CAMERA_INFO`` status and the
node keeps serving.

Parameters: :data:`PARAMETERS`. Those that set the localizer's
:class:`~liteloc_ros.localization.config.LocalizerConfig` do so through
:data:`CONFIG_PARAMETERS` (a test keeps this table equal to it):

================  ======================  =========================================
node parameter    config path             conversion
================  ======================  =========================================
dense_iterations  dense.iters             int
condense_k        dense.condense.enabled  condense_k > 0
condense_k        dense.condense.k        condense_k if > 0, else the base value
prior_mode        prior.mode              str
device            device                  str
================  ======================  =========================================
"""

import argparse
from dataclasses import dataclass
from pathlib import Path
import sys
import threading
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped
from liteloc_msgs.msg import LocalizationStatus
import numpy as np
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, qos_profile_sensor_data, QoSProfile,
                       ReliabilityPolicy)
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header
import torch

from .convert import (camera_from_info, error_status, image_to_rgb, pose_from_msg, pose_to_msg,
                      result_to_status, stamp_to_ns)
from ..camera import Camera
from ..localization.config import LocalizerConfig, PRIOR_MODES, with_overrides
from ..localization.localizer import Localizer

NODE_NAME = 'localizer'
IMAGE_QOS = ('sensor_data', 'reliable')
DEVICES = ('cpu', 'cuda')


@dataclass(frozen=True)
class ParamSpec:
    """
    One node parameter: its name, default (which fixes its type) and descriptor contents.

    :param name: parameter name.
    :param default: default value; its type is the parameter's type.
    :param description: what it does, shown by ``ros2 param describe``.
    :param read_only: whether it can only be set at start-up.
    :param value_range: inclusive ``(min, max)`` enforced by rclpy, for numbers.
    :param choices: allowed values of a string parameter (checked by the node).
    """

    name: str
    default: Any
    description: str
    read_only: bool = True
    value_range: Optional[Tuple[float, float]] = None
    choices: Tuple[str, ...] = ()

    def descriptor(self) -> ParameterDescriptor:
        """Build the ``ParameterDescriptor`` to declare this parameter with."""
        d = ParameterDescriptor(name=self.name, description=self.description,
                                read_only=self.read_only)
        if self.choices:
            d.additional_constraints = 'one of: ' + ', '.join(self.choices)
        if self.value_range is not None:
            lo, hi = self.value_range
            if isinstance(self.default, int):
                d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
            else:
                d.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                             to_value=float(hi), step=0.0)]
        return d


#: Every parameter of the node, in one place (mirrored in ``config/localizer.yaml``).
PARAMETERS: Tuple[ParamSpec, ...] = (
    ParamSpec('map', '', 'Path of the .liteloc map file to localize against (required).'),
    ParamSpec('image_topic', '/camera/image_raw', 'Input sensor_msgs/Image topic.'),
    ParamSpec('camera_info_topic', '/camera/camera_info',
              'Input sensor_msgs/CameraInfo topic (intrinsics and distortion of the images).'),
    ParamSpec('prior_topic', '/liteloc/prior_pose',
              'Input geometry_msgs/PoseWithCovarianceStamped prior camera pose in the map '
              'frame (optional).'),
    ParamSpec('pose_topic', '/liteloc/pose',
              'Output geometry_msgs/PoseWithCovarianceStamped: the camera in the map frame.'),
    ParamSpec('status_topic', '/liteloc/status',
              'Output liteloc_msgs/LocalizationStatus, one per frame, failures included.'),
    ParamSpec('map_frame', 'map', 'frame_id of published poses; priors must use it too.'),
    ParamSpec('dense_iterations', 4, 'Dense refinement iterations (0: sparse stage only).',
              read_only=False, value_range=(0, 50)),
    ParamSpec('condense_k', 1024,
              'K-means clusters for condensing dense matches (0 disables condensing; else '
              '>= 4).', read_only=False, value_range=(0, 1 << 20)),
    ParamSpec('prior_mode', 'auto',
              'Use of the prior pose: auto (dense start when the sparse pose fails or is far '
              'from the prior), always (skip the sparse stage when a prior is present), '
              'never.', read_only=False, choices=PRIOR_MODES),
    ParamSpec('prior_timeout_s', 1.0,
              'A prior is used only if its stamp is within this many seconds of the image.',
              read_only=False, value_range=(0.0, 1e6)),
    ParamSpec('device', 'cpu', 'Torch device of the localizer.', choices=DEVICES),
    ParamSpec('image_qos', 'sensor_data',
              'QoS of the image and CameraInfo subscriptions: sensor_data (best effort) or '
              'reliable.', choices=IMAGE_QOS),
    ParamSpec('num_threads', 0, 'Torch CPU threads (0: keep the torch default).',
              value_range=(0, 1024)),
    ParamSpec('diagnostics_period_s', 1.0, 'Period of /diagnostics messages, seconds.',
              value_range=(0.05, 3600.0)),
)


class StartupError(RuntimeError):
    """The node cannot start (missing or invalid map, invalid parameter value)."""


class LatestSlot:
    """
    A thread-safe mailbox of length 1: :meth:`put` replaces what has not been taken yet.

    The consumer always gets the newest item; replaced items are counted in :attr:`dropped`.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Optional[Any] = None
        self._closed = False
        self.dropped = 0

    def put(self, item: Any) -> bool:
        """
        Offer an item, replacing a waiting one.

        :return: ``True`` when a waiting item was replaced (dropped).
        """
        with self._cond:
            replaced = self._item is not None
            self.dropped += int(replaced)
            self._item = item
            self._cond.notify()
            return replaced

    def get(self, timeout: float) -> Optional[Any]:
        """
        Take the waiting item, waiting up to ``timeout`` seconds.

        :return: the item, or ``None`` on timeout or when closed.
        """
        with self._cond:
            if self._item is None and not self._closed:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item

    def close(self) -> None:
        """Wake the consumer; later :meth:`get` calls return at once."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()


@dataclass
class _Job:
    header: Header
    image: np.ndarray
    camera: Camera
    prior_T_cw: Optional[np.ndarray]


#: A :attr:`ConfigParam.convert` result that leaves the config field as the base has it.
KEEP = object()


@dataclass(frozen=True)
class ConfigParam:
    """
    How one node parameter sets one field of the localizer configuration.

    :param param: node parameter name (in :data:`PARAMETERS`).
    :param path: dotted field path in :class:`LocalizerConfig`, e.g. ``'dense.iters'``.
    :param convert: parameter value -> field value, or :data:`KEEP`.
    :param doc: the conversion in words (the module docstring's table shows it).
    """

    param: str
    path: str
    convert: Callable[[Any], Any]
    doc: str


def _condense_enabled(k: Any) -> bool:
    return int(k) > 0


def _condense_k(k: Any) -> Any:
    return int(k) if int(k) > 0 else KEEP


#: Node parameter -> localizer configuration field, one row per field (``localizer_config``).
CONFIG_PARAMETERS: Tuple[ConfigParam, ...] = (
    ConfigParam('dense_iterations', 'dense.iters', int, 'int'),
    ConfigParam('condense_k', 'dense.condense.enabled', _condense_enabled, 'condense_k > 0'),
    ConfigParam('condense_k', 'dense.condense.k', _condense_k,
                'condense_k if > 0, else the base value'),
    ConfigParam('prior_mode', 'prior.mode', str, 'str'),
    ConfigParam('device', 'device', str, 'str'),
)


def localizer_config(params: Dict[str, Any],
                     base: Optional[LocalizerConfig] = None) -> LocalizerConfig:
    """
    ``LocalizerConfig`` of the node's parameter values, by :data:`CONFIG_PARAMETERS`.

    :param params: parameter name -> value (the localizer-related ones are read).
    :param base: configuration to start from (default: ``LocalizerConfig()``).
    :return: the core configuration.
    :raises ValueError: when the core rejects a value (its ``__post_init__`` validates).
    """
    changes = {}
    for row in CONFIG_PARAMETERS:
        value = row.convert(params[row.param])
        if value is not KEEP:
            changes[row.path] = value
    return with_overrides(base if base is not None else LocalizerConfig(), changes)


def load_localizer(params: Dict[str, Any]) -> Localizer:
    """
    Load the map named by the parameters and build the :class:`Localizer`.

    :param params: parameter name -> value.
    :return: the localizer.
    :raises StartupError: no map given, the file is missing or not a valid map, or the
        localizer parameters are invalid.
    """
    path = str(params['map']).strip()
    if not path:
        raise StartupError("parameter 'map' is required (the path of a .liteloc map file), "
                           'e.g. --ros-args -p map:=/path/scene.liteloc')
    if not Path(path).is_file():
        raise StartupError(f"map file '{path}' does not exist or is not a file")
    try:
        config = localizer_config(params)
    except ValueError as e:
        raise StartupError(f'invalid localizer parameters: {e}') from e
    if int(params['num_threads']) > 0:
        torch.set_num_threads(int(params['num_threads']))
    try:
        return Localizer(path, config)
    except (OSError, ValueError) as e:  # MapFormatError is a ValueError
        raise StartupError(f"cannot load map '{path}': {e}") from e


class LocalizerNode(Node):
    """
    ROS wrapper of one :class:`liteloc_ros.localization.localizer.Localizer`.

    :param localizer: an object with the ``Localizer.localize`` signature to use instead of
        loading the ``map`` parameter (dependency injection for tests and embedding).
    :param kwargs: passed to :class:`rclpy.node.Node` (``context``, ``cli_args``, ...).
    :raises StartupError: invalid parameters or no usable map.
    """

    def __init__(self, localizer: Optional[Any] = None, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        for spec in PARAMETERS:
            self.declare_parameter(spec.name, spec.default, spec.descriptor())
        self._params = {spec.name: self.get_parameter(spec.name).value for spec in PARAMETERS}
        for spec in PARAMETERS:
            if spec.choices and self._params[spec.name] not in spec.choices:
                raise StartupError(f"parameter '{spec.name}' is '{self._params[spec.name]}', "
                                   f"expected one of {', '.join(spec.choices)}")
        self._prior_timeout_ns = int(self._params['prior_timeout_s'] * 1e9)

        if localizer is None:
            t0 = time.monotonic()
            localizer = load_localizer(self._params)
            self.get_logger().info(
                f"map '{self._params['map']}' ready in {time.monotonic() - t0:.2f} s")
        self._localizer = localizer
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

        self._stats_lock = threading.Lock()
        self._stats = {'received': 0, 'processed': 0, 'failed': 0, 'bad_input': 0}
        self._last_latency = float('nan')
        self._last_total = float('nan')
        self._last_ok: Optional[bool] = None
        self._camera: Optional[Camera] = None
        self._camera_error = ''
        self._prior: Optional[Tuple[int, np.ndarray]] = None
        self._slot = LatestSlot()
        self._stop = threading.Event()

        p = self._params
        pose_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._pose_pub = self.create_publisher(PoseWithCovarianceStamped, p['pose_topic'],
                                               pose_qos)
        self._status_pub = self.create_publisher(LocalizationStatus, p['status_topic'], 10)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        image_qos = (qos_profile_sensor_data if p['image_qos'] == 'sensor_data'
                     else QoSProfile(depth=10))
        self.create_subscription(CameraInfo, p['camera_info_topic'], self._on_camera_info,
                                 image_qos)
        self.create_subscription(Image, p['image_topic'], self._on_image, image_qos)
        self.create_subscription(PoseWithCovarianceStamped, p['prior_topic'], self._on_prior,
                                 10)
        self.create_timer(p['diagnostics_period_s'], self._publish_diagnostics)
        self._worker = threading.Thread(target=self._work, name='liteloc-worker', daemon=True)
        self._worker.start()
        self.get_logger().info(f"localizing images from '{p['image_topic']}' "
                               f"({p['image_qos']} QoS) into '{p['pose_topic']}'")

    # --- parameters ----------------------------------------------------------------------------
    def _on_set_parameters(self, params: List[rclpy.Parameter]) -> SetParametersResult:
        """Validate run-time changes (ranges and read_only are checked by rclpy)."""
        values = dict(self._params, **{p.name: p.value for p in params})
        for spec in PARAMETERS:
            if spec.choices and values[spec.name] not in spec.choices:
                return SetParametersResult(successful=False, reason=(
                    f"{spec.name} must be one of {', '.join(spec.choices)}"))
        if hasattr(self._localizer, 'config'):
            try:
                localizer_config(values, self._localizer.config)
            except ValueError as e:
                return SetParametersResult(successful=False, reason=str(e))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params: List[rclpy.Parameter]) -> None:
        """Apply accepted changes; the worker picks the new config up at its next frame."""
        self._params.update({p.name: p.value for p in params})
        self._prior_timeout_ns = int(self._params['prior_timeout_s'] * 1e9)
        if hasattr(self._localizer, 'config'):
            self._localizer.config = localizer_config(self._params, self._localizer.config)
        self.get_logger().info('parameters changed: ' + ', '.join(
            f'{p.name}={p.value}' for p in params))

    # --- inputs (executor thread) --------------------------------------------------------------
    def _on_camera_info(self, msg: CameraInfo) -> None:
        try:
            self._camera = camera_from_info(msg)
            self._camera_error = ''
        except ValueError as e:
            if not self._camera_error:
                self.get_logger().warning(f'CameraInfo rejected: {e}')
            self._camera, self._camera_error = None, str(e)

    def _on_prior(self, msg: PoseWithCovarianceStamped) -> None:
        frame = msg.header.frame_id
        try:
            if frame and frame != self._params['map_frame']:
                raise ValueError(f"frame_id '{frame}' is not the map frame "
                                 f"'{self._params['map_frame']}'")
            T_cw = pose_from_msg(msg)
        except ValueError as e:
            self._prior = None
            self.get_logger().warning(f'prior pose rejected: {e}')
            self._publish_error(msg.header, LocalizationStatus.BAD_INPUT,
                                f'prior pose rejected: {e}')
            return
        self._prior = (stamp_to_ns(msg.header.stamp), T_cw)

    def _on_image(self, msg: Image) -> None:
        with self._stats_lock:
            self._stats['received'] += 1
        header = Header(stamp=msg.header.stamp, frame_id=msg.header.frame_id)
        camera = self._camera
        if camera is None:
            if self._camera_error:
                self._reject(header, LocalizationStatus.BAD_INPUT,
                             f'CameraInfo rejected: {self._camera_error}')
            else:
                topic = self._params['camera_info_topic']
                self._reject(header, LocalizationStatus.NO_CAMERA_INFO,
                             f"no CameraInfo received yet on '{topic}'")
            return
        try:
            image = image_to_rgb(msg)
        except ValueError as e:
            self._reject(header, LocalizationStatus.BAD_INPUT, str(e))
            return
        if (image.shape[1], image.shape[0]) != camera.size:
            self._reject(header, LocalizationStatus.BAD_INPUT,
                         f'image is {image.shape[1]}x{image.shape[0]} but CameraInfo says '
                         f'{camera.width}x{camera.height}')
            return
        self._slot.put(_Job(header, image, camera, self._prior_for(stamp_to_ns(header.stamp))))

    def _prior_for(self, stamp_ns: int) -> Optional[np.ndarray]:
        prior = self._prior
        if prior is None or self._params['prior_mode'] == 'never':
            return None
        prior_ns, T_cw = prior
        return T_cw if abs(stamp_ns - prior_ns) <= self._prior_timeout_ns else None

    def _reject(self, header: Header, status: int, reason: str) -> None:
        with self._stats_lock:
            self._stats['bad_input'] += 1
        self.get_logger().warning(f'frame rejected: {reason}', throttle_duration_sec=5.0)
        self._publish_error(header, status, reason)

    def _publish_error(self, header: Header, status: int, reason: str) -> None:
        latency = self._latency(header)
        self._status_pub.publish(error_status(header, status, reason, latency,
                                              self._slot.dropped))

    def _latency(self, header: Header) -> float:
        return (self.get_clock().now().nanoseconds - stamp_to_ns(header.stamp)) * 1e-9

    # --- worker thread -------------------------------------------------------------------------
    def _work(self) -> None:
        while not self._stop.is_set():
            job = self._slot.get(timeout=0.1)
            if job is None:
                continue
            try:
                result = self._localizer.localize(job.image, job.camera, prior_T_cw=job.prior_T_cw)
            except ValueError as e:  # the core rejects an input it cannot use
                self._finish(job.header, None, LocalizationStatus.BAD_INPUT, str(e))
                continue
            except Exception as e:  # noqa: B902 - one bad frame must not stop the node
                self.get_logger().error(f'localizer raised on a frame: {type(e).__name__}: {e}')
                self._finish(job.header, None, LocalizationStatus.LOST,
                             f'localizer error: {type(e).__name__}: {e}')
                continue
            self._finish(job.header, result)

    def _finish(self, header: Header, result: Optional[Any],
                error_code: int = LocalizationStatus.LOST, error: str = '') -> None:
        if self._stop.is_set() or not self.context.ok():
            return
        ok = result is not None and result.success
        pose_header = Header(stamp=header.stamp, frame_id=self._params['map_frame'])
        if ok:
            self._pose_pub.publish(pose_to_msg(result.T_cw, result.covariance, pose_header))
        latency = self._latency(header)
        if result is None:
            status = error_status(header, error_code, error, latency, self._slot.dropped)
        else:
            status = result_to_status(result, header, latency, self._slot.dropped)
        self._status_pub.publish(status)
        with self._stats_lock:
            self._stats['processed'] += 1
            self._stats['failed'] += int(not ok)
            self._last_latency = latency
            self._last_total = float(status.time_total)
            self._last_ok = ok

    def stop_worker(self, timeout: float = 30.0) -> None:
        """Stop the worker thread and wait for it (finishing the frame in progress)."""
        self._stop.set()
        self._slot.close()
        self._worker.join(timeout)

    # --- diagnostics ---------------------------------------------------------------------------
    def stats(self) -> Dict[str, Any]:
        """Counters since start: frames received, processed, failed, rejected, dropped."""
        with self._stats_lock:
            out = dict(self._stats)
            out.update(dropped=self._slot.dropped, last_latency_s=self._last_latency,
                       last_total_s=self._last_total)
            return out

    def _publish_diagnostics(self) -> None:
        stats = self.stats()
        if self._last_ok is None:
            level, message = DiagnosticStatus.WARN, 'no frame localized yet'
        elif self._last_ok:
            level, message = DiagnosticStatus.OK, 'localized'
        else:
            level, message = DiagnosticStatus.WARN, 'last frame not localized'
        status = DiagnosticStatus(
            level=level, name=f'{self.get_name()}: localization', message=message,
            hardware_id=str(self._params['map']),
            values=[KeyValue(key=k, value=f'{v:.4f}' if isinstance(v, float) else str(v))
                    for k, v in stats.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(array)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """
    Run the ``localizer`` node until SIGINT or SIGTERM.

    :param argv: command-line arguments after the program name (default ``sys.argv[1:]``),
        ROS arguments (``--ros-args -p map:=... --params-file ...``) included.
    :return: exit status: 0 after a clean shutdown, 1 when the node cannot start.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog=NODE_NAME, description='LiteLoc visual localization node. Parameters: '
        + ', '.join(spec.name for spec in PARAMETERS) + ' (see config/localizer.yaml).')
    parser.parse_args(remove_ros_args([NODE_NAME] + args)[1:])
    # rclpy's handlers turn both SIGINT and SIGTERM into a context shutdown, so spin() ends
    # with ExternalShutdownException and the finally block below still runs.
    rclpy.init(args=[NODE_NAME] + args, signal_handler_options=SignalHandlerOptions.ALL)
    node = None
    executor = SingleThreadedExecutor()
    try:
        node = LocalizerNode()
        executor.add_node(node)
        executor.spin()
    except (StartupError, ParameterException) as e:
        rclpy.logging.get_logger(NODE_NAME).error(str(e))
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        if node is not None:
            node.stop_worker()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
