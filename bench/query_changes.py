# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Changed copies of query images for benchmarks: turned cameras and changed appearance.

A change maps ``(image, frame)`` to the image and frame a benchmark localizes instead:

- ``roll:DEG``: the camera turned by ``DEG`` about its optical axis; the image is warped by
  ``K Rz K^-1`` about the principal point and the true pose turned with it, so the error is
  measured against the rolled camera;
- appearance (the pose is unchanged): ``dark`` (x0.4), ``bright`` (x1.8, clipped),
  ``gamma`` (2.2), ``blur`` (9 px motion blur), ``noise`` (Gaussian, sigma 12 levels),
  ``jpeg`` (quality 10), ``occluder`` (a dark rectangle over a third of the width and most of
  the height, left of centre: a person in front).

``none`` leaves the query as it is.
"""

import dataclasses

import cv2
from liteloc_ros.geometry import make_pose
from liteloc_ros.localization.upright import rz, turn_image
import numpy as np

APPEARANCE = ('dark', 'bright', 'gamma', 'blur', 'noise', 'jpeg', 'occluder')


def check(change: str) -> str:
    """Return ``change`` when it names a change, else exit with the list."""
    if change == 'none' or change in APPEARANCE:
        return change
    if change.startswith('roll:'):
        try:
            float(change[5:])
            return change
        except ValueError:
            pass
    raise SystemExit(f'unknown query change {change!r}: none, roll:DEG or one of {APPEARANCE}')


def apply(change: str, image: np.ndarray, frame, index: int = 0):
    """
    Return ``(image, frame)`` as changed by ``change``.

    :param index: query index, the seed of the noise (reproducible per query)
    """
    if change == 'none':
        return image, frame
    if change.startswith('roll:'):
        a = float(change[5:])
        turned = turn_image(image, frame.camera, a)
        return turned, dataclasses.replace(frame, T_cw=make_pose(rz(a), np.zeros(3)) @
                                           frame.T_cw)
    return _appearance(change, image, index), frame


def _appearance(change: str, image: np.ndarray, index: int) -> np.ndarray:
    x = image.astype(np.float32)
    if change == 'dark':
        x = x * 0.4
    elif change == 'bright':
        x = x * 1.8
    elif change == 'gamma':
        x = 255.0 * (x / 255.0) ** 2.2
    elif change == 'blur':
        k = np.zeros((9, 9), np.float32)
        k[4] = 1.0 / 9
        x = cv2.filter2D(x, -1, k)
    elif change == 'noise':
        x = x + np.random.default_rng(index).normal(0.0, 12.0, x.shape)
    elif change == 'jpeg':
        ok, buf = cv2.imencode('.jpg', image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 10])
        return np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    elif change == 'occluder':
        h, w = image.shape[:2]
        x = x.copy()
        x[h // 6:, w // 6: w // 6 + w // 3] = 30.0
    return np.clip(x, 0, 255).astype(np.uint8)
