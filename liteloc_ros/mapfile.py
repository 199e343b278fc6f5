# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The LiteLoc map file: one ``.liteloc`` file per scene.

The file is a `safetensors <https://github.com/huggingface/safetensors>`_ file (never a
pickle). Tensors:

- ``field.means`` [N, 3], ``field.quats`` [N, 4] (wxyz), ``field.log_scales`` [N, 3],
  ``field.opacity_logits`` [N]: float32; ``field.features`` [N, D]: float32 or float16;
- ``landmark_ids`` [L]: int64 indices into the field;
- ``detector.<name>``: the state dict of the scene-specific detector;
- optional, the mapping cameras (maps written before they were stored have none):
  ``views.T_cw`` [V, 4, 4] float64 world-to-camera poses, ``views.K`` [V, 3, 3] float64
  intrinsics (pixel centres at +0.5), ``views.size`` [V, 2] int64 image sizes (w, h);
- optional, with the views, their global descriptors for retrieval (maps written before they
  were stored have none, and the localizer says it cannot retrieve): ``retrieval.centres``
  [k, D] float32, the VLAD codebook, and ``retrieval.global`` [V, k * D] float16, one unit
  vector per view (:mod:`liteloc_ros.retrieval`);
- optional, with the views, keypoints of some of them with their world points, for per-view
  matching (:mod:`liteloc_ros.mapping.view_points`; maps written before have none, and the
  localizer has no per-view starts): ``points.frames`` [F] int64 (view indices),
  ``points.offsets`` [F + 1] int64, ``points.size`` [F, 2] int64 (the image size ``W, H``
  the keypoints are pixels of: the view's camera scaled to it), ``points.uv`` [M, 2] uint16
  (pixels times :data:`POINT_UV_SCALE`), ``points.depth`` [M] float16 (the point's camera-z
  depth in its view: 0.05 % relative precision, at any scale of scene) and ``points.desc``
  [M, 64] int8 (unit descriptors times :data:`POINT_DESC_SCALE`); :func:`decode_points`
  turns them into pixels and world points.

The safetensors metadata header (string to string) holds ``format`` = ``'liteloc-map'``,
``version`` (an integer, :data:`FORMAT_VERSION`) and ``meta``, a JSON object with at least
``backbone`` ``{name, dim, stride, long_side}``; :func:`save_map` adds ``conventions``,
``bounds`` (``min``/``max`` of the means) and ``num_gaussians`` when absent; anything else (such
as a ``training`` summary) is kept as given. :func:`load_map` validates all of it and raises
:class:`MapFormatError`, naming the file and the problem, on anything unexpected.
"""

import dataclasses
import json
import logging
import os
from pathlib import Path
import struct
import tempfile
from typing import Any, Dict, List, Tuple, Union

import numpy as np
from safetensors import safe_open
from safetensors.torch import save_file
import torch
from torch import Tensor

from .camera import Camera
from .gaussians.gaussian_field import GaussianField

logger = logging.getLogger(__name__)

FORMAT_NAME = 'liteloc-map'
FORMAT_VERSION = 1
SUFFIX = '.liteloc'
DETECTOR_PREFIX = 'detector.'
CONVENTIONS = {'quaternion': 'wxyz', 'pose': 'cam_from_world (world-to-camera)',
               'camera_axes': 'opencv (x right, y down, z forward)',
               'pixel_centre': 'integer + 0.5', 'units': 'metres',
               'features': 'raw per-Gaussian vectors, L2-normalised by the renderer'}
_FIELD_SHAPES = {'means': 3, 'quats': 4, 'log_scales': 3, 'opacity_logits': None,
                 'features': 'D'}
_MAX_HEADER = 100 * 1024 * 1024
VIEWS_PREFIX = 'views.'
RETRIEVAL_PREFIX = 'retrieval.'
POINTS_PREFIX = 'points.'
#: Scale of the view points' int8 descriptors: a unit descriptor times this, rounded.
POINT_DESC_SCALE = 127.0
#: Scale of the view points' uint16 pixels: 1/8 pixel steps, images up to 8191 pixels.
POINT_UV_SCALE = 8.0
#: The mapping cameras' tensors: name -> (shape after V, dtype).
VIEW_SHAPES = {'T_cw': ((4, 4), torch.float64), 'K': ((3, 3), torch.float64),
               'size': ((2,), torch.int64)}


class MapFormatError(ValueError):
    """A map file that cannot be read: the message names the file and the problem."""


@dataclasses.dataclass
class LiteLocMap:
    """
    Everything the localizer needs about one scene.

    :param field: the Gaussian feature field (N, D)
    :param landmark_ids: indices of the landmark Gaussians [L] int64
    :param detector_state: state dict of ``detector.SceneDetector``
    :param meta: JSON-serialisable metadata; ``backbone`` ``{name, dim, stride, long_side}``
        is required, ``bounds``, ``conventions``, ``training`` and others are optional
    :param views: the mapping cameras, ``{'T_cw': [V, 4, 4], 'K': [V, 3, 3], 'size': [V, 2]}``
        (see :data:`VIEW_SHAPES`); empty when the map has none
    :param retrieval: the views' global descriptors, ``{'centres': [k, D] float32,
        'global': [V, k * D] float16}``; empty when the map has none
    :param points: keypoints of some views with their world points (see the module
        docstring, :data:`POINT_DTYPES`); empty when the map has none
    """

    field: GaussianField
    landmark_ids: Tensor
    detector_state: Dict[str, Tensor] = dataclasses.field(default_factory=dict)
    meta: Dict[str, Any] = dataclasses.field(default_factory=dict)
    views: Dict[str, Tensor] = dataclasses.field(default_factory=dict)
    retrieval: Dict[str, Tensor] = dataclasses.field(default_factory=dict)
    points: Dict[str, Tensor] = dataclasses.field(default_factory=dict)


def bounds_record(means: np.ndarray) -> Dict[str, List[float]]:
    """
    Return the ``bounds`` metadata of a field: per-axis min, max, 1st and 99th percentiles.

    :param means: ``[N, 3]`` Gaussian means (N >= 1).
    :return: ``{'min': [3], 'max': [3], 'p01': [3], 'p99': [3]}``.
    """
    means = np.asarray(means, dtype=np.float64)
    return {'min': means.min(0).tolist(), 'max': means.max(0).tolist(),
            'p01': np.percentile(means, 1, axis=0).tolist(),
            'p99': np.percentile(means, 99, axis=0).tolist()}


def views_of(T_cw: Any, K: Any, sizes: Any) -> Dict[str, Tensor]:
    """
    Return the ``views`` of a map from its mapping cameras.

    :param T_cw: world-to-camera poses ``[V, 4, 4]``.
    :param K: intrinsics ``[V, 3, 3]``.
    :param sizes: image sizes ``[V, 2]`` (width, height).
    :return: ``{'T_cw', 'K', 'size'}`` tensors in :data:`VIEW_SHAPES`' dtypes.
    """
    views = {'T_cw': torch.as_tensor(np.asarray(T_cw, dtype=np.float64)),
             'K': torch.as_tensor(np.asarray(K, dtype=np.float64)),
             'size': torch.as_tensor(np.asarray(sizes, dtype=np.int64))}
    _check_views(views, 'views')
    return views


def _check_views(views: Dict[str, Tensor], where: str) -> None:
    """Validate a map's ``views``: all three tensors or none, one V, their shapes and dtypes."""
    if not views:
        return
    if set(views) != set(VIEW_SHAPES):
        raise MapFormatError(f'{where}: views must hold {sorted(VIEW_SHAPES)}, got '
                             f'{sorted(views)}')
    n = views['T_cw'].shape[0] if views['T_cw'].dim() else -1
    for k, (shape, dtype) in VIEW_SHAPES.items():
        t = views[k]
        if tuple(t.shape) != (n,) + shape or t.dtype != dtype:
            raise MapFormatError(f'{where}: views.{k} is {t.dtype} {tuple(t.shape)}, expected '
                                 f'{dtype} {(n,) + shape}')


def _check_retrieval(retrieval: Dict[str, Tensor], views: Dict[str, Tensor], dim: int,
                     where: str) -> None:
    """Validate a map's ``retrieval``: both tensors or none, with views, k x D and V x k*D."""
    if not retrieval:
        return
    if set(retrieval) != {'centres', 'global'}:
        raise MapFormatError(f'{where}: retrieval must hold centres and global, got '
                             f'{sorted(retrieval)}')
    if not views:
        raise MapFormatError(f'{where}: retrieval descriptors without the views they describe')
    c, g = retrieval['centres'], retrieval['global']
    v = views['T_cw'].shape[0]
    if c.dtype != torch.float32 or c.dim() != 2 or c.shape[1] != dim or c.shape[0] < 1:
        raise MapFormatError(f'{where}: retrieval.centres is {c.dtype} {tuple(c.shape)}, '
                             f'expected float32 [k, {dim}]')
    if g.dtype != torch.float16 or tuple(g.shape) != (v, c.shape[0] * dim):
        raise MapFormatError(f'{where}: retrieval.global is {g.dtype} {tuple(g.shape)}, '
                             f'expected float16 {(v, c.shape[0] * dim)}')


#: The view points' tensors: name -> dtype (shapes in the module docstring).
POINT_DTYPES = {'frames': torch.int64, 'offsets': torch.int64, 'size': torch.int64,
                'uv': torch.uint16, 'depth': torch.float16, 'desc': torch.int8}


def _check_points(points: Dict[str, Tensor], views: Dict[str, Tensor], where: str) -> None:
    """Validate a map's ``points``: all six tensors or none, consistent shapes and indices."""
    if not points:
        return
    if set(points) != set(POINT_DTYPES):
        raise MapFormatError(f'{where}: points must hold {sorted(POINT_DTYPES)}, got '
                             f'{sorted(points)}')
    if not views:
        raise MapFormatError(f'{where}: view points without the views they belong to')
    bad = [k for k, dt in POINT_DTYPES.items() if points[k].dtype != dt]
    if bad:
        raise MapFormatError(f'{where}: points.{bad[0]} is {points[bad[0]].dtype}, expected '
                             f'{POINT_DTYPES[bad[0]]}')
    fr, off = points['frames'], points['offsets']
    m = points['uv'].shape[0]
    shapes_ok = (fr.dim() == 1 and off.shape == (fr.numel() + 1,)
                 and points['size'].shape == (fr.numel(), 2)
                 and points['uv'].shape == (m, 2) and points['depth'].shape == (m,)
                 and points['desc'].dim() == 2 and points['desc'].shape[0] == m)
    if not shapes_ok:
        raise MapFormatError(f'{where}: points tensors have inconsistent shapes')
    v = views['T_cw'].shape[0]
    if fr.numel() and (int(fr.min()) < 0 or int(fr.max()) >= v):
        raise MapFormatError(f'{where}: points.frames outside the {v} views')
    if int(off[0]) != 0 or int(off[-1]) != m or bool((off[1:] < off[:-1]).any()):
        raise MapFormatError(f'{where}: points.offsets do not partition the {m} points')


def decode_points(points: Dict[str, Tensor], views: Dict[str, Tensor]
                  ) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return the view points' pixels and world points, from a map's ``points`` and ``views``.

    :return: ``(uv [M, 2] float64, pixels of each keyframe's stored size, +0.5 centres;
        xyz [M, 3] float64 world points)``
    """
    uv = points['uv'].to(torch.float64).numpy() / POINT_UV_SCALE
    depth = points['depth'].to(torch.float64).numpy()
    xyz = np.empty((len(uv), 3))
    off = points['offsets'].numpy()
    for j, i in enumerate(points['frames'].tolist()):
        a, b = int(off[j]), int(off[j + 1])
        w, h = views['size'][i].tolist()
        K = Camera(w, h, views['K'][i].numpy()).scaled(*points['size'][j].tolist()).K
        rays = np.linalg.solve(K, np.c_[uv[a:b], np.ones(b - a)].T).T
        T_wc = np.linalg.inv(views['T_cw'][i].numpy())
        xyz[a:b] = (rays * depth[a:b, None]) @ T_wc[:3, :3].T + T_wc[:3, 3]
    return uv, xyz


def _check_backbone(meta: Dict[str, Any], dim: int, where: str) -> None:
    """Validate ``meta['backbone']`` against the feature dimension."""
    bb = meta.get('backbone')
    if not isinstance(bb, dict):
        raise MapFormatError(f'{where}: meta has no backbone {{name, dim, stride, long_side}}')
    for key, typ in (('name', str), ('dim', int), ('stride', int), ('long_side', int)):
        if not isinstance(bb.get(key), typ) or isinstance(bb.get(key), bool):
            raise MapFormatError(f'{where}: backbone.{key} missing or not {typ.__name__}: '
                                 f'{bb.get(key)!r}')
    if bb['dim'] != dim:
        raise MapFormatError(f'{where}: backbone.dim = {bb["dim"]} but the features have '
                             f'D = {dim}')


def save_map(path: Union[str, Path], m: LiteLocMap, half_features: bool = False) -> Path:
    """
    Write a map atomically (temporary file in the same folder, then rename).

    :param path: output file, conventionally ending in ``.liteloc``
    :param m: the map
    :param half_features: store the features as float16 (about half the file for D = 64
        and more for larger D; see ``docs/renderer.md`` for the effect on rendering)
    :return: the written path
    :raises MapFormatError: when the map itself is inconsistent
    """
    path = Path(path)
    f = m.field.detach().to(device='cpu', dtype=torch.float32)
    where = f'map to save at {path}'
    _check_backbone(m.meta, f.dim, where)
    ids = torch.as_tensor(m.landmark_ids).detach().cpu().long().reshape(-1)
    if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= f.num):
        raise MapFormatError(f'{where}: landmark ids outside [0, {f.num})')
    meta = dict(m.meta)
    meta.setdefault('conventions', CONVENTIONS)
    meta.setdefault('num_gaussians', f.num)
    if 'bounds' not in meta and f.num:
        meta['bounds'] = {'min': f.means.min(0).values.tolist(),
                          'max': f.means.max(0).values.tolist()}
    try:
        meta_json = json.dumps(meta, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise MapFormatError(f'{where}: meta is not JSON-serialisable: {e}') from e
    tensors = {f'field.{k}': v.contiguous() for k, v in f.tensors().items()}
    if half_features:
        tensors['field.features'] = tensors['field.features'].half()
    tensors['landmark_ids'] = ids.contiguous()
    for k, v in m.detector_state.items():
        tensors[DETECTOR_PREFIX + k] = v.detach().cpu().contiguous()
    _check_views(m.views, where)
    for k, v in m.views.items():
        tensors[VIEWS_PREFIX + k] = v.detach().cpu().contiguous()
    _check_retrieval(m.retrieval, m.views, f.dim, where)
    for k, v in m.retrieval.items():
        tensors[RETRIEVAL_PREFIX + k] = v.detach().cpu().contiguous()
    _check_points(m.points, m.views, where)
    for k, v in m.points.items():
        tensors[POINTS_PREFIX + k] = v.detach().cpu().contiguous()
    metadata = {'format': FORMAT_NAME, 'version': str(FORMAT_VERSION), 'meta': meta_json}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + '.', suffix='.tmp', dir=path.parent)
    os.close(fd)
    try:
        save_file(tensors, tmp, metadata=metadata)
        # mkstemp creates the file private (0600); give it the permissions a plain open()
        # would, so a map built by one user can be served by another (e.g. the ROS node).
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    logger.info('wrote map %s: %d Gaussians, D=%d, %d landmarks, %.1f MB', path, f.num, f.dim,
                ids.numel(), path.stat().st_size / 1e6)
    return path


def _read_header(path: Path) -> Dict[str, Any]:
    """Parse and sanity-check the safetensors header without trusting it."""
    size = path.stat().st_size
    with open(path, 'rb') as fh:
        head = fh.read(8)
        if len(head) < 8:
            raise MapFormatError(f'{path}: not a liteloc map (file is {size} bytes)')
        (n,) = struct.unpack('<Q', head)
        if n == 0 or n > min(_MAX_HEADER, size - 8):
            raise MapFormatError(f'{path}: not a liteloc map (no safetensors header; '
                                 'truncated, or another kind of file)')
        try:
            header = json.loads(fh.read(n).decode('utf-8'))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise MapFormatError(f'{path}: not a liteloc map (unreadable header: {e})') from e
    if not isinstance(header, dict):
        raise MapFormatError(f'{path}: not a liteloc map (header is not an object)')
    end = 0
    for k, v in header.items():
        if k == '__metadata__':
            continue
        try:
            end = max(end, int(v['data_offsets'][1]))
        except (TypeError, KeyError, IndexError, ValueError) as e:
            raise MapFormatError(f'{path}: malformed entry for tensor {k!r}') from e
    if 8 + n + end > size:
        raise MapFormatError(f'{path}: truncated ({size} bytes, tensors need {8 + n + end})')
    return header


def size_breakdown(path: Union[str, Path]) -> Dict[str, int]:
    """
    Return the bytes a map file gives each part, read from its header alone.

    Parts: ``field.<tensor>`` (each field tensor), ``landmark_ids``, ``detector``, ``views``,
    ``retrieval``, ``points.<tensor>`` (each view point tensor) and ``header`` (with the
    metadata); they sum to the file's size.

    :raises MapFormatError: when the file is not a readable map
    """
    path = Path(path)
    header = _read_header(path)
    parts = {'header': path.stat().st_size}
    for k, v in header.items():
        if k == '__metadata__':
            continue
        name = k if k.startswith(('field.', POINTS_PREFIX)) else k.split('.')[0]
        a, b = (int(x) for x in v['data_offsets'])
        parts[name] = parts.get(name, 0) + b - a
        parts['header'] -= b - a
    return parts


def _check_field(tensors: Dict[str, Tensor], path: Path) -> Tuple[int, int]:
    """Check the field's tensors (present, one N, features N x D, dtypes); return N, D."""
    missing = [f'field.{k}' for k in _FIELD_SHAPES if f'field.{k}' not in tensors]
    if 'landmark_ids' not in tensors:
        missing.append('landmark_ids')
    if missing:
        raise MapFormatError(f'{path}: missing tensors {missing}')
    n = tensors['field.means'].shape[0] if tensors['field.means'].dim() else -1
    dim = tensors['field.features'].shape[-1] if tensors['field.features'].dim() == 2 else -1
    for k, last in _FIELD_SHAPES.items():
        t = tensors[f'field.{k}']
        want = (n,) if last is None else (n, dim if last == 'D' else last)
        if tuple(t.shape) != want or n < 0 or dim < 1:
            raise MapFormatError(f'{path}: field.{k} has shape {tuple(t.shape)}, expected '
                                 f'{want}')
        ok = (torch.float32, torch.float16) if k == 'features' else (torch.float32,)
        if t.dtype not in ok:
            raise MapFormatError(f'{path}: field.{k} has dtype {t.dtype}, expected '
                                 f'{" or ".join(str(d) for d in ok)}')
    return n, dim


def load_map(path: Union[str, Path], device: Union[str, torch.device] = 'cpu') -> LiteLocMap:
    """
    Read and validate a map (never unpickles anything).

    Checks the format name, the version (a newer one is refused with a clear message), the
    required tensors, their shapes (a common N, D equal to ``backbone.dim``), dtypes, that all
    floating point values are finite and that landmark ids index the field. Float16 features
    are returned as float32.

    :param path: the ``.liteloc`` file
    :param device: device of the returned tensors
    :return: the map
    :raises FileNotFoundError: when the file does not exist
    :raises MapFormatError: on any other problem, naming the file
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'map file not found: {path}')
    header = _read_header(path)
    md = header.get('__metadata__') or {}
    if md.get('format') != FORMAT_NAME:
        raise MapFormatError(f'{path}: not a liteloc map (format {md.get("format")!r}, '
                             f'expected {FORMAT_NAME!r})')
    try:
        version = int(md.get('version', ''))
    except ValueError as e:
        raise MapFormatError(f'{path}: invalid version {md.get("version")!r}') from e
    if version > FORMAT_VERSION:
        raise MapFormatError(f'{path}: map format version {version} is newer than this '
                             f'liteloc_ros supports ({FORMAT_VERSION}); upgrade liteloc_ros')
    if version < 1:
        raise MapFormatError(f'{path}: invalid version {version}')
    try:
        meta = json.loads(md.get('meta', ''))
    except json.JSONDecodeError as e:
        raise MapFormatError(f'{path}: meta is not valid JSON: {e}') from e
    if not isinstance(meta, dict):
        raise MapFormatError(f'{path}: meta is not a JSON object')
    try:
        with safe_open(str(path), framework='pt', device='cpu') as fh:
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    except Exception as e:  # noqa: B902 - safetensors raises several unrelated types
        raise MapFormatError(f'{path}: cannot read tensors: {e}') from e
    n, dim = _check_field(tensors, path)
    _check_backbone(meta, dim, str(path))
    for k, t in tensors.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise MapFormatError(f'{path}: tensor {k} contains NaN or inf')
    ids = tensors['landmark_ids']
    if ids.dtype != torch.int64 or ids.dim() != 1:
        raise MapFormatError(f'{path}: landmark_ids must be int64 [L], got {ids.dtype} '
                             f'{tuple(ids.shape)}')
    if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= n):
        raise MapFormatError(f'{path}: landmark ids outside [0, {n}) (min {int(ids.min())}, '
                             f'max {int(ids.max())})')
    unknown = [k for k in tensors if k not in {f'field.{f}' for f in _FIELD_SHAPES}
               and k != 'landmark_ids'
               and not k.startswith((DETECTOR_PREFIX, VIEWS_PREFIX, RETRIEVAL_PREFIX,
                                     POINTS_PREFIX))]
    if unknown:
        logger.warning('%s: ignoring unknown tensors %s', path, unknown)
    field = GaussianField(**{k: tensors[f'field.{k}'].float() for k in _FIELD_SHAPES})
    det = {k[len(DETECTOR_PREFIX):]: v.to(device) for k, v in tensors.items()
           if k.startswith(DETECTOR_PREFIX)}
    if meta.get('num_gaussians', n) != n:
        raise MapFormatError(f'{path}: meta says {meta["num_gaussians"]} Gaussians, the '
                             f'tensors hold {n}')
    views = {k[len(VIEWS_PREFIX):]: v for k, v in tensors.items() if k.startswith(VIEWS_PREFIX)}
    _check_views(views, str(path))
    retrieval = {k[len(RETRIEVAL_PREFIX):]: v for k, v in tensors.items()
                 if k.startswith(RETRIEVAL_PREFIX)}
    _check_retrieval(retrieval, views, dim, str(path))
    points = {k[len(POINTS_PREFIX):]: v for k, v in tensors.items() if k.startswith(POINTS_PREFIX)}
    _check_points(points, views, str(path))
    return LiteLocMap(field.to(device=device), ids.to(device), det, meta, views, retrieval,
                      points)
