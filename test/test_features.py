# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of the dense descriptor extractor (XFeat and SuperPoint backbones)."""

import cv2
from liteloc_ros import cpu
from liteloc_ros.networks.features import (_xfeat_default_weights, channel_mean,
                                           DescriptorExtractor, SuperPointNet,
                                           xfeat_descriptors)
import numpy as np
import pytest
import torch

#: Single-threaded (the shared fixture in ``conftest.py`` reads it): on a loaded 2-core machine
#: extra threads only spin.
TEST_THREADS = 1


def _texture(h: int, w: int, seed: int = 0, scales=(4, 16, 64)) -> np.ndarray:
    """Multi-scale smooth noise as an RGB uint8 image (grey: its channels are equal)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for s in scales:
        n = rng.random((h // s + 2, w // s + 2)).astype(np.float32)
        big = cv2.resize(n, (w + 2 * s, h + 2 * s), interpolation=cv2.INTER_CUBIC)
        img += big[s:s + h, s:s + w]
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return np.repeat(img.astype(np.uint8)[..., None], 3, axis=2)


@pytest.fixture(scope='module')
def xfeat():
    return DescriptorExtractor('xfeat', long_side=512)


@pytest.fixture(scope='module')
def superpoint_weights(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp('sp') / 'superpoint_random.pth'
    torch.save(SuperPointNet().state_dict(), path)
    return path


def test_input_size_rule():
    ext = DescriptorExtractor(long_side=640)
    assert ext.input_size(640, 480) == (640, 480)
    assert ext.input_size(480, 640) == (480, 640)
    assert ext.input_size(768, 512) == (640, 416)   # 426.7 -> nearest multiple of 32
    assert ext.input_size(700, 500) == (640, 448)
    assert ext.input_size(1000, 10) == (640, 32)    # never below 32
    assert DescriptorExtractor(long_side=500).input_size(640, 480) == (512, 384)
    for w, h in [(1296, 972), (1920, 1080), (333, 777)]:
        W, H = ext.input_size(w, h)
        assert W % 32 == 0 and H % 32 == 0 and max(W, H) == 640
    with pytest.raises(ValueError):
        ext.input_size(0, 10)


def test_shape_normalisation_and_info(xfeat):
    img = _texture(500, 700)
    desc, size = xfeat.describe(img)
    assert size == xfeat.input_size(700, 500) == (512, 352)
    assert desc.dtype == torch.float32
    assert desc.shape == (64, 352 // 8, 512 // 8)
    torch.testing.assert_close(desc.norm(dim=0), torch.ones(desc.shape[1:]))
    assert xfeat.info == {'name': 'xfeat', 'dim': 64, 'stride': 8, 'long_side': 512}
    gray = xfeat(img[:, :, 0])
    torch.testing.assert_close(gray, desc, atol=1e-4, rtol=0)   # grey RGB == grayscale


def test_deterministic(xfeat):
    img = _texture(384, 512, seed=1)
    a, b = xfeat(img), xfeat(img.copy())
    assert torch.equal(a, b)


def test_shifted_crop_descriptors_match(xfeat):
    base = _texture(416, 560, seed=2)
    a = xfeat(base[8:392, 0:512])     # origin at base (0, 8)
    b = xfeat(base[0:384, 16:528])    # origin at base (16, 0)
    d, h, w = a.shape
    # b's cell (i, j) shows the same base pixels as a's cell (i - 1, j + 2).
    ii, jj = np.meshgrid(np.arange(2, h - 2), np.arange(2, w - 4), indexing='ij')
    sim = b[:, 2:h - 2, 2:w - 4].reshape(d, -1).T @ a.reshape(d, -1)
    target = ((ii - 1) * w + (jj + 2)).reshape(-1)
    accuracy = (sim.argmax(1).numpy() == target).mean()
    assert accuracy > 0.9
    # and unrelated content does not look alike
    other = xfeat(_texture(384, 512, seed=3))
    assert (other.reshape(d, -1).T @ a.reshape(d, -1)).max(1).values.mean() < \
        sim.max(1).values.mean() - 0.1


def test_descriptor_branch_equals_the_full_network(xfeat):
    x, _ = xfeat._prepare(_texture(256, 320, seed=5))
    with torch.inference_mode():
        assert torch.equal(xfeat_descriptors(xfeat.net, x), xfeat.net(x)[0])


def test_channel_mean_equals_numpy_mean():
    img = np.random.default_rng(6).integers(0, 256, (37, 53, 3), dtype=np.uint8)
    want = img.astype(np.float32).mean(axis=2)
    got = channel_mean(img)
    assert got.dtype == np.float32 and np.array_equal(got, want)


def test_bf16_descriptors_against_float32(xfeat):
    img = _texture(384, 512, seed=7)
    fast = DescriptorExtractor('xfeat', long_side=512, precision='bf16')
    a = xfeat(img).reshape(64, -1)
    b = fast(img).reshape(64, -1)
    cos = (a * b).sum(0)
    # tolerance: cosine >= 0.99 everywhere, >= 0.999 on average; every cell still finds
    # its own float32 descriptor first
    assert cos.min() >= 0.99 and cos.mean() >= 0.999
    assert torch.equal((b.T @ a).argmax(1), torch.arange(a.shape[1]))
    torch.testing.assert_close(b.norm(dim=0), torch.ones(b.shape[1]))


def test_precision_defaults_float32_for_mapping_and_auto_follows_the_cpu():
    assert DescriptorExtractor('xfeat', long_side=64).bf16 is False
    auto = DescriptorExtractor.from_info(
        {'name': 'xfeat', 'dim': 64, 'stride': 8, 'long_side': 64}, precision='auto')
    assert auto.bf16 is cpu.use_bf16('auto')
    with pytest.raises(ValueError, match='precision'):
        DescriptorExtractor('xfeat', long_side=64, precision='fp16')


def test_from_info_roundtrip(xfeat):
    ext = DescriptorExtractor.from_info(xfeat.info)
    img = _texture(384, 512, seed=4)
    assert ext.info == xfeat.info
    assert torch.equal(ext(img), xfeat(img))
    with pytest.raises(ValueError, match='does not match'):
        DescriptorExtractor.from_info({'name': 'xfeat', 'dim': 256, 'stride': 8,
                                       'long_side': 512})
    with pytest.raises(ValueError, match='lacks'):
        DescriptorExtractor.from_info({'name': 'xfeat'})


def test_superpoint_loads_and_runs(superpoint_weights):
    ext = DescriptorExtractor('superpoint', weights=superpoint_weights, long_side=128)
    desc, size = ext.describe(_texture(96, 128))
    assert size == (128, 96)
    assert desc.shape == (256, 12, 16)
    torch.testing.assert_close(desc.norm(dim=0), torch.ones(12, 16))
    again = DescriptorExtractor.from_info(ext.info, weights=superpoint_weights)
    assert again.info == {'name': 'superpoint', 'dim': 256, 'stride': 8, 'long_side': 128}


def test_weights_errors(tmp_path, superpoint_weights):
    with pytest.raises(ValueError, match='needs a weights file'):
        DescriptorExtractor('superpoint')
    with pytest.raises(FileNotFoundError, match='not found'):
        DescriptorExtractor('superpoint', weights=tmp_path / 'missing.pth')
    garbage = tmp_path / 'garbage.pth'
    garbage.write_bytes(b'not a torch file')
    with pytest.raises(ValueError, match='cannot read'):
        DescriptorExtractor('superpoint', weights=garbage)
    # XFeat parameters do not fit SuperPoint, and vice versa
    with pytest.raises(ValueError, match='does not fit'):
        DescriptorExtractor('superpoint', weights=_xfeat_default_weights())
    with pytest.raises(ValueError, match='does not fit'):
        DescriptorExtractor('xfeat', weights=superpoint_weights)
    with pytest.raises(ValueError, match='unknown backbone'):
        DescriptorExtractor('sift')


def test_bad_images(xfeat):
    with pytest.raises(ValueError, match='uint8'):
        xfeat(np.zeros((64, 64, 3), np.float32))
    with pytest.raises(ValueError, match='shape'):
        xfeat(np.zeros((64, 64, 4), np.uint8))


@pytest.mark.skipif(torch.cuda.is_available(), reason='CUDA is available here')
def test_cuda_request_without_cuda_is_an_error():
    with pytest.raises(ValueError, match='CUDA is not available'):
        DescriptorExtractor(device='cuda')


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason='needs CUDA')
def test_cuda_matches_cpu(xfeat):
    img = _texture(384, 512, seed=5)
    gpu = DescriptorExtractor('xfeat', long_side=512, device='cuda')
    out = gpu(img)
    assert out.device.type == 'cuda'
    assert (out.cpu() * xfeat(img)).sum(0).min() > 0.99
