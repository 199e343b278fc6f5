# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Frames of the node's output (REP 105): the base pose, and ``map -> odom`` from odometry.

Transforms are 4x4 numpy arrays named ``T_<to>_<from>``: ``T_map_base`` maps points in the
base frame into the map frame (it is the base's pose in the map). ``T_map_cam`` is the
camera's pose in the map, the inverse of the localizer's ``T_cw``.

- :func:`base_pose`: ``T_map_base = T_map_cam T_base_cam^-1``.
- :func:`map_to_odom`: ``T_map_odom = T_map_base(t) T_odom_base(t)^-1``, both at the image
  stamp ``t``, so that ``map -> odom -> base`` gives the localized base pose at ``t``.
- :func:`transform_edges`: the edges of a ``TFMessage`` for a
  :class:`~liteloc_ros.tf_buffer.TfBuffer`, which composes chains (the camera mount,
  ``odom -> base``) and interpolates them at a stamp.
- :func:`fill_unknown`, :func:`gate_widening`: an initial pose's unknown components and
  prior gate, from its covariance.

Message conversions that validate their input raise :class:`ValueError` with the reason.
"""

from typing import List, Optional, Sequence, Tuple

from geometry_msgs.msg import Transform, TransformStamped
from nav_msgs.msg import Odometry
import numpy as np
from scipy.spatial.transform import Rotation
from std_msgs.msg import Header
from tf2_msgs.msg import TFMessage

from .convert import stamp_to_ns
from ..geometry import invert_pose, make_pose, project_to_so3, quat_to_rotmat, rotmat_to_quat

#: Largest ``| |q| - 1 |`` of a quaternion accepted from odometry or ``/tf``.
QUAT_NORM_TOL = 1e-3


def base_pose(T_map_cam: np.ndarray, T_base_cam: np.ndarray) -> np.ndarray:
    """
    Pose of the base in the map from the camera's and the camera's mounting.

    :param T_map_cam: 4x4 camera (optical frame) pose in the map.
    :param T_base_cam: 4x4 ``base_from_camera``: camera points -> base points.
    :return: ``T_map_base``.
    """
    return T_map_cam @ invert_pose(T_base_cam)


def map_to_odom(T_map_base: np.ndarray, T_odom_base: np.ndarray) -> np.ndarray:
    """
    ``map -> odom`` correction of one localized pose.

    :param T_map_base: base pose in the map at the image stamp.
    :param T_odom_base: base pose in the odometry frame at the same stamp.
    :return: ``T_map_odom``, with ``T_map_odom @ T_odom_base == T_map_base``.
    """
    return T_map_base @ invert_pose(T_odom_base)


def transform_to_matrix(t: Transform) -> np.ndarray:
    """
    4x4 matrix of a ``geometry_msgs/Transform``.

    :param t: the transform.
    :return: the matrix.
    :raises ValueError: a NaN / infinite value or a quaternion whose norm is not 1.
    """
    p, q = t.translation, t.rotation
    values = np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w], dtype=np.float64)
    if not np.all(np.isfinite(values)):
        raise ValueError(f'transform has NaN or infinite values: {values.tolist()}')
    norm = float(np.linalg.norm(values[3:]))
    if abs(norm - 1.0) > QUAT_NORM_TOL:
        raise ValueError(f'transform quaternion has norm {norm:.6g}, not 1')
    qx, qy, qz, qw = values[3:] / norm
    return make_pose(quat_to_rotmat([qw, qx, qy, qz]), values[:3])


def matrix_to_transform(T: np.ndarray) -> Transform:
    """``geometry_msgs/Transform`` of a 4x4 rigid transform."""
    msg = Transform()
    t = T[:3, 3]
    msg.translation.x, msg.translation.y, msg.translation.z = (float(v) for v in t)
    w, x, y, z = rotmat_to_quat(project_to_so3(T[:3, :3]))
    msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w = (float(v)
                                                                      for v in (x, y, z, w))
    return msg


def transform_stamped(T: np.ndarray, header: Header, child_frame_id: str) -> TransformStamped:
    """``TransformStamped`` from ``header.frame_id`` to ``child_frame_id`` of a matrix."""
    return TransformStamped(header=header, child_frame_id=child_frame_id,
                            transform=matrix_to_transform(T))


def strip_frame(frame_id: str) -> str:
    """Frame name without tf1's leading slash (tf2 ignores it as well)."""
    return frame_id.strip().lstrip('/')


def odometry_sample(msg: Odometry, odom_frame: str, base_frame: str) -> Tuple[int, np.ndarray]:
    """
    ``(stamp ns, T_odom_base)`` of an odometry message.

    :param msg: ``nav_msgs/Odometry``; ``pose`` is the child frame in ``header.frame_id``.
    :param odom_frame: expected ``header.frame_id`` (an empty one is accepted).
    :param base_frame: expected ``child_frame_id``.
    :return: the stamp and the pose.
    :raises ValueError: unexpected frames, NaN / infinite values, a non-unit quaternion.
    """
    frame, child = strip_frame(msg.header.frame_id), strip_frame(msg.child_frame_id)
    if frame and frame != odom_frame:
        raise ValueError(f"odometry frame_id '{frame}' is not odom_frame '{odom_frame}'")
    if child != base_frame:
        raise ValueError(f"odometry child_frame_id '{child}' is not base_frame '{base_frame}'")
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    t = Transform()
    t.translation.x, t.translation.y, t.translation.z = p.x, p.y, p.z
    t.rotation = q
    try:
        T = transform_to_matrix(t)
    except ValueError as e:
        raise ValueError(f'odometry pose rejected: {e}') from e
    return stamp_to_ns(msg.header.stamp), T


#: Standard deviations a prior's gate widens by (``initialpose``): the gate is the fixed
#: ``prior.max_translation_m`` / ``max_rotation_deg`` plus this many sigmas.
GATE_SIGMAS = 3.0


def _xyz_rpy(T: np.ndarray) -> np.ndarray:
    """``(x, y, z, roll, pitch, yaw)`` of a pose, ROS's fixed-axis RPY (``R = Rz Ry Rx``)."""
    return np.concatenate([T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_euler('ZYX')[::-1]])


def pose_variances(covariance: Sequence[float]) -> np.ndarray:
    """
    Diagonal of a ``PoseWithCovariance`` covariance, ``(x, y, z, rot_x, rot_y, rot_z)``.

    :param covariance: the 36 row-major values.
    :return: the six variances; 0 means unknown (RViz sends 0 for z, roll and pitch).
    :raises ValueError: not 36 values, or a variance that is negative or not finite.
    """
    cov = np.asarray(covariance, dtype=np.float64)
    if cov.size != 36:
        raise ValueError(f'covariance has {cov.size} values, expected 36')
    var = np.diag(cov.reshape(6, 6)).copy()
    if not np.all(np.isfinite(var)) or np.any(var < 0):
        raise ValueError(f'covariance diagonal {var.tolist()} has a negative or non-finite '
                         'variance')
    return var


def fill_unknown(T_map_base: np.ndarray, variances: np.ndarray,
                 T_reference: Optional[np.ndarray]) -> np.ndarray:
    """
    Take the unknown components (zero variance) of a pose from a reference pose.

    Components are ``(x, y, z, roll, pitch, yaw)``; an initial pose from RViz knows x, y and
    yaw only, so height and tilt come from the last localized pose instead of being forced
    to the message's zeros.

    :param T_map_base: the given pose.
    :param variances: its six variances (:func:`pose_variances`).
    :param T_reference: where unknown components come from; None: keep the given pose.
    :return: the pose.
    """
    if T_reference is None:
        return T_map_base
    x, ref = _xyz_rpy(T_map_base), _xyz_rpy(T_reference)
    unknown = np.asarray(variances) <= 0
    x[unknown] = ref[unknown]
    return make_pose(Rotation.from_euler('ZYX', x[5:2:-1]).as_matrix(), x[:3])


def gate_widening(variances: np.ndarray) -> Tuple[float, float]:
    """
    How far a prior's gate widens for its uncertainty: ``(metres, degrees)``.

    :param variances: the six variances; unknown (zero) ones add nothing, so those
        components keep the fixed gates.
    :return: :data:`GATE_SIGMAS` times the standard deviation of the position (the root of
        the summed positional variances) and of the rotation (in degrees).
    """
    var = np.asarray(variances, dtype=np.float64)
    return (GATE_SIGMAS * float(np.sqrt(var[:3].sum())),
            GATE_SIGMAS * float(np.degrees(np.sqrt(var[3:].sum()))))


def transform_edges(msg: TFMessage) -> List[Tuple[str, str, int, np.ndarray, str]]:
    """
    ``(parent, child, stamp ns, T_parent_child, error)`` of each transform of a ``TFMessage``.

    :param msg: from ``/tf`` or ``/tf_static``.
    :return: one entry per transform; ``T`` is None and ``error`` says why for a transform
        that :func:`transform_to_matrix` rejects.
    """
    out = []
    for t in msg.transforms:
        parent, child = strip_frame(t.header.frame_id), strip_frame(t.child_frame_id)
        try:
            out.append((parent, child, stamp_to_ns(t.header.stamp),
                        transform_to_matrix(t.transform), ''))
        except ValueError as e:
            out.append((parent, child, stamp_to_ns(t.header.stamp), None,
                        f'{parent} -> {child} rejected: {e}'))
    return out
