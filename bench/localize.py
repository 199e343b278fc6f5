# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
LiteLoc single-shot, tracking and condensing variants beside the SIFT peer; prints JSON.

Every variant runs in one process on the same queries, interleaved query by query (query i
goes through every variant before query i + 1), so their times are comparable even on a
shared machine whose load drifts: compare ratios. Rows (:data:`VARIANTS`):

- ``single_shot``: the default localizer (adaptive dense iterations, at most 4);
- ``fixed4``: 4 dense iterations, the first all-vs-all (preset ``'fixed4'``: the default
  before adaptive iterations) - with ``--baseline-src``, also ``baseline``: the default
  localizer of another source tree (e.g. the commit before this one, ``git archive``), in the
  same process;
- ``tracking``: a :class:`~liteloc_ros.localization.tracking.Tracker` over the queries in
  dataset order (stamps from the frame numbers, ``--fps``); ``tracking_1`` /
  ``tracking_1_uncondensed``: the same with one dense iteration, condensed or not;
- ``fixed_point``: the dense stage started at the ground-truth pose (``prior.mode='always'``
  with the true pose as the prior): where it settles is the field's own precision, reported
  in cm and as ``median_px_at_depth`` (the camera-centre error in 640 px pixels at the scene's
  depth); ``--extra fixed_point_NAME:...`` rows are the same with overrides;
- the condensing ablation, single-shot: ``condensed_4`` / ``uncondensed_4`` (fixed 4
  iterations), ``condensed_1`` / ``uncondensed_1`` (1 iteration);
- ``sift``: the structure-based SIFT peer (``bench/sift_peer.py``), built from the training
  frames (or loaded, ``--sift-map``);
- ``--extra NAME:PATH=VALUE,...``: rows of the default preset with overrides (values read as
  JSON, e.g. ``mutual:sparse.mutual=true``), single-shot unless NAME starts with
  ``tracking``, for one-change-at-a-time ablations.

With ``--changes``, every row runs on changed copies of the queries as well
(``bench/query_changes.py``: turned cameras ``roll:DEG``, appearance changes), each change a
report of its own under ``changes``, the same localizers serving all of them.

Per variant: accuracy (median errors, recalls at 5 cm / 5 deg and 2 cm / 2 deg), covariance
coverage (``covariance``: the 95 % ellipsoid, as ``liteloc-eval``), median and
mean seconds per query (wall) and CPU seconds per query, per-stage median times, mean dense
iterations, tracked frames and fall-back reasons; with ``--profile``, the cProfile functions
with the most own time.

Run: ``python bench/localize.py --map maps/redkitchen.liteloc
--dataset /data/7scenes/redkitchen --out results.json``.
"""

import argparse
from collections import Counter
import cProfile
import json
import math
import os
from pathlib import Path
import platform
import pstats
import sys
import time

import baseline_tree
from liteloc_ros import localization
from liteloc_ros.camera import Camera
from liteloc_ros.datasets import load_dataset, read_image
from liteloc_ros.geometry import pose_error, recall
from liteloc_ros.localization import get_conf, with_overrides
from liteloc_ros.localization.config import pixel_scale
from liteloc_ros.localization.covariance import covariance_bounds, pose_error_vector
from liteloc_ros.localization.evaluate import (attempt_records, covariance_report,
                                               frame_stamps, refusal_report)
from liteloc_ros.localization.results import TIME_KEYS
from liteloc_ros.mapfile import load_map
import numpy as np
import query_changes
import torch
from tqdm import tqdm

#: Variant name -> (preset, overrides of it, tracking).
VARIANTS = {
    'single_shot': ('default', {}, False),
    'fixed_point': ('default', {}, False),
    'fixed4': ('fixed4', {}, False),
    'tracking': ('default', {}, True),
    'tracking_1': ('default', {'tracking.dense_iters': 1}, True),
    'tracking_1_uncondensed': ('default', {'tracking.dense_iters': 1,
                                           'dense.condense.enabled': False}, True),
    'condensed_4': ('fixed4', {}, False),
    'uncondensed_4': ('fixed4', {'dense.condense.enabled': False}, False),
    'condensed_1': ('default', {'dense.iters': 1}, False),
    'uncondensed_1': ('default', {'dense.iters': 1, 'dense.condense.enabled': False}, False),
}


def parse_extra(spec: str):
    """``'name:a.b=1,c=true'`` -> ``('name', ('default', {'a.b': 1, 'c': True}, tracking))``."""
    name, _, rest = spec.partition(':')
    if not name or not rest:
        raise SystemExit(f'--extra {spec!r}: expected NAME:PATH=VALUE[,PATH=VALUE]')
    kw = {}
    for item in rest.split(','):
        key, _, value = item.partition('=')
        try:
            kw[key] = json.loads(value)
        except json.JSONDecodeError:
            raise SystemExit(f'--extra {spec!r}: {value!r} is not a JSON value') from None
    return name, ('default', kw, name.startswith('tracking'))


def parse_tree_row(spec: str):
    """``'row=/src:a.b=1'`` -> ``('row', (Path('/src'), {'a.b': 1}, tracking))``."""
    name, _, rest = spec.partition('=')
    src, _, over = rest.partition(':')
    if not name or not src:
        raise SystemExit(f'--tree-row {spec!r}: expected ROW=SRC[:PATH=VALUE,...]')
    kw = parse_extra(f'{name}:{over}')[1][1] if over else {}
    return name, (Path(src), kw, name.startswith('tracking'))


def make_localize(loc_module, camera_cls, map_arg, conf, tracking: bool,
                  from_truth: bool = False):
    """
    One row's ``localize(image, frame, stamp)`` with a package's own localizer.

    With ``from_truth`` (single-shot rows only) the frame's ground-truth pose is the prior.

    :param loc_module: a ``localization`` module (this tree's or another tree's,
        :mod:`baseline_tree`), with its ``Localizer``, ``Tracker``
    :param camera_cls: that package's ``Camera`` (frames carry this tree's)
    :param map_arg: a loaded map of this tree, or the map path for another tree
    :return: ``(localize, reset)``; ``reset`` is ``None`` for single-shot rows
    """
    loc = loc_module.Localizer(map_arg, conf)

    def cam(fr):
        c = fr.camera
        return c if isinstance(c, camera_cls) else camera_cls(c.width, c.height, c.K, c.dist)
    if not tracking:
        return (lambda image, fr, stamp: loc.localize(
            image, cam(fr), prior_T_cw=fr.T_cw if from_truth else None)), None
    tracker = loc_module.Tracker(loc)

    def step(image, fr, stamp, seq=[None]):
        s = fr.name.rpartition('/')[0]
        if s != seq[0]:
            tracker.reset()
            seq[0] = s
        return tracker.step(image, cam(fr), stamp)
    return step, tracker.reset


class Runner:
    """One variant: localizes a frame (single-shot or tracking) and keeps its records."""

    def __init__(self, name: str, localize, profile: bool, reset=None):
        self.name, self.localize, self.reset = name, localize, reset
        self.records = []
        self.profiler = cProfile.Profile() if profile else None

    def run(self, frame, image, stamp: float) -> None:
        """Localize one frame, timing wall and CPU seconds."""
        if self.profiler is not None:
            self.profiler.enable()
        c0, t0 = time.process_time(), time.perf_counter()
        res = self.localize(image, frame, stamp)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        if self.profiler is not None:
            self.profiler.disable()
        rec = {'name': frame.name, 'wall_s': wall, 'cpu_s': cpu}
        if isinstance(res, tuple):                           # the SIFT peer
            ok, T_cw = res
            rec.update(success=bool(ok), times={}, mode='single_shot', fallback_reason='',
                       dense_iterations=0)
        else:
            ok, T_cw = res.success, res.T_cw
            rec.update(success=bool(ok), times=dict(res.times), reason=res.reason,
                       source=res.source, sparse_inliers=res.sparse_inliers,
                       mode=getattr(res, 'mode', 'single_shot'),
                       fallback_reason=getattr(res, 'fallback_reason', ''),
                       dense_iterations=getattr(res, 'dense_iterations', 0),
                       dense_pnp_input=res.condensed_matches, dense_matches=res.dense_matches,
                       dense_inliers=res.dense_inliers,
                       attempts=attempt_records(res, frame.T_cw) if hasattr(res, 'attempts')
                       else [])
        t, r = pose_error(T_cw, frame.T_cw) if ok else (math.inf, math.inf)
        depth = getattr(res, 'scene_depth_m', 0.0) if ok else 0.0
        if depth > 0:              # the centre error in 640 px pixels at the scene's depth
            c = frame.camera
            rec['px_at_depth'] = t * 1e-2 * c.K[0, 0] / pixel_scale(c) / depth
        cov = getattr(res, 'covariance', None) if ok else None
        rec.update(t_err_cm=t, r_err_deg=r, covariance=cov,
                   error6=pose_error_vector(T_cw, frame.T_cw) if cov is not None else None)
        self.records.append(rec)

    def summary(self, top: int = 25) -> dict:
        """Accuracy, times and (when profiled) the hottest functions of this variant."""
        recs = self.records
        t = np.array([r['t_err_cm'] for r in recs])
        rd = np.array([r['r_err_deg'] for r in recs])

        def fin(x):
            return float(x) if np.isfinite(x) else None

        out = {
            'queries': len(recs), 'successes': int(sum(r['success'] for r in recs)),
            'median_t_cm': fin(np.median(t)), 'median_r_deg': fin(np.median(rd)),
            'recall': recall(t, rd),
            'median_s': float(np.median([r['wall_s'] for r in recs])),
            'mean_s': float(np.mean([r['wall_s'] for r in recs])),
            'p95_s': float(np.percentile([r['wall_s'] for r in recs], 95)),
            'median_cpu_s': float(np.median([r['cpu_s'] for r in recs])),
            'mean_dense_iterations': float(np.mean([r['dense_iterations'] for r in recs])),
            'tracked': int(sum(r['mode'] == 'tracking' for r in recs)),
            'median_px_at_depth': fin(np.median([r['px_at_depth'] for r in recs
                                                 if 'px_at_depth' in r] or [math.inf])),
            'covariance': covariance_report(recs),
            'refusals': refusal_report(recs),
            'fallback_reasons': dict(Counter(
                r['fallback_reason'].split(':')[0].split(' (')[0] for r in recs
                if r['fallback_reason'])),
        }
        if recs and recs[0]['times']:
            out['median_times_s'] = {k: float(np.median([r['times'].get(k, 0.0) for r in recs]))
                                     for k in TIME_KEYS}
            out['mean_times_s'] = {k: float(np.mean([r['times'].get(k, 0.0) for r in recs]))
                                   for k in TIME_KEYS}
            out['mean_dense_matches'] = float(np.mean([r['dense_matches'] for r in recs]))
            out['mean_dense_pnp_input'] = float(np.mean([r['dense_pnp_input'] for r in recs]))
        if self.profiler is not None:
            st = pstats.Stats(self.profiler)
            rows = sorted(st.stats.items(), key=lambda kv: -kv[1][2])[:top]
            out['profile_tottime_s_per_query'] = [
                {'function': f'{Path(f).name}:{line}({fn})', 'calls': nc,
                 'tottime': tt / max(len(recs), 1), 'cumtime': ct / max(len(recs), 1)}
                for (f, line, fn), (cc, nc, tt, ct, _) in rows]
        out['per_query'] = [{'name': r['name'], 't_err_cm': fin(r['t_err_cm']),
                             'r_err_deg': fin(r['r_err_deg']), 'wall_s': r['wall_s'],
                             'mode': r['mode'], 'fallback_reason': r['fallback_reason'],
                             'dense_iterations': r['dense_iterations'],
                             'bounds_m_deg': (None if r['covariance'] is None else
                                              covariance_bounds(r['covariance'])),
                             **{k: r[k] for k in ('reason', 'source', 'sparse_inliers', 'attempts',
                                                  'dense_inliers', 'dense_pnp_input') if k in r}}
                            for r in recs]
        return out


def _ratio(a, b):
    return float(a / b) if a is not None and b else None


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--map', required=True, type=Path)
    p.add_argument('--dataset', required=True, type=Path)
    p.add_argument('--format', default='auto')
    p.add_argument('--limit', type=int, default=None,
                   help='queries, evenly spaced over the split (default: all, in order)')
    p.add_argument('--variants', nargs='+', default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument('--extra', nargs='+', default=[], metavar='NAME:PATH=VALUE[,...]',
                   help='extra rows: the default preset with these overrides (tracking when '
                   'NAME starts with "tracking")')
    p.add_argument('--threads', type=int, default=None, help='torch CPU threads')
    p.add_argument('--fps', type=float, default=30.0, help='source frame rate (tracking)')
    p.add_argument('--baseline-src', type=Path, default=None,
                   help='source tree whose liteloc_ros default localizer is the baseline row')
    p.add_argument('--tree-row', nargs='+', default=[], metavar='ROW=SRC[:PATH=VALUE,...]',
                   help='rows of other source trees (their default preset with these '
                   'overrides; tracking when ROW starts with "tracking")')
    p.add_argument('--profile', action='store_true', help='cProfile every variant')
    p.add_argument('--backend', default='auto', help='renderer backend (render_backend)')
    p.add_argument('--device', default='cpu')
    p.add_argument('--sift-dir', type=Path, default=Path('/tmp/liteloc_bench_sift'))
    p.add_argument('--sift-map', type=Path, default=None, help='reuse a built SIFT map.npz')
    p.add_argument('--no-sift', action='store_true', help='skip the SIFT peer')
    p.add_argument('--sift-map-every', type=int, default=1,
                   help='build the SIFT map from every n-th training frame')
    p.add_argument('--changes', nargs='+', default=['none'], type=query_changes.check,
                   metavar='CHANGE', help='query copies to run: none, roll:DEG, dark, bright, '
                   'gamma, blur, noise, jpeg, occluder (one report each)')
    p.add_argument('--out', type=Path, default=None, help='also write the report here')
    return p


def main() -> None:
    """Parse arguments, run every variant interleaved, print (and write) the JSON report."""
    args = build_parser().parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    ds = load_dataset(args.dataset, format=args.format)
    test = ds.split('test')
    n = len(test) if args.limit is None else min(args.limit, len(test))
    frames = [test[i] for i in np.unique(np.linspace(0, len(test) - 1, n).astype(int))]
    stamps = frame_stamps(frames, args.fps)
    m = load_map(args.map, device=args.device)
    runners = []
    specs = {name: VARIANTS[name] for name in args.variants}
    specs.update(parse_extra(spec) for spec in args.extra)
    for name, (preset, kw, tracking) in specs.items():
        truth = name.startswith('fixed_point')
        cfg = with_overrides(get_conf(preset), dict(kw, device=args.device,
                                                    render_backend=args.backend,
                                                    **({'prior.mode': 'always'} if truth else {})))
        localize, reset = make_localize(localization, Camera, m, cfg, tracking, truth)
        runners.append(Runner(name, localize, args.profile, reset=reset))
    trees = dict(parse_tree_row(spec) for spec in args.tree_row)
    if args.baseline_src is not None:
        trees = {'baseline': (args.baseline_src, {}, False), **trees}
    for i, (name, (src, kw, tracking)) in enumerate(trees.items()):
        tloc = baseline_tree.module(src, 'localization')
        cfg = tloc.with_overrides(tloc.get_conf('default'),
                                  dict(kw, device=args.device, render_backend=args.backend))
        localize, reset = make_localize(tloc, baseline_tree.module(src, 'camera').Camera,
                                        str(args.map), cfg, tracking)
        runners.insert(i, Runner(name, localize, args.profile, reset=reset))
    sift = None
    if not args.no_sift:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        import sift_peer     # a sibling script that needs the optional faiss and pycolmap
        t0 = time.perf_counter()
        if args.sift_map is not None:
            smap = sift_peer.SiftMap.load(args.sift_map)
        else:
            smap = sift_peer.build(ds.split('train')[::args.sift_map_every], args.sift_dir)
        sift = {'build_seconds': time.perf_counter() - t0, 'map_bytes': smap.size_bytes(),
                'map_every': args.sift_map_every}
        runners.append(Runner('sift', lambda image, fr, stamp:
                              smap.localize(image, fr.camera)[:2], args.profile))
    warm = read_image(frames[0].image_path)
    for r in runners:                      # warm-up: numba caches, first allocations
        r.localize(warm, frames[0], 0.0)
        if r.reset is not None:
            r.reset()
    changes = {}
    for change in args.changes:
        for r in runners:
            r.records = []
            if r.reset is not None:
                r.reset()
        for i, (fr, (_, stamp)) in enumerate(tqdm(list(zip(frames, stamps)), desc=change,
                                                  unit='query')):
            image, qfr = query_changes.apply(change, read_image(fr.image_path), fr, i)
            for r in runners:
                r.run(qfr, image, stamp)
        changes[change] = _rows(runners, sift)
    report = _report(args, frames, changes)
    text = json.dumps(report, indent=1)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    print(text)


def _rows(runners, sift) -> dict:
    """Every row's summary, time ratios and the condensing ablation of one query set."""
    rows = {r.name: r.summary() for r in runners}
    if sift is not None:
        rows['sift'].update(sift)
    med = {k: v['median_s'] for k, v in rows.items()}
    ratios = {f'{a}/{b}': _ratio(med.get(a), med.get(b))
              for a, b in (('single_shot', 'fixed4'), ('single_shot', 'baseline'),
                           ('tracking', 'fixed4'), ('tracking', 'baseline'),
                           ('tracking', 'single_shot'), ('single_shot', 'sift'),
                           ('tracking', 'sift'), ('fixed4', 'baseline'))
              if a in med and b in med}
    cond = {}
    for c, u in (('condensed_4', 'uncondensed_4'), ('condensed_1', 'uncondensed_1'),
                 ('tracking_1', 'tracking_1_uncondensed')):
        if c in rows and u in rows:
            cond[c] = {
                'dense_pnp_speedup': _ratio(rows[u]['mean_times_s']['dense_pnp'],
                                            rows[c]['mean_times_s']['dense_pnp']),
                'total_ratio': _ratio(rows[c]['mean_s'], rows[u]['mean_s']),
                'median_t_change_cm': (None if None in (rows[c]['median_t_cm'],
                                                        rows[u]['median_t_cm'])
                                       else rows[c]['median_t_cm'] - rows[u]['median_t_cm'])}
    return {'median_s_ratios': ratios, 'condensing': cond, 'rows': rows}


def _report(args, frames, changes: dict) -> dict:
    """Assemble the report: the unchanged queries' rows at the top level, each change below."""
    report = {
        'date': time.strftime('%Y-%m-%d %H:%M'), 'map': str(args.map),
        'dataset': str(args.dataset), 'queries': len(frames),
        'machine': {'platform': platform.platform(), 'torch_threads': torch.get_num_threads(),
                    'cpus': len(os.sched_getaffinity(0)), 'load_avg_end': os.getloadavg()},
        'interleaved': True, **changes.get('none', {}),
        'liteloc_map_bytes': args.map.stat().st_size,
    }
    if set(changes) != {'none'}:
        report['changes'] = {k: v for k, v in changes.items() if k != 'none'}
    return report


if __name__ == '__main__':
    main()
