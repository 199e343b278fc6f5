# Copyright 2026 The liteloc_ros Authors
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""
LiteLoc with and without dense match condensing, and the classical SIFT peer; prints JSON.

All variants run in one process on the same queries, so their times are comparable even on
a shared machine (compare ratios): condensed and uncondensed dense stage with 1 and 4 dense
iterations (dense PnP time ratio, total time ratios, median error change), then the SIFT
structure-based peer (``bench/sift_peer.py``) built from the dataset's training frames:
accuracy, time per query and map size against LiteLoc's.

Run: ``python bench/localize.py --map maps/redkitchen.liteloc
--dataset /data/7scenes/redkitchen --limit 20``.
"""

import argparse
import json
from pathlib import Path
import platform
import sys
import time

from liteloc_ros.datasets import load_dataset, read_image
from liteloc_ros.geometry import pose_error, recall
from liteloc_ros.localization import Localizer, LocalizerConfig, with_overrides
from liteloc_ros.localization.evaluate import evaluate_frames, summarize
from liteloc_ros.mapfile import load_map
import numpy as np
import torch

#: Variant name -> overrides of the base configuration (dotted :class:`LocalizerConfig` paths).
VARIANTS = {
    'condensed_4': {'dense.condense.enabled': True, 'dense.iters': 4},
    'uncondensed_4': {'dense.condense.enabled': False, 'dense.iters': 4},
    'condensed_1': {'dense.condense.enabled': True, 'dense.iters': 1},
    'uncondensed_1': {'dense.condense.enabled': False, 'dense.iters': 1},
}


def run_liteloc(map_path: Path, frames, base: LocalizerConfig) -> dict:
    """Every variant of :data:`VARIANTS` on the same frames."""
    m = load_map(map_path, device=base.device)
    out = {}
    for name, kw in VARIANTS.items():
        cfg = with_overrides(base, kw)
        loc = Localizer(m, cfg)
        loc.localize(read_image(frames[0].image_path), frames[0].camera)     # warm-up
        recs = evaluate_frames(loc, frames, progress=False)
        s = summarize(recs)
        s['mean_dense_pnp_s'] = float(np.mean([r['times']['dense_pnp'] for r in recs]))
        s['mean_clustering_s'] = float(np.mean([r['times']['clustering'] for r in recs]))
        s['mean_dense_matches'] = float(np.mean([r['dense_matches'] for r in recs]))
        s['mean_condensed_matches'] = float(np.mean([r['condensed_matches'] for r in recs]))
        s['t_err_cm'] = [r['t_err_cm'] if np.isfinite(r['t_err_cm']) else None for r in recs]
        out[name] = s
    return out


def run_sift(frames_train, frames_test, work_dir: Path) -> dict:
    """Build the SIFT peer and localize the queries."""
    # a sibling script that needs the optional faiss and pycolmap: loaded only without --no-sift
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import sift_peer
    t0 = time.perf_counter()
    smap = sift_peer.build(frames_train, work_dir)
    build_s = time.perf_counter() - t0
    t_err, r_err, secs = [], [], []
    for f in frames_test:
        ok, T_cw, sec = smap.localize(read_image(f.image_path), f.camera)
        dt, dr = pose_error(T_cw, f.T_cw) if ok else (np.inf, np.inf)
        t_err.append(dt)
        r_err.append(dr)
        secs.append(sec)
    med_t, med_r = float(np.median(t_err)), float(np.median(r_err))
    return {'median_t_cm': med_t if np.isfinite(med_t) else None,
            'median_r_deg': med_r if np.isfinite(med_r) else None,
            'recall': recall(t_err, r_err), 'successes': int(np.isfinite(t_err).sum()),
            'median_seconds': float(np.median(secs)), 'mean_seconds': float(np.mean(secs)),
            'map_bytes': smap.size_bytes(), 'build_seconds': build_s}


def _ratio(a: float, b: float):
    return float(a / b) if b > 0 else None


def main() -> None:
    """Parse arguments, run every variant, print the JSON report."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--map', required=True, type=Path)
    p.add_argument('--dataset', required=True, type=Path)
    p.add_argument('--format', default='auto')
    p.add_argument('--limit', type=int, default=20, help='queries, evenly spaced over the split')
    p.add_argument('--threads', type=int, default=None, help='torch CPU threads')
    p.add_argument('--sift-dir', type=Path, default=Path('/tmp/liteloc_bench_sift'))
    p.add_argument('--no-sift', action='store_true', help='skip the SIFT peer')
    p.add_argument('--sift-map-every', type=int, default=1,
                   help='build the SIFT map from every n-th training frame')
    args = p.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    ds = load_dataset(args.dataset, format=args.format)
    test = ds.split('test')
    idx = np.unique(np.linspace(0, len(test) - 1, min(args.limit, len(test))).astype(int))
    frames = [test[i] for i in idx]
    lite = run_liteloc(args.map, frames, LocalizerConfig())
    c4, u4, c1, u1 = (lite[k] for k in ('condensed_4', 'uncondensed_4', 'condensed_1',
                                        'uncondensed_1'))
    dt_med = None
    if c4['median_t_cm'] is not None and u4['median_t_cm'] is not None:
        dt_med = c4['median_t_cm'] - u4['median_t_cm']
    report = {
        'map': str(args.map), 'dataset': str(args.dataset), 'queries': len(frames),
        'machine': {'platform': platform.platform(), 'torch_threads': torch.get_num_threads()},
        'liteloc': lite,
        'condensing': {
            'dense_pnp_speedup_4iter': _ratio(u4['mean_dense_pnp_s'], c4['mean_dense_pnp_s']),
            'dense_pnp_speedup_1iter': _ratio(u1['mean_dense_pnp_s'], c1['mean_dense_pnp_s']),
            'total_ratio_4iter': _ratio(c4['mean_times_s']['total'],
                                        u4['mean_times_s']['total']),
            'total_ratio_1iter': _ratio(c1['mean_times_s']['total'],
                                        u1['mean_times_s']['total']),
            'median_t_change_cm_4iter': dt_med,
        },
        'liteloc_map_bytes': args.map.stat().st_size,
    }
    if not args.no_sift:
        report['sift'] = run_sift(ds.split('train')[::args.sift_map_every], frames,
                                  args.sift_dir)
        report['sift']['map_every'] = args.sift_map_every
    print(json.dumps(report, indent=1))


if __name__ == '__main__':
    main()
