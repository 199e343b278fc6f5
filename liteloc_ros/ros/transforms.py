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
Frames of the node's output (REP 105): the base pose, and ``map -> odom`` from odometry.

Transforms are 4x4 numpy arrays named ``T_<to>_<from>``: ``T_map_base`` maps points in the
base frame into the map frame (it is the base's pose in the map). ``T_map_cam`` is the
camera's pose in the map, the inverse of the localizer's ``T_cw``.

- :func:`base_pose`: ``T_map_base = T_map_cam T_base_cam^-1``.
- :func:`map_to_odom`: ``T_map_odom = T_map_base(t) T_odom_base(t)^-1``, both at the image
  stamp ``t``, so that ``map -> odom -> base`` gives the localized base pose at ``t``.
- :class:`PoseBuffer`: time-stamped ``odom -> base`` samples (from ``/tf`` or
  ``nav_msgs/Odometry``), interpolated at a stamp (linear in translation, slerp in rotation).

Message conversions that validate their input raise :class:`ValueError` with the reason.
"""

import bisect
import threading
from typing import List, Optional, Tuple

from geometry_msgs.msg import Transform, TransformStamped
from nav_msgs.msg import Odometry
import numpy as np
from std_msgs.msg import Header

from .convert import stamp_to_ns
from ..geometry import interpolate_pose, invert_pose, make_pose, project_to_so3, quat_to_rotmat
from ..geometry import rotmat_to_quat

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


class PoseBuffer:
    """
    Time-stamped poses of one frame pair, interpolated at a query stamp. Thread-safe.

    Samples older than ``horizon_ns`` before the newest are dropped; a sample with the stamp
    of one already held replaces it; out-of-order samples are inserted in order.

    :param horizon_ns: time span kept, nanoseconds.
    """

    def __init__(self, horizon_ns: int) -> None:
        self.horizon_ns = int(horizon_ns)
        self._stamps: List[int] = []
        self._poses: List[np.ndarray] = []
        self._lock = threading.Lock()

    def __len__(self) -> int:
        """Return the number of samples held."""
        with self._lock:
            return len(self._stamps)

    def add(self, stamp_ns: int, T: np.ndarray) -> None:
        """Insert one sample."""
        with self._lock:
            i = bisect.bisect_left(self._stamps, stamp_ns)
            if i < len(self._stamps) and self._stamps[i] == stamp_ns:
                self._poses[i] = T
            else:
                self._stamps.insert(i, stamp_ns)
                self._poses.insert(i, T)
            cut = bisect.bisect_left(self._stamps, self._stamps[-1] - self.horizon_ns)
            if cut:
                del self._stamps[:cut], self._poses[:cut]

    def clear(self) -> None:
        """Drop every sample."""
        with self._lock:
            self._stamps.clear()
            self._poses.clear()

    def lookup(self, stamp_ns: int, tolerance_ns: int) -> Tuple[Optional[np.ndarray], str]:
        """
        Pose at ``stamp_ns``.

        Interpolated between the samples around the stamp when both are within
        ``tolerance_ns`` of it; else the nearest sample when it is within ``tolerance_ns``
        (held, not extrapolated); else none.

        :param stamp_ns: query stamp.
        :param tolerance_ns: largest distance in time to a sample used.
        :return: ``(pose, '')``, or ``(None, reason)``.
        """
        with self._lock:
            stamps, poses = list(self._stamps), list(self._poses)
        if not stamps:
            return None, 'no odometry received yet'
        i = bisect.bisect_left(stamps, stamp_ns)
        before = i - 1 if i > 0 else None
        if i < len(stamps) and stamps[i] == stamp_ns:
            return poses[i], ''
        after = i if i < len(stamps) else None
        near = [k for k in (before, after)
                if k is not None and abs(stamps[k] - stamp_ns) <= tolerance_ns]
        if len(near) == 2:
            s = (stamp_ns - stamps[before]) / (stamps[after] - stamps[before])
            return interpolate_pose(poses[before], poses[after], s), ''
        if near:
            return poses[near[0]], ''
        gap = min(abs(stamps[k] - stamp_ns) for k in (before, after) if k is not None)
        return None, (f'no odometry within {tolerance_ns * 1e-9:.3f} s of the image stamp '
                      f'(nearest {gap * 1e-9:.3f} s away)')
