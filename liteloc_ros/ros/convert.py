# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Pure conversions between ROS messages and the core's numpy / :class:`Camera` types.

Message types are imported, rclpy never is, so this module is usable (and tested) without a
ROS context. Every ``*_from_*`` function that reads a message validates it and raises
:class:`ValueError` with a human-readable reason; the node turns that reason into a
``LocalizationStatus`` of status ``BAD_INPUT``.

Pixel convention: ROS ``CameraInfo`` intrinsics follow OpenCV (pixel centres at integers), the
core follows COLMAP (pixel centres at integer + 0.5, ``docs/conventions.md``), so the principal
point moves by half a pixel across this boundary: ``cx_core = cx_ros + 0.5``.
"""

from typing import Optional, TYPE_CHECKING

from builtin_interfaces.msg import Time
import cv2
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from liteloc_msgs.msg import LocalizationStatus
import numpy as np
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField
from std_msgs.msg import Header

from ..camera import Camera
from ..geometry import pose_from_ros, pose_to_ros
# Decoders shared with the bag mapper live in the ROS-free msg_decode; the node imports them here.
from ..msg_decode import camera_from_info, COMPRESSED_CODECS, compressed_to_rgb  # noqa: F401
from ..msg_decode import image_to_rgb  # noqa: F401

if TYPE_CHECKING:  # pragma: no cover - typing only, avoids importing torch here
    from ..localization.results import LocalizationResult
    from ..localization.profiling import FrameUse

#: ``LocalizationResult.source`` -> ``LocalizationStatus.pose_source``.
SOURCES = {
    'none': LocalizationStatus.SOURCE_NONE,
    'sparse': LocalizationStatus.SOURCE_SPARSE,
    'dense': LocalizationStatus.SOURCE_DENSE,
    'prior': LocalizationStatus.SOURCE_PRIOR,
}
#: ``LocalizationResult.mode`` -> ``LocalizationStatus.mode``.
MODES = {
    'single_shot': LocalizationStatus.MODE_SINGLE_SHOT,
    'tracking': LocalizationStatus.MODE_TRACKING,
}

#: ``LocalizationResult.times`` key -> ``LocalizationStatus`` field.
TIME_FIELDS = {
    'descriptors': 'time_descriptors',
    'detection': 'time_detection',
    'sparse_matching': 'time_sparse_matching',
    'sparse_pnp': 'time_sparse_pnp',
    'render': 'time_render',
    'coarse_match': 'time_coarse_match',
    'fine_match': 'time_fine_match',
    'clustering': 'time_clustering',
    'dense_pnp': 'time_dense_pnp',
    'total': 'time_total',
}

_UINT32_MAX = 2 ** 32 - 1


def stamp_to_ns(stamp: Time) -> int:
    """Nanoseconds since the epoch of a ``builtin_interfaces/Time``."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    """``builtin_interfaces/Time`` of a non-negative nanosecond count."""
    if ns < 0:
        raise ValueError(f'negative time stamp {ns} ns')
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def rgb_to_image(rgb: np.ndarray, header: Header) -> Image:
    """
    ``rgb8`` image message of an RGB ``uint8 [H, W, 3]`` array.

    The data is assigned as ``bytes`` (``ndarray.tobytes()``): assigning an ndarray to a
    message field is ~1000x slower in rclpy (``shared/docs/environment.md``).

    :param rgb: the image, RGB order.
    :param header: stamp and frame of the message.
    :return: the ``sensor_msgs/Image``.
    """
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f'expected an RGB uint8 [H, W, 3] array, got {rgb.dtype} {rgb.shape}')
    h, w = rgb.shape[:2]
    return Image(header=header, height=h, width=w, encoding='rgb8', is_bigendian=0,
                 step=w * 3, data=np.ascontiguousarray(rgb).tobytes())


def rgb_to_compressed(rgb: np.ndarray, header: Header, codec: str = 'jpeg',
                      jpeg_quality: int = 95) -> CompressedImage:
    """
    ``CompressedImage`` of an RGB ``uint8 [H, W, 3]`` array, as image_transport writes it.

    :param rgb: the image, RGB order.
    :param header: stamp and frame of the message.
    :param codec: ``'jpeg'`` or ``'png'``.
    :param jpeg_quality: JPEG quality, 1-100 (image_transport's default is 95).
    :return: the message, ``format`` ``'rgb8; <codec> compressed bgr8'``.
    :raises ValueError: an unknown codec or an array that is not RGB uint8.
    """
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f'expected an RGB uint8 [H, W, 3] array, got {rgb.dtype} {rgb.shape}')
    if codec not in COMPRESSED_CODECS:
        raise ValueError(f"unknown codec '{codec}', expected one of "
                         f"{', '.join(COMPRESSED_CODECS)}")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if codec == 'jpeg' else []
    ok, buf = cv2.imencode('.jpg' if codec == 'jpeg' else '.png',
                           np.ascontiguousarray(rgb[:, :, ::-1]), params)
    if not ok:
        raise ValueError(f'OpenCV could not encode the image as {codec}')
    return CompressedImage(header=header, format=f'rgb8; {codec} compressed bgr8',
                           data=buf.tobytes())


def camera_to_info(camera: Camera, header: Header) -> CameraInfo:
    """
    ``CameraInfo`` of a :class:`Camera` (inverse of :func:`camera_from_info`).

    :param camera: intrinsics in the core convention; up to 5 coefficients become
        ``plumb_bob``, 8 ``rational_polynomial``.
    :param header: stamp and optical frame of the images.
    :return: the message, with ``R`` identity and ``P = [K | 0]``.
    :raises ValueError: distortion with 12 or 14 coefficients (no ROS model carries them).
    """
    d = camera.dist
    if d.size <= 5:
        model, coeffs = 'plumb_bob', np.concatenate([d, np.zeros(5 - d.size)])
    elif d.size == 8:
        model, coeffs = 'rational_polynomial', d
    else:
        raise ValueError(f'{d.size} distortion coefficients have no CameraInfo model')
    K = camera.K.copy()
    K[:2, 2] -= 0.5         # core (+0.5) pixel centres -> OpenCV/ROS convention
    P = np.concatenate([K, np.zeros((3, 1))], axis=1)
    return CameraInfo(header=header, width=camera.width, height=camera.height,
                      distortion_model=model, d=[float(c) for c in coeffs],
                      k=[float(v) for v in K.reshape(-1)],
                      r=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                      p=[float(v) for v in P.reshape(-1)])


def pose_from_msg(msg: PoseWithCovarianceStamped) -> np.ndarray:
    """
    ``T_cw`` of a camera pose in the map frame.

    :param msg: ``PoseWithCovarianceStamped`` (or ``PoseStamped``), camera in map.
    :return: 4x4 world-to-camera pose.
    :raises ValueError: NaN / infinite values or a non-unit quaternion.
    """
    pose = msg.pose.pose if isinstance(msg, PoseWithCovarianceStamped) else msg.pose
    p, q = pose.position, pose.orientation
    return pose_from_ros([p.x, p.y, p.z], [q.x, q.y, q.z, q.w])


def _fill_pose(pose, T_cw: np.ndarray) -> None:
    position, q = pose_to_ros(T_cw)
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
    o = pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in q)


def pose_to_msg(T_cw: np.ndarray, covariance: Optional[np.ndarray],
                header: Header) -> PoseWithCovarianceStamped:
    """
    ``PoseWithCovarianceStamped`` of the camera in the map frame.

    :param T_cw: 4x4 world-to-camera pose.
    :param covariance: 6x6 ``(x, y, z, rot_x, rot_y, rot_z)`` covariance as the localizer
        reports it (the ROS layout), or ``None``: then the diagonal is set to ``-1`` to mark
        the covariance as unknown.
    :param header: image stamp and map frame.
    :return: the message.
    :raises ValueError: a covariance that is not 6x6, not finite, or not symmetric positive
        definite (an EKF cannot fuse it; a pose is never published with one).
    """
    msg = PoseWithCovarianceStamped(header=header)
    _fill_pose(msg.pose.pose, T_cw)
    if covariance is None:
        cov = -np.eye(6)
    else:
        cov = np.asarray(covariance, dtype=np.float64)
        if cov.shape != (6, 6):
            raise ValueError(f'covariance must be 6x6, got {cov.shape}')
        if not np.all(np.isfinite(cov)) or not np.allclose(cov, cov.T, rtol=1e-6,
                                                           atol=1e-15):
            raise ValueError('covariance is not finite and symmetric')
        if np.linalg.eigvalsh(0.5 * (cov + cov.T)).min() <= 0:
            raise ValueError('covariance is not positive definite')
    msg.pose.covariance = [float(v) for v in cov.reshape(-1)]
    return msg


def pose_stamped(T_cw: np.ndarray, header: Header) -> PoseStamped:
    """``PoseStamped`` of the camera in the map frame (used for ground truth in bags)."""
    msg = PoseStamped(header=header)
    _fill_pose(msg.pose, T_cw)
    return msg


def _clamp_count(n: int) -> int:
    return int(min(max(int(n), 0), _UINT32_MAX))


def result_to_status(result: 'LocalizationResult', header: Header, latency: float,
                     frames_dropped: int) -> LocalizationStatus:
    """
    ``LocalizationStatus`` of one localizer result.

    :param result: what ``Localizer.localize`` returned.
    :param header: the image's header.
    :param latency: image stamp to publication, seconds.
    :param frames_dropped: frames dropped since the node started.
    :return: status ``OK`` on success, else ``LOST`` with the localizer's reason.
    """
    msg = LocalizationStatus(
        header=header,
        status=LocalizationStatus.OK if result.success else LocalizationStatus.LOST,
        pose_source=SOURCES.get(result.source, LocalizationStatus.SOURCE_NONE),
        reason='' if result.success else (result.reason or 'localization failed'),
        mode=MODES.get(result.mode, LocalizationStatus.MODE_SINGLE_SHOT),
        fallback_reason=result.fallback_reason,
        sparse_inliers=_clamp_count(result.sparse_inliers),
        dense_inliers=_clamp_count(result.dense_inliers),
        dense_matches=_clamp_count(result.dense_matches),
        condensed_matches=_clamp_count(result.condensed_matches),
        dense_iterations=_clamp_count(result.dense_iterations),
        latency=float(latency),
        frames_dropped=_clamp_count(frames_dropped))
    for key, field in TIME_FIELDS.items():
        setattr(msg, field, float(result.times.get(key, 0.0)))
    return msg


def fill_profile(msg: LocalizationStatus, use: 'FrameUse', queue_wait: float,
                 stall: str = '') -> LocalizationStatus:
    """
    Add where a frame's time went to its status (the ``queue_wait`` ... ``slowest_stage`` fields).

    :param msg: the frame's status.
    :param use: the frame's profile (:func:`liteloc_ros.localization.profiling.profile_frame`).
    :param queue_wait: receipt to the worker taking the frame, seconds.
    :param stall: the stall report of the frame ('' when it did not stall).
    :return: ``msg``.
    """
    total = use.total
    msg.queue_wait = float(queue_wait)
    msg.cpu_time = float(total.cpu_s)
    msg.process_cpu_time = float(total.process_cpu_s)
    msg.voluntary_switches = _clamp_count(total.voluntary_switches)
    msg.involuntary_switches = _clamp_count(total.involuntary_switches)
    msg.page_faults = _clamp_count(total.page_faults)
    msg.gc_collections = _clamp_count(total.gc_count)
    msg.gc_time = float(total.gc_s)
    name, stage = use.slowest()
    msg.slowest_stage = stall or ('' if stage is None else stage.describe(name))
    return msg


def error_status(header: Header, status: int, reason: str, latency: float,
                 frames_dropped: int) -> LocalizationStatus:
    """
    ``LocalizationStatus`` of a frame that never reached the localizer.

    :param header: the input's header.
    :param status: one of the message's constants (``BAD_INPUT``, ``NO_CAMERA_INFO``, ...).
    :param reason: why, human readable.
    :param latency: input stamp to publication, seconds.
    :param frames_dropped: frames dropped since the node started.
    :return: the status message.
    """
    return LocalizationStatus(header=header, status=status,
                              pose_source=LocalizationStatus.SOURCE_NONE, reason=reason,
                              latency=float(latency), frames_dropped=_clamp_count(frames_dropped))


def make_header(stamp_ns: int, frame_id: str) -> Header:
    """``std_msgs/Header`` of a nanosecond stamp and a frame."""
    return Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame_id)


def point_cloud(xyz: np.ndarray, intensity: np.ndarray, header: Header) -> PointCloud2:
    """
    ``PointCloud2`` of points with an intensity, as RViz's PointCloud2 display reads it.

    :param xyz: positions ``[N, 3]`` (in ``header.frame_id``).
    :param intensity: one value per point ``[N]``.
    :param header: stamp and frame.
    :return: an unordered (``height = 1``), dense cloud of ``float32`` fields x, y, z,
        intensity, little-endian.
    """
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    intensity = np.asarray(intensity, dtype=np.float32).reshape(-1)
    if len(intensity) != len(xyz):
        raise ValueError(f'{len(xyz)} points but {len(intensity)} intensities')
    data = np.ascontiguousarray(np.concatenate([xyz, intensity[:, None]], axis=1), '<f4')
    fields = [PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1)
              for i, name in enumerate(('x', 'y', 'z', 'intensity'))]
    return PointCloud2(header=header, height=1, width=len(xyz), fields=fields,
                       is_bigendian=False, point_step=16, row_step=16 * len(xyz),
                       data=data.tobytes(), is_dense=True)


#: Most inlier matches :func:`draw_inliers` draws (a seeded random subset beyond).
DEBUG_MAX_MATCHES = 2000


def draw_inliers(rgb: np.ndarray, camera: Camera, T_cw: np.ndarray, uv: np.ndarray,
                 xyz: np.ndarray, working_camera: Camera) -> np.ndarray:
    """
    Draw a pose's inlier matches on the query image, for a person to judge the match.

    Each inlier's query pixel is a green dot, joined by a red line to where its map point
    projects at the pose (the residual); both are mapped into the input image, distortion
    included.

    :param rgb: the input image, RGB ``uint8 [H, W, 3]``.
    :param camera: its camera.
    :param T_cw: the pose (world -> camera).
    :param uv: inlier pixels ``[N, 2]`` in ``working_camera`` (``LocalizationResult``).
    :param xyz: their world points ``[N, 3]``.
    :param working_camera: the localizer's undistorted, scaled camera of ``uv``.
    :return: a new image with the drawing.
    """
    out = np.array(rgb, dtype=np.uint8, copy=True)
    q, ok_q = camera.project(working_camera.unproject(uv))
    X = np.asarray(xyz, dtype=np.float64).reshape(-1, 3) @ T_cw[:3, :3].T + T_cw[:3, 3]
    p, ok_p = camera.project(X)
    sel = np.flatnonzero(ok_q & ok_p & np.all(np.isfinite(q), 1) & np.all(np.isfinite(p), 1))
    if len(sel) > DEBUG_MAX_MATCHES:
        sel = np.sort(np.random.default_rng(0).choice(sel, DEBUG_MAX_MATCHES, replace=False))
    # core pixel centres sit at +0.5, OpenCV's drawing at integers (docs/conventions.md)
    q = np.clip(np.round(q[sel] - 0.5), -1e4, 1e4).astype(int)
    p = np.clip(np.round(p[sel] - 0.5), -1e4, 1e4).astype(int)
    for a, b in zip(q, p):
        cv2.line(out, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), (255, 0, 0), 1)
    for a in q:
        cv2.circle(out, (int(a[0]), int(a[1])), 2, (0, 255, 0), -1)
    return out
