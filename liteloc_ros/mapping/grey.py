# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
A training-only grey-level term of the field (``TrainConf.grey_weight``).

Each Gaussian carries one grey level during training, held as an angle in two extra feature
channels, ``g -> r (cos(g pi / 2), sin(g pi / 2))``: the renderer normalises every
Gaussian's feature vector and the blend, so a 2-channel render of those channels is the unit
vector of the blended angles, and its angle decodes to the rendered grey level with the
renderer as it is (no separate colour path). The term, ``0.8 L1 + 0.2 (1 - SSIM)`` against
the undistorted grey image at ``grey_scale`` x the descriptor grid, pulls the Gaussians onto
the image's edges, which a 1/8 descriptor render cannot see. The channels are dropped before
the field is saved: the map stays colour-free and its size does not change.
"""

import math
from typing import Tuple

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ..camera import Camera
from ..datasets import Frame, read_image
from ..gaussians.gaussian_field import GaussianField

#: Feature channels of the grey level during training.
GREY_CHANNELS = 2
#: Radius of the initial grey channels: small against the descriptor channels' norms, so
#: Adam's feature steps turn the angle quickly (the renderer normalises the radius away).
INIT_RADIUS = 0.1
#: Weights of the L1 and the SSIM parts of the term (3DGS's photometric loss).
L1_WEIGHT, SSIM_WEIGHT = 0.8, 0.2
_SSIM_C1, _SSIM_C2 = 0.01 ** 2, 0.03 ** 2


def encode(grey: torch.Tensor, radius: float = 1.0) -> torch.Tensor:
    """Encode grey levels in [0, 1] ``[...]`` as 2-channel angles ``[..., 2]``."""
    a = grey.clamp(0.0, 1.0) * (math.pi / 2)
    return torch.stack([torch.cos(a), torch.sin(a)], dim=-1) * radius


def decode(channels: torch.Tensor) -> torch.Tensor:
    """Decode a rendered 2-channel encoding ``[..., 2]`` to grey levels in [0, 1] ``[...]``."""
    a = torch.atan2(channels[..., 1], channels[..., 0].clamp_min(1e-6))
    return (a / (math.pi / 2)).clamp(0.0, 1.0)


def with_grey(field: GaussianField) -> GaussianField:
    """Return the field with mid-grey channels appended to its features (for training)."""
    g = encode(torch.full((field.num,), 0.5, dtype=field.features.dtype), INIT_RADIUS)
    return GaussianField(field.means, field.quats, field.log_scales, field.opacity_logits,
                         torch.cat([field.features, g.to(field.features.device)], dim=1))


def split(field: GaussianField, dim: int) -> Tuple[GaussianField, GaussianField]:
    """
    Split a training field with grey channels into ``(descriptor field, grey field)``.

    Both share the geometry tensors (gradients of either reach them); ``dim`` is the
    descriptor dimension.
    """
    geo = (field.means, field.quats, field.log_scales, field.opacity_logits)
    return (GaussianField(*geo, field.features[:, :dim]),
            GaussianField(*geo, field.features[:, dim:dim + GREY_CHANNELS]))


def without_grey(field: GaussianField, dim: int) -> GaussianField:
    """Return the field with only its ``dim`` descriptor channels (what the map stores)."""
    if field.dim == dim:
        return field
    return split(field, dim)[0]


def grey_target(frame: Frame, cam: Camera) -> torch.Tensor:
    """
    Read the frame's undistorted grey image at the size of ``cam``: ``[h, w]`` float16 in [0, 1].

    Area-averaged like the descriptor network's resized input.
    """
    img = frame.camera.undistort_image(read_image(frame.image_path))
    grey = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    small = cv2.resize(grey, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(small.astype(np.float32) / 255.0).half()


def ssim(a: torch.Tensor, b: torch.Tensor, window: int = 7) -> torch.Tensor:
    """Mean structural similarity of two grey images ``[h, w]`` (box window, reflected edges)."""
    x = torch.stack([a, b, a * a, b * b, a * b])[:, None]
    pad = window // 2
    m = F.avg_pool2d(F.pad(x, (pad,) * 4, mode='reflect'), window, stride=1)[:, 0]
    mu_a, mu_b = m[0], m[1]
    var_a, var_b = m[2] - mu_a ** 2, m[3] - mu_b ** 2
    cov = m[4] - mu_a * mu_b
    s = ((2 * mu_a * mu_b + _SSIM_C1) * (2 * cov + _SSIM_C2)
         / ((mu_a ** 2 + mu_b ** 2 + _SSIM_C1) * (var_a + var_b + _SSIM_C2)))
    return s.mean()


def grey_loss(rendered: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``0.8 L1 + 0.2 (1 - SSIM)`` of a rendered 2-channel map ``[h, w, 2]`` and a grey image."""
    g = decode(rendered)
    t = target.to(g.device, g.dtype)
    return L1_WEIGHT * (g - t).abs().mean() + SSIM_WEIGHT * (1.0 - ssim(g, t))
