# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The map's mapping views as localization starts: retrieval, what each view sees, its up.

:class:`MapViews` answers three questions about the mapping cameras a map stores: which of
them a query looks most like (VLAD vectors, :mod:`liteloc_ros.retrieval`), which landmarks
they see (inside their frusta, no occlusion test), and which way is up in the map (their mean
up vector), for starts when the sparse stage finds none and for upright queries.
"""

from typing import Dict, Optional, Sequence

import numpy as np
import torch

from ..retrieval import vlad


class MapViews:
    """
    The mapping views of one map.

    :param views: the map's ``views`` (``T_cw``, ``K``, ``size``; empty when it has none)
    :param retrieval: the map's ``retrieval`` (``centres``, ``global``; empty when none)
    :param landmark_xyz: world points of the landmarks ``[L, 3]``
    """

    def __init__(self, views: Dict[str, torch.Tensor], retrieval: Dict[str, torch.Tensor],
                 landmark_xyz: np.ndarray):
        self.T_cw = views['T_cw'].numpy() if views else np.zeros((0, 4, 4))
        self.K = views['K'].numpy() if views else np.zeros((0, 3, 3))
        self.size = views['size'].numpy() if views else np.zeros((0, 2), np.int64)
        self.centres = retrieval['centres'].float() if retrieval else None
        self.vectors = retrieval['global'].float() if retrieval else None
        self.landmark_xyz = landmark_xyz
        self.up = _mean_up(self.T_cw) if len(self.T_cw) else None

    @property
    def can_retrieve(self) -> bool:
        """Whether the map holds global descriptors of its views."""
        return self.vectors is not None and len(self.vectors) > 0

    def nearest(self, desc: torch.Tensor, k: int,
                among: Optional[Sequence[int]] = None) -> np.ndarray:
        """
        Return the ``k`` views whose global descriptors are nearest the query's.

        :param desc: the query's descriptor map ``[D, h, w]``
        :param k: views wanted
        :param among: only these views (e.g. the keyframes of the view points)
        :return: up to ``k`` view indices, most similar first (empty without retrieval); with
            ``among``, positions in ``among``
        """
        if not self.can_retrieve:
            return np.zeros(0, np.int64)
        q = vlad(desc, self.centres)
        vectors = self.vectors if among is None else self.vectors[torch.as_tensor(among)]
        sim = vectors @ q.to(vectors.device)
        return torch.topk(sim, min(k, len(sim))).indices.cpu().numpy()

    def visible_landmarks(self, idx: Sequence[int], max_depth_m: float) -> np.ndarray:
        """
        Landmarks inside the frustum of any of the views ``idx`` (no occlusion test).

        :param idx: view indices
        :param max_depth_m: farthest camera-frame depth counted as seen (metres)
        :return: sorted landmark indices
        """
        seen = np.zeros(len(self.landmark_xyz), bool)
        for i in idx:
            T, K, (w, h) = self.T_cw[i], self.K[i], self.size[i]
            X = self.landmark_xyz @ T[:3, :3].T + T[:3, 3]
            z = X[:, 2]
            front = (z > 1e-3) & (z < max_depth_m)
            uv = X[front] @ K.T
            uv = uv[:, :2] / uv[:, 2:]
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            seen[np.flatnonzero(front)[inside]] = True
        return np.flatnonzero(seen)


def _mean_up(T_cw: np.ndarray) -> Optional[np.ndarray]:
    """Return the unit mean of the cameras' up vectors (their -y in the world), or None."""
    up = -T_cw[:, 1, :3]              # row 1 of R_cw is the camera's y axis in the world
    m = up.mean(axis=0)
    n = np.linalg.norm(m)
    return m / n if n > 1e-6 else None
