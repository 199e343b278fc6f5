# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Device-agnostic tile rasterizer in plain torch, with a hand-written backward.

Private backend of :mod:`liteloc_ros.gaussians.rendering` (:func:`render_view`). Tiles are
processed in chunks, each chunk padded to its longest tile list; tiles are grouped by list
length so that padding stays small. Nothing of size [pixels x Gaussians] is kept between forward
and backward: the backward recomputes the alphas of a chunk and applies the analytic gradient of
front-to-back compositing.
"""

from typing import Iterator, Tuple

import torch
from torch import Tensor

from ._tile_pipeline import render_tiles
from .constants import ALPHA_MAX, ALPHA_MIN, MEDIAN_T, T_MIN
from .gaussian_field import GaussianField
from .render_types import RenderInfo, RenderOutput

# Upper bound on the elements of one [tiles, pixels, K] chunk (memory vs kernel launches).
_CHUNK_ELEMS = 1 << 22


def _chunks(counts: Tensor, pix: int) -> Iterator[Tuple[Tensor, int]]:
    """
    Yield groups of non-empty tiles with similar list lengths.

    :param counts: number of intersections per tile [T]
    :param pix: pixels per tile
    :return: iterator of (tile ids [Tc], padded list length K)
    """
    order = torch.argsort(counts)
    sc = counts[order].tolist()
    start = next((i for i, c in enumerate(sc) if c > 0), len(sc))
    while start < len(sc):
        end = start + 1
        while end < len(sc) and (end - start + 1) * pix * sc[end] <= _CHUNK_ELEMS:
            end += 1
        yield order[start:end], int(sc[end - 1])
        start = end


def _tile_pixels(tiles: Tensor, tiles_x: int, ts: int, dtype: torch.dtype) -> Tensor:
    """
    Continuous pixel-centre coordinates of every pixel of some tiles.

    :return: (u, v) [Tc, P, 2]
    """
    r = torch.arange(ts, device=tiles.device)
    v = (tiles // tiles_x)[:, None, None] * ts + r[None, :, None]
    u = (tiles % tiles_x)[:, None, None] * ts + r[None, None, :]
    uv = torch.stack(torch.broadcast_tensors(u, v), dim=-1).reshape(tiles.shape[0], ts * ts, 2)
    return uv.to(dtype) + 0.5


def _gather_lists(tiles: Tensor, k: int, offsets: Tensor, isect_ids: Tensor) -> Tuple[Tensor,
                                                                                      Tensor]:
    """
    Pad the Gaussian lists of some tiles to a common length.

    :return: (Gaussian ids [Tc, K] with 0 where padded, validity mask [Tc, K])
    """
    start = offsets[tiles]
    count = offsets[tiles + 1] - start
    j = torch.arange(k, device=tiles.device)
    valid = j[None, :] < count[:, None]
    pos = torch.where(valid, start[:, None] + j[None, :],
                      torch.zeros_like(valid, dtype=torch.long))
    return isect_ids[pos], valid


def _alphas(uv: Tensor, means2d: Tensor, conics: Tensor, opac: Tensor, valid: Tensor):
    """
    Alphas of every (pixel, list entry) of a chunk and the quantities the backward reuses.

    :return: (alpha [Tc, P, K], used mask, unclamped mask, dx, dy, power)
    """
    d = uv[:, :, None, :] - means2d[:, None, :, :]
    dx, dy = d[..., 0], d[..., 1]
    a, b, c = conics[:, None, :, 0], conics[:, None, :, 1], conics[:, None, :, 2]
    power = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    raw = opac[:, None, :] * torch.exp(-power)
    used = (raw >= ALPHA_MIN) & (power >= 0) & valid[:, None, :]
    free = used & (raw <= ALPHA_MAX)
    alpha = torch.where(used, raw.clamp(max=ALPHA_MAX), torch.zeros_like(raw))
    return alpha, used, free, dx, dy, power


def _tile_alphas(means2d: Tensor, conics: Tensor, opac: Tensor, isect_ids: Tensor,
                 offsets: Tensor, tiles_x: int, ts: int) -> Iterator[Tuple[Tensor, Tensor, tuple]]:
    """
    Walk the non-empty tiles in chunks (:func:`_chunks`) with the alphas of each chunk.

    :return: iterator of (tile ids [Tc], Gaussian ids [Tc, K], the :func:`_alphas` tuple)
    """
    counts = offsets[1:] - offsets[:-1]
    for tiles, k in _chunks(counts, ts * ts):
        gid, valid = _gather_lists(tiles, k, offsets, isect_ids)
        uv = _tile_pixels(tiles, tiles_x, ts, means2d.dtype)
        yield tiles, gid, _alphas(uv, means2d[gid], conics[gid], opac[gid], valid)


def _weights(alpha: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """
    Blending weights with early termination.

    :return: (weights [Tc, P, K], transmittance before each entry, inclusion mask)
    """
    t_incl = torch.cumprod(1.0 - alpha, dim=-1)
    t_excl = torch.cat([torch.ones_like(t_incl[..., :1]), t_incl[..., :-1]], dim=-1)
    keep = t_incl >= T_MIN
    w = torch.where(keep, alpha * t_excl, torch.zeros_like(alpha))
    return w, t_excl, keep


def _to_tiles(img: Tensor, tiles_y: int, tiles_x: int, ts: int) -> Tensor:
    """[H, W, C] image -> [T, P, C] (zero-padded to whole tiles)."""
    h, w, ch = img.shape
    img = torch.nn.functional.pad(img, (0, 0, 0, tiles_x * ts - w, 0, tiles_y * ts - h))
    return img.reshape(tiles_y, ts, tiles_x, ts, ch).permute(0, 2, 1, 3, 4).reshape(
        tiles_y * tiles_x, ts * ts, ch)


def _from_tiles(t: Tensor, tiles_y: int, tiles_x: int, ts: int, h: int, w: int) -> Tensor:
    """[T, P, C] -> [H, W, C] (cropped)."""
    ch = t.shape[-1]
    img = t.reshape(tiles_y, tiles_x, ts, ts, ch).permute(0, 2, 1, 3, 4).reshape(
        tiles_y * ts, tiles_x * ts, ch)
    return img[:h, :w]


class RasterizeTorch(torch.autograd.Function):
    """Front-to-back compositing of binned Gaussians; see :func:`rasterize`."""

    @staticmethod
    def forward(ctx, means2d: Tensor, conics: Tensor, opac: Tensor, colors: Tensor,
                isect_ids: Tensor, offsets: Tensor, width: int, height: int,
                tile_size: int) -> Tensor:
        ts = tile_size
        tiles_x, tiles_y = -(-width // ts), -(-height // ts)
        out = colors.new_zeros(tiles_y * tiles_x, ts * ts, colors.shape[1])
        for tiles, gid, (alpha, *_) in _tile_alphas(means2d, conics, opac, isect_ids, offsets,
                                                    tiles_x, ts):
            w, _, _ = _weights(alpha)
            out[tiles] = torch.bmm(w, colors[gid])
        ctx.save_for_backward(means2d, conics, opac, colors, isect_ids, offsets)
        ctx.dims = (width, height, ts)
        return _from_tiles(out, tiles_y, tiles_x, ts, height, width)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        means2d, conics, opac, colors, isect_ids, offsets = ctx.saved_tensors
        width, height, ts = ctx.dims
        tiles_x, tiles_y = -(-width // ts), -(-height // ts)
        g_tiles = _to_tiles(grad_out.contiguous(), tiles_y, tiles_x, ts)
        d_means = torch.zeros_like(means2d)
        d_conics = torch.zeros_like(conics)
        d_opac = torch.zeros_like(opac)
        d_colors = torch.zeros_like(colors)
        for tiles, gid, (alpha, used, free, dx, dy, _) in _tile_alphas(
                means2d, conics, opac, isect_ids, offsets, tiles_x, ts):
            op = opac[gid]
            w, t_excl, keep = _weights(alpha)
            g = g_tiles[tiles]                                  # [Tc, P, C]
            col = colors[gid]                                   # [Tc, K, C]
            flat = gid.reshape(-1)
            d_colors.index_add_(0, flat, torch.bmm(w.transpose(1, 2), g).reshape(-1, col.shape[2]))
            gc = torch.bmm(g, col.transpose(1, 2))              # [Tc, P, K]
            q = gc * w
            suffix = q.sum(-1, keepdim=True) - torch.cumsum(q, dim=-1)
            d_alpha = torch.where(keep & free, gc * t_excl - suffix / (1.0 - alpha),
                                  torch.zeros_like(alpha))
            # alpha = opac * exp(-power): d alpha / d opac = alpha / opac, d / d power = -alpha
            d_op = (d_alpha * alpha).sum(1) / op.clamp_min(torch.finfo(op.dtype).tiny)
            d_pow = -d_alpha * alpha
            a, b, c = (conics[gid][:, None, :, i] for i in range(3))
            d_mx = -(d_pow * (a * dx + b * dy)).sum(1)
            d_my = -(d_pow * (b * dx + c * dy)).sum(1)
            d_con = torch.stack([(0.5 * d_pow * dx * dx).sum(1), (d_pow * dx * dy).sum(1),
                                 (0.5 * d_pow * dy * dy).sum(1)], dim=-1)
            d_means.index_add_(0, flat, torch.stack([d_mx, d_my], -1).reshape(-1, 2))
            d_conics.index_add_(0, flat, d_con.reshape(-1, 3))
            d_opac.index_add_(0, flat, d_op.reshape(-1))
        return d_means, d_conics, d_opac, d_colors, None, None, None, None, None


def rasterize(means2d: Tensor, conics: Tensor, opac: Tensor, colors: Tensor,
              isect_ids: Tensor, offsets: Tensor, width: int, height: int,
              tile_size: int) -> Tensor:
    """
    Composite binned, depth-sorted Gaussians front to back.

    :param means2d: projected centres (u, v) in pixels [M, 2]
    :param conics: inverse 2D covariances (a, b, c), power = a dx^2 / 2 + b dx dy + c dy^2 / 2
        [M, 3]
    :param opac: opacities in (0, 1) [M]
    :param colors: channels to blend [M, C]
    :param isect_ids: Gaussian id of every tile intersection, sorted by tile then depth [I]
    :param offsets: start of each tile's run in ``isect_ids`` [T + 1]
    :param width: image width W
    :param height: image height H
    :param tile_size: tile side in pixels
    :return: sum_i c_i alpha_i T_i per pixel [H, W, C]
    """
    return RasterizeTorch.apply(means2d, conics, opac, colors, isect_ids, offsets,
                                width, height, tile_size)


def bin_tiles(means2d: Tensor, ext: Tensor, width: int, height: int,
              tile_size: int) -> Tuple[Tensor, Tensor]:
    """
    Intersections of depth-sorted Gaussians with screen tiles.

    :param means2d: projected centres, in depth order [M, 2]
    :param ext: half extents (x, y) of each Gaussian's support in pixels [M, 2]
    :param width: image width W
    :param height: image height H
    :param tile_size: tile side in pixels
    :return: (Gaussian id of every intersection, sorted by tile and then depth [I] int64,
        start of each tile's run [T + 1] int64)
    """
    dev = means2d.device
    tiles_x, tiles_y = -(-width // tile_size), -(-height // tile_size)
    n_tiles = tiles_x * tiles_y
    m = means2d.detach()
    # pixel j is covered when |j + 0.5 - u| <= ex
    j0 = torch.ceil(m[:, 0] - ext[:, 0] - 0.5).clamp(0, width - 1).long() // tile_size
    j1 = torch.floor(m[:, 0] + ext[:, 0] - 0.5).clamp(0, width - 1).long() // tile_size
    i0 = torch.ceil(m[:, 1] - ext[:, 1] - 0.5).clamp(0, height - 1).long() // tile_size
    i1 = torch.floor(m[:, 1] + ext[:, 1] - 0.5).clamp(0, height - 1).long() // tile_size
    nx, ny = j1 - j0 + 1, i1 - i0 + 1
    counts = nx * ny
    gid = torch.repeat_interleave(torch.arange(m.shape[0], device=dev), counts)
    start = torch.cumsum(counts, 0) - counts
    local = torch.arange(gid.shape[0], device=dev) - start[gid]
    tile = (i0[gid] + local // nx[gid]) * tiles_x + j0[gid] + local % nx[gid]
    tile, perm = torch.sort(tile, stable=True)
    offsets = torch.zeros(n_tiles + 1, dtype=torch.long, device=dev)
    offsets[1:] = torch.cumsum(torch.bincount(tile, minlength=n_tiles), 0)
    return gid[perm], offsets


@torch.no_grad()
def median_depth(info: RenderInfo, tile_size: int, in_depth_order: bool = True) -> Tensor:
    """
    Median depth of a render from its visible Gaussians (the reference of every backend).

    Binning with the integer half extents of ``info.radii`` (at least the exact ones) only adds
    Gaussians to tiles where their alpha test fails, so the result is that of the render.

    :param info: the render's visible Gaussians
    :param tile_size: tile side in pixels
    :param in_depth_order: whether ``info`` lists them front to back (False: sort them first,
        equal depths in the given order)
    :return: camera z of the Gaussian at which each pixel's transmittance first falls below
        ``MEDIAN_T``, zero where it never does [H, W]
    """
    width, height, ts = info.width, info.height, tile_size
    tiles_x, tiles_y = -(-width // ts), -(-height // ts)
    out = info.depths.new_zeros(tiles_y * tiles_x, ts * ts, 1)
    if info.visible_ids.shape[0] == 0:
        return out.new_zeros(height, width)
    order = slice(None) if in_depth_order else torch.sort(info.depths, stable=True).indices
    means2d, conics, opac = info.means2d.detach()[order], info.conics[order], \
        info.opacities[order]
    depths = info.depths[order]
    isect_ids, offsets = bin_tiles(means2d, info.radii[order].to(means2d.dtype), width, height,
                                   ts)
    for tiles, gid, (alpha, *_) in _tile_alphas(means2d, conics, opac, isect_ids, offsets,
                                                tiles_x, ts):
        _, t_excl, keep = _weights(alpha)
        t_incl = t_excl * (1.0 - alpha)
        cross = keep & (t_excl >= MEDIAN_T) & (t_incl < MEDIAN_T)
        z = depths[gid][:, None, :].expand_as(alpha)
        out[tiles] = torch.where(cross, z, torch.zeros_like(z)).sum(-1, keepdim=True)
    return _from_tiles(out, tiles_y, tiles_x, ts, height, width)[..., 0]


def render_view(field: GaussianField, K: Tensor, T_cw: Tensor, width: int, height: int,
                near: float, far: float, eps2d: float, tile_size: int,
                median: bool = False) -> RenderOutput:
    """
    Render one view: the contract every backend module shares (checked by ``render``).

    :param field: the Gaussians (N, D), on any device
    :param K: intrinsics [3, 3], the field's device and dtype
    :param T_cw: world-to-camera transform [4, 4], the field's device and dtype
    :param width: image width W
    :param height: image height H
    :param near: near plane (camera z, metres)
    :param far: far plane (camera z, metres)
    :param eps2d: low-pass dilation of the 2D covariances (pixels^2)
    :param tile_size: tile side in pixels
    :param median: also composite the median depth (:func:`median_depth`)
    :return: the render, as :func:`liteloc_ros.gaussians.rendering.render` documents it
    """
    out = render_tiles(field, K, T_cw, width, height, near, far, eps2d, tile_size, 'torch',
                       bin_tiles=bin_tiles, rasterize=rasterize)
    if median:
        out.median_depth = median_depth(out.info, tile_size)
    return out
