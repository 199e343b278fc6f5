# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

r"""
Benchmark of ``liteloc-map --images --positions`` on a Strecha scene, against its posed map.

The scene's mapping images (those not in ``list_test.txt``) are linked into a folder without
poses, their ground-truth camera centres written as a ``--positions`` file (standing in for
GPS), and the folder is mapped with ``liteloc-map --images ... --positions ...``; the queries
are then localized with ``liteloc-eval``'s :func:`~liteloc_ros.localization.evaluate.main`
against the ground truth. With ``--posed`` the same preset also maps the ground-truth model
(the existing path) and its queries are evaluated the same way, for the side-by-side. Prints
one JSON object: conf, SfM time and registration, alignment residuals, per-phase mapping times,
the median errors and recalls of both maps, and the machine.

Example::

    python bench/sfm_strecha.py --scene /data/strecha/Herz-Jesus-P8 --work /tmp/sfm_hj \\
        --posed --json bench_sfm_herzjesu.json
"""

import argparse
import json
import logging
import os
from pathlib import Path
import platform
import time
from typing import Any, Dict, Optional

from liteloc_ros.datasets import load_dataset
from liteloc_ros.geometry import camera_center
from liteloc_ros.localization import evaluate
from liteloc_ros.mapfile import load_map
from liteloc_ros.mapping import pipeline

logger = logging.getLogger('bench.sfm_strecha')


def prepare(scene: Path, work: Path) -> Dict[str, Path]:
    """Link the mapping images into ``work/images`` and write their centres as positions."""
    ds = load_dataset(scene, 'colmap')
    images, positions = work / 'images', work / 'positions.txt'
    images.mkdir(parents=True, exist_ok=True)
    lines = []
    for f in ds.split('train'):
        link = images / f.name
        if not link.exists():
            os.symlink(f.image_path.resolve(), link)
        c = camera_center(f.T_cw)
        lines.append(f'{f.name} {c[0]:.9f} {c[1]:.9f} {c[2]:.9f}\n')
    positions.write_text(''.join(lines))
    return {'images': images, 'positions': positions}


def _evaluate(map_path: Path, scene: Path) -> Dict[str, Any]:
    s = evaluate.main(map_path, scene, dataset_format='colmap', split='test', progress=False)
    m = load_map(map_path)
    keep = {k: v for k, v in s.items() if not isinstance(v, (list, dict)) or k == 'recall'}
    keep['num_gaussians'] = m.field.num
    keep['phase_s'] = m.meta.get('training', {}).get('phase_s')
    return keep


def run(scene: Path, work: Path, conf: str, steps: Optional[int], posed: bool) -> Dict[str, Any]:
    """Map the scene both ways (SfM; posed with ``posed``) and evaluate its queries."""
    inputs = prepare(scene, work)
    extra = ['--conf', conf] + (['--steps', str(steps)] if steps is not None else [])
    sfm_map = work / 'sfm.liteloc'
    t = time.perf_counter()
    rc = pipeline.cli(['--images', str(inputs['images']), '--positions',
                       str(inputs['positions']), '--out', str(sfm_map), *extra])
    if rc != 0:
        raise SystemExit(f'liteloc-map --images failed with status {rc}')
    out: Dict[str, Any] = {'scene': str(scene), 'conf': conf, 'steps': steps,
                           'sfm_map_total_s': time.perf_counter() - t}
    meta = load_map(sfm_map).meta
    out['sfm'] = {k: meta['sfm'][k] for k in ('num_images', 'num_registered', 'matching',
                                              'num_points3d', 'mean_reprojection_error_px',
                                              'camera', 'unregistered', 'sfm_s')}
    out['alignment'] = meta['frame']['alignment']
    out['sfm_map'] = _evaluate(sfm_map, scene)
    if posed:
        posed_map = work / 'posed.liteloc'
        t = time.perf_counter()
        rc = pipeline.cli(['--dataset', str(scene), '--format', 'colmap', '--out',
                           str(posed_map), *extra])
        if rc != 0:
            raise SystemExit(f'liteloc-map --dataset failed with status {rc}')
        out['posed_map_total_s'] = time.perf_counter() - t
        out['posed_map'] = _evaluate(posed_map, scene)
    out['machine'] = {'node': platform.node(), 'cpus': os.cpu_count(),
                      'load': os.getloadavg()}
    return out


def main() -> None:
    """Parse the command line, run, print (and optionally write) the JSON."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--scene', type=Path, required=True, help='a Strecha scene (COLMAP layout)')
    p.add_argument('--work', type=Path, required=True, help='output folder (maps, work dirs)')
    p.add_argument('--conf', default='outdoor', choices=sorted(pipeline.confs))
    p.add_argument('--steps', type=int, default=None, help='field training steps override')
    p.add_argument('--posed', action='store_true', help='also map the ground-truth model')
    p.add_argument('--json', type=Path, default=None)
    a = p.parse_args()
    logging.basicConfig(level=logging.INFO,
                        format='%(asctime)s %(levelname)s %(name)s: %(message)s')
    out = run(a.scene, a.work, a.conf, a.steps, a.posed)
    text = json.dumps(out, indent=1)
    print(text)
    if a.json is not None:
        a.json.write_text(text)


if __name__ == '__main__':
    main()
