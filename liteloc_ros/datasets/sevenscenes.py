# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Reader of the Microsoft 7-Scenes layout (also written by :mod:`liteloc_ros.datasets.synthetic`).

Layout of a scene root:

- ``TrainSplit.txt`` / ``TestSplit.txt``: one sequence a line, ``sequence1`` -> ``seq-01``.
  Both files are required; a missing one is an error (no guessing of splits).
- ``seq-XX/frame-NNNNNN.color.png|jpg``, ``.pose.txt`` (4x4 camera-to-world, metres; the
  rotation is projected onto SO(3), as the original files are slightly scaled) and optional
  ``.depth.png`` (uint16 millimetres, 0 = invalid).
- ``camera-intrinsics-color.txt`` (optional): 3x3 colour ``K``; otherwise f = 525,
  c = (320, 240) for 640x480, scaled to the actual image size.
- ``camera-intrinsics-depth.txt`` (optional): 3x3 depth ``K`` for the size of the depth
  images; otherwise f = 585, c = (320, 240) for 640x480, scaled to their size. The depth
  camera's offset from the colour camera is not modelled (``Frame.T_color_depth`` stays None).
- ``registered_depth.txt`` (optional marker, any content): depth images are registered to the
  colour images, so frames get ``depth_camera=None`` (the colour camera).
"""

import logging
from pathlib import Path
import re
from typing import Dict, List, Optional

import numpy as np

from .base import (Dataset, DatasetError, find_with_extension, Frame, image_size, NumberParser,
                   pose_from_cam_to_world, read_lines)
from ..camera import Camera

logger = logging.getLogger(__name__)

COLOR_F = 525.0
DEPTH_F = 585.0
DEFAULT_SIZE = (640, 480)
REGISTERED_MARKER = 'registered_depth.txt'
_SEQUENCE = re.compile(r'^sequence(\d+)$')


def _default_camera(f: float, width: int, height: int) -> Camera:
    cam = Camera.pinhole(DEFAULT_SIZE[0], DEFAULT_SIZE[1], f, f, 320.0, 240.0)
    return cam if (width, height) == DEFAULT_SIZE else cam.scaled(width, height)


def read_intrinsics_file(path: Path, width: int, height: int) -> Camera:
    """
    Camera from a 3x3 intrinsic matrix text file (as ``camera-intrinsics-depth.txt``).

    :raises DatasetError: naming file and line when malformed.
    """
    parser = NumberParser(path)
    rows = [(i, line.split()) for i, line in enumerate(read_lines(path), 1) if line.strip()]
    if len(rows) != 3 or any(len(r) != 3 for _, r in rows):
        line = next((i for i, r in rows if len(r) != 3), len(rows) + 1)
        raise parser.error(line, 'expected a 3x3 matrix (three rows of three numbers)')
    K = np.array([parser.numbers(r, i) for i, r in rows])
    try:
        return Camera(width, height, K)
    except ValueError as e:
        raise DatasetError(f'{path}: {e}') from None


def read_pose_file(path: Path) -> np.ndarray:
    """
    World-to-camera ``T_cw`` from a 7-Scenes camera-to-world ``pose.txt``.

    :raises DatasetError: naming file and line when malformed.
    """
    parser = NumberParser(path)
    rows = [(i, line.split()) for i, line in enumerate(read_lines(path), 1) if line.strip()]
    for i, r in rows:
        if len(r) != 4:
            raise parser.error(i, f'expected 4 numbers, got {len(r)}')
    if len(rows) != 4:
        raise parser.error(len(rows) + 1 if len(rows) < 4 else rows[4][0],
                           f'expected 4 rows, got {len(rows)}')
    T = np.array([parser.numbers(r, i, 'pose value') for i, r in rows])
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise parser.error(rows[3][0], 'last row of a pose must be 0 0 0 1')
    if abs(np.linalg.det(T[:3, :3]) - 1.0) > 0.05:
        raise parser.error(rows[0][0], 'rotation block is far from a rotation '
                           f'(det {np.linalg.det(T[:3, :3]):.4f})')
    return pose_from_cam_to_world(T)


def read_split_file(path: Path, root: Path) -> List[str]:
    """
    Sequence directory names of a ``TrainSplit.txt`` / ``TestSplit.txt``.

    :raises DatasetError: naming file and line for a malformed or missing sequence.
    """
    seqs = []
    for i, line in enumerate(read_lines(path), 1):
        token = line.strip()
        if not token:
            continue
        m = _SEQUENCE.match(token)
        if not m:
            raise DatasetError(f'{path}:{i}: expected "sequenceN", got {token!r}')
        name = f'seq-{int(m.group(1)):02d}'
        if not (root / name).is_dir():
            raise DatasetError(f'{path}:{i}: sequence directory {root / name} not found')
        seqs.append(name)
    return seqs


def load_7scenes(root: Path, camera: Optional[Camera] = None,
                 depth_camera: Optional[Camera] = None,
                 registered_depth: Optional[bool] = None) -> Dataset:
    """
    Load a 7-Scenes-layout scene.

    :param root: scene directory (holding ``TrainSplit.txt``, ``TestSplit.txt``, ``seq-XX``).
    :param camera: colour intrinsics overriding the file / default ones.
    :param depth_camera: depth intrinsics overriding the file / default ones.
    :param registered_depth: ``True`` if depth is registered to colour; ``None`` reads the
        ``registered_depth.txt`` marker.
    :return: the dataset, frames ordered by split file, sequence and frame number.
    :raises DatasetError: when a file is missing or malformed.
    """
    root = Path(root)
    splits: Dict[str, List[str]] = {}
    for split, fname in (('train', 'TrainSplit.txt'), ('test', 'TestSplit.txt')):
        path = root / fname
        if not path.is_file():
            seqs = sorted(p.name for p in root.glob('seq-*') if p.is_dir())
            raise DatasetError(f'{path}: split file not found (sequences present: {seqs}); '
                               'write one "sequenceN" line per sequence of that split')
        splits[split] = read_split_file(path, root)
    if registered_depth is None:
        registered_depth = (root / REGISTERED_MARKER).is_file()

    frames: List[Frame] = []
    for split, seqs in splits.items():
        for seq in seqs:
            pose_files = sorted((root / seq).glob('frame-*.pose.txt'))
            if not pose_files:
                raise DatasetError(f'{root / seq}: no frame-*.pose.txt files')
            for pose_file in pose_files:
                stem = pose_file.name[:-len('.pose.txt')]
                image = find_with_extension(root / seq / f'{stem}.color')
                if image is None:
                    raise DatasetError(f'{root / seq / stem}.color.png|jpg: colour image of '
                                       f'{pose_file} not found')
                if camera is None:
                    camera = _colour_camera(root, image)
                depth = root / seq / f'{stem}.depth.png'
                if depth_camera is None and not registered_depth:
                    depth_camera = _depth_camera(root, depth if depth.is_file() else None)
                frames.append(Frame(
                    name=f'{seq}/{stem}', image_path=image, camera=camera,
                    T_cw=read_pose_file(pose_file), split=split,
                    depth_path=depth if depth.is_file() else None,
                    depth_camera=None if registered_depth else depth_camera,
                    depth_scale=0.001))
    return Dataset(root=root, format='7scenes', frames=frames)


def _colour_camera(root: Path, first_image: Path) -> Camera:
    w, h = image_size(first_image)
    path = root / 'camera-intrinsics-color.txt'
    if path.is_file():
        return read_intrinsics_file(path, w, h)
    if (w, h) != DEFAULT_SIZE:
        logger.warning('%s: images are %dx%d; scaling the default 7-Scenes intrinsics '
                       '(f=525 at 640x480)', root, w, h)
    return _default_camera(COLOR_F, w, h)


def _depth_camera(root: Path, first_depth: Optional[Path]) -> Camera:
    """Depth intrinsics for the size of the depth images (640x480 when there are none yet)."""
    w, h = DEFAULT_SIZE if first_depth is None else image_size(first_depth)
    path = root / 'camera-intrinsics-depth.txt'
    if path.is_file():
        return read_intrinsics_file(path, w, h)
    return _default_camera(DEPTH_F, w, h)
