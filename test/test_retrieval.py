# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of retrieval: the VLAD codebook and vectors, and the map's views as starts."""

from liteloc_ros.localization.views import MapViews
from liteloc_ros.mapfile import views_of
from liteloc_ros.retrieval import fit_codebook, vlad
import numpy as np
import pytest
import torch
import torch.nn.functional as F

D = 16


def _scene_desc(seed, h=12, w=16):
    """Draw a descriptor map from a scene's own few 'textures', with noise."""
    g = torch.Generator().manual_seed(seed)
    words = F.normalize(torch.randn(4, D, generator=g), dim=1)
    pick = torch.randint(0, 4, (h * w,), generator=g)
    x = words[pick] + 0.1 * torch.randn(h * w, D, generator=g)
    return F.normalize(x, dim=1).T.reshape(D, h, w)


def test_codebook_is_unit_and_reproducible_and_needs_enough_samples():
    x = F.normalize(torch.randn(500, D), dim=1).numpy()
    a, b = fit_codebook(x, k=8, seed=1), fit_codebook(x, k=8, seed=1)
    assert a.shape == (8, D) and a.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match='at least 8'):
        fit_codebook(x[:5], k=8)


def test_vlad_is_unit_ignores_order_and_masked_cells():
    desc = _scene_desc(0)
    c = torch.from_numpy(fit_codebook(desc.flatten(1).T.numpy(), k=4))
    v = vlad(desc, c)
    assert v.shape == (4 * D,) and float(v.norm()) == pytest.approx(1.0, abs=1e-5)
    perm = desc.flatten(1)[:, torch.randperm(desc.shape[1] * desc.shape[2])].reshape(desc.shape)
    assert torch.allclose(vlad(perm, c), v, atol=1e-5)         # a bag of descriptors
    valid = torch.zeros(desc.shape[1:], dtype=torch.bool)
    valid[:6] = True
    other = desc.clone()
    other[:, 6:] = torch.randn_like(other[:, 6:])
    assert torch.allclose(vlad(other, c, valid), vlad(desc, c, valid), atol=1e-6)
    assert float(vlad(desc, c, torch.zeros_like(valid)).abs().sum()) == 0.0


def _views(n):
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, 0, 3] = -np.arange(n)                     # centres along +x, looking along +z
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    return views_of(T, [K] * n, [(64, 48)] * n)


def test_nearest_views_are_those_that_look_alike():
    descs = [_scene_desc(s) for s in range(5)]
    c = torch.from_numpy(fit_codebook(torch.cat([d.flatten(1).T for d in descs]).numpy(), k=8))
    retrieval = {'centres': c, 'global': torch.stack([vlad(d, c) for d in descs]).half()}
    views = MapViews(_views(5), retrieval, np.zeros((1, 3)))
    assert views.can_retrieve
    for s in range(5):
        # another image of the same scene: same textures, other arrangement and noise
        g = torch.Generator().manual_seed(100 + s)
        q = descs[s].flatten(1)[:, torch.randperm(12 * 16, generator=g)].reshape(D, 12, 16)
        q = F.normalize(q + 0.05 * torch.randn(q.shape, generator=g), dim=0)
        top = views.nearest(q, 2)
        assert top[0] == s and len(top) == 2


def test_views_without_retrieval_cannot_retrieve_and_give_the_up():
    views = MapViews(_views(3), {}, np.zeros((1, 3)))
    assert not views.can_retrieve and len(views.nearest(_scene_desc(0), 3)) == 0
    np.testing.assert_allclose(views.up, [0.0, -1.0, 0.0])     # the cameras' -y
    assert MapViews({}, {}, np.zeros((1, 3))).up is None


def test_visible_landmarks_are_those_in_front_inside_the_image_and_near():
    xyz = np.array([[0.0, 0.0, 2.0],        # in front of camera 0
                    [0.0, 0.0, -2.0],       # behind every camera
                    [5.0, 0.0, 2.0],        # outside camera 0's image, in front of none
                    [2.0, 0.1, 3.0],        # in front of camera 2
                    [0.0, 0.0, 30.0]])      # too deep
    views = MapViews(_views(3), {}, xyz)
    assert views.visible_landmarks([0], 10.0).tolist() == [0]
    assert views.visible_landmarks([0, 2], 10.0).tolist() == [0, 3]
    assert views.visible_landmarks([0], 50.0).tolist() == [0, 4]
