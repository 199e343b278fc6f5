# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Live streaming benchmark of the ``localizer`` node: the nav2 and plain configurations.

Runs ``liteloc-bag live-eval`` (:func:`liteloc_ros.ros.live.live_eval`) once per
configuration, one after the other (never two nodes at once), on the same dataset and map,
each with a node process of its own, and prints one JSON object: the machine (CPUs, load
average before and after each run), the conf, the headline numbers side by side and each
configuration's summary without its per-image records. ``--out`` writes the same object
with the per-image records.

Example::

    python bench/stream.py --map /work/out/redkitchen.liteloc
        --dataset /work/shared/data/7scenes/redkitchen --rate 10 --out /work/out/stream.json

The node runs as ``python -m liteloc_ros.ros.node``, so it imports ``liteloc_ros`` from the
working directory first: to stream the same client into another checkout's node (a before /
after table), run from that checkout with this one on ``PYTHONPATH``::

    cd /path/to/old/checkout && PYTHONPATH=/path/to/this/checkout python \
        /path/to/this/checkout/bench/stream.py --map ... --dataset ...
"""

import argparse
import json
import logging
import os
from pathlib import Path
import platform
import time
from typing import Any, Dict, List

from liteloc_ros.localization import evaluate
from liteloc_ros.ros.live import CONFIGS, live_eval
import numpy as np

logger = logging.getLogger('stream')

#: Summary keys shown side by side (``nav2_pose`` is the nav2 configuration's alone).
HEADLINE = ('frames_sent', 'answered', 'poses', 'poses_per_s', 'latency_median_s',
            'latency_p95_s', 'frames_dropped_by_node', 'tracked_fraction', 'median_t_cm',
            'median_r_deg', 'first_pose_s', 'longest_gap_s', 'node_cpu_cores', 'client_cpu_cores',
            'node_exit_status')


def machine() -> Dict[str, Any]:
    """CPUs, load average and Python of this machine."""
    return {'node': platform.node(), 'nproc': os.cpu_count(),
            'loadavg': list(os.getloadavg()), 'python': platform.python_version()}


def offline_step(args: argparse.Namespace, out: Path) -> Dict[str, Any]:
    """
    Time the offline tracking step on the split's frames (``liteloc-eval --tracking``, here).

    Every frame of the split at ``--rate`` (``--stride`` is not applied: use it with 1).

    :return: ``{'median_s': median time of the tracked frames, 'tracked': count, 'wall_s'}``.
    """
    t0 = time.monotonic()
    evaluate.main(args.map, args.dataset, out=out, split=args.split, progress=False,
                  tracking=True, fps=args.rate, limit=args.limit)
    queries = json.loads(out.read_text())['queries']
    steps = [q['times']['total'] for q in queries if q.get('mode') == 'tracking']
    return {'median_s': float(np.median(steps)) if steps else None, 'tracked': len(steps),
            'wall_s': time.monotonic() - t0}


def delivery(report: Dict[str, Any], rate: float) -> Dict[str, Any]:
    """
    Poses per second of each configuration over what the localizer can deliver offline.

    What it can: ``min(rate, 1 / offline step)``, the step being the mean of the offline runs
    before and after the streams (this machine's speed drifts within minutes).
    """
    steps = [o['median_s'] for o in report['offline'] if o['median_s']]
    if not steps:
        return {}
    can = min(rate, 1.0 / float(np.mean(steps)))
    return {'offline_step_s': float(np.mean(steps)), 'possible_poses_per_s': can,
            'fraction': {name: run['poses_per_s'] / can for name, run in report['runs'].items()
                         if run.get('poses_per_s') is not None}}


def stream(args: argparse.Namespace, configs: List[str]) -> Dict[str, Any]:
    """
    Run :func:`live_eval` for each configuration and collect the report.

    :param args: the parsed command line.
    :param configs: configuration names, in order.
    :return: the report (see the module docstring), per-image records under ``frames``.
    """
    report: Dict[str, Any] = {
        'conf': {'map': str(args.map), 'dataset': str(args.dataset), 'rate': args.rate,
                 'stride': args.stride, 'limit': args.limit, 'duration': args.duration,
                 'split': args.split, 'node_params': args.param, 'configs': configs,
                 'node_cwd': os.getcwd()},
        'machine': machine(), 'runs': {}, 'frames': {}, 'offline': []}
    scratch = Path(args.out or 'stream').with_suffix('.offline.json')
    if args.offline:
        report['offline'].append(offline_step(args, scratch))
    for name in configs:
        load_before = list(os.getloadavg())
        t0 = time.monotonic()
        summary = live_eval(args.dataset, args.map, config=name, rate=args.rate,
                            stride=args.stride, split=args.split, limit=args.limit,
                            duration=args.duration, node_params=args.param,
                            startup_timeout=args.startup_timeout)
        report['frames'][name] = summary.pop('frames')
        summary['bench'] = {'wall_s': time.monotonic() - t0, 'loadavg_before': load_before,
                            'loadavg_after': list(os.getloadavg())}
        report['runs'][name] = summary
        logger.info('%s: %s poses of %s images, Nav2 pose %s', name, summary['poses'],
                    summary['frames_sent'], summary.get('nav2_pose'))
    if args.offline:
        report['offline'].append(offline_step(args, scratch))
        report['delivery'] = delivery(report, args.rate)
    report['side_by_side'] = {key: {name: run.get(key) for name, run in report['runs'].items()}
                              for key in HEADLINE}
    return report


def main() -> None:
    """Parse the command line, run the configurations, print (and write) the report."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--map', type=Path, required=True)
    parser.add_argument('--dataset', type=Path, required=True)
    parser.add_argument('--rate', type=float, default=10.0, help='images per second')
    parser.add_argument('--stride', type=int, default=1, help='play every N-th frame')
    parser.add_argument('--limit', type=int, default=None, help='play at most N frames')
    parser.add_argument('--duration', type=float, default=None,
                        help='stream S seconds per configuration (default: the frames once)')
    parser.add_argument('--split', choices=('train', 'test'), default='test')
    parser.add_argument('--configs', default='nav2,plain',
                        help=f"comma-separated, of {', '.join(CONFIGS)} (default nav2,plain)")
    parser.add_argument('-p', '--param', action='append', default=[], metavar='NAME:=VALUE',
                        help='extra node parameter for every configuration (repeatable)')
    parser.add_argument('--startup-timeout', type=float, default=300.0)
    parser.add_argument('--out', type=Path, default=None, help='report JSON, per-image too')
    parser.add_argument('--offline', action='store_true',
                        help='also time the offline tracking step on the same frames, before and '
                        'after the streams, and report the delivered fraction of it')
    args = parser.parse_args()
    configs = [c.strip() for c in args.configs.split(',') if c.strip()]
    unknown = [c for c in configs if c not in CONFIGS]
    if unknown or not configs:
        parser.error(f"unknown configuration(s) {unknown}; choose from {', '.join(CONFIGS)}")
    logging.basicConfig(level=logging.INFO, format='[%(levelname)s] %(name)s: %(message)s')
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    report = stream(args, configs)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1, default=float))
        logger.info('wrote %s', args.out)
    report.pop('frames')
    print(json.dumps(report, indent=1, default=float))


if __name__ == '__main__':
    main()
