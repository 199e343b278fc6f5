# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of the K-means dense match condensing."""

from liteloc_ros.localization import condense as condense_module
from liteloc_ros.localization.condense import condense
import numpy as np
import pytest

needs_numba = pytest.mark.skipif(condense_module._kernels is None, reason='numba not installed')


def _matches(n, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.uniform(0, [640, 480], (n, 2))
    r = q + np.array([12.0, -5.0]) + rng.normal(0, 2, (n, 2))
    return q, r


def _occupancy(uv, cell=40):
    return set(map(tuple, np.floor(uv / cell).astype(int)))


@pytest.mark.parametrize('backend', ['grid', 'kdtree', 'faiss'])
def test_k_representatives_nearest_their_centroid(backend):
    q, r = _matches(6000)
    res = condense(q, r, k=256, iters=5, backend=backend)
    assert 0.95 * 256 <= len(res) <= 256
    assert len(np.unique(res.indices)) == len(res)
    assert res.centroids.shape == (256, 4)
    x = np.concatenate([q, r], 1)
    reps = x[res.indices]
    # Each representative is a real input match, and no other representative's centroid is
    # nearer to it than its own: it is the nearest match of a distinct cluster.
    d = ((reps[:, None] - res.centroids[None]) ** 2).sum(-1)
    own = d.argmin(1)
    assert len(np.unique(own)) == len(res)
    assert np.all(d[np.arange(len(res)), own] <= np.median(d.min(1)) * 20 + 1.0)


def test_backends_agree():
    q, r = _matches(3000, seed=3)
    a = condense(q, r, k=128, backend='kdtree')
    b = condense(q, r, k=128, backend='faiss')
    assert np.allclose(a.centroids, b.centroids, atol=1e-2)
    assert len(np.intersect1d(a.indices, b.indices)) >= 0.95 * len(a)


@needs_numba
@pytest.mark.parametrize('seed', range(4))
def test_grid_search_is_exact(seed):
    # the grid kernel's nearest-centroid search is exact: same clusters as the k-d tree, on
    # uniform, clustered and degenerate (collinear, repeated) inputs, warm-started or not
    q, r = _matches(5000, seed=seed)
    if seed == 1:
        q[:2500] = q[:2500] * 0.05 + 300.0         # a dense clump
    if seed == 2:
        q[:, 1] = 240.0                            # all on one image row
    if seed == 3:
        q[1000:2000] = q[0]                        # repeated matches
    a = condense(q, r, k=300, iters=5, backend='kdtree', seed=seed)
    b = condense(q, r, k=300, iters=5, backend='grid', seed=seed)
    assert np.array_equal(a.indices, b.indices)
    assert np.allclose(a.centroids, b.centroids)
    a2 = condense(q, r, k=300, iters=2, init_centroids=a.centroids, backend='kdtree')
    b2 = condense(q, r, k=300, iters=2, init_centroids=a.centroids, backend='grid')
    assert np.array_equal(a2.indices, b2.indices)


def test_fewer_points_than_k():
    q, r = _matches(100)
    res = condense(q, r, k=1024)
    assert np.array_equal(res.indices, np.arange(100))
    res = condense(q[:0], r[:0], k=16)
    assert len(res) == 0


def test_coverage_like_full_set():
    q, r = _matches(20000, seed=1)
    res = condense(q, r, k=1024, iters=5)
    full = _occupancy(q)
    reps = _occupancy(q[res.indices])
    assert len(reps) >= 0.97 * len(full)
    lo, hi = q[res.indices].min(0), q[res.indices].max(0)
    assert np.all(lo < [10, 10]) and np.all(hi > [630, 470])


def test_clustered_input_keeps_every_cluster():
    rng = np.random.default_rng(2)
    centres = rng.uniform(0, [640, 480], (50, 2))
    q = np.repeat(centres, 200, 0) + rng.normal(0, 1.0, (10000, 2))
    res = condense(q, q, k=200)
    hit = np.unique(np.linalg.norm(q[res.indices][:, None] - centres[None], axis=2).argmin(1))
    assert len(hit) == 50


def test_warm_start_and_determinism():
    q, r = _matches(8000, seed=4)
    a = condense(q, r, k=256, seed=7)
    b = condense(q, r, k=256, seed=7)
    assert np.array_equal(a.indices, b.indices)
    r2 = r + 0.5
    x = np.concatenate([q, r2], 1)

    def inertia(c):
        return ((x[:, None] - c[None]) ** 2).sum(-1).min(1).mean()

    warm = condense(q, r2, k=256, iters=1, init_centroids=a.centroids, seed=8)
    cold = condense(q, r2, k=256, iters=1, seed=8)
    assert inertia(warm.centroids) < 0.9 * inertia(cold.centroids)


def test_invalid_arguments():
    q, r = _matches(10)
    with pytest.raises(ValueError):
        condense(q, r[:5])
    with pytest.raises(ValueError):
        condense(q, r, k=0)
    with pytest.raises(ValueError):
        condense(q, r, backend='sklearn')
