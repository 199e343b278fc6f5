# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The tile-rasterization pipeline that the torch and numba backends share.

:func:`render_tiles` projects the Gaussians with the EWA approximation (torch autograd,
vectorised over Gaussians), bins them into screen tiles, composites them front to back with
the backend's rasterizer and normalises the result. A backend supplies its binning and
rasterizer (a backend's no-autograd path, such as the numba backend's, is its own).
"""

import math
from typing import Callable, Dict, Tuple

import torch
from torch import Tensor
import torch.nn.functional as F

from .gaussian_field import GaussianField
from .render_types import RenderInfo, RenderOutput
from ..geometry import quat_to_rotmat

#: (means2d, ext, width, height, tile_size) -> (isect ids [I], tile offsets [T + 1])
BinTiles = Callable[[Tensor, Tensor, int, int, int], Tuple[Tensor, Tensor]]
#: (means2d, conics, opac, colors, isect ids, offsets, width, height, tile_size) -> [H, W, C]
Rasterize = Callable[..., Tensor]


def _precull(p_cam: Tensor, log_scales: Tensor, intr: Tuple[float, float, float, float],
             width: int, height: int, near: float, far: float) -> Tensor:
    """
    Cheap conservative frustum test on bounding spheres, before the EWA projection.

    A Gaussian is kept when its centre lies between the near and far planes and a sphere of
    twice its alpha-support radius (sqrt(2 ln 255) ~ 3.33 sigma of its largest axis) touches
    the pyramid through the image borders.

    :return: keep mask [N]
    """
    fx, fy, cx, cy = intr
    x, y, z = p_cam.unbind(-1)
    r = 2.0 * math.sqrt(2.0 * math.log(255.0)) * torch.exp(log_scales.max(dim=-1).values)
    keep = (z > near) & (z < far)
    for a, b, c in ((fx, 0.0, cx), (-fx, 0.0, width - cx), (0.0, fy, cy), (0.0, -fy, height - cy)):
        keep &= (a * x + b * y + c * z) >= -r * math.sqrt(a * a + b * b + c * c)
    return keep


def project(field: GaussianField, K: Tensor, T_cw: Tensor, width: int, height: int,
            near: float, far: float, eps2d: float) -> Dict[str, Tensor]:
    """
    Cull and EWA-project a field into one view (autograd for all Gaussian parameters).

    :param field: Gaussians (N)
    :param K: intrinsics [3, 3]
    :param T_cw: world-to-camera transform [4, 4]
    :param width: image width W
    :param height: image height H
    :param near: near plane (camera z, metres)
    :param far: far plane (camera z, metres)
    :param eps2d: low-pass dilation of the 2D covariances (pixels^2)
    :return: dict of the M visible Gaussians in depth order: ids, means2d [M, 2],
        conics [M, 3], opac [M], depths [M], ext [M, 2] (the half extents of the
        alpha >= 1/255 ellipse, detached)
    """
    fx, fy, cx, cy = (float(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    R, t = T_cw[:3, :3], T_cw[:3, 3]
    with torch.no_grad():
        keep = _precull(field.means.detach() @ R.detach().T + t.detach(),
                        field.log_scales.detach(), (fx, fy, cx, cy), width, height, near, far)
        ids = torch.nonzero(keep, as_tuple=False).reshape(-1)
    p = field.means[ids] @ R.T + t
    x, y, z = p.unbind(-1)
    # Jacobian of the pinhole projection, with gsplat's clamp of x/z and y/z to 1.3x the
    # field of view so that Gaussians far outside the image do not blow up.
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    tx = z * torch.clamp(x / z, -(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x)
    ty = z * torch.clamp(y / z, -(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y)
    # cov2d = J W W^T J^T with W = R Rq diag(s) [M, 3, 3] and the two rows of the Jacobian
    # J = [[fx/z, 0, -fx tx/z^2], [0, fy/z, -fy ty/z^2]], written out row by row: batched
    # 2x3 and 3x3 products cost more in autograd than the elementwise arithmetic
    W = torch.matmul(R, quat_to_rotmat(field.quats[ids])) \
        * torch.exp(field.log_scales[ids])[:, None, :]
    iz = 1.0 / z
    b0 = (fx * iz)[:, None] * W[:, 0] - (fx * tx * iz * iz)[:, None] * W[:, 2]     # [M, 3]
    b1 = (fy * iz)[:, None] * W[:, 1] - (fy * ty * iz * iz)[:, None] * W[:, 2]
    cxx, cxy, cyy = (b0 * b0).sum(-1) + eps2d, (b0 * b1).sum(-1), (b1 * b1).sum(-1) + eps2d
    det = cxx * cyy - cxy * cxy
    conics = torch.stack([cyy / det, -cxy / det, cxx / det], dim=-1)
    means2d = torch.stack([fx * x / z + cx, fy * y / z + cy], dim=-1)
    opac = torch.sigmoid(field.opacity_logits[ids])
    with torch.no_grad():
        # alpha = o exp(-power) >= 1/255 inside the ellipse d^T conic d <= 2 ln(255 o), whose
        # bounding box has half extents sqrt(2 ln(255 o) cov_xx), sqrt(... cov_yy).
        thr = 2.0 * torch.log((255.0 * opac).clamp_min(1e-30))
        ex = torch.sqrt(thr.clamp_min(0) * cxx) * (1 + 1e-5) + 1e-5
        ey = torch.sqrt(thr.clamp_min(0) * cyy) * (1 + 1e-5) + 1e-5
        u, v = means2d[:, 0], means2d[:, 1]
        vis = ((thr > 0) & (det > 0) & torch.isfinite(u) & torch.isfinite(v)
               & (u + ex >= 0.5) & (u - ex <= width - 0.5)
               & (v + ey >= 0.5) & (v - ey <= height - 0.5))
        sel = torch.nonzero(vis, as_tuple=False).reshape(-1)
        sel = sel[torch.argsort(z.detach()[sel], stable=True)]
    return {'ids': ids[sel], 'means2d': means2d[sel], 'conics': conics[sel],
            'opac': opac[sel], 'depths': z[sel],
            'ext': torch.stack([ex, ey], -1)[sel].detach()}


class _GatherNormalize(torch.autograd.Function):
    """
    ``F.normalize(features[ids], dim=-1)`` for distinct ``ids``, with a fused backward.

    The same values and gradient as the two autograd steps, in about a third of their passes
    over the [M, D] block: the normalisation's gradient ``(g - y (y . g)) / |x|`` in one
    expression and the scatter back to [N, D] as a copy (the ids are distinct).
    """

    @staticmethod
    def forward(ctx, features: Tensor, ids: Tensor) -> Tensor:
        x = features[ids]
        norm = x.norm(dim=-1, keepdim=True)
        inv = 1.0 / norm.clamp_min(1e-12)
        y = x * inv
        ctx.save_for_backward(y, inv, norm >= 1e-12, ids)
        ctx.num = features.shape[0]
        return y

    @staticmethod
    def backward(ctx, grad: Tensor):
        y, inv, unclamped, ids = ctx.saved_tensors
        # below the clamp the norm is a constant, so only the 1 / eps scaling is left
        dot = ((y * grad).sum(-1, keepdim=True) * unclamped).to(grad.dtype)
        gx = (grad - y * dot) * inv
        out = grad.new_zeros((ctx.num, grad.shape[1]))
        return out.index_copy_(0, ids, gx), None


def blend_colors(features: Tensor, ids: Tensor, depths: Tensor) -> Tensor:
    """
    Channels to composite: normalised features, depth and one (autograd).

    :param features: raw features of the whole field [N, D]
    :param ids: visible Gaussians, distinct [M]
    :param depths: their camera z [M]
    :return: [M, D + 2]
    """
    return torch.cat([_GatherNormalize.apply(features, ids), depths[:, None],
                      torch.ones_like(depths)[:, None]], -1)


def finish(out: Tensor, d: int) -> Tuple[Tensor, Tensor, Tensor]:
    """
    Split a composite into normalised features, expected depth and alpha (autograd).

    :param out: composited channels [H, W, D + 2]
    :param d: feature dimension D
    :return: (features [H, W, D], depth [H, W], alpha [H, W])
    """
    alpha = out[..., d + 1]
    hit = alpha > 0
    depth = torch.where(hit, out[..., d] / torch.where(hit, alpha, torch.ones_like(alpha)),
                        torch.zeros_like(alpha))
    return F.normalize(out[..., :d], dim=-1), depth, alpha


def _empty_output(field: GaussianField, width: int, height: int, backend: str,
                  tile_size: int) -> RenderOutput:
    """Render of a view where no Gaussian is visible (still connected to the graph)."""
    zero = (field.features.sum() + field.means.sum() + field.quats.sum()
            + field.log_scales.sum() + field.opacity_logits.sum()) * 0.0
    like = field.features
    feats = like.new_zeros(height, width, field.dim) + zero
    img = like.new_zeros(height, width) + zero
    empty = like.new_zeros(0)
    info = RenderInfo(width, height, backend, field.num, empty.long(), like.new_zeros(0, 2),
                      like.new_zeros(0, 2).int(), empty, like.new_zeros(0, 3), empty, 0,
                      tile_size)
    return RenderOutput(feats, img, img.clone(), info)


def render_tiles(field: GaussianField, K: Tensor, T_cw: Tensor, width: int, height: int,
                 near: float, far: float, eps2d: float, tile_size: int, backend: str, *,
                 bin_tiles: BinTiles, rasterize: Rasterize) -> RenderOutput:
    """
    Render one view through the tile pipeline with a backend's binning and rasterizer.

    :param field: the Gaussians (N, D)
    :param K: intrinsics [3, 3], the field's device and dtype
    :param T_cw: world-to-camera transform [4, 4], the field's device and dtype
    :param width: image width W
    :param height: image height H
    :param near: near plane (camera z, metres)
    :param far: far plane (camera z, metres)
    :param eps2d: low-pass dilation of the 2D covariances (pixels^2)
    :param tile_size: tile side in pixels
    :param backend: backend name recorded in :class:`RenderInfo`
    :param bin_tiles: the backend's binning (same contract as the torch backend's)
    :param rasterize: the backend's compositing, an autograd function
    :return: the render
    """
    proj = project(field, K, T_cw, width, height, near, far, eps2d)
    if proj['ids'].shape[0] == 0:
        return _empty_output(field, width, height, backend, tile_size)
    means2d = proj['means2d']
    if means2d.requires_grad:
        means2d.retain_grad()
    isect_ids, offsets = bin_tiles(means2d, proj['ext'], width, height, tile_size)
    colors = blend_colors(field.features, proj['ids'], proj['depths'])
    out = rasterize(means2d, proj['conics'], proj['opac'], colors, isect_ids, offsets,
                    width, height, tile_size)
    feats, depth, alpha = finish(out, field.dim)
    info = RenderInfo(width, height, backend, field.num, proj['ids'], means2d,
                      torch.ceil(proj['ext']).int(), proj['depths'].detach(),
                      proj['conics'].detach(), proj['opac'].detach(), int(isect_ids.shape[0]),
                      tile_size)
    return RenderOutput(feats, depth, alpha, info)
