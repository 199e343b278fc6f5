# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The last step: real keypoints matched to the nearest keyframes' under the dense pose.

The dense stage matches the query to renders of the field, whose residual (about 0.05 in
cosine near the mapping views) is larger than the sub-cell signal of the 1/8 descriptors, so
it settles about 2 px from the truth. This step matches real to real instead: the query's
XFeat keypoints against the stored keypoints of the keyframes nearest the dense pose
(:mod:`liteloc_ros.mapping.view_points`), each keyframe point searched for only within
``keypoints.radius_px`` of where the dense pose projects it (guided matching, mutual best
descriptor), then PnP-RANSAC with a tight threshold and a non-linear refinement on the
matches. The refined pose replaces the dense one only when it has the inliers and stays near
it (``docs/decisions/localization.md``).
"""

import logging
from typing import Dict, Tuple

import numpy as np
import torch

from .config import KeypointsConf, pixel_scale
from .dense import pose_step
from .pnp import estimate_pose
from .profiling import Timer
from .results import Estimate, QueryFeatures
from .view_match import ViewMatcher
from ..camera import Camera
from ..geometry import camera_center

logger = logging.getLogger(__name__)

#: Keyframe distance: one keyframe spacing of the mapping stage, 10 cm or 10 degrees.
SPACING_M, SPACING_DEG = 0.1, 10.0


class KeypointStep:
    """
    The keyframes of one map, and :meth:`run`, which refines a pose on their keypoints.

    :param matcher: the map's keyframes and their points (:class:`ViewMatcher`)
    """

    def __init__(self, matcher: ViewMatcher):
        self.matcher = matcher
        self.available = matcher.available
        if not self.available:
            return
        T = matcher.views.T_cw[matcher.frames]
        self.centres = np.stack([camera_center(T_cw) for T_cw in T])
        self.axes = T[:, 2, :3]                                   # viewing directions

    def nearest(self, T_cw: np.ndarray, k: int, max_spacings: float) -> np.ndarray:
        """
        Return up to ``k`` keyframes near a pose, nearest first.

        Distance in keyframe spacings: centre distance / :data:`SPACING_M` plus viewing
        angle / :data:`SPACING_DEG`; only keyframes within ``max_spacings``.
        """
        c = camera_center(T_cw)
        ang = np.degrees(np.arccos(np.clip(self.axes @ T_cw[2, :3], -1.0, 1.0)))
        d = np.linalg.norm(self.centres - c, axis=1) / SPACING_M + ang / SPACING_DEG
        order = np.argsort(d, kind='stable')[:k]
        return order[d[order] <= max_spacings]

    def run(self, query: QueryFeatures, est: Estimate, conf: KeypointsConf,
            times: Dict[str, float]) -> Tuple[Estimate, str]:
        """
        Refine a pose on the query's keypoints matched to the keyframes nearest it.

        :param query: the query (its keypoints, of the same turned camera as ``est``)
        :param est: the dense stage's estimate
        :param conf: the ``keypoints`` options
        :return: ``(estimate, why not)``: the refined estimate and '' when it is kept, else
            ``est`` and why not
        """
        if not (conf.enabled and self.available) or query.keypoints is None:
            return est, 'off'
        keys = self.nearest(est.T_cw, conf.keyframes, conf.max_spacings)
        if not len(keys):
            return est, f'no keyframe within keypoints.max_spacings = {conf.max_spacings:g}'
        with Timer(times, 'keypoint_step'):
            px = pixel_scale(query.camera)
            p2d, p3d = self.matches(query, est.T_cw, keys, conf, px)
            if len(p2d) < conf.min_inliers:
                return est, f'{len(p2d)} guided matches, fewer than keypoints.min_inliers'
            res = estimate_pose(p2d, p3d, query.camera, threshold_px=conf.threshold_px * px,
                                min_inliers=conf.min_inliers)
            if not res.success:
                return est, f'keypoint PnP: {res.reason}'
            dt, dr = pose_step(res.T_cw, est.T_cw)
            if dt > conf.max_move_m or dr > conf.max_move_deg:
                return est, (f'keypoint pose {dt:.3f} m / {dr:.2f} deg from the dense pose, '
                             f'beyond keypoints.max_move_m / _deg')
        inl = res.inliers
        logger.debug('keypoint step: %d of %d guided matches, moved %.4f m / %.3f deg',
                     res.num_inliers, len(p2d), dt, dr)
        return Estimate(res.T_cw, p2d[inl], p3d[inl], int(res.num_inliers), len(p2d),
                        len(p2d)), ''

    def matches(self, query: QueryFeatures, T_cw: np.ndarray, keys: np.ndarray,
                conf: KeypointsConf, px: float) -> Tuple[np.ndarray, np.ndarray]:
        """
        Guided matches of the query's keypoints to keyframes ``keys`` under ``T_cw``, pooled.

        :return: ``(query pixels [M, 2], world points [M, 3])`` in the working camera
        """
        kp = query.keypoints.get()
        cam = query.camera
        scale = torch.tensor([cam.width / kp.size[0], cam.height / kp.size[1]])
        q_uv, q_desc = kp.uv.float() * scale, kp.desc.float()
        p2d, p3d = [], []
        for j in keys:
            a, b = int(self.matcher.offsets[j]), int(self.matcher.offsets[j + 1])
            X = self.matcher.xyz[a:b]
            pairs = guided_pairs(X, self.matcher.desc[a:b], T_cw, cam, q_uv, q_desc,
                                 conf.radius_px * px, conf.min_similarity)
            p2d.append(q_uv[pairs[:, 1]].double().numpy())
            p3d.append(X[pairs[:, 0].numpy()])
        return np.concatenate(p2d), np.concatenate(p3d)


def guided_pairs(X: np.ndarray, X_desc: torch.Tensor, T_cw: np.ndarray, camera: Camera,
                 q_uv: torch.Tensor, q_desc: torch.Tensor, radius: float,
                 min_similarity: float) -> torch.Tensor:
    """
    Mutual best descriptor matches between points and keypoints within a radius of each other.

    :param X: world points ``[N, 3]`` and their descriptors ``X_desc [N, D]`` (unit)
    :param T_cw: the pose that projects them into the query
    :param q_uv: query keypoints ``[M, 2]`` (pixels of ``camera``), descriptors ``[M, D]``
    :param radius: search radius (pixels)
    :param min_similarity: least cosine of a pair
    :return: ``[K, 2]`` long: (point index, keypoint index)
    """
    uv, front = camera.project(X @ T_cw[:3, :3].T + T_cw[:3, 3])
    uv, front = torch.from_numpy(uv).float(), torch.from_numpy(front)
    sim = X_desc @ q_desc.T                                           # [N, M]
    far = (torch.cdist(uv, q_uv) > radius) | ~front[:, None]
    sim = sim.masked_fill(far, -2.0)
    best_q = sim.argmax(dim=1)
    best_p = sim.argmax(dim=0)
    i = torch.arange(len(X))
    keep = (best_p[best_q] == i) & (sim[i, best_q] >= min_similarity)
    return torch.stack([i[keep], best_q[keep]], dim=1)
