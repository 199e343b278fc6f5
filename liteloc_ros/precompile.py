# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Compile the numba kernels once, at install time, into the cache every later run reads.

numba compiles a kernel the first time a process calls it and, with ``cache=True``, writes the
machine code to disk for the next process. Without this module the user's first run pays
for it (the node's first warm-up, ``liteloc-eval``'s first query: tens of seconds on two
cores). ``scripts/install.sh`` runs ``python -m liteloc_ros.precompile``, which runs what the
node's warm-up runs (:meth:`Localizer.warm_up` and the tracker's,
:func:`liteloc_ros.localization.tracking.warm_up`) and one mapping step (render, backward,
density control) on a small map made here (:func:`synthetic_map`), so every kernel is
compiled with the types of a real run; it prints JSON (seconds per part, the cache folder,
the kernels' signatures).

Where the cache is: inside a virtual environment ``liteloc_ros/__init__.py`` sets
``NUMBA_CACHE_DIR`` to ``<venv>/var/liteloc/numba-cache`` (unless the user set it) before
numba loads, so the install fills the folder the runs read; outside one, numba's default
(``__pycache__`` beside the sources, else the user's cache folder). numba keys the cache by
the source file (its path and modification time), the CPU it compiled for and the argument
types: an edited kernel, another CPU or ``LITELOC_CPU_ISA=avx2`` compiles again, once.
"""

import argparse
import json
import sys
import time
from typing import Any, Dict, List, Optional

import numpy as np
import torch
from tqdm import tqdm

from .camera import Camera
from .gaussians.gaussian_field import GaussianField
from .mapfile import LiteLocMap, views_of
from .networks.detector import SceneDetector

#: Backbone of :func:`synthetic_map`: the default one (XFeat, 64-D, stride 8), as a real map.
BACKBONE = {'name': 'xfeat', 'dim': 64, 'stride': 8, 'long_side': 640}


def _ring(n: int, radius: float, height: float) -> np.ndarray:
    """World-to-camera poses of ``n`` cameras on a circle (world z up), looking at its axis."""
    poses = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        c = np.array([radius * np.cos(a), radius * np.sin(a), height])
        forward = np.array([-np.cos(a), -np.sin(a), 0.0])
        down = np.array([0.0, 0.0, -1.0])
        R_wc = np.stack([np.cross(down, forward), down, forward], axis=1)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R_wc.T, -R_wc.T @ c
        poses.append(T)
    return np.array(poses)


def synthetic_map(num: int = 6000, seed: int = 0) -> LiteLocMap:
    """
    Return a small map of the default backbone: a room's walls and floor, cameras inside.

    Random features on small opaque Gaussians: what the kernels see is a real map's types and
    sizes, not its content.

    :param num: Gaussians
    :param seed: random seed
    :return: the map, with 8 mapping cameras and every 8th Gaussian a landmark
    """
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(num, 2, generator=g) * 8 - 4
    side = torch.randint(0, 5, (num,), generator=g)
    means = torch.zeros(num, 3)
    z = (u[:, 1] + 4) / 4                                   # walls 0 to 2 m high
    means[side == 0] = torch.stack([u[:, 0], torch.full((num,), 4.0), z], 1)[side == 0]
    means[side == 1] = torch.stack([u[:, 0], torch.full((num,), -4.0), z], 1)[side == 1]
    means[side == 2] = torch.stack([torch.full((num,), 4.0), u[:, 0], z], 1)[side == 2]
    means[side == 3] = torch.stack([torch.full((num,), -4.0), u[:, 0], z], 1)[side == 3]
    means[side == 4] = torch.stack([u[:, 0], u[:, 1], torch.zeros(num)], 1)[side == 4]
    field = GaussianField(means, torch.randn(num, 4, generator=g),
                          torch.full((num, 3), -3.0) + 0.3 * torch.rand(num, 3, generator=g),
                          torch.full((num,), 3.0),
                          torch.randn(num, BACKBONE['dim'], generator=g))
    torch.manual_seed(seed)
    det = SceneDetector(BACKBONE['dim']).state_dict()
    T = _ring(8, 1.5, 1.0)
    K = Camera.pinhole(640, 480, 525.0, 525.0, 320.0, 240.0).K
    meta = {'backbone': dict(BACKBONE), 'detector': {'upsample': 2, 'stride': 4.0},
            'field': {'train_scale': 1}}
    return LiteLocMap(field, torch.arange(0, num, 8), det, meta,
                      views_of(T, np.repeat(K[None], len(T), 0), [[640, 480]] * len(T)))


def _localization(m: LiteLocMap, camera: Camera) -> Dict[str, float]:
    """Run the node's warm-ups (single shot, then tracked) on ``m``: seconds of each."""
    from .localization import Localizer, Tracker
    from .localization.tracking import warm_up as warm_up_tracker
    loc = Localizer(m)
    return {'localizer_warm_up': loc.warm_up(camera),
            'tracker_warm_up': warm_up_tracker(Tracker(loc), camera)}


def _mapping(m: LiteLocMap) -> Dict[str, float]:
    """Run one mapping step (render, backward with depth, density control): its seconds."""
    from .mapping.train import Trainer, TrainConf
    from .mapping.train_views import View
    t0 = time.perf_counter()
    cam = Camera.pinhole(80, 60, 65.6, 65.6, 40.0, 30.0)
    T = m.views['T_cw'][0].numpy()
    desc = torch.nn.functional.normalize(torch.randn(60, 80, BACKBONE['dim']), dim=-1).half()
    view = View('warm-up', cam, T, desc, torch.full((60, 80), 2.0))
    conf = TrainConf(steps=2, depth_weight=0.1, densify_start=0, densify_every=1,
                     checkpoint_every=0)
    trainer = Trainer(conf, m.field, 4.0)
    for _ in range(conf.steps):
        trainer.train_step(view)
    return {'mapping_step': time.perf_counter() - t0}


def kernels() -> Dict[str, Any]:
    """Return every numba kernel (dispatcher) of the package by its dotted name."""
    from .gaussians import _backend_numba
    from .localization import _kernels
    return {f'{mod.__name__}.{name}': f for mod in (_backend_numba, _kernels)
            for name, f in sorted(vars(mod).items())
            if hasattr(f, 'signatures') and hasattr(f, 'py_func')}


def signatures() -> Dict[str, List[str]]:
    """
    Return every kernel of the package and the signatures it holds in this process.

    A kernel called only from other kernels holds none when its callers came from the cache
    (their machine code includes it).
    """
    return {k: [str(s) for s in f.signatures] for k, f in kernels().items()}


def compiled() -> Dict[str, int]:
    """Return the kernels this process compiled, not found in the cache: signatures each."""
    out = {k: sum(f.stats.cache_misses.values()) for k, f in kernels().items()}
    return {k: n for k, n in out.items() if n}


def compile_kernels(progress: bool = True) -> Dict[str, Any]:
    """
    Compile (or load from the cache) every kernel a run uses; return what it did, as JSON.

    :param progress: show a tqdm bar over the parts
    :return: ``{'cache_dir', 'seconds': {part: s}, 'total_s', 'compiled': {name: n}, 'kernels':
        {name: [sig]}}``: ``compiled`` the kernels compiled here (empty when all came from the
        cache)
    """
    import numba
    t0 = time.perf_counter()
    m = synthetic_map()
    camera = Camera.pinhole(640, 480, 525.0, 525.0, 320.0, 240.0)
    seconds: Dict[str, float] = {}
    parts = [('localization', lambda: _localization(m, camera)), ('mapping', lambda: _mapping(m))]
    for name, run in tqdm(parts, desc='compiling kernels', unit='part', disable=not progress):
        seconds.update(run())
    return {'cache_dir': numba.config.CACHE_DIR or None,
            'seconds': {k: round(v, 3) for k, v in seconds.items()},
            'total_s': round(time.perf_counter() - t0, 3), 'compiled': compiled(),
            'kernels': signatures()}


def main(argv: Optional[List[str]] = None) -> int:
    """``python -m liteloc_ros.precompile [--quiet]``: compile, print the JSON record."""
    p = argparse.ArgumentParser(description='Compile the numba kernels into their cache.')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    args = p.parse_args(argv)
    rec = compile_kernels(progress=not args.quiet)
    print(json.dumps(rec, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
