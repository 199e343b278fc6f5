# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Reader of the Cambridge Landmarks layout.

``dataset_train.txt`` / ``dataset_test.txt``: three header lines, then rows
``image_path x y z qw qx qy qz`` where ``(x, y, z)`` is the camera centre and the quaternion the
world-to-camera rotation. Intrinsics, in order of precedence:

1. ``camera=`` passed by the caller (used for every frame);
2. ``reconstruction.nvm`` (VisualSFM): per-image focal length and radial distortion, matched
   by image path without extension; the NVM is assumed to refer to 1920x1080 images and is
   scaled to the actual image size; the principal point is the image centre and the NVM radial
   coefficient ``r`` (pixel units, undistorting) becomes OpenCV ``k1 = -r f^2`` (first order);
3. a default f = 1670 px at 1920x1080 with the principal point at the centre, scaled to the
   size of the first image.
"""

import logging
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from .base import Dataset, DatasetError, Frame, image_size, NumberParser, read_lines
from ..camera import Camera
from ..geometry import make_pose, quat_to_rotmat

logger = logging.getLogger(__name__)

DEFAULT_F = 1670.0
REFERENCE_SIZE = (1920, 1080)
HEADER_LINES = 3


def read_nvm_intrinsics(path: Path) -> Dict[str, Tuple[float, float]]:
    """
    ``{image path without extension: (focal px, radial r)}`` from a VisualSFM NVM file.

    :raises DatasetError: naming file and line when malformed.
    """
    parser = NumberParser(path)
    lines = read_lines(path)
    if not lines or not lines[0].startswith('NVM_V3'):
        raise parser.error(1, 'expected an NVM_V3 header')
    i = 1
    while i < len(lines) and not lines[i].strip():
        i += 1
    if i >= len(lines):
        raise parser.error(i + 1, 'expected the number of cameras')
    n = parser.integer(lines[i].strip(), i + 1, 'camera count')
    out = {}
    for k in range(i + 1, i + 1 + n):
        if k >= len(lines):
            raise parser.error(k + 1, f'file ends before the {n} cameras it announces')
        tok = lines[k].split()
        if len(tok) < 11:
            raise parser.error(k + 1, 'expected NAME F QW QX QY QZ CX CY CZ R 0')
        f = parser.number(tok[1], k + 1, 'focal length')
        r = parser.number(tok[9], k + 1, 'radial distortion')
        out[str(Path(tok[0]).with_suffix(''))] = (f, r)
    return out


def _read_split(path: Path, root: Path) -> List[Tuple[str, Path, np.ndarray]]:
    parser = NumberParser(path)
    rows = []
    for i, line in enumerate(read_lines(path)[HEADER_LINES:], HEADER_LINES + 1):
        tok = line.split()
        if not tok:
            continue
        if len(tok) != 8:
            raise parser.error(i, f'expected "image_path x y z qw qx qy qz", got {len(tok)} '
                               'fields')
        c = np.array(parser.numbers(tok[1:4], i, 'position'))
        q = parser.numbers(tok[4:8], i, 'quaternion value')
        try:
            R = quat_to_rotmat(q)
        except ValueError as e:
            raise parser.error(i, str(e)) from None
        image = root / tok[0]
        if not image.is_file():
            raise parser.error(i, f'image file {image} not found')
        rows.append((tok[0], image, make_pose(R, -R @ c)))
    return rows


def load_cambridge(root: Path, camera: Optional[Camera] = None) -> Dataset:
    """
    Load a Cambridge Landmarks scene.

    :param root: scene directory with ``dataset_train.txt`` and/or ``dataset_test.txt``.
    :param camera: intrinsics for every frame, overriding the NVM / default ones.
    :return: the dataset, train rows first.
    :raises DatasetError: when a file is missing or malformed.
    """
    root = Path(root)
    rows = []
    for split in ('train', 'test'):
        path = root / f'dataset_{split}.txt'
        if path.is_file():
            rows += [(split, *r) for r in _read_split(path, root)]
        else:
            logger.warning('%s not found: no %s frames', path, split)
    if not rows:
        raise DatasetError(f'{root}: no frames in dataset_train.txt / dataset_test.txt')

    nvm_path = root / 'reconstruction.nvm'
    nvm = read_nvm_intrinsics(nvm_path) if camera is None and nvm_path.is_file() else {}
    size = None if camera is not None else image_size(rows[0][2])
    default = camera
    if default is None:
        w, h = size
        f = DEFAULT_F * w / REFERENCE_SIZE[0]
        if nvm:
            f = float(np.median([v[0] for v in nvm.values()])) * w / REFERENCE_SIZE[0]
        default = Camera.pinhole(w, h, f, f, w / 2.0, h / 2.0)
    frames = []
    missing = 0
    for split, rel, image, T_cw in rows:
        cam = default
        if nvm:
            key = str(Path(rel).with_suffix(''))
            if key in nvm:
                w, h = size
                f_ref, r = nvm[key]
                f = f_ref * w / REFERENCE_SIZE[0]
                k1 = -r * f_ref ** 2
                cam = Camera(w, h, np.array([[f, 0, w / 2.0], [0, f, h / 2.0], [0, 0, 1.0]]),
                             np.array([k1, 0.0, 0.0, 0.0]))
            else:
                missing += 1
        frames.append(Frame(name=rel, image_path=image, camera=cam, T_cw=T_cw, split=split))
    if missing:
        logger.warning('%s: %d images not in the NVM use the median NVM focal length',
                       nvm_path, missing)
    return Dataset(root=root, format='cambridge', frames=frames)
