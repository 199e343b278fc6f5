# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""What :func:`~liteloc_ros.gaussians.rendering.render` returns, whichever backend rasterized."""

from dataclasses import dataclass
from typing import Optional

from torch import Tensor


@dataclass
class RenderInfo:
    """
    What densification and debugging need from one render.

    Arrays are over the M Gaussians that survived culling, in front-to-back depth order
    (gsplat backend: gsplat's packed order).

    :param width: image width W
    :param height: image height H
    :param backend: backend that rasterized
    :param num_gaussians: N, the size of the rendered field
    :param visible_ids: index of each visible Gaussian in the field [M] int64
    :param means2d: projected centres (u, v) in pixels; its ``.grad`` is kept after
        ``backward()`` when the field requires grad [M, 2]
    :param radii: half extents (x, y) in pixels of the box where alpha >= 1/255 [M, 2] int32
    :param depths: camera z of the centres (metres) [M]
    :param conics: inverse 2D covariances (a, b, c) [M, 3]
    :param opacities: sigmoid of the opacity logits [M]
    :param n_isect: number of (tile, Gaussian) intersections composited
    :param tile_size: tile side in pixels
    """

    width: int
    height: int
    backend: str
    num_gaussians: int
    visible_ids: Tensor
    means2d: Tensor
    radii: Tensor
    depths: Tensor
    conics: Tensor
    opacities: Tensor
    n_isect: int
    tile_size: int


@dataclass
class RenderOutput:
    """
    Rendered maps of one view (channel last, as gsplat).

    :param features: L2-normalised blend of the normalised features, zero where nothing is
        hit [H, W, D]
    :param depth: expected camera z, sum w_i z_i / sum w_i, zero where nothing is hit [H, W]
    :param alpha: accumulated opacity sum w_i [H, W]
    :param info: what densification needs
    :param median_depth: camera z of the Gaussian at which the transmittance first falls
        below ``MEDIAN_T`` (0.5), zero where it never does [H, W]; only when asked for
        (``render(..., median_depth=True)``), else None; no gradient
    """

    features: Tensor
    depth: Tensor
    alpha: Tensor
    info: RenderInfo
    median_depth: Optional[Tensor] = None
