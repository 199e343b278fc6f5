# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
SE(3) poses, quaternions, ROS pose conversions and pose-error metrics.

Conventions are in ``docs/conventions.md``: poses are world-to-camera ``T_cw`` 4x4 float64
matrices with OpenCV camera axes; quaternions are ``(w, x, y, z)`` in the core and
``(x, y, z, w)`` only at the ROS boundary.
"""

import sys
from typing import Dict, Iterable, Sequence, Tuple

import numpy as np


def quat_to_rotmat(q_wxyz):
    """
    Rotation matrix of ``(w, x, y, z)`` quaternions, normalised here.

    A torch tensor ``[..., 4]`` gives ``[..., 3, 3]`` in its dtype, differentiably, with the
    norm clamped at 1e-12 (a Gaussian's quaternion may pass near zero during training); anything
    else is one quaternion, read as float64, and gives a ``[3, 3]`` array.

    :raises ValueError: when a single (non-tensor) quaternion is not finite or has zero norm
    """
    # A tensor can only exist once torch is loaded: looking it up instead of importing it keeps
    # this module (used by the dataset readers and the ROS tools) free of the torch import.
    torch = sys.modules.get('torch')
    is_tensor = torch is not None and isinstance(q_wxyz, torch.Tensor)
    if is_tensor:
        q = q_wxyz / q_wxyz.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        w, x, y, z = q.unbind(-1)
    else:
        q = np.asarray(q_wxyz, dtype=np.float64)
        n = np.linalg.norm(q)
        if not np.isfinite(n) or n < 1e-12:
            raise ValueError(f'quaternion {q.tolist()} is not finite or has zero norm')
        w, x, y, z = q / n
    m = [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
         2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
         2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]
    if is_tensor:
        return torch.stack(m, dim=-1).reshape(q.shape[:-1] + (3, 3))
    return np.array(m).reshape(3, 3)


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Return the unit ``(w, x, y, z)`` quaternion (``w >= 0``) of a rotation (Shepperd)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def project_to_so3(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (Frobenius norm) via an SVD; fixes slightly scaled dataset poses."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def make_pose(R: np.ndarray, t: Sequence[float]) -> np.ndarray:
    """4x4 pose from a 3x3 rotation and a translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    R, t = T[:3, :3], T[:3, 3]
    return make_pose(R.T, -R.T @ t)


def camera_center(T_cw: np.ndarray) -> np.ndarray:
    """Camera centre in world coordinates, ``-R^T t``."""
    return -T_cw[:3, :3].T @ T_cw[:3, 3]


def skew(v: Sequence[float]) -> np.ndarray:
    """Cross-product matrix ``[v]_x``."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(w: Sequence[float]) -> np.ndarray:
    """Rodrigues' formula: rotation matrix of an axis-angle vector (radians)."""
    w = np.asarray(w, dtype=np.float64)
    theta = np.linalg.norm(w)
    if theta < 1e-12:
        return np.eye(3) + skew(w)
    k = skew(w / theta)
    return np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * (k @ k)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis times angle, radians) of a rotation matrix; inverse of so3_exp."""
    R = np.asarray(R, dtype=np.float64)
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    w = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    sin = np.linalg.norm(w)
    angle = np.arctan2(sin, cos)     # accurate at small angles, where arccos is not
    if sin < 1e-12 and cos > 0:
        return w
    if np.pi - angle < 1e-6:         # near pi: axis from the symmetric part
        M = 0.5 * (R + np.eye(3))
        axis = M[:, int(np.argmax(np.diag(M)))]
        return angle * axis / np.linalg.norm(axis)
    return w * (angle / sin)


def interpolate_pose(T_a: np.ndarray, T_b: np.ndarray, s: float) -> np.ndarray:
    """
    Pose a fraction ``s`` of the way from ``T_a`` to ``T_b``.

    Translation is interpolated linearly, rotation along the shortest geodesic (slerp).

    :param T_a: pose at ``s = 0``.
    :param T_b: pose at ``s = 1``.
    :param s: fraction (in ``[0, 1]`` for interpolation).
    :return: the interpolated 4x4 pose.
    """
    R_a, R_b = T_a[:3, :3], T_b[:3, :3]
    R = so3_exp(s * so3_log(R_b @ R_a.T)) @ R_a
    return make_pose(R, (1.0 - s) * T_a[:3, 3] + s * T_b[:3, 3])


def rotation_angle_deg(R: np.ndarray) -> float:
    """Rotation angle of ``R`` in degrees, robust near 0 and 180 degrees."""
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    s = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    return float(np.degrees(np.arctan2(s, c)))


def pose_error(T_cw_est: np.ndarray, T_cw_gt: np.ndarray) -> Tuple[float, float]:
    """Camera-centre distance in cm and rotation angle error in degrees."""
    dt = np.linalg.norm(camera_center(T_cw_est) - camera_center(T_cw_gt)) * 100.0
    dr = rotation_angle_deg(T_cw_est[:3, :3] @ T_cw_gt[:3, :3].T)
    return float(dt), dr


DEFAULT_THRESHOLDS = ((5.0, 5.0), (2.0, 2.0), (10.0, 10.0))


def recall(t_err_cm: Iterable[float], r_err_deg: Iterable[float],
           thresholds: Sequence[Tuple[float, float]] = DEFAULT_THRESHOLDS) -> Dict[str, float]:
    """
    Fraction of queries within each ``(cm, deg)`` threshold.

    A failed query is passed as ``inf`` errors, so it counts as a failure, never as missing.
    Keys read ``'5cm5deg'``.
    """
    t = np.asarray(list(t_err_cm), dtype=np.float64)
    r = np.asarray(list(r_err_deg), dtype=np.float64)
    out = {}
    for tc, rd in thresholds:
        key = f'{tc:g}cm{rd:g}deg'
        out[key] = float(np.mean((t <= tc) & (r <= rd))) if t.size else 0.0
    return out


def pose_to_ros(T_cw: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """ROS ``(position, quaternion_xyzw)`` of the camera in the map frame, from ``T_cw``."""
    T_wc = invert_pose(T_cw)
    w, x, y, z = rotmat_to_quat(T_wc[:3, :3])
    return T_wc[:3, 3].copy(), np.array([x, y, z, w])


def pose_from_ros(position: Sequence[float], quat_xyzw: Sequence[float],
                  unit_tol: float = 1e-3) -> np.ndarray:
    """
    ``T_cw`` from a ROS camera pose in the map frame.

    :raises ValueError: when a value is not finite or the quaternion is not unit within
        ``unit_tol`` (a sign of a corrupted or mis-ordered message).
    """
    p = np.asarray(position, dtype=np.float64)
    q = np.asarray(quat_xyzw, dtype=np.float64)
    if p.shape != (3,) or q.shape != (4,):
        raise ValueError('a pose needs a 3-vector position and a 4-vector quaternion')
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise ValueError('pose contains NaN or infinite values')
    n = np.linalg.norm(q)
    if abs(n - 1.0) > unit_tol:
        raise ValueError(f'quaternion norm is {n:.6f}, expected 1')
    R_wc = quat_to_rotmat([q[3], q[0], q[1], q[2]])
    return invert_pose(make_pose(R_wc, p))
