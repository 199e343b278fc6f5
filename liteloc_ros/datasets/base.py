# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Common dataset form (:class:`Frame`, :class:`Dataset`) and the file helpers the readers share.

Every reader turns its layout into the same form: one :class:`Frame` per image with its
:class:`~liteloc_ros.camera.Camera`, an exactly orthonormal world-to-camera pose ``T_cw`` and a
split (``'train'`` or ``'test'``). Conventions are in ``docs/conventions.md``; format detection
and dispatch to the readers are in :mod:`.loader`.
"""

from dataclasses import dataclass
import logging
from pathlib import Path
import re
from typing import List, Optional, Sequence, Tuple, Union

import cv2
import numpy as np

from ..camera import Camera
from ..geometry import invert_pose, make_pose, project_to_so3

logger = logging.getLogger(__name__)

SPLITS = ('train', 'test')
IMAGE_EXTENSIONS = ('.png', '.jpg', '.jpeg', '.JPG', '.JPEG', '.PNG')

PathLike = Union[str, Path]


class DatasetError(ValueError):
    """A dataset file is missing or malformed; the message names the file (and line)."""


@dataclass(eq=False)
class Frame:
    """
    One image of a dataset.

    :param name: unique id inside the dataset, e.g. ``'seq-01/frame-000000'``.
    :param image_path: colour image file.
    :param camera: intrinsics of the colour image.
    :param T_cw: 4x4 float64 world-to-camera pose, rotation exactly orthonormal.
    :param split: ``'train'`` or ``'test'``.
    :param depth_path: depth image file, if any.
    :param depth_camera: intrinsics of the depth image when it is not registered to colour;
        ``None`` means the depth image shares :attr:`camera` (registered).
    :param depth_scale: metres per stored depth unit.
    :param T_color_depth: 4x4 transform from the depth camera into the colour camera when
        they are apart (a robot's separate depth sensor); ``None``: the same optical frame.
    """

    name: str
    image_path: Path
    camera: Camera
    T_cw: np.ndarray
    split: str
    depth_path: Optional[Path] = None
    depth_camera: Optional[Camera] = None
    depth_scale: float = 0.001
    T_color_depth: Optional[np.ndarray] = None

    def __post_init__(self):
        self.image_path = Path(self.image_path)
        if self.depth_path is not None:
            self.depth_path = Path(self.depth_path)
        self.T_cw = np.asarray(self.T_cw, dtype=np.float64)
        if self.T_cw.shape != (4, 4) or not np.all(np.isfinite(self.T_cw)):
            raise ValueError(f'frame {self.name}: T_cw must be a finite 4x4 matrix')
        if self.T_color_depth is not None:
            self.T_color_depth = np.asarray(self.T_color_depth, dtype=np.float64)
            if self.T_color_depth.shape != (4, 4) or not np.all(np.isfinite(self.T_color_depth)):
                raise ValueError(f'frame {self.name}: T_color_depth must be a finite 4x4 matrix')
        if self.split not in SPLITS:
            raise ValueError(f'frame {self.name}: split {self.split!r} is not one of {SPLITS}')


@dataclass(eq=False)
class Dataset:
    """
    A scene: its frames and, when the model has them, SfM points.

    :param root: directory the dataset was read from.
    :param format: one of :data:`liteloc_ros.datasets.FORMATS`, or ``'rosbag'`` for frames
        read from a bag (:mod:`.rosbag`).
    :param frames: all frames, in file order.
    :param points3d: ``[N, 3]`` float64 SfM points, or ``None``.
    """

    root: Path
    format: str  # noqa: A003 (name fixed by docs/design.md)
    frames: List[Frame]
    points3d: Optional[np.ndarray] = None

    def split(self, name: str) -> List[Frame]:
        """
        Frames of one split.

        :param name: ``'train'`` or ``'test'``.
        :return: the frames of that split, in dataset order.
        """
        if name not in SPLITS:
            raise ValueError(f'unknown split {name!r}, expected one of {SPLITS}')
        return [f for f in self.frames if f.split == name]

    def __len__(self) -> int:
        return len(self.frames)


def read_image(path: PathLike) -> np.ndarray:
    """
    Read a colour image.

    :param path: image file (any format OpenCV reads).
    :return: RGB uint8 ``[H, W, 3]``.
    :raises DatasetError: when the file is missing or cannot be decoded.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f'{path}: image file not found')
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f'{path}: cannot decode image')
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth(frame: Frame) -> Optional[np.ndarray]:
    """
    Read the depth image of a frame.

    :param frame: the frame; its ``depth_scale`` converts stored units to metres.
    :return: float32 ``[H, W]`` metres with 0 = invalid, or ``None`` when the frame has no
        depth.
    :raises DatasetError: when the depth file is missing, undecodable or not single-channel.
    """
    if frame.depth_path is None:
        return None
    path = frame.depth_path
    if not path.is_file():
        raise DatasetError(f'{path}: depth file not found')
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetError(f'{path}: cannot decode depth image')
    if raw.ndim != 2:
        raise DatasetError(f'{path}: depth image must have one channel, got shape {raw.shape}')
    depth = raw.astype(np.float32) * np.float32(frame.depth_scale)
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def image_size(path: PathLike) -> Tuple[int, int]:
    """
    ``(width, height)`` of an image file.

    :raises DatasetError: when the image cannot be read.
    """
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f'{path}: cannot read image to get its size')
    return int(img.shape[1]), int(img.shape[0])


def find_with_extension(stem: Path) -> Optional[Path]:
    """Return ``stem`` itself or ``stem`` plus a known image extension, if one exists."""
    if stem.is_file():
        return stem
    for ext in IMAGE_EXTENSIONS:
        p = stem.with_name(stem.name + ext)
        if p.is_file():
            return p
    return None


def read_lines(path: Path) -> List[str]:
    """
    Lines of a text file, without line endings.

    :raises DatasetError: when the file is missing or not UTF-8 text.
    """
    if not path.is_file():
        raise DatasetError(f'{path}: file not found')
    try:
        return path.read_text(encoding='utf-8').splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f'{path}: cannot read ({e})') from e


_WRAPPED = re.compile(r'^np\.float(?:32|64)\((.*)\)$')


class NumberParser:
    """
    Parse numeric tokens of one file, naming ``file:line`` on errors.

    Accepts plain numbers and tolerates the ``np.float64(...)`` wrapper that some scripts write
    by formatting numpy scalars with ``repr`` (a warning is logged once per file).
    """

    def __init__(self, path: Path):
        self.path = path
        self._warned = False

    def error(self, lineno: int, msg: str) -> DatasetError:
        """Exception naming this file and a 1-based line number."""
        return DatasetError(f'{self.path}:{lineno}: {msg}')

    def number(self, token: str, lineno: int, what: str = 'value') -> float:
        """One float; raises :class:`DatasetError` naming file and line if malformed."""
        m = _WRAPPED.match(token)
        if m:
            if not self._warned:
                logger.warning('%s: numbers are written as %r; reading the wrapped values',
                               self.path, token)
                self._warned = True
            token = m.group(1)
        try:
            v = float(token)
        except ValueError:
            raise self.error(lineno, f'{what} {token!r} is not a number') from None
        if not np.isfinite(v):
            raise self.error(lineno, f'{what} {token!r} is not finite')
        return v

    def numbers(self, tokens: Sequence[str], lineno: int, what: str = 'value') -> List[float]:
        """Several floats."""
        return [self.number(t, lineno, what) for t in tokens]

    def integer(self, token: str, lineno: int, what: str = 'id') -> int:
        """One integer."""
        try:
            return int(token)
        except ValueError:
            raise self.error(lineno, f'{what} {token!r} is not an integer') from None


def pose_from_cam_to_world(T_wc: np.ndarray) -> np.ndarray:
    """``T_cw`` from a camera-to-world matrix whose rotation is projected onto SO(3)."""
    return invert_pose(make_pose(project_to_so3(T_wc[:3, :3]), T_wc[:3, 3]))
