# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Benchmark of :func:`liteloc_ros.gaussians.rendering.render` on synthetic room-like scenes.

Prints one JSON row per (N, D, resolution, backend):
``{N, D, width, height, backend, n_visible, n_isect, fwd_s, fwd_bwd_s, peak_rss_mb, ...}``.
Each row runs in a fresh subprocess so that ``peak_rss_mb`` is that configuration's own peak;
times are medians over ``--repeats`` runs after one warm-up call (the warm-up also triggers the
numba JIT, or loads it from its on-disk cache, and is reported as ``first_call_s``).

With ``--baseline-src TREE`` it instead times inference renders (``torch.no_grad()``) of this
tree and of another source tree's ``liteloc_ros`` in one process, alternating the two call by
call, per resolution and thread count, and prints one row each with both medians, their ratio
and the largest difference between the two renders:
``{N, width, height, threads, n_isect, base_ms, new_ms, speedup, base_cpu_ms, new_cpu_ms,
cpu_speedup, max_diff_features, ...}`` (``*_ms`` wall time, ``*_cpu_ms`` process CPU time,
which a machine shared with other jobs inflates less).

Usage: ``python bench/render.py [--quick] [--backends torch numba] [--out rows.json]``;
``python bench/render.py --baseline-src /path/to/old/tree [--sizes 160x120 320x240]
[--threads 1 2] [--n 60000] [--sigma-px 1.5]``
"""

import argparse
import json
import logging
import math
from pathlib import Path
import platform
import resource
import statistics
import subprocess
import sys
import time

import baseline_tree
from liteloc_ros.gaussians.gaussian_field import GaussianField
from liteloc_ros.gaussians.rendering import render
import numba
import numpy as np
import torch

logger = logging.getLogger('bench.render')

CONFIGS = [(n, d, w, h) for n in (50_000, 200_000) for d in (64, 256)
           for (w, h) in ((80, 60), (160, 120), (640, 480))]
QUICK = [(50_000, 64, 80, 60), (50_000, 64, 640, 480)]
# fwd+bwd of the largest configs takes minutes per repeat on 2 cores; skipped and flagged
SKIP_BWD = {(200_000, 256, 640, 480)}


def room_scene(n: int, dim: int, seed: int = 0, sigma_px: float = 1.5):
    """
    Gaussians filling the view frustum of a 640x480 camera (f = 525) 1.5-5 m deep.

    Scales are set so that projected radii are a few pixels at 640x480, as in a trained
    indoor map; opacities and rotations are random.

    :param sigma_px: median standard deviation at 640x480 (pixels); the spread is 0.5-4 px
        for the default 1.5
    :return: (field, K for 640x480, cam_from_world)
    """
    g = torch.Generator().manual_seed(seed)
    f, w, h = 525.0, 640, 480
    z = 1.5 + 3.5 * torch.rand(n, generator=g) ** 0.7
    u = torch.rand(n, generator=g) * w
    v = torch.rand(n, generator=g) * h
    means = torch.stack([(u - w / 2) * z / f, (v - h / 2) * z / f, z], -1)
    # sigma ~ 1.5 px (0.5-4 px) at the Gaussian's depth
    sigma_px = torch.exp(math.log(sigma_px) + 0.5 * torch.randn(n, 3, generator=g))
    log_scales = torch.log(sigma_px * z[:, None] / f)
    field = GaussianField(means, torch.randn(n, 4, generator=g), log_scales,
                          1.5 * torch.randn(n, generator=g), torch.randn(n, dim, generator=g))
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    return field, K, np.eye(4)


def run_one(n: int, dim: int, width: int, height: int, backend: str, repeats: int,
            do_bwd: bool) -> dict:
    """Time one configuration in this process."""
    torch.manual_seed(0)
    field, K, T = room_scene(n, dim)
    K = K.copy()
    K[:2] *= width / 640.0

    def fwd():
        with torch.no_grad():
            return render(field, K, T, width, height, backend=backend)

    t0 = time.perf_counter()
    out = fwd()
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fwd()
        times.append(time.perf_counter() - t0)
    row = {'N': n, 'D': dim, 'width': width, 'height': height, 'backend': backend,
           'n_visible': int(out.info.visible_ids.numel()), 'n_isect': out.info.n_isect,
           'tile_size': out.info.tile_size,
           'mean_radius_px': float(out.info.radii.float().mean()),
           'first_call_s': round(first, 4), 'fwd_s': round(statistics.median(times), 4)}
    if do_bwd:
        f = field.clone().requires_grad_(True)
        wf = torch.randn(height, width, dim)
        times = []
        for _ in range(repeats):
            for t in f.tensors().values():
                t.grad = None
            t0 = time.perf_counter()
            o = render(f, K, T, width, height, backend=backend)
            ((o.features * wf).sum() + o.depth.sum() + o.alpha.sum()).backward()
            times.append(time.perf_counter() - t0)
        row['fwd_bwd_s'] = round(statistics.median(times), 4)
    else:
        row['fwd_bwd_s'] = None
        row['fwd_bwd_skipped'] = 'fwd+bwd takes minutes here on 2 cores; not run'
    row['peak_rss_mb'] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    row['repeats'] = repeats
    return row


def load_tree(src: Path):
    """
    Import the ``liteloc_ros`` package of another source tree (:mod:`baseline_tree`).

    :return: its ``render`` function and ``GaussianField`` class
    """
    return (baseline_tree.module(src, 'gaussians.rendering').render,
            baseline_tree.module(src, 'gaussians.gaussian_field').GaussianField)


def compare(src: Path, n: int, dim: int, sizes, threads, repeats: int, sigma_px: float):
    """
    Time this tree's and ``src``'s inference renders alternately in this process.

    :return: one row per (resolution, thread count)
    """
    base_render, BaseField = load_tree(src)
    field, K, T = room_scene(n, dim, sigma_px=sigma_px)
    base_field = BaseField(*(t.clone() for t in field.tensors().values()))
    rows = []
    for nt in threads:
        torch.set_num_threads(nt)
        numba.set_num_threads(nt)
        for w, h in sizes:
            Kw = K.copy()
            Kw[:2] *= w / 640.0
            with torch.no_grad():
                calls = {'base': lambda: base_render(base_field, Kw, T, w, h, backend='numba'),
                         'new': lambda: render(field, Kw, T, w, h, backend='numba')}
                outs = {k: f() for k, f in calls.items()}           # warm-up (JIT or cache)
                times = {k: [] for k in calls}
                cpu = {k: [] for k in calls}
                for _ in range(repeats):
                    for k, f in calls.items():
                        t0, c0 = time.perf_counter(), time.process_time()
                        f()
                        times[k].append(time.perf_counter() - t0)
                        cpu[k].append(time.process_time() - c0)
            b, a = (1e3 * statistics.median(times[k]) for k in ('base', 'new'))
            bc, ac = (1e3 * statistics.median(cpu[k]) for k in ('base', 'new'))
            row = {'N': n, 'D': dim, 'width': w, 'height': h, 'threads': nt,
                   'sigma_px_640': sigma_px, 'n_isect': outs['new'].info.n_isect,
                   'mean_alpha': round(float(outs['new'].alpha.mean()), 4),
                   'base_ms': round(b, 2), 'new_ms': round(a, 2), 'speedup': round(b / a, 2),
                   'base_cpu_ms': round(bc, 2), 'new_cpu_ms': round(ac, 2),
                   'cpu_speedup': round(bc / ac, 2), 'repeats': repeats}
            for name in ('features', 'depth', 'alpha'):
                d = getattr(outs['new'], name) - getattr(outs['base'], name)
                row[f'max_diff_{name}'] = float(d.abs().max())
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def main(argv=None) -> int:
    """Run the benchmark grid, each row in a subprocess, and print/write the JSON rows."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    p.add_argument('--quick', action='store_true', help='only the two 50k / D=64 targets')
    p.add_argument('--backends', nargs='+', default=['torch', 'numba'])
    p.add_argument('--repeats', type=int, default=3)
    p.add_argument('--out', help='also write all rows to this JSON file')
    p.add_argument('--single', help=argparse.SUPPRESS)
    p.add_argument('--baseline-src', type=Path,
                   help='compare inference renders with this source tree, interleaved')
    p.add_argument('--sizes', nargs='+', default=['160x120', '320x240'],
                   help='render sizes WxH of --baseline-src')
    p.add_argument('--threads', nargs='+', type=int, default=[1, 2],
                   help='thread counts of --baseline-src')
    p.add_argument('--n', type=int, default=60_000, help='Gaussians of --baseline-src')
    p.add_argument('--sigma-px', type=float, default=1.5,
                   help='median Gaussian sigma at 640x480 (pixels) of --baseline-src')
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format='%(message)s')
    if args.baseline_src:
        sizes = [tuple(int(v) for v in s.split('x')) for s in args.sizes]
        rows = compare(args.baseline_src, args.n, 64, sizes, args.threads, args.repeats,
                       args.sigma_px)
        if args.out:
            with open(args.out, 'w') as fh:
                json.dump({'meta': _meta(), 'rows': rows}, fh, indent=1)
        return 0
    if args.single:
        n, d, w, h, backend, bwd = json.loads(args.single)
        print(json.dumps(run_one(n, d, w, h, backend, args.repeats, bwd)))
        return 0
    rows = []
    for n, d, w, h in (QUICK if args.quick else CONFIGS):
        for backend in args.backends:
            spec = json.dumps([n, d, w, h, backend, (n, d, w, h) not in SKIP_BWD])
            res = subprocess.run([sys.executable, __file__, '--single', spec,
                                  '--repeats', str(args.repeats)],
                                 capture_output=True, text=True, check=False)
            if res.returncode != 0:
                logger.error('config %s failed: %s', spec, res.stderr[-2000:])
                continue
            row = json.loads(res.stdout.strip().splitlines()[-1])
            rows.append(row)
            print(json.dumps(row), flush=True)
    by_key = {}
    for r in rows:
        by_key.setdefault((r['N'], r['D'], r['width'], r['height']), {})[r['backend']] = r
    for key, rs in by_key.items():
        if 'torch' in rs and 'numba' in rs:
            cmp = {'compare': 'numba_vs_torch', 'N': key[0], 'D': key[1], 'width': key[2],
                   'height': key[3]}
            for k in ('fwd_s', 'fwd_bwd_s'):
                a, b = rs['torch'].get(k), rs['numba'].get(k)
                cmp[f'torch_{k}'], cmp[f'numba_{k}'] = a, b
                cmp[f'speedup_{k}'] = round(a / b, 2) if a and b else None
            cmp['torch_peak_rss_mb'] = rs['torch']['peak_rss_mb']
            cmp['numba_peak_rss_mb'] = rs['numba']['peak_rss_mb']
            rows.append(cmp)
            print(json.dumps(cmp), flush=True)
    if args.out:
        with open(args.out, 'w') as fh:
            json.dump({'meta': _meta(), 'rows': rows}, fh, indent=1)
    return 0


def _meta() -> dict:
    """Machine description written beside the rows."""
    return {'machine': platform.platform(), 'python': platform.python_version(),
            'cpus': __import__('os').cpu_count()}


if __name__ == '__main__':
    sys.exit(main())
