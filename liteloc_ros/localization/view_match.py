# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Per-view matching: the query's keypoints against the retrieved keyframes, one at a time.

Far from the mapping path the query's nearest-neighbour matches against all landmarks are
mostly wrong; matched to one mapping view at a time by a matcher that reasons over both
images' keypoints (LighterGlue), most of them are right across 30-60 deg of viewpoint
(``docs/decisions/localization.md``). :class:`ViewMatcher` holds the map's view points
(:mod:`liteloc_ros.mapping.view_points`): it retrieves the keyframes nearest a query by global
descriptor and pools the matches to each, lifted through that keyframe's 3D points, for one
PnP-RANSAC (a query keypoint may reach several points, as in hloc).
"""

from dataclasses import replace
import logging
from typing import Dict, Iterator, List, NamedTuple, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from .config import ViewsConf
from .profiling import Timer
from .results import QueryFeatures
from .sparse import SparseStage
from .starts import Start
from .views import MapViews
from ..camera import Camera
from ..mapfile import decode_points, POINT_DESC_SCALE
from ..networks.keypoints import SparseFeatures
from ..networks.matchers import get_matcher, Matcher, MutualNearestMatcher

logger = logging.getLogger(__name__)


class PooledMatches(NamedTuple):
    """
    The query's matches to several keyframes, lifted to 3D.

    :param p2d: query pixels in the working camera ``[M, 2]`` float64
    :param p3d: their world points ``[M, 3]`` float64
    :param per_view: matches per keyframe, in the order retrieved
    """

    p2d: np.ndarray
    p3d: np.ndarray
    per_view: List[int]


class ViewMatcher:
    """
    The keyframes of one map with their keypoints, and the matcher between them and a query.

    The matcher is built on first use from the ``views`` options it is given, and again when
    they change (the node changes its configuration at run time).

    :param points: the map's ``points`` (:mod:`liteloc_ros.mapfile`; empty: none)
    :param view_tensors: the map's ``views`` (the keyframes' cameras and poses)
    :param views: the map's mapping views (their global descriptors retrieve the keyframes)
    """

    def __init__(self, points: Dict[str, torch.Tensor], view_tensors: Dict[str, torch.Tensor],
                 views: MapViews):
        self.frames = points['frames'].numpy() if points else np.zeros(0, np.int64)
        self.available = bool(len(self.frames) and views.can_retrieve)
        self.views = views
        self._matcher: Tuple[Optional[tuple], Optional[Matcher]] = (None, None)
        if not self.available:
            return
        self.offsets = points['offsets'].numpy()
        self.size = points['size'].numpy()
        uv, self.xyz = decode_points(points, view_tensors)
        self.uv = torch.from_numpy(uv)
        self.desc = F.normalize(points['desc'].float() / POINT_DESC_SCALE, dim=1)

    def matcher(self, config: ViewsConf) -> Matcher:
        """Return the matcher of ``config``, built once per choice of matcher and options."""
        key = (config.matcher, tuple(sorted(_matcher_options(config).items())))
        if self._matcher[0] != key:
            self._matcher = (key, get_matcher(config.matcher, **_matcher_options(config)))
        return self._matcher[1]

    def retrieve(self, desc: torch.Tensor, k: int) -> np.ndarray:
        """Return the ``k`` keyframes (view point indices) most like a descriptor map."""
        return self.views.nearest(desc, k, among=self.frames)

    def turn_score(self, query: QueryFeatures, config: ViewsConf) -> int:
        """
        Count a query's mutual nearest-neighbour matches (ratio test) to its keyframes.

        The descriptors are not invariant to a turn of the image: the turn that makes a query
        upright matches its retrieved keyframes far better than the others, also where the
        landmarks' matches are too few to tell (far views). Milliseconds a turn.
        """
        if query.keypoints is None:
            return 0
        keys = self.retrieve(query.desc, config.top_k)
        mnn = MutualNearestMatcher(ratio=config.ratio)
        kp = query.keypoints.get()
        return int(sum(len(mnn(kp, self.keyframe(int(j)))[0]) for j in keys))

    def keyframe(self, j: int) -> SparseFeatures:
        """Return the keypoints of keyframe ``j`` as matcher input."""
        a, b = int(self.offsets[j]), int(self.offsets[j + 1])
        return SparseFeatures(self.uv[a:b], torch.ones(b - a), self.desc[a:b],
                              (int(self.size[j, 0]), int(self.size[j, 1])))

    def match(self, query: SparseFeatures, cam_w: Camera, keys: np.ndarray,
              config: ViewsConf) -> PooledMatches:
        """
        Match the query to each keyframe of ``keys`` and pool the lifted matches.

        :param query: the query's keypoints, pixels of its ``size``
        :param cam_w: the working camera (the pooled pixels are its)
        :param keys: keyframe indices, most similar first
        :param config: the ``views`` options (the matcher and its options)
        """
        matcher = self.matcher(config)
        scale = np.array([cam_w.width / query.size[0], cam_w.height / query.size[1]])
        p2d, p3d, per_view = [], [], []
        for j in keys:
            pairs, _ = matcher(query, self.keyframe(int(j)))
            pairs = pairs.numpy()
            per_view.append(len(pairs))
            p2d.append(query.uv[pairs[:, 0]].numpy() * scale)
            p3d.append(self.xyz[self.offsets[j] + pairs[:, 1]])
        if not per_view:
            return PooledMatches(np.zeros((0, 2)), np.zeros((0, 3)), [])
        return PooledMatches(np.concatenate(p2d), np.concatenate(p3d), per_view)


def _matcher_options(config: ViewsConf) -> Dict[str, float]:
    """Return the options of the configured matcher."""
    if config.matcher == 'lighterglue':
        return {'min_confidence': config.min_confidence}
    return {'ratio': config.ratio}


def matched_starts(matcher: ViewMatcher, sparse: SparseStage, query: QueryFeatures, px: float,
                   times: Dict[str, float], hypotheses: int = 2) -> Iterator[Start]:
    """
    Yield the ``'matched'`` starts of a query, lazily: PnP hypotheses on its pooled matches.

    Nothing runs when per-view matching is off (``views.enabled``), the map has no view points
    or the query no keypoints. Each next hypothesis is computed from the matches the previous
    ones did not explain, under the ``views`` gates (the support bounds are the sparse
    stage's).

    :param sparse: the sparse stage (its configuration, hypothesis gates and covariance)
    :param hypotheses: most hypotheses yielded
    """
    cfg = sparse.config.views
    if not (cfg.enabled and matcher.available) or query.keypoints is None:
        return
    with Timer(times, 'view_matching'):
        keys = matcher.retrieve(query.desc, cfg.top_k)
        pooled = matcher.match(query.keypoints.get(), query.camera, keys, cfg)
    logger.debug('per-view matches %s to keyframes %s', pooled.per_view, keys.tolist())
    gates = replace(sparse.config.sparse, threshold_px=cfg.threshold_px,
                    min_inliers=cfg.min_inliers, min_inlier_ratio=cfg.min_inlier_ratio)
    left = np.arange(len(pooled.p2d))
    for _ in range(hypotheses):
        h, why, left, _ = sparse.hypothesis(pooled.p2d, pooled.p3d, left, query.camera, px,
                                            times, gates)
        if h is None:
            logger.debug('per-view matching: %s', why)
            return
        yield 'matched', h.estimate.T_cw, h
