# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

r"""
Training-step time of this tree against another source tree, interleaved in one process.

Builds a :class:`liteloc_ros.mapping.train.Trainer` of each tree on the same field (a
``field.safetensors`` or a training ``checkpoint.safetensors``) and the same training views
(descriptor maps of a dataset's train split, from a descriptor cache), with densification off
so both keep the same Gaussians, and calls ``train_step`` alternately (the order flips every
step). ``--grey-weight`` / ``--grey-scale`` give this tree's trainer the training-only grey
term (the views then carry grey images; the other tree ignores them). Prints one JSON
object: median wall and process-CPU milliseconds per step of each tree, their ratios, the
mean losses and the Gaussian count. Run from the repository root with the tree on
``PYTHONPATH``.

Example::

    python bench/train_step.py --baseline-src /path/to/old/tree \\
        --dataset /data/7scenes/redkitchen --descriptors work/descriptors/xfeat-64d-640 \\
        --field work/train/checkpoint.safetensors --views 30 --steps 30
"""

import argparse
import json
from pathlib import Path
import statistics
import sys
import time

import baseline_tree
from liteloc_ros.datasets import load_dataset
from liteloc_ros.gaussians.gaussian_field import GaussianField, PARAM_NAMES
from liteloc_ros.mapping import train as new_train
from liteloc_ros.mapping.descriptors import DescriptorCache
from liteloc_ros.mapping.train_views import load_views
from safetensors.torch import load_file
from tqdm import tqdm


def load_baseline(src: Path):
    """
    Import the ``liteloc_ros`` package of another source tree (:mod:`baseline_tree`).

    :return: its ``mapping.train`` module and its ``GaussianField`` class
    """
    return (baseline_tree.module(src, 'mapping.train'),
            baseline_tree.module(src, 'gaussians.gaussian_field').GaussianField)


def read_field(path: Path):
    """Tensors of a field file or of a training checkpoint (``param.<name>`` keys)."""
    if not path.is_file():
        raise SystemExit(f'--field: {path} does not exist')
    t = load_file(str(path))
    prefix = 'param.' if f'param.{PARAM_NAMES[0]}' in t else ''
    missing = [k for k in PARAM_NAMES if prefix + k not in t]
    if missing:
        raise SystemExit(f'--field: {path} has no {", ".join(missing)}')
    return {k: t[prefix + k] for k in PARAM_NAMES}


def main(argv=None) -> int:
    """Time the training steps of both trees and print the JSON record."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    p.add_argument('--baseline-src', type=Path, required=True)
    p.add_argument('--dataset', type=Path, required=True)
    p.add_argument('--descriptors', type=Path, required=True,
                   help='descriptor cache directory of the dataset (mapping stage 1)')
    p.add_argument('--field', type=Path, required=True)
    p.add_argument('--views', type=int, default=30, help='training views, evenly spaced')
    p.add_argument('--steps', type=int, default=30, help='timed steps per tree')
    p.add_argument('--warmup', type=int, default=2)
    p.add_argument('--grey-weight', type=float, default=0.0,
                   help="this tree's train.grey_weight (0: off)")
    p.add_argument('--grey-scale', type=int, default=2, help="this tree's train.grey_scale")
    args = p.parse_args(argv)
    old_train, OldField = load_baseline(args.baseline_src)
    tensors = read_field(args.field)
    frames = load_dataset(args.dataset).split('train')
    frames = frames[::max(1, len(frames) // args.views)][:args.views]
    views = load_views(frames, DescriptorCache(args.descriptors), None,
                       grey_scale=args.grey_scale if args.grey_weight > 0 else 0)
    extent = new_train.scene_extent(frames)
    trainers = {}
    grey = {'grey_weight': args.grey_weight, 'grey_scale': args.grey_scale} \
        if args.grey_weight > 0 else {}
    for name, mod, cls, kw in (('old', old_train, OldField, {}),
                               ('new', new_train, GaussianField, grey)):
        trainers[name] = mod.Trainer(mod.TrainConf(densify=False, **kw), cls(**tensors), extent)
    rec = {n: {'wall': [], 'cpu': [], 'loss': []} for n in trainers}
    for i in tqdm(range(args.warmup + args.steps), desc='steps', unit='step'):
        for name in (('old', 'new') if i % 2 == 0 else ('new', 'old')):
            t0, c0 = time.perf_counter(), time.process_time()
            r = trainers[name].train_step(views[i % len(views)])
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            if i >= args.warmup:
                rec[name]['wall'].append(wall)
                rec[name]['cpu'].append(cpu)
                rec[name]['loss'].append(r['loss'])
    out = {'steps': args.steps, 'views': len(views), 'gaussians': trainers['new'].field.num,
           'new_grey': grey}
    for kind in ('wall', 'cpu'):
        old, new = (statistics.median(rec[n][kind]) for n in ('old', 'new'))
        out[f'old_{kind}_ms'], out[f'new_{kind}_ms'] = round(1e3 * old, 1), round(1e3 * new, 1)
        out[f'{kind}_ratio'] = round(old / new, 2)
    for n in ('old', 'new'):
        out[f'{n}_mean_loss'] = statistics.fmean(rec[n]['loss'])
    print(json.dumps(out))
    return 0


if __name__ == '__main__':
    sys.exit(main())
