# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Mapping stage 4: landmark sampling (STDLoc / LiteLoc).

Score of a Gaussian: the mean cosine similarity between its (normalised) feature and the
training-view descriptor bilinearly sampled at the projection of its centre, over the views
where it is visible. Visibility is judged against the field's own render at the descriptor
resolution: the centre projects inside the image, in front of the camera, where the rendered
alpha exceeds ``min_alpha`` and the rendered expected depth agrees with the centre's depth
within ``depth_tolerance`` (relative). Gaussians seen in fewer than ``min_views`` views are not
eligible.

Sampling: ``num_anchors`` (16,384) random anchors (seeded) are drawn among the eligible
Gaussians' centres; in random order each takes the best-scoring unused eligible Gaussian among
its ``k`` (6, LiteLoc) nearest neighbours (scipy ``cKDTree`` k-NN, queried in chunks: memory is
O(N + anchors x k), never an anchors x N matrix). Output: ``landmarks.safetensors`` with
``landmark_ids`` [L] int64 and ``scores`` [N] float32.
"""

import argparse
from dataclasses import dataclass
import logging
from pathlib import Path
import time
from typing import List, Optional, Tuple, Union

import numpy as np
from safetensors.torch import load_file, save_file
from scipy.spatial import cKDTree
import torch
import torch.nn.functional as F
from tqdm import tqdm

from ._stage import as_dataset, reuse_output
from .descriptors import DescriptorCache, sample_descriptors
from ..datasets import Dataset, Frame
from ..gaussians.gaussian_field import GaussianField, load_field
from ..gaussians.rendering import render

logger = logging.getLogger(__name__)

PathLike = Union[str, Path]


@dataclass
class LandmarkConf:
    """
    Landmark sampling.

    :param num_anchors: random anchors (16,384 in LiteLoc / STDLoc).
    :param k: neighbours an anchor chooses from (6 in LiteLoc, 32 in STDLoc).
    :param max_views: training views used for scoring (evenly spaced subset).
    :param min_views: views a Gaussian must be visible in to be eligible.
    :param min_alpha: rendered alpha needed at the projection.
    :param depth_tolerance: relative depth agreement for visibility.
    :param seed: random seed.
    :param device: torch device for rendering.
    :param backend: renderer backend.
    """

    num_anchors: int = 16384
    k: int = 6
    max_views: int = 150
    min_views: int = 1
    min_alpha: float = 0.5
    depth_tolerance: float = 0.1
    seed: int = 0
    device: str = 'cpu'
    backend: str = 'auto'


def visible_projections(field: GaussianField, cam, T_cw: np.ndarray, min_alpha: float = 0.5,
                        depth_tolerance: float = 0.1, backend: str = 'auto',
                        ids: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """
    Gaussians (or a subset) whose centres are visible in a view, with their projections.

    :param field: the field.
    :param cam: pinhole camera of the render (e.g. a descriptor grid camera).
    :param T_cw: world-to-camera pose.
    :param min_alpha: rendered alpha needed at the projection.
    :param depth_tolerance: relative depth agreement.
    :param backend: renderer backend.
    :param ids: indices of the Gaussians to test (all when None).
    :return: ``(visible indices [M] int64 into the field, uv [M, 2] pixels of cam)``.
    """
    with torch.no_grad():
        out = render(field, cam.K, T_cw, cam.width, cam.height, backend=backend)
        means = field.means if ids is None else field.means[ids]
        T = torch.as_tensor(T_cw, dtype=means.dtype, device=means.device)
        Xc = means @ T[:3, :3].T + T[:3, 3]
        z = Xc[:, 2]
        K = torch.as_tensor(cam.K, dtype=means.dtype, device=means.device)
        zs = z.clamp_min(1e-9)
        u = K[0, 0] * Xc[:, 0] / zs + K[0, 2]
        v = K[1, 1] * Xc[:, 1] / zs + K[1, 2]
        ok = (z > 1e-6) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        sel = torch.nonzero(ok, as_tuple=False).reshape(-1)
        col = u[sel].long().clamp(0, cam.width - 1)
        row = v[sel].long().clamp(0, cam.height - 1)
        a = out.alpha[row, col]
        d = out.depth[row, col]
        vis = (a > min_alpha) & ((z[sel] - d).abs() < depth_tolerance * d)
        sel = sel[vis]
        uv = torch.stack([u[sel], v[sel]], 1)
        if ids is not None:
            sel = ids[sel]
        return sel, uv


def score_gaussians(field: GaussianField, frames: List[Frame], cache: DescriptorCache,
                    conf: LandmarkConf) -> Tuple[np.ndarray, np.ndarray]:
    """
    Mean cosine similarity of every Gaussian to the descriptors at its visible projections.

    :return: ``(scores [N] float32 (0 where never seen), view counts [N] int64)``.
    """
    n = field.num
    acc = torch.zeros(n, dtype=torch.float64)
    cnt = torch.zeros(n, dtype=torch.int64)
    feats = F.normalize(field.features.float(), dim=1)
    sel = np.unique(np.linspace(0, len(frames) - 1, min(conf.max_views, len(frames)))
                    .round().astype(int))
    for i in tqdm(sel, desc='landmark scores', unit='view', disable=len(sel) < 20):
        frame = frames[i]
        cam = cache.grid_camera(frame)
        ids, uv = visible_projections(field, cam, frame.T_cw, conf.min_alpha,
                                      conf.depth_tolerance, conf.backend)
        if ids.numel() == 0:
            continue
        desc = sample_descriptors(cache.load(frame.name), uv.cpu())
        cos = (feats[ids.cpu()] * desc).sum(1)
        acc.index_add_(0, ids.cpu(), cos.double())
        cnt.index_add_(0, ids.cpu(), torch.ones_like(ids.cpu()))
    scores = torch.where(cnt > 0, acc / cnt.clamp_min(1), torch.zeros_like(acc))
    return scores.float().numpy(), cnt.numpy()


def select_landmarks(means: np.ndarray, scores: np.ndarray, num_anchors: int = 16384,
                     k: int = 6, seed: int = 0,
                     eligible: Optional[np.ndarray] = None) -> np.ndarray:
    """
    Pick landmarks: each random anchor takes the best unused eligible Gaussian among its k-NN.

    :param means: Gaussian centres ``[N, 3]``.
    :param scores: Gaussian scores ``[N]`` (higher is better).
    :param num_anchors: number of anchors.
    :param k: neighbours per anchor.
    :param seed: random seed.
    :param eligible: boolean mask ``[N]`` of candidate Gaussians (all when None).
    :return: unique landmark indices ``[L]`` int64 (``L <= num_anchors``), in anchor order.
    """
    means = np.asarray(means, dtype=np.float64).reshape(-1, 3)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    cand = np.arange(len(means)) if eligible is None else np.nonzero(eligible)[0]
    if len(cand) == 0:
        return np.zeros(0, dtype=np.int64)
    rng = np.random.default_rng(seed)
    anchors = rng.choice(len(cand), size=min(num_anchors, len(cand)), replace=False)
    tree = cKDTree(means[cand])
    k = max(1, min(k, len(cand)))
    used = np.zeros(len(cand), dtype=bool)
    cand_scores = scores[cand]
    out = []
    for start in range(0, len(anchors), 4096):
        chunk = anchors[start:start + 4096]
        _, nn = tree.query(means[cand[chunk]], k=k)
        nn = nn.reshape(len(chunk), k)
        for row in nn:
            free = row[~used[row]]
            if free.size == 0:
                continue
            best = free[np.argmax(cand_scores[free])]
            used[best] = True
            out.append(best)
    return cand[np.asarray(out, dtype=np.int64)]


def main(conf: LandmarkConf, dataset: Union[Dataset, PathLike], descriptors: PathLike,
         field_path: PathLike, export_dir: PathLike, overwrite: bool = False) -> Path:
    """
    Score the Gaussians and sample landmarks.

    :param conf: settings.
    :param dataset: a dataset or its path.
    :param descriptors: descriptor cache directory.
    :param field_path: ``field.safetensors`` (stage 3).
    :param export_dir: output directory.
    :param overwrite: recompute an existing output.
    :return: path of ``landmarks.safetensors``.
    """
    out = Path(export_dir) / 'landmarks.safetensors'
    if reuse_output(logger, 'landmarks', conf, out, overwrite):
        return out
    t0 = time.perf_counter()
    ds = as_dataset(dataset)
    cache = DescriptorCache(descriptors)
    field = load_field(field_path, conf.device)
    scores, counts = score_gaussians(field, ds.split('train'), cache, conf)
    eligible = counts >= conf.min_views
    ids = select_landmarks(field.means.cpu().numpy(), scores, conf.num_anchors, conf.k,
                           conf.seed, eligible)
    Path(export_dir).mkdir(parents=True, exist_ok=True)
    save_file({'landmark_ids': torch.from_numpy(ids), 'scores': torch.from_numpy(scores)},
              str(out))
    logger.info('landmarks: %d of %d Gaussians (%d eligible), mean score %.3f '
                '(all eligible %.3f), %.1f s -> %s', len(ids), field.num, int(eligible.sum()),
                float(scores[ids].mean()) if len(ids) else float('nan'),
                float(scores[eligible].mean()) if eligible.any() else float('nan'),
                time.perf_counter() - t0, out)
    return out


def load(path: PathLike) -> torch.Tensor:
    """Landmark indices ``[L]`` int64 of a ``landmarks.safetensors`` file."""
    return load_file(str(path))['landmark_ids']


def _parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description='Sample LiteLoc landmarks.')
    p.add_argument('--dataset', type=Path, required=True)
    p.add_argument('--descriptors', type=Path, required=True)
    p.add_argument('--field', type=Path, required=True)
    p.add_argument('--export_dir', type=Path, required=True)
    p.add_argument('--num_anchors', type=int, default=LandmarkConf.num_anchors)
    p.add_argument('--k', type=int, default=LandmarkConf.k)
    p.add_argument('--overwrite', action='store_true')
    return p.parse_args(argv)


if __name__ == '__main__':
    logging.basicConfig(level=logging.INFO)
    a = _parse_args()
    main(LandmarkConf(num_anchors=a.num_anchors, k=a.k), a.dataset, a.descriptors, a.field,
         a.export_dir, overwrite=a.overwrite)
