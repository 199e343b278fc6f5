# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Reader of COLMAP models (text or binary) with their images.

The model is looked for in ``root/sparse/0``, ``root/sparse`` or ``root`` itself; images in
``root/images`` (or two levels above a model directory given directly, or ``image_dir=``).
A binary model (``cameras.bin``, ``images.bin``, ``points3D.bin``) is read with pycolmap;
a text model with the parser here, which names ``file:line`` on malformed input and tolerates
numbers written as ``np.float64(...)``. ``images.txt`` poses are world-to-camera
``(qw, qx, qy, qz, tx, ty, tz)``. An optional ``list_test.txt`` (next to ``images/``) names the
query images (split ``'test'``); all other images are ``'train'``.

Supported camera models: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV (mapped to
OpenCV ``(k1, k2, p1, p2)`` distortion).
"""

import logging
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from .base import Dataset, DatasetError, Frame, NumberParser, read_lines
from ..camera import Camera
from ..geometry import make_pose, quat_to_rotmat

logger = logging.getLogger(__name__)

# model name -> number of parameters
CAMERA_MODELS = {'SIMPLE_PINHOLE': 3, 'PINHOLE': 4, 'SIMPLE_RADIAL': 4, 'RADIAL': 5,
                 'OPENCV': 8}


def colmap_camera(model: str, width: int, height: int, params: Sequence[float]) -> Camera:
    """
    :class:`Camera` of a COLMAP camera model.

    :raises ValueError: for an unsupported model or a wrong number of parameters.
    """
    if model not in CAMERA_MODELS:
        raise ValueError(f'unsupported camera model {model} (supported: '
                         f'{", ".join(CAMERA_MODELS)})')
    p = [float(x) for x in params]
    if len(p) != CAMERA_MODELS[model]:
        raise ValueError(f'{model} takes {CAMERA_MODELS[model]} parameters, got {len(p)}')
    dist: List[float] = []
    if model == 'SIMPLE_PINHOLE':
        fx = fy = p[0]
        cx, cy = p[1:3]
    elif model == 'PINHOLE':
        fx, fy, cx, cy = p
    elif model == 'SIMPLE_RADIAL':
        fx = fy = p[0]
        cx, cy = p[1:3]
        dist = [p[3], 0.0, 0.0, 0.0]
    elif model == 'RADIAL':
        fx = fy = p[0]
        cx, cy = p[1:3]
        dist = [p[3], p[4], 0.0, 0.0]
    else:
        fx, fy, cx, cy = p[:4]
        dist = p[4:8]
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return Camera(width, height, K, np.array(dist))


def find_model_dir(root: Path) -> Path:
    """
    Find the directory holding the COLMAP model files.

    :raises DatasetError: when none of ``sparse/0``, ``sparse``, ``root`` holds a model.
    """
    for d in (root / 'sparse' / '0', root / 'sparse', root):
        if (d / 'cameras.txt').is_file() or (d / 'cameras.bin').is_file():
            return d
    raise DatasetError(f'{root}: no COLMAP model (cameras.txt or cameras.bin) in sparse/0, '
                       'sparse or the directory itself')


def _data_lines(path: Path):
    """``(line number, tokens)`` of the non-empty, non-comment lines of a file."""
    for i, line in enumerate(read_lines(path), 1):
        s = line.strip()
        if s and not s.startswith('#'):
            yield i, s.split()


def read_cameras_text(path: Path) -> Dict[int, Camera]:
    """Cameras of a ``cameras.txt``, by id."""
    parser = NumberParser(path)
    cams = {}
    for i, tok in _data_lines(path):
        if len(tok) < 4:
            raise parser.error(i, 'expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]')
        cid = parser.integer(tok[0], i, 'camera id')
        w = parser.integer(tok[2], i, 'width')
        h = parser.integer(tok[3], i, 'height')
        params = parser.numbers(tok[4:], i, 'camera parameter')
        try:
            cams[cid] = colmap_camera(tok[1], w, h, params)
        except ValueError as e:
            raise parser.error(i, str(e)) from None
    return cams


def read_images_text(path: Path, cameras: Dict[int, Camera]
                     ) -> List[Tuple[str, int, np.ndarray, int]]:
    """
    ``(name, camera id, T_cw, line)`` of every image of an ``images.txt``.

    Images take two lines each; the second (2D points, possibly empty) is not used.
    """
    parser = NumberParser(path)
    lines = read_lines(path)
    out = []
    i = 0
    while i < len(lines):
        s = lines[i].strip()
        lineno = i + 1
        if not s or s.startswith('#'):
            i += 1
            continue
        tok = s.split()
        if len(tok) < 10:
            raise parser.error(lineno, 'expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME')
        parser.integer(tok[0], lineno, 'image id')
        q = parser.numbers(tok[1:5], lineno, 'quaternion value')
        t = parser.numbers(tok[5:8], lineno, 'translation value')
        cid = parser.integer(tok[8], lineno, 'camera id')
        if cid not in cameras:
            raise parser.error(lineno, f'camera id {cid} is not in cameras.txt')
        try:
            R = quat_to_rotmat(q)
        except ValueError as e:
            raise parser.error(lineno, str(e)) from None
        out.append((' '.join(tok[9:]), cid, make_pose(R, t), lineno))
        i += 2  # skip the POINTS2D line
    return out


def read_points3d_text(path: Path) -> Optional[np.ndarray]:
    """``[N, 3]`` points of a ``points3D.txt``; ``None`` when it has none or is absent."""
    if not path.is_file():
        return None
    parser = NumberParser(path)
    pts = []
    for i, tok in _data_lines(path):
        if len(tok) < 8:
            raise parser.error(i, 'expected POINT3D_ID X Y Z R G B ERROR TRACK[]')
        pts.append(parser.numbers(tok[1:4], i, 'coordinate'))
    return np.array(pts, dtype=np.float64) if pts else None


def _read_binary(model_dir: Path):
    import pycolmap  # heavy to import, and only binary models need it

    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises plain RuntimeError / ValueError
        raise DatasetError(f'{model_dir}: cannot read binary COLMAP model ({e})') from e
    cameras = {}
    for cid, c in rec.cameras.items():
        try:
            cameras[cid] = colmap_camera(c.model.name, c.width, c.height, list(c.params))
        except ValueError as e:
            raise DatasetError(f'{model_dir / "cameras.bin"}: camera {cid}: {e}') from None
    images = []
    for iid in sorted(rec.images):
        im = rec.images[iid]
        pose = im.cam_from_world()
        # pycolmap keeps a non-unit quaternion as read (xyzw); normalise it through ours.
        x, y, z, w = pose.rotation.quat
        T = make_pose(quat_to_rotmat([w, x, y, z]), pose.translation)
        images.append((im.name, im.camera_id, T, iid))
    pts = [p.xyz for p in rec.points3D.values()]
    points = np.array(pts, dtype=np.float64).reshape(-1, 3) if pts else None
    return cameras, images, points


def _find_image_dir(root: Path, model_dir: Path) -> Path:
    for d in (root / 'images', model_dir.parent / 'images', model_dir.parent.parent / 'images'):
        if d.is_dir():
            return d
    raise DatasetError(f'{root / "images"}: image directory not found (pass image_dir=)')


def read_test_list(path: Path, names: Sequence[str]) -> set:
    """
    Names listed in ``list_test.txt``.

    :raises DatasetError: naming file and line for a name that is not in the model.
    """
    known = set(names)
    test = set()
    for i, line in enumerate(read_lines(path), 1):
        name = line.strip()
        if not name or name.startswith('#'):
            continue
        if name not in known:
            raise DatasetError(f'{path}:{i}: image {name!r} is not in the model')
        test.add(name)
    return test


def load_colmap(root: Path, image_dir: Optional[Path] = None,
                test_list: Optional[Path] = None) -> Dataset:
    """
    Load a COLMAP model and its images.

    :param root: dataset root (with ``sparse/0`` or ``sparse``) or the model directory.
    :param image_dir: image directory; default ``root/images`` (or next to the model).
    :param test_list: file naming the query images; default ``list_test.txt`` in the root
        (or next to the image directory) if present.
    :return: the dataset; frames ordered by image id.
    :raises DatasetError: when a file is missing or malformed.
    """
    root = Path(root)
    model_dir = find_model_dir(root)
    if all((model_dir / f).is_file() for f in ('cameras.bin', 'images.bin', 'points3D.bin')):
        cameras, images, points = _read_binary(model_dir)
        images_file = model_dir / 'images.bin'
        where_fmt = '{file} (image id {where})'
    else:
        cameras = read_cameras_text(model_dir / 'cameras.txt')
        images_file = model_dir / 'images.txt'
        images = read_images_text(images_file, cameras)
        points = read_points3d_text(model_dir / 'points3D.txt')
        where_fmt = '{file}:{where}'
    image_dir = Path(image_dir) if image_dir is not None else _find_image_dir(root, model_dir)

    if test_list is None:
        for cand in (root / 'list_test.txt', image_dir.parent / 'list_test.txt'):
            if cand.is_file():
                test_list = cand
                break
    test = read_test_list(Path(test_list), [n for n, *_ in images]) if test_list else set()

    frames = []
    for name, cid, T_cw, where in images:
        path = image_dir / name
        if not path.is_file():
            loc = where_fmt.format(file=images_file, where=where)
            raise DatasetError(f'{loc}: image file {path} not found')
        frames.append(Frame(name=name, image_path=path, camera=cameras[cid], T_cw=T_cw,
                            split='test' if name in test else 'train'))
    return Dataset(root=root, format='colmap', frames=frames, points3d=points)
