# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Pinhole camera with OpenCV distortion: projection, unprojection, scaling, undistortion.

Pixel centres are at integer + 0.5 (``docs/conventions.md``). A map records the field of view
and aspect ratio of its training cameras (:func:`camera_record`); :func:`camera_mismatch` says
how a query camera differs from them.
"""

from dataclasses import dataclass, field
import functools
import math
from typing import Any, Dict, Iterable, Mapping, Optional, Tuple

import cv2
import numpy as np

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


@dataclass(frozen=True)
class Camera:
    """
    Intrinsics of one image.

    :param width: image width in pixels.
    :param height: image height in pixels.
    :param K: 3x3 intrinsic matrix (pixel centres at +0.5).
    :param dist: OpenCV distortion coefficients ``(k1, k2, p1, p2[, k3, ...])``; empty if none.
    """

    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self):
        K = np.asarray(self.K, dtype=np.float64)
        dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f'invalid intrinsic matrix {K.tolist()}')
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f'invalid image size {self.width}x{self.height}')
        if dist.size not in (0, 4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
            raise ValueError(f'invalid distortion coefficients {dist.tolist()}')
        object.__setattr__(self, 'K', K)
        object.__setattr__(self, 'dist', dist)
        object.__setattr__(self, 'width', int(self.width))
        object.__setattr__(self, 'height', int(self.height))

    def __eq__(self, other: object) -> bool:
        # The generated field-wise __eq__ would compare arrays element-wise and fail.
        if not isinstance(other, Camera):
            return NotImplemented
        return (self.size == other.size and np.array_equal(self.K, other.K)
                and np.array_equal(self.dist, other.dist))

    def __hash__(self) -> int:
        return hash((self.width, self.height, self.K.tobytes(), self.dist.tobytes()))

    @classmethod
    def pinhole(cls, width: int, height: int, fx: float, fy: float, cx: float,
                cy: float) -> 'Camera':
        """Undistorted camera from focal lengths and principal point."""
        return cls(width, height, np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]))

    @property
    def size(self) -> Tuple[int, int]:
        """``(width, height)``."""
        return self.width, self.height

    @property
    def fov_deg(self) -> Tuple[float, float]:
        """
        Horizontal and vertical field of view of the pinhole ``K``, degrees.

        Measured from the principal point to both image borders, so an off-centre principal
        point is accounted for; distortion is ignored.
        """
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        fov_x = math.atan2(cx, fx) + math.atan2(self.width - cx, fx)
        fov_y = math.atan2(cy, fy) + math.atan2(self.height - cy, fy)
        return math.degrees(fov_x), math.degrees(fov_y)

    @property
    def has_distortion(self) -> bool:
        """Whether any distortion coefficient is non-zero."""
        return bool(self.dist.size and np.any(self.dist != 0))

    def scaled(self, width: int, height: int) -> 'Camera':
        """Return the same camera for an image resized to ``width`` x ``height``."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0] *= sx
        K[1] *= sy
        return Camera(width, height, K, self.dist)

    def project(self, X_cam: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """
        Project camera-frame points ``[N, 3]`` to pixels ``[N, 2]`` (with distortion).

        :return: ``(uv, valid)`` where ``valid`` marks points in front of the camera.
        """
        X = np.asarray(X_cam, dtype=np.float64).reshape(-1, 3)
        valid = X[:, 2] > 1e-9
        z = np.where(valid, X[:, 2], 1.0)
        xn = X[:, :2] / z[:, None]
        if self.has_distortion:
            pts = np.concatenate([xn, np.ones((len(xn), 1))], 1)
            uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist)
            return uv.reshape(-1, 2), valid
        uv = xn * np.array([self.K[0, 0], self.K[1, 1]]) + self.K[:2, 2]
        return uv, valid

    def unproject(self, uv: np.ndarray, depth: Optional[np.ndarray] = None) -> np.ndarray:
        """
        Back-project pixels ``[N, 2]`` to camera-frame points (depth = camera z).

        Without ``depth`` the rays are returned with ``z = 1``.
        """
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if self.has_distortion:
            # OpenCV's default 5 iterations leave errors of ~0.1 px at strongly distorted
            # image corners; iterate to convergence instead.
            xn = cv2.undistortPoints(uv[:, None], self.K, self.dist,
                                     criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)
        else:
            xn = (uv - self.K[:2, 2]) / np.array([self.K[0, 0], self.K[1, 1]])
        rays = np.concatenate([xn, np.ones((len(xn), 1))], 1)
        if depth is None:
            return rays
        return rays * np.asarray(depth, dtype=np.float64).reshape(-1, 1)

    def undistorted(self) -> 'Camera':
        """Return the pinhole camera that :meth:`undistort_image` produces (same ``K``)."""
        return Camera(self.width, self.height, self.K)

    def undistort_image(self, image: np.ndarray) -> np.ndarray:
        """Remove lens distortion, keeping ``K`` (returns the input if there is none)."""
        if not self.has_distortion:
            return image
        map_x, map_y = _undistort_maps(self.width, self.height, self.K.tobytes(),
                                       self.dist.tobytes())
        return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR)


@functools.lru_cache(maxsize=4)
def _undistort_maps(width: int, height: int, K_bytes: bytes, dist_bytes: bytes
                    ) -> Tuple[np.ndarray, np.ndarray]:
    """
    Remap tables of :meth:`Camera.undistort_image`, computed once per camera (a video's frames).

    ``cv2.undistort`` builds the same tables on every call; they depend on the camera only.
    """
    K_cv = np.frombuffer(K_bytes, dtype=np.float64).reshape(3, 3).copy()
    # OpenCV's remap puts pixel centres at integers: shift the principal point by -0.5.
    K_cv[:2, 2] -= 0.5
    dist = np.frombuffer(dist_bytes, dtype=np.float64)
    return cv2.initUndistortRectifyMap(K_cv, dist, None, K_cv, (width, height), cv2.CV_16SC2)


#: Quantities compared by :func:`camera_mismatch`: record key -> words for a message.
_RECORD_KEYS = {'fov_x_deg': 'horizontal field of view', 'fov_y_deg': 'vertical field of view',
                'aspect': 'aspect ratio'}


def _summary_values(camera: Camera) -> Dict[str, float]:
    fov_x, fov_y = camera.fov_deg
    return {'fov_x_deg': fov_x, 'fov_y_deg': fov_y, 'aspect': camera.width / camera.height}


def camera_record(cameras: Iterable[Camera]) -> Dict[str, Any]:
    """
    Summary of a map's training cameras, stored in the map's metadata (key ``cameras``).

    :param cameras: the training cameras (at least one).
    :return: ``{'count': n, 'sizes': [[w, h], ...] (distinct, at most 8),
        'fov_x_deg': [min, max], 'fov_y_deg': [min, max], 'aspect': [min, max]}``.
    :raises ValueError: when ``cameras`` is empty.
    """
    cams = list(cameras)
    if not cams:
        raise ValueError('no training cameras to summarise')
    values = [_summary_values(c) for c in cams]
    sizes = sorted({c.size for c in cams})[:8]
    out: Dict[str, Any] = {'count': len(cams), 'sizes': [list(s) for s in sizes]}
    for key in _RECORD_KEYS:
        out[key] = [min(v[key] for v in values), max(v[key] for v in values)]
    return out


def camera_mismatch(camera: Camera, record: Optional[Mapping[str, Any]],
                    tolerance: float) -> str:
    """
    How a query camera differs from a map's training cameras, in words ('' when it does not).

    A quantity (horizontal / vertical field of view, aspect ratio) differs when it lies
    outside the training range widened by the fraction ``tolerance`` on both sides. Wrong
    intrinsics (another resolution's ``K``, a zoomed or cropped image) are the usual cause of
    wild poses, so the node reports this.

    :param camera: the query camera.
    :param record: :func:`camera_record` of the map, or None (nothing to compare: '').
    :param tolerance: allowed relative difference, e.g. 0.1 for 10 %.
    :return: a message naming each quantity that differs, or ''.
    """
    if not record or not all(key in record for key in _RECORD_KEYS):
        return ''
    values = _summary_values(camera)
    issues = []
    for key, words in _RECORD_KEYS.items():
        lo, hi = (float(v) for v in record[key])
        if values[key] < lo * (1.0 - tolerance) or values[key] > hi * (1.0 + tolerance):
            unit = ' deg' if key.endswith('_deg') else ''
            span = f'{lo:.2f}{unit}' if math.isclose(lo, hi, rel_tol=1e-3) else \
                f'{lo:.2f}-{hi:.2f}{unit}'
            issues.append(f'{words} {values[key]:.2f}{unit} (map: {span})')
    if not issues:
        return ''
    return (f"camera differs from the map's training cameras by more than "
            f'{100 * tolerance:.0f} %: ' + ', '.join(issues) +
            ' (check that CameraInfo belongs to these images and their resolution)')
