# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
ROS-free decoding of image and camera messages: ``sensor_msgs`` Image, CompressedImage, CameraInfo.

The functions read only the messages' fields, so they take rclpy messages (the node, through
:mod:`liteloc_ros.ros.convert`) and rosbags' plain messages (the bag mapper) alike. Every
function validates its input and raises :class:`ValueError` with a human-readable reason.

Pixel convention: ROS ``CameraInfo`` intrinsics follow OpenCV (pixel centres at integers), the
core follows COLMAP (pixel centres at integer + 0.5, ``docs/conventions.md``), so the principal
point moves by half a pixel across this boundary: ``cx_core = cx_ros + 0.5``.
"""

from typing import Any

import cv2
import numpy as np

from .camera import Camera

#: Supported 8-bit image encodings: channel count and the channel order's name.
ENCODINGS = {
    'rgb8': 3,
    'bgr8': 3,
    'mono8': 1,
    'rgba8': 4,
    'bgra8': 4,
}

#: ``CameraInfo.distortion_model`` names and the OpenCV coefficient counts they may carry
#: (``plumb_bob`` is ``k1, k2, p1, p2, k3``; ``rational_polynomial`` adds ``k4, k5, k6``).
DISTORTION_MODELS = {
    'plumb_bob': (0, 4, 5),
    'rational_polynomial': (0, 8),
}

#: ``CompressedImage.format`` codecs this node decodes, as image_transport's ``compressed``
#: plugin names them (``'jpeg'``, ``'png'``, or e.g. ``'rgb8; jpeg compressed bgr8'``).
COMPRESSED_CODECS = ('jpeg', 'png')


#: REP 118 depth encodings and the metres per stored unit.
DEPTH_ENCODINGS = {'16uc1': 0.001, 'mono16': 0.001, '32fc1': 1.0}


def depth_to_metres(msg: Any) -> np.ndarray:
    """
    Float32 ``[H, W]`` depth in metres of a REP 118 depth image, 0 where invalid.

    :param msg: ``sensor_msgs/Image`` with encoding ``16UC1`` (millimetres, 0 = invalid) or
        ``32FC1`` (metres, NaN / infinite / non-positive = invalid); either byte order.
    :return: the depth, a fresh array.
    :raises ValueError: another encoding, zero size, or data that does not fit the size.
    """
    encoding = msg.encoding.strip().lower()
    if encoding not in DEPTH_ENCODINGS:
        raise ValueError(f"unsupported depth encoding '{msg.encoding}' (supported: 16UC1 "
                         'millimetres, 32FC1 metres)')
    dtype = np.dtype(np.uint16 if encoding != '32fc1' else np.float32)
    dtype = dtype.newbyteorder('>' if msg.is_bigendian else '<')
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    row = width * dtype.itemsize
    if height <= 0 or width <= 0 or step < row:
        raise ValueError(f'depth image of {width}x{height} with step {step} is malformed')
    data = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    if data.size != step * height:
        raise ValueError(f'depth data has {data.size} bytes, expected step * height = '
                         f'{step * height}')
    raw = data.reshape(height, step)[:, :row].copy().view(dtype).reshape(height, width)
    depth = raw.astype(np.float32) * np.float32(DEPTH_ENCODINGS[encoding])
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def image_to_rgb(msg: Any) -> np.ndarray:
    """
    RGB ``uint8 [H, W, 3]`` array of an 8-bit image message (a fresh, contiguous copy).

    Row padding (``step`` larger than ``width * channels``) is skipped; ``is_bigendian`` does
    not matter for 8-bit data.

    :param msg: ``sensor_msgs/Image`` in one of :data:`ENCODINGS`.
    :return: the image as RGB; ``mono8`` is replicated into three channels.
    :raises ValueError: unsupported encoding, zero size, a ``step`` shorter than a row, or
        data whose length is not ``step * height``.
    """
    encoding = msg.encoding.strip().lower()
    if encoding not in ENCODINGS:
        raise ValueError(f"unsupported image encoding '{msg.encoding}' "
                         f"(supported: {', '.join(ENCODINGS)})")
    channels = ENCODINGS[encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height <= 0 or width <= 0:
        raise ValueError(f'empty image ({width}x{height})')
    row = width * channels
    if step < row:
        raise ValueError(f'image step {step} is shorter than a row of {row} bytes '
                         f'({width} px x {channels} channels)')
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if data.size != step * height:
        raise ValueError(f'image data has {data.size} bytes, expected step * height = '
                         f'{step} * {height} = {step * height}')
    pixels = data.reshape(height, step)[:, :row].reshape(height, width, channels)
    if encoding == 'mono8':
        return np.repeat(pixels, 3, axis=2)
    if encoding.startswith('bgr'):
        return np.ascontiguousarray(pixels[:, :, 2::-1])
    return np.ascontiguousarray(pixels[:, :, :3])


def compressed_to_rgb(msg: Any) -> np.ndarray:
    """
    RGB ``uint8 [H, W, 3]`` array of a JPEG or PNG ``CompressedImage``, decoded with OpenCV.

    :param msg: ``sensor_msgs/CompressedImage`` of image_transport's ``compressed``
        transport; an empty ``format`` is accepted (the payload's magic bytes decide).
    :return: the image; grey images are replicated into three channels, alpha is dropped,
        16-bit PNGs are rejected.
    :raises ValueError: another codec (e.g. ``compressedDepth``), an empty or corrupt
        payload, or a decoded image that is not 8-bit.
    """
    fmt = msg.format.strip().lower()
    if 'compresseddepth' in fmt or (fmt and not any(c in fmt for c in COMPRESSED_CODECS)
                                    and 'jpg' not in fmt):
        raise ValueError(f"unsupported compressed image format '{msg.format}' "
                         f"(supported: {', '.join(COMPRESSED_CODECS)})")
    data = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    if data.size == 0:
        raise ValueError('compressed image has no data')
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None or image.size == 0:
        raise ValueError(f'corrupt compressed image: {data.size} bytes that OpenCV cannot '
                         f"decode (format '{msg.format}')")
    if image.dtype != np.uint8:
        raise ValueError(f'compressed image decodes to {image.dtype}, expected 8-bit')
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.shape[2] == 4:
        image = image[:, :, :3]
    return np.ascontiguousarray(image[:, :, ::-1])      # OpenCV decodes to BGR


def camera_from_info(msg: Any) -> Camera:
    """
    :class:`Camera` (core pixel convention) of the images described by a ``CameraInfo``.

    Binning and region of interest are applied as ``image_geometry`` does: the ROI offset is
    subtracted from the principal point, then the intrinsics are divided by the binning.

    :param msg: ``sensor_msgs/CameraInfo`` with model ``plumb_bob`` or ``rational_polynomial``
        (or an empty model with no or all-zero coefficients).
    :return: the camera, with OpenCV distortion coefficients in ``dist``.
    :raises ValueError: uncalibrated (zero) ``K``, an unsupported distortion model, or a
        coefficient count that does not fit the model.
    """
    K = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.all(np.isfinite(K)):
        raise ValueError('CameraInfo is uncalibrated or invalid (K has no positive focal '
                         'lengths)')
    d = np.asarray(msg.d, dtype=np.float64)
    model = msg.distortion_model.strip()
    if model in DISTORTION_MODELS:
        sizes = DISTORTION_MODELS[model]
        if d.size not in sizes:
            raise ValueError(f"distortion model '{model}' with {d.size} coefficients "
                             f'(expected {sizes[-1]})')
    elif model in ('', 'none'):
        if np.any(d != 0):
            raise ValueError('distortion coefficients given without a distortion model')
        d = np.zeros(0)
    else:
        raise ValueError(f"unsupported distortion model '{model}' "
                         f"(supported: {', '.join(DISTORTION_MODELS)})")
    K_core = K.copy()
    K_core[:2, 2] += 0.5    # OpenCV/ROS pixel centres -> core (+0.5) convention
    width, height = int(msg.width), int(msg.height)
    roi = msg.roi
    if roi.width > 0 and roi.height > 0 and (roi.width, roi.height) != (width, height):
        K_core[0, 2] -= roi.x_offset
        K_core[1, 2] -= roi.y_offset
        width, height = int(roi.width), int(roi.height)
    bx, by = max(int(msg.binning_x), 1), max(int(msg.binning_y), 1)
    K_core[0] /= bx
    K_core[1] /= by
    K_core[2] = (0.0, 0.0, 1.0)
    return Camera(width // bx, height // by, K_core, d)
