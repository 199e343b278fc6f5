# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The ``localizer`` node: a managed (lifecycle) node, camera images in, poses in the map out.

Lifecycle (``rclpy.lifecycle``): ``configure`` validates the parameters, loads and validates
the map and creates the (lifecycle) publishers and the services; ``activate`` creates the
subscriptions once the worker has warmed the localizer up on its own thread; ``deactivate``
destroys the subscriptions and stops localizing; ``cleanup`` frees the map. A configure that
fails (missing or invalid map, an invalid parameter) returns FAILURE with the reason logged
and on ``/diagnostics``; the node stays unconfigured and its configure-time parameters
(``map`` among them) stay writable, so another configure can try again. With ``autostart``
(default) the constructor configures and activates, raising :class:`StartupError` when that
fails (``main`` exits with status 1).

Topics (names are parameters, :data:`~liteloc_ros.ros.params.PARAMETERS`, relative to the
node's namespace; ``/tf``, ``/tf_static`` and ``/diagnostics`` are absolute): images
(``sensor_msgs/Image``, or ``sensor_msgs/CompressedImage`` on ``<image_topic>/compressed``
with ``image_transport: compressed``) and ``CameraInfo`` in (sensor-data QoS unless
``image_qos`` is ``reliable``), an optional prior pose in (of the camera, or of the base with
``prior_frame: base``), an optional ``sensor_msgs/Imu`` on ``imu_topic`` (without a prior or
a track, its gravity tells the roll the image is turned upright by), ``initialpose`` in
(RViz's robot pose in ``map_frame``, as AMCL takes it: seeds the next frame, widens its prior
gate by its covariance, restarts tracking);
``PoseWithCovarianceStamped`` out (RELIABLE + TRANSIENT_LOCAL, depth 1): the camera's optical
frame in ``map_frame``, or with ``base_frame`` set the base's pose with the covariance carried
over to it; the camera mount is ``base_from_camera`` or, with ``camera_mount`` resolving to
``tf``, the chain ``base_frame -> image frame_id`` from ``/tf_static`` (transient local) and
``/tf`` at the image stamp (frames wait with ``WAITING_FOR_TRANSFORM`` until it arrives);
``liteloc_msgs/LocalizationStatus`` for every frame that is processed or rejected, with where
the frame's time went (thread and process CPU, waits, preemptions, page faults, collections,
the slowest stage, and ``stall: ...`` when a stage took over three times its running median);
``~/map_cloud`` (the map's Gaussian centres, transient local, at activation and after
``~/load_map``), ``~/path`` (accepted poses, sent only while subscribed), ``~/debug_image``
(inlier matches, only while subscribed, at most ``debug_rate``); ``/diagnostics``. With
``publish_tf``, ``map_frame -> odom_frame`` on ``/tf``: from ``odom -> base`` at the image
stamp, the ``odom_frame -> ... -> base_frame`` chain on ``/tf`` / ``/tf_static`` when there is
one, else ``nav_msgs/Odometry`` on ``odom_topic``; the latest one is republished at
``tf_rate``, stamped now + ``transform_tolerance``. While the node lives, the package's Python
logging goes to its logger (:class:`~liteloc_ros.ros.logs.LogRoute`), so to ``/rosout``.

Tracking: with ``tracking``, each frame starts from the last good pose moved by the base's
odometry between the two image stamps (``base_frame`` set and ``odom -> base`` on ``/tf`` or
``odom_topic``), else by the constant-velocity model; a dropped frame costs nothing, the
track is lost only when the evidence fails (inliers, the jump from the prediction).

Services (node-relative): ``~/relocalize`` (``std_srvs/Trigger``: forget the tracking state and
the prior, the next frame runs the sparse stage) and ``~/load_map``
(``liteloc_msgs/LoadMap``: load and validate another map, then swap it in between two
frames; the old map stays on any failure). The load runs in the service callback, in a
callback group of its own: on :func:`main`'s single thread it holds the other callbacks for
as long as it takes (30 ms for a 12.6 MB map here; the worker keeps localizing meanwhile),
on a host's executor of several threads it runs beside them (rclpy 7.1's multi-threaded
executor can raise ``InvalidHandle`` in its spinning thread when a lifecycle transition
destroys entities while it builds a wait set; such a host spins on when it does).

Threads: the executor's callbacks only buffer inputs and hand frames to one worker thread
through a latest-only slot of length 1 (a frame that arrives while another waits replaces it
and is counted as dropped; frames are decoded by the worker, so a dropped frame costs no
decode). :func:`main` spins a single-threaded executor. Malformed input (images, compressed
payloads, priors, odometry) is answered with a ``BAD_INPUT`` / ``NO_CAMERA_INFO`` status and
the node keeps serving. When the CameraInfo's field of view or aspect ratio differs from the
map's training cameras by more than ``camera_mismatch_tolerance``, the node says so once in
the log, in ``/diagnostics``, and in the status reason of every frame it affects.
"""

import argparse
from pathlib import Path
import sys
import textwrap
import threading
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseWithCovarianceStamped
from liteloc_msgs.msg import LocalizationStatus
from liteloc_msgs.srv import LoadMap
from nav_msgs.msg import Odometry
import numpy as np
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import (DurabilityPolicy, qos_profile_sensor_data, QoSProfile,
                       ReliabilityPolicy)
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, Imu
from std_msgs.msg import Header
from std_srvs.srv import Trigger
from tf2_msgs.msg import TFMessage

from .convert import (camera_from_info, compressed_to_rgb, error_status, fill_profile,
                      image_to_rgb, result_to_status, stamp_to_ns)
from .frames import Frames
from .gravity import Gravity
from .logs import LogRoute
from .outputs import diagnostic_array, Outputs
from .params import (check_choices, CONFIG_PARAMETERS, localizer_config, PARAMETERS, Settings,
                     settings_from, SPECS, StartupError)
from .priors import Priors
from .transforms import base_pose, strip_frame
from .worker import apply_thread_budget, FrameWorker, Job, LatestSlot
from ..camera import Camera, camera_mismatch
from ..geometry import camera_center, invert_pose
from ..localization.config import LocalizerConfig
from ..localization.covariance import attached_frame_covariance
from ..localization.localizer import Localizer
from ..localization.profiling import FrameUse, gc_totals

__all__ = ['CONFIG_PARAMETERS', 'LatestSlot', 'load_localizer', 'localizer_config',
           'LocalizerNode', 'main', 'PARAMETERS', 'StartupError']

NODE_NAME = 'localizer'
#: Activation waits at most this long for the worker's warm-up (numba compiles for tens of
#: seconds in the first process after an install) before it subscribes.
WARM_UP_TIMEOUT_S = 300.0
#: A bad-input status about odometry or /tf is sent at most this often per distinct reason.
BAD_SIDE_INPUT_REPORT_S = 1.0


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


def _join(*parts: str) -> str:
    return '; '.join(p for p in parts if p)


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
        self._map_record: Optional[Dict[str, Any]] = None
        self._worker = FrameWorker(self._finish, self._reject_job,
                                   lambda: bool(self._params['tracking']), self._base_motion,
                                   self._log)
        self._stats_lock = threading.Lock()
        self._stats = {'received': 0, 'processed': 0, 'failed': 0, 'bad_input': 0}
        self._last: Dict[str, Any] = {'latency': float('nan'), 'total': float('nan'),
                                      'ok': None}
        self._runtime: Dict[str, Any] = {}
        self._camera: Optional[Camera] = None
        self._camera_msg_key: Optional[Tuple] = None
        self._camera_error = ''
        self._mismatch = ''
        self._mismatch_logged: set = set()
        self._priors = Priors()
        self._last_published: Optional[np.ndarray] = None   # T_map_<published frame>
        self._mounts_logged: Dict[str, str] = {}
        self._prior_timeout_ns = int(self._params['prior_timeout_s'] * 1e9)
        self._frames: Optional[Frames] = None
        self._gravity: Optional[Gravity] = None
        self._out: Optional[Outputs] = None
        # ~/load_map: its own group, so an executor of several threads (a host's) runs it
        # beside the inputs; on main()'s single thread a load holds the callbacks that long
        self._load_group = MutuallyExclusiveCallbackGroup()
        self._bad_reported: Dict[str, float] = {}
        self._entities: Dict[str, Any] = {}
        self._subscriptions_made: List[Any] = []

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
            self._runtime['threads'] = apply_thread_budget(int(settings['num_threads']))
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
        self._settings = settings
        self._worker.swap(localizer)
        self._map_record = _map_camera_record(localizer)
        self._prior_timeout_ns = int(settings['prior_timeout_s'] * 1e9)
        self._frames = Frames(settings)
        self._gravity = Gravity(self._frames, settings['imu_tolerance_s'],
                                settings['base_frame']) if settings['imu_topic'] else None
        self._out = Outputs(self, settings)
        self._entities['relocalize_srv'] = self.create_service(Trigger, '~/relocalize',
                                                               self._on_relocalize)
        self._entities['load_map_srv'] = self.create_service(
            LoadMap, '~/load_map', self._on_load_map, callback_group=self._load_group)
        self._configured = True
        what = f"map '{settings['map']}'" if self._injected is None else 'the given localizer'
        self.get_logger().info(f'configured with {what} in {time.monotonic() - t0:.2f} s '
                               f"({self._runtime['threads']} compute threads)")
        if self._map_record is None:
            self.get_logger().info('the map records no training cameras: CameraInfo is not '
                                   'checked against them')
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """
        Start the worker and wait for its warm-up, then create the subscriptions.

        Subscribing only once warm, the node is ready when a publisher sees it: no first
        frame waits for the compiled kernels or the thread pools.
        """
        self._worker.start(self._camera or _record_camera(self._map_record))
        if not self._worker.wait_ready(WARM_UP_TIMEOUT_S):
            self.get_logger().warning(f'the warm-up took more than {WARM_UP_TIMEOUT_S:.0f} s; '
                                      'subscribing anyway')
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
        if s['imu_topic']:
            subs.append(self.create_subscription(Imu, s['imu_topic'], self._on_imu,
                                                 qos_profile_sensor_data))
        if s['publish_tf'] or s.mount == 'tf' or s['imu_topic']:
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
        if self._out is not None:
            self._out.destroy()
            self._out = None
        for key in ('relocalize_srv', 'load_map_srv'):
            srv = self._entities.pop(key, None)
            if srv is not None:
                self.destroy_service(srv)
        self._worker.swap(None)
        self._settings, self._map_record, self._configured = None, None, False
        self._camera, self._camera_msg_key, self._mismatch = None, None, ''
        self._last_published, self._frames = None, None
        self._priors.clear()
        self._mounts_logged.clear()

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

    @property
    def localizer(self) -> Optional[Any]:
        """Return the localizer in use (None while unconfigured)."""
        return self._worker.localizer

    @property
    def debug_images(self) -> int:
        """Return the number of ``~/debug_image`` messages sent since configure."""
        return 0 if self._out is None else self._out.debug_images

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
        config = getattr(self._worker.localizer, 'config', None)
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
        localizer = self._worker.localizer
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
        self._priors.clear()
        self._worker.relocalize()
        response.success = True
        response.message = 'tracking state cleared; the next frame runs the sparse stage'
        self.get_logger().info('relocalize requested')
        return response

    def _on_load_map(self, request: LoadMap.Request,
                     response: LoadMap.Response) -> LoadMap.Response:
        """Load and validate a map on the loader's thread, then swap it in between two frames."""
        path = str(request.path).strip()
        old = self._params['map']
        t0 = time.monotonic()
        try:
            if not path:
                raise StartupError('the request names no map file (path is empty)')
            config = getattr(self._worker.localizer, 'config', None) or self._settings.config
            new = self._load(path, config)
        except Exception as e:  # noqa: B902 - a bad request must not stop the node
            reason = str(e) if isinstance(e, StartupError) else f'{type(e).__name__}: {e}'
            response.success = False
            response.message = f"{reason}; keeping map '{old}'"
            self.get_logger().warning(f'load_map failed: {response.message}')
            return response
        if not self._configured:      # cleaned up while the map was loading
            response.success = False
            response.message = 'the node was cleaned up while the map loaded'
            return response
        self._worker.swap(new, relocalize=True)
        self._map_record = _map_camera_record(new)
        if self._worker.running:              # active: show the new map in RViz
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

    # --- inputs (executor callbacks: buffer and hand over, never wait) -------------------------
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
        try:
            self._priors.set_prior(msg, self._settings)
        except ValueError as e:
            self.get_logger().warning(f'prior pose rejected: {e}')
            self._publish_error(msg.header, LocalizationStatus.BAD_INPUT,
                                f'prior pose rejected: {e}')

    def _on_initialpose(self, msg: PoseWithCovarianceStamped) -> None:
        """Take RViz's "2D Pose Estimate" (the robot in map_frame) as AMCL does."""
        try:
            initial = self._priors.set_initial(msg, self._settings, self._params['prior_mode'],
                                               self._last_published)
        except ValueError as e:
            self.get_logger().warning(f'initial pose ignored: {e}')
            return
        x, y, _ = initial.T_map[:3, 3]
        self.get_logger().info(
            f"initial pose x={x:.2f} y={y:.2f} in {self._settings['map_frame']}: the next frame "
            'starts from it and tracking restarts; prior gate +{:.2f} m / +{:.1f} deg'.format(
                *initial.widen))

    def _on_odometry(self, msg: Odometry) -> None:
        try:
            self._frames.add_odometry(msg)
        except ValueError as e:
            self._report_bad_side_input(msg.header, str(e))

    def _on_imu(self, msg: Imu) -> None:
        try:
            self._gravity.add(msg)
        except ValueError as e:
            self._report_bad_side_input(msg.header, f'Imu rejected: {e}')

    def _on_tf(self, msg: TFMessage) -> None:
        for header, reason in self._frames.add_transforms(msg, static=False):
            self._report_bad_side_input(header, reason)

    def _on_tf_static(self, msg: TFMessage) -> None:
        for header, reason in self._frames.add_transforms(msg, static=True):
            self._report_bad_side_input(header, reason)

    def _report_bad_side_input(self, header: Header, reason: str) -> None:
        now = time.monotonic()
        if now - self._bad_reported.get(reason, -1e9) < BAD_SIDE_INPUT_REPORT_S:
            return
        self._bad_reported[reason] = now
        self.get_logger().warning(reason, throttle_duration_sec=5.0)
        self._publish_error(header, LocalizationStatus.BAD_INPUT, reason)

    def _on_image(self, msg: Image) -> None:
        self._accept_frame(msg.header, lambda: image_to_rgb(msg))

    def _on_compressed(self, msg: CompressedImage) -> None:
        self._accept_frame(msg.header, lambda: compressed_to_rgb(msg))

    def _accept_frame(self, in_header: Header, decode: Callable[[], np.ndarray]) -> None:
        """Check what needs no pixels, then hand the frame (undecoded) to the worker."""
        received = time.monotonic()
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
        up = None
        if self._gravity is not None:
            up, why = self._gravity.up_in_camera(header.frame_id, stamp_ns, T_base_cam)
            note = _join(note, why)
        prior = self._priors.take(stamp_ns, self._params['prior_mode'], self._prior_timeout_ns)
        prior_T_cw = None
        if prior is not None:
            T_map_cam = prior.T_map @ T_base_cam if prior.of_base else prior.T_map
            prior_T_cw = invert_pose(T_map_cam)
        self._worker.slot.put(Job(header, stamp_ns, decode, camera, prior_T_cw, received, note,
                                  T_base_cam, prior.widen if prior is not None else None,
                                  prior is not None and prior.initial, up=up))

    def _camera_mount(self, image_frame: str, stamp_ns: int) -> Tuple[Optional[np.ndarray], str]:
        """``(T_base_cam, '')`` of an image, or ``(None, why)`` while TF does not have it."""
        T, why, chain = self._frames.camera_mount(image_frame, stamp_ns)
        frame = strip_frame(image_frame)
        if chain and self._mounts_logged.get(frame) != ' -> '.join(chain):
            found = self._mounts_logged[frame] = ' -> '.join(chain)
            t = T[:3, 3]
            self.get_logger().info(f'camera mount from TF: {found} ({len(chain) - 1} hops), '
                                   f'optical centre at [{t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}] '
                                   f"in {self._settings['base_frame']}")
        return T, why

    def _reject(self, header: Header, status: int, reason: str) -> None:
        with self._stats_lock:
            self._stats['bad_input'] += 1
        self.get_logger().warning(f'frame rejected: {reason}', throttle_duration_sec=5.0)
        self._publish_error(header, status, reason)

    def _publish_error(self, header: Header, status: int, reason: str) -> None:
        if self._out is not None:
            self._out.status(error_status(header, status, reason, self._latency(header),
                                          self._worker.slot.dropped))

    def _latency(self, header: Header) -> float:
        return (self.get_clock().now().nanoseconds - stamp_to_ns(header.stamp)) * 1e-9

    # --- results (worker thread) -------------------------------------------------------------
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

    def _publish_result(self, job: Job, result: Any) -> Tuple[bool, str]:
        """Publish an accepted pose and what follows from it; ``(published, note)``."""
        s = self._settings
        header = Header(stamp=job.header.stamp, frame_id=s['map_frame'])
        try:
            T_out, cov = self._output_pose(result, job.T_base_cam)
            self._out.pose(invert_pose(T_out), cov, header)
        except ValueError as e:     # never publish a covariance an EKF cannot use
            return False, f'pose withheld: {e}'
        self._last_published = T_out
        self._out.debug(job.image, job.camera, result, job.header)
        if not s['publish_tf']:
            return True, ''
        note = self._frames.update_map_to_odom(stamp_to_ns(job.header.stamp), T_out)
        if not note:
            self._publish_tf()
        return True, note

    def _finish(self, job: Job, result: Optional[Any], use: FrameUse, queue_wait: float,
                error: Optional[Tuple[str, str]]) -> None:
        """Publish one frame's pose (when accepted) and its status (the worker's callback)."""
        if self._worker.stopping or not self.context.ok() or self._out is None:
            return
        ok = result is not None and result.success
        notes = [job.note]
        if ok:
            ok, note = self._publish_result(job, result)
            if not ok:
                error, result = ('lost', note), None
            else:
                notes.append(note)
        latency = self._latency(job.header)
        if result is None:
            code = LocalizationStatus.BAD_INPUT if error[0] == 'bad_input' else \
                LocalizationStatus.LOST
            status = error_status(job.header, code, error[1], latency,
                                  self._worker.slot.dropped)
        else:
            status = result_to_status(result, job.header, latency, self._worker.slot.dropped)
        fill_profile(status, use, queue_wait, self._worker.stalls.observe(use))
        status.reason = _join(status.reason, *notes)
        self._out.status(status)
        with self._stats_lock:
            self._stats['processed'] += 1
            self._stats['failed'] += int(not ok)
            self._last.update(latency=latency, total=float(status.time_total), ok=ok)

    def _reject_job(self, job: Job, reason: str) -> None:
        """Answer a frame whose image the worker could not use (the worker's callback)."""
        self._reject(job.header, LocalizationStatus.BAD_INPUT, _join(reason, job.note))

    def _base_motion(self, from_ns: int, to_ns: int) -> Optional[np.ndarray]:
        frames = self._frames
        return None if frames is None else frames.base_motion(from_ns, to_ns)

    def _log(self, level: str, message: str) -> None:
        getattr(self.get_logger(), level)(message)

    def stop_worker(self, timeout: float = 30.0) -> None:
        """Stop the worker thread and wait for it (finishing the frame in progress)."""
        self._worker.stop(timeout)

    # --- map -> odom, the map cloud ------------------------------------------------------------
    def _publish_tf(self) -> None:
        if self._out is not None and self._frames is not None:
            self._out.map_to_odom(self._frames.map_to_odom())

    def _publish_map_cloud(self) -> None:
        if self._out is not None:
            sent = self._out.map_cloud(self._worker.localizer)
            if sent:
                self.get_logger().info(sent)

    # --- diagnostics ---------------------------------------------------------------------------
    def stats(self) -> Dict[str, Any]:
        """Counters since start: frames received, processed, failed, rejected, dropped."""
        with self._stats_lock:
            out = dict(self._stats)
            out.update(dropped=self._worker.slot.dropped, last_latency_s=self._last['latency'],
                       last_total_s=self._last['total'])
            return out

    def _diagnostic_level(self) -> Tuple[int, str]:
        if not self._configured:
            if self._configure_error:
                return DiagnosticStatus.ERROR, \
                    f'unconfigured: configure failed: {self._configure_error}'
            return DiagnosticStatus.WARN, 'unconfigured'
        if not self._worker.running:
            return DiagnosticStatus.WARN, 'inactive'
        if self._last['ok'] is None:
            return DiagnosticStatus.WARN, 'no frame localized yet'
        if self._last['ok']:
            return DiagnosticStatus.OK, 'localized'
        return DiagnosticStatus.WARN, 'last frame not localized'

    def _publish_diagnostics(self) -> None:
        level, message = self._diagnostic_level()
        values: Dict[str, Any] = dict(self.stats())
        gc_count, gc_s = gc_totals()
        stalls = self._worker.stalls
        values.update(stalls=stalls.stalls, worst_frame_s=stalls.worst_s,
                      gc_collections=gc_count, gc_s=gc_s, threads=self._runtime.get('threads', 0),
                      odometry_priors=self._worker.odometry_priors)
        if stalls.last_stall:
            values['last_stall'] = stalls.last_stall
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
        if self._settings is not None and self._settings['publish_tf'] and self._frames:
            values.update(self._frames.diagnostics())
        if self._gravity is not None:
            values.update(self._gravity.diagnostics())
        self._diag_pub.publish(diagnostic_array(
            f'{self.get_name()}: localization', level, message, str(self._params['map']),
            values, self.get_clock().now().to_msg()))


def _record_camera(record: Optional[Dict[str, Any]]) -> Optional[Camera]:
    """Return a pinhole camera of a map's camera record (first size, mean field of view)."""
    if not record or not record.get('sizes') or not record.get('fov_x_deg'):
        return None
    w, h = (int(v) for v in record['sizes'][0])
    fx = 0.5 * w / np.tan(np.radians(0.5 * float(np.mean(record['fov_x_deg']))))
    return Camera.pinhole(w, h, fx, fx, 0.5 * w, 0.5 * h)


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

    One single-threaded executor runs every callback (they only buffer and hand over);
    localization runs on the node's worker thread.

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
    except _rclpy.RCLError:
        # a signal can shut the context down while the executor builds its wait set; that
        # is the same clean shutdown, anything else is a real error
        if rclpy.ok():
            raise
    finally:
        # the worker first: nothing of the node may run (or be collected) on another thread
        # while the executor and the node are destroyed
        if node is not None:
            node.stop_worker()
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
