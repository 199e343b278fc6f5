# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Mapping stage 3: optimise the colour-free feature field against the descriptor maps.

Each step renders one training view (seeded order, a new permutation every epoch) at the
descriptor resolution (1/8 of the network input, e.g. 80x60 for 640x480: this is what makes
2-core CPU training feasible) and minimises ``L1(F_gt - F)`` between the descriptor map and the
rendered L2-normalised feature map, plus optionally ``depth_weight * L1`` between rendered and
measured depth where the dataset has depth, and optionally two shape priors over all
Gaussians: ``flat_weight`` times the mean ratio of each Gaussian's smallest to largest axis
(flat discs lie on the surface, so a view off the training path sees them where they are) and
``opacity_weight`` times the mean binary entropy of the opacities (opaque or gone, so no
semi-transparent haze blends depths and features across surfaces). Adam with one optimizer
per parameter group (features ``lr_features = 1e-3`` as in LiteLoc; positions ``lr_means``
times the scene extent, decayed exponentially to 1 % as 3DGS). Adaptive density control comes from
:mod:`liteloc_ros.gaussians.strategy`, driven by the feature loss, capped at ``max_gaussians``.

With ``fine_steps``, the last steps render at ``fine_scale`` times the descriptor grid (2: 1/4
of the network input) against the descriptor maps upsampled bilinearly and renormalised: the
dense stage matches at 1/4, and a field fitted only at 1/8 cannot hold what a 1/4 render
shows (where Gaussians sit, how sharp their edges are). The map records the scale, so that
the dense stage renders it with the dilation it was trained with. Density control reads
image-plane gradients normalised by the render's size, so its threshold holds at any scale.

With ``grey_weight``, each step also renders a training-only grey level per Gaussian at
``grey_scale`` x the grid against the grey image (:mod:`.grey`): an image term whose edges
the descriptor maps cannot show; the channels are dropped from every saved field.

With ``validation_every``, every ``validation_stride``-th training view is held out of the
optimisation, and every ``validation_every`` steps the field is scored on those views (mean
cosine of the rendered features and the descriptors where the render is opaque); the field
of the best score is the output: the schedule is steered by mapping frames the field did not
fit, not by the queries.

Resumable: every ``checkpoint_every`` steps the parameters, the Adam moments and the strategy
state are written to ``checkpoint.safetensors`` and the step, losses and timings to
``checkpoint.json``; a rerun continues from there. Each step seeds torch with
``(seed, step)``, so a resumed run takes the same random decisions. Output:
``field.safetensors`` (the field's tensors, :func:`liteloc_ros.gaussians.save_field`) and
``train.json`` (summary; ``losses`` rows are step, smoothed feature loss, depth loss and grey
loss; ``view_fit`` scores the output field on every mapping view, :func:`view_fit`).
"""

import argparse
from dataclasses import asdict, dataclass, replace
import json
import logging
import math
from pathlib import Path
import time
from typing import Dict, List, Optional, Tuple, Union

import numpy as np
from safetensors.torch import load_file, save_file
import torch
from tqdm import tqdm

from . import grey, init_points
from ._stage import as_dataset, reuse_output
from .descriptors import DescriptorCache
from .train_views import load_views, View
from ..datasets import Dataset, Frame
from ..gaussians.gaussian_field import GaussianField, load_field, PARAM_NAMES, save_field
from ..gaussians.rendering import render
from ..gaussians.strategy import DefaultStrategy
from ..geometry import camera_center

logger = logging.getLogger(__name__)

PathLike = Union[str, Path]
DEPTH_SOURCES = ('auto', 'sensor', 'points')
#: Render scales of the fine steps (multiples of the descriptor grid).
FINE_SCALES = (1, 2, 4)


@dataclass
class TrainConf:
    """
    Field optimisation.

    :param steps: optimisation steps (one view each).
    :param lr_means: position learning rate, times the scene extent (decays to 1 %).
    :param lr_quats: rotation learning rate.
    :param lr_scales: log-scale learning rate.
    :param lr_opacity: opacity-logit learning rate.
    :param lr_features: feature learning rate (LiteLoc: 1e-3).
    :param init_opacity: initial opacity of every Gaussian.
    :param depth_weight: weight of the relative depth L1 term (0 disables).
    :param flat_weight: weight of the flatness prior (smallest over largest axis; 0 disables)
    :param opacity_weight: weight of the opacity entropy prior (0 disables)
    :param depth_source: where the depth of that term comes from: ``'sensor'`` (the dataset's
        depth images), ``'points'`` (the initial points, z-buffered into each view: sparse
        depth for datasets without a depth sensor, e.g. triangulated or SfM points) or
        ``'auto'`` (sensor depth where a frame has it, else the points).
    :param densify: run adaptive density control.
    :param densify_start: first step of densification.
    :param densify_stop: last step of densification (fraction of ``steps`` when <= 1).
    :param densify_every: densification period in steps.
    :param grad_threshold: image-plane gradient threshold for densification.
    :param reset_every: opacity reset period in steps (0 disables).
    :param prune_opacity: prune Gaussians below this opacity.
    :param max_gaussians: cap on the number of Gaussians.
    :param max_gaussians_per_cell: also cap them at this many per supervised descriptor cell
        (training views x grid cells; 0 disables): few training views cannot constrain more
        Gaussians than they have cells, and the excess over-fits them.
    :param checkpoint_every: checkpoint period in steps (0 disables).
    :param validation_every: score held-out training views every this many steps and keep the
        best field (0: off, every view trains and the last field is kept)
    :param validation_stride: every this many-th training view is held out for that
    :param fine_scale: render scale of the last ``fine_steps`` steps, in multiples of the
        descriptor grid (1: the grid itself)
    :param fine_steps: how many of the ``steps`` (the last ones) train at ``fine_scale``
    :param grey_weight: weight of the training-only grey-level term (:mod:`.grey`; 0
        disables it)
    :param grey_scale: render scale of that term, in multiples of the descriptor grid
    :param snapshot_steps: steps after which the field is also saved as
        ``field_<step>.safetensors`` (for fidelity-against-steps curves).
    :param seed: random seed.
    :param device: torch device.
    :param backend: renderer backend (``'auto'``, ``'torch'``, ``'numba'``, ``'gsplat'``).
    """

    steps: int = 4000
    lr_means: float = 1.6e-4
    lr_quats: float = 1e-3
    lr_scales: float = 5e-3
    lr_opacity: float = 5e-2
    lr_features: float = 1e-3
    init_opacity: float = 0.1
    depth_weight: float = 0.0
    flat_weight: float = 0.0
    opacity_weight: float = 0.0
    depth_source: str = 'auto'
    densify: bool = True
    densify_start: int = 300
    densify_stop: float = 0.6
    densify_every: int = 100
    grad_threshold: float = 2e-4
    reset_every: int = 0
    prune_opacity: float = 0.005
    max_gaussians: int = 70000
    max_gaussians_per_cell: float = 0.0
    checkpoint_every: int = 500
    validation_every: int = 0
    validation_stride: int = 10
    fine_scale: int = 1
    fine_steps: int = 0
    grey_weight: float = 0.0
    grey_scale: int = 2
    snapshot_steps: Tuple[int, ...] = ()
    seed: int = 0
    device: str = 'cpu'
    backend: str = 'auto'

    def __post_init__(self):
        if self.depth_source not in DEPTH_SOURCES:
            raise ValueError(f'depth_source {self.depth_source!r} is not one of {DEPTH_SOURCES}')
        if self.max_gaussians_per_cell < 0:
            raise ValueError('max_gaussians_per_cell must be >= 0')
        if self.validation_every < 0 or self.validation_stride < 2:
            raise ValueError('validation_every must be >= 0 and validation_stride >= 2')
        if self.fine_scale not in FINE_SCALES or not 0 <= self.fine_steps <= self.steps:
            raise ValueError(f'fine_scale must be one of {FINE_SCALES} and fine_steps in '
                             f'[0, steps], got {self.fine_scale} and {self.fine_steps}')
        if self.grey_scale not in FINE_SCALES:
            raise ValueError(f'grey_scale must be one of {FINE_SCALES}, got {self.grey_scale}')
        for name in ('depth_weight', 'flat_weight', 'opacity_weight', 'grey_weight'):
            if not getattr(self, name) >= 0:
                raise ValueError(f'{name} must be >= 0, got {getattr(self, name)!r}')


def gaussian_cap(conf: TrainConf, views: List[View]) -> int:
    """``max_gaussians``, lowered to ``max_gaussians_per_cell`` x the views' grid cells."""
    if conf.max_gaussians_per_cell <= 0:
        return conf.max_gaussians
    cells = sum(v.camera.width * v.camera.height for v in views)
    return min(conf.max_gaussians, max(int(conf.max_gaussians_per_cell * cells), 1))


def scene_extent(frames: List[Frame]) -> float:
    """3DGS scene scale: 1.1 x the largest camera-centre distance from their mean."""
    c = np.stack([camera_center(f.T_cw) for f in frames])
    return float(max(1.1 * np.max(np.linalg.norm(c - c.mean(0), axis=1)), 1e-2))


class Trainer:
    """
    State of one optimisation run (parameters, optimizers, strategy).

    :param conf: settings.
    :param field: initial field.
    :param extent: scene extent (metres) for the position learning rate.
    """

    def __init__(self, conf: TrainConf, field: GaussianField, extent: float):
        self.conf = conf
        self.extent = extent
        self.device = torch.device(conf.device)
        self.dim = field.dim
        if conf.grey_weight > 0:
            field = grey.with_grey(field)
        self.field = GaussianField(**{
            k: torch.nn.Parameter(v.detach().to(self.device, torch.float32).contiguous())
            for k, v in field.tensors().items()})
        lrs = self.base_lrs()
        # fused: one pass per tensor instead of about ten elementwise ops (same update); CPU
        # only, since a resumed checkpoint puts Adam's step counts on the CPU (fused CUDA
        # Adam wants them on the GPU)
        fused = self.device.type == 'cpu'
        self.optimizers = {k: torch.optim.Adam([{'params': [p], 'lr': lrs[k], 'name': k}],
                                               eps=1e-15, fused=fused)
                           for k, p in self.field.tensors().items()}
        self.strategy, self.strategy_state = self._make_strategy()
        self.step = 0

    def base_lrs(self) -> Dict[str, float]:
        """Return the initial learning rate per parameter name."""
        c = self.conf
        return {'means': c.lr_means * self.extent, 'quats': c.lr_quats,
                'log_scales': c.lr_scales, 'opacity_logits': c.lr_opacity,
                'features': c.lr_features}

    def _make_strategy(self):
        c = self.conf
        if not c.densify:
            return None, None
        stop = int(c.densify_stop * c.steps) if c.densify_stop <= 1 else int(c.densify_stop)
        strat = DefaultStrategy(
            grow_grad2d=c.grad_threshold, prune_opa=c.prune_opacity,
            refine_start_iter=c.densify_start, refine_stop_iter=stop,
            refine_every=c.densify_every,
            reset_every=max(c.reset_every, 0), max_gaussians=c.max_gaussians, seed=c.seed)
        return strat, strat.initialize_state(scene_scale=self.extent)

    def set_lr(self) -> None:
        """Exponential decay of the position learning rate to 1 % at the last step."""
        frac = min(self.step / max(self.conf.steps, 1), 1.0)
        lr = self.base_lrs()['means'] * math.exp(frac * math.log(0.01))
        for g in self.optimizers['means'].param_groups:
            g['lr'] = lr

    @property
    def scale(self) -> int:
        """Render scale of the current step (``fine_scale`` during the last ``fine_steps``)."""
        c = self.conf
        return c.fine_scale if c.fine_steps and self.step >= c.steps - c.fine_steps else 1

    def train_step(self, view: View) -> Dict[str, float]:
        """One render, loss, backward, optimizer and density-control step."""
        torch.manual_seed(self.conf.seed * 1_000_003 + self.step)
        self.set_lr()
        f = self.field
        cam, gt, depth = view.at_scale(self.scale)
        out = render(self.descriptor_field, cam.K, view.T_cw, cam.width, cam.height,
                     backend=self.conf.backend)
        loss_f = (out.features - gt.to(self.device)).abs().mean()
        loss_g = self.grey_term(view)
        loss = loss_f + loss_g
        loss_d = torch.zeros(())
        if self.conf.depth_weight > 0 and depth is not None:
            d = depth.to(self.device)
            m = (d > 0) & (out.alpha > 0.5)
            if bool(m.any()):
                loss_d = ((out.depth - d).abs() / d.clamp_min(0.1))[m].mean()
                loss = loss + self.conf.depth_weight * loss_d
        loss = loss + shape_prior(f, self.conf.flat_weight, self.conf.opacity_weight)
        loss.backward()
        if self.strategy is not None:
            # reads the image-plane gradients before the optimizer step (strategy.py)
            self.strategy.step_post_backward(f, self.optimizers, self.strategy_state,
                                             self.step, out.info)
        for opt in self.optimizers.values():
            opt.step()
            opt.zero_grad(set_to_none=True)
        self.step += 1
        return {'loss': float(loss_f.detach()), 'depth_loss': float(loss_d.detach()),
                'grey_loss': float(loss_g.detach())}

    @property
    def descriptor_field(self) -> GaussianField:
        """Return the field without its grey channels (rendered against descriptors, saved)."""
        return grey.without_grey(self.field, self.dim)

    def grey_term(self, view: View) -> torch.Tensor:
        """``grey_weight`` x the grey-level loss of a render at ``grey_scale`` (0 when off)."""
        c = self.conf
        if c.grey_weight <= 0 or view.grey is None:
            return torch.zeros((), device=self.device)
        g = grey.split(self.field, self.dim)[1]
        cam = view.camera.scaled(view.camera.width * c.grey_scale,
                                 view.camera.height * c.grey_scale)
        out = render(g, cam.K, view.T_cw, cam.width, cam.height, backend=c.backend)
        return c.grey_weight * grey.grey_loss(out.features, view.grey)

    def state_tensors(self) -> Dict[str, torch.Tensor]:
        """Parameters, Adam moments and strategy state for a checkpoint."""
        out = {}
        for k, p in self.field.tensors().items():
            out[f'param.{k}'] = p.detach().cpu().contiguous()
            st = self.optimizers[k].state.get(p, {})
            for s in ('exp_avg', 'exp_avg_sq', 'step'):
                if s in st:
                    out[f'adam.{k}.{s}'] = torch.as_tensor(st[s]).detach().cpu().contiguous()
        for k, v in (self.strategy_state or {}).items():
            if isinstance(v, torch.Tensor):
                out[f'strategy.{k}'] = v.detach().cpu().contiguous()
            elif isinstance(v, torch.Generator):
                out[f'strategy_rng.{k}'] = v.get_state()
        return out

    def load_state_tensors(self, t: Dict[str, torch.Tensor], step: int) -> None:
        """Restore :meth:`state_tensors` (shapes may differ from the initial field)."""
        for k in PARAM_NAMES:
            p = torch.nn.Parameter(t[f'param.{k}'].to(self.device))
            setattr(self.field, k, p)
            opt = self.optimizers[k]
            opt.param_groups[0]['params'] = [p]
            opt.state.clear()
            if f'adam.{k}.exp_avg' in t:
                opt.state[p] = {s: t[f'adam.{k}.{s}'].to(self.device)
                                for s in ('exp_avg', 'exp_avg_sq') if f'adam.{k}.{s}' in t}
                opt.state[p]['step'] = t[f'adam.{k}.step'].float().cpu()
        if self.strategy_state is not None:
            for k, v in list(self.strategy_state.items()):
                if f'strategy.{k}' in t:
                    self.strategy_state[k] = t[f'strategy.{k}'].to(self.device)
                elif isinstance(v, torch.Generator) and f'strategy_rng.{k}' in t:
                    v.set_state(t[f'strategy_rng.{k}'])
        self.step = step


def shape_prior(field: GaussianField, flat_weight: float,
                opacity_weight: float) -> torch.Tensor:
    """
    Flatness and opacity priors over every Gaussian (see the module doc).

    :return: ``flat_weight * mean(min scale / max scale) + opacity_weight * mean(H(opacity))``
        with ``H`` the binary entropy in nats; a zero tensor when both weights are 0
    """
    out = field.log_scales.new_zeros(())
    if flat_weight > 0:
        ls = field.log_scales
        out = out + flat_weight * torch.exp(ls.min(dim=1).values - ls.max(dim=1).values).mean()
    if opacity_weight > 0:
        o = torch.sigmoid(field.opacity_logits).clamp(1e-6, 1 - 1e-6)
        out = out - opacity_weight * (o * o.log() + (1 - o) * (1 - o).log()).mean()
    return out


@torch.no_grad()
def validation_score(field: GaussianField, views: List[View], backend: str = 'auto',
                     scale: int = 1) -> float:
    """
    Mean cosine of rendered features and descriptors over the views' opaque cells.

    :param field: the field
    :param views: held-out views
    :param backend: renderer backend
    :param scale: render scale (:meth:`View.at_scale`), the one the field trains at
    :return: the mean over every cell whose rendered alpha exceeds 0.5 (0 when none does)
    """
    total, n = 0.0, 0
    for v in views:
        cam, desc, _ = v.at_scale(scale)
        out = render(field, cam.K, v.T_cw, cam.width, cam.height, backend=backend)
        m = out.alpha > 0.5
        if bool(m.any()):
            desc = torch.nn.functional.normalize(desc, dim=-1)
            total += float((out.features[m].float() * desc[m]).sum())
            n += int(m.sum())
    return total / max(n, 1)


@torch.no_grad()
def view_fit(field: GaussianField, views: List[View], held: int = 0, backend: str = 'auto',
             scale: int = 1) -> List[Dict]:
    """
    Score the field on every mapping view, one record a view (the map report's fit per view).

    :param field: the trained field
    :param views: every training view, held-out ones included, in the dataset's order
    :param held: every ``held``-th view was held out of the optimisation (0: none was)
    :param backend: renderer backend
    :param scale: render scale, the one the field trained at
    :return: ``[{'name', 'cosine', 'opaque', 'held_out'}]``: the mean cosine of rendered
        features and descriptors over the opaque cells (rendered alpha > 0.5; 0 when none
        is) and the fraction of cells that are opaque
    """
    out = []
    for i, v in enumerate(tqdm(views, desc='view fit', unit='view', disable=len(views) < 50)):
        cam, desc, _ = v.at_scale(scale)
        r = render(field, cam.K, v.T_cw, cam.width, cam.height, backend=backend)
        m = r.alpha > 0.5
        cos = 0.0
        if bool(m.any()):
            desc = torch.nn.functional.normalize(desc.float(), dim=-1)
            cos = float((r.features[m].float() * desc[m]).sum(-1).mean())
        out.append({'name': v.name, 'cosine': round(cos, 4),
                    'opaque': round(float(m.float().mean()), 4),
                    'held_out': bool(held and i % held == 0)})
    return out


def _save_checkpoint(trainer: Trainer, out_dir: Path, record: Dict) -> None:
    tmp = out_dir / 'checkpoint.tmp'
    save_file(trainer.state_tensors(), str(tmp))
    tmp.replace(out_dir / 'checkpoint.safetensors')
    (out_dir / 'checkpoint.json').write_text(json.dumps(dict(record, step=trainer.step)))


def view_order(n: int, seed: int, step: int) -> int:
    """Index of the view used at ``step``: a fresh seeded permutation every epoch."""
    epoch, i = divmod(step, n)
    return int(np.random.default_rng([seed, epoch]).permutation(n)[i])


def _optimise(trainer: Trainer, views: List[View], val_views: List[View], record: Dict,
              out_dir: Path, best_path: Path) -> Optional[float]:
    """
    Run the remaining steps: losses, held-out scores, snapshots and checkpoints into ``record``.

    :return: the smoothed feature loss at the end (None when no step ran)
    """
    conf = trainer.conf
    t1 = time.perf_counter()
    ema = None
    bar = tqdm(total=conf.steps, initial=trainer.step, desc='train', unit='step')
    while trainer.step < conf.steps:
        r = trainer.train_step(views[view_order(len(views), conf.seed, trainer.step)])
        ema = r['loss'] if ema is None else 0.95 * ema + 0.05 * r['loss']
        if trainer.step % 50 == 0:
            record['losses'].append([trainer.step, ema, r['depth_loss'], r['grey_loss']])
            bar.set_postfix(loss=f'{ema:.4f}', n=trainer.field.num)
        bar.update(1)
        if val_views and (trainer.step % conf.validation_every == 0
                          or trainer.step == conf.steps):
            score = validation_score(trainer.descriptor_field, val_views, conf.backend,
                                     trainer.scale)
            best = max((sc for _, sc in record['validation']), default=-np.inf)
            record['validation'].append([trainer.step, score])
            if score > best:
                record['best_step'] = trainer.step
                save_field(trainer.descriptor_field.detach(), best_path,
                           meta={'num': str(trainer.field.num), 'step': str(trainer.step)})
        if trainer.step in conf.snapshot_steps:
            save_field(trainer.descriptor_field.detach(),
                       out_dir / f'field_{trainer.step:06d}.safetensors',
                       meta={'num': str(trainer.field.num), 'step': str(trainer.step)})
        if conf.checkpoint_every > 0 and trainer.step % conf.checkpoint_every == 0 \
                and trainer.step < conf.steps:
            record['train_s'] += time.perf_counter() - t1
            t1 = time.perf_counter()
            _save_checkpoint(trainer, out_dir, record)
    bar.close()
    record['train_s'] += time.perf_counter() - t1
    return ema


def main(conf: TrainConf, dataset: Union[Dataset, PathLike], descriptors: PathLike,
         init_path: PathLike, export_dir: PathLike, overwrite: bool = False) -> Path:
    """
    Optimise the field.

    :param conf: settings.
    :param dataset: a dataset or its path.
    :param descriptors: descriptor cache directory (stage 1).
    :param init_path: ``init_points.safetensors`` (stage 2).
    :param export_dir: output directory (checkpoints, field, summary).
    :param overwrite: start again even if a result or a checkpoint exists.
    :return: path of ``field.safetensors``.
    """
    out_dir = Path(export_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    out = out_dir / 'field.safetensors'
    if reuse_output(logger, 'train', conf, out, overwrite):
        return out
    ds = as_dataset(dataset)
    cache = DescriptorCache(descriptors)
    frames = ds.split('train')
    t0 = time.perf_counter()
    means, feats = init_points.load(init_path)
    views = load_views(frames, cache, conf.depth_source if conf.depth_weight > 0 else None,
                       means.double().numpy(), conf.grey_scale if conf.grey_weight > 0 else 0)
    t_load = time.perf_counter() - t0
    cap = gaussian_cap(conf, views)
    if cap < conf.max_gaussians:
        logger.info('train: max_gaussians_per_cell caps the field at %d Gaussians', cap)
        conf = replace(conf, max_gaussians=cap)
    field = GaussianField.from_points(means, feats.shape[1], init_opacity=conf.init_opacity,
                                      features=feats, seed=conf.seed)
    extent = scene_extent(frames)
    trainer = Trainer(conf, field, extent)
    held = conf.validation_stride if conf.validation_every > 0 else 0
    val_views = views[::held] if held else []
    all_views = views
    if held:
        views = [v for i, v in enumerate(views) if i % held]
    record = {'losses': [], 'train_s': 0.0, 'validation': [], 'best_step': None}
    best_path = out_dir / 'field_best.safetensors'
    ckpt = out_dir / 'checkpoint.safetensors'
    if ckpt.is_file() and not overwrite:
        record = json.loads((out_dir / 'checkpoint.json').read_text())
        record.setdefault('validation', [])
        record.setdefault('best_step', None)
        trainer.load_state_tensors(load_file(str(ckpt)), int(record['step']))
        logger.info('train: resuming from step %d (%s)', trainer.step, ckpt)
    ema = _optimise(trainer, views, val_views, record, out_dir, best_path)
    final = trainer.descriptor_field.detach()
    if val_views:
        final = load_field(best_path)
        logger.info('train: held-out views scored best at step %d of %d', record['best_step'],
                    conf.steps)
    summary = {'steps': conf.steps, 'final_loss': ema if ema is not None else float('nan'),
               'num_gaussians': final.num, 'num_init': int(means.shape[0]),
               'scene_extent': extent, 'load_s': t_load, 'train_s': record['train_s'],
               'losses': record['losses'], 'validation': record['validation'],
               'selected_step': record['best_step'] if val_views else conf.steps,
               'train_scale': conf.fine_scale if conf.fine_steps else 1,
               'conf': asdict(conf),
               'view_fit': view_fit(final, all_views, held, conf.backend, trainer.scale)}
    save_field(final, out, meta={'num': str(final.num)})
    (out_dir / 'train.json').write_text(json.dumps(summary, indent=1))
    for p in (ckpt, out_dir / 'checkpoint.json', best_path):
        p.unlink(missing_ok=True)
    logger.info('train: %d steps, loss %.4f, %d Gaussians (from %d), %.1f s -> %s', conf.steps,
                summary['final_loss'], final.num, means.shape[0], record['train_s'], out)
    return out


def summary(export_dir: PathLike) -> Dict:
    """Read the ``train.json`` summary of a finished run."""
    return json.loads((Path(export_dir) / 'train.json').read_text())


def _parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description='Optimise a LiteLoc feature field.')
    p.add_argument('--dataset', type=Path, required=True)
    p.add_argument('--descriptors', type=Path, required=True)
    p.add_argument('--init', type=Path, required=True)
    p.add_argument('--export_dir', type=Path, required=True)
    p.add_argument('--steps', type=int, default=TrainConf.steps)
    p.add_argument('--device', default='cpu')
    p.add_argument('--overwrite', action='store_true')
    return p.parse_args(argv)


if __name__ == '__main__':
    logging.basicConfig(level=logging.INFO)
    a = _parse_args()
    main(TrainConf(steps=a.steps, device=a.device), a.dataset, a.descriptors, a.init,
         a.export_dir, overwrite=a.overwrite)
