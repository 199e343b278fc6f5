# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of the scene detector network and the NMS / top-k keypoint selection."""

import time

from liteloc_ros.networks.detector import detect, SceneDetector
import pytest
import torch


def test_detect_pixel_centres_and_order():
    s = torch.zeros(10, 20)
    s[2, 3] = 0.9
    s[7, 15] = 0.5
    uv, idx = detect(s, nms_radius=1, top_k=10, stride=4.0)
    assert idx.tolist() == [2 * 20 + 3, 7 * 20 + 15]
    # cell (i, j) at stride s has its keypoint at (s (j + 0.5), s (i + 0.5))
    torch.testing.assert_close(uv, torch.tensor([[14.0, 10.0], [62.0, 30.0]]))


def test_detect_nms_suppresses_neighbours_within_radius():
    s = torch.zeros(20, 20)
    s[5, 5], s[5, 8], s[5, 14] = 1.0, 0.8, 0.7
    _, idx = detect(s, nms_radius=4, top_k=0)
    assert sorted(idx.tolist()) == [5 * 20 + 5, 5 * 20 + 14]
    _, idx = detect(s, nms_radius=2, top_k=0)
    assert len(idx) == 3
    _, idx = detect(s, nms_radius=0, top_k=0)
    assert len(idx) == 3          # zeros are not above the default threshold


def test_detect_top_k_keeps_the_strongest():
    g = torch.Generator().manual_seed(0)
    s = torch.rand(60, 80, generator=g)
    uv, idx = detect(s, nms_radius=1, top_k=50)
    assert len(idx) == 50 and uv.shape == (50, 2)
    vals = s.reshape(-1)[idx]
    assert bool((vals[:-1] >= vals[1:]).all())
    _, all_idx = detect(s, nms_radius=1, top_k=0)
    assert float(vals[-1]) >= float(s.reshape(-1)[all_idx[50:]].max())


def test_detect_rejects_bad_shape():
    with pytest.raises(ValueError):
        detect(torch.zeros(1, 4, 4))


def test_scene_detector_shapes_and_state_roundtrip():
    net = SceneDetector(64, upsample=2).eval()
    x = torch.nn.functional.normalize(torch.randn(2, 64, 15, 20), dim=1)
    y = net(x)
    assert y.shape == (2, 1, 30, 40)
    assert bool(((y > 0) & (y < 1)).all())
    assert net.stride == 4.0
    back = SceneDetector.from_state_dict(net.state_dict())
    assert back.upsample == 2 and back.dim == 64
    torch.testing.assert_close(back(x), y)
    uv, idx, sc = back.detect(x[0], nms_radius=1, top_k=100)
    assert uv.shape[0] == idx.shape[0] == sc.shape[0] <= 100
    assert float(uv[:, 0].max()) < 20 * 8 and float(uv[:, 1].max()) < 15 * 8
    with pytest.raises(ValueError):
        net(torch.randn(1, 32, 15, 20))
    with pytest.raises(ValueError):
        SceneDetector.from_state_dict({'x': torch.zeros(1)})


def test_scene_detector_is_fast_at_query_resolution():
    """
    The scene detector at 160x120 (network and NMS) takes tens of ms of CPU, not hundreds.

    The bound is on CPU time (``time.process_time``, one torch thread), not wall time: on the
    shared 2-core machine the best of 10 wall times ranged 16-358 ms beside other jobs (load
    6-8; 358 ms failed the former 250 ms wall bound), while the CPU time stayed 11.6-14.8 ms
    (``docs/benchmarks/2026-12-25_test_spread.json``, ``timing``, 12 runs, threads {1, 2}).
    Bound 50 ms: over 3x the worst seen, for a slower CPU. A detector doing 10x the work
    (``detect`` run 10 times per call) measured 153 ms of CPU and fails it.
    """
    torch.manual_seed(0)
    torch.set_num_threads(1)                      # conftest restores the pool after the test
    net = SceneDetector(64).eval()
    x = torch.nn.functional.normalize(torch.randn(64, 60, 80), dim=0)
    for _ in range(3):
        net.detect(x)
    cpu, wall = [], []
    for _ in range(10):
        t, c = time.perf_counter(), time.process_time()
        net.detect(x)
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - t)
    ms = min(cpu) * 1000
    print(f'detector: {ms:.1f} ms CPU, {min(wall) * 1000:.1f} ms wall (best of 10)')
    assert ms < 50, f'detector took {ms:.1f} ms of CPU'


def test_scene_detector_learns_a_target_pattern():
    torch.manual_seed(0)
    x = torch.nn.functional.normalize(torch.randn(4, 16, 8, 8), dim=1)
    # target: the sub-cells where channel 0 of the descriptor is positive
    y = torch.nn.functional.pixel_shuffle((x[:, :1] > 0).float().repeat(1, 4, 1, 1), 2)
    net = SceneDetector(16, upsample=2)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(150):
        loss = torch.nn.functional.binary_cross_entropy_with_logits(net.logits(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    acc = float(((net(x) > 0.5).float() == y).float().mean())
    assert acc > 0.95
