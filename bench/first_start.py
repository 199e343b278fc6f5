# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The node's first warm-up after an install, with and without the install-time compile.

Each run is a fresh process (what a user's start is) doing the node's warm-up on a real map
(``Worker._warm_up``: :func:`liteloc_ros.localization.tracking.warm_up` at 640x480) and timing
it, with ``NUMBA_CACHE_DIR`` a folder of this benchmark's:

1. ``cold``: an empty cache, as the first start after an install without
   :mod:`liteloc_ros.precompile` (numba compiles every kernel);
2. ``warm``: the same cache again, as every later start;
3. ``install``: a new empty cache filled by ``python -m liteloc_ros.precompile`` (what
   ``scripts/install.sh`` runs), then ``after_install``: the first start on it.

``after_install`` should read as ``warm``; ``new_cache_files`` counts the kernels the start
still had to compile (0: the install compiled all it needs). With ``--dataset``, two
``liteloc-eval --limit 4`` runs on the installed cache follow: without the warm-up
(``--no-warm-up``: the first query pays for the first calls) and with it (the default); each
gives its per-query seconds. Prints JSON::

    PYTHONPATH=$PWD python bench/first_start.py --map liteloc_demo/map.liteloc \
        --dataset liteloc_demo/scene --json out.json
"""

import argparse
import json
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time
from typing import Any, Dict, List

CHILD = """
import json, sys, time
t0 = time.perf_counter()
from liteloc_ros.localization import Localizer, Tracker
from liteloc_ros.localization.tracking import warm_up
from liteloc_ros.localization.warm_up import WARM_UP_CAMERA
loc = Localizer(sys.argv[1])
t1 = time.perf_counter()
w = warm_up(Tracker(loc), WARM_UP_CAMERA)
print(json.dumps({'import_and_load_s': t1 - t0, 'warm_up_s': w}))
"""


def _files(folder: Path) -> int:
    """Files under ``folder`` (the cache's index and machine-code files)."""
    return sum(len(f) for _, _, f in os.walk(folder))


def _run(args: List[str], cache: Path) -> Dict[str, Any]:
    """Run a Python child with ``NUMBA_CACHE_DIR=cache``; the JSON it printed, timed."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    before = _files(cache)
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, *args], env=env, capture_output=True, text=True,
                         check=True).stdout
    rec = {'process_s': round(time.perf_counter() - t0, 3),
           'new_cache_files': _files(cache) - before}
    text = out.strip()
    rec.update(json.loads(text[text.index('{'):]) if '{' in text else {})
    return rec


def _eval(map_path: Path, dataset: Path, cache: Path, warm_up: bool) -> Dict[str, Any]:
    """Run ``liteloc-eval --limit 4`` in a fresh process: warm-up and per-query seconds."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / 'eval.json'
        args = ['-m', 'liteloc_ros.localization.evaluate', '--map', str(map_path), '--dataset',
                str(dataset), '--limit', '4', '--out', str(out)] + ([] if warm_up else
                                                                    ['--no-warm-up'])
        rec = _run(args, cache)
        doc = json.loads(out.read_text())
    return {'process_s': rec['process_s'], 'new_cache_files': rec['new_cache_files'],
            'warm_up_s': doc['summary'].get('warm_up_s'),
            'query_s': [round(q['times']['total'], 3) for q in doc['queries']]}


def main() -> None:
    """Run the four starts and print (and optionally write) the JSON record."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--map', type=Path, required=True, help='a real map file')
    p.add_argument('--dataset', type=Path, default=None,
                   help="the map's dataset: also time liteloc-eval's first queries")
    p.add_argument('--json', type=Path, default=None, help='also write the record here')
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        a, b = Path(tmp) / 'a', Path(tmp) / 'b'
        child = ['-c', CHILD, str(args.map)]
        runs = {'cold': _run(child, a), 'warm': _run(child, a)}
        install = _run(['-m', 'liteloc_ros.precompile', '--quiet'], b)
        runs['install'] = {k: install[k] for k in ('process_s', 'new_cache_files', 'total_s',
                                                   'seconds')}
        runs['after_install'] = _run(child, b)
        if args.dataset is not None:
            runs['eval_no_warm_up'] = _eval(args.map, args.dataset, b, False)
            runs['eval'] = _eval(args.map, args.dataset, b, True)
    rec = {'map': str(args.map), 'cpus': os.cpu_count(),
           'load_avg_1min': round(os.getloadavg()[0], 2), 'runs': runs,
           'note': 'warm_up_s is the node warm-up (tracking.warm_up, 640x480) in a fresh '
                   'process; new_cache_files: kernels that process compiled'}
    text = json.dumps(rec, indent=1)
    print(text)
    if args.json is not None:
        args.json.write_text(text + '\n')


if __name__ == '__main__':
    main()
