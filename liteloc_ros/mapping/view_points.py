# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Mapping stage 7: keypoints of the mapping views with their 3D points, for per-view matching.

Far from the mapping path (30-60 deg off every view) nearest-neighbour matching against one
bank of landmarks finds too few true correspondences; a learned matcher between the query and
one retrieved view at a time holds there (``docs/decisions/localization.md``). This stage keeps
what that matcher needs of a subset of the training views, the keyframes (a view is a
keyframe unless an earlier keyframe lies within ``keyframe_m`` and ``keyframe_deg`` of it):
XFeat's keypoints at the descriptor input size, their 64-D descriptors (int8) and their
depth, the field's median depth rendered at the keypoint (a world point with the view's pose),
kept where the render is opaque and the depth smooth (not on an occluding edge). Needs the
``xfeat`` backbone; other backbones get no view points (the localizer then has no per-view
starts).

Output ``view_points.safetensors`` (:func:`load`), the map's ``points`` tensors
(:mod:`liteloc_ros.mapfile`, :func:`~liteloc_ros.mapfile.decode_points`): ``frames`` [F]
int64 (indices into the training frames, the map's ``views``), ``offsets`` [F + 1] int64,
``size`` [F, 2] int64 (the input ``W, H`` the keypoints are pixels of), and per keypoint ``uv``
[M, 2] uint16 (+0.5 pixel centres, in 1/8 pixels), ``depth`` [M] float16 (camera z, metres)
and ``desc`` [M, 64] int8 (unit descriptors times 127).
"""

from dataclasses import dataclass
import logging
from pathlib import Path
import time
from typing import Dict, List, Optional, Sequence, Union

import numpy as np
from safetensors.torch import load_file, save_file
import torch
import torch.nn.functional as F
from tqdm import tqdm

from ._stage import as_dataset, reuse_output
from .descriptors import DescriptorCache
from .train import summary
from ..datasets import Dataset, read_image
from ..gaussians import EPS2D
from ..gaussians.gaussian_field import GaussianField, load_field
from ..gaussians.rendering import render
from ..geometry import camera_center, rotation_angle_deg
from ..mapfile import POINT_DESC_SCALE, POINT_UV_SCALE
from ..networks.features import DescriptorExtractor
from ..networks.keypoints import SparseFeatures

logger = logging.getLogger(__name__)

PathLike = Union[str, Path]


@dataclass
class ViewPointsConf:
    """
    Settings of the view points.

    :param enabled: build them (off: the map has none).
    :param max_keypoints: most keypoints detected per keyframe.
    :param keyframe_m: a view within this distance ...
    :param keyframe_deg: ... and this angle of a keyframe is not one.
    :param min_alpha: least rendered alpha at a kept keypoint.
    :param max_depth_step: largest relative spread of the rendered depth over a kept
        keypoint's 3x3 pixels (larger: an occluding edge, whose depth is neither surface's).
    :param backend: renderer backend.
    """

    enabled: bool = True
    max_keypoints: int = 1024
    keyframe_m: float = 0.1
    keyframe_deg: float = 10.0
    min_alpha: float = 0.9
    max_depth_step: float = 0.05
    backend: str = 'auto'


def select_keyframes(T_cws: Sequence[np.ndarray], max_m: float, max_deg: float) -> List[int]:
    """
    Pick the keyframes of a sequence of poses, greedily in order (their indices).

    A pose is a keyframe unless a keyframe before it is within ``max_m`` of its centre and
    ``max_deg`` of its orientation.
    """
    kept: List[int] = []
    centres = [camera_center(T) for T in T_cws]
    for i, T in enumerate(T_cws):
        if not any(np.linalg.norm(centres[i] - centres[k]) <= max_m and
                   rotation_angle_deg(T[:3, :3] @ T_cws[k][:3, :3].T) <= max_deg for k in kept):
            kept.append(i)
    return kept


def lift_keypoints(feats: SparseFeatures, depth: torch.Tensor, alpha: torch.Tensor,
                   min_alpha: float, max_depth_step: float) -> torch.Tensor:
    """
    Read the depth of keypoints from a rendered depth map, NaN where it is not trusted.

    :param feats: keypoints, pixels of the rendered image
    :param depth: rendered depth [H, W]
    :param alpha: rendered alpha [H, W]
    :return: camera-z depths [K] float64 (NaN where rejected)
    """
    H, W = depth.shape
    col = feats.uv[:, 0].floor().long().clamp(0, W - 1)
    row = feats.uv[:, 1].floor().long().clamp(0, H - 1)
    d = depth.double()
    patch = F.unfold(d[None, None], 3, padding=1)[0].T.view(H, W, 9)[row, col]
    lo, hi = patch.min(dim=1).values, patch.max(dim=1).values
    z = d[row, col]
    ok = (alpha[row, col] > min_alpha) & (lo > 0) & ((hi - lo) <= max_depth_step * z)
    return torch.where(ok, z, torch.full_like(z, float('nan')))


def main(conf: ViewPointsConf, dataset: Union[Dataset, PathLike], descriptors: PathLike,
         field_path: PathLike, export_dir: PathLike, overwrite: bool = False) -> Optional[Path]:
    """
    Detect, describe and lift the keypoints of every keyframe.

    :param conf: settings.
    :param dataset: a dataset or its path.
    :param descriptors: descriptor cache directory (stage 1: its backbone and input size).
    :param field_path: the trained field (stage 3).
    :param export_dir: output directory.
    :param overwrite: recompute an existing output.
    :return: path of ``view_points.safetensors``; None when disabled or the backbone is not
        ``xfeat``.
    """
    out = Path(export_dir) / 'view_points.safetensors'
    backbone = DescriptorCache(descriptors).backbone
    if not conf.enabled or backbone['name'] != 'xfeat':
        logger.info('view points: none (%s)', 'disabled' if not conf.enabled else
                    f"backbone {backbone['name']}")
        return None
    if reuse_output(logger, 'view points', conf, out, overwrite):
        return out
    t0 = time.perf_counter()
    frames = as_dataset(dataset).split('train')
    keys = select_keyframes([f.T_cw for f in frames], conf.keyframe_m, conf.keyframe_deg)
    ext = DescriptorExtractor('xfeat', None, int(backbone['long_side']))
    field = load_field(field_path)
    train_scale = _train_scale(field_path)
    parts: Dict[str, List[torch.Tensor]] = {'uv': [], 'desc': [], 'depth': [], 'size': []}
    for i in tqdm(keys, desc='view points', unit='view', disable=len(keys) < 20):
        feats, z = _describe_and_lift(conf, ext, field, train_scale, frames[i])
        ok = torch.isfinite(z)
        parts['uv'].append(torch.round(feats.uv[ok] * POINT_UV_SCALE).to(torch.uint16))
        parts['desc'].append(torch.round(feats.desc[ok].float() * POINT_DESC_SCALE).to(torch.int8))
        parts['depth'].append(z[ok].half())
        parts['size'].append(torch.tensor(feats.size, dtype=torch.int64))
    counts = torch.tensor([0] + [len(u) for u in parts['uv']], dtype=torch.int64)
    tensors = {'frames': torch.tensor(keys, dtype=torch.int64),
               'offsets': torch.cumsum(counts, 0), 'size': torch.stack(parts['size']),
               **{k: torch.cat(parts[k]).contiguous() for k in ('uv', 'desc', 'depth')}}
    Path(export_dir).mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(out))
    logger.info('view points: %d of %d views, %d points (%.0f per view), %.1f s -> %s',
                len(keys), len(frames), int(counts.sum()), float(counts[1:].float().mean()),
                time.perf_counter() - t0, out)
    return out


def _describe_and_lift(conf: ViewPointsConf, ext: DescriptorExtractor, field: GaussianField,
                       train_scale: int, frame) -> tuple:
    """Detect one keyframe's keypoints and read their depth (NaN where not lifted)."""
    image = frame.camera.undistort_image(read_image(frame.image_path))
    with torch.inference_mode():
        desc, (W, H), keypoints = ext.describe_sparse(image, conf.max_keypoints)
        feats = keypoints.get()
        cam = frame.camera.undistorted().scaled(W, H)
        k = W / (desc.shape[2] * train_scale)
        view = render(field, cam.K, frame.T_cw, W, H, backend=conf.backend,
                      eps2d=EPS2D * k * k, median_depth=True)
        z = lift_keypoints(feats, view.median_depth, view.alpha, conf.min_alpha,
                           conf.max_depth_step)
    return feats, z


def _train_scale(field_path: PathLike) -> int:
    """Return the training render scale over the descriptor grid (1 when not recorded)."""
    return int(summary(Path(field_path).parent).get('train_scale', 1))


def load(path: PathLike) -> Dict[str, torch.Tensor]:
    """Load the tensors of a ``view_points.safetensors`` file (module docstring)."""
    return load_file(str(path))
