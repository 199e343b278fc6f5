# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Dense match condensing (LiteLoc): K-means in 4D, one representative match per cluster.

Every dense match is the 4D point ``(query u, query v, rendered u, rendered v)`` in pixels.
Lloyd's K-means with K clusters (1024 in LiteLoc, at most 5 iterations) groups them, and each
cluster keeps the input match nearest to its centroid; robust PnP then runs on K matches only.

Stock K-means over every match costs more than the PnP it saves, so (measurements in
``docs/decisions/localization.md``):

- the centroids are trained on a uniform random subsample of ``points_per_centroid * K`` matches
  (the same idea as faiss' ``max_points_per_centroid``), and the representatives are drawn from
  that subsample, so the full set is never assigned;
- the nearest-centroid search is exact but avoids comparing every point with every centroid:
  ``backend='grid'`` (the default; compiled with numba) runs the whole K-means in one kernel
  whose search visits rings of a grid of the centroids' query-side positions, stopping when the
  ring is further away in that plane than the best 4D distance; ``'kdtree'`` uses scipy's
  k-d tree (the fallback without numba); faiss' exhaustive ``IndexFlatL2`` (``'faiss'``) is
  kept as an option;
- the previous dense iteration's centroids can warm-start the next one (``init_centroids``).

The subsample is uniform, so the representatives cover the image as the full set does (tested by
grid-cell occupancy in ``test/test_condense.py``).
"""

from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy.spatial import cKDTree

try:
    from . import _kernels
except ImportError:  # numba is optional: 'grid' then falls back to 'kdtree'
    _kernels = None

BACKENDS = ('grid', 'kdtree', 'faiss')


@dataclass
class CondenseResult:
    """
    Representatives of the clusters.

    :param indices: unique indices into the input matches, one per non-empty cluster [K']
    :param centroids: final centroids, for warm-starting the next call [K, 4]
    """

    indices: np.ndarray
    centroids: np.ndarray

    def __len__(self) -> int:
        return int(self.indices.size)


def _nearest(points: np.ndarray, centroids: np.ndarray, backend: str) -> np.ndarray:
    """Index of the nearest centroid of every point."""
    if backend == 'kdtree':
        return cKDTree(centroids).query(points, 1)[1].astype(np.int64)
    import faiss  # optional dependency: only backend='faiss' needs it
    # Centred coordinates keep faiss' float32 |x|^2 - 2 x.c + |c|^2 expansion accurate.
    mid = centroids.mean(axis=0)
    index = faiss.IndexFlatL2(points.shape[1])
    index.add(np.ascontiguousarray(centroids - mid, dtype=np.float32))
    return index.search(np.ascontiguousarray(points - mid, dtype=np.float32), 1)[1][:, 0] \
        .astype(np.int64)


def condense(query_uv: np.ndarray, rendered_uv: np.ndarray, k: int = 1024, iters: int = 5,
             init_centroids: Optional[np.ndarray] = None, points_per_centroid: int = 4,
             backend: str = 'grid', seed: int = 0) -> CondenseResult:
    """
    Pick at most ``k`` representative matches by K-means on ``(query uv, rendered uv)``.

    :param query_uv: query pixels of the matches [N, 2]
    :param rendered_uv: rendered-view pixels of the matches [N, 2]
    :param k: number of clusters K
    :param iters: Lloyd iterations (LiteLoc: at most 5)
    :param init_centroids: centroids to start from (e.g. the previous dense iteration's) [K, 4];
        random training matches when None or of another shape
    :param points_per_centroid: training subsample size per cluster (all matches when the set
        is smaller than ``points_per_centroid * k``)
    :param backend: nearest-centroid search, ``'grid'`` (compiled; ``'kdtree'`` without
        numba), ``'kdtree'`` (scipy) or ``'faiss'`` (IndexFlatL2); all exact, so they differ
        only where a point is equally far from two centroids
    :param seed: seed of the subsample and of the random initialisation
    :return: sorted unique indices of the representatives and the centroids; with ``N <= k``
        every match is its own representative
    """
    q = np.asarray(query_uv, dtype=np.float64).reshape(-1, 2)
    r = np.asarray(rendered_uv, dtype=np.float64).reshape(-1, 2)
    if q.shape != r.shape:
        raise ValueError(f'query_uv {q.shape} and rendered_uv {r.shape} differ')
    if k < 1 or iters < 0 or points_per_centroid < 1:
        raise ValueError(f'invalid k={k}, iters={iters} or points_per_centroid='
                         f'{points_per_centroid}')
    if backend not in BACKENDS:
        raise ValueError(f'backend must be one of {BACKENDS}, got {backend!r}')
    x = np.concatenate([q, r], axis=1)
    n = x.shape[0]
    if n <= k:
        return CondenseResult(np.arange(n), x.copy())
    rng = np.random.default_rng(seed)
    n_train = min(n, points_per_centroid * k)
    train_idx = np.sort(rng.choice(n, n_train, replace=False)) if n_train < n else np.arange(n)
    xt = x[train_idx]
    if init_centroids is not None and np.shape(init_centroids) == (k, 4) and \
            np.all(np.isfinite(init_centroids)):
        c = np.array(init_centroids, dtype=np.float64)
    else:
        c = xt[rng.choice(n_train, k, replace=False)].copy()
    if backend == 'grid' and _kernels is None:
        backend = 'kdtree'
    if backend == 'grid':
        a = np.empty(n_train, dtype=np.int64)
        _kernels.kmeans_grid(np.ascontiguousarray(xt), c, int(iters), a)
    else:
        for _ in range(iters):
            a = _nearest(xt, c, backend)
            cnt = np.bincount(a, minlength=k)
            sums = np.stack([np.bincount(a, xt[:, j], minlength=k) for j in range(4)], axis=1)
            filled = cnt > 0
            c[filled] = sums[filled] / cnt[filled, None]
        a = _nearest(xt, c, backend)
    d2 = ((xt - c[a]) ** 2).sum(axis=1)   # exact (faiss' float32 expansion is not)
    # Per cluster, the training match nearest to the centroid: sort by (cluster, distance).
    order = np.lexsort((d2, a))
    first = np.ones(order.size, dtype=bool)
    first[1:] = a[order][1:] != a[order][:-1]
    return CondenseResult(np.sort(train_idx[order[first]]), c)
