# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Differentiable tile rasterizer of colour-free Gaussian feature fields.

:func:`render` checks its inputs, picks a backend from :data:`BACKENDS` and hands the view to
that backend's private module: :mod:`._backend_numba` on CPU, :mod:`._backend_torch` anywhere
(both run the EWA projection, tile binning and front-to-back compositing of
:mod:`._tile_pipeline`, with a hand-written backward), :mod:`._backend_gsplat` on CUDA when
gsplat is installed. Conventions (OpenCV camera axes, pixel centres at +0.5, wxyz quaternions)
are in ``docs/conventions.md``; the API is summarised in ``docs/renderer.md``.
"""

from dataclasses import dataclass
import importlib
import math
from types import ModuleType
from typing import Optional, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from .constants import EPS2D, TILE_SIZE
from .gaussian_field import GaussianField
from .render_types import RenderOutput

__all__ = ['BACKENDS', 'EPS2D', 'TILE_SIZE', 'available', 'has_gsplat', 'has_numba', 'render']

ArrayLike = Union[np.ndarray, Tensor]


@dataclass(frozen=True)
class BackendSpec:
    """
    One rasterizer backend: a private module with a ``render_view`` function.

    Every such function has the contract of :func:`._backend_torch.render_view`:
    ``render_view(field, K, T_cw, width, height, near, far, eps2d, tile_size, median_depth)
    -> RenderOutput``.

    :param module: the module, relative to this package; imported on first use, since numba and
        gsplat are optional
    :param device: the device type its tensors must be on (None: any)
    :param requires: the optional package it imports (None: none)
    """

    module: str
    device: Optional[str] = None
    requires: Optional[str] = None


#: The backends, in the order ``backend='auto'`` prefers them where they can run.
BACKENDS = {
    'gsplat': BackendSpec('._backend_gsplat', device='cuda', requires='gsplat'),
    'numba': BackendSpec('._backend_numba', device='cpu', requires='numba'),
    'torch': BackendSpec('._backend_torch'),
}


def available(backend: str) -> bool:
    """Whether a backend of :data:`BACKENDS` can run here (its package, and CUDA if needed)."""
    spec = BACKENDS[backend]
    if spec.device == 'cuda' and not torch.cuda.is_available():
        return False
    if spec.requires is not None:
        try:
            importlib.import_module(spec.requires)
        except ImportError:
            return False
    return True


def has_numba() -> bool:
    """Whether the numba CPU backend can be used."""
    return available('numba')


def has_gsplat() -> bool:
    """Whether gsplat and a CUDA device are available."""
    return available('gsplat')


def _resolve_backend(backend: str, device: torch.device) -> str:
    """Pick the backend for ``'auto'`` and check that an explicit one can run."""
    if backend == 'auto':
        return next(name for name, spec in BACKENDS.items()
                    if spec.device in (None, device.type) and available(name))
    spec = BACKENDS.get(backend)
    if spec is None:
        names = ', '.join(repr(n) for n in BACKENDS)
        raise ValueError(f"unknown backend {backend!r}; use 'auto', {names}")
    if spec.device is not None and device.type != spec.device:
        raise ValueError(f'backend {backend!r} needs {spec.device.upper()} tensors, '
                         f'got device {device}')
    if not available(backend):
        raise ValueError(f'backend {backend!r} requested but {spec.requires} is not installed')
    return backend


def _backend_module(backend: str) -> ModuleType:
    """Import (once) and return the private module of a backend of :data:`BACKENDS`."""
    return importlib.import_module(BACKENDS[backend].module, __package__)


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


def render(field: GaussianField, K: ArrayLike, cam_from_world: ArrayLike, width: int,
           height: int, *, near: float = 0.01, far: float = 1000.0,
           backend: str = 'auto', tile_size: Optional[int] = None,
           eps2d: float = EPS2D, median_depth: bool = False) -> RenderOutput:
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
        otherwise torch) or a name of :data:`BACKENDS`: 'torch', 'numba' or 'gsplat'
    :param tile_size: tile side in pixels (default per backend, :data:`TILE_SIZE`)
    :param eps2d: low-pass dilation added to the 2D covariances, pixels^2 (:data:`EPS2D`;
        scale it by ``k^2`` to render at ``k`` times the resolution the field was trained at)
    :param median_depth: also return the median depth [H, W] (no gradient): the depth of the
        surface a ray meets, where the expected depth averages the surfaces it crosses
    :return: features [H, W, D], depth [H, W], alpha [H, W], its
        :class:`~liteloc_ros.gaussians.render_types.RenderInfo` and, when asked for, the
        median depth [H, W]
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
    ts = int(tile_size or TILE_SIZE[backend])
    return _backend_module(backend).render_view(field, Kt, T, width, height, near, far, eps2d,
                                                ts, bool(median_depth))
