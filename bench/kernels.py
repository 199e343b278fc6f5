# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Micro-benchmark of the localizer's non-render kernels, old tree against this one, interleaved.

Every lever runs on the same inputs in one process, round by round (its variants in an order
rotated every round), so machine load hits all rows alike: compare the ratios. Inputs at the
640x480 working size: XFeat on a redkitchen image (``--image``, else a generated texture); the
coarse grids are the 60x80 descriptor maps of two images a few frames apart; sparse
matching takes 2,048 keypoints against 16,384 landmarks; the windowed coarse and fine
kernels and the lifting take the grids of a rendered-like view.

Run it twice, once as is and once with ``LITELOC_CPU_ISA=avx2``::

    PYTHONPATH=$PWD python bench/kernels.py --baseline-src /work/baseline_src --json out.json
"""

import argparse
import json
from pathlib import Path
import statistics
import time

import baseline_tree
import cv2
from liteloc_ros.camera import Camera
from liteloc_ros.cpu import cpu_report
from liteloc_ros.localization import matching
from liteloc_ros.networks.features import channel_mean, DescriptorExtractor
import numpy as np
import torch
import torch.nn.functional as F


def load_baseline(src: Path):
    """Import another source tree's matching and features modules (:mod:`baseline_tree`)."""
    return (baseline_tree.module(src, 'localization.matching'),
            baseline_tree.module(src, 'networks.features'))


def texture(h: int, w: int, seed: int) -> np.ndarray:
    """Multi-scale smooth noise as an RGB uint8 image."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for s in (4, 16, 64):
        n = rng.random((h // s + 2, w // s + 2)).astype(np.float32)
        img += cv2.resize(n, (w + 2 * s, h + 2 * s), interpolation=cv2.INTER_CUBIC)[s:s + h,
                                                                                    s:s + w]
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return np.repeat(img.astype(np.uint8)[..., None], 3, axis=2)


def images(paths):
    """Two RGB images: the given files, or generated textures."""
    if paths:
        return [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in paths]
    return [texture(480, 640, 0), np.roll(texture(480, 640, 0), (6, 9), (0, 1))]


def levers(base_m, base_f, imgs):
    """``{lever: {variant: callable}}``, the baseline variant first."""
    new32 = DescriptorExtractor(precision='fp32')
    new_auto = DescriptorExtractor(precision='auto')
    old = base_f.DescriptorExtractor() if base_f else None
    with torch.inference_mode():
        qa = new32(imgs[0]).permute(1, 2, 0).contiguous()
        ra = new32(imgs[1]).permute(1, 2, 0).contiguous()
    valid = torch.ones(ra.shape[:2], dtype=torch.bool)
    valid[:, :10] = False                         # ~85 % of the cells, as a typical render
    g = torch.Generator().manual_seed(0)
    kp = qa.reshape(-1, qa.shape[-1])[torch.randperm(qa.shape[0] * qa.shape[1], generator=g)
                                      [:2048]]
    land = F.normalize(torch.randn(16384, qa.shape[-1], generator=g), dim=1)
    land[:4000] = ra.reshape(-1, ra.shape[-1])[:4000]
    up = (qa.shape[0] * 2, qa.shape[1] * 2)       # fine level of a 160x120 render
    qf, rf = matching.upsample_map(qa, *up), matching.upsample_map(ra, *up)
    coarse = matching.coarse_match_local(qa, ra, valid, radius=2)
    rv = F.interpolate(valid[None, None].float(), size=up)[0, 0] > 0.5
    cam = Camera.pinhole(160, 120, 131.25, 131.25, 80.0, 60.0)
    depth = np.random.default_rng(1).uniform(1.0, 3.0, (120, 160))
    uv = np.random.default_rng(2).uniform(0, 160, (5000, 2)) * [1.0, 0.75]
    T = np.eye(4)
    out = {
        'grey': {'numpy mean': lambda: imgs[0].astype(np.float32).mean(axis=2)},
        'xfeat': {},
        'sparse': {},
        'coarse': {},
        'coarse_local': {},
        'fine': {},
        'lift': {},
    }
    out['grey']['cv2 channel sums'] = lambda: channel_mean(imgs[0])
    if old is not None:
        out['xfeat']['baseline'] = lambda: old.describe(imgs[0])
        out['sparse']['baseline'] = lambda: base_m.sparse_match(kp, land)
        out['coarse']['baseline'] = lambda: base_m.coarse_match(qa, ra, valid)
        out['coarse_local']['baseline'] = lambda: base_m.coarse_match_local(qa, ra, valid, 2)
        out['fine']['baseline'] = lambda: base_m.fine_match(qf, rf, coarse, 2,
                                                            rendered_valid=rv)
        out['lift']['baseline'] = lambda: base_m.lift_to_world(uv, depth, cam, T)
    out['xfeat']['new fp32'] = lambda: new32.describe(imgs[0])
    out['xfeat']['new auto'] = lambda: new_auto.describe(imgs[0])
    for p in ('fp32', 'auto'):
        out['sparse'][f'new {p}'] = lambda p=p: matching.sparse_match(kp, land, precision=p)
        out['coarse'][f'new {p}'] = lambda p=p: matching.coarse_match(qa, ra, valid,
                                                                      precision=p)
    out['coarse_local']['new'] = lambda: matching.coarse_match_local(qa, ra, valid, 2)
    out['fine']['new'] = lambda: matching.fine_match(qf, rf, coarse, 2, rendered_valid=rv)
    out['lift']['new'] = lambda: matching.lift_to_world(uv, depth, cam, T)
    return out


def main(argv=None) -> None:
    """Parse the arguments, run the interleaved rounds, print and write the table."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--baseline-src', type=Path, default=None,
                   help='source tree whose liteloc_ros is the baseline row')
    p.add_argument('--image', type=Path, nargs=2, default=None,
                   help='two RGB images 640x480 (default: generated textures)')
    p.add_argument('--rounds', type=int, default=15)
    p.add_argument('--threads', type=int, default=2)
    p.add_argument('--only', nargs='*', default=None, help='levers to run (default: all)')
    p.add_argument('--json', type=Path, default=None, help='write the results here')
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    base_m, base_f = load_baseline(args.baseline_src) if args.baseline_src else (None, None)
    table = levers(base_m, base_f, images(args.image))
    if args.only:
        table = {k: v for k, v in table.items() if k in args.only}
    times = {k: {n: [] for n in v} for k, v in table.items()}
    with torch.inference_mode():
        for fs in table.values():                 # warm-up: compile, allocate
            for f in fs.values():
                f()
        for r in range(args.rounds):
            for lever, fs in table.items():
                names = list(fs)
                for name in names[r % len(names):] + names[:r % len(names)]:   # rotated
                    f = fs[name]
                    t = time.perf_counter()
                    f()
                    times[lever][name].append(time.perf_counter() - t)
    rows = []
    for lever, vs in times.items():
        ref = statistics.median(next(iter(vs.values())))
        for name, ts in vs.items():
            med = statistics.median(ts)
            rows.append({'lever': lever, 'variant': name, 'median_ms': 1e3 * med,
                         'ratio': med / ref})
            print(f'{lever:13s} {name:18s} {1e3 * med:8.2f} ms  x{med / ref:.2f}')
    if args.json:
        args.json.write_text(json.dumps({'cpu': cpu_report(), 'threads': args.threads,
                                         'rounds': args.rounds, 'rows': rows}, indent=1))


if __name__ == '__main__':
    main()
