# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of the colour-free Gaussian field container."""

from liteloc_ros.gaussians.gaussian_field import GaussianField, knn_scale, PARAM_NAMES
import numpy as np
import pytest
import torch


def small_field(n=10, dim=4):
    g = torch.Generator().manual_seed(0)
    return GaussianField(torch.randn(n, 3, generator=g), torch.randn(n, 4, generator=g),
                         torch.randn(n, 3, generator=g), torch.randn(n, generator=g),
                         torch.randn(n, dim, generator=g))


def test_shapes_and_properties():
    f = small_field(10, 4)
    assert (f.num, f.dim, len(f)) == (10, 4, 10)
    assert f.device.type == 'cpu' and f.dtype == torch.float32
    assert list(f.params()) == list(PARAM_NAMES)


def test_shape_validation():
    with pytest.raises(ValueError, match='quats'):
        GaussianField(torch.zeros(3, 3), torch.zeros(3, 3), torch.zeros(3, 3), torch.zeros(3),
                      torch.zeros(3, 2))
    with pytest.raises(ValueError, match='features'):
        GaussianField(torch.zeros(3, 3), torch.zeros(3, 4), torch.zeros(3, 3), torch.zeros(3),
                      torch.zeros(2, 2))


def test_subset_cat_to():
    f = small_field(10, 4)
    mask = torch.arange(10) % 3 == 0
    s = f.subset(mask)
    assert s.num == 4 and torch.equal(s.means, f.means[mask])
    s2 = f.subset(np.array([9, 0]))
    assert torch.equal(s2.features[0], f.features[9])
    c = GaussianField.cat([s, s2])
    assert c.num == 6 and torch.equal(c.features[4:], s2.features)
    d = f.to(dtype=torch.float64)
    assert d.features.dtype == torch.float64 and d.num == 10
    with pytest.raises(ValueError):
        f.subset(torch.ones(3, dtype=torch.bool))


def test_requires_grad_and_clone():
    f = small_field().requires_grad_(True)
    assert all(t.requires_grad and t.is_leaf for t in f.params().values())
    c = f.clone()
    assert not c.means.requires_grad
    c.means += 1
    assert not torch.equal(c.means, f.means.detach())


def test_from_points_scales_and_features():
    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid(*[np.arange(5) * 0.1] * 3, indexing='ij'), -1).reshape(-1, 3)
    f = GaussianField.from_points(grid + rng.normal(0, 1e-6, grid.shape), 16, seed=1)
    assert f.num == 125 and f.dim == 16
    # every grid point has >= 3 neighbours at 0.1
    np.testing.assert_allclose(torch.exp(f.log_scales).numpy(), 0.1, rtol=1e-3)
    np.testing.assert_allclose(f.features.norm(dim=1).numpy(), 1.0, rtol=1e-5)
    np.testing.assert_allclose(torch.sigmoid(f.opacity_logits).numpy(), 0.1, rtol=1e-5)
    g = GaussianField.from_points(grid, 16, seed=1)
    h = GaussianField.from_points(grid, 16, seed=2)
    assert torch.equal(f.features, g.features) and not torch.equal(f.features, h.features)


def test_from_points_edge_cases():
    assert GaussianField.from_points(np.zeros((0, 3)), 8).num == 0
    one = GaussianField.from_points(np.zeros((1, 3)), 8)
    assert one.num == 1 and torch.isfinite(one.log_scales).all()
    dup = knn_scale(np.zeros((4, 3)), 3)
    assert np.all(dup > 0)
    with pytest.raises(ValueError):
        GaussianField.from_points(np.full((3, 3), np.nan), 8)


def test_empty():
    e = GaussianField.empty(5, dtype=torch.float64)
    assert e.num == 0 and e.dim == 5 and e.dtype == torch.float64
