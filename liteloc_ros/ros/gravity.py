# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Gravity from ``sensor_msgs/Imu``: the up direction in a camera's axes at an image stamp.

The localizer turns a query upright by it when there is no prior pose, instead of searching
roll hypotheses. The up comes from the IMU's orientation when it reports one (REP 145: a
gravity-aligned reference frame, z up), else from its accelerometer, which measures +g along
up at rest; a sample whose acceleration is not about 1 g (the IMU accelerates) tells nothing.
The IMU's mount comes from TF (the image frame -> the IMU frame), or, for an IMU in
``base_frame``, from the camera mount.
"""

from collections import deque
import threading
from typing import Deque, Dict, Optional, Tuple

import numpy as np
from sensor_msgs.msg import Imu

from .convert import stamp_to_ns
from .frames import Frames
from .transforms import strip_frame
from ..geometry import quat_to_rotmat
from ..tf_buffer import TransformError

__all__ = ['Gravity', 'GRAVITY_MPS2', 'imu_up']

#: Standard gravity (m/s^2).
GRAVITY_MPS2 = 9.80665
#: An acceleration further than this fraction from 1 g is not gravity alone.
MAX_ACCEL_DEVIATION = 0.2
#: IMU samples kept (a 400 Hz IMU: 2.5 s).
BUFFER_SAMPLES = 1000


def imu_up(msg: Imu) -> Tuple[Optional[np.ndarray], str]:
    """
    Return the up direction in the IMU's frame from one message.

    :return: ``(unit up, '')``, or ``(None, why)`` when the message tells no up (no
        orientation and an acceleration that is not gravity alone)
    :raises ValueError: on a malformed message (a non-finite or non-unit quaternion, a
        non-finite acceleration)
    """
    if msg.orientation_covariance[0] != -1.0:          # REP 145: -1 marks "no orientation"
        o = msg.orientation
        q = np.array([o.w, o.x, o.y, o.z], dtype=np.float64)
        if not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1.0) > 1e-2:
            raise ValueError(f'Imu orientation is not a unit quaternion: {q.tolist()}')
        R_ref_imu = quat_to_rotmat(q / np.linalg.norm(q))
        return R_ref_imu.T @ np.array([0.0, 0.0, 1.0]), ''
    if msg.linear_acceleration_covariance[0] == -1.0:
        return None, 'the Imu reports neither orientation nor acceleration'
    a = msg.linear_acceleration
    acc = np.array([a.x, a.y, a.z], dtype=np.float64)
    if not np.all(np.isfinite(acc)):
        raise ValueError(f'Imu linear_acceleration is not finite: {acc.tolist()}')
    g = float(np.linalg.norm(acc))
    if abs(g / GRAVITY_MPS2 - 1.0) > MAX_ACCEL_DEVIATION:
        return None, (f'the Imu accelerates ({g:.2f} m/s^2, not about 1 g): its gravity '
                      'tells no up')
    return acc / g, ''


class Gravity:
    """
    Recent IMU samples of one node, and the up direction in a camera's axes at an image stamp.

    :param frames: the node's TF buffer (the IMU mount)
    :param tolerance_s: a sample must be this close to the image stamp
    :param base_frame: the node's ``base_frame`` ('' without one)
    """

    def __init__(self, frames: Frames, tolerance_s: float, base_frame: str) -> None:
        self._frames = frames
        self._tol_ns = int(tolerance_s * 1e9)
        self._base = strip_frame(base_frame)
        self._lock = threading.Lock()
        self._samples: Deque[Tuple[int, str, Optional[np.ndarray], str]] = \
            deque(maxlen=BUFFER_SAMPLES)
        self._used, self._missed, self._why = 0, 0, ''

    def add(self, msg: Imu) -> None:
        """Buffer one message. :raises ValueError: when it is malformed (nothing is kept)."""
        up, why = imu_up(msg)
        frame = strip_frame(msg.header.frame_id)
        if not frame:
            raise ValueError('the Imu message has no frame_id: its mount cannot be known')
        stamp = stamp_to_ns(msg.header.stamp)
        with self._lock:
            self._samples.append((stamp, frame, up, why))

    def up_in_camera(self, image_frame: str, stamp_ns: int,
                     T_base_cam: Optional[np.ndarray]) -> Tuple[Optional[np.ndarray], str]:
        """
        Return the up direction in the camera's axes at an image stamp.

        :param image_frame: the image's frame_id (the camera's optical frame)
        :param T_base_cam: the camera mount (None without ``base_frame``)
        :return: ``(unit up, '')``, or ``(None, why)``
        """
        with self._lock:
            near = min(self._samples, key=lambda s: abs(s[0] - stamp_ns), default=None)
        if near is None or abs(near[0] - stamp_ns) > self._tol_ns:
            up, why = None, f'no Imu sample within {self._tol_ns * 1e-9:.3f} s of the image'
        elif near[2] is None:
            up, why = None, near[3]
        else:
            R, why = self._mount(near[1], strip_frame(image_frame), stamp_ns, T_base_cam)
            up = None if R is None else R @ near[2]
        with self._lock:
            self._used += up is not None
            self._missed += up is None
            self._why = why or self._why
        return up, why

    def diagnostics(self) -> Dict[str, str]:
        """Key-values for ``/diagnostics``: frames given an up, frames not, the last reason."""
        with self._lock:
            values = {'imu_up_frames': str(self._used), 'imu_missed_frames': str(self._missed)}
            if self._why:
                values['imu_note'] = self._why
        return values

    def _mount(self, imu_frame: str, cam_frame: str, stamp_ns: int,
               T_base_cam: Optional[np.ndarray]) -> Tuple[Optional[np.ndarray], str]:
        """Rotation from the IMU's axes into the camera's, or ``(None, why)``."""
        if imu_frame == cam_frame:
            return np.eye(3), ''
        if imu_frame == self._base and T_base_cam is not None:
            return T_base_cam[:3, :3].T, ''
        try:
            return self._frames.lookup(cam_frame, imu_frame, stamp_ns)[:3, :3], ''
        except TransformError as e:
            return None, f'waiting for the Imu mount {cam_frame} -> {imu_frame} on TF: {e}'
