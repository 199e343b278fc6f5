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
``liteloc-map``: build a LiteLoc map file from a posed image dataset.

Chains the stages of :mod:`liteloc_ros.mapping` (descriptors -> initial points -> field
training -> landmarks -> detector) in a work directory (default ``<out>.work/``; every stage
reuses its output there unless ``overwrite``) and writes the map with
:func:`liteloc_ros.mapfile.save_map`. Presets (:data:`confs`):

- ``'indoor'``: 7-Scenes-like RGB-D scenes (depth initialisation, 8,000 steps: more accurate
  maps than 4,000).
- ``'outdoor'``: Strecha / Cambridge (triangulated or SfM initialisation, gradient threshold
  twice the indoor one as STDLoc outdoors, 3,000 steps).
- ``'fast'``: 2,000 steps and small caps, for tests and smoke runs.

Without ``--conf`` the preset follows the dataset format (:func:`preset_for_format`). The
measurements behind the presets are in ``docs/decisions/mapping-and-rendering.md``.

With ``--bag`` the frames come from a robot's rosbag2 recording instead
(:mod:`liteloc_ros.datasets.rosbag`; preset ``indoor`` unless ``--conf``).

Example::

    liteloc-map --dataset /data/7scenes/redkitchen --out /maps/redkitchen.liteloc
    liteloc-map --bag /bags/floor2 --image-topic /camera/image_raw --out /maps/floor2.liteloc
"""

import argparse
import dataclasses
import logging
from pathlib import Path
import resource
import shutil
import time
from typing import Dict, List, Optional, Union

import numpy as np
import torch

from . import descriptors, init_points, landmarks, train, train_detector
from .descriptors import DescriptorConf
from .init_points import InitConf
from .landmarks import LandmarkConf
from .train import TrainConf
from .train_detector import DetectorConf
from .. import mapfile
from ..camera import camera_record
from ..datasets import Dataset, DatasetError, detect_format, FORMATS, load_dataset
from ..datasets import rosbag
from ..gaussians.gaussian_field import load_field

logger = logging.getLogger(__name__)

PathLike = Union[str, Path]
MAP_CONVENTIONS = {
    'pose': 'T_cw world-to-camera 4x4 (docs/conventions.md)',
    'camera_axes': 'opencv (x right, y down, z forward)',
    'quaternion': 'wxyz',
    'pixel_centre': '+0.5',
    'units': 'metres',
}


@dataclasses.dataclass
class MapConf:
    """
    All settings of one mapping run.

    :param name: preset name (recorded in the map).
    :param descriptors: stage 1.
    :param init: stage 2.
    :param train: stage 3.
    :param landmarks: stage 4.
    :param detector: stage 5.
    :param half_features: store the features as float16 in the map file.
    """

    name: str = 'indoor'
    descriptors: DescriptorConf = dataclasses.field(default_factory=DescriptorConf)
    init: InitConf = dataclasses.field(default_factory=InitConf)
    train: TrainConf = dataclasses.field(default_factory=TrainConf)
    landmarks: LandmarkConf = dataclasses.field(default_factory=LandmarkConf)
    detector: DetectorConf = dataclasses.field(default_factory=DetectorConf)
    half_features: bool = True


def _indoor() -> MapConf:
    return MapConf(name='indoor',
                   init=InitConf(source='auto', max_points=40000),
                   train=TrainConf(steps=8000, grad_threshold=6e-5, max_gaussians=70000))


def _outdoor() -> MapConf:
    return MapConf(name='outdoor',
                   init=InitConf(source='auto', max_points=40000),
                   train=TrainConf(steps=3000, grad_threshold=1.2e-4, max_gaussians=70000))


def _fast() -> MapConf:
    return MapConf(name='fast',
                   init=InitConf(max_points=8000, depth_frame_step=2),
                   train=TrainConf(steps=2000, densify_start=100, densify_every=50,
                                   max_gaussians=15000, checkpoint_every=100),
                   landmarks=LandmarkConf(num_anchors=2048, max_views=40),
                   detector=DetectorConf(steps=150, max_views=40))


#: Named presets (hloc style): name -> factory of a fresh :class:`MapConf`.
confs = {'indoor': _indoor, 'outdoor': _outdoor, 'fast': _fast}


def preset_for_format(fmt: str) -> str:
    """Name of the preset for a dataset format: indoor for 7-Scenes (RGB-D), else outdoor."""
    return 'indoor' if fmt == '7scenes' else 'outdoor'


def get_conf(name: str) -> MapConf:
    """Return a fresh copy of a named preset."""
    if name not in confs:
        raise ValueError(f'unknown mapping preset {name!r}; choose from {sorted(confs)}')
    return confs[name]()


def with_overrides(conf: MapConf, backbone: Optional[str] = None,
                   weights: Optional[str] = None, steps: Optional[int] = None,
                   device: Optional[str] = None) -> MapConf:
    """
    Apply command-line overrides to a copy of ``conf`` (None keeps a value).

    :param conf: base settings.
    :param backbone: descriptor backbone.
    :param weights: descriptor weights file.
    :param steps: field training steps.
    :param device: torch device of every stage.
    :return: the new settings.
    """
    d = conf.descriptors
    d = dataclasses.replace(d, backbone=backbone or d.backbone,
                            weights=str(weights) if weights is not None else d.weights)
    t = conf.train if steps is None else dataclasses.replace(conf.train, steps=int(steps))
    lm, det = conf.landmarks, conf.detector
    if device is not None:
        d, t = dataclasses.replace(d, device=device), dataclasses.replace(t, device=device)
        lm, det = dataclasses.replace(lm, device=device), dataclasses.replace(det, device=device)
    return dataclasses.replace(conf, descriptors=d, train=t, landmarks=lm, detector=det)


def _bounds(means: np.ndarray) -> Dict[str, List[float]]:
    return {'min': means.min(0).tolist(), 'max': means.max(0).tolist(),
            'p01': np.percentile(means, 1, axis=0).tolist(),
            'p99': np.percentile(means, 99, axis=0).tolist()}


def peak_rss_mb() -> float:
    """Peak resident set size of this process (MiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def work_dir_for(out_path: PathLike, work_dir: Optional[PathLike] = None) -> Path:
    """Work directory of a map: ``work_dir`` if given, else ``<out_path>.work``."""
    out_path = Path(out_path)
    return Path(work_dir) if work_dir is not None else out_path.with_name(out_path.name + '.work')


def main(conf: MapConf, dataset_path: Union[PathLike, Dataset], out_path: PathLike,
         dataset_format: str = 'auto', work_dir: Optional[PathLike] = None,
         overwrite: bool = False, source_meta: Optional[Dict] = None) -> Path:
    """
    Build a map file.

    :param conf: settings (e.g. ``get_conf('indoor')``).
    :param dataset_path: dataset root, or a dataset already read (e.g. from a bag).
    :param out_path: map file to write.
    :param dataset_format: dataset format or ``'auto'``.
    :param work_dir: intermediate results (default ``<out_path>.work``).
    :param overwrite: recompute every stage and replace an existing map file.
    :param source_meta: entries added to the map's metadata (e.g. ``{'bag': ...}``).
    :return: ``out_path``.
    """
    out_path = Path(out_path)
    if out_path.exists() and not overwrite:
        logger.info('map %s exists; pass overwrite to rebuild it', out_path)
        return out_path
    work = work_dir_for(out_path, work_dir)
    work.mkdir(parents=True, exist_ok=True)
    ds = (dataset_path if isinstance(dataset_path, Dataset)
          else load_dataset(dataset_path, dataset_format))
    logger.info('mapping %s -> %s (preset %s, work dir %s)', ds.root, out_path, conf.name, work)
    times = {}
    t = time.perf_counter()
    desc_dir = descriptors.main(conf.descriptors, ds, work / 'descriptors', overwrite)
    times['descriptors'] = time.perf_counter() - t
    t = time.perf_counter()
    init_path = init_points.main(conf.init, ds, desc_dir, work, overwrite)
    times['init'] = time.perf_counter() - t
    t = time.perf_counter()
    field_path = train.main(conf.train, ds, desc_dir, init_path, work / 'train', overwrite)
    times['train'] = time.perf_counter() - t
    t = time.perf_counter()
    lm_path = landmarks.main(conf.landmarks, ds, desc_dir, field_path, work, overwrite)
    times['landmarks'] = time.perf_counter() - t
    t = time.perf_counter()
    det_path = train_detector.main(conf.detector, ds, desc_dir, field_path, lm_path, work,
                                   overwrite)
    times['detector'] = time.perf_counter() - t

    field = load_field(field_path)
    cache = descriptors.DescriptorCache(desc_dir)
    summary = train.summary(work / 'train')
    summary.pop('losses', None)
    meta = {
        'backbone': cache.backbone,
        'conventions': MAP_CONVENTIONS,
        'bounds': _bounds(field.means.numpy()),
        'preset': conf.name,
        'conf': dataclasses.asdict(conf),
        'dataset': {'path': str(Path(ds.root).resolve()), 'format': ds.format,
                    'train_frames': len(ds.split('train'))},
        'cameras': camera_record(f.camera for f in ds.split('train')),
        'detector': {'upsample': conf.detector.upsample,
                     'stride': cache.backbone['stride'] / conf.detector.upsample},
        'training': dict(summary, num_gaussians=field.num,
                         num_landmarks=int(landmarks.load(lm_path).numel()),
                         phase_s=times),
    }
    meta.update(source_meta or {})
    m = mapfile.LiteLocMap(field=field, landmark_ids=landmarks.load(lm_path).long(),
                           detector_state=train_detector.load(det_path), meta=meta)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(out_path.name + '.tmp')
    mapfile.save_map(tmp, m, half_features=conf.half_features)
    shutil.move(str(tmp), str(out_path))
    logger.info('map %s: %d Gaussians, %d landmarks, %.1f MB, phases %s, peak RSS %.0f MiB',
                out_path, field.num, m.landmark_ids.numel(), out_path.stat().st_size / 1e6,
                {k: round(v, 1) for k, v in times.items()}, peak_rss_mb())
    return out_path


def build_parser() -> argparse.ArgumentParser:
    """Argument parser of ``liteloc-map``."""
    p = argparse.ArgumentParser(prog='liteloc-map', description='Build a LiteLoc map file.')
    p.add_argument('--dataset', type=Path, default=None, help='dataset root directory')
    p.add_argument('--format', default='auto', choices=('auto',) + FORMATS)
    p.add_argument('--out', type=Path, required=True, help='map file to write')
    p.add_argument('--conf', default=None, choices=sorted(confs),
                   help='preset (default: indoor for 7scenes, outdoor otherwise)')
    p.add_argument('--backbone', default=None, choices=['xfeat', 'superpoint'])
    p.add_argument('--weights', default=None, help='descriptor weights file')
    p.add_argument('--steps', type=int, default=None, help='field training steps')
    p.add_argument('--device', default=None, choices=['cpu', 'cuda'])
    p.add_argument('--work-dir', type=Path, default=None, help='intermediate results')
    p.add_argument('--overwrite', action='store_true', help='recompute every stage')
    p.add_argument('--log-level', default='INFO')
    rosbag.add_arguments(p)
    return p


def cli(argv: Optional[List[str]] = None) -> int:
    """Entry point of ``liteloc-map``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(),
                        format='%(asctime)s %(levelname)s %(name)s: %(message)s')
    if (args.bag is None) == (args.dataset is None):
        parser.error('give one of --dataset or --bag')
    if args.bag is not None:
        return map_bag(args)
    try:        # a --dataset it cannot read: one line and exit status 2, no traceback
        name = args.conf
        if name is None:
            fmt = args.format if args.format != 'auto' else detect_format(args.dataset)
            name = preset_for_format(fmt)
        conf = with_overrides(get_conf(name), args.backbone, args.weights, args.steps,
                              args.device)
        if conf.train.device == 'cuda' and not torch.cuda.is_available():
            raise SystemExit('liteloc-map: --device cuda but CUDA is not available')
        main(conf, args.dataset, args.out, dataset_format=args.format, work_dir=args.work_dir,
             overwrite=args.overwrite)
    except DatasetError as e:
        parser.exit(2, f'liteloc-map: {e}\n')
    return 0


def map_bag(args: argparse.Namespace) -> int:
    """
    ``liteloc-map --bag``: read the bag's kept frames into the work dir, then map them.

    :param args: parsed ``liteloc-map`` arguments.
    :return: 0, or 2 after logging one line for bad input (no traceback).
    """
    name = args.conf or 'indoor'
    if args.conf is None:
        logger.info('preset indoor (the default for bags; --conf picks another)')
    conf = with_overrides(get_conf(name), args.backbone, args.weights, args.steps, args.device)
    if conf.train.device == 'cuda' and not torch.cuda.is_available():
        raise SystemExit('liteloc-map: --device cuda but CUDA is not available')
    if args.out.exists() and not args.overwrite:
        logger.info('map %s exists; pass --overwrite to rebuild it', args.out)
        return 0
    try:
        ds, bag_meta = rosbag.read_bag(rosbag.conf_from_args(args),
                                       work_dir_for(args.out, args.work_dir) / 'bag')
    except rosbag.BagError as e:
        logger.error('liteloc-map: %s', e)
        return 2
    main(conf, ds, args.out, work_dir=args.work_dir, overwrite=args.overwrite,
         source_meta={'bag': bag_meta})
    return 0


if __name__ == '__main__':
    raise SystemExit(cli())
