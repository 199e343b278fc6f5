# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of liteloc-eval: CLI wiring, summary statistics, JSON output and plots."""

import json
import math
from types import SimpleNamespace

from liteloc_ros.datasets import load_dataset
from liteloc_ros.datasets.synthetic import generate_scene
from liteloc_ros.geometry import make_pose
from liteloc_ros.localization import evaluate, plots
from liteloc_ros.localization.results import (DenseAttempt, LocalizationResult,
                                              TIME_KEYS)
import numpy as np
import pytest


def _record(t, r, ok=True):
    return {'name': 'x', 'success': ok, 'reason': '', 'source': 'dense', 't_err_cm': t,
            'r_err_deg': r, 'sparse_inliers': 0, 'dense_inliers': 0, 'dense_matches': 0,
            'condensed_matches': 0, 'times': {k: 0.1 for k in TIME_KEYS},
            'T_cw': np.eye(4).tolist() if ok else None, 'T_cw_gt': np.eye(4).tolist()}


def test_every_cli_flag_reaches_main(monkeypatch, tmp_path):
    seen = {}

    def fake_main(map_path, dataset, **kw):
        seen.update(kw, map_path=map_path, dataset=dataset)
        return {'ok': True}

    monkeypatch.setattr(evaluate, 'main', fake_main)
    rc = evaluate.cli(['--map', 'm.liteloc', '--dataset', 'd', '--format', 'colmap',
                       '--split', 'train', '--out', str(tmp_path / 'r.json'),
                       '--dense-iters', '2', '--no-condense', '--plots', str(tmp_path / 'p'),
                       '--limit', '3', '--device', 'cpu', '--threads', '1', '--tracking',
                       '--fps', '15', '--conf', 'fine', '--no-warm-up'])
    assert rc == 0 and seen['warm_up'] is False
    assert str(seen['map_path']) == 'm.liteloc' and str(seen['dataset']) == 'd'
    assert seen['dataset_format'] == 'colmap' and seen['split'] == 'train'
    assert seen['out'] == tmp_path / 'r.json' and seen['plots'] == tmp_path / 'p'
    assert seen['dense_iters'] == 2 and seen['condense'] is False and seen['limit'] == 3
    assert seen['config'].device == 'cpu' and seen['config'].dense.final_downsample == 2
    assert seen['tracking'] is True and seen['fps'] == 15.0
    evaluate.cli(['--map', 'm', '--dataset', 'd'])
    assert seen['condense'] is True and seen['dense_iters'] is None and seen['limit'] is None
    assert seen['tracking'] is False and seen['fps'] == 30.0 and seen['warm_up'] is True
    assert seen['dataset_format'] == 'auto' and seen['split'] == 'test' and seen['out'] is None
    assert seen['config'] == evaluate.LocalizerConfig()
    evaluate.cli(['--map', 'm', '--dataset', 'd', '--set', 'dense.require=false',
                  'sparse.hypotheses=2'])
    assert seen['config'].dense.require is False and seen['config'].sparse.hypotheses == 2
    with pytest.raises(SystemExit):
        evaluate.cli(['--map', 'm', '--dataset', 'd', '--set', 'dense.nope=1'])


def test_refusal_report_tells_a_refused_good_start_from_a_missing_pose():
    gt = np.eye(4)
    near = SimpleNamespace(attempts=[DenseAttempt(make_pose(np.eye(3), [0.03, 0, 0]), 'sparse',
                                                  40, 400, True, False, 'dense PnP: 12 inliers')])
    far = SimpleNamespace(attempts=[DenseAttempt(make_pose(np.eye(3), [0.5, 0, 0]), 'sparse',
                                                 35, 400, False, False, 'dense PnP: 3 inliers')])
    a = evaluate.attempt_records(near, gt)
    assert a[0]['t_err_cm'] == pytest.approx(3.0) and a[0]['kept'] is False
    assert a[0]['sparse_inliers'] == 40 and a[0]['reason'] == 'dense PnP: 12 inliers'
    recs = [dict(_record(math.inf, math.inf, ok=False), reason='dense stage did not confirm '
                 'the sparse pose (x)', attempts=a),
            dict(_record(math.inf, math.inf, ok=False), reason='dense stage did not confirm '
                 '3 sparse poses (x)', attempts=evaluate.attempt_records(far, gt)),
            dict(_record(math.inf, math.inf, ok=False), reason='12 sparse matches, fewer than '
                 '30', attempts=[]),
            _record(1.5, 0.2), dict(_record(7.0, 0.4), source='sparse'),
            _record(math.inf, math.inf, ok=False)]               # dropped: no reason
    r = evaluate.summarize(recs)['refusals']
    assert r['refused'] == 3 and r['refused_first_start_within_cm'] == 1
    assert r['reasons'] == {'dense stage did not confirm the sparse pose': 1,
                            'dense stage did not confirm N sparse poses': 1,
                            'N sparse matches, fewer than N': 1}
    assert r['worst_accepted_t_cm'] == 7.0
    assert r['accepted_by_source'] == {'dense': 1, 'sparse': 1}


def test_summary_counts_failures_as_failures():
    recs = [_record(1.0, 0.5), _record(3.0, 1.0), _record(8.0, 3.0),
            _record(math.inf, math.inf, ok=False)]
    s = evaluate.summarize(recs)
    assert s['queries'] == 4 and s['successes'] == 3
    assert s['median_t_cm'] == pytest.approx(5.5)
    assert s['recall'] == {'5cm5deg': 0.5, '2cm2deg': 0.25, '10cm10deg': 0.75}
    assert s['median_times_s']['total'] == pytest.approx(0.1)
    bad = evaluate.summarize([_record(math.inf, math.inf, False)] * 3 + [_record(1, 1)])
    assert bad['median_t_cm'] is None and bad['recall']['10cm10deg'] == 0.25


class _FakeLocalizer:
    """Stands in for the Localizer: ground truth nudged by 1 cm, every third query fails."""

    def __init__(self, map_path, config):
        self.config, self.frames, self.calls = config, {}, 0

    def warm_up(self, camera=None):
        assert self.calls == 0, 'warm-up after a timed query'
        _FakeLocalizer.warmed = camera.size
        return 0.5

    def localize(self, image, camera, prior_T_cw=None, up=None):
        self.calls += 1
        gt = _FakeLocalizer.gt.pop(0)
        if self.calls % 3 == 0:
            return LocalizationResult(False, 'fake failure', None, None, 'none')
        T = make_pose(gt[:3, :3], gt[:3, 3] + [0.01, 0, 0])
        return LocalizationResult(True, '', T, np.eye(6), 'dense',
                                  times={k: 0.01 for k in TIME_KEYS})


def test_main_writes_json_and_plots(monkeypatch, tmp_path):
    root = generate_scene(tmp_path / 'scene', n_train=2, n_test=4, width=64, height=48)
    _FakeLocalizer.gt = [f.T_cw for f in load_dataset(root).split('test')]
    monkeypatch.setattr(evaluate, 'Localizer', _FakeLocalizer)
    out = tmp_path / 'res.json'
    s = evaluate.main('fake.liteloc', root, out=out, plots=tmp_path / 'plots', limit=3,
                      dense_iters=1, condense=False, progress=False)
    assert s['queries'] == 3 and s['successes'] == 2
    assert s['warm_up_s'] == 0.5 and _FakeLocalizer.warmed == (64, 48)   # before them
    assert s['recall']['2cm2deg'] == pytest.approx(2 / 3)
    doc = json.loads(out.read_text())
    assert doc['config']['dense']['iters'] == 1
    assert doc['config']['dense']['condense']['enabled'] is False
    q = doc['queries']
    assert len(q) == 3 and q[2]['t_err_cm'] is None and q[2]['reason'] == 'fake failure'
    assert q[0]['t_err_cm'] == pytest.approx(1.0, abs=1e-6)
    assert np.linalg.norm(q[0]['error6'][:3]) == pytest.approx(0.01)
    assert q[2]['error6'] is None and q[2]['covariance'] is None
    # 1 cm errors against a unit covariance: far inside every ellipsoid
    assert s['covariance']['queries'] == 2
    assert s['covariance']['pose']['coverage_95'] == 1.0
    assert s['covariance']['position']['median_nees'] == pytest.approx(1e-4)
    assert 'inside the 95 % ellipsoid' in evaluate.format_covariance_report(s['covariance'])
    for name in ('error_cdf.png', 'trajectory.png'):
        assert (tmp_path / 'plots' / name).read_bytes()[:4] == b'\x89PNG'


def test_frame_stamps_for_tracking():
    frames = [SimpleNamespace(name=n) for n in ('seq-03/frame-000000', 'seq-03/frame-000010',
                                                'seq-04/frame-000000', 'img_7.png', 'x')]
    stamps = evaluate.frame_stamps(frames, fps=10.0)
    assert stamps == [('seq-03', 0.0), ('seq-03', 1.0), ('seq-04', 0.0), ('', 0.7), ('', 0.4)]
    with pytest.raises(ValueError):
        evaluate.frame_stamps(frames, fps=0.0)


def test_help_names_each_default_once(capsys):
    with pytest.raises(SystemExit):
        evaluate.cli(['--help'])
    text = ' '.join(capsys.readouterr().out.split())
    assert '(default: None)' not in text
    assert text.count('(default: the localizer default)') == 1
    assert '(default: 30.0)' in text and '(default: cpu)' in text


def test_summary_reports_only_measured_iterations_and_modes():
    """A replay record without a status has no count: it is left out, never a 0."""
    measured = dict(_record(1.0, 1.0), dense_iterations=3, mode='tracking')
    unmeasured = dict(_record(math.inf, math.inf, ok=False), dense_iterations=None, mode=None)
    s = evaluate.summarize([measured, unmeasured])
    assert s['mean_dense_iterations'] == 3.0 and s['tracked'] == 1
    s = evaluate.summarize([unmeasured])
    assert s['mean_dense_iterations'] is None and s['tracked'] is None


def test_plots_linear_axes_from_zero_with_threshold_lines(monkeypatch, tmp_path):
    figures = []
    monkeypatch.setattr(plots, '_save', lambda fig, path: figures.append(fig) or path)
    plots.error_cdf([0.5, 3.0, 8.0, math.inf], [0.2, 1.0, 4.0, math.inf], tmp_path / 'c.png')
    for ax in figures[0].axes:
        assert ax.get_xscale() == 'linear' and ax.get_xlim()[0] == 0.0
        lines = sorted(line.get_xdata()[0] for line in ax.get_lines()
                       if line.get_linestyle() == '--')
        assert lines == [2.0, 5.0, 10.0]
    gt = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0.5, 0]])
    plots.trajectory_top_view(gt, gt + 0.01, tmp_path / 't.png', [True, True, False],
                              title='map a.liteloc, bag b', errors_cm=[1.0, 2.0, math.inf])
    fig = figures[1]
    assert fig._suptitle.get_text() == 'map a.liteloc, bag b'
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert 'translation error (cm)' in labels          # the colour bar and the error panel
    plots._pyplot().close('all')


@pytest.mark.parametrize('case', ['truncated map', 'missing map', 'missing dataset'])
def test_bad_input_is_one_line_and_status_2(tmp_path, capsys, case):
    """A corrupt or missing map, or no dataset: one line on stderr and status 2, no traceback."""
    scene = generate_scene(tmp_path / 'scene', n_train=2, n_test=1, width=32, height=24)
    bad = tmp_path / 'bad.liteloc'
    bad.write_bytes(b'\x10\x00\x00\x00\x00\x00\x00\x00{"__metad')
    args = {'truncated map': [bad, scene], 'missing map': [tmp_path / 'none.liteloc', scene],
            'missing dataset': [bad, tmp_path / 'no_scene']}[case]
    rc = evaluate.cli(['--map', str(args[0]), '--dataset', str(args[1])])
    err = capsys.readouterr().err
    assert rc == 2, err
    errors = [line for line in err.splitlines() if line.startswith('liteloc-eval: error: ')]
    assert len(errors) == 1 and 'Traceback' not in err, err
