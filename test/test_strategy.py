# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of densification / pruning / opacity reset driven by RenderInfo."""

from liteloc_ros.gaussians.gaussian_field import GaussianField
from liteloc_ros.gaussians.rendering import render
from liteloc_ros.gaussians.strategy import DefaultStrategy, duplicate, remove
import numpy as np
import pytest
import torch

K = np.array([[20.0, 0, 10], [0, 20.0, 8], [0, 0, 1]])


def scene(n=100, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.stack([torch.rand(n, generator=g) - 0.5, torch.rand(n, generator=g) - 0.5,
                         2 + torch.rand(n, generator=g)], -1)
    log_scales = torch.full((n, 3), -3.0)
    log_scales[: n // 2] = -1.0                   # big ones get split, small ones cloned
    field = GaussianField(means, torch.randn(n, 4, generator=g), log_scales,
                          torch.randn(n, generator=g), torch.randn(n, 8, generator=g))
    field.requires_grad_(True)
    opts = {k: torch.optim.Adam([v], lr=1e-3) for k, v in field.params().items()}
    return field, opts


def train_step(field, opts, seed=0):
    out = render(field, K, np.eye(4), 20, 16)
    g = torch.Generator().manual_seed(seed)
    (out.features * torch.randn(out.features.shape, generator=g)).sum().backward()
    return out.info


def optimizer_step(opts):
    for o in opts.values():
        o.step()
        o.zero_grad()


def test_grow_and_prune_keep_optimizers_consistent():
    field, opts = scene()
    s = DefaultStrategy(grow_grad2d=1e-12, grow_scale3d=0.1, refine_start_iter=0)
    state = s.initialize_state(scene_scale=1.0)
    train_step(field, opts)
    optimizer_step(opts)                          # Adam state exists before the surgery
    n0 = field.num
    with torch.no_grad():
        field.opacity_logits[:5] = -10.0          # transparent: pruned
    info = train_step(field, opts)
    n_vis = info.visible_ids.numel()
    stats = s.step_post_backward(field, opts, state, 100, info)
    assert 0 < stats['cloned'] + stats['split'] <= n_vis
    assert stats['split'] > 0 and stats['cloned'] > 0
    assert stats['pruned'] >= 5
    assert field.num == n0 + stats['cloned'] + stats['split'] - stats['pruned']
    s.check_sanity(field, opts)
    for name, t in field.params().items():
        assert opts[name].param_groups[0]['params'][0] is t
        assert opts[name].state[t]['exp_avg'].shape == t.shape
    optimizer_step(opts)
    info = train_step(field, opts)
    assert info.num_gaussians == field.num


def test_nothing_before_start_or_after_stop():
    field, opts = scene()
    s = DefaultStrategy(grow_grad2d=1e-12)
    state = s.initialize_state()
    n0 = field.num
    for step in (100, 500, 20_000):
        info = train_step(field, opts)
        stats = s.step_post_backward(field, opts, state, step, info)
        assert stats['cloned'] == stats['split'] == stats['pruned'] == 0
        optimizer_step(opts)
    assert field.num == n0


def test_split_halves_scale():
    field, opts = scene(20)
    sel = torch.zeros(20, dtype=torch.bool)
    sel[0] = True
    s = DefaultStrategy(grow_grad2d=1e-12, grow_scale3d=0.01, refine_start_iter=0)
    state = s.initialize_state()
    state['grad2d'] = torch.where(sel, 1.0, 0.0)
    state['count'] = torch.ones(20)
    old_scale = field.log_scales[0].detach().clone()
    n_clone, n_split = s._grow(field, opts, state)
    assert (n_clone, n_split) == (0, 1) and field.num == 21
    torch.testing.assert_close(field.log_scales[-1].detach(), old_scale + np.log(1 / 1.6))


def test_opacity_reset():
    field, opts = scene()
    s = DefaultStrategy(refine_stop_iter=0)
    state = s.initialize_state()
    info = train_step(field, opts)
    stats = s.step_post_backward(field, opts, state, 3000, info)
    assert stats['reset'] == 1
    assert float(torch.sigmoid(field.opacity_logits).max()) <= 0.01 + 1e-6
    assert float(opts['opacity_logits'].state.get(field.opacity_logits, {}).get(
        'exp_avg', torch.zeros(1)).abs().max()) == 0


def test_ops_without_optimizer_state():
    field, _ = scene(10)
    duplicate(field, [], torch.arange(10) < 3)
    assert field.num == 13 and torch.equal(field.means[10:], field.means[:3])
    remove(field, [], torch.arange(13) >= 10)
    assert field.num == 10


def test_errors():
    field, opts = scene()
    s = DefaultStrategy()
    state = s.initialize_state()
    with torch.no_grad():
        out = render(field, K, np.eye(4), 20, 16)
    with pytest.raises(ValueError, match='no gradient'):
        s.step_post_backward(field, opts, state, 10, out.info)
    with pytest.raises(ValueError):
        DefaultStrategy(prune_opa=0.9)
    with pytest.raises(ValueError):
        s.check_sanity(field, [])
