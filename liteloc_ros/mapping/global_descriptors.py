# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Mapping stage 6: one global descriptor per mapping view, for the localizer's retrieval.

A VLAD codebook is fitted to descriptors sampled from the training views' descriptor maps
(:func:`liteloc_ros.retrieval.fit_codebook`), and each training view's map is aggregated over
it (:func:`liteloc_ros.retrieval.vlad`). When the sparse stage finds no start, the localizer
starts from the mapping views whose vectors are nearest the query's. Output:
``global_descriptors.safetensors`` with ``centres`` [k, D] float32 and ``global`` [V, k * D]
float16, in the order of the dataset's training frames (the map's ``views``).
"""

from dataclasses import dataclass
import logging
from pathlib import Path
import time
from typing import Dict, Union

import numpy as np
from safetensors.torch import load_file, save_file
import torch
from tqdm import tqdm

from ._stage import as_dataset, reuse_output
from .descriptors import DescriptorCache
from ..datasets import Dataset
from ..retrieval import CODEBOOK_SIZE, fit_codebook, vlad

logger = logging.getLogger(__name__)

PathLike = Union[str, Path]


@dataclass
class GlobalDescriptorConf:
    """
    Settings of the global descriptors.

    :param codebook: VLAD words.
    :param sample_views: training views the codebook's descriptors are drawn from (evenly
        spaced).
    :param per_view: descriptors drawn from each of them (seeded).
    :param seed: sampling and k-means seed.
    """

    codebook: int = CODEBOOK_SIZE
    sample_views: int = 100
    per_view: int = 256
    seed: int = 0


def main(conf: GlobalDescriptorConf, dataset: Union[Dataset, PathLike], descriptors: PathLike,
         export_dir: PathLike, overwrite: bool = False) -> Path:
    """
    Fit the codebook and describe every training view.

    :param conf: settings.
    :param dataset: a dataset or its path.
    :param descriptors: descriptor cache directory (stage 1).
    :param export_dir: output directory.
    :param overwrite: recompute an existing output.
    :return: path of ``global_descriptors.safetensors``.
    """
    out = Path(export_dir) / 'global_descriptors.safetensors'
    if reuse_output(logger, 'global descriptors', conf, out, overwrite):
        return out
    t0 = time.perf_counter()
    frames = as_dataset(dataset).split('train')
    cache = DescriptorCache(descriptors)
    rng = np.random.default_rng(conf.seed)
    sample = []
    for i in np.unique(np.linspace(0, len(frames) - 1, min(conf.sample_views, len(frames)))
                       .astype(int)):
        d = cache.load(frames[i].name).flatten(1).T.numpy()
        sample.append(d[rng.choice(len(d), min(conf.per_view, len(d)), replace=False)])
    sample = np.concatenate(sample)
    sample /= np.maximum(np.linalg.norm(sample, axis=1, keepdims=True), 1e-12)
    centres = torch.from_numpy(fit_codebook(sample, conf.codebook, conf.seed))
    vectors = torch.stack([vlad(cache.load(f.name), centres) for f in
                           tqdm(frames, desc='global descriptors', unit='view',
                                disable=len(frames) < 50)])
    Path(export_dir).mkdir(parents=True, exist_ok=True)
    save_file({'centres': centres.contiguous(), 'global': vectors.half().contiguous()},
              str(out))
    logger.info('global descriptors: %d views, %d words, %.1f s -> %s', len(frames),
                conf.codebook, time.perf_counter() - t0, out)
    return out


def load(path: PathLike) -> Dict[str, torch.Tensor]:
    """``{'centres', 'global'}`` of a ``global_descriptors.safetensors`` file."""
    return load_file(str(path))
