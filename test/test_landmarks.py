# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of landmark scoring (visibility) and anchor-based landmark sampling."""

import resource
import time

from liteloc_ros.camera import Camera
from liteloc_ros.gaussians.gaussian_field import GaussianField
from liteloc_ros.mapping.landmarks import select_landmarks, visible_projections
import numpy as np
import torch


def _clusters(n_clusters: int, size: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-100, 100, size=(n_clusters, 3))
    pts = (centres[:, None] + rng.normal(scale=0.01, size=(n_clusters, size, 3))).reshape(-1, 3)
    scores = rng.uniform(size=len(pts))
    return pts, scores


def test_single_anchor_takes_the_best_of_its_neighbourhood():
    pts, scores = _clusters(50, 6)
    for seed in range(5):
        ids = select_landmarks(pts, scores, num_anchors=1, k=6, seed=seed)
        assert len(ids) == 1
        cluster = ids[0] // 6
        members = np.arange(cluster * 6, cluster * 6 + 6)
        assert scores[ids[0]] == scores[members].max()


def test_landmarks_are_unique_valid_and_better_than_average():
    pts, scores = _clusters(400, 6)
    ids = select_landmarks(pts, scores, num_anchors=400, k=6, seed=0)
    assert len(np.unique(ids)) == len(ids) <= 400
    assert ids.min() >= 0 and ids.max() < len(pts)
    assert scores[ids].mean() > scores.mean() + 0.15
    # as many anchors as Gaussians: every Gaussian ends up chosen by some anchor or none twice
    all_ids = select_landmarks(pts, scores, num_anchors=10 ** 6, k=6, seed=0)
    assert len(np.unique(all_ids)) == len(all_ids) == len(pts)


def test_eligible_mask_is_respected():
    pts, scores = _clusters(100, 6)
    eligible = np.zeros(len(pts), dtype=bool)
    eligible[::2] = True
    ids = select_landmarks(pts, scores, num_anchors=200, k=6, seed=1, eligible=eligible)
    assert len(ids) > 0 and eligible[ids].all()
    assert len(select_landmarks(pts, scores, eligible=np.zeros(len(pts), bool))) == 0


def test_one_million_gaussians_is_fast_and_memory_safe():
    """
    Sampling 16,384 landmarks among 1M Gaussians takes about a second of CPU and little memory.

    The time bound is on CPU time (``time.process_time``; the sampling is single-threaded),
    not wall time: on the shared 2-core machine the wall time ranged 3.5-29 s beside other
    jobs (load 6-8), while the CPU time stayed 0.74-0.90 s
    (``docs/benchmarks/2026-12-25_test_spread.json``, ``timing``, 12 runs, threads {1, 2}).
    Bound 5 s: over 5x the worst seen, for a slower CPU. A k-NN stage doing 10x the work (the
    ``cKDTree`` built and queried 10 times) measured 6.9 s of CPU and fails it.
    """
    rng = np.random.default_rng(0)
    pts = rng.uniform(-50, 50, size=(1_000_000, 3)).astype(np.float32)
    scores = rng.uniform(size=1_000_000).astype(np.float32)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t, c = time.perf_counter(), time.process_time()
    ids = select_landmarks(pts, scores, num_anchors=16384, k=6, seed=0)
    cpu, wall = time.process_time() - c, time.perf_counter() - t
    grow = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - rss0
    print(f'landmarks: {cpu:.2f} s CPU, {wall:.2f} s wall')
    assert 16000 <= len(ids) <= 16384 and len(np.unique(ids)) == len(ids)
    # a dense 16384 x 1M float32 distance matrix would need 64 GB
    assert grow < 1500, f'peak RSS grew by {grow:.0f} MiB'
    assert cpu < 5, f'{cpu:.1f} s of CPU'


def test_visibility_uses_the_render_for_occlusion():
    cam = Camera.pinhole(32, 24, 30.0, 30.0, 16.0, 12.0)
    T_cw = np.eye(4)
    g = np.mgrid[-1.0:1.01:0.1, -0.8:0.81:0.1].reshape(2, -1).T
    wall = np.concatenate([g, np.full((len(g), 1), 2.0)], 1)           # z = 2 m, facing us
    hidden = np.array([[0.0, 0.0, 3.0], [0.2, 0.1, 3.5]])              # behind the wall
    outside = np.array([[10.0, 0.0, 2.0], [0.0, 0.0, -2.0]])           # out of view, behind
    pts = np.concatenate([wall, hidden, outside])
    field = GaussianField.from_points(pts, 8, init_opacity=0.9)
    field.log_scales[:] = float(np.log(0.06))
    ids, uv = visible_projections(field, cam, T_cw, min_alpha=0.5, depth_tolerance=0.1,
                                  backend='torch')
    ids = set(ids.tolist())
    n_wall = len(wall)
    assert not ids & {n_wall, n_wall + 1, n_wall + 2, n_wall + 3}
    centre = int(np.argmin(np.linalg.norm(wall[:, :2], axis=1)))
    assert centre in ids
    assert len(ids) > 0.5 * n_wall
    sub = torch.tensor([centre, n_wall])
    ids2, uv2 = visible_projections(field, cam, T_cw, backend='torch', ids=sub)
    assert ids2.tolist() == [centre]
    torch.testing.assert_close(uv2[0], torch.tensor([16.0, 12.0]), atol=1.6, rtol=0)
