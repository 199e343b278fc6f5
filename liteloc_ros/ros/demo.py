# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
``liteloc-demo``: the whole system end to end, on a synthetic scene, in a few minutes.

1. generate a synthetic 7-Scenes-layout scene with exact ground truth
   (:func:`liteloc_ros.datasets.synthetic.generate_scene`);
2. build a map of its training views (``liteloc-map``'s pipeline, a fast preset);
3. write its test views as a rosbag2 bag (``liteloc-bag from-dataset``);
4. replay the bag through the ``localizer`` node, started as its own process
   (``liteloc-bag replay-eval``), and print accuracy and latency.

Every step is skipped when its output exists in the work directory (``--force`` redoes all).
"""

import argparse
from dataclasses import asdict, dataclass, replace
import json
import logging
from pathlib import Path
import shutil
import time
from typing import Any, Dict, Optional, Sequence

from .bag import from_dataset, replay_eval
from .node_eval import format_summary
from ..datasets.synthetic import generate_scene
from ..mapping import pipeline

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoConf:
    """
    Size of the demo.

    :param n_train: synthetic training views (mapped).
    :param n_test: synthetic test views (replayed).
    :param width: image width.
    :param height: image height.
    :param seed: scene seed.
    :param map_preset: preset of the mapping pipeline.
    :param rate: frame rate of the bag, Hz.
    :param map_steps: field training steps (``None``: the preset's).
    :param long_side: descriptor input long side (``None``: the preset's).
    :param lr_features: feature learning rate (``None``: the preset's); a short schedule
        needs a larger one for the features to move as far.
    :param detector_steps: detector training steps (``None``: the preset's).
    :param test_span: fraction of the loop the test views cover (less than 1: a video the
        node tracks, ``generate_scene``'s ``test_span``).
    """

    n_train: int = 48
    n_test: int = 12
    width: int = 640
    height: int = 480
    seed: int = 0
    map_preset: str = 'fast'
    rate: float = 1.0
    map_steps: Optional[int] = None
    long_side: Optional[int] = None
    lr_features: Optional[float] = None
    detector_steps: Optional[int] = None
    test_span: float = 1.0


#: Named demo sizes: ``demo`` is the README's, ``tiny`` is for tests.
CONFS = {
    # a 6 s video over a quarter of the loop, at a rate the node tracks on two cores
    'demo': DemoConf(n_train=24, n_test=30, map_steps=500, rate=5.0, lr_features=3e-3,
                     detector_steps=50, test_span=0.25),
    'tiny': DemoConf(n_train=24, n_test=6, width=320, height=240, map_preset='fast',
                     rate=0.5, map_steps=120),
}


def map_conf(conf: DemoConf) -> pipeline.MapConf:
    """
    Build the mapping settings of a demo size: its preset with the demo's overrides.

    :param conf: demo size.
    :return: a :class:`liteloc_ros.mapping.pipeline.MapConf`.
    """
    mc = pipeline.with_overrides(pipeline.get_conf(conf.map_preset), steps=conf.map_steps)
    if conf.long_side is not None:
        mc = replace(mc, descriptors=replace(mc.descriptors, long_side=conf.long_side))
    if conf.lr_features is not None:
        mc = replace(mc, train=replace(mc.train, lr_features=conf.lr_features))
    if conf.detector_steps is not None:
        mc = replace(mc, detector=replace(mc.detector, steps=conf.detector_steps))
    return mc


@dataclass
class DemoPaths:
    """Where the demo's artefacts live inside its work directory."""

    scene: Path
    map_file: Path
    bag: Path
    results: Path
    plots: Path

    @classmethod
    def of(cls, work_dir: Path) -> 'DemoPaths':
        """Paths of the artefacts under ``work_dir``."""
        w = Path(work_dir)
        return cls(w / 'scene', w / 'map.liteloc', w / 'bag', w / 'results.json', w / 'plots')


def prepare_map(work_dir: Path, conf: DemoConf = CONFS['demo'], force: bool = False) -> DemoPaths:
    """
    Generate the synthetic scene and build its map (steps 1 and 2), unless they exist.

    :param work_dir: work directory (created).
    :param conf: demo size.
    :param force: redo both steps.
    :return: the demo's paths.
    """
    paths = DemoPaths.of(work_dir)
    Path(work_dir).mkdir(parents=True, exist_ok=True)
    if force or not (paths.scene / 'TestSplit.txt').is_file():
        t0 = time.monotonic()
        generate_scene(paths.scene, seed=conf.seed, n_train=conf.n_train, n_test=conf.n_test,
                       width=conf.width, height=conf.height, test_span=conf.test_span)
        logger.info('scene: %d train / %d test views of %dx%d in %.1f s', conf.n_train,
                    conf.n_test, conf.width, conf.height, time.monotonic() - t0)
    if force or not paths.map_file.is_file():
        t0 = time.monotonic()
        pipeline.main(map_conf(conf), paths.scene, paths.map_file, overwrite=force)
        logger.info("map: preset '%s' in %.1f s -> %s", conf.map_preset,
                    time.monotonic() - t0, paths.map_file)
    return paths


def run(work_dir: Path, conf: DemoConf = CONFS['demo'], force: bool = False,
        node_params: Sequence[str] = (), storage: str = 'mcap') -> Dict[str, Any]:
    """
    Run the four demo steps.

    :param work_dir: work directory; outputs that exist are reused unless ``force``.
    :param conf: demo size.
    :param force: redo every step.
    :param node_params: extra ``name:=value`` parameters for the node.
    :param storage: bag storage.
    :return: the replay-eval summary.
    """
    paths = prepare_map(work_dir, conf, force)
    if force and paths.bag.exists():
        shutil.rmtree(paths.bag)
    if not paths.bag.exists():
        from_dataset(paths.scene, paths.bag, storage=storage, split='test', rate=conf.rate)
    summary = replay_eval(paths.bag, paths.map_file, out=paths.results, plots=paths.plots,
                          node_params=node_params)
    summary['demo'] = asdict(conf)
    paths.results.write_text(json.dumps(summary, indent=2, default=float))
    return summary


def build_parser() -> argparse.ArgumentParser:
    """Build the ``liteloc-demo`` argument parser."""
    parser = argparse.ArgumentParser(prog='liteloc-demo', description=__doc__.split('\n\n')[0])
    parser.add_argument('--work-dir', type=Path, default=Path('liteloc_demo'),
                        help='where the scene, map, bag and results go (default ./liteloc_demo)')
    parser.add_argument('--size', choices=sorted(CONFS), default='demo', help='demo size')
    parser.add_argument('--force', action='store_true', help='redo every step')
    parser.add_argument('-p', '--param', action='append', default=[], metavar='NAME:=VALUE',
                        help='extra node parameter (repeatable)')
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """
    Run ``liteloc-demo``.

    :param argv: arguments after the program name (default ``sys.argv[1:]``).
    :return: exit status (0 when every frame was replayed and the node stopped cleanly).
    """
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format='[%(levelname)s] %(name)s: %(message)s')
    t0 = time.monotonic()
    try:
        summary = run(args.work_dir, CONFS[args.size], args.force, args.param)
    except (OSError, ValueError, RuntimeError) as e:
        logger.error('%s', e)
        return 1
    paths = DemoPaths.of(args.work_dir)
    print(format_summary(summary))
    print(f'results: {paths.results}; plots: {paths.plots}; '
          f'total {time.monotonic() - t0:.0f} s')
    return 0 if summary['node_exit_status'] == 0 and summary['frames_sent'] else 1


if __name__ == '__main__':
    raise SystemExit(main())
