# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Landmark descriptors against the teacher's: the sparse inlier rate at the true pose; prints JSON.

For a map and its work directory (the descriptor cache of mapping stage 1), every landmark's
teacher descriptors are sampled at its visible projections in the mapping views
(:func:`liteloc_ros.mapping.landmarks.visible_projections`, up to ``--views`` evenly spaced
views), with the direction it is seen from. Banks of landmark descriptors:

- ``field``: the field's features at the landmarks (what the localizer matches);
- ``teacher_mean``: the normalised mean of each landmark's teacher descriptors (one per
  landmark: the same size as ``field``);
- ``teacher_modes_K``: the means of up to K clusters of its viewing directions (k-means on
  the unit sphere, farthest-point start), each with the landmark's 3D point.

Per query (the dataset's test split, ``--limit``): the scene detector's keypoints matched to
each bank as the sparse stage does (top-1 cosine, float32) and the fraction of matches whose
landmark projects within the sparse PnP threshold of the keypoint at the ground-truth pose:
the inlier ratio PnP-RANSAC could at best find. Also per bank the sparse matching time.

Run: ``python bench/landmarks.py --map maps/scene.liteloc --dataset /data/scene
--out landmarks.json`` (the work directory defaults to ``MAP.work``).
"""

import argparse
import json
from pathlib import Path
import time
from typing import Dict, Tuple

from liteloc_ros.datasets import load_dataset, read_image
from liteloc_ros.localization import matching
from liteloc_ros.localization.config import LocalizerConfig, pixel_scale
from liteloc_ros.localization.localizer import Localizer
from liteloc_ros.localization.pnp import reprojection_errors
from liteloc_ros.mapping.descriptors import DescriptorCache, sample_descriptors
from liteloc_ros.mapping.landmarks import visible_projections
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

Bank = Tuple[torch.Tensor, np.ndarray]        # descriptors [B, D], their points [B, 3]


def observations(loc: Localizer, frames, cache: DescriptorCache, views: int):
    """``(landmark index, teacher descriptor, unit direction to the camera)`` of every sighting."""
    field, ids = loc.field, torch.as_tensor(loc.map.landmark_ids, dtype=torch.long)
    inv = torch.full((field.num,), -1, dtype=torch.long)
    inv[ids] = torch.arange(len(ids))
    xyz = loc.landmark_xyz
    sel = np.unique(np.linspace(0, len(frames) - 1, min(views, len(frames))).round().astype(int))
    lm, desc, dirs = [], [], []
    for i in tqdm(sel, desc='sightings', unit='view'):
        fr = frames[i]
        vis, uv = visible_projections(field, cache.grid_camera(fr), fr.T_cw, ids=ids)
        if vis.numel() == 0:
            continue
        j = inv[vis].numpy()
        T = np.asarray(fr.T_cw)
        v = (-T[:3, :3].T @ T[:3, 3])[None] - xyz[j]
        lm.append(j)
        desc.append(sample_descriptors(cache.load(fr.name), uv).half())
        dirs.append((v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32))
    lm = np.concatenate(lm)
    order = np.argsort(lm, kind='stable')
    return lm[order], torch.cat(desc).float()[order], np.concatenate(dirs)[order]


def direction_clusters(dirs: np.ndarray, k: int, iters: int = 5) -> np.ndarray:
    """Cluster labels of unit directions ``[n, 3]``: spherical k-means, farthest-point start."""
    cent = [dirs[0]]
    for _ in range(1, min(k, len(dirs))):
        cent.append(dirs[np.argmin(np.max(np.stack([dirs @ c for c in cent]), 0))])
    cent = np.stack(cent)
    for _ in range(iters):
        lab = np.argmax(dirs @ cent.T, 1)
        cent = np.stack([dirs[lab == c].mean(0) if (lab == c).any() else cent[c]
                         for c in range(len(cent))])
        cent /= np.maximum(np.linalg.norm(cent, axis=1, keepdims=True), 1e-9)
    return np.argmax(dirs @ cent.T, 1)


def teacher_bank(loc: Localizer, obs, k: int) -> Bank:
    """Means of up to ``k`` viewing-direction clusters per landmark (``field`` where unseen)."""
    lm, desc, dirs = obs
    L = len(loc.landmark_xyz)
    starts = np.searchsorted(lm, np.arange(L + 1))
    out_d, out_j = [], []
    for j in range(L):
        a, b = starts[j], starts[j + 1]
        if b == a:
            out_d.append(loc.landmark_desc[j])
            out_j.append(j)
            continue
        lab = direction_clusters(dirs[a:b], k) if k > 1 else np.zeros(b - a, dtype=int)
        for c in np.unique(lab):
            out_d.append(F.normalize(desc[a:b][torch.from_numpy(lab == c)].mean(0), dim=0))
            out_j.append(j)
    return torch.stack(out_d), loc.landmark_xyz[np.asarray(out_j)]


def query_keypoints(loc: Localizer, desc: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Return the scene detector's keypoints of a descriptor map and their descriptors."""
    cfg = loc.config.sparse
    uv, _, _ = loc.detector.detect(desc, top_k=cfg.top_k, nms_radius=int(round(
        cfg.nms_radius_px / loc.detector.stride)))
    return uv, matching.sample_descriptors(desc, uv, loc.stride)


def inlier_rates(loc: Localizer, frames, banks: Dict[str, Bank], limit: int) -> Dict:
    """Per bank: per-query inlier ratio at the true pose and matching seconds."""
    cfg = loc.config.sparse
    rec = {k: {'ratio': [], 'seconds': []} for k in banks}
    for fr in tqdm(frames[:limit] if limit else frames, desc='queries', unit='query'):
        q = loc.describe(read_image(fr.image_path), fr.camera)
        cam, T = q.camera, np.asarray(fr.T_cw)
        uv, qd = query_keypoints(loc, q.desc)
        for name, (d, xyz) in banks.items():
            t0 = time.perf_counter()
            m = matching.sparse_match(qd, d, precision='fp32')
            rec[name]['seconds'].append(time.perf_counter() - t0)
            err, _ = reprojection_errors(T, uv[m.query_idx].double().numpy(),
                                         xyz[m.landmark_idx.numpy()], cam.K)
            ok = err < cfg.threshold_px * pixel_scale(cam)         # inf behind the camera
            rec[name]['ratio'].append(float(ok.mean()) if len(ok) else 0.0)
    return rec


def main(argv=None) -> int:
    """Build the banks, measure them on the queries, print (and write) the JSON record."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    p.add_argument('--map', type=Path, required=True)
    p.add_argument('--dataset', type=Path, required=True)
    p.add_argument('--work-dir', type=Path, help="the map's work directory (MAP.work)")
    p.add_argument('--views', type=int, default=300, help='mapping views sampled')
    p.add_argument('--modes', type=int, nargs='*', default=[3], help='K of teacher_modes_K')
    p.add_argument('--limit', type=int, default=0, help='first queries only (0: all)')
    p.add_argument('--out', type=Path)
    a = p.parse_args(argv)
    work = a.work_dir or Path(str(a.map) + '.work')
    caches = sorted((work / 'descriptors').glob('*/info.json'))
    if not caches:
        raise SystemExit(f'{work}: no descriptor cache (mapping stage 1) under descriptors/')
    loc = Localizer(a.map, LocalizerConfig(precision='fp32'))
    ds = load_dataset(a.dataset)
    obs = observations(loc, ds.split('train'), DescriptorCache(caches[0].parent), a.views)
    banks = {'field': (loc.landmark_desc, loc.landmark_xyz),
             'teacher_mean': teacher_bank(loc, obs, 1)}
    for k in a.modes:
        banks[f'teacher_modes_{k}'] = teacher_bank(loc, obs, k)
    rec = inlier_rates(loc, ds.split('test'), banks, a.limit)
    out = {'map': str(a.map), 'dataset': str(a.dataset), 'views': a.views,
           'sightings': int(len(obs[0])), 'banks': {}}
    for name, r in rec.items():
        v = np.asarray(r['ratio'])
        out['banks'][name] = {
            'descriptors': int(len(banks[name][0])), 'median_ratio': float(np.median(v)),
            'mean_ratio': float(v.mean()), 'below_0.05': float(np.mean(v < 0.05)),
            'median_match_s': float(np.median(r['seconds'])), 'per_query': r['ratio']}
    text = json.dumps(out, indent=1)
    if a.out:
        a.out.write_text(text)
    print(text)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
