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
The ``localizer`` node: a managed (lifecycle) node, camera images in, poses in the map out.

Lifecycle (``rclpy.lifecycle``): ``configure`` validates the parameters, loads and validates
the map and creates the (lifecycle) publishers and the services; ``activate`` creates the
subscriptions and starts localizing; ``deactivate`` destroys the subscriptions and stops
localizing; ``cleanup`` frees the map. A configure that fails (missing or invalid map, an
invalid parameter) returns FAILURE with the reason logged and on ``/diagnostics``; the node
stays unconfigured and its configure-time parameters (``map`` among them) stay writable, so
another configure can try again. With ``autostart`` (default) the constructor configures and
activates, raising :class:`StartupError` when that fails (``main`` exits with status 1).

Topics (names are parameters, :data:`~liteloc_ros.ros.params.PARAMETERS`, relative to the
node's namespace; ``/tf``, ``/tf_static`` and ``/diagnostics`` are absolute): images
(``sensor_msgs/Image``, or ``sensor_msgs/CompressedImage`` on ``<image_topic>/compressed``
with ``image_transport: compressed``) and ``CameraInfo`` in (sensor-data QoS unless
``image_qos`` is ``reliable``), an optional prior pose in (of the camera, or of the base with
``prior_frame: base``), ``initialpose`` in (RViz's robot pose in ``map_frame``, as AMCL takes
it: seeds the next frame, widens its prior gate by its covariance, restarts tracking);
``PoseWithCovarianceStamped`` out (RELIABLE + TRANSIENT_LOCAL, depth 1): the camera's optical
frame in ``map_frame``, or with ``base_frame`` set the base's pose with the covariance carried
over to it; the camera mount is ``base_from_camera`` or, with ``camera_mount`` resolving to
``tf``, the chain ``base_frame -> image frame_id`` from ``/tf_static`` (transient local) and
``/tf`` at the image stamp (frames wait with ``WAITING_FOR_TRANSFORM`` until it arrives);
``liteloc_msgs/LocalizationStatus`` for every frame that is processed or rejected;
``~/map_cloud`` (the map's Gaussian centres, transient local, at activation and after
``~/load_map``), ``~/path`` (accepted poses), ``~/debug_image`` (inlier matches, only while
subscribed, at most ``debug_rate``); ``/diagnostics``. With ``publish_tf``,
``map_frame -> odom_frame`` on ``/tf``: from ``odom -> base`` at the image stamp, the
``odom_frame -> ... -> base_frame`` chain on ``/tf`` / ``/tf_static`` when there is one, else
``nav_msgs/Odometry`` on ``odom_topic``; the latest one is republished at ``tf_rate``,
stamped now + ``transform_tolerance``. While the node lives, the package's Python logging
goes to its logger (:class:`~liteloc_ros.ros.logs.LogRoute`), so to ``/rosout``.

Services (node-relative): ``~/relocalize`` (``std_srvs/Trigger``: forget the tracking state and
the prior, the next frame runs the sparse stage) and ``~/load_map``
(``liteloc_msgs/LoadMap``: load and validate another map, then swap it in between two
frames; the old map stays on any failure). ``~/load_map`` runs in its own callback group,
so with the multi-threaded executor of :func:`main` loading never blocks image handling.

Localization runs on a worker thread fed by a latest-only slot of length 1: a frame that
arrives while another waits replaces it and is counted as dropped, so nothing queues up.
Malformed input (images, compressed payloads, priors, odometry) is answered at once with a
``BAD_INPUT`` / ``NO_CAMERA_INFO`` status and the node keeps serving. When the CameraInfo's
field of view or aspect ratio differs from the map's training cameras by more than
``camera_mismatch_tolerance``, the node says so once in the log, in ``/diagnostics``, and in
the status reason of every frame it affects.
"""

import argparse
from dataclasses import dataclass
import math
from pathlib import Path
import sys
import textwrap
import threading
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from liteloc_msgs.msg import LocalizationStatus
from liteloc_msgs.srv import LoadMap
from nav_msgs.msg import Odometry, Path as NavPath
import numpy as np
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import (DurabilityPolicy, qos_profile_sensor_data, QoSProfile,
                       ReliabilityPolicy)
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_msgs.msg import Header
from std_srvs.srv import Trigger
from tf2_msgs.msg import TFMessage
import torch

from .convert import (camera_from_info, compressed_to_rgb, draw_inliers, error_status,
                      image_to_rgb, point_cloud, pose_from_msg, pose_to_msg, result_to_status,
                      rgb_to_image, stamp_to_ns)
from .logs import LogRoute
from .params import (check_choices, CONFIG_PARAMETERS, localizer_config, PARAMETERS, Settings,
                     settings_from, SPECS, StartupError)
from .transforms import (base_pose, fill_unknown, gate_widening, map_to_odom, odometry_sample,
                         pose_variances, strip_frame, transform_edges, transform_stamped)
from ..camera import Camera, camera_mismatch
from ..geometry import camera_center, invert_pose
from ..localization.config import LocalizerConfig, with_overrides
from ..localization.covariance import attached_frame_covariance
from ..localization.localizer import Localizer
from ..localization.tracking import Tracker
from ..tf_buffer import TfBuffer, TransformError

__all__ = ['CONFIG_PARAMETERS', 'LatestSlot', 'load_localizer', 'localizer_config',
           'LocalizerNode', 'main', 'PARAMETERS', 'StartupError']

NODE_NAME = 'localizer'
#: Time span of odometry kept for lookups at image stamps (poses arrive seconds late on CPU).
ODOM_BUFFER_S = 30.0
#: A bad-input status about odometry or /tf is sent at most this often per distinct reason.
BAD_ODOM_REPORT_S = 1.0
#: ``~/path`` keeps the last this many accepted poses.
PATH_MAX_POSES = 1000
#: Seed of the ``~/map_cloud`` subsample (the same map always gives the same cloud).
MAP_CLOUD_SEED = 0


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

    def clear(self) -> None:
        """Drop the waiting item (not counted as dropped) and reopen the slot."""
        with self._cond:
            self._item = None
            self._closed = False

    def close(self) -> None:
        """Wake the consumer; later :meth:`get` calls return at once."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()


@dataclass
class _Prior:
    stamp_ns: int
    T_map: np.ndarray                 # pose in the map of the camera, or of the base
    of_base: bool
    widen: Optional[Tuple[float, float]] = None   # gate widening (m, deg), initialpose only
    initial: bool = False             # initialpose: seeds the next frame, restarts tracking


@dataclass
class _Job:
    header: Header
    image: np.ndarray
    camera: Camera
    prior_T_cw: Optional[np.ndarray]
    note: str = ''
    T_base_cam: Optional[np.ndarray] = None
    widen: Optional[Tuple[float, float]] = None
    restart: bool = False


def load_localizer(path: str, config: LocalizerConfig) -> Localizer:
    """
    Load a map file and build the :class:`Localizer` on it.

    :param path: the ``.liteloc`` file.
    :param config: localizer configuration.
    :return: the localizer.
    :raises StartupError: no path given, the file is missing, or it is not a valid map.
    """
    path = str(path).strip()
    if not path:
        raise StartupError("parameter 'map' is required (the path of a .liteloc map file), "
                           'e.g. --ros-args -p map:=/path/scene.liteloc')
    if not Path(path).is_file():
        raise StartupError(f"map file '{path}' does not exist or is not a file")
    try:
        return Localizer(path, config)
    except (OSError, ValueError) as e:  # MapFormatError is a ValueError
        raise StartupError(f"cannot load map '{path}': {e}") from e


def _map_camera_record(localizer: Any) -> Optional[Dict[str, Any]]:
    meta = getattr(getattr(localizer, 'map', None), 'meta', None)
    return meta.get('cameras') if isinstance(meta, dict) else None


class LocalizerNode(LifecycleNode):
    """
    ROS 2 managed node around one :class:`liteloc_ros.localization.localizer.Localizer`.

    :param localizer: an object with the ``Localizer.localize`` signature used by every
        configure instead of loading the ``map`` parameter (tests, embedding).
    :param localizer_factory: ``(path, config) -> localizer`` used to load maps (configure
        without ``localizer``, and ``~/load_map``); raises :class:`StartupError` (or
        ``ValueError`` / ``OSError``) for a path it cannot load. Default
        :func:`load_localizer`.
    :param kwargs: passed to :class:`rclpy.lifecycle.LifecycleNode` (``context``,
        ``parameter_overrides``, ...).
    :raises StartupError: with ``autostart``, when configure or activate fails.
    """

    def __init__(self, localizer: Optional[Any] = None,
                 localizer_factory: Optional[Callable[[str, LocalizerConfig], Any]] = None,
                 **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        for spec in PARAMETERS:
            self.declare_parameter(spec.name, spec.default, spec.descriptor())
        self._params = {spec.name: self.get_parameter(spec.name).value for spec in PARAMETERS}
        self._injected = localizer
        self._factory = localizer_factory or load_localizer
        self._configured = False
        self._internal_set = False
        self._configure_error = ''
        self._settings: Optional[Settings] = None
        self._localizer: Optional[Any] = None
        self._map_record: Optional[Dict[str, Any]] = None
        # held by the worker around each localize call and by the map swap
        self._localizer_lock = threading.Lock()
        self._relocalize = threading.Event()
        self._tracker: Optional[Tracker] = None     # the worker's; follows self._localizer
        self._stats_lock = threading.Lock()
        self._stats = {'received': 0, 'processed': 0, 'failed': 0, 'bad_input': 0}
        self._last_latency = float('nan')
        self._last_total = float('nan')
        self._last_ok: Optional[bool] = None
        self._camera: Optional[Camera] = None
        self._camera_msg_key: Optional[Tuple] = None
        self._camera_error = ''
        self._mismatch = ''
        self._mismatch_logged: set = set()
        self._prior: Optional[_Prior] = None
        self._initial: Optional[_Prior] = None
        self._last_published: Optional[np.ndarray] = None   # T_map_<published frame>
        self._path = NavPath()
        self._mounts_logged: Dict[str, str] = {}
        self._debug_last = -math.inf      # monotonic time of the last ~/debug_image
        self.debug_images = 0             # ~/debug_image messages sent
        self._prior_timeout_ns = int(self._params['prior_timeout_s'] * 1e9)
        self._slot = LatestSlot()
        self._stop = threading.Event()
        self._worker: Optional[threading.Thread] = None
        self._tf = TfBuffer(ODOM_BUFFER_S)            # /tf and /tf_static
        self._odom_msgs = TfBuffer(ODOM_BUFFER_S)     # odom_topic's odom_frame -> base_frame
        self._tf_lock = threading.Lock()
        self._map_odom: Optional[np.ndarray] = None
        self._map_odom_note = ''
        self._odom_source = 'none'
        self._bad_reported: Dict[str, float] = {}
        self._entities: Dict[str, Any] = {}
        self._subscriptions_made: List[Any] = []
        self._load_group = MutuallyExclusiveCallbackGroup()

        # the core's Python logging goes to this node's logger (and /rosout) while it lives
        self._log_route = LogRoute(self.get_logger())
        # not managed: /diagnostics reports an unconfigured node and why configure failed
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_timer(self._params['diagnostics_period_s'], self._publish_diagnostics)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        if self._params['autostart']:
            error = ''
            if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                error = self._configure_error or 'configure failed'
            elif self.trigger_activate() != TransitionCallbackReturn.SUCCESS:
                error = 'activate failed'
            if error:                 # leave no half-built node behind (its handles, timers)
                self.destroy_node()
                raise StartupError(error)

    # --- lifecycle -----------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Validate the parameters, load the map, create publishers and services."""
        t0 = time.monotonic()
        try:
            settings = settings_from(self._params)
            if int(settings['num_threads']) > 0:
                torch.set_num_threads(int(settings['num_threads']))
            if self._injected is not None:
                localizer = self._injected
            else:
                localizer = self._load(settings['map'], settings.config)
        except Exception as e:  # noqa: B902 - a raise here would become an unlogged error state
            self._configure_error = str(e) if isinstance(e, StartupError) else \
                f'{type(e).__name__}: {e}'
            self.get_logger().error(f'configure failed: {self._configure_error}')
            self._publish_diagnostics()
            return TransitionCallbackReturn.FAILURE
        self._configure_error = ''
        if isinstance(localizer, Localizer):
            # compile the numba kernels now (tens of seconds once after an install), before
            # activate subscribes, so no frame waits on the compiler
            try:
                self.get_logger().info(f'warm-up in {localizer.warm_up():.2f} s')
            except Exception as e:  # noqa: B902 - a failed warm-up must not block configure
                self.get_logger().warning(f'warm-up failed: {type(e).__name__}: {e}')
        self._settings, self._localizer = settings, localizer
        self._map_record = _map_camera_record(localizer)
        self._prior_timeout_ns = int(settings['prior_timeout_s'] * 1e9)
        pose_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.TRANSIENT_LOCAL)
        e = self._entities
        e['pose_pub'] = self.create_lifecycle_publisher(PoseWithCovarianceStamped,
                                                        settings['pose_topic'], pose_qos)
        e['status_pub'] = self.create_lifecycle_publisher(LocalizationStatus,
                                                          settings['status_topic'], 10)
        if settings['publish_tf']:
            e['tf_pub'] = self.create_lifecycle_publisher(TFMessage, '/tf',
                                                          QoSProfile(depth=100))
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        e['cloud_pub'] = self.create_lifecycle_publisher(PointCloud2, '~/map_cloud', latched)
        e['path_pub'] = self.create_lifecycle_publisher(NavPath, '~/path', 10)
        e['debug_pub'] = self.create_lifecycle_publisher(Image, '~/debug_image', 1)
        e['relocalize_srv'] = self.create_service(Trigger, '~/relocalize', self._on_relocalize)
        e['load_map_srv'] = self.create_service(LoadMap, '~/load_map', self._on_load_map,
                                                callback_group=self._load_group)
        self._configured = True
        what = f"map '{settings['map']}'" if self._injected is None else 'the given localizer'
        self.get_logger().info(f'configured with {what} in {time.monotonic() - t0:.2f} s')
        if self._map_record is None:
            self.get_logger().info('the map records no training cameras: CameraInfo is not '
                                   'checked against them')
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Create the subscriptions (and the /tf timer), start the worker."""
        s = self._settings
        image_qos = (qos_profile_sensor_data if s['image_qos'] == 'sensor_data'
                     else QoSProfile(depth=10))
        subs = [self.create_subscription(CameraInfo, s['camera_info_topic'],
                                         self._on_camera_info, image_qos)]
        if s['image_transport'] == 'compressed':
            topic = s['image_topic'].rstrip('/') + '/compressed'
            subs.append(self.create_subscription(CompressedImage, topic, self._on_compressed,
                                                 image_qos))
        else:
            topic = s['image_topic']
            subs.append(self.create_subscription(Image, topic, self._on_image, image_qos))
        subs.append(self.create_subscription(PoseWithCovarianceStamped, s['prior_topic'],
                                             self._on_prior, 10))
        # relative, as AMCL's: RViz's "2D Pose Estimate" publishes /initialpose
        subs.append(self.create_subscription(PoseWithCovarianceStamped, 'initialpose',
                                             self._on_initialpose, 10))
        if s['publish_tf'] or s.mount == 'tf':
            subs.append(self.create_subscription(TFMessage, '/tf', self._on_tf,
                                                 QoSProfile(depth=100)))
            # a mount published before this node started must arrive: transient local
            subs.append(self.create_subscription(
                TFMessage, '/tf_static', self._on_tf_static,
                QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)))
        if s['publish_tf']:
            subs.append(self.create_subscription(Odometry, s['odom_topic'], self._on_odometry,
                                                 qos_profile_sensor_data))
            self._entities['tf_timer'] = self.create_timer(1.0 / s['tf_rate'],
                                                           self._publish_tf)
        self._subscriptions_made = subs
        self._stop.clear()
        self._slot.clear()
        self._worker = threading.Thread(target=self._work, name='liteloc-worker', daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"localizing images from '{self.resolve_topic_name(topic)}' ({s['image_qos']} QoS) "
            f"into '{self.resolve_topic_name(s['pose_topic'])}'"
            + (f" as '{s['base_frame']}' (camera mount: {s.mount})" if s['base_frame'] else ''))
        result = super().on_activate(state)
        self._publish_map_cloud()
        return result

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Destroy the subscriptions and the /tf timer, stop the worker."""
        self._deactivate()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Destroy publishers and services, free the map."""
        self._cleanup()
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release everything, whatever the state."""
        self._deactivate()
        self._cleanup()
        return super().on_shutdown(state)

    def _deactivate(self) -> None:
        for sub in self._subscriptions_made:
            self.destroy_subscription(sub)
        self._subscriptions_made = []
        timer = self._entities.pop('tf_timer', None)
        if timer is not None:
            self.destroy_timer(timer)
        self.stop_worker()

    def _cleanup(self) -> None:
        for key in ('pose_pub', 'status_pub', 'tf_pub', 'cloud_pub', 'path_pub', 'debug_pub'):
            pub = self._entities.pop(key, None)
            if pub is not None:
                self.destroy_lifecycle_publisher(pub)
        for key in ('relocalize_srv', 'load_map_srv'):
            srv = self._entities.pop(key, None)
            if srv is not None:
                self.destroy_service(srv)
        with self._localizer_lock:
            self._localizer, self._tracker = None, None
        self._settings, self._map_record, self._configured = None, None, False
        self._camera, self._camera_msg_key, self._prior, self._mismatch = None, None, None, ''
        self._initial, self._last_published, self._path = None, None, NavPath()
        self._mounts_logged.clear()
        self._tf, self._odom_msgs = TfBuffer(ODOM_BUFFER_S), TfBuffer(ODOM_BUFFER_S)
        with self._tf_lock:
            self._map_odom, self._map_odom_note, self._odom_source = None, '', 'none'

    def destroy_node(self) -> None:
        """
        Stop the worker, destroy the node and its lifecycle state machine.

        rclpy's ``destroy_node`` leaves the state machine to the garbage collector; collected
        later in a forked child process (a multiprocessing pool) it crashes, so it is
        released here.
        """
        self.stop_worker()
        self._log_route.close()
        super().destroy_node()
        self._state_machine.destroy_when_not_in_use()

    @property
    def configured(self) -> bool:
        """Return True while the node is inactive or active."""
        return self._configured

    # --- parameters ----------------------------------------------------------------------------
    def _on_set_parameters(self, params: List[rclpy.Parameter]) -> SetParametersResult:
        """Validate changes: configure-time ones only while unconfigured; choices; config."""
        for p in params:
            spec = SPECS.get(p.name)
            if (spec is not None and spec.when == 'configure' and self._configured
                    and not self._internal_set):
                return SetParametersResult(successful=False, reason=(
                    f"'{p.name}' can change only while the node is unconfigured (deactivate and "
                    'clean up first; ~/load_map switches maps)'))
        values = dict(self._params, **{p.name: p.value for p in params if p.name in SPECS})
        reason = check_choices(values)
        if reason:
            return SetParametersResult(successful=False, reason=reason)
        config = getattr(self._localizer, 'config', None)
        try:
            localizer_config(values, config)
        except ValueError as e:
            return SetParametersResult(successful=False, reason=str(e))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params: List[rclpy.Parameter]) -> None:
        """Apply accepted changes; the worker picks the new config up at its next frame."""
        self._params.update({p.name: p.value for p in params if p.name in SPECS})
        self._prior_timeout_ns = int(self._params['prior_timeout_s'] * 1e9)
        runtime = [p for p in params if p.name in SPECS and SPECS[p.name].when == 'runtime']
        localizer = self._localizer
        if runtime and hasattr(localizer, 'config'):
            localizer.config = localizer_config(self._params, localizer.config)
        if not self._internal_set:
            self.get_logger().info('parameters changed: ' + ', '.join(
                f'{p.name}={p.value}' for p in params))

    # --- services ------------------------------------------------------------------------------
    def _load(self, path: str, config: LocalizerConfig) -> Any:
        try:
            return self._factory(path, config)
        except StartupError:
            raise
        except (OSError, ValueError) as e:
            raise StartupError(f"cannot load map '{path}': {e}") from e

    def _on_relocalize(self, request: Trigger.Request,
                       response: Trigger.Response) -> Trigger.Response:
        """Forget the prior and the tracking state: the next frame runs the sparse stage."""
        self._prior, self._initial = None, None
        self._relocalize.set()
        response.success = True
        response.message = 'tracking state cleared; the next frame runs the sparse stage'
        self.get_logger().info('relocalize requested')
        return response

    def _on_load_map(self, request: LoadMap.Request,
                     response: LoadMap.Response) -> LoadMap.Response:
        """Load and validate a map off the worker, then swap it in between two frames."""
        path = str(request.path).strip()
        old = self._params['map']
        t0 = time.monotonic()
        try:
            if not path:
                raise StartupError('the request names no map file (path is empty)')
            config = getattr(self._localizer, 'config', None) or self._settings.config
            new = self._load(path, config)
        except Exception as e:  # noqa: B902 - a bad request must not stop the node
            reason = str(e) if isinstance(e, StartupError) else f'{type(e).__name__}: {e}'
            response.success = False
            response.message = f"{reason}; keeping map '{old}'"
            self.get_logger().warning(f'load_map failed: {response.message}')
            return response
        with self._localizer_lock:
            if not self._configured:      # cleaned up while the map was loading
                response.success = False
                response.message = 'the node was cleaned up while the map loaded'
                return response
            self._localizer = new
            self._map_record = _map_camera_record(new)
            self._relocalize.set()
        if self._worker is not None:          # active: show the new map in RViz
            self._publish_map_cloud()
        self._camera_msg_key = None           # check the camera against the new map
        self._internal_set = True
        try:
            self.set_parameters([rclpy.Parameter('map', value=path)])
        finally:
            self._internal_set = False
        response.success = True
        response.message = (f"loaded map '{path}' in {time.monotonic() - t0:.2f} s (was "
                            f"'{old}'); tracking reset")
        self.get_logger().info(response.message)
        return response

    # --- inputs (executor threads) -------------------------------------------------------------
    def _on_camera_info(self, msg: CameraInfo) -> None:
        try:
            camera = camera_from_info(msg)
        except ValueError as e:
            if not self._camera_error:
                self.get_logger().warning(f'CameraInfo rejected: {e}')
            self._camera, self._camera_error = None, str(e)
            return
        self._camera, self._camera_error = camera, ''
        key = (camera.size, camera.K.tobytes())
        if key != self._camera_msg_key:
            self._camera_msg_key = key
            self._mismatch = camera_mismatch(camera, self._map_record,
                                             float(self._settings['camera_mismatch_tolerance']))
            if self._mismatch and self._mismatch not in self._mismatch_logged:
                self._mismatch_logged.add(self._mismatch)
                self.get_logger().warning(self._mismatch)
                self._publish_diagnostics()

    def _on_prior(self, msg: PoseWithCovarianceStamped) -> None:
        frame = strip_frame(msg.header.frame_id)
        of_base = self._settings['prior_frame'] == 'base'
        try:
            if frame and frame != self._settings['map_frame']:
                raise ValueError(f"frame_id '{frame}' is not the map frame "
                                 f"'{self._settings['map_frame']}'")
            T_map = invert_pose(pose_from_msg(msg))
        except ValueError as e:
            self._prior = None
            self.get_logger().warning(f'prior pose rejected: {e}')
            self._publish_error(msg.header, LocalizationStatus.BAD_INPUT,
                                f'prior pose rejected: {e}')
            return
        self._prior = _Prior(stamp_to_ns(msg.header.stamp), T_map, of_base)

    def _on_initialpose(self, msg: PoseWithCovarianceStamped) -> None:
        """Take RViz's "2D Pose Estimate" (the robot in map_frame) as AMCL does."""
        s = self._settings
        frame = strip_frame(msg.header.frame_id)
        if not s['base_frame']:
            why = ('base_frame is not set (an initial pose is the pose of the robot base; '
                   'set base_frame and the camera mount)')
        elif frame != s['map_frame']:
            why = (f"its frame_id '{frame}' is not map_frame '{s['map_frame']}' (only poses "
                   'in the map frame are accepted, as AMCL does)')
        elif self._params['prior_mode'] == 'never':
            why = "prior_mode is 'never'"
        else:
            why = ''
        try:
            if why:
                raise ValueError(why)
            variances = pose_variances(msg.pose.covariance)
            T_map_base = fill_unknown(invert_pose(pose_from_msg(msg)), variances,
                                      self._last_published)
        except ValueError as e:
            self.get_logger().warning(f'initial pose ignored: {e}')
            return
        self._initial = _Prior(stamp_to_ns(msg.header.stamp), T_map_base, True,
                               gate_widening(variances), initial=True)
        x, y, _ = T_map_base[:3, 3]
        self.get_logger().info(
            f'initial pose x={x:.2f} y={y:.2f} in {frame}: the next frame starts from it and '
            'tracking restarts; prior gate +{:.2f} m / +{:.1f} deg'.format(*self._initial.widen))

    def _on_odometry(self, msg: Odometry) -> None:
        s = self._settings
        try:
            stamp, T = odometry_sample(msg, s['odom_frame'], s['base_frame'])
        except ValueError as e:
            self._report_bad_odometry(msg.header, str(e))
            return
        self._odom_msgs.add(s['odom_frame'], s['base_frame'], stamp, T)

    def _on_tf(self, msg: TFMessage) -> None:
        self._add_transforms(msg, static=False)

    def _on_tf_static(self, msg: TFMessage) -> None:
        self._add_transforms(msg, static=True)

    def _add_transforms(self, msg: TFMessage, static: bool) -> None:
        """Buffer every edge of a TF message; a rejected one is reported (throttled)."""
        for (parent, child, stamp, T, error), t in zip(transform_edges(msg), msg.transforms):
            try:
                if T is None:
                    raise ValueError(error)
                self._tf.add(parent, child, stamp, T, static=static)
            except ValueError as e:
                topic = '/tf_static' if static else '/tf'
                self._report_bad_odometry(t.header, f'transform on {topic} rejected: {e}')

    def _report_bad_odometry(self, header: Header, reason: str) -> None:
        now = time.monotonic()
        if now - self._bad_reported.get(reason, -1e9) < BAD_ODOM_REPORT_S:
            return
        self._bad_reported[reason] = now
        self.get_logger().warning(reason, throttle_duration_sec=5.0)
        self._publish_error(header, LocalizationStatus.BAD_INPUT, reason)

    def _on_image(self, msg: Image) -> None:
        self._accept_frame(msg.header, lambda: image_to_rgb(msg))

    def _on_compressed(self, msg: CompressedImage) -> None:
        self._accept_frame(msg.header, lambda: compressed_to_rgb(msg))

    def _accept_frame(self, in_header: Header, decode: Callable[[], np.ndarray]) -> None:
        with self._stats_lock:
            self._stats['received'] += 1
        header = Header(stamp=in_header.stamp, frame_id=in_header.frame_id)
        camera = self._camera
        if camera is None:
            if self._camera_error:
                self._reject(header, LocalizationStatus.BAD_INPUT,
                             f'CameraInfo rejected: {self._camera_error}')
            else:
                topic = self.resolve_topic_name(self._settings['camera_info_topic'])
                self._reject(header, LocalizationStatus.NO_CAMERA_INFO,
                             f"no CameraInfo received yet on '{topic}'")
            return
        note = self._mismatch
        stamp_ns = stamp_to_ns(header.stamp)
        T_base_cam, why = self._camera_mount(header.frame_id, stamp_ns)
        if why:
            self._reject(header, LocalizationStatus.WAITING_FOR_TRANSFORM, _join(why, note))
            return
        try:
            image = decode()
        except ValueError as e:
            self._reject(header, LocalizationStatus.BAD_INPUT, _join(str(e), note))
            return
        if (image.shape[1], image.shape[0]) != camera.size:
            self._reject(header, LocalizationStatus.BAD_INPUT, _join(
                f'image is {image.shape[1]}x{image.shape[0]} but CameraInfo says '
                f'{camera.width}x{camera.height}', note))
            return
        prior = self._prior_for(stamp_ns)
        prior_T_cw = None
        if prior is not None:
            T_map_cam = prior.T_map @ T_base_cam if prior.of_base else prior.T_map
            prior_T_cw = invert_pose(T_map_cam)
        self._slot.put(_Job(header, image, camera, prior_T_cw, note, T_base_cam,
                            prior.widen if prior is not None else None,
                            prior is not None and prior.initial))

    def _camera_mount(self, image_frame: str, stamp_ns: int) -> Tuple[Optional[np.ndarray], str]:
        """``(T_base_cam, '')`` of an image, or ``(None, why)`` while TF does not have it."""
        s = self._settings
        if s.mount != 'tf':
            return s.T_base_cam, ''
        base, frame = s['base_frame'], strip_frame(image_frame)
        if not frame:
            return None, ('the image has no frame_id, so the camera mount '
                          f'{base} -> camera cannot be looked up on TF')
        try:
            T = self._tf.lookup(base, frame, stamp_ns, int(s['odom_tolerance_s'] * 1e9))
            chain = self._tf.chain(base, frame)
        except TransformError as e:
            return None, f'waiting for the camera mount {base} -> {frame} on TF: {e}'
        found = ' -> '.join(chain)
        if self._mounts_logged.get(frame) != found:
            self._mounts_logged[frame] = found
            t = T[:3, 3]
            self.get_logger().info(f'camera mount from TF: {found} ({len(chain) - 1} hops), '
                                   f'optical centre at [{t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}] '
                                   f'in {base}')
        return T, ''

    def _prior_for(self, stamp_ns: int) -> Optional[_Prior]:
        """Pick a frame's prior: a pending initial pose (taken once), else a recent prior."""
        if self._params['prior_mode'] == 'never':
            return None
        initial, self._initial = self._initial, None
        if initial is not None:
            return initial
        prior = self._prior
        if prior is None or abs(stamp_ns - prior.stamp_ns) > self._prior_timeout_ns:
            return None
        return prior

    def _reject(self, header: Header, status: int, reason: str) -> None:
        with self._stats_lock:
            self._stats['bad_input'] += 1
        self.get_logger().warning(f'frame rejected: {reason}', throttle_duration_sec=5.0)
        self._publish_error(header, status, reason)

    def _publish_error(self, header: Header, status: int, reason: str) -> None:
        pub = self._entities.get('status_pub')
        if pub is not None:
            pub.publish(error_status(header, status, reason, self._latency(header),
                                     self._slot.dropped))

    def _latency(self, header: Header) -> float:
        return (self.get_clock().now().nanoseconds - stamp_to_ns(header.stamp)) * 1e-9

    # --- worker thread -------------------------------------------------------------------------
    def _run_localizer(self, job: _Job) -> Any:
        """
        Localize one frame: the worker's only call into the localizer.

        Called with the map lock held, so a map swap happens between two frames. With
        ``tracking`` on (and a real :class:`Localizer`), a :class:`Tracker` over the current
        map seeds the frame from the last good pose and relocalizes when tracking is lost; a
        new map starts a new track. A pending relocalize request forgets the track and drops
        the prior, so this frame runs the sparse stage; an initial pose restarts the track
        from itself, with the prior gate widened by its covariance for this frame.

        :return: the ``LocalizationResult`` (``mode`` and ``fallback_reason`` say how).
        """
        prior = job.prior_T_cw
        relocalize = self._relocalize.is_set()
        if relocalize:
            self._relocalize.clear()
            prior = None
        localizer = self._localizer
        base_config = getattr(localizer, 'config', None)
        widened = None
        if job.widen is not None and prior is not None and base_config is not None:
            widened = with_overrides(base_config, {
                'prior.max_translation_m': base_config.prior.max_translation_m + job.widen[0],
                'prior.max_rotation_deg': base_config.prior.max_rotation_deg + job.widen[1]})
            localizer.config = widened
        try:
            return self._localize(localizer, job, prior, relocalize)
        finally:
            if widened is not None and localizer.config is widened:   # not changed meanwhile
                localizer.config = base_config

    def _localize(self, localizer: Any, job: _Job, prior: Optional[np.ndarray],
                  relocalize: bool) -> Any:
        if not (self._params['tracking'] and isinstance(localizer, Localizer)):
            self._tracker = None
            return localizer.localize(job.image, job.camera, prior_T_cw=prior)
        if self._tracker is None or self._tracker.localizer is not localizer:
            self._tracker = Tracker(localizer)
        elif relocalize or job.restart:
            self._tracker.reset()
        self._tracker.conf = localizer.config.tracking       # tracking_max_gap_s at runtime
        result = self._tracker.step(job.image, job.camera, stamp_to_ns(job.header.stamp) * 1e-9,
                                    prior_T_cw=prior)
        if relocalize:
            result.fallback_reason = 'relocalization requested (~/relocalize)'
        elif job.restart:
            result.fallback_reason = 'initial pose (initialpose)'
        return result

    def _work(self) -> None:
        while not self._stop.is_set():
            job = self._slot.get(timeout=0.1)
            if job is None:
                continue
            try:
                with self._localizer_lock:
                    if self._localizer is None:
                        continue
                    result = self._run_localizer(job)
            except ValueError as e:  # the core rejects an input it cannot use
                self._finish(job, None, LocalizationStatus.BAD_INPUT, str(e))
                continue
            except Exception as e:  # noqa: B902 - one bad frame must not stop the node
                self.get_logger().error(f'localizer raised on a frame: {type(e).__name__}: {e}')
                self._finish(job, None, LocalizationStatus.LOST,
                             f'localizer error: {type(e).__name__}: {e}')
                continue
            self._finish(job, result)

    def _output_pose(self, result: Any, T_base_cam: Optional[np.ndarray]
                     ) -> Tuple[np.ndarray, np.ndarray]:
        """Pose (frame -> map) and covariance to publish: the camera's or the base's."""
        T_map_cam = invert_pose(np.asarray(result.T_cw, dtype=np.float64))
        cov = np.asarray(result.covariance, dtype=np.float64)
        if T_base_cam is None:
            return T_map_cam, cov
        T_map_base = base_pose(T_map_cam, T_base_cam)
        return T_map_base, attached_frame_covariance(cov, camera_center(result.T_cw),
                                                     T_map_base[:3, 3])

    def _finish(self, job: _Job, result: Optional[Any],
                error_code: int = LocalizationStatus.LOST, error: str = '') -> None:
        if self._stop.is_set() or not self.context.ok() or self._settings is None:
            return
        header, s = job.header, self._settings
        ok = result is not None and result.success
        notes = [job.note]
        pose_header = Header(stamp=header.stamp, frame_id=s['map_frame'])
        if ok:
            try:
                T_out, cov = self._output_pose(result, job.T_base_cam)
                pose_msg = pose_to_msg(invert_pose(T_out), cov, pose_header)
            except ValueError as e:     # never publish a covariance an EKF cannot use
                ok, error_code, error = False, LocalizationStatus.LOST, f'pose withheld: {e}'
                result = None
            else:
                self._entities['pose_pub'].publish(pose_msg)
                self._publish_path(pose_header, T_out)
                self._publish_debug(job, result)
                if s['publish_tf']:
                    notes.append(self._update_map_to_odom(stamp_to_ns(header.stamp), T_out))
        latency = self._latency(header)
        if result is None:
            status = error_status(header, error_code, error, latency, self._slot.dropped)
        else:
            status = result_to_status(result, header, latency, self._slot.dropped)
        status.reason = _join(status.reason, *notes)
        self._entities['status_pub'].publish(status)
        with self._stats_lock:
            self._stats['processed'] += 1
            self._stats['failed'] += int(not ok)
            self._last_latency = latency
            self._last_total = float(status.time_total)
            self._last_ok = ok

    def _publish_path(self, header: Header, T_map_frame: np.ndarray) -> None:
        """Append an accepted pose to ``~/path`` (the last :data:`PATH_MAX_POSES`)."""
        self._last_published = T_map_frame
        pose = PoseStamped(header=header)
        pose.pose = pose_to_msg(invert_pose(T_map_frame), None, header).pose.pose
        path = self._path
        path.header = header
        path.poses.append(pose)
        del path.poses[:-PATH_MAX_POSES]
        self._entities['path_pub'].publish(path)

    def _publish_debug(self, job: _Job, result: Any) -> None:
        """``~/debug_image`` of an accepted frame, while subscribed, at most ``debug_rate``."""
        pub, rate = self._entities['debug_pub'], float(self._params['debug_rate'])
        now = time.monotonic()
        if (rate <= 0 or now - self._debug_last < 1.0 / rate or pub.get_subscription_count() == 0
                or getattr(result, 'inliers_uv', None) is None):
            return
        self._debug_last = now
        image = draw_inliers(job.image, job.camera, np.asarray(result.T_cw), result.inliers_uv,
                             result.inliers_xyz, result.working_camera)
        pub.publish(rgb_to_image(image, job.header))
        self.debug_images += 1

    def _publish_map_cloud(self) -> None:
        """Publish ``~/map_cloud``: the map's Gaussian centres, intensity = opacity."""
        limit = int(self._settings['map_cloud_points'])
        field = getattr(getattr(self._localizer, 'map', None), 'field', None)
        if limit <= 0 or field is None:
            return
        xyz = field.means.detach().cpu().numpy()
        opacity = torch.sigmoid(field.opacity_logits.detach()).cpu().numpy()
        if len(xyz) > limit:
            rng = np.random.default_rng(MAP_CLOUD_SEED)
            keep = np.sort(rng.choice(len(xyz), limit, replace=False))
            xyz, opacity = xyz[keep], opacity[keep]
        header = Header(stamp=self.get_clock().now().to_msg(),
                        frame_id=self._settings['map_frame'])
        self._entities['cloud_pub'].publish(point_cloud(xyz, opacity, header))
        self.get_logger().info(f'~/map_cloud: {len(xyz)} of {len(field.means)} Gaussian '
                               'centres')

    def stop_worker(self, timeout: float = 30.0) -> None:
        """Stop the worker thread and wait for it (finishing the frame in progress)."""
        self._stop.set()
        self._slot.close()
        if self._worker is not None and self._worker is not threading.current_thread():
            self._worker.join(timeout)
        self._worker = None

    # --- map -> odom ---------------------------------------------------------------------------
    def _odom_base_at(self, stamp_ns: int) -> Tuple[Optional[np.ndarray], str, str]:
        """``(T_odom_base, source, reason)`` at a stamp: a /tf chain, else odometry."""
        s = self._settings
        tol = int(s['odom_tolerance_s'] * 1e9)
        reasons = []
        for source, buf in (('tf', self._tf), ('odometry', self._odom_msgs)):
            frames = buf.frames()
            if s['odom_frame'] not in frames or s['base_frame'] not in frames:
                continue
            try:
                return buf.lookup(s['odom_frame'], s['base_frame'], stamp_ns, tol), source, ''
            except TransformError as e:
                reasons.append(f'{source}: {e}')
        return None, 'none', '; '.join(reasons) or (
            f"no {s['odom_frame']} -> {s['base_frame']} received on /tf or "
            f"'{s['odom_topic']}'")

    def _update_map_to_odom(self, stamp_ns: int, T_map_base: np.ndarray) -> str:
        """Compute and publish map -> odom for one pose; the reason when it cannot."""
        T_odom_base, source, why = self._odom_base_at(stamp_ns)
        if T_odom_base is None:
            note = f'no map -> odom update ({why})'
            with self._tf_lock:
                self._map_odom_note = note
            return note
        with self._tf_lock:
            self._map_odom = map_to_odom(T_map_base, T_odom_base)
            self._map_odom_note, self._odom_source = '', source
        self._publish_tf()
        return ''

    def _publish_tf(self) -> None:
        pub = self._entities.get('tf_pub')
        with self._tf_lock:
            T = self._map_odom
        if pub is None or T is None:
            return
        s = self._settings
        stamp = self.get_clock().now() + Duration(seconds=float(s['transform_tolerance']))
        header = Header(stamp=stamp.to_msg(), frame_id=s['map_frame'])
        pub.publish(TFMessage(transforms=[transform_stamped(T, header, s['odom_frame'])]))

    # --- diagnostics ---------------------------------------------------------------------------
    def stats(self) -> Dict[str, Any]:
        """Counters since start: frames received, processed, failed, rejected, dropped."""
        with self._stats_lock:
            out = dict(self._stats)
            out.update(dropped=self._slot.dropped, last_latency_s=self._last_latency,
                       last_total_s=self._last_total)
            return out

    def _publish_diagnostics(self) -> None:
        if not self._configured:
            if self._configure_error:
                level, message = DiagnosticStatus.ERROR, \
                    f'unconfigured: configure failed: {self._configure_error}'
            else:
                level, message = DiagnosticStatus.WARN, 'unconfigured'
        elif self._worker is None:
            level, message = DiagnosticStatus.WARN, 'inactive'
        elif self._last_ok is None:
            level, message = DiagnosticStatus.WARN, 'no frame localized yet'
        elif self._last_ok:
            level, message = DiagnosticStatus.OK, 'localized'
        else:
            level, message = DiagnosticStatus.WARN, 'last frame not localized'
        values: Dict[str, Any] = dict(self.stats())
        if self._configure_error:
            values['configure_error'] = self._configure_error
        if self._mismatch:
            level = max(level, DiagnosticStatus.WARN)
            message += '; ' + self._mismatch
            values['camera_mismatch'] = self._mismatch
        if self._configured and self._map_record is None:
            values['camera_check'] = 'the map records no training cameras'
        if self._settings is not None and self._settings['base_frame']:
            values['camera_mount'] = self._settings.mount
        if self._settings is not None and self._settings['publish_tf']:
            with self._tf_lock:
                values['map_to_odom'] = 'published' if self._map_odom is not None else 'none'
                values['odom_source'] = self._odom_source
                if self._map_odom_note:
                    values['map_to_odom_note'] = self._map_odom_note
        status = DiagnosticStatus(
            level=level, name=f'{self.get_name()}: localization', message=message,
            hardware_id=str(self._params['map']),
            values=[KeyValue(key=k, value=f'{v:.4f}' if isinstance(v, float) else str(v))
                    for k, v in values.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(array)


def _join(*parts: str) -> str:
    return '; '.join(p for p in parts if p)


def parameter_help(width: int = 99) -> str:
    """
    Every node parameter with its default, when it may change and its description.

    :param width: line width of the wrapped descriptions.
    :return: the text of ``localizer --help`` after the options.
    """
    lines = ['parameters (name (type) = default [when]: description):']
    for spec in PARAMETERS:
        head = f'  {spec.name} ({type(spec.default).__name__}) = {spec.default!r} [{spec.when}]'
        if spec.choices:
            head += ' one of: ' + ', '.join(spec.choices)
        lines.append(head)
        lines += textwrap.wrap(spec.description, width, initial_indent=' ' * 6,
                               subsequent_indent=' ' * 6)
    return '\n'.join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """
    Run the ``localizer`` node until SIGINT or SIGTERM.

    :param argv: command-line arguments after the program name (default ``sys.argv[1:]``),
        ROS arguments (``--ros-args -p map:=... --params-file ...``) included.
    :return: exit status: 0 after a clean shutdown, 1 when the node cannot start (with
        ``autostart``: configure failed).
    """
    args = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog=NODE_NAME, formatter_class=argparse.RawDescriptionHelpFormatter,
        description='LiteLoc visual localization node (managed). Parameters are ROS '
        'parameters: --ros-args -p name:=value, or --params-file config/localizer.yaml.',
        epilog=parameter_help())
    parser.parse_args(remove_ros_args([NODE_NAME] + args)[1:])
    # rclpy's handlers turn both SIGINT and SIGTERM into a context shutdown, so spin() ends
    # with ExternalShutdownException and the finally block below still runs.
    rclpy.init(args=[NODE_NAME] + args, signal_handler_options=SignalHandlerOptions.ALL)
    node = None
    # several threads: ~/load_map blocks one of them while a map loads
    executor = MultiThreadedExecutor(num_threads=3)
    try:
        node = LocalizerNode()
        executor.add_node(node)
        executor.spin()
    except (StartupError, ParameterException) as e:
        rclpy.logging.get_logger(NODE_NAME).error(str(e))
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except _rclpy.RCLError:
        # a signal can shut the context down while the multi-threaded executor builds its
        # wait set; that is the same clean shutdown, anything else is a real error
        if rclpy.ok():
            raise
    finally:
        executor.shutdown()
        if node is not None:
            node.stop_worker()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
