# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Densification, pruning and opacity reset of a Gaussian field during training.

Kept apart from the renderer, as gsplat's ``DefaultStrategy``: the strategy only reads the
:class:`~liteloc_ros.gaussians.render_types.RenderInfo` of each training render (projected
centres with their gradient, radii, visible ids) and edits the field and its optimizers' state in
place. Defaults are STDLoc's: refine every 100 steps from step 500 to 15k, image-space gradient
threshold 2e-4, prune opacity < 0.005, opacity reset every 3000 steps.

Usage::

    strategy = DefaultStrategy()
    state = strategy.initialize_state(scene_scale)
    for step in range(n_steps):
        out = render(field, K, T_cw, w, h)
        loss(out).backward()
        strategy.step_post_backward(field, optimizers, state, step, out.info)
        for opt in optimizers.values():
            opt.step()
            opt.zero_grad()

The gradient is read before ``optimizer.step()``; ``optimizers`` maps names to optimizers whose
parameters are the field's tensors (one optimizer per tensor, as gsplat, or several tensors per
optimizer, matched by identity).
"""

from dataclasses import dataclass
import logging
import math
from typing import Any, Callable, Dict, Iterable, Mapping, Union

import torch
from torch import Tensor

from .gaussian_field import GaussianField, PARAM_NAMES
from .render_types import RenderInfo
from ..geometry import quat_to_rotmat

logger = logging.getLogger(__name__)

Optimizers = Union[Mapping[str, torch.optim.Optimizer], Iterable[torch.optim.Optimizer]]


@dataclass
class DefaultStrategy:
    """
    Adaptive density control of 3DGS with STDLoc's hyperparameters.

    :param prune_opa: Gaussians with opacity below this are pruned at each refinement
    :param grow_grad2d: mean image-space gradient norm of the projected centre (in units of
        half the image size, as gsplat) above which a Gaussian is cloned or split
    :param grow_scale3d: Gaussians whose largest scale is at most this fraction of the scene
        scale are cloned, larger ones are split in two
    :param prune_scale3d: after the first opacity reset, Gaussians larger than this fraction of
        the scene scale are pruned
    :param split_shrink: scale factor of the two halves of a split Gaussian (3DGS: 1 / 1.6)
    :param refine_start_iter: first step that refines
    :param refine_stop_iter: no refinement (nor gradient statistics) from this step on
    :param refine_every: refine every this many steps
    :param reset_every: set every opacity to at most ``2 * prune_opa`` every this many steps
        (0 disables it)
    :param max_gaussians: never grow beyond this many Gaussians (0: no limit)
    :param seed: seed of the positions sampled when splitting
    """

    prune_opa: float = 0.005
    grow_grad2d: float = 2e-4
    grow_scale3d: float = 0.01
    prune_scale3d: float = 0.1
    split_shrink: float = 1.0 / 1.6
    refine_start_iter: int = 500
    refine_stop_iter: int = 15_000
    refine_every: int = 100
    reset_every: int = 3000
    max_gaussians: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 < self.prune_opa < 0.5:
            raise ValueError(f'prune_opa must be in (0, 0.5), got {self.prune_opa}')
        for name in ('grow_grad2d', 'grow_scale3d', 'prune_scale3d', 'split_shrink'):
            if not getattr(self, name) > 0:
                raise ValueError(f'{name} must be positive, got {getattr(self, name)}')
        if self.refine_every <= 0 or self.reset_every < 0 or self.max_gaussians < 0:
            raise ValueError('refine_every must be > 0, reset_every and max_gaussians >= 0')

    def initialize_state(self, scene_scale: float = 1.0) -> Dict[str, Any]:
        """
        Fresh running statistics.

        :param scene_scale: scene size in metres (e.g. the camera-centre spread x 1.1, as 3DGS)
        :return: state dict passed back to every call
        """
        if not scene_scale > 0:
            raise ValueError(f'scene_scale must be positive, got {scene_scale}')
        return {'grad2d': None, 'count': None, 'scene_scale': float(scene_scale),
                'generator': torch.Generator().manual_seed(self.seed)}

    def check_sanity(self, field: GaussianField, optimizers: Optimizers) -> None:
        """
        Check that every field tensor is a parameter of exactly one optimizer.

        :param field: the trained field
        :param optimizers: its optimizers
        :raises ValueError: when a tensor is missing or shared
        """
        seen = {id(p) for opt in _opt_list(optimizers) for g in opt.param_groups
                for p in g['params']}
        for name, t in field.tensors().items():
            if id(t) not in seen:
                raise ValueError(f'field.{name} is not a parameter of any optimizer')

    def step_post_backward(self, field: GaussianField, optimizers: Optimizers,
                           state: Dict[str, Any], step: int, info: RenderInfo) -> Dict[str, int]:
        """
        Accumulate gradient statistics and refine / prune / reset when due.

        :param field: the field, edited in place (its tensors are replaced)
        :param optimizers: optimizers of the field's tensors, their state edited in place
        :param state: from :meth:`initialize_state`
        :param step: training step (0-based)
        :param info: :class:`RenderInfo` of the render whose loss was just back-propagated
        :return: counts of this step's edits (``cloned``, ``split``, ``pruned``, ``reset``)
        """
        stats = {'cloned': 0, 'split': 0, 'pruned': 0, 'reset': 0}
        if step < self.refine_stop_iter:
            self._accumulate(field, state, info)
            if step > self.refine_start_iter and step % self.refine_every == 0:
                stats['cloned'], stats['split'] = self._grow(field, optimizers, state)
                stats['pruned'] = self._prune(field, optimizers, state, step)
                state['grad2d'] = state['count'] = None
                logger.info('step %d: cloned %d, split %d, pruned %d -> %d Gaussians', step,
                            stats['cloned'], stats['split'], stats['pruned'], field.num)
        if self.reset_every and step > 0 and step % self.reset_every == 0:
            reset_opacity(field, optimizers, 2.0 * self.prune_opa)
            stats['reset'] = 1
        return stats

    def _accumulate(self, field: GaussianField, state: Dict[str, Any], info: RenderInfo) -> None:
        """Add the image-space gradient norms of the visible Gaussians to the state."""
        if info.num_gaussians != field.num:
            raise ValueError(f'RenderInfo is for {info.num_gaussians} Gaussians, the field has '
                             f'{field.num}: render the current field before each step')
        n, dev = field.num, field.device
        if state['grad2d'] is None or state['grad2d'].shape[0] != n:
            state['grad2d'] = torch.zeros(n, device=dev)
            state['count'] = torch.zeros(n, device=dev)
        if info.visible_ids.numel() == 0:
            return
        g = info.means2d.grad
        if g is None:
            raise ValueError('RenderInfo.means2d has no gradient: call backward() on a loss of '
                             'a render of a field that requires grad, before the strategy')
        g = g.detach().float().clone()
        g[:, 0] *= info.width / 2.0
        g[:, 1] *= info.height / 2.0
        state['grad2d'].index_add_(0, info.visible_ids, g.norm(dim=-1))
        state['count'].index_add_(0, info.visible_ids, torch.ones_like(g[:, 0]))

    def _grow(self, field: GaussianField, optimizers: Optimizers,
              state: Dict[str, Any]) -> tuple:
        """Clone small and split large Gaussians whose mean gradient is high."""
        if state['grad2d'] is None:
            return 0, 0
        avg = state['grad2d'] / state['count'].clamp_min(1)
        high = avg > self.grow_grad2d
        big = torch.exp(field.log_scales.detach()).max(dim=-1).values \
            > self.grow_scale3d * state['scene_scale']
        clone, split = high & ~big, high & big
        if self.max_gaussians:
            room = max(0, self.max_gaussians - field.num)
            clone = _limit(clone, avg, room)
            split = _limit(split, avg, room - int(clone.sum()))
        n_clone, n_split = int(clone.sum()), int(split.sum())
        if n_clone:
            duplicate(field, optimizers, clone)
            split = torch.cat([split, split.new_zeros(n_clone)])
        if n_split:
            split_gaussians(field, optimizers, split, self.split_shrink, state['generator'])
        return n_clone, n_split

    def _prune(self, field: GaussianField, optimizers: Optimizers, state: Dict[str, Any],
               step: int) -> int:
        """Remove transparent Gaussians (and huge ones after the first opacity reset)."""
        prune = torch.sigmoid(field.opacity_logits.detach()) < self.prune_opa
        if self.reset_every and step > self.reset_every:
            prune |= torch.exp(field.log_scales.detach()).max(dim=-1).values \
                > self.prune_scale3d * state['scene_scale']
        n = int(prune.sum())
        if n:
            remove(field, optimizers, prune)
        return n


def _limit(mask: Tensor, score: Tensor, room: int) -> Tensor:
    """Keep at most ``room`` of the selected entries, those with the highest score."""
    if int(mask.sum()) <= room:
        return mask
    out = torch.zeros_like(mask)
    if room > 0:
        idx = torch.nonzero(mask).reshape(-1)
        out[idx[torch.topk(score[idx], room).indices]] = True
    return out


def _opt_list(optimizers: Optimizers):
    """Optimizers as a list, from a mapping or an iterable."""
    return list(optimizers.values()) if isinstance(optimizers, Mapping) else list(optimizers)


def _update(field: GaussianField, optimizers: Optimizers,
            param_fn: Callable[[str, Tensor], Tensor],
            state_fn: Callable[[str, Tensor], Tensor]) -> None:
    """
    Replace every field tensor and its optimizer state row-wise (gsplat's ``_update_param``).

    :param param_fn: (name, old tensor) -> new tensor values
    :param state_fn: (name, old per-row optimizer state, e.g. Adam's exp_avg) -> new state
    """
    n_old = field.num
    by_id = {id(t): name for name, t in field.tensors().items()}
    done = set()
    for opt in _opt_list(optimizers):
        for group in opt.param_groups:
            for i, p in enumerate(group['params']):
                name = by_id.get(id(p))
                if name is None:
                    continue
                new = torch.nn.Parameter(param_fn(name, p.detach()), requires_grad=True)
                st = opt.state.pop(p, None)
                if st is not None:
                    opt.state[new] = {k: (state_fn(name, v) if isinstance(v, Tensor)
                                          and v.dim() > 0 and v.shape[0] == n_old else v)
                                      for k, v in st.items()}
                group['params'][i] = new
                setattr(field, name, new)
                done.add(name)
    for name in PARAM_NAMES:
        if name not in done:
            t = getattr(field, name)
            setattr(field, name, param_fn(name, t.detach()).requires_grad_(t.requires_grad))


def duplicate(field: GaussianField, optimizers: Optimizers, mask: Tensor) -> None:
    """
    Append copies of the selected Gaussians (their optimizer state starts at zero).

    :param field: edited in place
    :param optimizers: edited in place
    :param mask: which Gaussians to copy [N] bool
    """
    idx = torch.nonzero(mask).reshape(-1)
    _update(field, optimizers, lambda _, p: torch.cat([p, p[idx]]),
            lambda _, v: torch.cat([v, v.new_zeros((idx.numel(),) + v.shape[1:])]))


def split_gaussians(field: GaussianField, optimizers: Optimizers, mask: Tensor,
                    shrink: float, generator: torch.Generator) -> None:
    """
    Replace each selected Gaussian by two smaller ones sampled from it (3DGS).

    :param field: edited in place
    :param optimizers: edited in place
    :param mask: which Gaussians to split [N] bool
    :param shrink: scale factor of the halves
    :param generator: random generator of the new centres
    """
    sel = torch.nonzero(mask).reshape(-1)
    rest = torch.nonzero(~mask).reshape(-1)
    scales = torch.exp(field.log_scales.detach()[sel])
    rot = quat_to_rotmat(field.quats.detach()[sel])
    noise = torch.randn((2,) + scales.shape, generator=generator).to(scales)
    offset = torch.einsum('nij,bnj->bni', rot, noise * scales[None]).reshape(-1, 3)

    def param_fn(name: str, p: Tensor) -> Tensor:
        new = p[sel].repeat(2, *([1] * (p.dim() - 1)))
        if name == 'means':
            new = new + offset
        elif name == 'log_scales':
            new = new + math.log(shrink)
        return torch.cat([p[rest], new])

    _update(field, optimizers, param_fn,
            lambda _, v: torch.cat([v[rest], v.new_zeros((2 * sel.numel(),) + v.shape[1:])]))


def remove(field: GaussianField, optimizers: Optimizers, mask: Tensor) -> None:
    """
    Delete the selected Gaussians.

    :param field: edited in place
    :param optimizers: edited in place
    :param mask: which Gaussians to remove [N] bool
    """
    keep = torch.nonzero(~mask).reshape(-1)
    _update(field, optimizers, lambda _, p: p[keep], lambda _, v: v[keep])


def reset_opacity(field: GaussianField, optimizers: Optimizers, value: float) -> None:
    """
    Clamp every opacity to at most ``value`` and zero the opacity optimizer state (3DGS).

    :param field: edited in place
    :param optimizers: edited in place
    :param value: opacity ceiling in (0, 1)
    """
    logit = math.log(value / (1.0 - value))

    def param_fn(name: str, p: Tensor) -> Tensor:
        return p.clamp(max=logit) if name == 'opacity_logits' else p.clone()

    def state_fn(name: str, v: Tensor) -> Tensor:
        return torch.zeros_like(v) if name == 'opacity_logits' else v

    _update(field, optimizers, param_fn, state_fn)
