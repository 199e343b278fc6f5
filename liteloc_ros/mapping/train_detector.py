# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Mapping stage 5: the scene-specific detector, trained self-supervised (STDLoc).

For up to ``max_views`` training views the landmarks visible in the field's render (same test
as :func:`.landmarks.visible_projections`) are projected; the target score map (at the
detector's resolution, stride ``8 / upsample`` input pixels, see
:mod:`liteloc_ros.networks.detector`) is 1 in the cells they fall into and 0 elsewhere. The
detector sees the cached training descriptor maps and is fit with binary cross-entropy,
positives weighted by the negative/positive ratio (capped at ``max_pos_weight``), Adam,
mini-batches of views of the same size. Output: ``detector.safetensors`` (state dict) with
metadata, plus ``detector.json`` (loss, precision of the top-k detections within one cell of a
target).
"""

import argparse
from dataclasses import dataclass
import json
import logging
from pathlib import Path
import time
from typing import Dict, List, Optional, Tuple, Union

import numpy as np
from safetensors.torch import load_file, save_file
import torch
import torch.nn.functional as F
from tqdm import tqdm

from . import landmarks as landmarks_mod
from ._stage import as_dataset, reuse_output
from .descriptors import DescriptorCache
from ..datasets import Dataset
from ..gaussians.gaussian_field import load_field
from ..networks.detector import detect, SceneDetector

logger = logging.getLogger(__name__)

PathLike = Union[str, Path]


@dataclass
class DetectorConf:
    """
    Detector training.

    :param upsample: score-map cells per descriptor cell along each axis.
    :param steps: optimisation steps.
    :param batch: views per step.
    :param lr: Adam learning rate.
    :param max_views: training views used (evenly spaced subset).
    :param max_pos_weight: cap of the positive weight of the BCE.
    :param nms_radius: NMS radius (score-map cells) of the reported precision.
    :param top_k: keypoints of the reported precision.
    :param seed: random seed.
    :param device: torch device.
    :param backend: renderer backend (visibility renders).
    """

    upsample: int = 2
    steps: int = 300
    batch: int = 4
    lr: float = 1e-3
    max_views: int = 200
    max_pos_weight: float = 20.0
    nms_radius: int = 4
    top_k: int = 2048
    seed: int = 0
    device: str = 'cpu'
    backend: str = 'auto'


def make_targets(field, landmark_ids: torch.Tensor, frames, cache: DescriptorCache,
                 conf: DetectorConf) -> Tuple[List[torch.Tensor], List[torch.Tensor]]:
    """
    Descriptor maps and target score maps of the selected training views.

    :return: ``(descriptors [D, h, w] float16 list, targets [h u, w u] float32 list)``.
    """
    sel = np.unique(np.linspace(0, len(frames) - 1, min(conf.max_views, len(frames)))
                    .round().astype(int))
    descs, targets = [], []
    ids = landmark_ids.to(field.means.device)
    u = conf.upsample
    for i in tqdm(sel, desc='detector targets', unit='view', disable=len(sel) < 20):
        frame = frames[i]
        cam = cache.grid_camera(frame)
        _, uv = landmarks_mod.visible_projections(field, cam, frame.T_cw, backend=conf.backend,
                                                  ids=ids)
        t = torch.zeros(cam.height * u, cam.width * u)
        if uv.numel():
            cells = torch.floor(uv.cpu() * u).long()
            cells[:, 0].clamp_(0, cam.width * u - 1)
            cells[:, 1].clamp_(0, cam.height * u - 1)
            t[cells[:, 1], cells[:, 0]] = 1.0
        descs.append(cache.load(frame.name, torch.float16))
        targets.append(t)
    return descs, targets


def precision_at_k(net: SceneDetector, descs: List[torch.Tensor], targets: List[torch.Tensor],
                   nms_radius: int, top_k: int, device: torch.device) -> float:
    """Fraction of detections within one cell of a target cell (mean over views)."""
    vals = []
    with torch.no_grad():
        for d, t in zip(descs, targets):
            s = net(d.to(device, torch.float32))[0, 0].cpu()
            _, idx = detect(s, nms_radius, top_k)
            if idx.numel() == 0:
                continue
            near = F.max_pool2d(t[None, None], 3, stride=1, padding=1)[0, 0].reshape(-1)
            vals.append(float(near[idx].mean()))
    return float(np.mean(vals)) if vals else 0.0


def train_detector(descs: List[torch.Tensor], targets: List[torch.Tensor], dim: int,
                   conf: DetectorConf) -> Tuple[SceneDetector, Dict[str, float]]:
    """Fit a :class:`SceneDetector` to the targets; returns it (eval mode) and statistics."""
    torch.manual_seed(conf.seed)
    dev = torch.device(conf.device)
    net = SceneDetector(dim, conf.upsample).to(dev)
    opt = torch.optim.Adam(net.parameters(), lr=conf.lr)
    pos = float(sum(t.sum() for t in targets))
    tot = float(sum(t.numel() for t in targets))
    pos_weight = float(np.clip((tot - pos) / max(pos, 1.0), 1.0, conf.max_pos_weight))
    groups: Dict[Tuple[int, ...], List[int]] = {}
    for i, d in enumerate(descs):
        groups.setdefault(tuple(d.shape), []).append(i)
    keys = sorted(groups)
    rng = np.random.default_rng(conf.seed)
    pw = torch.tensor(pos_weight, device=dev)
    ema = None
    net.train()
    for step in tqdm(range(conf.steps), desc='detector', unit='step', disable=conf.steps < 50):
        g = groups[keys[rng.integers(len(keys))]]
        b = rng.choice(g, size=min(conf.batch, len(g)), replace=False)
        x = torch.stack([descs[i] for i in b]).to(dev, torch.float32)
        y = torch.stack([targets[i] for i in b])[:, None].to(dev)
        loss = F.binary_cross_entropy_with_logits(net.logits(x), y, pos_weight=pw)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        v = loss.item()
        ema = v if ema is None else 0.98 * ema + 0.02 * v
    net.eval()
    stats = {'final_loss': ema if ema is not None else float('nan'), 'pos_weight': pos_weight,
             'positive_fraction': pos / max(tot, 1.0), 'views': len(descs),
             'precision': precision_at_k(net, descs, targets, conf.nms_radius, conf.top_k, dev)}
    return net.cpu(), stats


def main(conf: DetectorConf, dataset: Union[Dataset, PathLike], descriptors: PathLike,
         field_path: PathLike, landmarks_path: PathLike, export_dir: PathLike,
         overwrite: bool = False) -> Path:
    """
    Train the scene detector.

    :param conf: settings.
    :param dataset: a dataset or its path.
    :param descriptors: descriptor cache directory.
    :param field_path: ``field.safetensors``.
    :param landmarks_path: ``landmarks.safetensors``.
    :param export_dir: output directory.
    :param overwrite: retrain even if a result exists.
    :return: path of ``detector.safetensors``.
    """
    out = Path(export_dir) / 'detector.safetensors'
    if reuse_output(logger, 'train_detector', conf, out, overwrite):
        return out
    t0 = time.perf_counter()
    ds = as_dataset(dataset)
    cache = DescriptorCache(descriptors)
    field = load_field(field_path, conf.device)
    ids = landmarks_mod.load(landmarks_path)
    descs, targets = make_targets(field, ids, ds.split('train'), cache, conf)
    t1 = time.perf_counter()
    net, stats = train_detector(descs, targets, field.dim, conf)
    stats.update(targets_s=t1 - t0, train_s=time.perf_counter() - t1)
    Path(export_dir).mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(out),
              metadata={'dim': str(field.dim), 'upsample': str(conf.upsample)})
    (Path(export_dir) / 'detector.json').write_text(json.dumps(stats, indent=1))
    logger.info('train_detector: loss %.4f, precision@%d %.3f over %d views, %.1f s -> %s',
                stats['final_loss'], conf.top_k, stats['precision'], stats['views'],
                time.perf_counter() - t0, out)
    return out


def load(path: PathLike) -> Dict[str, torch.Tensor]:
    """State dict of a ``detector.safetensors`` file."""
    return load_file(str(path))


def _parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description='Train the LiteLoc scene detector.')
    p.add_argument('--dataset', type=Path, required=True)
    p.add_argument('--descriptors', type=Path, required=True)
    p.add_argument('--field', type=Path, required=True)
    p.add_argument('--landmarks', type=Path, required=True)
    p.add_argument('--export_dir', type=Path, required=True)
    p.add_argument('--steps', type=int, default=DetectorConf.steps)
    p.add_argument('--overwrite', action='store_true')
    return p.parse_args(argv)


if __name__ == '__main__':
    logging.basicConfig(level=logging.INFO)
    a = _parse_args()
    main(DetectorConf(steps=a.steps), a.dataset, a.descriptors, a.field, a.landmarks,
         a.export_dir, overwrite=a.overwrite)
