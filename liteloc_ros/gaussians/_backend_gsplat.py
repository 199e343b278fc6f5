# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
gsplat backend: the :func:`render_view` contract of the tile backends, on CUDA, via gsplat.

Imported by :mod:`liteloc_ros.gaussians.rendering` only when ``backend='gsplat'`` (or ``'auto'`` on
a CUDA device with gsplat installed). gsplat bounds Gaussians by 3 sigma instead of the exact
alpha >= 1/255 box of the CPU backends, and its ``RenderInfo`` arrays are in gsplat's packed
order rather than depth order. The median depth, which gsplat does not composite, comes from
the torch reference (:func:`._backend_torch.median_depth`) over gsplat's projected Gaussians
in depth order, binned by gsplat's radii. Not exercised by the CPU test suite (gsplat needs
CUDA).
"""

from torch import Tensor
import torch.nn.functional as F

from ._backend_torch import median_depth
from .constants import ALPHA_MIN
from .gaussian_field import GaussianField
from .render_types import RenderInfo, RenderOutput


def render_view(field: GaussianField, K: Tensor, T_cw: Tensor, width: int, height: int,
                near: float, far: float, eps2d: float, tile_size: int,
                median: bool = False) -> RenderOutput:
    """
    Render with ``gsplat.rasterization`` (packed mode, expected depth).

    :param field: the Gaussians, CUDA tensors
    :param K: intrinsics [3, 3]
    :param T_cw: world-to-camera transform [4, 4]
    :param width: image width W
    :param height: image height H
    :param near: near plane
    :param far: far plane
    :param eps2d: low-pass dilation of the 2D covariances (pixels^2)
    :param tile_size: tile side in pixels
    :param median: also return the median depth (see the module doc)
    :return: :class:`~liteloc_ros.gaussians.render_types.RenderOutput`
    """
    from gsplat import rasterization  # optional dependency: this module imports without it

    d = field.dim
    colors, alphas, meta = rasterization(
        field.means, field.quats, field.log_scales.exp(), field.opacity_logits.sigmoid(),
        F.normalize(field.features, dim=-1), T_cw[None], K[None], width, height,
        near_plane=near, far_plane=far, eps2d=eps2d, packed=True, tile_size=tile_size,
        render_mode='RGB+ED')
    out, alpha = colors[0], alphas[0, ..., 0]
    means2d = meta['means2d']
    if means2d.requires_grad:
        means2d.retain_grad()
    radii = meta['radii']
    if radii.dim() == 1:
        radii = radii[:, None].expand(-1, 2)
    depth = out[..., d].where(alpha >= ALPHA_MIN, out.new_zeros(()))
    info = RenderInfo(width, height, 'gsplat', field.num, meta['gaussian_ids'].long(),
                      means2d, radii.int(), meta['depths'].detach(), meta['conics'].detach(),
                      meta['opacities'].detach(), int(meta['isect_ids'].numel()),
                      int(meta['tile_size']))
    result = RenderOutput(F.normalize(out[..., :d], dim=-1), depth, alpha, info)
    if median:
        result.median_depth = median_depth(info, tile_size, in_depth_order=False)
    return result
