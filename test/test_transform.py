# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of ``liteloc-map --transform``: a map moved by a similarity renders the same views."""

import math

from liteloc_ros.gaussians.gaussian_field import GaussianField
from liteloc_ros.gaussians.rendering import render
from liteloc_ros.geometry import make_pose, quat_to_rotmat
from liteloc_ros.mapfile import LiteLocMap, load_map, save_map, views_of
from liteloc_ros.mapping import pipeline
from liteloc_ros.mapping.transform import Sim3, transform_map, TransformError
import numpy as np
import pytest
import torch

K = np.array([[40.0, 0, 24], [0, 40.0, 18], [0, 0, 1]])
W, H = 48, 36
# s x y z qx qy qz qw: scale 1.7, 2 m along x, 0.5 m down, 40 degrees about (1, 2, 3)
AXIS = np.array([1.0, 2.0, 3.0]) / math.sqrt(14.0)
HALF = math.radians(40.0) / 2
TEXT = ' '.join(str(v) for v in [1.7, 2.0, 0.0, -0.5, *(AXIS * math.sin(HALF)), math.cos(HALF)])


def _map(n=300, dim=8, seed=0) -> LiteLocMap:
    g = torch.Generator().manual_seed(seed)
    means = torch.stack([torch.rand(n, generator=g) * 2 - 1, torch.rand(n, generator=g) - 0.5,
                         2 + 2 * torch.rand(n, generator=g)], -1)
    field = GaussianField(means, torch.randn(n, 4, generator=g),
                          -2.5 + 0.5 * torch.rand(n, 3, generator=g),
                          torch.randn(n, generator=g), torch.randn(n, dim, generator=g))
    det = {'conv1.weight': torch.randn(4, dim, 1, 1, generator=g), 'conv1.bias': torch.zeros(4)}
    meta = {'backbone': {'name': 'xfeat', 'dim': dim, 'stride': 8, 'long_side': 640},
            'training': {'scene_extent': 2.0},
            'frame': {'new_from_sfm': Sim3.identity().record()}}
    return LiteLocMap(field, torch.arange(0, n, 5), det, meta)


def _pose(yaw_deg: float, centre) -> np.ndarray:
    a = math.radians(yaw_deg)
    R_wc = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    return make_pose(R_wc.T, -R_wc.T @ np.asarray(centre, float))


def test_parse_reads_ros_order_and_composes_with_its_inverse():
    sim = Sim3.parse(TEXT)
    assert sim.scale == pytest.approx(1.7)
    assert np.allclose(sim.translation, [2.0, 0.0, -0.5])
    q = [math.cos(HALF), *(AXIS * math.sin(HALF))]
    assert np.allclose(sim.rotation, quat_to_rotmat(q))
    ident = sim.compose(sim.inverse())
    assert ident.scale == pytest.approx(1.0)
    assert np.allclose(ident.rotation, np.eye(3)) and np.allclose(ident.translation, 0)
    X = np.random.default_rng(0).normal(size=(5, 3))
    assert np.allclose(Sim3.from_record(sim.record()).apply(X), sim.apply(X))


@pytest.mark.parametrize('text', ['1 2 3', '1 0 0 0 0 0 0 1 5', '0 0 0 0 0 0 0 1',
                                  '-1 0 0 0 0 0 0 1', '1 0 0 0 0 0 0.5 0.5', '1 a 0 0 0 0 0 1',
                                  '1 nan 0 0 0 0 0 1'])
def test_parse_rejects_malformed_strings(text):
    with pytest.raises(TransformError):
        Sim3.parse(text)


def test_transformed_map_renders_the_old_view_at_the_transformed_pose():
    m = _map()
    sim = Sim3.parse(TEXT)
    new = transform_map(m, sim)
    for yaw, centre in ((0.0, (0, 0, 0)), (12.0, (0.3, -0.1, 0.2))):
        T_cw = _pose(yaw, centre)
        with torch.no_grad():
            a = render(m.field, K, T_cw, W, H)
            b = render(new.field, K, sim.transform_pose(T_cw), W, H)
        assert float(a.alpha.max()) > 0.5
        torch.testing.assert_close(b.alpha, a.alpha, atol=1e-4, rtol=0)
        torch.testing.assert_close(b.features, a.features, atol=1e-4, rtol=0)
        torch.testing.assert_close(b.depth, a.depth * sim.scale, atol=1e-4, rtol=1e-4)


def test_transformed_map_moves_its_mapping_cameras_with_it():
    m = _map()
    m.views = views_of(np.stack([_pose(0.0, (0, 0, 0)), _pose(12.0, (0.3, -0.1, 0.2))]),
                       [K, K], [(W, H), (W, H)])
    sim = Sim3.parse(TEXT)
    new = transform_map(m, sim)
    for T_old, T_new in zip(m.views['T_cw'].numpy(), new.views['T_cw'].numpy()):
        np.testing.assert_allclose(T_new, sim.transform_pose(T_old), atol=1e-12)
    assert torch.equal(new.views['K'], m.views['K']) and torch.equal(new.views['size'],
                                                                     m.views['size'])
    assert transform_map(_map(), sim).views == {}


def test_transformed_map_metadata_and_unchanged_parts():
    m = _map()
    sim = Sim3.parse(TEXT)
    new = transform_map(m, sim, source='a.liteloc')
    assert torch.equal(new.landmark_ids, m.landmark_ids)
    assert torch.equal(new.field.features, m.field.features)
    assert torch.equal(new.detector_state['conv1.weight'], m.detector_state['conv1.weight'])
    means = sim.apply(m.field.means.double().numpy())
    assert np.allclose(new.meta['bounds']['min'], means.min(0), atol=1e-5)
    assert np.allclose(new.meta['bounds']['max'], means.max(0), atol=1e-5)
    assert new.meta['training']['scene_extent'] == pytest.approx(2.0 * 1.7)
    assert new.meta['transforms'] == [{'new_from_old': sim.record(), 'source': 'a.liteloc'}]
    assert Sim3.from_record(new.meta['frame']['new_from_sfm']).scale == pytest.approx(1.7)
    assert 'transforms' not in m.meta and m.meta['training']['scene_extent'] == 2.0


def test_cli_transform_round_trip(tmp_path):
    src = save_map(tmp_path / 'a.liteloc', _map())
    assert pipeline.cli(['--transform', TEXT, '--map', str(src),
                         '--out', str(tmp_path / 'b.liteloc')]) == 0
    inv = Sim3.parse(TEXT).inverse()
    q = inv.record()['rotation_wxyz']
    back = ' '.join(str(v) for v in [inv.scale, *inv.translation, *q[1:], q[0]])
    assert pipeline.cli(['--transform', back, '--map', str(tmp_path / 'b.liteloc'),
                         '--out', str(tmp_path / 'c.liteloc')]) == 0
    a, c = load_map(src), load_map(tmp_path / 'c.liteloc')
    torch.testing.assert_close(c.field.means, a.field.means, atol=1e-5, rtol=0)
    torch.testing.assert_close(c.field.log_scales, a.field.log_scales, atol=1e-5, rtol=0)
    qa = a.field.quats / a.field.quats.norm(dim=-1, keepdim=True)
    qc = c.field.quats / c.field.quats.norm(dim=-1, keepdim=True)
    assert float((qa * qc).sum(-1).abs().min()) > 1 - 1e-5
    assert len(c.meta['transforms']) == 2


@pytest.mark.parametrize('case', ['short', 'quaternion', 'missing_map', 'not_a_map', 'exists'])
def test_cli_transform_bad_input_is_one_line_and_status_2(tmp_path, capsys, case):
    src = save_map(tmp_path / 'a.liteloc', _map())
    out = tmp_path / 'b.liteloc'
    text, map_path = TEXT, src
    if case == 'short':
        text = '1 2 3'
    elif case == 'quaternion':
        text = '1 0 0 0 0 0 0 2'
    elif case == 'missing_map':
        map_path = tmp_path / 'nope.liteloc'
    elif case == 'not_a_map':
        map_path = tmp_path / 'junk.liteloc'
        map_path.write_text('not a map')
    else:
        out = src
    rc = pipeline.cli(['--transform', text, '--map', str(map_path), '--out', str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert err.startswith('liteloc-map: error:')
    if case in ('missing_map', 'not_a_map'):
        assert str(map_path) in err
    if case == 'exists':
        assert str(out) in err
    assert load_map(src).field.num == 300          # the input is untouched
