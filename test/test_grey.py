# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of the training-only grey-level term (``liteloc_ros.mapping.grey``)."""

from dataclasses import replace

import cv2
from liteloc_ros.datasets import load_dataset, read_image
from liteloc_ros.datasets.synthetic import generate_scene
from liteloc_ros.gaussians.gaussian_field import GaussianField, load_field
from liteloc_ros.gaussians.rendering import render
from liteloc_ros.mapping import descriptors, grey, init_points, pipeline, train, train_views
import numpy as np
import pytest
import torch


def test_encoding_round_trips_and_ssim_is_one_on_equal_images():
    g = torch.linspace(0, 1, 11)
    torch.testing.assert_close(grey.decode(grey.encode(g, radius=0.1)), g, atol=1e-4, rtol=0)
    img = torch.rand(20, 30)
    assert float(grey.ssim(img, img)) == pytest.approx(1.0, abs=1e-5)
    assert float(grey.ssim(img, torch.rand(20, 30))) < 0.5
    assert float(grey.grey_loss(grey.encode(img), img)) == pytest.approx(0.0, abs=1e-5)


def test_the_renderer_blends_the_encoded_grey_levels():
    """Through the renderer, an opaque Gaussian renders its own grey; two blend between."""
    def field(levels, zs):
        n = len(levels)
        return GaussianField(
            torch.tensor([[0.0, 0.0, z] for z in zs]), torch.tensor([[1.0, 0, 0, 0]] * n),
            torch.full((n, 3), np.log(0.5)), torch.full((n,), 8.0),
            grey.encode(torch.tensor(levels), grey.INIT_RADIUS))
    K = np.array([[40.0, 0, 16], [0, 40.0, 16], [0, 0, 1]])
    one = render(field([0.3], [3.0]), K, np.eye(4), 32, 32, backend='torch')
    assert float(grey.decode(one.features[16, 16])) == pytest.approx(0.3, abs=1e-3)
    half = GaussianField(*field([0.2, 0.8], [3.0, 3.2]).tensors().values())
    half.opacity_logits = torch.tensor([0.0, 8.0])        # the front one half transparent
    g = float(grey.decode(render(half, K, np.eye(4), 32, 32, backend='torch').features[16, 16]))
    assert 0.3 < g < 0.7


@pytest.fixture(scope='module')
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp('scene')
    generate_scene(root, seed=0, n_train=12, n_test=2, width=160, height=120)
    c = pipeline.get_conf('fast')
    work = tmp_path_factory.mktemp('work')
    cache = descriptors.main(replace(c.descriptors, long_side=160), root, work)
    init = init_points.main(c.init, root, cache, work)
    return root, cache, init, c


def test_grey_term_fits_the_grey_images_and_leaves_the_saved_field_colour_free(scene, tmp_path):
    root, cache, init, c = scene
    frames = load_dataset(root).split('train')
    views = train_views.load_views(frames, descriptors.DescriptorCache(cache), None, grey_scale=2)
    v = views[0]
    assert v.grey.shape == (2 * v.camera.height, 2 * v.camera.width)
    assert 0.0 <= float(v.grey.min()) and float(v.grey.max()) <= 1.0
    conf = replace(c.train, steps=60, densify=False, checkpoint_every=0, grey_weight=1.0,
                   grey_scale=2)
    means, feats = init_points.load(init)
    field = GaussianField.from_points(means, feats.shape[1], features=feats)
    trainer = train.Trainer(conf, field, train.scene_extent(frames))
    assert trainer.field.dim == feats.shape[1] + grey.GREY_CHANNELS
    assert trainer.descriptor_field.dim == feats.shape[1]

    def grey_error():
        with torch.no_grad():
            return float(sum(trainer.grey_term(x) for x in views))
    before = grey_error()
    for _ in range(conf.steps):
        trainer.train_step(views[train.view_order(len(views), conf.seed, trainer.step)])
    assert grey_error() < 0.9 * before
    out = train.main(conf, root, cache, init, tmp_path / 'train')
    assert load_field(out).dim == feats.shape[1]
    with pytest.raises(ValueError, match='grey_scale'):
        train.TrainConf(grey_scale=3)
    with pytest.raises(ValueError, match='grey_weight'):
        train.TrainConf(grey_weight=-1.0)


def test_grey_target_is_the_grey_image_area_averaged_to_the_camera(scene):
    root, cache, _, _ = scene
    fr = load_dataset(root).split('train')[0]
    cam = descriptors.DescriptorCache(cache).grid_camera(fr).scaled(40, 30)
    t = grey.grey_target(fr, cam)
    assert t.dtype == torch.float16 and t.shape == (cam.height, cam.width)
    full = cv2.cvtColor(fr.camera.undistort_image(read_image(fr.image_path)), cv2.COLOR_RGB2GRAY)
    # each target pixel is the mean of the image block it covers (rounded to a grey level,
    # stored as float16)
    h, w = full.shape
    blocks = full.reshape(cam.height, h // cam.height, cam.width, w // cam.width).mean((1, 3))
    np.testing.assert_allclose(t.float().numpy(), blocks / 255.0, atol=0.5 / 255 + 5e-4)
