# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Parameters of the ``localizer`` node: one table, its validation, and the localizer config.

:data:`PARAMETERS` lists every parameter once (name, default, description, when it may
change); ``config/localizer.yaml`` mirrors it (a test keeps the two equal). Three kinds:

- ``start``: read once when the node starts (``autostart``), read-only;
- ``configure``: read by the ``configure`` transition; writable only while the node is
  unconfigured, so a failed configure can be retried with other values;
- ``runtime``: may change at any time; applied from the next frame on.

:func:`settings_from` validates the values and turns them into a :class:`Settings`, raising
:class:`StartupError` with the reason on any invalid value. Those that set the localizer's
:class:`~liteloc_ros.localization.config.LocalizerConfig` do so through
:data:`CONFIG_PARAMETERS` (a test keeps this table equal to it):

==================  ======================  =========================================
node parameter      config path             conversion
==================  ======================  =========================================
dense_iterations    dense.iters             int
condense_k          dense.condense.enabled  condense_k > 0
condense_k          dense.condense.k        condense_k if > 0, else the base value
prior_mode          prior.mode              str
device              device                  str
tracking_max_gap_s  tracking.max_gap_s      float
retrieval           retrieval.enabled       bool
per_view_matching   views.enabled           bool
roll_search         roll.hypotheses         every 45 degrees if true, else none
==================  ======================  =========================================
"""

from dataclasses import dataclass
import math
from typing import Any, Callable, Dict, Optional, Sequence, Tuple

import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

from ..geometry import make_pose, quat_to_rotmat
from ..localization.config import LocalizerConfig, PRIOR_MODES, RollConf, with_overrides

IMAGE_QOS = ('sensor_data', 'reliable')
IMAGE_TRANSPORTS = ('raw', 'compressed')
DEVICES = ('cpu', 'cuda')
CAMERA_MOUNTS = ('auto', 'tf', 'parameter')
PRIOR_FRAMES = ('camera', 'base')
WHEN = ('start', 'configure', 'runtime')
#: Largest ``|q| - 1`` accepted for the quaternion of ``base_from_camera``.
UNIT_QUATERNION_TOL = 1e-3


@dataclass(frozen=True)
class ParamSpec:
    """
    One node parameter: its name, default (which fixes its type) and descriptor contents.

    :param name: parameter name.
    :param default: default value; its type is the parameter's type.
    :param description: what it does, shown by ``ros2 param describe``.
    :param when: ``'start'`` (read-only), ``'configure'`` (writable while unconfigured) or
        ``'runtime'`` (writable at any time).
    :param value_range: inclusive ``(min, max)`` enforced by rclpy, for numbers.
    :param choices: allowed values of a string parameter (checked by the node).
    """

    name: str
    default: Any
    description: str
    when: str = 'configure'
    value_range: Optional[Tuple[float, float]] = None
    choices: Tuple[str, ...] = ()

    def descriptor(self) -> ParameterDescriptor:
        """Build the ``ParameterDescriptor`` to declare this parameter with."""
        d = ParameterDescriptor(name=self.name, description=self.description,
                                read_only=self.when == 'start')
        constraints = []
        if self.choices:
            constraints.append('one of: ' + ', '.join(self.choices))
        if self.when == 'configure':
            constraints.append('writable only while the node is unconfigured')
        d.additional_constraints = '; '.join(constraints)
        if self.value_range is not None:
            lo, hi = self.value_range
            if isinstance(self.default, int) and not isinstance(self.default, bool):
                d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
            else:
                d.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                             to_value=float(hi), step=0.0)]
        return d


IDENTITY_POSE = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]

#: Every parameter of the node, in one place (mirrored in ``config/localizer.yaml``).
PARAMETERS: Tuple[ParamSpec, ...] = (
    ParamSpec('map', '', 'Path of the .liteloc map file to localize against (required).'),
    ParamSpec('autostart', True,
              'Configure and activate at start-up (false: wait for a lifecycle manager).',
              when='start'),
    ParamSpec('image_topic', 'camera/image_raw',
              'Input image topic, relative to the node namespace (base name: image_transport '
              'compressed subscribes to <image_topic>/compressed).'),
    ParamSpec('image_transport', 'raw',
              'raw: sensor_msgs/Image on image_topic; compressed: sensor_msgs/CompressedImage '
              '(JPEG or PNG) on <image_topic>/compressed.', choices=IMAGE_TRANSPORTS),
    ParamSpec('camera_info_topic', 'camera/camera_info',
              'Input sensor_msgs/CameraInfo topic (intrinsics and distortion of the images).'),
    ParamSpec('prior_topic', 'liteloc/prior_pose',
              'Input geometry_msgs/PoseWithCovarianceStamped prior pose in the map frame '
              '(optional): of the camera, or of base_frame with prior_frame: base.'),
    ParamSpec('prior_frame', 'camera',
              'What the prior topic carries: camera (the optical frame) or base (base_frame; '
              'the camera mount gives the camera). initialpose always carries the base.',
              choices=PRIOR_FRAMES),
    ParamSpec('pose_topic', 'liteloc/pose',
              'Output geometry_msgs/PoseWithCovarianceStamped in map_frame: the camera, or '
              'base_frame when that is set.'),
    ParamSpec('status_topic', 'liteloc/status',
              'Output liteloc_msgs/LocalizationStatus, one per frame, failures included.'),
    ParamSpec('map_frame', 'map', 'frame_id of published poses; priors must use it too.'),
    ParamSpec('base_frame', '',
              'Robot base frame (REP 105, e.g. base_link): publish its pose instead of the '
              "camera's. Empty: publish the camera pose."),
    ParamSpec('camera_mount', 'auto',
              "Where base_frame -> the images' frame_id comes from: tf (/tf_static, /tf at "
              'each image stamp; hops are composed), parameter (base_from_camera), auto '
              '(parameter when base_from_camera is not the identity, else tf).',
              choices=CAMERA_MOUNTS),
    ParamSpec('base_from_camera', IDENTITY_POSE,
              "Transform mapping points in the camera optical frame (the images' frame_id, "
              'REP 103 axes) into base_frame: [x, y, z, qx, qy, qz, qw], translation = the '
              'optical centre in base coordinates (metres). Used with camera_mount parameter '
              '(or auto when not the identity).'),
    ParamSpec('publish_tf', False,
              'Publish map_frame -> odom_frame on /tf (needs base_frame). Leave off when a '
              'map-frame EKF publishes it.'),
    ParamSpec('odom_frame', 'odom', 'Odometry frame of map -> odom (REP 105).'),
    ParamSpec('odom_topic', 'odom',
              'nav_msgs/Odometry (odom_frame -> base_frame) used for odom -> base when /tf '
              'carries no odom_frame -> base_frame chain.'),
    ParamSpec('odom_tolerance_s', 0.1,
              'Odometry must be this close to the image stamp (seconds) for a map -> odom '
              'update.', value_range=(0.0, 10.0)),
    ParamSpec('tf_rate', 20.0, 'Rate (Hz) at which the latest map -> odom is republished.',
              value_range=(0.1, 1000.0)),
    ParamSpec('transform_tolerance', 1.0,
              'map -> odom is stamped now + this (seconds), as AMCL does, so lookups at the '
              'current time succeed between poses.', value_range=(0.0, 60.0)),
    ParamSpec('camera_mismatch_tolerance', 0.1,
              "Warn when the camera's field of view or aspect ratio differs from the map's "
              'training cameras by more than this fraction.', value_range=(0.0, 10.0)),
    ParamSpec('tracking', True,
              'Frame-to-frame tracking: the last good pose, moved by odometry (base_frame set, '
              'odom -> base on /tf or odom_topic) or else by the motion model, starts the '
              'dense stage of the next frame; the sparse stage runs only when tracking is '
              'lost or on ~/relocalize; the status says why a frame fell back. false: every '
              'frame single-shot.', when='runtime'),
    ParamSpec('tracking_max_gap_s', 1.0,
              'Without odometry, tracking relocalizes when the last good pose is older than '
              'this (seconds); odometry bridges any gap.',
              when='runtime', value_range=(1e-3, 1e6)),
    ParamSpec('dense_iterations', 4, 'Dense refinement iterations (0: sparse stage only).',
              when='runtime', value_range=(0, 50)),
    ParamSpec('condense_k', 1024,
              'K-means clusters for condensing dense matches (0 disables condensing; else '
              '>= 4).', when='runtime', value_range=(0, 1 << 20)),
    ParamSpec('prior_mode', 'auto',
              'Use of the prior pose: auto (dense start when the sparse pose fails or is far '
              'from the prior), always (skip the sparse stage when a prior is present), '
              'never.', when='runtime', choices=PRIOR_MODES),
    ParamSpec('retrieval', False,
              'When no sparse start is confirmed, start the dense stage from the mapping '
              'views that look most like the image (maps made before they stored global '
              'descriptors cannot; the log says so at configure). Off by default: on far '
              'views that see no mapped surface they let wrong poses through.',
              when='runtime'),
    ParamSpec('per_view_matching', True,
              'When no sparse start is confirmed, match the image to the few mapping views '
              'that look most like it, one view at a time (LighterGlue), and start from the '
              'pose of those matches (maps made before they stored view points cannot; the '
              'log says so at configure): it localizes views far in angle from every mapping '
              'view.', when='runtime'),
    ParamSpec('roll_search', True,
              'When an image fails, try it again turned about the optical axis, every 45 '
              'degrees (the two turns with the most per-view matches, or sparse inliers: a '
              'camera mounted or held on its side); with a prior, a tracked pose or imu_topic '
              'the image is turned upright by its roll in any case (and with imu_topic not '
              'searched).',
              when='runtime'),
    ParamSpec('imu_topic', '',
              'Input sensor_msgs/Imu (optional, empty: none): without a prior or a track, '
              'its gravity gives the roll the image is turned upright by (its orientation '
              'when it reports one, else its accelerometer at about 1 g). The IMU mount is '
              'TF (the image frame -> the Imu frame_id), or the camera mount for an IMU in '
              'base_frame.'),
    ParamSpec('imu_tolerance_s', 0.05,
              'An Imu sample must be this close to the image stamp (seconds).',
              value_range=(0.0, 10.0)),
    ParamSpec('prior_timeout_s', 1.0,
              'A prior is used only if its stamp is within this many seconds of the image.',
              when='runtime', value_range=(0.0, 1e6)),
    ParamSpec('device', 'cpu', 'Torch device of the localizer.', choices=DEVICES),
    ParamSpec('image_qos', 'sensor_data',
              'QoS of the image and CameraInfo subscriptions: sensor_data (best effort) or '
              'reliable.', choices=IMAGE_QOS),
    ParamSpec('num_threads', 0,
              'Threads of each compute pool (torch, numba, faiss; 0: the cores of the '
              "process's CPU affinity).",
              value_range=(0, 1024)),
    ParamSpec('map_cloud_points', 50000,
              '~/map_cloud (PointCloud2 of the Gaussian centres, intensity = opacity) holds at '
              'most this many points (0: not published).', value_range=(0, 1 << 30)),
    ParamSpec('debug_rate', 1.0,
              'Most ~/debug_image messages per second: the query with its inlier matches '
              'drawn, made only while someone subscribes (0: never).', when='runtime',
              value_range=(0.0, 100.0)),
    ParamSpec('diagnostics_period_s', 1.0, 'Period of /diagnostics messages, seconds.',
              when='start', value_range=(0.05, 3600.0)),
)

SPECS: Dict[str, ParamSpec] = {spec.name: spec for spec in PARAMETERS}


class StartupError(RuntimeError):
    """The node cannot be configured (missing or invalid map, invalid parameter value)."""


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


def _roll_hypotheses(search: Any) -> Any:
    return RollConf().hypotheses if search else ()


#: Node parameter -> localizer configuration field, one row per field (``localizer_config``).
CONFIG_PARAMETERS: Tuple[ConfigParam, ...] = (
    ConfigParam('dense_iterations', 'dense.iters', int, 'int'),
    ConfigParam('condense_k', 'dense.condense.enabled', _condense_enabled, 'condense_k > 0'),
    ConfigParam('condense_k', 'dense.condense.k', _condense_k,
                'condense_k if > 0, else the base value'),
    ConfigParam('prior_mode', 'prior.mode', str, 'str'),
    ConfigParam('device', 'device', str, 'str'),
    ConfigParam('tracking_max_gap_s', 'tracking.max_gap_s', float, 'float'),
    ConfigParam('retrieval', 'retrieval.enabled', bool, 'bool'),
    ConfigParam('per_view_matching', 'views.enabled', bool, 'bool'),
    ConfigParam('roll_search', 'roll.hypotheses', _roll_hypotheses,
                'every 45 degrees if true, else none'),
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


def rigid_from_xyz_quat(values: Sequence[float], name: str = 'base_from_camera') -> np.ndarray:
    """
    4x4 rigid transform of ``[x, y, z, qx, qy, qz, qw]`` (ROS quaternion order).

    :param values: seven finite numbers; the quaternion must have unit norm (within
        :data:`UNIT_QUATERNION_TOL`); it is normalised exactly before use.
    :param name: parameter name for the error message.
    :return: the transform (float64).
    :raises StartupError: wrong length, a non-finite value or a non-unit quaternion.
    """
    v = np.asarray(list(values), dtype=np.float64)
    if v.shape != (7,):
        raise StartupError(f"parameter '{name}' must have 7 values [x, y, z, qx, qy, qz, qw], "
                           f'got {v.size}')
    if not np.all(np.isfinite(v)):
        raise StartupError(f"parameter '{name}' has a NaN or infinite value: {v.tolist()}")
    norm = float(np.linalg.norm(v[3:]))
    if abs(norm - 1.0) > UNIT_QUATERNION_TOL:
        raise StartupError(f"parameter '{name}' is not a rigid transform: its quaternion "
                           f'[qx, qy, qz, qw] = {v[3:].tolist()} has norm {norm:.6g}, not 1')
    qx, qy, qz, qw = v[3:] / norm
    return make_pose(quat_to_rotmat([qw, qx, qy, qz]), v[:3])


@dataclass(frozen=True)
class Settings:
    """
    The validated configure-time parameters.

    :param params: all parameter values, by name.
    :param config: the localizer configuration they give.
    :param T_base_cam: ``base_from_camera`` as a 4x4 transform with the ``parameter`` mount,
        else None.
    :param mount: where the camera mount comes from: ``'none'`` (no ``base_frame``),
        ``'parameter'`` (``base_from_camera``) or ``'tf'`` (``camera_mount`` resolved).
    """

    params: Dict[str, Any]
    config: LocalizerConfig
    T_base_cam: Optional[np.ndarray]
    mount: str = 'none'

    def __getitem__(self, name: str) -> Any:
        """Value of the parameter ``name``."""
        return self.params[name]


def check_choices(params: Dict[str, Any]) -> str:
    """
    First violation of a parameter's ``choices``, in words ('' when there is none).

    :param params: parameter name -> value.
    :return: the reason, or ''.
    """
    for spec in PARAMETERS:
        if spec.choices and params[spec.name] not in spec.choices:
            return (f"parameter '{spec.name}' is '{params[spec.name]}', expected one of "
                    f"{', '.join(spec.choices)}")
    return ''


def settings_from(params: Dict[str, Any], base: Optional[LocalizerConfig] = None) -> Settings:
    """
    Validate the parameters read by ``configure``.

    :param params: parameter name -> value (every name of :data:`PARAMETERS`).
    :param base: localizer configuration to start from.
    :return: the settings.
    :raises StartupError: an invalid choice, a ``base_from_camera`` that is not rigid,
        ``publish_tf`` or ``prior_frame: base`` without ``base_frame``, or frames that
        clash.
    """
    reason = check_choices(params)
    if reason:
        raise StartupError(reason)
    frames = {k: str(params[k]).strip() for k in ('map_frame', 'base_frame', 'odom_frame')}
    if not frames['map_frame']:
        raise StartupError("parameter 'map_frame' must not be empty")
    T_base_cam = rigid_from_xyz_quat(params['base_from_camera'])
    mount = camera_mount(params['camera_mount'], T_base_cam) if frames['base_frame'] else 'none'
    if mount != 'parameter':
        T_base_cam = None
    if params['prior_frame'] == 'base' and not frames['base_frame']:
        raise StartupError("prior_frame 'base' needs base_frame (the prior is of the base)")
    if params['publish_tf']:
        if not frames['base_frame']:
            raise StartupError('publish_tf needs base_frame (map -> odom is computed from the '
                               'base pose and odom -> base)')
        if len(set(frames.values())) < 3:
            raise StartupError('map_frame, odom_frame and base_frame must differ, got '
                               + ', '.join(f'{k}={v}' for k, v in frames.items()))
    elif frames['base_frame'] and frames['base_frame'] == frames['map_frame']:
        raise StartupError('base_frame must differ from map_frame')
    if not math.isfinite(float(params['prior_timeout_s'])):
        raise StartupError("parameter 'prior_timeout_s' must be finite")
    try:
        config = localizer_config(params, base)
    except ValueError as e:
        raise StartupError(f'invalid localizer parameters: {e}') from e
    clean = dict(params, **frames)
    return Settings(clean, config, T_base_cam, mount)


def camera_mount(choice: str, T_base_cam: np.ndarray) -> str:
    """
    Resolve ``camera_mount``: ``auto`` is ``parameter`` unless that is the identity.

    :param choice: ``'auto'``, ``'tf'`` or ``'parameter'``.
    :param T_base_cam: ``base_from_camera`` as a matrix.
    :return: ``'tf'`` or ``'parameter'``.
    """
    if choice == 'auto':
        return 'tf' if np.array_equal(T_base_cam, np.eye(4)) else 'parameter'
    return choice
