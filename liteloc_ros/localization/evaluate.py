# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

r"""
``liteloc-eval``: localize a dataset split against a map and report errors and timings.

Per query: camera-centre error (cm), rotation error (deg) (:func:`geometry.pose_error`), the
localizer's counts and per-stage times, the 6-D error and the reported covariance. Summary:
median errors and recalls at (5 cm, 5 deg), (2 cm, 2 deg) and (10 cm, 10 deg), where a failed
query counts as a failure (infinite errors, never a missing row), median per-stage times, and
whether the covariance can be trusted (``covariance``: coverage of the 95 % ellipsoid and
median NEES over the successful queries, for the 6-D pose and for position and rotation on
their own, :func:`~liteloc_ros.localization.covariance.consistency`). In the JSON output
infinite errors are written as ``null``.

``--tracking`` localizes the split in its order with a
:class:`~liteloc_ros.localization.tracking.Tracker` (one track per sequence, i.e. per
directory of the frame names), as a video: frames are stamped ``n / fps`` with ``n`` the frame
number at the end of the frame name (7-Scenes' ``frame-000120``; else the frame's position in
the split). Records then say whether each frame was tracked (``mode``) and why not
(``fallback_reason``).

Before the first timed query the localizer warms up on the split's camera
(:func:`warm_up_for`, as the node does before it subscribes): the per-query times are those of
a running localizer, never of a first call that loads or compiles (numba kernels not in the
cache, thread pools, first allocations); the summary's ``warm_up_s`` says how long that took
(``--no-warm-up``: none, the first query pays it).

Example::

    liteloc-eval --map maps/redkitchen.liteloc --dataset /data/7scenes/redkitchen \
        --out results.json --plots plots/ [--tracking]
"""

import argparse
from collections import Counter
from dataclasses import asdict
import json
import logging
import math
from pathlib import Path
import platform
import re
import sys
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from tqdm import tqdm

from .config import confs, get_conf, LocalizerConfig, with_overrides
from .covariance import consistency, pose_error_vector
from .localizer import Localizer
from .plots import error_cdf, trajectory_top_view
from .results import TIME_KEYS
from .tracking import Tracker, warm_up as warm_up_tracker
from ..datasets import DatasetError, FORMATS, load_dataset, read_image
from ..geometry import camera_center, pose_error, recall
from ..mapfile import MapFormatError
from ..overrides import parse_overrides

logger = logging.getLogger(__name__)

PathLike = Union[str, Path]


def _finite_or_none(x: float) -> Optional[float]:
    return float(x) if math.isfinite(x) else None


def frame_stamps(frames: Sequence, fps: float = 30.0) -> List[Tuple[str, float]]:
    """
    Sequence name and capture time of frames, for tracking them in order as a video.

    :param frames: :class:`liteloc_ros.datasets.Frame` objects
    :param fps: frame rate of the source video
    :return: per frame ``(sequence, stamp_s)``: the sequence is the directory part of the
        frame name; the stamp is the number at the end of the name over ``fps`` (7-Scenes'
        ``seq-03/frame-000120`` -> 4 s), or the frame's position when a name has none
    """
    if not fps > 0:
        raise ValueError(f'fps must be positive, got {fps}')
    out = []
    for i, fr in enumerate(frames):
        seq, _, base = fr.name.rpartition('/')
        m = re.search(r'(\d+)\D*$', base)
        out.append((seq, (int(m.group(1)) if m else i) / fps))
    return out


def attempt_records(result, T_cw_gt: np.ndarray) -> List[Dict[str, Any]]:
    """
    Return the dense stage's start poses of a result (``result.attempts``) with their errors.

    :param result: a :class:`~liteloc_ros.localization.localizer.LocalizationResult`
    :param T_cw_gt: the query's true world-to-camera pose
    :return: per start: ``source``, ``sparse_inliers``, ``sparse_matches``, ``supported``,
        ``kept``, ``reason``, the start's ``t_err_cm`` / ``r_err_deg`` and, for a sparse
        start, its ``covariance`` and 6-D ``error6`` (:func:`covariance_report` reads them)
    """
    out = []
    for a in result.attempts:
        t_err, r_err = pose_error(a.T_start, T_cw_gt)
        cov = None if a.covariance is None else np.asarray(a.covariance).tolist()
        out.append({'source': a.source, 'sparse_inliers': a.sparse_inliers,
                    'sparse_matches': a.sparse_matches, 'supported': a.supported,
                    'kept': a.kept,
                    'reason': a.reason, 't_err_cm': t_err, 'r_err_deg': r_err,
                    'covariance': cov,
                    'error6': None if cov is None else
                    pose_error_vector(a.T_start, T_cw_gt).tolist()})
    return out


def refusal_report(records: Sequence[Dict[str, Any]], near_cm: float = 10.0
                   ) -> Dict[str, Any]:
    """
    Report what the refused queries' start poses were, and the worst accepted pose.

    A refused query whose first start lay within ``near_cm`` of the truth was refused by the
    acceptance rule, not for want of a pose; this is what tells the two apart.

    :param records: records with ``attempts`` (:func:`attempt_records`); a failed record
        without a ``reason`` (a frame a node dropped) is not a refusal
    :return: ``refused``, ``refused_first_start_within_cm`` (count), the refusal reasons
        (counts by their first words), ``worst_accepted_t_cm`` (None without a success) and,
        per pose source, the accepted count
    """
    refused = [r for r in records if not r['success'] and r.get('reason')]
    near = [r for r in refused if r.get('attempts')
            and r['attempts'][0]['t_err_cm'] <= near_cm]
    reasons = Counter(re.sub(r'\d+(\.\d+)?', 'N', r['reason'].split(' (')[0]) for r in refused)
    ok = [r for r in records if r['success']]
    return {'refused': len(refused), 'near_cm': near_cm,
            'refused_first_start_within_cm': len(near), 'reasons': dict(reasons),
            'worst_accepted_t_cm': float(max(r['t_err_cm'] for r in ok)) if ok else None,
            'accepted_by_source': dict(Counter(r.get('source', '') for r in ok))}


def evaluate_frames(localizer, frames: Sequence, progress: bool = True, tracking: bool = False,
                    fps: float = 30.0) -> List[Dict[str, Any]]:
    """
    Localize frames and measure their errors.

    :param localizer: a :class:`liteloc_ros.localization.localizer.Localizer`
    :param frames: :class:`liteloc_ros.datasets.Frame` objects with ground truth
    :param progress: show a tqdm bar
    :param tracking: localize the frames in the given order with a
        :class:`~liteloc_ros.localization.tracking.Tracker`, a new track per sequence
        (:func:`frame_stamps`); otherwise every frame single-shot
    :param fps: frame rate for the stamps of :func:`frame_stamps` (tracking only)
    :return: one record per frame (errors ``inf`` for failures)
    """
    records = []
    tracker = Tracker(localizer) if tracking else None
    stamps = frame_stamps(frames, fps) if tracking else [('', 0.0)] * len(frames)
    seq_now = None
    for fr, (seq, stamp) in zip(tqdm(frames, desc='liteloc-eval', disable=not progress,
                                     unit='query'), stamps):
        image = read_image(fr.image_path)
        if tracker is None:
            res = localizer.localize(image, fr.camera)
        else:
            if seq != seq_now:
                tracker.reset()
                seq_now = seq
            res = tracker.step(image, fr.camera, stamp)
        error6, cov = None, None
        if res.success:
            t_err, r_err = pose_error(res.T_cw, fr.T_cw)
            error6 = pose_error_vector(res.T_cw, fr.T_cw).tolist()
            cov = None if res.covariance is None else np.asarray(res.covariance).tolist()
        else:
            t_err, r_err = math.inf, math.inf
        records.append({
            'name': fr.name, 'success': bool(res.success), 'reason': res.reason,
            'source': res.source, 't_err_cm': t_err, 'r_err_deg': r_err,
            'sparse_inliers': res.sparse_inliers, 'dense_inliers': res.dense_inliers,
            'dense_matches': res.dense_matches, 'condensed_matches': res.condensed_matches,
            'dense_iterations': res.dense_iterations, 'mode': res.mode,
            'fallback_reason': res.fallback_reason, 'times': dict(res.times),
            'T_cw': None if res.T_cw is None else np.asarray(res.T_cw).tolist(),
            'T_cw_gt': np.asarray(fr.T_cw).tolist(),
            'error6': error6, 'covariance': cov, 'attempts': attempt_records(res, fr.T_cw),
        })
        logger.debug('%s: success=%s %.2f cm %.3f deg %.2f s', fr.name, res.success, t_err,
                     r_err, res.times['total'])
    return records


def summarize(records: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
    """
    Summary of per-query records.

    :param records: records of :func:`evaluate_frames`
    :return: counts, median errors (None when more than half failed), recalls (fractions),
        median and mean per-stage times (s), ``covariance``: :func:`covariance_report`,
        ``mean_dense_iterations`` and ``tracked`` over the records that carry
        ``dense_iterations`` / ``mode`` (None when none does), ``refusals``:
        :func:`refusal_report`
    """
    t = np.array([r['t_err_cm'] for r in records], dtype=np.float64)
    rd = np.array([r['r_err_deg'] for r in records], dtype=np.float64)
    n = len(records)
    out: Dict[str, Any] = {
        'queries': n,
        'successes': int(sum(r['success'] for r in records)),
        'median_t_cm': _finite_or_none(float(np.median(t))) if n else None,
        'median_r_deg': _finite_or_none(float(np.median(rd))) if n else None,
        'recall': recall(t, rd),
    }
    times = {k: [r['times'].get(k, 0.0) for r in records] for k in TIME_KEYS}
    out['median_times_s'] = {k: float(np.median(v)) if v else 0.0 for k, v in times.items()}
    out['mean_times_s'] = {k: float(np.mean(v)) if v else 0.0 for k, v in times.items()}
    out['covariance'] = covariance_report(records)
    out['refusals'] = refusal_report(records)
    # only what was measured: records without the count or the mode (a frame whose status
    # never came back) are left out, and with none left the value is None
    iters = [r['dense_iterations'] for r in records if r.get('dense_iterations') is not None]
    out['mean_dense_iterations'] = float(np.mean(iters)) if iters else None
    modes = [r['mode'] for r in records if r.get('mode') is not None]
    out['tracked'] = int(sum(m == 'tracking' for m in modes)) if modes else None
    return out


def covariance_report(records: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
    """
    Coverage and NEES of the reported covariances over the records that have both.

    :param records: records with ``error6`` ([6] list) and ``covariance`` ([6, 6] list), or
        None in either for a failed query (left out)
    :return: :func:`liteloc_ros.localization.covariance.consistency` of those records
    """
    used = [r for r in records if r.get('error6') is not None
            and r.get('covariance') is not None]
    return consistency([r['error6'] for r in used], [r['covariance'] for r in used])


def format_covariance_report(report: Dict[str, Any]) -> str:
    """One line of :func:`covariance_report`: coverage (%) and median NEES per block."""
    if not report['queries']:
        return 'no successful query with a covariance'
    return f"{report['queries']} queries; " + '; '.join(
        f"{name} {100 * report[name]['coverage_95']:.1f} % inside the 95 % ellipsoid, median "
        f"NEES {report[name]['median_nees']:.2f} (expected {report[name]['expected_median_nees']})"
        for name in ('pose', 'position', 'rotation'))


def _json_record(r: Dict[str, Any]) -> Dict[str, Any]:
    out = dict(r)
    out['t_err_cm'] = _finite_or_none(r['t_err_cm'])
    out['r_err_deg'] = _finite_or_none(r['r_err_deg'])
    return out


def write_plots(records: Sequence[Dict[str, Any]], plot_dir: PathLike, title: str = '') -> None:
    """
    Error CDF and top-view trajectory PNGs of an evaluation.

    :param records: records of :func:`evaluate_frames`
    :param plot_dir: directory for ``error_cdf.png`` and ``trajectory.png``
    :param title: figure titles
    """
    plot_dir = Path(plot_dir)
    error_cdf([r['t_err_cm'] for r in records], [r['r_err_deg'] for r in records],
              plot_dir / 'error_cdf.png', title)
    gt = np.array([camera_center(np.asarray(r['T_cw_gt'])) for r in records]).reshape(-1, 3)
    est = np.array([camera_center(np.asarray(r['T_cw'])) if r['T_cw'] is not None
                    else np.full(3, np.nan) for r in records]).reshape(-1, 3)
    trajectory_top_view(gt, est, plot_dir / 'trajectory.png', [r['success'] for r in records],
                        title, errors_cm=[r['t_err_cm'] for r in records])


def main(map_path: PathLike, dataset: PathLike, out: Optional[PathLike] = None,
         dataset_format: str = 'auto', split: str = 'test', dense_iters: Optional[int] = None,
         condense: bool = True, plots: Optional[PathLike] = None, limit: Optional[int] = None,
         config: Optional[LocalizerConfig] = None, progress: bool = True,
         tracking: bool = False, fps: float = 30.0, warm_up: bool = True) -> Dict[str, Any]:
    """
    Evaluate a map on a dataset split.

    :param map_path: LiteLoc map file
    :param dataset: dataset directory (any format :func:`liteloc_ros.datasets.load_dataset`
        reads)
    :param out: JSON file for the configuration, summary and per-query records (optional)
    :param dataset_format: dataset format or 'auto'
    :param split: split to localize ('test' or 'train')
    :param dense_iters: override of ``config.dense.iters``
    :param condense: ``config.dense.condense.enabled`` (False: the ablation)
    :param plots: directory for the PNG plots (optional)
    :param limit: localize only the first ``limit`` queries
    :param config: base localizer configuration (defaults when None)
    :param progress: show a progress bar
    :param tracking: localize the split in order with a tracker (:func:`evaluate_frames`)
    :param fps: frame rate of the source video, for the tracker's stamps
    :param warm_up: warm the localizer up before the first timed query (:func:`warm_up_for`)
    :return: the summary dictionary
    """
    cfg = config if config is not None else LocalizerConfig()
    overrides: Dict[str, Any] = {'dense.condense.enabled': bool(condense)}
    if dense_iters is not None:
        overrides['dense.iters'] = int(dense_iters)
    cfg = with_overrides(cfg, overrides)
    if limit is not None and limit < 1:
        raise ValueError(f'limit must be positive, got {limit}')
    ds = load_dataset(dataset, format=dataset_format)
    frames = ds.split(split)
    if not frames:
        raise ValueError(f'dataset {dataset} has no {split!r} frames')
    if limit is not None:
        frames = frames[:limit]
    logger.info('evaluating %s on %d %s frames of %s (%s)', map_path, len(frames), split,
                dataset, cfg)
    localizer = Localizer(map_path, cfg)
    warm_s = warm_up_for(localizer, frames[0].camera, tracking) if warm_up else None
    records = evaluate_frames(localizer, frames, progress=progress, tracking=tracking, fps=fps)
    summary = summarize(records)
    summary.update({'map': str(map_path), 'dataset': str(dataset), 'split': split,
                    'format': ds.format, 'tracking': bool(tracking), 'warm_up_s': warm_s})
    logger.info('median %.2f cm / %.3f deg, recall %s', summary['median_t_cm'] or math.inf,
                summary['median_r_deg'] or math.inf, summary['recall'])
    logger.info('covariance: %s', format_covariance_report(summary['covariance']))
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        doc = {'summary': summary, 'config': asdict(cfg),
               'machine': {'platform': platform.platform(), 'python': sys.version.split()[0],
                           'torch_threads': torch.get_num_threads()},
               'queries': [_json_record(r) for r in records]}
        out.write_text(json.dumps(doc, indent=1))
    if plots is not None:
        write_plots(records, plots, title=f'map {Path(str(map_path)).name}, {split} split of '
                    f'{Path(str(dataset)).name}')
    return summary


def warm_up_for(localizer: Localizer, camera: Any, tracking: bool = False) -> float:
    """
    Warm a localizer up for a camera before timed queries: every stage runs once.

    :param localizer: the localizer
    :param camera: camera of the queries to come (their image size)
    :param tracking: also the tracked path (:func:`.tracking.warm_up`, the node's warm-up)
    :return: seconds it took
    """
    t = localizer.warm_up(camera)
    if tracking:
        t += warm_up_tracker(Tracker(localizer), camera)
    logger.info('warm-up (%dx%d) in %.2f s', camera.width, camera.height, t)
    return t


class _DefaultsHelpFormatter(argparse.HelpFormatter):
    """Append ``(default: ...)`` to an option's help once: not when it says its default."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ''
        if ('(default' in text or action.default in (None, False, argparse.SUPPRESS)
                or not action.option_strings):
            return text
        return text + ' (default: %(default)s)'


def build_parser() -> argparse.ArgumentParser:
    """Argument parser of ``liteloc-eval``."""
    p = argparse.ArgumentParser(prog='liteloc-eval', description=__doc__.split('\n\n')[0],
                                formatter_class=_DefaultsHelpFormatter)
    p.add_argument('--map', required=True, type=Path, help='LiteLoc map file')
    p.add_argument('--dataset', required=True, type=Path, help='dataset directory')
    p.add_argument('--format', default='auto', choices=('auto',) + FORMATS,
                   help='dataset format')
    p.add_argument('--split', default='test', choices=['test', 'train'], help='split to use')
    p.add_argument('--out', type=Path, default=None,
                   help='results JSON file (default: none written)')
    p.add_argument('--dense-iters', type=int, default=None,
                   help='dense iterations, dense.iters (default: the localizer default)')
    p.add_argument('--no-condense', action='store_true',
                   help='disable match condensing (dense.condense.enabled)')
    p.add_argument('--tracking', action='store_true',
                   help='localize the split in order with the frame-to-frame tracker')
    p.add_argument('--fps', type=float, default=30.0,
                   help='frame rate of the source video (tracking: frame stamps)')
    p.add_argument('--plots', type=Path, default=None,
                   help='directory for PNG plots (default: no plots)')
    p.add_argument('--limit', type=int, default=None,
                   help='localize the first N queries (default: all)')
    p.add_argument('--device', default='cpu', help="torch device ('cpu' or 'cuda')")
    p.add_argument('--threads', type=int, default=None,
                   help="torch CPU threads (default: torch's own)")
    p.add_argument('--conf', default='default', choices=sorted(confs),
                   help="localizer preset ('fine': one more, finer dense iteration)")
    p.add_argument('--set', nargs='+', default=[], metavar='PATH=VALUE',
                   help='override any field of the preset, e.g. dense.require=false '
                   '(values are JSON)')
    p.add_argument('--no-warm-up', action='store_true',
                   help='no warm-up before the first timed query (it then pays for it)')
    p.add_argument('--verbose', '-v', action='store_true', help='debug logging')
    return p


def cli(argv: Optional[Sequence[str]] = None) -> int:
    """
    Entry point of ``liteloc-eval``; prints the summary as JSON.

    :param argv: arguments (``sys.argv[1:]`` when None)
    :return: process exit code
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        config = with_overrides(get_conf(args.conf),
                                {'device': args.device, **parse_overrides(args.set)})
    except ValueError as e:
        parser.error(f'--set: {e}')
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format='%(asctime)s %(levelname)s %(name)s: %(message)s')
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    try:
        summary = main(args.map, args.dataset, out=args.out, dataset_format=args.format,
                       split=args.split, dense_iters=args.dense_iters,
                       condense=not args.no_condense, plots=args.plots, limit=args.limit,
                       config=config, tracking=args.tracking, fps=args.fps,
                       warm_up=not args.no_warm_up)
    except (DatasetError, MapFormatError, FileNotFoundError) as e:
        # one line, as liteloc-map and the node say it: a bad input is not a crash
        print(f'liteloc-eval: error: {e}', file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(cli())
