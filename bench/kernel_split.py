# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The numba kernels split into helpers, against their unsplit versions, timed in one process.

``_forward_splat_kernel`` (:mod:`liteloc_ros.gaussians._backend_numba`) and ``fine_windows``
(:mod:`liteloc_ros.localization._kernels`) call helpers compiled inline; the split must cost
no speed. The unsplit kernels come from ``git archive`` of ``--baseline-rev`` (imported with
:mod:`baseline_tree`), the split ones from this tree. Both take the same arguments, captured
from this tree's inference render of a synthetic room (:func:`render.room_scene`) and its fine
match of random maps, and are called alternately, the order rotated every round, so that the
machine's load hits both alike. Prints one JSON object: per case each one's median wall and
process CPU times and its fastest call, their ratios, and whether the outputs are bitwise equal.

Usage: ``PYTHONPATH=$PWD python bench/kernel_split.py [--baseline-rev 40dc920]
[--threads 2] [--rounds 15] [--json out.json]``
"""

import argparse
import json
from pathlib import Path
import statistics
import subprocess
import tempfile
import time

import baseline_tree
from liteloc_ros.cpu import cpu_report
from liteloc_ros.gaussians import _backend_numba
from liteloc_ros.gaussians.rendering import render
from liteloc_ros.localization import _kernels, matching
import numba
import numpy as np
import render as render_bench
import torch
import torch.nn.functional as F

REPO = Path(__file__).resolve().parents[1]


def baseline(rev: str, root: Path):
    """
    Extract ``liteloc_ros`` of commit ``rev`` under ``root`` and import its two kernel modules.

    :return: the old ``_backend_numba`` and ``_kernels`` modules
    """
    archive = subprocess.run(['git', '-C', str(REPO), 'archive', rev, 'liteloc_ros'],
                             check=True, capture_output=True).stdout
    subprocess.run(['tar', '-x', '-C', str(root)], input=archive, check=True)
    return (baseline_tree.module(root, 'gaussians._backend_numba'),
            baseline_tree.module(root, 'localization._kernels'))


def capture(module, name: str, call) -> tuple:
    """Run ``call`` with ``module.name`` recording its arguments; return the first call's."""
    real, seen = getattr(module, name), []

    def record(*args):
        seen.append(args)
        return real(*args)
    setattr(module, name, record)
    try:
        call()
    finally:
        setattr(module, name, real)
    return seen[0]


def splat_args(width: int, height: int, n: int, dim: int) -> tuple:
    """Arguments of the splat kernel in an inference render of :func:`render.room_scene`."""
    field, K, T = render_bench.room_scene(n, dim)
    K = K.copy()
    K[:2] *= width / 640.0
    with torch.no_grad():
        return capture(_backend_numba, '_forward_splat_kernel',
                       lambda: render(field, K, T, width, height, backend='numba'))


def fine_args(window: int, dim: int) -> tuple:
    """
    Arguments of ``fine_windows`` for a 60x80 grid: random maps, the rendered one shifted.

    The fine maps are the coarse ones upsampled to ``window`` pixels per cell; the coarse
    matches are :func:`matching.coarse_match_local`'s, with the left 10 cells invalid.
    """
    g = torch.Generator().manual_seed(0)
    qa = F.normalize(torch.randn(60, 80, dim, generator=g), dim=-1)
    ra = F.normalize(torch.roll(qa, (1, 2), (0, 1)) + 0.3 * torch.randn(60, 80, dim,
                                                                        generator=g), dim=-1)
    valid = torch.ones(60, 80, dtype=torch.bool)
    valid[:, :10] = False
    up = (60 * window, 80 * window)
    qf, rf = matching.upsample_map(qa, *up), matching.upsample_map(ra, *up)
    rv = F.interpolate(valid[None, None].float(), size=up)[0, 0] > 0.5
    coarse = matching.coarse_match_local(qa, ra, valid, radius=2)
    return capture(_kernels, 'fine_windows', lambda: matching.fine_match(
        qf, rf, coarse, window, rendered_valid=rv, subpixel=True))


def fresh(args: tuple, outputs: int) -> tuple:
    """``args`` with its last ``outputs`` arrays replaced by zeroed copies."""
    return args[:-outputs] + tuple(np.zeros_like(a) for a in args[-outputs:])


def time_case(kernels: dict, args: tuple, outputs: int, rounds: int) -> dict:
    """
    Time the kernels on ``args`` alternately, and compare their outputs.

    :param kernels: ``{'old': f, 'new': f}``.
    :param outputs: how many trailing arguments the kernels write.
    :return: the case's row.
    """
    runs = {k: fresh(args, outputs) for k in kernels}
    for k, f in kernels.items():                     # warm-up: compile, and the outputs
        f(*runs[k])
    same = all(np.array_equal(a, b, equal_nan=True)
               for a, b in zip(runs['old'][-outputs:], runs['new'][-outputs:]))
    diff = max(float(np.nanmax(np.abs(a.astype(np.float64) - b.astype(np.float64))))
               for a, b in zip(runs['old'][-outputs:], runs['new'][-outputs:]))
    wall, cpu = {k: [] for k in kernels}, {k: [] for k in kernels}
    names = list(kernels)
    for r in range(rounds):
        for k in names[r % 2:] + names[:r % 2]:
            t, c = time.perf_counter(), time.process_time()
            kernels[k](*runs[k])
            wall[k].append(time.perf_counter() - t)
            cpu[k].append(time.process_time() - c)
    row = {'bitwise_equal': same, 'max_abs_diff': diff}
    for k in names:
        row[f'{k}_ms'] = round(1e3 * statistics.median(wall[k]), 3)
        row[f'{k}_cpu_ms'] = round(1e3 * statistics.median(cpu[k]), 3)
        row[f'{k}_min_ms'] = round(1e3 * min(wall[k]), 3)
    row['new_over_old'] = round(row['new_ms'] / row['old_ms'], 3)
    row['new_over_old_cpu'] = round(row['new_cpu_ms'] / row['old_cpu_ms'], 3)
    row['new_over_old_min'] = round(row['new_min_ms'] / row['old_min_ms'], 3)
    return row


def main(argv=None) -> None:
    """Parse the arguments, time every case, print and write the JSON."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0].strip())
    p.add_argument('--baseline-rev', default='40dc920',
                   help='commit whose unsplit kernels are the old rows')
    p.add_argument('--rounds', type=int, default=15)
    p.add_argument('--threads', type=int, default=2)
    p.add_argument('--json', type=Path, default=None, help='also write the results here')
    args = p.parse_args(argv)
    numba.set_num_threads(args.threads)
    torch.set_num_threads(args.threads)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        old_backend, old_kernels = baseline(args.baseline_rev, Path(tmp))
        splat = {'old': old_backend._forward_splat_kernel,
                 'new': _backend_numba._forward_splat_kernel}
        for w, h in ((160, 120), (640, 480)):
            row = {'kernel': '_forward_splat_kernel', 'width': w, 'height': h, 'N': 50_000,
                   'D': 64}
            row.update(time_case(splat, splat_args(w, h, 50_000, 64), 4, args.rounds))
            rows.append(row)
            print(json.dumps(row), flush=True)
        fine = {'old': old_kernels.fine_windows, 'new': _kernels.fine_windows}
        for window in (2, 4, 8):
            a = fine_args(window, 64)
            row = {'kernel': 'fine_windows', 'window': window, 'grid': '60x80', 'D': 64,
                   'matches': int(a[3].shape[0]), 'subpixel': True}
            row.update(time_case(fine, a, 4, args.rounds))
            rows.append(row)
            print(json.dumps(row), flush=True)
    result = {'baseline_rev': args.baseline_rev,
              'head': subprocess.run(['git', '-C', str(REPO), 'rev-parse', '--short', 'HEAD'],
                                     capture_output=True, text=True).stdout.strip(),
              'cpu': cpu_report(), 'threads': args.threads, 'rounds': args.rounds,
              'rows': rows}
    print(json.dumps(result, indent=1))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + '\n')


if __name__ == '__main__':
    main()
