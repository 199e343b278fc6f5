# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

r"""
Spread of the test suite's accuracy bounds over mapping seeds and thread counts; prints JSON.

Each scenario rebuilds what a test's fixture builds, with every mapping seed set to ``s``
(:func:`seeded`: training, initial points, landmarks, detector, retrieval codebook) for each
``--seeds`` value and torch's and numba's thread pools at each ``--threads`` count, and reports
the quantity the test bounds, per run and as min / median / max beside the test's bound:

- ``synthetic_map`` (``test/test_localizer.py``): the 30-view synthetic scene mapped with the
  ``'fast'`` preset; the median camera-centre error (cm) and rotation error (deg) over its 3
  test views with ``lift_depth`` ``'median'`` (the default, ``test_end_to_end_synthetic``) and
  ``'expected'``, the worst view, and the error of the pose refined from a prior;
- ``tiny_map`` (``test/test_mapping.py``): the 16-view 160x120 scene mapped in 150 steps; the
  cosine of the rendered features to the training descriptors, the coverage, and the share of
  detections near a landmark minus the share of random pixels near one;
- ``timing`` (``test/test_detector.py``, ``test/test_landmarks.py``): the scene detector's
  best of 10 runs at 160x120 (ms) and landmark sampling among 1M Gaussians (s), as wall time
  and as the process's CPU time (what the tests bound: it hardly moves with the machine's
  load), on whatever load the machine has (``load_1min``; run it beside another job for the
  loaded case).

A seed listed twice runs twice (``--seeds 0 0``): the two runs show whether one seed and one
thread count give the same numbers (``repeat_identical``). Scene seeds stay those of the
tests (0).

Example::

    python bench/test_spread.py --scenario synthetic_map --seeds 0 1 2 3 --threads 1 2 \
        --json docs/benchmarks/2026-12-25_test_spread.json
"""

import argparse
from dataclasses import replace
import hashlib
import json
import logging
import os
from pathlib import Path
import sys
import tempfile
import time
from typing import Dict, List, Optional

from liteloc_ros.datasets import load_dataset, read_image
from liteloc_ros.datasets.synthetic import generate_scene
from liteloc_ros.gaussians.rendering import render
from liteloc_ros.geometry import make_pose, pose_error, so3_exp
from liteloc_ros.localization import Localizer, LocalizerConfig, PriorConf, with_overrides
from liteloc_ros.mapfile import load_map
from liteloc_ros.mapping import descriptors, pipeline
from liteloc_ros.mapping.landmarks import select_landmarks, visible_projections
from liteloc_ros.networks.detector import SceneDetector
import numba
import numpy as np
import torch

#: The tests' bounds, as the tests state them.
BOUNDS = {
    'synthetic_map': {'median_t_cm': 1.5, 'median_r_deg': 0.5, 'worst_t_cm': 2.0,
                      'worst_r_deg': 1.0, 'prior_t_cm': 1.0, 'prior_r_deg': 0.5},
    'tiny_map': {'feature_cosine': 0.88, 'coverage': 0.8, 'detector_margin': 0.02},
    'timing': {'detector_cpu_ms': 50.0, 'landmarks_cpu_s': 5.0},
}


def seeded(conf: pipeline.MapConf, seed: int) -> pipeline.MapConf:
    """Return ``conf`` with every mapping stage's seed set to ``seed``."""
    return replace(conf, init=replace(conf.init, seed=seed),
                   train=replace(conf.train, seed=seed),
                   landmarks=replace(conf.landmarks, seed=seed),
                   detector=replace(conf.detector, seed=seed),
                   global_descriptors=replace(conf.global_descriptors, seed=seed))


def set_threads(n: int) -> None:
    """Size torch's and numba's thread pools."""
    torch.set_num_threads(n)
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))


def map_digest(path: Path) -> str:
    """Short digest of a map's field parameters (equal digests: the same trained field)."""
    h = hashlib.sha256()
    for t in load_map(path).field.tensors().values():
        h.update(t.detach().contiguous().float().numpy().tobytes())
    return h.hexdigest()[:12]


def synthetic_run(root: Path, seed: int) -> Dict:
    """Map the synthetic scene as ``test/test_localizer.py`` does and localize its test views."""
    scene = root / 'scene'
    if not scene.exists():
        generate_scene(scene, seed=0, n_train=30, n_test=3)
    path = pipeline.main(seeded(pipeline.get_conf('fast'), seed), scene,
                         root / f'map_{seed}_{time.monotonic_ns()}.liteloc')
    frames = load_dataset(scene).split('test')
    row = {'map_digest': map_digest(path)}
    for mode in ('median', 'expected'):
        loc = Localizer(path, with_overrides(LocalizerConfig(), {'dense.lift_depth': mode}))
        errors = []
        for fr in frames:
            res = loc.localize(read_image(fr.image_path), fr.camera)
            errors.append(pose_error(res.T_cw, fr.T_cw) if res.success else (np.inf, np.inf))
        errors = np.asarray(errors)
        row[mode] = {'t_cm': errors[:, 0].round(3).tolist(),
                     'r_deg': errors[:, 1].round(3).tolist()}
    fr = frames[0]
    prior = make_pose(so3_exp([0.02, -0.01, 0.0]) @ fr.T_cw[:3, :3], fr.T_cw[:3, 3] + 0.05)
    res = Localizer(path, LocalizerConfig(prior=PriorConf(mode='always'))).localize(
        read_image(fr.image_path), fr.camera, prior_T_cw=prior)
    t, r = pose_error(res.T_cw, fr.T_cw) if res.success else (np.inf, np.inf)
    row['prior'] = {'t_cm': round(float(t), 3), 'r_deg': round(float(r), 3)}
    return row


def synthetic_values(row: Dict) -> Dict[str, float]:
    """Return the quantities ``test/test_localizer.py`` bounds, from a :func:`synthetic_run`."""
    out = {}
    for mode in ('median', 'expected'):
        t, r = np.asarray(row[mode]['t_cm']), np.asarray(row[mode]['r_deg'])
        out.update({f'{mode}.median_t_cm': float(np.median(t)),
                    f'{mode}.median_r_deg': float(np.median(r)),
                    f'{mode}.worst_t_cm': float(t.max()), f'{mode}.worst_r_deg': float(r.max())})
    out.update({'prior_t_cm': row['prior']['t_cm'], 'prior_r_deg': row['prior']['r_deg']})
    return out


def tiny_conf() -> pipeline.MapConf:
    """Return the mapping settings of ``test/test_mapping.py``'s ``mapped`` fixture."""
    c = pipeline.get_conf('fast')
    return replace(c, descriptors=replace(c.descriptors, long_side=160),
                   train=replace(c.train, steps=150, densify_start=40, densify_every=40,
                                 checkpoint_every=50, grad_threshold=2e-5),
                   landmarks=replace(c.landmarks, num_anchors=1024, max_views=16),
                   detector=replace(c.detector, steps=80, max_views=16))


def tiny_run(root: Path, seed: int) -> Dict:
    """Map the tiny scene as ``test/test_mapping.py`` does; measure what its tests bound."""
    scene = root / 'tiny'
    if not scene.exists():
        generate_scene(scene, seed=0, n_train=16, n_test=4, width=160, height=120)
    out = root / f'tiny_{seed}_{time.monotonic_ns()}.liteloc'
    pipeline.main(seeded(tiny_conf(), seed), scene, out)
    m = load_map(out)
    field = m.field.to(dtype=torch.float32)
    cache = descriptors.DescriptorCache(Path(str(out) + '.work') / 'descriptors' /
                                        'xfeat-64d-160')
    frames = load_dataset(scene).split('train')
    sims, cover = [], []
    for frame in frames[::3]:
        cam = cache.grid_camera(frame)
        with torch.no_grad():
            r = render(field, cam.K, frame.T_cw, cam.width, cam.height)
        gt = cache.load(frame.name).permute(1, 2, 0)
        hit = r.alpha > 0.5
        cover.append(float(hit.float().mean()))
        sims.append(float((r.features * gt).sum(-1)[hit].mean()))
    det = SceneDetector.from_state_dict(m.detector_state)
    gen = torch.Generator().manual_seed(0)
    near, chance = [], []
    for frame in frames[::4]:
        cam = cache.grid_camera(frame)
        _, uv = visible_projections(field, cam, frame.T_cw, ids=m.landmark_ids)
        uv_det, _, _ = det.detect(cache.load(frame.name), nms_radius=1, top_k=64)
        uv_in = uv * 8.0
        d = torch.cdist(uv_det, uv_in).min(dim=1).values
        rand = (torch.rand(len(uv_det), 2, generator=gen)
                * torch.tensor([cam.width * 8.0, cam.height * 8.0]))
        near.append(float((d < 8).float().mean()))
        chance.append(float((torch.cdist(rand, uv_in).min(dim=1).values < 8).float().mean()))
    return {'map_digest': map_digest(out), 'feature_cosine': round(float(np.mean(sims)), 4),
            'coverage': round(float(np.mean(cover)), 4),
            'detector_margin': round(float(np.mean(near) - np.mean(chance)), 4)}


def tiny_values(row: Dict) -> Dict[str, float]:
    """Return the quantities ``test/test_mapping.py`` bounds, from one :func:`tiny_run` row."""
    return {k: row[k] for k in ('feature_cosine', 'coverage', 'detector_margin')}


def timing_run(root: Path, seed: int) -> Dict:
    """Time what the suite's two timing tests time, as they do (the seed only repeats it)."""
    torch.manual_seed(seed)
    net = SceneDetector(64).eval()
    x = torch.nn.functional.normalize(torch.randn(64, 60, 80), dim=0)
    for _ in range(3):
        net.detect(x)
    wall, cpu = [], []
    for _ in range(10):
        t, c = time.perf_counter(), time.process_time()
        net.detect(x)
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-50, 50, size=(1_000_000, 3)).astype(np.float32)
    scores = rng.uniform(size=1_000_000).astype(np.float32)
    t, c = time.perf_counter(), time.process_time()
    select_landmarks(pts, scores, num_anchors=16384, k=6, seed=0)
    return {'map_digest': '', 'detector_ms': round(min(wall) * 1000, 2),
            'detector_cpu_ms': round(min(cpu) * 1000, 2),
            'landmarks_s': round(time.perf_counter() - t, 2),
            'landmarks_cpu_s': round(time.process_time() - c, 2),
            'load_1min': round(os.getloadavg()[0], 2)}


def timing_values(row: Dict) -> Dict[str, float]:
    """Return the times ``test/test_detector.py`` and ``test/test_landmarks.py`` bound."""
    return {k: row[k] for k in ('detector_ms', 'detector_cpu_ms', 'landmarks_s',
                                'landmarks_cpu_s')}


SCENARIOS = {'synthetic_map': (synthetic_run, synthetic_values),
             'tiny_map': (tiny_run, tiny_values), 'timing': (timing_run, timing_values)}


def summarize(runs: List[Dict]) -> Dict[str, Dict[str, float]]:
    """Min / median / max of each bounded quantity, overall and per thread count."""
    out = {}
    for key in runs[0]['values']:
        v = np.asarray([r['values'][key] for r in runs], dtype=float)
        out[key] = {'min': round(float(v.min()), 4), 'median': round(float(np.median(v)), 4),
                    'max': round(float(v.max()), 4), 'n': len(v)}
        for n in sorted({r['threads'] for r in runs}):
            w = np.asarray([r['values'][key] for r in runs if r['threads'] == n], dtype=float)
            out[key][f'threads_{n}'] = [round(float(w.min()), 4), round(float(w.max()), 4)]
    return out


def repeats(runs: List[Dict]) -> Dict[str, bool]:
    """
    For each (seed, threads) run more than once: whether every run trained the same map.

    Also, for each seed run at more than one thread count (``seed<s>_any_threads``): whether
    every thread count trained the same map. Runs without a map (``timing``) are left out.
    """
    groups, seeds = {}, {}
    for r in runs:
        if not r['map_digest']:
            continue
        groups.setdefault(f"seed{r['seed']}_threads{r['threads']}", []).append(r['map_digest'])
        seeds.setdefault(r['seed'], {}).setdefault(r['threads'], set()).add(r['map_digest'])
    out = {k: len(set(v)) == 1 for k, v in groups.items() if len(v) > 1}
    out.update({f'seed{s}_any_threads': len(set().union(*v.values())) == 1
                for s, v in seeds.items() if len(v) > 1})
    return out


def main(argv: Optional[List[str]] = None) -> Dict:
    """Run the scenarios; returns (and prints) the JSON record."""
    p = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    p.add_argument('--scenario', nargs='+', default=sorted(SCENARIOS), choices=sorted(SCENARIOS))
    p.add_argument('--seeds', type=int, nargs='+', default=[0, 1, 2])
    p.add_argument('--threads', type=int, nargs='+', default=[1, 2])
    p.add_argument('--json', type=Path, default=None, help='also write the record here')
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    record = {'cpu_threads_available': numba.config.NUMBA_NUM_THREADS, 'scenarios': {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.scenario:
            run, values = SCENARIOS[name]
            runs = []
            for threads in args.threads:
                set_threads(threads)
                for seed in args.seeds:
                    t0 = time.perf_counter()
                    row = run(Path(tmp), seed)
                    runs.append(dict(seed=seed, threads=threads, values=values(row),
                                     wall_s=round(time.perf_counter() - t0, 1), **row))
                    print(json.dumps(runs[-1]), file=sys.stderr, flush=True)
            record['scenarios'][name] = {'bounds': BOUNDS[name], 'summary': summarize(runs),
                                         'repeat_identical': repeats(runs), 'runs': runs}
    text = json.dumps(record, indent=1)
    print(text)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + '\n')
    return record


if __name__ == '__main__':
    main()
