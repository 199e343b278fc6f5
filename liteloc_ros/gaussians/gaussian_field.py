# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Colour-free 3D Gaussian feature field (LiteLoc's decoupled feature map).

Every Gaussian carries a position, a rotation (``(w, x, y, z)`` quaternion, not necessarily
normalised), log-scales, an opacity logit and a feature vector; there is no colour. Shapes
follow gsplat's letters: N Gaussians, D feature channels. :func:`save_field` and
:func:`load_field` store the tensors alone in a safetensors file (the mapping stages' format;
the map file is :mod:`liteloc_ros.mapfile`).
"""

from dataclasses import dataclass, fields
import math
from pathlib import Path
from typing import Dict, Iterable, Optional, Union

import numpy as np
from safetensors.torch import load_file, save_file
from scipy.spatial import cKDTree
import torch
from torch import Tensor

PARAM_NAMES = ('means', 'quats', 'log_scales', 'opacity_logits', 'features')

PathLike = Union[str, Path]


@dataclass
class GaussianField:
    """
    A set of N colour-free Gaussians with D-dimensional features.

    :param means: centres in the world frame (metres) [N, 3]
    :param quats: rotations, ``(w, x, y, z)``, need not be normalised [N, 4]
    :param log_scales: natural log of the standard deviations along the local axes [N, 3]
    :param opacity_logits: opacity before the sigmoid [N]
    :param features: raw (unnormalised) feature vectors; the renderer normalises them [N, D]
    """

    means: Tensor
    quats: Tensor
    log_scales: Tensor
    opacity_logits: Tensor
    features: Tensor

    def __post_init__(self) -> None:
        n = self.means.shape[0]
        expect = {'means': (n, 3), 'quats': (n, 4), 'log_scales': (n, 3),
                  'opacity_logits': (n,)}
        for name, shape in expect.items():
            t = getattr(self, name)
            if tuple(t.shape) != shape:
                raise ValueError(f'GaussianField.{name} has shape {tuple(t.shape)}, '
                                 f'expected {shape}')
        if self.features.dim() != 2 or self.features.shape[0] != n:
            raise ValueError(f'GaussianField.features has shape {tuple(self.features.shape)}, '
                             f'expected ({n}, D)')

    @property
    def num(self) -> int:
        """Return the number of Gaussians N."""
        return int(self.means.shape[0])

    @property
    def dim(self) -> int:
        """Return the feature dimension D."""
        return int(self.features.shape[1])

    @property
    def device(self) -> torch.device:
        """Device of the tensors."""
        return self.means.device

    @property
    def dtype(self) -> torch.dtype:
        """Floating point type of the geometric tensors."""
        return self.means.dtype

    def __len__(self) -> int:
        return self.num

    def tensors(self) -> Dict[str, Tensor]:
        """Name -> tensor, in :data:`PARAM_NAMES` order (the tensors themselves, not copies)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def params(self) -> Dict[str, Tensor]:
        """
        Parameters for an optimizer, keyed by name.

        :return: the same tensors as :meth:`tensors`; call :meth:`requires_grad_` first
        """
        return self.tensors()

    def to(self, device: Union[str, torch.device, None] = None,
           dtype: Optional[torch.dtype] = None) -> 'GaussianField':
        """
        Copy to another device and/or floating point type.

        :param device: target device (unchanged when None)
        :param dtype: floating point type of every tensor (unchanged when None)
        :return: a new field (tensors are shared when nothing changes)
        """
        return GaussianField(**{k: v.to(device=device, dtype=dtype)
                                for k, v in self.tensors().items()})

    def detach(self) -> 'GaussianField':
        """Field with every tensor detached from the autograd graph."""
        return GaussianField(**{k: v.detach() for k, v in self.tensors().items()})

    def clone(self) -> 'GaussianField':
        """Deep copy (detached)."""
        return GaussianField(**{k: v.detach().clone() for k, v in self.tensors().items()})

    def requires_grad_(self, flag: bool = True) -> 'GaussianField':
        """
        Set ``requires_grad`` on every tensor, in place.

        :param flag: whether gradients are wanted
        :return: self
        """
        for v in self.tensors().values():
            v.requires_grad_(flag)
        return self

    def subset(self, sel: Union[Tensor, np.ndarray, Iterable[int]]) -> 'GaussianField':
        """
        Gaussians picked by a boolean mask [N] or an index array [M].

        :param sel: boolean mask or integer indices
        :return: a new field (the tensors are gathered, so it is detached from parameters
            only if the inputs were leaves without grad)
        """
        idx = torch.as_tensor(np.asarray(sel) if not isinstance(sel, Tensor) else sel,
                              device=self.device)
        if idx.dtype == torch.bool:
            if idx.shape != (self.num,):
                raise ValueError(f'mask has shape {tuple(idx.shape)}, expected ({self.num},)')
            idx = torch.nonzero(idx, as_tuple=False).reshape(-1)
        idx = idx.long().reshape(-1)
        return GaussianField(**{k: v[idx] for k, v in self.tensors().items()})

    @staticmethod
    def cat(parts: Iterable['GaussianField']) -> 'GaussianField':
        """
        Concatenate fields of the same feature dimension.

        :param parts: fields to join, in order
        :return: a new field
        """
        parts = list(parts)
        if not parts:
            raise ValueError('GaussianField.cat needs at least one field')
        return GaussianField(**{k: torch.cat([getattr(p, k) for p in parts], dim=0)
                                for k in PARAM_NAMES})

    @staticmethod
    def empty(dim: int, device: Union[str, torch.device] = 'cpu',
              dtype: torch.dtype = torch.float32) -> 'GaussianField':
        """
        Field with no Gaussians.

        :param dim: feature dimension D
        :param device: device of the tensors
        :param dtype: floating point type
        :return: a field with N = 0
        """
        z = {'device': device, 'dtype': dtype}
        return GaussianField(torch.zeros(0, 3, **z), torch.zeros(0, 4, **z),
                             torch.zeros(0, 3, **z), torch.zeros(0, **z),
                             torch.zeros(0, dim, **z))

    @staticmethod
    def from_points(points: Union[Tensor, np.ndarray], dim: int, *,
                    init_opacity: float = 0.1, knn: int = 3, seed: int = 0,
                    features: Optional[Union[Tensor, np.ndarray]] = None,
                    device: Union[str, torch.device] = 'cpu',
                    dtype: torch.dtype = torch.float32) -> 'GaussianField':
        """
        Isotropic Gaussians at given points, as 3DGS initialises from SfM points.

        The scale of each Gaussian is the root-mean-square distance to its ``knn`` nearest
        neighbours (3DGS); features are random unit vectors (STDLoc) unless given.

        :param points: positions in the world frame [N, 3]
        :param dim: feature dimension D
        :param init_opacity: initial opacity in (0, 1)
        :param knn: number of neighbours for the initial scale
        :param seed: seed of the random features
        :param features: optional initial features [N, D]
        :param device: device of the result
        :param dtype: floating point type of the result
        :return: the field
        """
        pts = np.asarray(points.detach().cpu() if isinstance(points, Tensor) else points,
                         dtype=np.float64).reshape(-1, 3)
        n = pts.shape[0]
        if n == 0:
            return GaussianField.empty(dim, device=device, dtype=dtype)
        if not np.isfinite(pts).all():
            raise ValueError('from_points: points contain NaN or inf')
        if not 0.0 < init_opacity < 1.0:
            raise ValueError(f'init_opacity must be in (0, 1), got {init_opacity}')
        scale = knn_scale(pts, knn)
        gen = torch.Generator().manual_seed(seed)
        if features is None:
            feats = torch.randn(n, dim, generator=gen, dtype=torch.float64)
            feats = feats / feats.norm(dim=1, keepdim=True).clamp_min(1e-12)
        else:
            feats = torch.as_tensor(np.asarray(features) if not isinstance(features, Tensor)
                                    else features.detach().cpu(), dtype=torch.float64)
            if tuple(feats.shape) != (n, dim):
                raise ValueError(f'features has shape {tuple(feats.shape)}, '
                                 f'expected ({n}, {dim})')
        quats = torch.zeros(n, 4, dtype=torch.float64)
        quats[:, 0] = 1.0
        f = GaussianField(
            means=torch.from_numpy(pts),
            quats=quats,
            log_scales=torch.from_numpy(np.log(scale))[:, None].repeat(1, 3),
            opacity_logits=torch.full((n,), math.log(init_opacity / (1 - init_opacity)),
                                      dtype=torch.float64),
            features=feats)
        return f.to(device=device, dtype=dtype)


def knn_scale(points: np.ndarray, k: int = 3) -> np.ndarray:
    """
    Root-mean-square distance of each point to its k nearest neighbours.

    :param points: positions [N, 3]
    :param k: number of neighbours (fewer when N <= k)
    :return: positive scales [N] (a tiny floor keeps coincident points finite)
    """
    n = points.shape[0]
    k = min(k, n - 1)
    if k <= 0:
        return np.full(n, 0.01)
    dist, _ = cKDTree(points).query(points, k=k + 1)
    d = np.sqrt(np.mean(dist[:, 1:] ** 2, axis=1))
    floor = max(float(np.median(d)) * 1e-3, 1e-7)
    return np.maximum(d, floor)


def save_field(field: GaussianField, path: PathLike, meta: Optional[Dict[str, str]] = None):
    """Write the tensors of a field to a safetensors file."""
    save_file({k: v.detach().cpu().float().contiguous() for k, v in field.tensors().items()},
              str(path), metadata=meta)


def load_field(path: PathLike, device: str = 'cpu') -> GaussianField:
    """Read a field written by :func:`save_field`."""
    t = load_file(str(path), device=device)
    return GaussianField(**{k: t[k] for k in PARAM_NAMES})
