# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The dense stage's renders and resolutions: :class:`DenseGrid` and :class:`DenseView`.

A :class:`DenseView` is what the matching uses of one render (features, opacity, the lifting
depth) and can say how its content moves seen from another pose, or be warped there, which is
how tracking and the dense iterations avoid renders that would change nothing.
"""

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from ..camera import Camera
from ..gaussians.render_types import RenderOutput


def lifting_depth(out: RenderOutput, mode: str) -> torch.Tensor:
    """
    Return the depth of a render that lifts dense matches (``dense.lift_depth``).

    :param out: a render, with its median depth when ``mode`` is ``'median'``
    :param mode: ``'expected'`` or ``'median'`` (:class:`DenseConf`)
    :return: ``[H, W]`` metres, 0 where nothing is hit (and, for the median depth, where the
        transmittance stays above 0.5)
    """
    return out.median_depth if mode == 'median' else out.depth


def cell_centres(idx: torch.Tensor, w: int) -> torch.Tensor:
    """Pixel centres ``[M, 2]`` of flat grid indices in a grid ``w`` cells wide."""
    rows = torch.div(idx, w, rounding_mode='floor')
    return torch.stack([(idx - rows * w).float() + 0.5, rows.float() + 0.5], dim=1)


def cell_texture(image: np.ndarray, grid: Tuple[int, int]) -> torch.Tensor:
    """
    Return the standard deviation of the grey levels (0-255) in each cell of an image's grid.

    The query side's counterpart of a render's opacity: a flat cell carries no position.

    :param image: RGB ``[H, W, 3]`` uint8 image (the working image, as described)
    :param grid: ``(h, w)`` cells, each ``H / h x W / w`` pixels
    :return: ``[h, w]`` float32
    """
    grey = torch.from_numpy(np.ascontiguousarray(image)).float().mean(dim=2)[None, None]
    mean = F.adaptive_avg_pool2d(grey, grid)[0, 0]
    mean_sq = F.adaptive_avg_pool2d(grey * grey, grid)[0, 0]
    return (mean_sq - mean * mean).clamp_min(0.0).sqrt()


def textured_cells(texture: Optional[torch.Tensor], min_texture: float
                   ) -> Optional[torch.Tensor]:
    """
    Return the cells of a query that may be matched: ``[h, w]`` bool (None: every cell).

    :param texture: the query's :func:`cell_texture` (None: unknown)
    :param min_texture: ``dense.min_texture`` (0: every cell)
    """
    return None if texture is None or min_texture <= 0 else texture >= min_texture


@dataclass
class DenseGrid:
    """
    Resolutions of the dense stage for one working camera.

    The fine level is either the working resolution (``dense.fine.full_res``) or the render
    resolution, ``1 / r`` of the working image: the query's fine map is its 1/8 map bilinearly
    upsampled to that size (STDLoc upsamples to full resolution), the fine windows are
    ``stride / f`` pixels wide, and fine pixels map back to working pixels by the factor ``f``
    (a fine pixel centre ``(j + 0.5)`` is the centre of an ``f x f`` working block).

    :param h: coarse grid rows (descriptor map)
    :param w: coarse grid columns
    :param r: render downsampling of the working image
    :param f: fine level downsampling of the working image (1 or ``r``)
    :param window: fine window size in fine pixels
    :param cam_render: camera of the renders
    """

    h: int
    w: int
    r: int
    f: int
    window: int
    cam_render: Camera

    @classmethod
    def of(cls, cam_w: Camera, stride: int, render_downsample: int,
           full_res: bool) -> 'DenseGrid':
        """Grid of the working camera ``cam_w`` with descriptor ``stride``."""
        s, r = stride, render_downsample
        h, w = cam_w.height // s, cam_w.width // s
        f = 1 if full_res else r
        return cls(h, w, r, f, s // f, cam_w.scaled(w * s // r, h * s // r))


@dataclass
class DenseView:
    """
    A dense-stage render: what the matching uses of it, reusable while the camera is the same.

    :param T_cw: the world-to-camera pose rendered (4x4)
    :param camera: the render's pinhole camera (``1 / dense.render_downsample`` of the
        working camera)
    :param features: rendered features, channel last ``[H, W, D]`` float32
    :param alpha: accumulated opacity ``[H, W]`` float32
    :param depth: rendered depth that lifts matches (``dense.lift_depth``) ``[H, W]``
        (metres, 0 where nothing is hit)
    """

    T_cw: np.ndarray
    camera: Camera
    features: torch.Tensor
    alpha: torch.Tensor
    depth: torch.Tensor

    def _surface_motion(self, T_cw: np.ndarray, stride: int) -> Optional[np.ndarray]:
        """
        Image displacement of the rendered surface points when seen from ``T_cw`` instead.

        :param T_cw: the other world-to-camera pose (4x4)
        :param stride: sample the depth at the centres of cells of ``stride`` render pixels
        :return: rendered position minus position seen ``[N, 2]`` (render pixels, u then v),
            None when fewer than 10 rendered points are usable (in front of both cameras)
        """
        depth = self.depth.detach().cpu().numpy()[stride // 2::stride, stride // 2::stride]
        ii, jj = np.nonzero(depth > 0)
        if ii.size < 10:
            return None
        uv = np.stack([jj * stride + stride // 2 + 0.5, ii * stride + stride // 2 + 0.5], 1)
        X = self.camera.unproject(uv, depth[ii, jj])
        D = T_cw @ np.linalg.inv(self.T_cw)
        Y = X @ D[:3, :3].T + D[:3, 3]
        front = Y[:, 2] > 1e-6
        if front.sum() < 10:
            return None
        uv2, _ = self.camera.project(Y[front])
        return uv[front] - uv2

    def image_shift(self, T_cw: np.ndarray, stride: int) -> Tuple[Tuple[int, int], float]:
        """
        Shift of the rendered content when seen from another pose (cells).

        The rendered surface points move, in cells of ``stride`` render pixels, when the
        camera is at ``T_cw`` instead: their median shift (rounded) and the spread around it.

        :param T_cw: the other world-to-camera pose (4x4)
        :param stride: render pixels per cell
        :return: ``((dy, dx), spread)``: the median shift of the rendered surface points (rows,
            columns) and the 90th percentile of their distance to it, in cells; ``((0, 0),
            inf)`` when nothing usable is rendered
        """
        d = self._surface_motion(T_cw, stride)
        if d is None:
            return (0, 0), float('inf')
        med = np.median(d, axis=0)
        spread = float(np.percentile(np.linalg.norm(d - med, axis=1), 90)) / stride
        return (int(np.round(med[1] / stride)), int(np.round(med[0] / stride))), spread

    def warped(self, T_cw: np.ndarray) -> 'DenseView':
        """
        Resample this render as seen from a nearby pose (a backward warp by its depth).

        Each pixel of the new view takes its depth from the same pixel of this one (close for
        sub-pixel to pixel motions away from occlusion edges), is moved into this view and
        samples features, opacity and depth there bilinearly; pixels whose source is outside
        this render get none. It costs a resampling instead of a render.

        :param T_cw: the nearby world-to-camera pose (4x4)
        :return: the warped view at ``T_cw`` (same camera; depth in the new camera)
        """
        H, W = self.depth.shape
        K = self.camera.K
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        depth = self.depth.float()
        vv, uu = torch.meshgrid(torch.arange(H, dtype=torch.float32) + 0.5,
                                torch.arange(W, dtype=torch.float32) + 0.5, indexing='ij')

        def move(u, v, z, T):
            """Pixels with camera depth ``z`` moved by the camera-to-camera motion ``T``."""
            R = torch.as_tensor(T[:3, :3], dtype=torch.float32)
            t = torch.as_tensor(T[:3, 3], dtype=torch.float32)
            X = torch.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1) @ R.T + t
            zc = X[..., 2].clamp_min(1e-6)
            return fx * X[..., 0] / zc + cx, fy * X[..., 1] / zc + cy, X[..., 2]

        valid = depth > 0
        z = torch.where(valid, depth, depth[valid].median() if valid.any() else
                        torch.tensor(1.0))
        su, sv, _ = move(uu, vv, z, self.T_cw @ np.linalg.inv(T_cw))   # new -> this view
        grid = torch.stack([2 * su / W - 1, 2 * sv / H - 1], -1)[None]

        def sample(x):
            return F.grid_sample(x, grid, mode='bilinear', padding_mode='zeros',
                                 align_corners=False)[0]

        feats = sample(self.features.permute(2, 0, 1)[None]).permute(1, 2, 0).contiguous()
        alpha = sample(self.alpha[None, None])[0]
        d_src = sample(depth[None, None])[0]
        _, _, z_new = move(su, sv, d_src, T_cw @ np.linalg.inv(self.T_cw))
        new_depth = torch.where(d_src > 0, z_new, torch.zeros_like(z_new)).to(self.depth.dtype)
        return DenseView(np.array(T_cw, dtype=np.float64), self.camera, feats, alpha, new_depth)

    def shift_px(self, T_cw: np.ndarray, stride: int) -> float:
        """
        How far the rendered content moves when seen from another pose (render pixels).

        A render at ``T_cw`` would differ from this one by about this much, so when it is
        small the render need not be redone.

        :param T_cw: the other world-to-camera pose (4x4)
        :param stride: sample the rendered surface every ``stride`` render pixels
        :return: the 90th percentile of the rendered surface points' displacement (render
            pixels); inf when nothing usable is rendered
        """
        d = self._surface_motion(T_cw, stride)
        if d is None:
            return float('inf')
        return float(np.percentile(np.linalg.norm(d, axis=1), 90))
