# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
What each way of matching gives PnP far from the mapping path, at the true pose; prints JSON.

Per query (the dataset's test split) and per matcher, the 2D-3D matches PnP-RANSAC would get,
judged at the ground-truth pose: how many there are, the fraction that are true (reprojecting
within the sparse PnP threshold), and the strongest wrong consensus (the most inliers a
RANSAC finds among the wrong matches alone: what a wrong pose could show). Matchers:

- ``landmarks``: the scene detector's keypoints against the field's landmark bank, nearest
  neighbour (the sparse stage);
- ``views_mnn``: XFeat keypoints against each of the ``views.top_k`` retrieved keyframes' view
  points, mutual nearest neighbours with the ratio test, pooled;
- ``views_lighterglue``: the same keyframes, matched by LighterGlue;
- ``sift``: the classical peer (``bench/sift_peer.py``): RootSIFT against its top 5 retrieved
  images, ratio and mutual test, pooled (its map built once in ``--sift-dir``).

Run: ``python bench/view_matching.py --map MAP --dataset SPLIT --out view_matching.json``.
"""

import argparse
import json
from pathlib import Path
import sys
from typing import Callable, Dict, Tuple

import landmarks     # a sibling script, as sift_peer
from liteloc_ros.datasets import load_dataset, read_image
from liteloc_ros.localization import matching
from liteloc_ros.localization.config import LocalizerConfig, pixel_scale
from liteloc_ros.localization.localizer import Localizer
from liteloc_ros.localization.pnp import estimate_pose, reprojection_errors
from liteloc_ros.overrides import with_overrides
import numpy as np
import sift_peer     # a sibling script (bench/ is the script's path)
from tqdm import tqdm

Matches = Tuple[np.ndarray, np.ndarray, object]       # p2d [M, 2], p3d [M, 3], camera


def landmark_matches(loc: Localizer, q) -> Matches:
    """Return the sparse stage's keypoint-to-landmark matches of a described query."""
    uv, qd = landmarks.query_keypoints(loc, q.desc)
    m = matching.sparse_match(qd, loc.landmark_desc, precision='fp32')
    return (uv[m.query_idx].double().numpy(), loc.landmark_xyz[m.landmark_idx.numpy()],
            q.camera)


def view_matches(loc: Localizer, q, matcher: str) -> Matches:
    """Return the pooled per-view matches of a described query to its keyframes."""
    cfg = with_overrides(loc.config, {'views.matcher': matcher}).views
    vm = loc.view_matcher
    keys = vm.retrieve(q.desc, cfg.top_k)
    pooled = vm.match(q.keypoints.get(), q.camera, keys, cfg)
    return pooled.p2d, pooled.p3d, q.camera


def judge(p2d: np.ndarray, p3d: np.ndarray, camera, T_cw: np.ndarray,
          threshold_px: float) -> Dict[str, float]:
    """Count one query's matches, the true ones and the strongest wrong consensus."""
    err, _ = reprojection_errors(T_cw, p2d, p3d, camera.K)
    true = err < threshold_px
    wrong = estimate_pose(p2d[~true], p3d[~true], camera, threshold_px=threshold_px,
                          min_inliers=6, max_iters=2000)
    return {'matches': int(len(p2d)), 'true': int(true.sum()),
            'true_fraction': float(true.mean()) if len(true) else 0.0,
            'wrong_consensus': int(wrong.num_inliers)}


def measure(loc: Localizer, smap, frames, threshold_px: float) -> Dict[str, list]:
    """Return per matcher the :func:`judge` record of every query."""
    rec: Dict[str, list] = {'landmarks': [], 'views_mnn': [], 'views_lighterglue': [],
                            'sift': []}
    for fr in tqdm(frames, desc='queries', unit='query'):
        image = read_image(fr.image_path)
        q = loc.describe(image, fr.camera)
        px = threshold_px * pixel_scale(q.camera)
        runs: Dict[str, Callable[[], Matches]] = {
            'landmarks': lambda: landmark_matches(loc, q),
            'views_mnn': lambda: view_matches(loc, q, 'mnn'),
            'views_lighterglue': lambda: view_matches(loc, q, 'lighterglue'),
        }
        for name, run in runs.items():
            p2d, p3d, cam = run()
            rec[name].append(dict(judge(p2d, p3d, cam, fr.T_cw, px), name=fr.name))
        if smap is not None:
            p2d, p3d = smap.matches(image)
            rec['sift'].append(dict(judge(p2d, p3d, fr.camera, fr.T_cw,
                                          smap.config['pnp_threshold_px']), name=fr.name))
    return {k: v for k, v in rec.items() if v}


def summary(rows: list) -> Dict[str, float]:
    """Summarise the queries: medians, and how many have fewer than 20 true matches."""
    def med(k):
        return float(np.median([r[k] for r in rows]))
    return {'queries': len(rows), 'median_matches': med('matches'), 'median_true': med('true'),
            'median_true_fraction': med('true_fraction'),
            'median_wrong_consensus': med('wrong_consensus'),
            'true_below_20': int(sum(r['true'] < 20 for r in rows)),
            'true_above_wrong': float(np.mean([r['true'] > r['wrong_consensus'] for r in rows]))}


def main(argv=None) -> int:
    """Measure every matcher on the queries, print (and write) the JSON record."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    p.add_argument('--map', type=Path, required=True)
    p.add_argument('--dataset', type=Path, required=True)
    p.add_argument('--sift-dir', type=Path, default=None, help='SIFT peer map (built if new)')
    p.add_argument('--limit', type=int, default=0, help='first queries only (0: all)')
    p.add_argument('--out', type=Path)
    a = p.parse_args(argv)
    loc = Localizer(a.map, LocalizerConfig(precision='fp32'))
    if not loc.view_matcher.available:
        raise SystemExit(f'{a.map}: no view points (map it again with this version)')
    ds = load_dataset(a.dataset)
    smap = None
    if a.sift_dir is not None:
        npz = a.sift_dir / 'map.npz'
        smap = sift_peer.SiftMap.load(npz) if npz.exists() else \
            sift_peer.build(ds.split('train'), a.sift_dir)
    frames = ds.split('test')
    frames = frames[:a.limit] if a.limit else frames
    rec = measure(loc, smap, frames, loc.config.sparse.threshold_px)
    out = {'map': str(a.map), 'dataset': str(a.dataset),
           'threshold_px': loc.config.sparse.threshold_px, 'views_top_k': loc.config.views.top_k,
           'summary': {k: summary(v) for k, v in rec.items()}, 'per_query': rec}
    text = json.dumps(out, indent=1)
    if a.out:
        a.out.write_text(text)
    print(json.dumps(out['summary'], indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
