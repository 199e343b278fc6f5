# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of the map report (:mod:`liteloc_ros.mapping.report`) and ``liteloc-map --report``."""

from dataclasses import replace
import json

from liteloc_ros import precompile
from liteloc_ros.datasets import load_dataset
from liteloc_ros.datasets.synthetic import generate_scene
from liteloc_ros.gaussians.gaussian_field import GaussianField
from liteloc_ros.mapfile import LiteLocMap, load_map, save_map, views_of
from liteloc_ros.mapping import pipeline, report
import numpy as np
import pytest
import torch

PNG_MAGIC = b'\x89PNG\r\n\x1a\n'
K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
BACKBONE = {'name': 'xfeat', 'dim': 8, 'stride': 8, 'long_side': 160}


def _ring_poses(n: int, radius: float = 2.0) -> np.ndarray:
    """World-to-camera poses of ``n`` cameras on a circle at z = 1, looking at the centre."""
    return precompile._ring(n, radius, 1.0)


def _map(n: int = 300, views: int = 12, meta=None) -> LiteLocMap:
    g = torch.Generator().manual_seed(0)
    means = torch.rand(n, 3, generator=g) * torch.tensor([6.0, 6.0, 2.0]) - torch.tensor(
        [3.0, 3.0, 0.0])
    field = GaussianField(means, torch.randn(n, 4, generator=g), -2.5 * torch.ones(n, 3),
                          torch.zeros(n), torch.randn(n, 8, generator=g))
    det = {'conv1.weight': torch.randn(4, 8, 3, 3, generator=g), 'conv1.bias': torch.zeros(4)}
    v = {}
    if views:
        v = views_of(_ring_poses(views), np.repeat(K[None], views, 0),
                     np.repeat([[160, 120]], views, 0))
    meta = dict({'backbone': BACKBONE}, **(meta or {}))
    return LiteLocMap(field, torch.arange(0, n, 6), det, meta, v)


def test_report_of_a_map_matches_its_counts(tmp_path):
    path = save_map(tmp_path / 'scene.liteloc', _map())
    out = report.main(report.ReportConf(cells=20), path)
    paths = report.report_paths(path)
    assert out == paths['json'] and paths['png'].parent == tmp_path
    png = paths['png'].read_bytes()
    assert png.startswith(PNG_MAGIC) and len(png) > 10_000
    s = json.loads(paths['json'].read_text())
    m = load_map(path)
    assert s['gaussians'] == m.field.num == 300
    assert s['landmarks'] == m.landmark_ids.numel() == 50
    assert s['views'] == s['frames']['kept'] == 12 and s['frames']['dropped_total'] == 0
    assert s['file_bytes'] == path.stat().st_size == sum(s['bytes_by_part'].values())
    assert s['bytes_by_part']['field'] > 0 and s['view_points'] == {'keyframes': 0, 'points': 0}
    assert s['up'] == '+z' and s['feature_dim'] == 8 and s['retrieval'] is False
    assert s['fit']['per_view'] is None and s['phases_s'] is None      # not in this map
    cov = s['coverage']
    assert cov['cells'] > 0 and 0 <= cov['far_fraction'] <= 1
    assert 0 < cov['mean_heading_fraction'] < 1       # inward-looking ring: outward unseen
    md = paths['md'].read_text()
    assert 'scene_report.png' in md and '300' in md and 'not recorded' in md


def test_the_floor_is_far_where_no_camera_went():
    conf = report.ReportConf(cells=30, near_m=0.5)
    m = _map(views=16)
    cams, dirs = report._cameras(m, report.plane_axes(2, 1))
    np.testing.assert_allclose(np.linalg.norm(cams, axis=1), 2.0)
    np.testing.assert_allclose(dirs, -cams / 2.0, atol=1e-9)     # they look at the centre
    grid = report.coverage_grid(m.field.means.numpy()[:, :2], cams, dirs, conf)
    x0, x1, y0, y1 = grid['extent']
    d = grid['distance']
    i, j = np.unravel_index(np.argmin(np.hypot(*np.meshgrid(
        np.linspace(x0, x1, d.shape[1]), np.linspace(y0, y1, d.shape[0])))), d.shape)
    assert d[i, j] > 1.5                    # the centre: 2 m from the ring
    assert d.min() < grid['cell_m']         # a cell holds a camera
    assert grid['heading'][i, j] == 0       # nothing within 0.5 m of the centre


@pytest.mark.parametrize('axis, sign', [(a, s) for a in range(3) for s in (1, -1)])
def test_top_view_axes_are_right_handed(axis, sign):
    a, b = report.plane_axes(axis, sign)
    np.testing.assert_array_equal(np.cross(np.eye(3)[a], np.eye(3)[b]), sign * np.eye(3)[axis])


def test_up_axis_follows_the_cameras():
    T = _ring_poses(6)
    assert report.up_axis(T) == (2, 1)
    flip = np.diag([1.0, -1.0, -1.0, 1.0])          # world y and z negated
    assert report.up_axis(T @ flip) == (2, -1)
    assert report.up_axis(np.zeros((0, 4, 4))) == (2, 1)


def test_map_without_cameras_still_gets_a_report(tmp_path):
    path = save_map(tmp_path / 'old.liteloc', _map(views=0))
    s = json.loads(report.main(report.ReportConf(cells=10), path, tmp_path / 'r').read_text())
    assert s['views'] is None and s['coverage']['cells'] is None
    assert (tmp_path / 'r' / 'old_report.png').read_bytes().startswith(PNG_MAGIC)
    assert 'no mapping cameras' in (tmp_path / 'r' / 'old_report.md').read_text()


def test_frames_dropped_by_a_bag_and_by_sfm(tmp_path):
    bag = {'images': 40, 'dropped': {'no_pose': 3, 'blurred': 5, 'keyframe': 20}}
    p = save_map(tmp_path / 'bag.liteloc', _map(meta={'bag': bag}))
    s = json.loads(report.main(report.ReportConf(cells=10), p).read_text())['frames']
    assert s['source'] == 'rosbag' and s['input'] == 40 and s['kept'] == 12
    assert s['dropped'] == bag['dropped'] and s['dropped_total'] == 28
    sfm = {'images': 'photos', 'num_images': 14, 'num_registered': 12,
           'unregistered': {'a.jpg': 'too few matches (3 < 15)', 'b.jpg': 'too few matches'}}
    p = save_map(tmp_path / 'sfm.liteloc', _map(meta={'sfm': sfm}))
    s = json.loads(report.main(report.ReportConf(cells=10), p).read_text())['frames']
    assert s['source'] == 'images' and s['input'] == 14
    assert s['dropped'] == {'unregistered: too few matches': 2}


def test_cli_report_of_an_existing_map(tmp_path, capsys):
    path = save_map(tmp_path / 'scene.liteloc', _map())
    assert pipeline.cli(['--report', str(path), '--out', str(tmp_path / 'out')]) == 0
    for name in ('scene_report.png', 'scene_report.json', 'scene_report.md'):
        assert (tmp_path / 'out' / name).stat().st_size > 0


@pytest.mark.parametrize('content, words', [(None, 'not found'),
                                            (b'not a map at all', 'not a liteloc map')])
def test_cli_report_of_a_bad_file_is_one_line(tmp_path, capsys, content, words):
    path = tmp_path / 'bad.liteloc'
    if content is not None:
        path.write_bytes(content)
    assert pipeline.cli(['--report', str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith('liteloc-map: error:') and words in err[0]
    assert 'Traceback' not in err[0]


def test_cli_still_needs_out_to_map(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        pipeline.cli(['--dataset', str(tmp_path)])
    assert e.value.code == 2 and '--out' in capsys.readouterr().err


def test_mapping_writes_the_report_beside_the_map(tmp_path):
    root = tmp_path / 'scene'
    generate_scene(root, seed=1, n_train=6, n_test=1, width=160, height=120)
    c = pipeline.get_conf('fast')
    conf = replace(c, descriptors=replace(c.descriptors, long_side=160),
                   train=replace(c.train, steps=30, densify_start=10, densify_every=10,
                                 checkpoint_every=0),
                   landmarks=replace(c.landmarks, num_anchors=256, max_views=6),
                   detector=replace(c.detector, steps=5, max_views=6))
    out = pipeline.main(conf, root, tmp_path / 'map' / 'scene.liteloc')
    s = json.loads((out.parent / 'scene_report.json').read_text())
    m = load_map(out)
    assert s['views'] == m.views['T_cw'].shape[0] == 6 == s['frames']['kept']
    fit = s['fit']['per_view']
    assert [v['name'] for v in fit] == [f.name for f in load_dataset(root).split('train')]
    assert all(-1 <= v['cosine'] <= 1 and 0 <= v['opaque'] <= 1 for v in fit)
    assert set(s['phases_s']) >= {'descriptors', 'init', 'train', 'landmarks', 'detector'}
    assert s['gaussians'] == m.field.num and s['landmarks'] == m.landmark_ids.numel()
    assert s['view_points']['keyframes'] == m.points['frames'].numel() > 0
    assert s['bytes_by_part']['points'] == sum(v.numel() * v.element_size()
                                               for v in m.points.values())
    assert (out.parent / 'scene_report.png').read_bytes().startswith(PNG_MAGIC)
