# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Reader of NeRF / nerfstudio ``transforms.json`` scenes.

If ``transforms_train.json`` exists, it gives the ``'train'`` frames and
``transforms_test.json`` (if present) the ``'test'`` ones; otherwise every frame of
``transforms.json`` is ``'train'``. (``transforms_val.json`` is not read.)

Intrinsics, top level or per frame (per frame wins): ``fl_x`` [, ``fl_y``, ``cx``, ``cy``,
``w``, ``h``, ``k1``, ``k2``, ``p1``, ``p2``, ``k3``], or ``camera_angle_x`` [,
``camera_angle_y``]. A missing size is read from the image, a missing principal point is the
image centre. ``transform_matrix`` is camera-to-world in OpenGL axes (x right, y up, z back);
the camera y and z axes are flipped to get OpenCV axes and the rotation is projected onto
SO(3). ``file_path`` is relative to the JSON file and may lack its extension. Optional
``depth_file_path`` with ``depth_unit_scale_factor`` (default 0.001 m per unit).
"""

import json
import logging
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from .base import (Dataset, DatasetError, find_with_extension, Frame, image_size,
                   pose_from_cam_to_world)
from ..camera import Camera

logger = logging.getLogger(__name__)

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def _read_json(path: Path) -> Dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding='utf-8'))
    except json.JSONDecodeError as e:
        raise DatasetError(f'{path}:{e.lineno}: invalid JSON ({e.msg})') from None
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f'{path}: cannot read ({e})') from e
    if not isinstance(data, dict) or not isinstance(data.get('frames'), list):
        raise DatasetError(f'{path}: expected an object with a "frames" list')
    return data


def _number(meta: Dict[str, Any], key: str, where: str) -> Optional[float]:
    if key not in meta:
        return None
    v = meta[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise DatasetError(f'{where}: "{key}" must be a finite number, got {v!r}')
    return float(v)


def _camera(meta: Dict[str, Any], image: Path, where: str) -> Camera:
    w, h = _number(meta, 'w', where), _number(meta, 'h', where)
    if w is None or h is None:
        w, h = image_size(image)
    w, h = int(w), int(h)
    fx, fy = _number(meta, 'fl_x', where), _number(meta, 'fl_y', where)
    if fx is None:
        ax = _number(meta, 'camera_angle_x', where)
        if ax is None:
            raise DatasetError(f'{where}: no intrinsics (fl_x or camera_angle_x)')
        fx = 0.5 * w / np.tan(0.5 * ax)
        ay = _number(meta, 'camera_angle_y', where)
        fy = 0.5 * h / np.tan(0.5 * ay) if ay is not None else fx
    elif fy is None:
        fy = fx
    cx, cy = _number(meta, 'cx', where), _number(meta, 'cy', where)
    cx = w / 2.0 if cx is None else cx
    cy = h / 2.0 if cy is None else cy
    dist = [_number(meta, k, where) or 0.0 for k in ('k1', 'k2', 'p1', 'p2', 'k3')]
    dist = dist if any(dist) else []
    try:
        return Camera(w, h, np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), np.array(dist))
    except ValueError as e:
        raise DatasetError(f'{where}: {e}') from None


def _frames(path: Path, split: str) -> List[Frame]:
    data = _read_json(path)
    frames = []
    for i, fr in enumerate(data['frames']):
        where = f'{path}: frames[{i}]'
        if not isinstance(fr, dict) or 'file_path' not in fr or 'transform_matrix' not in fr:
            raise DatasetError(f'{where}: needs "file_path" and "transform_matrix"')
        rel = str(fr['file_path'])
        image = find_with_extension(path.parent / rel)
        if image is None:
            raise DatasetError(f'{where}: image {path.parent / rel} not found')
        try:
            M = np.array(fr['transform_matrix'], dtype=np.float64)
        except (TypeError, ValueError):
            raise DatasetError(f'{where}: transform_matrix is not numeric') from None
        if M.shape == (3, 4):
            M = np.vstack([M, [0, 0, 0, 1.0]])
        if M.shape != (4, 4) or not np.all(np.isfinite(M)):
            raise DatasetError(f'{where}: transform_matrix must be a finite 4x4 matrix')
        meta = {**{k: v for k, v in data.items() if k != 'frames'}, **fr}
        depth, scale = None, 0.001
        if 'depth_file_path' in fr:
            depth = path.parent / str(fr['depth_file_path'])
            scale = _number(meta, 'depth_unit_scale_factor', where) or 0.001
        name = rel[2:] if rel.startswith('./') else rel
        frames.append(Frame(name=name, image_path=image, camera=_camera(meta, image, where),
                            T_cw=pose_from_cam_to_world(M @ GL_TO_CV), split=split,
                            depth_path=depth, depth_scale=scale))
    return frames


def load_nerf(root: Path) -> Dataset:
    """
    Load a NeRF-style scene.

    :param root: directory with ``transforms.json`` or ``transforms_train.json``
        (+ ``transforms_test.json``).
    :return: the dataset, train frames first.
    :raises DatasetError: when a file is missing or malformed.
    """
    root = Path(root)
    if (root / 'transforms_train.json').is_file():
        frames = _frames(root / 'transforms_train.json', 'train')
        if (root / 'transforms_test.json').is_file():
            frames += _frames(root / 'transforms_test.json', 'test')
    elif (root / 'transforms.json').is_file():
        frames = _frames(root / 'transforms.json', 'train')
    else:
        raise DatasetError(f'{root / "transforms.json"}: file not found')
    names = [f.name for f in frames]
    if len(set(names)) != len(names):
        raise DatasetError(f'{root}: frame file paths are not unique')
    return Dataset(root=root, format='nerf', frames=frames)
