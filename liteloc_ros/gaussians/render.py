# Copyright 2026 The liteloc_ros Authors
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""
Differentiable tile rasterizer of colour-free Gaussian feature fields.

:func:`render` projects the Gaussians with the EWA approximation (torch autograd, vectorised
over Gaussians), bins them into screen tiles, sorts them by depth and composites them front to
back in a private backend (:mod:`._raster_numba` on CPU, :mod:`._raster_torch` anywhere, gsplat
on CUDA when installed), each an autograd function with a hand-written backward. Conventions
(OpenCV camera axes, pixel centres at +0.5, wxyz quaternions) are in ``docs/conventions.md``;
the API is summarised in ``docs/renderer.md``.
"""

from dataclasses import dataclass
import logging
import math
from typing import Literal, Optional, Tuple, Union

from . import _backend_torch as _raster_torch
from .gaussian_field import GaussianField
import numpy as np
import torch
from torch import Tensor
import torch.nn.functional as F

logger = logging.getLogger(__name__)

Backend = Literal['auto', 'torch', 'numba', 'gsplat']
ArrayLike = Union[np.ndarray, Tensor]

#: Low-pass dilation added to every 2D covariance (pixels^2), as in 3DGS. A field trained at
#: one resolution and rendered at k times it must be rendered with ``eps2d = EPS2D * k^2`` to
#: give the same (smoother) image: the dilation is part of what training fitted.
EPS2D = 0.3
#: Contributions with alpha below this are skipped (3DGS).
ALPHA_MIN = _raster_torch.ALPHA_MIN
#: Alpha is clamped to this value (3DGS).
ALPHA_MAX = _raster_torch.ALPHA_MAX
#: Compositing of a pixel stops once its transmittance would fall below this (3DGS).
T_MIN = _raster_torch.T_MIN
#: Default tile side (pixels) per backend.
TILE_SIZE = {'torch': 8, 'numba': 16}


@dataclass
class RenderInfo:
    """
    What densification and debugging need from one render.

    Arrays are over the M Gaussians that survived culling, in front-to-back depth order.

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
    """

    features: Tensor
    depth: Tensor
    alpha: Tensor
    info: RenderInfo


def has_numba() -> bool:
    """Whether the numba CPU backend can be used."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def has_gsplat() -> bool:
    """Whether gsplat and a CUDA device are available."""
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except ImportError:
        return False
    return True


def _resolve_backend(backend: str, device: torch.device) -> str:
    """Pick the backend for ``'auto'`` and check that an explicit one can run."""
    if backend == 'auto':
        if device.type == 'cuda' and has_gsplat():
            return 'gsplat'
        if device.type == 'cpu' and has_numba():
            return 'numba'
        return 'torch'
    if backend == 'numba':
        if device.type != 'cpu':
            raise ValueError(f"backend 'numba' needs CPU tensors, got device {device}")
        if not has_numba():
            raise ValueError("backend 'numba' requested but numba is not installed")
    elif backend == 'gsplat':
        if device.type != 'cuda' or not has_gsplat():
            raise ValueError("backend 'gsplat' needs CUDA tensors and gsplat installed")
    elif backend != 'torch':
        raise ValueError(f"unknown backend {backend!r}; use 'auto', 'torch', 'numba' or 'gsplat'")
    return backend


def _as_tensor(x: ArrayLike, shape: Tuple[int, ...], name: str, like: Tensor) -> Tensor:
    """Camera matrix as a tensor on the field's device and dtype (keeps autograd)."""
    t = x if isinstance(x, Tensor) else torch.from_numpy(np.asarray(x, dtype=np.float64))
    t = t.to(device=like.device, dtype=like.dtype)
    if name == 'cam_from_world' and tuple(t.shape) == (3, 4):
        t = torch.cat([t, t.new_tensor([[0.0, 0.0, 0.0, 1.0]])], dim=0)
    if tuple(t.shape) != shape:
        raise ValueError(f'{name} has shape {tuple(t.shape)}, expected {shape}')
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f'{name} contains NaN or inf')
    return t


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """
    Rotation matrices of (w, x, y, z) quaternions, normalised here (differentiable).

    :param quats: quaternions [..., 4]
    :return: rotations [..., 3, 3]
    """
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(q.shape[:-1] + (3, 3))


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
            near: float, far: float, eps2d: float = EPS2D):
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
    zero = torch.zeros_like(z)
    J = torch.stack([fx / z, zero, -fx * tx / (z * z),
                     zero, fy / z, -fy * ty / (z * z)], dim=-1).reshape(-1, 2, 3)
    M = quat_to_rotmat(field.quats[ids]) * torch.exp(field.log_scales[ids])[:, None, :]
    B = J @ (R @ M)                                           # [M, 2, 3]
    cov = B @ B.transpose(1, 2)
    cxx, cxy, cyy = cov[:, 0, 0] + eps2d, cov[:, 0, 1], cov[:, 1, 1] + eps2d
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


def render(field: GaussianField, K: ArrayLike, cam_from_world: ArrayLike, width: int,
           height: int, *, near: float = 0.01, far: float = 1000.0,
           backend: Backend = 'auto', tile_size: Optional[int] = None,
           eps2d: float = EPS2D) -> RenderOutput:
    """
    Render the feature map, expected depth and alpha of a Gaussian field in one view.

    Feature blending is L2-normalised, ``F = norm(sum_i norm(f_i) a_i T_i)``, with
    ``a_i = min(0.99, sigmoid(o_i) exp(-d^T conic_i d / 2))`` (skipped below 1/255) and
    front-to-back compositing that stops when the transmittance would drop below 1e-4, as
    3DGS. Differentiable w.r.t. every Gaussian parameter and ``cam_from_world`` (when given as
    a tensor that requires grad); ``K`` gets no gradient. Run under ``torch.no_grad()`` for the
    fast inference path.

    :param field: the Gaussians (N, D); float32 or float64
    :param K: OpenCV intrinsics, pixel centres at +0.5 [3, 3]
    :param cam_from_world: world-to-camera transform [4, 4] (or [3, 4])
    :param width: image width W
    :param height: image height H
    :param near: Gaussians whose centre has camera z <= near are culled
    :param far: Gaussians whose centre has camera z >= far are culled
    :param backend: 'auto' (gsplat on CUDA when installed, numba on CPU when installed,
        otherwise torch), 'torch', 'numba' or 'gsplat'
    :param tile_size: tile side in pixels (default per backend, :data:`TILE_SIZE`)
    :param eps2d: low-pass dilation added to the 2D covariances, pixels^2 (:data:`EPS2D`;
        scale it by ``k^2`` to render at ``k`` times the resolution the field was trained at)
    :return: features [H, W, D], depth [H, W], alpha [H, W] and :class:`RenderInfo`
    """
    width, height = int(width), int(height)
    if width <= 0 or height <= 0:
        raise ValueError(f'image size must be positive, got {width}x{height}')
    if not 0 < near < far:
        raise ValueError(f'need 0 < near < far, got near={near}, far={far}')
    if not (math.isfinite(eps2d) and eps2d >= 0):
        raise ValueError(f'eps2d must be finite and >= 0, got {eps2d}')
    backend = _resolve_backend(backend, field.device)
    Kt = _as_tensor(K, (3, 3), 'K', field.means)
    T = _as_tensor(cam_from_world, (4, 4), 'cam_from_world', field.means)
    if backend == 'gsplat':
        from . import _backend_gsplat as _raster_gsplat
        return _raster_gsplat.render(field, Kt, T, width, height, near, far, eps2d)
    ts = int(tile_size or TILE_SIZE[backend])
    needs_grad = torch.is_grad_enabled() and (
        T.requires_grad or any(v.requires_grad for v in field.tensors().values()))
    if backend == 'numba':
        from . import _backend_numba as kernels
    if backend == 'numba' and not needs_grad:
        proj = kernels.project(field.means, field.quats, field.log_scales,
                               field.opacity_logits, T[:3, :3], T[:3, 3],
                               [float(Kt[0, 0]), float(Kt[1, 1]), float(Kt[0, 2]),
                                float(Kt[1, 2])], width, height, near, far, eps2d)
    else:
        proj = project(field, Kt, T, width, height, near, far, eps2d)
    m = proj['ids'].shape[0]
    if m == 0:
        return _empty_output(field, width, height, backend, ts)
    means2d = proj['means2d']
    if means2d.requires_grad:
        means2d.retain_grad()
    binner = kernels.bin_tiles if backend == 'numba' else bin_tiles
    isect_ids, offsets = binner(means2d, proj['ext'], width, height, ts)
    d = field.dim
    fast = backend == 'numba' and not needs_grad
    if fast:
        colors = kernels.blend_colors(field.features, proj['ids'], proj['depths'])
    else:
        colors = torch.cat([F.normalize(field.features[proj['ids']], dim=-1),
                            proj['depths'][:, None], torch.ones_like(proj['depths'])[:, None]],
                           -1)
    raster = kernels.rasterize if backend == 'numba' else _raster_torch.rasterize
    out = raster(means2d, proj['conics'], proj['opac'], colors, isect_ids, offsets,
                 width, height, ts)
    if fast:
        feats, depth, alpha = kernels.finish(out, d)
    else:
        alpha = out[..., d + 1]
        hit = alpha > 0
        depth = torch.where(hit, out[..., d] / torch.where(hit, alpha, torch.ones_like(alpha)),
                            torch.zeros_like(alpha))
        feats = F.normalize(out[..., :d], dim=-1)
    info = RenderInfo(width, height, backend, field.num, proj['ids'], means2d,
                      torch.ceil(proj['ext']).int(), proj['depths'].detach(),
                      proj['conics'].detach(), proj['opac'].detach(), int(isect_ids.shape[0]),
                      ts)
    return RenderOutput(feats, depth, alpha, info)
