# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
A query image made ready for matching: checked, undistorted, resized, turned, described.

Every stage works in the "working" camera: the input camera undistorted and scaled to the
map's descriptor input size (:class:`~liteloc_ros.localization.results.QueryFeatures`).
"""

import time
from typing import Tuple

import cv2
import numpy as np
import torch

from . import profiling
from .dense_view import cell_texture
from .results import QueryFeatures
from .upright import turn_image
from ..camera import Camera
from ..networks.features import DescriptorExtractor


def check_inputs(image: np.ndarray, camera: Camera) -> None:
    """
    Check an image and its camera.

    :raises ValueError: unless ``image`` is an RGB uint8 ``[H, W, 3]`` array the size of the
        :class:`~liteloc_ros.camera.Camera` ``camera``
    """
    if not isinstance(camera, Camera):
        raise ValueError(f'camera must be a liteloc_ros.camera.Camera, got {type(camera)}')
    if not isinstance(image, np.ndarray):
        raise ValueError(f'image must be a numpy array, got {type(image)}')
    if image.dtype != np.uint8:
        raise ValueError(f'image must be uint8, got {image.dtype}')
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f'image must be RGB [H, W, 3], got shape {image.shape}')
    if image.shape[:2] != (camera.height, camera.width):
        raise ValueError(f'image is {image.shape[1]}x{image.shape[0]} but the camera is '
                         f'{camera.width}x{camera.height}')


def working_view(image: np.ndarray, camera: Camera,
                 extractor: DescriptorExtractor) -> Tuple[np.ndarray, Camera]:
    """Return the image undistorted and resized to the extractor's input, and its camera."""
    if camera.has_distortion:
        image = camera.undistort_image(image)
        camera = camera.undistorted()
    W, H = extractor.input_size(camera.width, camera.height)
    if (W, H) != (camera.width, camera.height):
        interp = cv2.INTER_AREA if W * H < camera.width * camera.height else cv2.INTER_LINEAR
        image = cv2.resize(image, (W, H), interpolation=interp)
        camera = camera.scaled(W, H)
    return np.ascontiguousarray(image), camera


def describe_working(extractor: DescriptorExtractor, image_w: np.ndarray, cam_w: Camera,
                     turn_deg: float, t0: float, max_keypoints: int = 0,
                     texture: bool = False) -> QueryFeatures:
    """
    Describe a working image turned by ``turn_deg`` about the optical axis.

    :param t0: ``time.perf_counter()`` the query started at (for ``seconds``)
    :param max_keypoints: most XFeat keypoints, detected when first used (0: none)
    :param texture: also measure each cell's texture (for ``dense.min_texture``)
    :return: the features, with the unturned working image
    """
    with torch.inference_mode(), profiling.stage('descriptors'):
        turned = turn_image(image_w, cam_w, turn_deg) if turn_deg else image_w
        lazy = None
        if max_keypoints:
            desc, _, lazy = extractor.describe_sparse(turned, max_keypoints)
        else:
            desc, _ = extractor.describe(turned)                      # [D, h, w]
        spread = cell_texture(turned, tuple(desc.shape[1:])) if texture else None
    return QueryFeatures(cam_w, desc, time.perf_counter() - t0, float(turn_deg), lazy,
                         image_w, spread)
