# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The sparse stage: pose hypotheses from the scene detector's keypoints (:class:`SparseStage`).

Keypoints of the scene-specific detector on the query's descriptor map, descriptors sampled
there, cosine top-k against the map's landmarks [``sparse``], PnP-RANSAC; each next
hypothesis is solved from the matches the previous ones did not explain, and only when the
caller asks for it (the dense stage refused the previous one).
"""

from typing import Dict, Iterator, NamedTuple, Optional, Tuple

import numpy as np
import torch

from . import matching
from .config import LocalizerConfig, SparseConf
from .covariance import covariance_bounds, pose_covariance
from .pnp import estimate_pose
from .profiling import Timer
from .results import Estimate
from ..camera import Camera
from ..networks.detector import SceneDetector


class Hypothesis(NamedTuple):
    """
    One sparse pose for the dense stage to start from.

    :param estimate: the PnP pose with its inliers
    :param covariance: its covariance from those inliers
    :param supported: its inlier ratio and that covariance's 95 % bounds meet
        ``sparse.support_*``: it may be a result without a dense confirmation
    :param reason: its inlier count and bounds, for messages
    """

    estimate: Estimate
    covariance: np.ndarray
    supported: bool
    reason: str


class SparseStage:
    """
    The sparse stage of one map: :meth:`run` gives the pose hypotheses of a query.

    :param detector: the map's scene detector
    :param landmark_desc: L2-normalised landmark descriptors ``[L, D]``
    :param landmark_xyz: their world points ``[L, 3]`` float64
    :param stride: descriptor grid stride of the map's backbone (working pixels per cell)
    :param config: the localizer's options (``sparse``, ``pnp``, ``precision``,
        ``pose_min_sigma_px``)
    """

    def __init__(self, detector: SceneDetector, landmark_desc: torch.Tensor,
                 landmark_xyz: np.ndarray, stride: int, config: LocalizerConfig):
        self.detector, self.stride, self.config = detector, stride, config
        self.landmark_desc, self.landmark_xyz = landmark_desc, landmark_xyz

    def run(self, desc: torch.Tensor, cam_w: Camera, px: float, times: Dict[str, float],
            subset: Optional[np.ndarray] = None) -> Tuple[Iterator['Hypothesis'], str, int]:
        """
        Sparse stage: ``(pose hypotheses, best first; why there is none; first PnP inliers)``.

        The first hypothesis is computed here; each next one only when it is asked for.

        :param subset: match only against these landmarks (indices; None: all of them), e.g.
            those the retrieved mapping views see
        """
        cfg = self.config.sparse
        with Timer(times, 'detection'):
            nms = int(round(cfg.nms_radius_px / self.detector.stride))
            uv, _, _ = self.detector.detect(desc, nms_radius=nms, top_k=cfg.top_k)
        with Timer(times, 'sparse_matching'):
            qdesc = matching.sample_descriptors(desc, uv, self.stride)
            ids = None if subset is None else torch.as_tensor(subset, dtype=torch.long)
            lm = self.landmark_desc if ids is None else self.landmark_desc[ids]
            m = matching.sparse_match(qdesc, lm, cfg.min_similarity, cfg.ratio,
                                      candidates=cfg.candidates, mutual=cfg.mutual,
                                      precision=self.config.precision)
        if len(m) < cfg.min_inliers:
            return iter(()), f'{len(m)} sparse matches, fewer than {cfg.min_inliers}', 0
        p2d = uv[m.query_idx].double().cpu().numpy()
        lm_idx = m.landmark_idx.cpu().numpy()
        p3d = self.landmark_xyz[lm_idx if subset is None else np.asarray(subset)[lm_idx]]
        first, reason, left, n_inl = self.hypothesis(p2d, p3d, np.arange(len(p2d)), cam_w, px,
                                                     times)
        if first is None:
            return iter(()), reason, n_inl

        def more():
            nonlocal left
            yield first
            for _ in range(cfg.hypotheses - 1):
                h, _, left, _ = self.hypothesis(p2d, p3d, left, cam_w, px, times)
                if h is None:
                    return
                yield h
        return more(), '', n_inl

    def hypothesis(self, p2d: np.ndarray, p3d: np.ndarray, left: np.ndarray, cam_w: Camera,
                   px: float, times: Dict[str, float], gates: Optional[SparseConf] = None
                   ) -> Tuple[Optional['Hypothesis'], str, np.ndarray, int]:
        """
        PnP-RANSAC on the matches ``left``: ``(hypothesis, why none, left after it, inliers)``.

        The inlier ratio is taken over all matches, so later hypotheses meet the same gates.

        :param gates: the thresholds, inlier gates and support bounds (default
            ``config.sparse``; per-view matches bring their own)
        """
        cfg = self.config.sparse if gates is None else gates
        n = len(p2d)
        if len(left) < cfg.min_inliers:
            return None, f'{len(left)} sparse matches left', left, 0
        with Timer(times, 'sparse_pnp'):    # the ratio gate below counts every match
            pnp = self.config.pnp
            res = estimate_pose(p2d[left], p3d[left], cam_w, threshold_px=cfg.threshold_px * px,
                                max_iters=pnp.max_iters, min_iters=pnp.min_iters,
                                min_inliers=cfg.min_inliers, backend=pnp.backend)
        n_inl = int(res.num_inliers)
        if not res.success:
            return None, f'sparse PnP: {res.reason}', left, n_inl
        if n_inl < cfg.min_inlier_ratio * n:
            return (None, f'sparse PnP: {n_inl} inliers of {n} matches, below the ratio '
                    f'{cfg.min_inlier_ratio}', left, n_inl)
        inl = left[res.inliers]
        est = Estimate(res.T_cw, p2d[inl], p3d[inl], n_inl, n, n)
        cov = pose_covariance(est.T_cw, est.inliers_2d, est.inliers_3d, cam_w,
                              min_sigma_px=self.config.pose_min_sigma_px) * cfg.covariance_scale
        bound_m, bound_deg = covariance_bounds(cov)
        supported = (n_inl >= cfg.support_min_ratio * n and bound_m <= cfg.support_max_m
                     and bound_deg <= cfg.support_max_deg)
        why = f'{n_inl} inliers of {n} matches, 95 % bounds {bound_m:.3f} m / {bound_deg:.2f} deg'
        return Hypothesis(est, cov, supported, why), '', left[~res.inliers], n_inl
