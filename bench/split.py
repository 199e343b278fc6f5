# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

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

With ``--holes N`` the split punches holes instead: ``N`` hole centres are placed on the
mapping sequence's trajectory about ``--hole-spacing-m`` apart (by path length), every mapping
frame whose centre lies within ``--hole-radius-cm`` of a centre is dropped *at any angle*, and
the rest of the sequence becomes ``seq-01``. The frames inside the holes, of the mapping
sequence and of the ``--near-sequence`` alike, are the *far* queries (``seq-02``); the
near-sequence frames outside every hole are the *near* queries (``seq-03``), on the same map.
``split.json`` records each query's distance and optical-axis angle to its nearest mapping
camera by centre distance, and the smallest angle among the cameras within ``--cover-cm``.

With ``--min-angle-deg A`` as well (an *angle split*), every remaining mapping frame within
``--angle-radius-cm`` of a hole centre whose optical axis is within ``A`` of the axis of any
frame inside that hole is dropped too, so that the mapping cameras still near a far query look
at least ``A`` away from it.

Linking, not copying, keeps research data out of any tree this writes to.

Example::

    python bench/split.py --dataset /data/7scenes/redkitchen --sequence seq-01 \\
        --out /tmp/redkitchen_far --queries report
    python bench/split.py --dataset /data/7scenes/redkitchen --holes 4 \\
        --out /tmp/redkitchen_holes --queries far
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
    cm, zm = _centres_axes(map_T)
    cq, zq = _centres_axes(query_T)
    dist = 100 * np.linalg.norm(cq[:, None] - cm[None], axis=-1)
    ang = np.degrees(np.arccos(np.clip(zq @ zm.T, -1.0, 1.0)))
    near = ((dist < near_cm) & (ang < near_deg)).any(1)
    covered = (np.where(ang < cover_deg, dist, np.inf) < cover_cm).any(1)
    # the nearest mapping camera in the units the thresholds use
    nearest = np.argmin(dist / near_cm + ang / near_deg, axis=1)
    rows = np.arange(len(query_T))
    return np.nonzero(~near & covered)[0], dist[rows, nearest], ang[rows, nearest]


def _centres_axes(Ts):
    return (np.stack([camera_center(T) for T in Ts]),
            np.stack([np.asarray(T)[2, :3] for T in Ts]))


def hole_centres(centres: np.ndarray, n: int, spacing_m: float) -> np.ndarray:
    """Return ``n`` trajectory points about ``spacing_m`` apart by path length, centred."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centres, axis=0), axis=1))])
    span = spacing_m * (n - 1)
    if arc[-1] < span:
        raise SystemExit(f'split: the trajectory is {arc[-1]:.2f} m long, too short for {n} '
                         f'holes {spacing_m} m apart')
    start = 0.5 * (arc[-1] - span)
    return centres[np.searchsorted(arc, start + spacing_m * np.arange(n))]


def nearest_camera(map_T, query_T, cover_cm):
    """
    Return per query the distances and angles to the mapping cameras.

    The distance (cm) to the nearest mapping camera, that camera's optical-axis angle (deg),
    and the smallest angle among the mapping cameras within ``cover_cm`` (180 when none is).
    """
    cm, zm = _centres_axes(map_T)
    cq, zq = _centres_axes(query_T)
    dist = 100 * np.linalg.norm(cq[:, None] - cm[None], axis=-1)
    ang = np.degrees(np.arccos(np.clip(zq @ zm.T, -1.0, 1.0)))
    rows = np.arange(len(query_T))
    nearest = dist.argmin(1)
    return (dist[rows, nearest], ang[rows, nearest],
            np.where(dist < cover_cm, ang, 180.0).min(1))


def _link_frame(src_dir: Path, name: str, dst_dir: Path, index: int) -> None:
    for p in src_dir.glob(f'{name}.*'):
        suffix = p.name[len(name):]
        (dst_dir / f'frame-{index:06d}{suffix}').symlink_to(p.resolve())


def _sequence(ds, name):
    return sorted((f for f in ds.frames if f.image_path.parent.name == name),
                  key=lambda f: f.image_path.name)


def _write_scene(root: Path, out: Path, groups) -> None:
    if out.exists():
        shutil.rmtree(out)
    for seq, frames in groups.items():
        d = out / seq
        d.mkdir(parents=True)
        for i, f in enumerate(frames):
            _link_frame(f.image_path.parent, f.image_path.name.split('.')[0], d, i)
    for name in ('camera-intrinsics-color.txt', 'camera-intrinsics-depth.txt'):
        if (root / name).is_file():
            (out / name).symlink_to((root / name).resolve())
    (out / 'TrainSplit.txt').write_text('sequence1\n')


def _turned_towards(frames, holed, in_hole, centres, radius_m, max_deg) -> np.ndarray:
    """
    Mark the ``frames`` that look into a hole from near it.

    A frame is marked when it lies within ``radius_m`` of a hole centre and looks within
    ``max_deg`` of a frame of ``holed`` inside that same hole (``in_hole`` marks those).
    """
    c, z = _centres_axes([f.T_cw for f in frames])
    ch, zh = _centres_axes([f.T_cw for f in holed])
    drop = np.zeros(len(frames), dtype=bool)
    for centre in centres:
        members = in_hole & (np.linalg.norm(ch - centre, axis=1) < radius_m)
        if not members.any():
            continue
        close = np.linalg.norm(c - centre, axis=1) < radius_m
        cos = np.clip(z @ zh[members].T, -1.0, 1.0).max(1)
        drop |= close & (np.degrees(np.arccos(cos)) < max_deg)
    return drop


def holes_main(args) -> dict:
    """Punch holes in the mapping sequence; far queries inside them, near ones outside."""
    root = Path(args.dataset)
    ds = load_dataset(root, '7scenes')
    seq = _sequence(ds, args.sequence)
    other = _sequence(ds, args.near_sequence)
    c_seq = _centres_axes([f.T_cw for f in seq])[0]
    centres = hole_centres(c_seq, args.holes, args.hole_spacing_m)
    radius = args.hole_radius_cm / 100

    def inside(frames):
        c = _centres_axes([f.T_cw for f in frames])[0]
        return (np.linalg.norm(c[:, None] - centres[None], axis=-1) < radius).any(1)

    in_seq, in_other = inside(seq), inside(other)
    dropped = in_seq.copy()
    if args.min_angle_deg > 0:
        dropped |= _turned_towards(seq, seq + other, np.concatenate([in_seq, in_other]),
                                   centres, args.angle_radius_cm / 100, args.min_angle_deg)
    mapping = [f for f, h in zip(seq, dropped) if not h]
    near = [f for f, h in zip(other, in_other) if not h]
    map_T = [f.T_cw for f in mapping]
    far = [f for f, h in zip(seq + other, np.concatenate([in_seq, in_other])) if h]
    # a frame at a hole's rim has mapping cameras just outside it: not a far view
    far_cm = nearest_camera(map_T, [f.T_cw for f in far], args.cover_cm)[0]
    far = [f for f, d in zip(far, far_cm) if d >= args.far_min_cm][::args.every]
    _write_scene(root, Path(args.out), {'seq-01': mapping, 'seq-02': far, 'seq-03': near})
    (Path(args.out) / 'TestSplit.txt').write_text(
        'sequence2\n' if args.queries == 'far' else 'sequence3\n')
    record = {'source': str(root), 'mapping_sequence': args.sequence,
              'mapping_frames': len(mapping), 'dropped_frames': int(dropped.sum()),
              'hole_centres': [[round(float(x), 4) for x in c] for c in centres],
              'criteria': {'holes': args.holes, 'hole_radius_cm': args.hole_radius_cm,
                           'min_angle_deg': args.min_angle_deg,
                           'angle_radius_cm': args.angle_radius_cm,
                           'hole_spacing_m': args.hole_spacing_m, 'every': args.every,
                           'cover_cm': args.cover_cm, 'far_min_cm': args.far_min_cm},
              'queries': args.queries}
    for k, frames in (('far', far), ('near', near)):
        dist, ang_nearest, ang = nearest_camera(map_T, [f.T_cw for f in frames], args.cover_cm)
        record[k] = {'frames': [f'{f.image_path.parent.name}/{f.image_path.name}'
                                for f in frames],
                     'nearest_cm': [round(float(x), 2) for x in dist],
                     'nearest_deg': [round(float(x), 2) for x in ang_nearest],
                     'min_deg_within_cover': [round(float(x), 2) for x in ang],
                     'median_cm': float(np.median(dist)) if len(frames) else None,
                     'median_deg': float(np.median(ang_nearest)) if len(frames) else None,
                     'median_min_deg_within_cover': (float(np.median(ang)) if len(frames)
                                                     else None)}
    (Path(args.out) / 'split.json').write_text(json.dumps(record, indent=1))
    return record


def main(args) -> dict:
    if args.holes:
        return holes_main(args)
    if args.queries not in ('tune', 'report'):
        raise SystemExit('split: --queries far|near needs --holes')
    root = Path(args.dataset)
    src = root / args.sequence
    ds = load_dataset(root, '7scenes')
    frames = _sequence(ds, args.sequence)
    n_map = int(round(args.map_fraction * len(frames)))
    mapping, rest = frames[:n_map], frames[n_map:]
    idx, dist, ang = far_queries([f.T_cw for f in mapping], [f.T_cw for f in rest],
                                 args.near_cm, args.near_deg, args.cover_cm, args.cover_deg)
    idx = idx[::args.every]
    half = len(idx) // 2
    sets = {'tune': idx[:half], 'report': idx[half:]}
    out = Path(args.out)
    _write_scene(root, out, {'seq-01': mapping, 'seq-02': [rest[i] for i in sets['tune']],
                             'seq-03': [rest[i] for i in sets['report']]})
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
    p.add_argument('--queries', choices=('tune', 'report', 'far', 'near'), default=None,
                   help='query set TestSplit.txt names (tune|report; with --holes far|near)')
    p.add_argument('--holes', type=int, default=0, help='punch this many holes (0: off)')
    p.add_argument('--hole-radius-cm', type=float, default=30.0)
    p.add_argument('--hole-spacing-m', type=float, default=1.0)
    p.add_argument('--far-min-cm', type=float, default=10.0,
                   help='with --holes: a far query is at least this far from every camera')
    p.add_argument('--min-angle-deg', type=float, default=0.0,
                   help='with --holes: also drop mapping frames near a hole that look within '
                        'this angle of a frame inside it (0: off)')
    p.add_argument('--angle-radius-cm', type=float, default=100.0,
                   help='with --min-angle-deg: how far from a hole centre frames are dropped')
    p.add_argument('--near-sequence', default='seq-03',
                   help='with --holes: the other sequence (far frames in holes, near outside)')
    return p


if __name__ == '__main__':
    a = build_parser().parse_args()
    a.queries = a.queries or ('far' if a.holes else 'report')
    r = main(a)
    print(json.dumps({k: (v if not isinstance(v, dict) or 'frames' not in v else
                          {kk: vv for kk, vv in v.items() if kk != 'frames'
                           and not kk.startswith('nearest')} | {'n': len(v['frames'])})
                      for k, v in r.items()}, indent=1))
