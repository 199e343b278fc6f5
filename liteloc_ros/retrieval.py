# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Global image descriptors for retrieval: VLAD over the dense descriptor maps.

The map stores one VLAD vector per mapping view, aggregated from that view's descriptor map
(the backbone's, as the field was trained on) over a small codebook; a query aggregates its own
descriptor map over the same codebook, so the mapping views it most resembles are the nearest
vectors. Shared by the mapping pipeline (which writes them) and the localizer (which reads
them); the codebook is fitted by faiss' k-means on the unit sphere.
"""

from typing import Optional

import faiss
import numpy as np
import torch
import torch.nn.functional as F

#: Codebook size: 16 words of 64-D descriptors give 1,024-D vectors (2 KB a view in float16).
CODEBOOK_SIZE = 16


def fit_codebook(descriptors: np.ndarray, k: int = CODEBOOK_SIZE, seed: int = 0,
                 iters: int = 25) -> np.ndarray:
    """
    Fit the VLAD codebook: spherical k-means of descriptors sampled from the mapping views.

    :param descriptors: ``[N, D]`` L2-normalised descriptors (N >= k)
    :param k: number of words
    :param seed: k-means seed (a map is reproducible)
    :param iters: k-means iterations
    :return: ``[k, D]`` float32 unit centres
    :raises ValueError: with fewer descriptors than words
    """
    x = np.ascontiguousarray(descriptors, dtype=np.float32)
    if x.ndim != 2 or len(x) < k:
        raise ValueError(f'a {k}-word codebook needs at least {k} descriptors, got {x.shape}')
    km = faiss.Kmeans(x.shape[1], k, niter=iters, seed=seed, spherical=True, verbose=False,
                      max_points_per_centroid=4096)
    km.train(x)
    c = km.centroids.astype(np.float32)
    return c / np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-12)


def vlad(desc_map: torch.Tensor, centres: torch.Tensor,
         valid: Optional[torch.Tensor] = None) -> torch.Tensor:
    """
    VLAD vector of a descriptor map: residuals to the nearest word, summed per word.

    Intra-normalised per word, then signed square root and L2 normalisation, so that a few
    repeated textures do not dominate the similarity (the usual VLAD normalisations).

    :param desc_map: ``[D, h, w]`` descriptor map
    :param centres: ``[k, D]`` codebook (:func:`fit_codebook`)
    :param valid: optional ``[h, w]`` bool mask of the cells to aggregate
    :return: ``[k * D]`` float32 unit vector (zeros when no cell is valid)
    """
    x = F.normalize(desc_map.float().flatten(1).T, dim=1)            # [h*w, D]
    if valid is not None:
        x = x[valid.flatten()]
    c = centres.to(x.device, torch.float32)
    v = torch.zeros_like(c)
    if len(x):
        word = (x @ c.T).argmax(dim=1)
        v.index_add_(0, word, x - c[word])
    v = F.normalize(v, dim=1)
    v = v.flatten()
    v = torch.sign(v) * v.abs().sqrt()
    return F.normalize(v, dim=0)
