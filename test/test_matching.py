# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of sparse, coarse and fine matching and of the depth lifting."""

from liteloc_ros.camera import Camera
from liteloc_ros.geometry import invert_pose, make_pose, so3_exp
from liteloc_ros.localization import matching
from liteloc_ros.localization.matching import (coarse_match, coarse_match_local,
                                               downsample_map, fine_match, lift_to_world,
                                               sample_descriptors, sparse_match, upsample_map)
import numpy as np
import pytest
import torch
import torch.nn.functional as F


def _random_map(h, w, d=32, seed=0, smooth=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(d, h, w, generator=g)
    if smooth:
        x = F.avg_pool2d(x[None], 2 * smooth + 1, stride=1, padding=smooth,
                         count_include_pad=False)[0]
    return F.normalize(x, dim=0).permute(1, 2, 0).contiguous()


def _shift(m, dy, dx):
    """``out[i, j] = m[i - dy, j - dx]`` (content moves by (+dx, +dy)); zero outside."""
    out = torch.zeros_like(m)
    H, W = m.shape[:2]
    out[max(dy, 0):H + min(dy, 0), max(dx, 0):W + min(dx, 0)] = \
        m[max(-dy, 0):H - max(dy, 0), max(-dx, 0):W - max(dx, 0)]
    return out


def test_sparse_match_top1_floor_and_ratio():
    land = F.normalize(torch.randn(500, 32, generator=torch.Generator().manual_seed(1)), dim=1)
    pick = torch.arange(0, 100) * 3
    query = F.normalize(land[pick] + 0.05 * torch.randn(100, 32), dim=1)
    noise = F.normalize(torch.randn(50, 32, generator=torch.Generator().manual_seed(2)), dim=1)
    m = sparse_match(torch.cat([query, noise]), land, min_similarity=0.8)
    assert torch.equal(m.query_idx, torch.arange(100))
    assert torch.equal(m.landmark_idx, pick)
    assert torch.all(m.similarity >= 0.8)
    # a duplicated landmark makes the best and second best equal: the ratio test drops it
    dup = torch.cat([land, land[:1]])
    m = sparse_match(query[:1], dup, ratio=0.9)
    assert len(m) == 0
    assert len(sparse_match(query[:0], land)) == 0


def test_sample_descriptors_at_cell_centres():
    desc = _random_map(6, 8).permute(2, 0, 1)
    uv = torch.tensor([[4.0, 4.0], [8 * 5 + 4.0, 8 * 3 + 4.0]])
    out = sample_descriptors(desc, uv, 8)
    assert torch.allclose(out[0], desc[:, 0, 0], atol=1e-5)
    assert torch.allclose(out[1], desc[:, 3, 5], atol=1e-5)


@pytest.mark.parametrize('dy,dx', [(0, 0), (2, -3), (-4, 5)])
def test_coarse_match_recovers_known_shift(dy, dx):
    q = _random_map(30, 40, seed=3)
    r = _shift(q, dy, dx)
    valid = r.norm(dim=-1) > 0
    m = coarse_match(q, r, valid, temperature=0.1)
    w = 40
    qi, qj = m.query_idx // w, m.query_idx % w
    ri, rj = m.rendered_idx // w, m.rendered_idx % w
    assert len(m) >= 0.95 * int(valid.sum())
    assert torch.all(ri - qi == dy) and torch.all(rj - qj == dx)
    assert torch.all(valid.reshape(-1)[m.rendered_idx])
    # the floor removes low-confidence pairs; an impossibly high floor removes all
    assert len(coarse_match(q, r, valid, min_confidence=1.01)) == 0


def _pairs(m):
    return dict(zip(zip(m.query_idx.tolist(), m.rendered_idx.tolist()), m.confidence.tolist()))


def test_coarse_match_dual_softmax_against_dense_reference():
    q = _random_map(10, 12, seed=4, smooth=1)
    r = _random_map(10, 12, seed=5, smooth=1)
    m = coarse_match(q, r, temperature=0.1, precision='fp32')
    s = q.reshape(-1, q.shape[-1]) @ r.reshape(-1, r.shape[-1]).T / 0.1
    p = s.softmax(0) * s.softmax(1)
    mask = (p == p.max(1, keepdim=True)[0]) & (p == p.max(0, keepdim=True)[0])
    i, j = torch.nonzero(mask, as_tuple=True)
    assert torch.equal(m.query_idx, i) and torch.equal(m.rendered_idx, j)
    assert torch.allclose(m.confidence, p[i, j], rtol=1e-4)


def assert_bf16_coarse_close(ref, fast):
    """Assert the bf16 tolerance of coarse_match: >= 95 % shared pairs, confidences within 3 %."""
    a, b = _pairs(ref), _pairs(fast)
    shared = set(a) & set(b)
    assert len(shared) >= 0.95 * len(set(a) | set(b))
    assert all(abs(a[k] - b[k]) <= 0.03 * a[k] for k in shared)
    # each rendered cell is matched at most once, as in float32
    assert len({k[1] for k in b}) == len(b)


@pytest.mark.parametrize('seed,shift', [(4, (0, 0)), (13, (2, -3)), (14, (-1, 4))])
def test_coarse_match_bf16_path_against_float32(seed, shift):
    q = _random_map(30, 40, d=64, seed=seed, smooth=1)
    r = F.normalize(_shift(q, *shift) + 0.5 * _random_map(30, 40, d=64, seed=seed + 1),
                    dim=-1)
    valid = torch.rand(30, 40, generator=torch.Generator().manual_seed(seed)) > 0.2
    ref = coarse_match(q, r, valid, precision='fp32')
    fast = coarse_match(q, r, valid, precision='bf16')
    assert len(ref) > 300
    assert_bf16_coarse_close(ref, fast)
    floor = coarse_match(q, r, valid, min_confidence=0.05, precision='bf16')
    assert len(floor) > 0 and torch.all(floor.confidence >= 0.05)


def test_fine_match_known_subcell_shift():
    s = 8
    fine_q = _random_map(6 * s, 8 * s, d=32, seed=6)
    dy, dx = 3, -2     # pixel shift inside a window
    fine_r = _shift(fine_q, dy, dx)
    q_c = downsample_map(fine_q, 6, 8)
    r_c = downsample_map(fine_r, 6, 8)
    coarse = coarse_match(q_c, r_c, temperature=0.1)
    assert len(coarse) > 20
    dense = fine_match(fine_q, fine_r, coarse, window=s, subpixel=False)
    ok = (dense.rendered_uv - dense.query_uv == torch.tensor([float(dx), float(dy)])).all(1)
    # the shifted windows overlap on (8 - 3) x (8 - 2) pixels; those pixels match exactly
    assert int(ok.sum()) >= 0.95 * len(coarse) * (s - abs(dy)) * (s - abs(dx))
    assert dense.confidence[ok].min() > dense.confidence[~ok].max()
    # a confidence floor leaves only the correct ones; pixel centres are at +0.5
    sure = fine_match(fine_q, fine_r, coarse, window=s, min_confidence=0.7, subpixel=False)
    assert len(sure) == int(ok.sum())
    assert torch.all(sure.rendered_uv - sure.query_uv == torch.tensor([float(dx), float(dy)]))
    assert torch.all(dense.query_uv.frac() == 0.5)


def test_fine_match_respects_rendered_valid_mask():
    s = 4
    fine_q = _random_map(5 * s, 5 * s, d=16, seed=7)
    coarse = coarse_match(downsample_map(fine_q, 5, 5), downsample_map(fine_q, 5, 5))
    valid = torch.ones(5 * s, 5 * s, dtype=torch.bool)
    valid[:, :10] = False
    dense = fine_match(fine_q, fine_q, coarse, window=s, rendered_valid=valid)
    assert len(dense) > 0 and torch.all(dense.rendered_uv[:, 0] > 10)
    with pytest.raises(ValueError):
        fine_match(fine_q, fine_q, coarse, window=3)


def test_up_and_downsample_maps_are_normalised():
    g = _random_map(6, 8, seed=8)
    up = upsample_map(g, 48, 64)
    assert up.shape == (48, 64, g.shape[-1])
    assert torch.allclose(up.norm(dim=-1), torch.ones(48, 64), atol=1e-5)
    down = downsample_map(up, 6, 8)
    assert torch.allclose(down.norm(dim=-1), torch.ones(6, 8), atol=1e-5)
    assert (down * g).sum(-1).mean() > 0.9


def test_lift_to_world_inverts_projection_and_rejects_edges():
    cam = Camera.pinhole(64, 48, 60.0, 60.0, 32.0, 24.0)
    T_cw = make_pose(so3_exp([0.1, -0.2, 0.05]), [0.3, -0.1, 1.0])
    depth = np.full((24, 32), 2.0)        # rendered at half resolution
    depth[:, 20:] = 5.0                   # an occlusion edge at full-res u = 40
    depth[:3, :3] = 0.0                   # invalid corner
    uv = np.array([[10.5, 20.5], [30.5, 30.5], [50.5, 10.5], [40.0, 12.0], [1.5, 1.5]])
    X, valid = lift_to_world(uv, depth, cam, T_cw)
    assert valid.tolist() == [True, True, True, False, False]
    Xc = X[valid] @ T_cw[:3, :3].T + T_cw[:3, 3]
    uv_back, _ = cam.project(Xc)
    assert np.allclose(uv_back, uv[valid], atol=1e-9)
    assert np.allclose(Xc[:, 2], [2.0, 2.0, 5.0])
    # world points go through the inverse pose
    assert np.allclose(invert_pose(T_cw)[:3, :3] @ Xc[0] + invert_pose(T_cw)[:3, 3], X[0])


def test_local_coarse_match_matches_global_on_small_shift():
    q = _random_map(30, 40, seed=9, smooth=1)
    r = _shift(q, 1, -2)
    valid = r.norm(dim=-1) > 0
    loc = coarse_match_local(q, r, valid, radius=2)
    glob = coarse_match(q, r, valid)
    w = 40
    assert torch.all(loc.rendered_idx // w - loc.query_idx // w == 1)
    assert torch.all(loc.rendered_idx % w - loc.query_idx % w == -2)
    assert len(loc) >= 0.95 * len(glob)
    assert torch.all(valid.reshape(-1)[loc.rendered_idx])
    assert torch.all((loc.confidence > 0) & (loc.confidence <= 1))
    # a shift beyond the radius cannot be found
    far = coarse_match_local(q, _shift(q, 0, 4), radius=2)
    d = far.rendered_idx % w - far.query_idx % w
    assert not torch.any(d == 4)


def _smooth_field(H, W, shift=(0.0, 0.0), d=32, seed=11):
    """Sample unit features of a smooth random field at pixel centres moved by ``-shift``."""
    g = torch.Generator().manual_seed(seed)
    freq = torch.randn(d, 2, generator=g) * 0.15
    phase = torch.rand(d, generator=g) * 6.28
    v, u = torch.meshgrid(torch.arange(H) + 0.5 - shift[1], torch.arange(W) + 0.5 - shift[0],
                          indexing='ij')
    x = torch.sin(u[..., None] * freq[:, 0] + v[..., None] * freq[:, 1] + phase)
    return F.normalize(x, dim=-1)


def test_fine_match_subpixel_recovers_fractional_shift():
    s = 4
    d = (2.3, -1.25)
    fine_q = _smooth_field(10 * s, 12 * s)
    fine_r = _smooth_field(10 * s, 12 * s, shift=d)
    coarse = coarse_match(downsample_map(fine_q, 10, 12), downsample_map(fine_r, 10, 12))
    integer = fine_match(fine_q, fine_r, coarse, window=s, subpixel=False)
    sub = fine_match(fine_q, fine_r, coarse, window=s, subpixel=True)
    target = torch.tensor(d)
    e_int = ((integer.rendered_uv - integer.query_uv) - target).norm(dim=1)
    e_sub = ((sub.rendered_uv - sub.query_uv) - target).norm(dim=1)
    good = e_int < 1.0
    assert good.sum() > 20      # pixels whose true match lies inside the matched window
    assert e_sub[good].mean() < 0.5 * e_int[good].mean()
    assert torch.equal(sub.query_uv, integer.query_uv)


def test_fine_match_subpixel_no_shift_at_map_edges():
    s = 4
    fine = _smooth_field(8 * s, 8 * s)
    coarse = coarse_match(downsample_map(fine, 8, 8), downsample_map(fine, 8, 8))
    dense = fine_match(fine, fine, coarse, window=s, subpixel=True)
    # identical maps: sub-pixel offsets stay small everywhere (the three-point parabola has a
    # small bias where the similarity falls off asymmetrically), and no half-pixel jumps appear
    # on the border, where a clamped neighbour repeats the centre pixel
    err = (dense.rendered_uv - dense.query_uv).abs()
    assert err.max() < 0.2 and err.mean() < 0.03
    edge = (dense.query_uv < 1) | (dense.query_uv > 8 * s - 1)
    assert edge.any() and err[edge].max() < 0.2


needs_numba = pytest.mark.skipif(matching._kernels is None, reason='numba not installed')


def test_sparse_match_candidates_keep_the_next_most_similar_landmarks():
    land = F.normalize(torch.randn(200, 32, generator=torch.Generator().manual_seed(3)), dim=1)
    query = land[:10]
    m = sparse_match(query, land, candidates=3)
    sim = query @ land.T
    want = torch.topk(sim, 3, dim=1).indices
    assert torch.equal(m.query_idx, torch.arange(10).repeat_interleave(3))
    assert torch.equal(m.landmark_idx, want.reshape(-1))
    assert torch.equal(m.landmark_idx[::3], torch.arange(10))     # the exact landmark first
    one = sparse_match(query, land)
    assert torch.equal(one.landmark_idx, m.landmark_idx[::3])


def test_sparse_match_mutual_drops_pairs_a_landmark_prefers_elsewhere():
    land = F.normalize(torch.randn(50, 32, generator=torch.Generator().manual_seed(4)), dim=1)
    exact = land[:5]
    # a second, noisier copy of landmark 0: its best landmark is 0, but 0 prefers query 0
    blurred = F.normalize(land[:1] + 0.3 * F.normalize(torch.randn(1, 32), dim=1), dim=1)
    query = torch.cat([exact, blurred])
    plain = sparse_match(query, land)
    assert plain.landmark_idx.tolist() == [0, 1, 2, 3, 4, 0]
    mutual = sparse_match(query, land, mutual=True)
    assert mutual.query_idx.tolist() == [0, 1, 2, 3, 4]
    assert mutual.landmark_idx.tolist() == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError, match='candidates'):
        sparse_match(query, land, candidates=0)


@pytest.mark.parametrize('kw', [{}, {'candidates': 3}, {'ratio': 0.9}, {'mutual': True}])
def test_sparse_match_bf16_path_against_float32(kw):
    g = torch.Generator().manual_seed(5)
    land = F.normalize(torch.randn(3000, 64, generator=g), dim=1)
    query = F.normalize(land[torch.randint(0, 3000, (400,), generator=g)]
                        + 0.6 * torch.randn(400, 64, generator=g) / 8, dim=1)
    ref = sparse_match(query, land, 0.1, precision='fp32', **kw)
    fast = sparse_match(query, land, 0.1, precision='bf16', **kw)
    a = dict(zip(zip(ref.query_idx.tolist(), ref.landmark_idx.tolist()),
                 ref.similarity.tolist()))
    b = dict(zip(zip(fast.query_idx.tolist(), fast.landmark_idx.tolist()),
                 fast.similarity.tolist()))
    shared = set(a) & set(b)
    # the float32 re-scoring gives float32 similarities and, here, the same ranking
    assert len(shared) >= (0.97 if kw.get('mutual') else 1.0) * len(set(a) | set(b))
    assert all(abs(a[k] - b[k]) < 1e-5 for k in shared)


def test_sparse_match_blocks_do_not_change_the_matches():
    q = _random_map(40, 50, seed=20).reshape(-1, 32)
    lm = _random_map(30, 30, seed=21).reshape(-1, 32)
    for ratio, k, mutual in ((1.0, 1, False), (0.9, 1, False), (1.0, 3, True)):
        a = sparse_match(q, lm, 0.1, ratio, chunk=7, candidates=k, mutual=mutual)
        b = sparse_match(q, lm, 0.1, ratio, chunk=100000, candidates=k, mutual=mutual)
        assert torch.equal(a.query_idx, b.query_idx) and torch.equal(a.landmark_idx,
                                                                     b.landmark_idx)


def test_coarse_match_blocks_do_not_change_the_matches():
    q = _random_map(12, 15, seed=22, smooth=1)
    r = _shift(q, 2, 1)
    valid = r.norm(dim=-1) > 0
    a = coarse_match(q, r, valid, chunk=5)
    b = coarse_match(q, r, valid, chunk=1000)
    assert torch.equal(a.query_idx, b.query_idx) and torch.equal(a.rendered_idx, b.rendered_idx)
    assert torch.allclose(a.confidence, b.confidence)


@needs_numba
@pytest.mark.parametrize('seed', range(6))
def test_local_coarse_kernel_matches_torch(seed):
    g = torch.Generator().manual_seed(seed)
    h, w = 7 + 3 * seed, 20 - 2 * seed
    q = _random_map(h, w, d=16, seed=seed, smooth=1)
    r = F.normalize(q + 0.4 * _random_map(h, w, d=16, seed=seed + 50), dim=-1)
    valid = torch.rand(h, w, generator=g) > 0.3
    radius = seed % 4
    temperature = (0.1, 0.01, 0.5)[seed % 3]     # 0.01: scores span > 80, the exact path
    min_conf = 0.05 if seed in (1, 3) else 0.0
    a = matching._coarse_match_local_torch(q, r, valid, radius, temperature, min_conf)
    b = matching._coarse_match_local_numba(q, r, valid, radius, temperature, min_conf)
    assert len(a) > 0
    assert torch.equal(a.query_idx, b.query_idx) and torch.equal(a.rendered_idx, b.rendered_idx)
    assert torch.allclose(a.confidence, b.confidence, atol=1e-5)


@needs_numba
@pytest.mark.parametrize('window,subpixel', [(2, True), (2, False), (4, True)])
def test_fine_kernel_matches_torch(window, subpixel):
    s = window
    qf = _random_map(9 * s, 11 * s, d=16, seed=30, smooth=1)
    rf = F.normalize(_shift(qf, 1, 2) + 0.3 * _random_map(9 * s, 11 * s, d=16, seed=31), dim=-1)
    valid = torch.rand(9 * s, 11 * s, generator=torch.Generator().manual_seed(3)) > 0.2
    coarse = coarse_match(downsample_map(qf, 9, 11), downsample_map(rf, 9, 11))
    a = matching._fine_match_torch(qf, rf, coarse, s, 0.1, 0.0, valid, subpixel, 1024)
    b = matching._fine_match_numba(qf, rf, coarse, s, 0.1, 0.0, valid, subpixel)
    assert len(a) > 100
    assert torch.equal(a.query_uv, b.query_uv)
    assert torch.allclose(a.rendered_uv, b.rendered_uv, atol=1e-4)
    assert torch.allclose(a.confidence, b.confidence, atol=1e-5)


def test_local_coarse_match_with_offset_finds_a_large_shift():
    q = _random_map(30, 40, seed=12, smooth=1)
    r = _shift(q, 5, -6)                 # content moves by (+5 rows, -6 columns)
    valid = r.norm(dim=-1) > 0
    w = 40
    # radius 1 around an offset near the true shift finds it; without the offset it cannot
    m = coarse_match_local(q, r, valid, radius=1, offset=(4, -5))
    assert len(m) > 500
    assert torch.all(m.rendered_idx // w - m.query_idx // w == 5)
    assert torch.all(m.rendered_idx % w - m.query_idx % w == -6)
    assert torch.all(valid.reshape(-1)[m.rendered_idx])
    far = coarse_match_local(q, r, valid, radius=1)
    assert not torch.any(far.rendered_idx // w - far.query_idx // w == 5)
