# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of the .liteloc map file: round trip, float16 features, and every kind of bad file."""

import json
import os
import pickle

from liteloc_ros.gaussians.gaussian_field import GaussianField
from liteloc_ros.gaussians.rendering import render
from liteloc_ros.mapfile import (FORMAT_VERSION, LiteLocMap, load_map, MapFormatError, save_map,
                                 views_of)
import numpy as np
import pytest
from safetensors import safe_open
from safetensors.torch import load_file, save_file
import torch

K = np.array([[30.0, 0, 20], [0, 30.0, 15], [0, 0, 1]])
BACKBONE = {'name': 'xfeat', 'dim': 16, 'stride': 8, 'long_side': 640}


def make_map(n=200, dim=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.stack([torch.rand(n, generator=g) * 2 - 1, torch.rand(n, generator=g) - 0.5,
                         2 + 2 * torch.rand(n, generator=g)], -1)
    field = GaussianField(means, torch.randn(n, 4, generator=g),
                          -2.5 + 0.5 * torch.rand(n, 3, generator=g),
                          torch.randn(n, generator=g), torch.randn(n, dim, generator=g))
    det = {'conv1.weight': torch.randn(8, dim, 3, 3, generator=g), 'conv1.bias': torch.zeros(8)}
    meta = {'backbone': dict(BACKBONE, dim=dim), 'training': {'steps': 10, 'loss': 0.25}}
    return LiteLocMap(field, torch.arange(0, n, 7), det, meta)


def test_round_trip_renders_identically(tmp_path):
    m = make_map()
    p = save_map(tmp_path / 'scene.liteloc', m)
    assert os.listdir(tmp_path) == ['scene.liteloc']            # no temporary file left
    r = load_map(p)
    for k, v in m.field.tensors().items():
        assert torch.equal(getattr(r.field, k), v)
    assert torch.equal(r.landmark_ids, m.landmark_ids)
    assert r.detector_state.keys() == m.detector_state.keys()
    assert torch.equal(r.detector_state['conv1.weight'], m.detector_state['conv1.weight'])
    assert r.meta['backbone'] == m.meta['backbone'] and r.meta['training'] == m.meta['training']
    assert r.meta['num_gaussians'] == 200 and 'conventions' in r.meta and 'bounds' in r.meta
    with torch.no_grad():
        a = render(m.field, K, np.eye(4), 40, 30)
        b = render(r.field, K, np.eye(4), 40, 30)
    assert float(a.alpha.max()) > 0.5
    assert torch.equal(a.features, b.features) and torch.equal(a.depth, b.depth)
    save_map(p, make_map(seed=1))                                # overwrite in place
    assert not torch.equal(load_map(p).field.means, m.field.means)


def test_mapping_cameras_round_trip_and_old_maps_have_none(tmp_path):
    m = make_map()
    assert load_map(save_map(tmp_path / 'old.liteloc', m)).views == {}     # none stored
    T = np.stack([np.eye(4), np.diag([1.0, -1.0, -1.0, 1.0])])
    T[1, :3, 3] = [0.5, -0.2, 3.0]
    m.views = views_of(T, [K, K * 2], [(40, 30), (80, 60)])
    r = load_map(save_map(tmp_path / 'new.liteloc', m))
    for k in ('T_cw', 'K', 'size'):
        assert torch.equal(r.views[k], m.views[k])
    assert r.views['T_cw'].dtype == torch.float64 and r.views['size'].tolist()[1] == [80, 60]
    with pytest.raises(MapFormatError, match='views'):
        views_of(T, [K], [(40, 30), (80, 60)])                 # V disagrees
    m.views = {'T_cw': m.views['T_cw']}                         # one of three
    with pytest.raises(MapFormatError, match='views must hold'):
        save_map(tmp_path / 'bad.liteloc', m)
    # a file whose views disagree is refused on load, naming them
    tensors = load_file(str(tmp_path / 'new.liteloc'))
    tensors['views.K'] = tensors['views.K'][:1].contiguous()
    with safe_open(str(tmp_path / 'new.liteloc'), framework='pt') as fh:
        metadata = fh.metadata()
    save_file(tensors, str(tmp_path / 'odd.liteloc'), metadata=metadata)
    with pytest.raises(MapFormatError, match='views.K'):
        load_map(tmp_path / 'odd.liteloc')


def test_retrieval_descriptors_round_trip_and_old_maps_have_none(tmp_path):
    m = make_map()
    T = np.stack([np.eye(4), np.eye(4)])
    m.views = views_of(T, [K, K], [(40, 30), (40, 30)])
    assert load_map(save_map(tmp_path / 'old.liteloc', m)).retrieval == {}
    g = torch.Generator().manual_seed(3)
    m.retrieval = {'centres': torch.randn(4, 16, generator=g),
                   'global': torch.randn(2, 64, generator=g).half()}
    r = load_map(save_map(tmp_path / 'new.liteloc', m))
    for k in ('centres', 'global'):
        assert torch.equal(r.retrieval[k], m.retrieval[k])
    # the descriptors must match the views and the field's dimension
    for bad, match in (({'centres': m.retrieval['centres']}, 'centres and global'),
                       ({'centres': torch.randn(4, 8), 'global': m.retrieval['global']},
                        'retrieval.centres'),
                       ({'centres': m.retrieval['centres'],
                         'global': torch.randn(3, 64).half()}, 'retrieval.global')):
        m.retrieval = bad
        with pytest.raises(MapFormatError, match=match):
            save_map(tmp_path / 'bad.liteloc', m)
    m.views, m.retrieval = {}, {'centres': torch.randn(4, 16),
                                'global': torch.randn(2, 64).half()}
    with pytest.raises(MapFormatError, match='without the views'):
        save_map(tmp_path / 'bad.liteloc', m)


def test_saved_map_gets_umask_permissions(tmp_path):
    umask = os.umask(0o022)
    try:
        p = save_map(tmp_path / 'scene.liteloc', make_map())
    finally:
        os.umask(umask)
    assert os.stat(p).st_mode & 0o777 == 0o644      # readable by others, as open() would make


def test_half_features(tmp_path):
    m = make_map(n=2000, dim=256)
    full = save_map(tmp_path / 'full.liteloc', m)
    half = save_map(tmp_path / 'half.liteloc', m, half_features=True)
    assert half.stat().st_size < 0.6 * full.stat().st_size
    r = load_map(half)
    assert r.field.features.dtype == torch.float32
    with torch.no_grad():
        a = render(m.field, K, np.eye(4), 40, 30).features
        b = render(r.field, K, np.eye(4), 40, 30).features
    hit = a.norm(dim=-1) > 0
    cos = (a[hit] * b[hit]).sum(-1)
    assert float(cos.min()) > 0.9999 and float((a - b).abs().max()) < 2e-3


def rewrite(src, dst, tensors=None, metadata=None):
    """Copy a map file with some tensors or metadata replaced."""
    with safe_open(str(src), framework='pt') as fh:
        md = dict(fh.metadata())
    t = load_file(str(src))
    t.update(tensors or {})
    md.update(metadata or {})
    save_file({k: v for k, v in t.items() if v is not None}, str(dst), metadata=md)
    return dst


@pytest.fixture
def good(tmp_path):
    return save_map(tmp_path / 'good.liteloc', make_map())


def _bad_files(good, d):
    raw = good.read_bytes()
    with safe_open(str(good), framework='pt') as fh:
        meta = json.loads(fh.metadata()['meta'])
    yield 'truncated', 'truncated', d.joinpath('trunc.liteloc').write_bytes(raw[:len(raw) // 2])
    rng = np.random.default_rng(0)
    yield 'random', 'not a liteloc map', d.joinpath('rand.liteloc').write_bytes(
        rng.integers(0, 256, 5000, dtype=np.uint8).tobytes())
    save_file({'weight': torch.zeros(3)}, str(d / 'foreign.liteloc'))
    yield 'foreign', 'format None', None
    yield 'json', 'not a liteloc map', d.joinpath('j.liteloc').write_text(json.dumps({'a': 1}))
    yield 'pickle', 'not a liteloc map', d.joinpath('p.liteloc').write_bytes(
        pickle.dumps({'field': [1, 2, 3]}))
    yield 'empty', 'not a liteloc map', d.joinpath('e.liteloc').write_bytes(b'')
    rewrite(good, d / 'future.liteloc', metadata={'version': str(FORMAT_VERSION + 1)})
    yield 'future', 'newer', None
    nan = torch.full((200, 3), float('nan'))
    rewrite(good, d / 'nan.liteloc', tensors={'field.means': nan})
    yield 'nan', 'NaN', None
    rewrite(good, d / 'lm.liteloc', tensors={'landmark_ids': torch.tensor([0, 5, 200])})
    yield 'lm', 'landmark ids outside', None
    rewrite(good, d / 'shape.liteloc', tensors={'field.quats': torch.zeros(199, 4)})
    yield 'shape', 'field.quats has shape', None
    rewrite(good, d / 'dtype.liteloc', tensors={'field.means': torch.zeros(200, 3).double()})
    yield 'dtype', 'dtype', None
    meta['backbone']['dim'] = 64
    rewrite(good, d / 'dim.liteloc', metadata={'meta': json.dumps(meta)})
    yield 'dim', 'backbone.dim = 64', None
    rewrite(good, d / 'miss.liteloc', tensors={'field.features': None})
    yield 'miss', 'missing tensors', None


def test_bad_files_raise_clear_errors(good, tmp_path):
    names = {'truncated': 'trunc', 'random': 'rand', 'foreign': 'foreign', 'json': 'j',
             'pickle': 'p', 'empty': 'e', 'future': 'future', 'nan': 'nan', 'lm': 'lm',
             'shape': 'shape', 'dtype': 'dtype', 'dim': 'dim', 'miss': 'miss'}
    seen = set()
    for case, message, _ in _bad_files(good, tmp_path):
        path = tmp_path / f'{names[case]}.liteloc'
        with pytest.raises(MapFormatError) as e:
            load_map(path)
        assert str(path) in str(e.value), case
        assert message in str(e.value), (case, str(e.value))
        seen.add(case)
    assert seen == set(names)
    load_map(good)


def test_missing_file_and_bad_map_on_save(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_map(tmp_path / 'nope.liteloc')
    m = make_map()
    m.meta['backbone']['dim'] = 3
    with pytest.raises(MapFormatError, match='backbone.dim'):
        save_map(tmp_path / 'x.liteloc', m)
    m = make_map()
    m.landmark_ids = torch.tensor([1000])
    with pytest.raises(MapFormatError, match='landmark'):
        save_map(tmp_path / 'x.liteloc', m)
    assert not any(tmp_path.iterdir())
