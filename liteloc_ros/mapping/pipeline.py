# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
``liteloc-map``: build a LiteLoc map file from a posed dataset, photos or a video.

Chains the stages of :mod:`liteloc_ros.mapping` (descriptors -> initial points -> field
training -> landmarks -> detector) in a work directory (default ``<out>.work/``; every stage
reuses its output there unless ``overwrite``) and writes the map with
:func:`liteloc_ros.mapfile.save_map`. Presets (:data:`confs`):

- ``'indoor'``: 7-Scenes-like RGB-D scenes (depth initialisation, 8,000 steps: more accurate
  maps than 4,000).
- ``'outdoor'``: Strecha / Cambridge (triangulated or SfM initialisation, gradient threshold
  twice the indoor one as STDLoc outdoors, 3,000 steps).
- ``'fast'``: 2,000 steps and small caps, for tests and smoke runs.

Without ``--conf`` the preset follows the dataset format (:func:`preset_for_format`); it is
``indoor`` for a video and ``outdoor`` for a photo folder. The measurements behind the presets
are in ``docs/decisions/mapping-and-rendering.md``.

With ``--bag`` the frames come from a robot's rosbag2 recording instead
(:mod:`liteloc_ros.datasets.rosbag`; preset ``indoor`` unless ``--conf``). Photos
(``--images DIR``) or a video (``--video FILE``, frames at ``--fps``) without poses go
through :mod:`.sfm` first (pycolmap SfM, optionally aligned to ``--positions``); the resulting
COLMAP model in ``<work>/sfm`` is then mapped like any dataset, and the map's metadata records
its frame (``frame``) and the SfM run (``sfm``). ``--transform "s x y z qx qy qz qw" --map IN``
rewrites an existing map in a new frame (:mod:`.transform`). Bad input ends with one line
naming the file, topic or frame and exit status 2. Every map gets a report beside it
(:mod:`.report`: a top view of the Gaussians, landmarks and mapping cameras with the places
they leave uncovered, and a JSON + markdown summary); ``--report MAP`` draws it for a map that
exists.

Examples::

    liteloc-map --dataset /data/7scenes/redkitchen --out /maps/redkitchen.liteloc
    liteloc-map --bag /bags/floor2 --image-topic /camera/image_raw --out /maps/floor2.liteloc
    liteloc-map --images photos/ --positions gps.txt --out /maps/yard.liteloc
    liteloc-map --video walk.mp4 --fps 2 --out /maps/office.liteloc
    liteloc-map --transform "1 2.0 -1.5 0 0 0 0.7071068 0.7071068" --map a.liteloc --out b.liteloc
    liteloc-map --report /maps/redkitchen.liteloc
"""

import argparse
import dataclasses
import logging
from pathlib import Path
import resource
import shutil
import sys
import time
from typing import Any, Dict, List, Mapping, Optional, Union

import torch

from . import (descriptors, global_descriptors, init_points, landmarks, report, sfm, train,
               train_detector, transform, view_points)
from .descriptors import DescriptorConf
from .global_descriptors import GlobalDescriptorConf
from .init_points import InitConf
from .landmarks import LandmarkConf
from .train import TrainConf
from .train_detector import DetectorConf
from .view_points import ViewPointsConf
from .. import mapfile, overrides
from ..camera import camera_record
from ..datasets import Dataset, DatasetError, detect_format, FORMATS, load_dataset
from ..datasets import rosbag
from ..gaussians.gaussian_field import GaussianField, load_field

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
    :param global_descriptors: stage 6 (the mapping views' retrieval vectors).
    :param view_points: stage 7 (keyframes' keypoints and world points, per-view matching).
    :param half_features: store the features as float16 in the map file.
    """

    name: str = 'indoor'
    descriptors: DescriptorConf = dataclasses.field(default_factory=DescriptorConf)
    init: InitConf = dataclasses.field(default_factory=InitConf)
    train: TrainConf = dataclasses.field(default_factory=TrainConf)
    landmarks: LandmarkConf = dataclasses.field(default_factory=LandmarkConf)
    detector: DetectorConf = dataclasses.field(default_factory=DetectorConf)
    global_descriptors: GlobalDescriptorConf = dataclasses.field(
        default_factory=GlobalDescriptorConf)
    view_points: ViewPointsConf = dataclasses.field(default_factory=ViewPointsConf)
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
                   device: Optional[str] = None,
                   fields: Optional[Mapping[str, Any]] = None) -> MapConf:
    """
    Apply command-line overrides to a copy of ``conf`` (None keeps a value).

    :param conf: base settings.
    :param backbone: descriptor backbone.
    :param weights: descriptor weights file.
    :param steps: field training steps.
    :param device: torch device of every stage.
    :param fields: dotted path -> value (``--set``, e.g. ``{'train.depth_weight': 0.1}``),
        applied last (:func:`liteloc_ros.overrides.with_overrides`).
    :return: the new settings.
    :raises ValueError: for an unknown path or a value a stage's settings reject.
    """
    d = conf.descriptors
    d = dataclasses.replace(d, backbone=backbone or d.backbone,
                            weights=str(weights) if weights is not None else d.weights)
    t = conf.train if steps is None else dataclasses.replace(conf.train, steps=int(steps))
    lm, det = conf.landmarks, conf.detector
    if device is not None:
        d, t = dataclasses.replace(d, device=device), dataclasses.replace(t, device=device)
        lm, det = dataclasses.replace(lm, device=device), dataclasses.replace(det, device=device)
    conf = dataclasses.replace(conf, descriptors=d, train=t, landmarks=lm, detector=det)
    return overrides.with_overrides(conf, fields) if fields else conf


def peak_rss_mb() -> float:
    """Peak resident set size of this process (MiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def work_dir_for(out_path: PathLike, work_dir: Optional[PathLike] = None) -> Path:
    """Work directory of a map: ``work_dir`` if given, else ``<out_path>.work``."""
    out_path = Path(out_path)
    return Path(work_dir) if work_dir is not None else out_path.with_name(out_path.name + '.work')


def main(conf: MapConf, dataset_path: Union[PathLike, Dataset], out_path: PathLike,
         dataset_format: str = 'auto', work_dir: Optional[PathLike] = None,
         overwrite: bool = False, extra_meta: Optional[Dict[str, Any]] = None) -> Path:
    """
    Build a map file.

    :param conf: settings (e.g. ``get_conf('indoor')``).
    :param dataset_path: dataset root, or a dataset already read (e.g. from a bag).
    :param out_path: map file to write.
    :param dataset_format: dataset format or ``'auto'``.
    :param work_dir: intermediate results (default ``<out_path>.work``).
    :param overwrite: recompute every stage and replace an existing map file.
    :param extra_meta: keys added to the map's metadata (e.g. ``{'bag': ...}`` or
        :func:`.sfm.map_meta`'s).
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
    t = time.perf_counter()
    gd_path = global_descriptors.main(conf.global_descriptors, ds, desc_dir, work, overwrite)
    times['global_descriptors'] = time.perf_counter() - t
    t = time.perf_counter()
    vp_path = view_points.main(conf.view_points, ds, desc_dir, field_path, work, overwrite)
    times['view_points'] = time.perf_counter() - t

    field = load_field(field_path)
    meta = dict(map_meta(conf, ds, desc_dir, work / 'train', field, lm_path, times),
                **(extra_meta or {}))
    train_frames = ds.split('train')
    views = mapfile.views_of([f.T_cw for f in train_frames], [f.camera.K for f in train_frames],
                             [f.camera.size for f in train_frames])
    m = mapfile.LiteLocMap(field=field, landmark_ids=landmarks.load(lm_path).long(),
                           detector_state=train_detector.load(det_path), meta=meta, views=views,
                           retrieval=global_descriptors.load(gd_path),
                           points=view_points.load(vp_path) if vp_path else {})
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(out_path.name + '.tmp')
    mapfile.save_map(tmp, m, half_features=conf.half_features)
    shutil.move(str(tmp), str(out_path))
    logger.info('map %s: %d Gaussians, %d landmarks, %.1f MB, phases %s, peak RSS %.0f MiB',
                out_path, field.num, m.landmark_ids.numel(), out_path.stat().st_size / 1e6,
                {k: round(v, 1) for k, v in times.items()}, peak_rss_mb())
    report.main(report.ReportConf(), out_path)
    return out_path


def map_meta(conf: MapConf, ds: Dataset, desc_dir: Path, train_dir: Path,
             field: GaussianField, lm_path: Path, times: Dict[str, float]) -> Dict[str, Any]:
    """
    Return the map file's metadata: backbone, conventions, bounds, preset, dataset, records.

    :param desc_dir: the descriptor cache; ``train_dir``: the training stage's directory
    :param field: the trained field; ``lm_path``: the landmarks
    :param times: seconds per mapping phase
    """
    cache = descriptors.DescriptorCache(desc_dir)
    summary = train.summary(train_dir)
    summary.pop('losses', None)
    return {
        'backbone': cache.backbone,
        'conventions': MAP_CONVENTIONS,
        'bounds': mapfile.bounds_record(field.means.numpy()),
        'preset': conf.name,
        'conf': dataclasses.asdict(conf),
        'dataset': {'path': str(Path(ds.root).resolve()), 'format': ds.format,
                    'train_frames': len(ds.split('train'))},
        'cameras': camera_record(f.camera for f in ds.split('train')),
        'detector': {'upsample': conf.detector.upsample,
                     'stride': cache.backbone['stride'] / conf.detector.upsample},
        'field': {'train_scale': int(summary.get('train_scale', 1))},
        'training': dict(summary, num_gaussians=field.num,
                         num_landmarks=int(landmarks.load(lm_path).numel()),
                         phase_s=times),
    }


def build_parser() -> argparse.ArgumentParser:
    """Argument parser of ``liteloc-map``."""
    p = argparse.ArgumentParser(prog='liteloc-map', description='Build a LiteLoc map file.')
    source = p.add_mutually_exclusive_group()
    source.add_argument('--dataset', type=Path, help='dataset root directory')
    source.add_argument('--images', type=Path, help='folder of photos without poses (SfM)')
    source.add_argument('--video', type=Path, help='video without poses (SfM of its frames)')
    source.add_argument('--transform', metavar='"S X Y Z QX QY QZ QW"',
                        help='rewrite the map --map in a new frame by this similarity')
    source.add_argument('--report', type=Path, metavar='MAP',
                        help='draw the report of an existing map (into --out, a folder; '
                        'default beside the map)')
    p.add_argument('--format', default='auto', choices=('auto',) + FORMATS)
    p.add_argument('--out', type=Path, default=None,
                   help='map file to write (with --report: the folder of the report)')
    p.add_argument('--conf', default=None, choices=sorted(confs),
                   help='preset (default: indoor for 7scenes and video, outdoor otherwise)')
    p.add_argument('--backbone', default=None, choices=['xfeat', 'superpoint'])
    p.add_argument('--weights', default=None, help='descriptor weights file')
    p.add_argument('--steps', type=int, default=None, help='field training steps')
    p.add_argument('--set', nargs='+', default=[], metavar='PATH=VALUE',
                   help='override any preset field, e.g. train.depth_weight=0.1 '
                   '(values are JSON)')
    p.add_argument('--device', default=None, choices=['cpu', 'cuda'])
    p.add_argument('--work-dir', type=Path, default=None, help='intermediate results')
    p.add_argument('--overwrite', action='store_true', help='recompute every stage')
    p.add_argument('--log-level', default='INFO')
    rosbag.add_arguments(p)
    g = p.add_argument_group('photos and video (SfM)')
    g.add_argument('--fps', type=float, default=2.0, help='video frames kept per second')
    g.add_argument('--positions', type=Path, default=None,
                   help='NAME X Y Z per line: align the SfM model to these (metric) positions')
    g.add_argument('--positions-error', type=float, default=0.5,
                   help='RANSAC inlier error of that alignment (metres)')
    g.add_argument('--up', default=None, choices=sfm.UP,
                   help='auto: mean camera up becomes +z (default without --positions)')
    g.add_argument('--export-sfm', type=Path, default=None,
                   help='also write the SfM model as COLMAP text to this folder')
    g.add_argument('--matching', default='auto', choices=sfm.MATCHING,
                   help=f'auto: exhaustive up to {sfm.SfMConf.exhaustive_max_images} images, '
                        'else sequential')
    p.add_argument('--map', type=Path, default=None, help='with --transform: the map to rewrite')
    return p


def _check_options(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse options that the chosen input does not take (argparse's exit status 2)."""
    unposed = args.images is not None or args.video is not None
    sfm_only = {'--positions': args.positions is not None, '--up': args.up is not None,
                '--export-sfm': args.export_sfm is not None,
                '--matching': args.matching != 'auto'}
    if sum(x is not None for x in (args.dataset, args.bag, args.images, args.video,
                                   args.transform, args.report)) != 1:
        p.error('give one of --dataset, --bag, --images, --video, --transform or --report')
    if args.out is None and args.report is None:
        p.error('the following arguments are required: --out')
    if not unposed and any(sfm_only.values()):
        p.error(f'{", ".join(k for k, v in sfm_only.items() if v)} only go with --images or '
                '--video')
    if (args.transform is None) != (args.map is None):
        p.error('--transform and --map go together')
    if args.fps != 2.0 and args.video is None:
        p.error('--fps only goes with --video')


def _map_unposed(conf: MapConf, args: argparse.Namespace) -> Path:
    """Run SfM on ``--images`` / ``--video`` into ``<work>/sfm``, then :func:`main` on it."""
    if args.out.exists() and not args.overwrite:
        logger.info('map %s exists; pass overwrite to rebuild it', args.out)
        return args.out
    work = work_dir_for(args.out, args.work_dir)
    sfm_dir = work / 'sfm'
    if args.video is not None:
        frames = sfm_dir / 'images'
        if frames.is_symlink():  # left by an --images run: never write into the user's folder
            frames.unlink()
        image_dir = sfm.video_frames(args.video, frames, args.fps, args.overwrite)
        source = {'video': str(args.video.resolve()), 'fps': args.fps}
    else:
        image_dir = args.images
        source = {'images': str(args.images.resolve())}
    before = sfm.summary(sfm_dir) if (sfm_dir / sfm.SUMMARY).is_file() else None
    sfm.main(sfm.SfMConf(matching=args.matching), image_dir, sfm_dir,
             ordered=args.video is not None, positions=args.positions,
             positions_error=args.positions_error, up=args.up, export_dir=args.export_sfm,
             overwrite=args.overwrite)
    after = sfm.summary(sfm_dir)
    keys = ('new_from_sfm', 'sfm_s', 'num_registered', 'images')
    changed = before is not None and any(before.get(k) != after[k] for k in keys)
    if changed and not args.overwrite:
        logger.info('sfm: the model differs from the one in %s: recomputing every stage', work)
    return main(conf, sfm_dir, args.out, dataset_format='colmap', work_dir=work,
                overwrite=args.overwrite or changed,
                extra_meta=sfm.map_meta(after, source))


def cli(argv: Optional[List[str]] = None) -> int:
    """Entry point of ``liteloc-map``; bad input gives one line and exit status 2."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _check_options(parser, args)
    logging.basicConfig(level=args.log_level.upper(),
                        format='%(asctime)s %(levelname)s %(name)s: %(message)s')
    try:
        if args.transform is not None:
            transform.main(args.transform, args.map, args.out, overwrite=args.overwrite)
            report.main(report.ReportConf(), args.out)
            return 0
        if args.report is not None:
            report.main(report.ReportConf(), args.report, args.out)
            return 0
        name = args.conf
        if name is None:
            if args.dataset is not None:
                fmt = args.format if args.format != 'auto' else detect_format(args.dataset)
                name = preset_for_format(fmt)
            else:
                name = 'outdoor' if args.images is not None else 'indoor'
            logger.info('preset %s (the default for %s)', name,
                        'a video' if args.video is not None else
                        'a bag' if args.bag is not None else
                        'a photo folder' if args.images is not None else f'format {fmt}')
        try:
            conf = with_overrides(get_conf(name), args.backbone, args.weights, args.steps,
                                  args.device, overrides.parse_overrides(args.set))
        except ValueError as e:
            print(f'liteloc-map: error: --set: {e}', file=sys.stderr)
            return 2
        if conf.train.device == 'cuda' and not torch.cuda.is_available():
            raise SystemExit('liteloc-map: --device cuda but CUDA is not available')
        if args.bag is not None:
            return map_bag(conf, args)
        if args.dataset is None:
            _map_unposed(conf, args)
            return 0
        main(conf, args.dataset, args.out, dataset_format=args.format, work_dir=args.work_dir,
             overwrite=args.overwrite)
    except (DatasetError, rosbag.BagError, mapfile.MapFormatError, transform.TransformError,
            FileNotFoundError, FileExistsError) as e:
        print(f'liteloc-map: error: {e}', file=sys.stderr)
        return 2
    return 0


def map_bag(conf: MapConf, args: argparse.Namespace) -> int:
    """
    ``liteloc-map --bag``: read the bag's kept frames into the work dir, then map them.

    :param conf: mapping settings.
    :param args: parsed ``liteloc-map`` arguments.
    :return: 0.
    :raises rosbag.BagError: bad input, named in one line.
    """
    if args.out.exists() and not args.overwrite:
        logger.info('map %s exists; pass --overwrite to rebuild it', args.out)
        return 0
    ds, bag_meta = rosbag.read_bag(rosbag.conf_from_args(args),
                                   work_dir_for(args.out, args.work_dir) / 'bag')
    main(conf, ds, args.out, work_dir=args.work_dir, overwrite=args.overwrite,
         extra_meta={'bag': bag_meta})
    return 0


if __name__ == '__main__':
    raise SystemExit(cli())
