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

r"""
Far-view held-out split of one 7-Scenes sequence, written as a 7-Scenes scene of symlinks.

The first ``--map-fraction`` of the sequence's frames become the mapping sequence (``seq-01``).
The rest are query candidates. A candidate is *far* when no mapping camera is within both
``--near-cm`` and ``--near-deg`` of it (centre distance, optical-axis angle), and *covered*
when some mapping camera within ``--cover-deg`` has its centre within ``--cover-cm`` (so the
query sees mapped surfaces). Far, covered candidates are split by frame order into two disjoint
query sequences: ``seq-02`` (the first half: the *tuning* set) and ``seq-03`` (the second
half: the *report* set, never looked at while choosing settings). ``TestSplit.txt`` names the
set chosen with ``--queries``; ``split.json`` records every query's distance and angle to the
nearest mapping camera.

Linking, not copying, keeps research data out of any tree this writes to.

Example::

    python bench/split.py --dataset /data/7scenes/redkitchen --sequence seq-01 \\
        --out /tmp/redkitchen_far --queries report
"""

import argparse
import json
from pathlib import Path
import shutil

from liteloc_ros.datasets import load_dataset
from liteloc_ros.geometry import camera_center
import numpy as np


def far_queries(map_T, query_T, near_cm, near_deg, cover_cm, cover_deg):
    """Return the far, covered queries and each query's (cm, deg) to its nearest camera."""
    def centre_axis(Ts):
        return (np.stack([camera_center(T) for T in Ts]),
                np.stack([np.asarray(T)[2, :3] for T in Ts]))
    cm, zm = centre_axis(map_T)
    cq, zq = centre_axis(query_T)
    dist = 100 * np.linalg.norm(cq[:, None] - cm[None], axis=-1)
    ang = np.degrees(np.arccos(np.clip(zq @ zm.T, -1.0, 1.0)))
    near = ((dist < near_cm) & (ang < near_deg)).any(1)
    covered = (np.where(ang < cover_deg, dist, np.inf) < cover_cm).any(1)
    # the nearest mapping camera in the units the thresholds use
    nearest = np.argmin(dist / near_cm + ang / near_deg, axis=1)
    rows = np.arange(len(query_T))
    return np.nonzero(~near & covered)[0], dist[rows, nearest], ang[rows, nearest]


def _link_frame(src_dir: Path, name: str, dst_dir: Path, index: int) -> None:
    for p in src_dir.glob(f'{name}.*'):
        suffix = p.name[len(name):]
        (dst_dir / f'frame-{index:06d}{suffix}').symlink_to(p.resolve())


def main(args) -> dict:
    root = Path(args.dataset)
    src = root / args.sequence
    ds = load_dataset(root, '7scenes')
    frames = sorted((f for f in ds.frames if f.image_path.parent.name == args.sequence),
                    key=lambda f: f.image_path.name)
    n_map = int(round(args.map_fraction * len(frames)))
    mapping, rest = frames[:n_map], frames[n_map:]
    idx, dist, ang = far_queries([f.T_cw for f in mapping], [f.T_cw for f in rest],
                                 args.near_cm, args.near_deg, args.cover_cm, args.cover_deg)
    idx = idx[::args.every]
    half = len(idx) // 2
    sets = {'tune': idx[:half], 'report': idx[half:]}
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    for seq, chosen in (('seq-01', None), ('seq-02', sets['tune']), ('seq-03', sets['report'])):
        d = out / seq
        d.mkdir(parents=True)
        group = mapping if chosen is None else [rest[i] for i in chosen]
        for i, f in enumerate(group):
            _link_frame(src, f.image_path.name.split('.')[0], d, i)
    for name in ('camera-intrinsics-color.txt', 'camera-intrinsics-depth.txt'):
        if (root / name).is_file():
            (out / name).symlink_to((root / name).resolve())
    (out / 'TrainSplit.txt').write_text('sequence1\n')
    (out / 'TestSplit.txt').write_text('sequence2\n' if args.queries == 'tune' else 'sequence3\n')
    record = {'source': str(src), 'mapping_frames': len(mapping),
              'criteria': {'near_cm': args.near_cm, 'near_deg': args.near_deg,
                           'cover_cm': args.cover_cm, 'cover_deg': args.cover_deg,
                           'every': args.every},
              'queries': args.queries}
    for k, chosen in sets.items():
        record[k] = {'frames': [rest[i].image_path.name for i in chosen],
                     'nearest_cm': [round(float(dist[i]), 2) for i in chosen],
                     'nearest_deg': [round(float(ang[i]), 2) for i in chosen],
                     'median_cm': float(np.median(dist[chosen])) if len(chosen) else None,
                     'median_deg': float(np.median(ang[chosen])) if len(chosen) else None}
    (out / 'split.json').write_text(json.dumps(record, indent=1))
    return record


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--dataset', type=Path, required=True, help='7-Scenes scene root')
    p.add_argument('--sequence', default='seq-01', help='sequence to split')
    p.add_argument('--out', type=Path, required=True, help='scene root to write (replaced)')
    p.add_argument('--map-fraction', type=float, default=0.5)
    p.add_argument('--near-cm', type=float, default=10.0)
    p.add_argument('--near-deg', type=float, default=20.0)
    p.add_argument('--cover-cm', type=float, default=30.0)
    p.add_argument('--cover-deg', type=float, default=30.0)
    p.add_argument('--every', type=int, default=3, help='keep every n-th far query')
    p.add_argument('--queries', choices=('tune', 'report'), default='report',
                   help='query set TestSplit.txt names')
    return p


if __name__ == '__main__':
    r = main(build_parser().parse_args())
    print(json.dumps({k: (v if not isinstance(v, dict) or 'frames' not in v else
                          {kk: vv for kk, vv in v.items() if kk != 'frames'
                           and not kk.startswith('nearest')} | {'n': len(v['frames'])})
                      for k, v in r.items()}, indent=1))
