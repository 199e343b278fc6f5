# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

r"""
Benchmark of ``liteloc-map``: time per phase, peak RSS, map size and held-out fidelity.

Maps a dataset in this process (or, with ``--reuse``, evaluates an existing map file and takes
the phase times from its metadata) and prints one JSON object. Held-out fidelity: for every
test-split frame (never used in training) the field is rendered at the ground-truth pose at
the descriptor resolution and compared with the descriptors extracted from the image: mean
cosine similarity over the pixels with rendered alpha > 0.5, and the fraction of such pixels
(coverage); where the frames have depth, the rendered depth's relative error against the
measured depth resampled onto the same grid (median of ``|d_render - d| / d`` over pixels with
alpha > 0.5 and a measurement; 7-Scenes depth is not registered to colour, so this error has a
floor of the few-centimetre offset between the two cameras). The same is reported for a subset
of training views, and the detector's time on one query descriptor map. With ``--curve``, the
held-out figures are also computed for every training snapshot
(``train.snapshot_steps``, ``field_<step>.safetensors`` in the work directory), so a preset's
step count can be read off a curve.

Example::

    python bench/map.py --dataset /data/7scenes/redkitchen \\
        --out /maps/redkitchen.liteloc --json bench_map_redkitchen.json
"""

import argparse
import json
import logging
import os
from pathlib import Path
import platform
import resource
import time
from typing import Dict, List, Optional

from liteloc_ros.datasets import Frame, load_dataset, read_image
from liteloc_ros.gaussians.gaussian_field import load_field
from liteloc_ros.gaussians.rendering import render
from liteloc_ros.mapfile import load_map
from liteloc_ros.mapping import pipeline
from liteloc_ros.mapping.descriptors import grid_camera
from liteloc_ros.mapping.train_views import grid_depth
from liteloc_ros.networks.detector import SceneDetector
from liteloc_ros.networks.features import DescriptorExtractor
import numpy as np
import torch

logger = logging.getLogger('bench.map')


def fidelity(field, frames: List[Frame], ext: DescriptorExtractor,
             min_alpha: float = 0.5) -> Dict[str, float]:
    """Mean cosine similarity and depth error (alpha > min_alpha) and coverage over frames."""
    sims, cover, render_s, depth_err = [], [], [], []
    for f in frames:
        image = f.camera.undistort_image(read_image(f.image_path))
        desc, size = ext.describe(image)
        cam = grid_camera(f.camera, size, ext.stride)
        t = time.perf_counter()
        with torch.no_grad():
            r = render(field, cam.K, f.T_cw, cam.width, cam.height)
        render_s.append(time.perf_counter() - t)
        hit = r.alpha > min_alpha
        cover.append(float(hit.float().mean()))
        if bool(hit.any()):
            sims.append(float((r.features * desc.permute(1, 2, 0)).sum(-1)[hit].mean()))
        d = grid_depth(f, cam)
        if d is not None:
            d = torch.from_numpy(d)
            m = hit & (d > 0)
            if bool(m.any()):
                depth_err.append(float(((r.depth - d).abs() / d)[m].median()))
    return {'similarity': float(np.mean(sims)) if sims else 0.0,
            'depth_rel_error': float(np.median(depth_err)) if depth_err else None,
            'similarity_median': float(np.median(sims)) if sims else 0.0,
            'coverage': float(np.mean(cover)) if cover else 0.0, 'frames': len(frames),
            'render_ms': 1000 * float(np.median(render_s)) if render_s else 0.0}


def detector_ms(det: SceneDetector, dim: int, h: int, w: int) -> float:
    """Median time of one detection (network + NMS + top-k) on an ``[dim, h, w]`` map."""
    x = torch.nn.functional.normalize(torch.randn(dim, h, w), dim=0)
    for _ in range(3):
        det.detect(x)
    runs = []
    for _ in range(20):
        t = time.perf_counter()
        det.detect(x)
        runs.append(time.perf_counter() - t)
    return 1000 * float(np.median(runs))


def main(argv: Optional[List[str]] = None) -> Dict:
    """Run the benchmark; returns (and prints) the JSON record."""
    p = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    p.add_argument('--dataset', type=Path, required=True)
    p.add_argument('--out', type=Path, required=True, help='map file (written or reused)')
    p.add_argument('--conf', default=None, choices=sorted(pipeline.confs))
    p.add_argument('--steps', type=int, default=None)
    p.add_argument('--work-dir', type=Path, default=None)
    p.add_argument('--reuse', action='store_true', help='evaluate an existing map file')
    p.add_argument('--train-views', type=int, default=20, help='training views to score')
    p.add_argument('--curve', action='store_true',
                   help='also score every training snapshot on the held-out frames')
    p.add_argument('--json', type=Path, default=None, help='also write the record here')
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO,
                        format='%(asctime)s %(levelname)s %(name)s: %(message)s')
    ds = load_dataset(args.dataset)
    name = args.conf or pipeline.preset_for_format(ds.format)
    conf = pipeline.with_overrides(pipeline.get_conf(name), steps=args.steps)
    t0 = time.perf_counter()
    mapped = False
    if not (args.reuse and args.out.is_file()):
        pipeline.main(conf, args.dataset, args.out, work_dir=args.work_dir, overwrite=True)
        mapped = True
    wall = time.perf_counter() - t0
    peak_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    m = load_map(args.out)
    field = m.field.to(dtype=torch.float32)
    ext = DescriptorExtractor.from_info(m.meta['backbone'])
    test = ds.split('test')
    train = ds.split('train')
    sel = np.unique(np.linspace(0, len(train) - 1, min(args.train_views, len(train)))
                    .round().astype(int))
    held_out = fidelity(field, test, ext)
    train_fid = fidelity(field, [train[i] for i in sel], ext)
    det = SceneDetector.from_state_dict(m.detector_state)
    W, H = ext.input_size(train[0].camera.width, train[0].camera.height)
    training = m.meta.get('training', {})
    record = {
        'dataset': str(args.dataset), 'map': str(args.out), 'preset': m.meta.get('preset'),
        'mapped_in_this_run': mapped, 'wall_s': wall if mapped else None,
        'phase_s': training.get('phase_s'), 'steps': training.get('steps'),
        'final_loss': training.get('final_loss'),
        'peak_rss_mb': peak_rss if mapped else None,
        'num_gaussians': m.field.num, 'num_init': training.get('num_init'),
        'num_landmarks': int(m.landmark_ids.numel()),
        'map_mb': args.out.stat().st_size / 1e6,
        'held_out': held_out, 'train_views': train_fid,
        'detector_ms': detector_ms(det, ext.dim, H // ext.stride, W // ext.stride),
        'machine': {'cpus': os.cpu_count(), 'load_avg': os.getloadavg(),
                    'torch_threads': torch.get_num_threads(), 'python': platform.python_version(),
                    'torch': torch.__version__},
        'conf': m.meta.get('conf'),
    }
    if args.curve:
        work = args.work_dir or args.out.with_name(args.out.name + '.work')
        record['curve'] = [dict(fidelity(load_field(p).to(dtype=torch.float32), test, ext),
                                step=int(p.stem.split('_')[1]))
                           for p in sorted((Path(work) / 'train').glob('field_*.safetensors'))]
        record['curve'].append(dict(held_out, step=training.get('steps')))
    text = json.dumps(record, indent=1)
    if args.json:
        args.json.write_text(text)
    print(text)
    return record


if __name__ == '__main__':
    main()
