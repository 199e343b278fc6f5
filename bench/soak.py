# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Soak test of the ``localizer`` node: a looped bag replay while its RSS is sampled.

Starts the node as its own process, measures the time from process start to the answer to
the first frame, replays a bag in a loop for ``--duration`` seconds through
``liteloc-bag replay-eval --attach`` (in-process), samples ``VmRSS`` of the node from
``/proc/<pid>/status``, stops the node with SIGINT and writes a JSON report.

Example::

    python bench/soak.py --map /work/out/demo/map.liteloc --bag /work/out/demo/bag
        --duration 600 --out /work/out/soak.json
"""

import argparse
import json
import logging
import math
import os
from pathlib import Path
import platform
import subprocess
import threading
import time
from typing import Dict, List, Optional

from liteloc_ros.ros.bag import replay_eval
from liteloc_ros.ros.environment import ros_environment
from liteloc_ros.ros.node_eval import node_command, stop_node
from rosbags.rosbag2 import Reader

logger = logging.getLogger('soak')


def rss_mb(pid: int) -> Optional[float]:
    """Resident set size of a process in MiB (``None`` once it is gone)."""
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


class RssSampler(threading.Thread):
    """Samples the RSS of ``pid`` every ``period`` seconds until stopped."""

    def __init__(self, pid: int, period: float) -> None:
        super().__init__(daemon=True)
        self.pid, self.period = pid, period
        self.samples: List[Dict[str, float]] = []
        self.halt = threading.Event()
        self.t0 = time.monotonic()

    def run(self) -> None:
        """Sample until :attr:`halt` is set or the process is gone."""
        while not self.halt.is_set():
            rss = rss_mb(self.pid)
            if rss is None:
                return
            self.samples.append({'t_s': time.monotonic() - self.t0, 'rss_mb': rss})
            self.halt.wait(self.period)


def soak(map_path: Path, bag: Path, duration: float, rate: float, period: float,
         params: List[str]) -> Dict:
    """
    Run the soak and return its report (see the module docstring).

    :param map_path: prebuilt map.
    :param bag: bag written by ``liteloc-bag from-dataset``.
    :param duration: seconds of looped playback.
    :param rate: playback speed.
    :param period: RSS sampling period, seconds.
    :param params: extra node parameters ``name:=value``.
    :return: the report dict.
    """
    with Reader(bag) as reader:
        bag_s = reader.duration * 1e-9
    loops = int(math.ceil(duration / max(bag_s / rate, 1e-3))) + 1
    start_wall = time.time_ns()
    proc = subprocess.Popen(node_command(map_path, params), env=ros_environment())
    sampler = RssSampler(proc.pid, period)
    sampler.start()
    try:
        summary = replay_eval(bag, attach=True, rate=rate, loop=loops, timeout=duration)
    finally:
        rc = stop_node(proc)
        sampler.halt.set()
        sampler.join()
    frames = summary.pop('frames')
    answered = [f for f in frames if f['status'] != 'DROPPED']
    first_s = ((answered[0]['stamp_ns'] - start_wall) * 1e-9 + answered[0]['latency_s']
               if answered else math.nan)
    rss = sampler.samples
    # baseline: first sample after the first answered frame (map loaded, models warm)
    warm_t = first_s if math.isfinite(first_s) else 0.0
    warm = [s for s in rss if s['t_s'] >= warm_t] or rss
    report = {
        'conf': {'map': str(map_path), 'bag': str(bag), 'duration_s': duration, 'rate': rate,
                 'loops_planned': loops, 'node_params': params, 'sample_period_s': period},
        'machine': {'node': platform.node(), 'cpus': os.cpu_count(),
                    'python': platform.python_version()},
        'node_exit_status': rc,
        'first_frame_s': first_s,
        'rss_first_mb': warm[0]['rss_mb'] if warm else math.nan,
        'rss_last_mb': rss[-1]['rss_mb'] if rss else math.nan,
        'rss_max_mb': max((s['rss_mb'] for s in rss), default=math.nan),
        'frames_sent': summary['frames_sent'],
        'frames_dropped': summary['frames_dropped'],
        'frames_failed': summary['frames_failed'],
        'latency_median_s': summary['latency_median_s'],
        'latency_p95_s': summary['latency_p95_s'],
        'summary': summary,
        'rss_samples': rss,
    }
    report['rss_growth_mb'] = report['rss_last_mb'] - report['rss_first_mb']
    return report


def main() -> None:
    """Parse the command line, run the soak, write the report."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--map', type=Path, required=True)
    parser.add_argument('--bag', type=Path, required=True)
    parser.add_argument('--duration', type=float, default=600.0, help='seconds (default 600)')
    parser.add_argument('--rate', type=float, default=1.0, help='playback speed')
    parser.add_argument('--sample-period', type=float, default=2.0, help='RSS period, s')
    parser.add_argument('-p', '--param', action='append', default=[], metavar='NAME:=VALUE')
    parser.add_argument('--out', type=Path, default=Path('/work/out/soak.json'))
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format='[%(levelname)s] %(name)s: %(message)s')
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    report = soak(args.map, args.bag, args.duration, args.rate, args.sample_period, args.param)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2, default=float))
    logger.info('first frame %.2f s after start; RSS %.1f -> %.1f MB (growth %.1f MB, max '
                '%.1f); %d frames sent, %d dropped, %d failed; report %s',
                report['first_frame_s'], report['rss_first_mb'], report['rss_last_mb'],
                report['rss_growth_mb'], report['rss_max_mb'], report['frames_sent'],
                report['frames_dropped'], report['frames_failed'], args.out)


if __name__ == '__main__':
    main()
