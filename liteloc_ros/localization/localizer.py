# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Sparse-to-dense localization of one image against a LiteLoc map (the only stateful component).

Pipeline of :meth:`Localizer.localize` (``docs/design.md``); the options of each step are the
sub-config of :class:`~liteloc_ros.localization.config.LocalizerConfig` named in brackets:

1. The image is undistorted (when the camera has distortion) and resized to the map's
   descriptor input size; everything below works in that pinhole "working" camera, and the
   pose, being independent of the image scale, is reported for the caller's camera. The
   image is turned upright about its optical axis by its prior's roll, or by the roll of a
   measured up direction (an IMU's gravity) [``roll``]; a query that fails is tried again
   turned by the roll hypotheses (:mod:`.upright`).
2. Sparse stage [``sparse``]: scene detector keypoints on the query descriptor map,
   descriptors sampled there, cosine top-k against the map's landmarks, PnP-RANSAC -> up to
   ``sparse.hypotheses`` coarse poses (each next one from the matches the previous ones did
   not explain), tried in turn by the dense stage; without a dense confirmation a sparse pose
   is a result only when its inliers pin it down (``sparse.support_max_m``, and
   ``dense.require`` off). With [``retrieval``] on, when no sparse start is kept, the mapping
   views nearest by global descriptor give more starts (:mod:`.views`).
3. Dense stage [``dense``], at most ``dense.iters`` times from the sparse pose (or the prior,
   [``prior``]): render features, depth and alpha at the current pose, coarse dual-softmax MNN
   on the 1/8 grids [``dense.coarse``], fine MNN in the windows under the coarse matches
   [``dense.fine``], rendered pixels lifted to 3D with the rendered depth, K-means condensing
   [``dense.condense``], PnP-RANSAC, acceptance of the step; it stops early once a step is
   negligible or no longer gains inliers; with ``dense.final_downsample``, one more iteration
   from the converged pose renders at that finer resolution. With ``dense.min_texture`` flat
   query cells are not matched; a per-view start whose own roll is large is refined on the
   query described again upright by it (``roll.from_matched``).
4. Keypoint step [``keypoints``]: the query's keypoints matched to the keyframes nearest the
   dense pose, each keyframe point only near where that pose projects it, and the pose solved
   again on them (:mod:`.keypoint_step`).
5. Covariance of the final pose from its inliers
   (:func:`liteloc_ros.localization.covariance.pose_covariance`).

The steps are also public for frame-to-frame tracking
(:class:`liteloc_ros.localization.tracking.Tracker`): :meth:`Localizer.describe` (step 1 and
the descriptors), :meth:`Localizer.localize_features` (steps 2-5 on described features) and
:meth:`Localizer.refine` (steps 3 and 5 from a given pose, the first iteration optionally
local).

Threads: the localizer never changes torch's thread count; set ``torch.set_num_threads`` in the
caller (the ROS node, the evaluation CLI). Condensing with ``dense.condense.backend='faiss'``
uses faiss' OpenMP threads, also left to the caller (``faiss.omp_set_num_threads``). Importing
``liteloc_ros`` sets ``OMP_WAIT_POLICY=PASSIVE`` unless it is already set, because spinning
OpenMP pools of torch and numba starve each other.
"""

import itertools
import logging
from pathlib import Path
import time
from typing import Dict, Iterator, List, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from . import allocator, profiling, warm_up
from .config import LocalizerConfig, pixel_scale
from .covariance import pose_covariance
from .dense import DenseStage, pose_step, train_scale
from .dense_view import DenseView
from .keypoint_step import KeypointStep
from .profiling import Timer
from .query import check_inputs, describe_working, working_view
from .results import Estimate, LocalizationResult, QueryFeatures, TIME_KEYS, validate_pose
from .sparse import Hypothesis, SparseStage
from .starts import AttemptLog, Start
from .upright import roll_deg, turn_estimate_back, turn_pose, turn_result_back, up_roll
from .view_match import matched_starts, ViewMatcher
from .views import MapViews
from ..camera import Camera
from ..mapfile import load_map
from ..networks.detector import SceneDetector
from ..networks.features import DescriptorExtractor

logger = logging.getLogger(__name__)


class Localizer:
    """
    Localizes images against one LiteLoc map, loaded once.

    With ``config.reuse_freed_memory`` (the default) the constructor calls
    :func:`.allocator.reuse_freed_memory`, a process-wide allocator setting.

    :param map_or_path: a :class:`liteloc_ros.mapfile.LiteLocMap` or the path of a map file
    :param config: options (:class:`LocalizerConfig`)
    """

    def __init__(self, map_or_path, config: Optional[LocalizerConfig] = None):
        config = config if config is not None else LocalizerConfig()
        self._config = config
        self.device = torch.device(config.device)
        if config.reuse_freed_memory:
            allocator.reuse_freed_memory()
        if isinstance(map_or_path, (str, Path)):
            self.map = load_map(map_or_path, device=self.device)
        else:
            self.map = map_or_path
        m = self.map
        self.field = m.field.to(device=self.device, dtype=torch.float32)
        backbone = m.meta.get('backbone') if isinstance(m.meta, dict) else None
        if not isinstance(backbone, dict):
            raise ValueError('map meta lacks the backbone info {name, dim, stride, long_side}')
        self.extractor = DescriptorExtractor.from_info(
            backbone, weights=self.config.descriptor_weights, device=self.device,
            precision=self.config.precision)
        if self.extractor.dim != self.field.dim:
            raise ValueError(f'map features are {self.field.dim}-D but the backbone gives '
                             f'{self.extractor.dim}-D descriptors')
        self.stride = int(self.extractor.stride)
        self.detector = SceneDetector.from_state_dict(
            {k: v.to(self.device) for k, v in m.detector_state.items()}).to(self.device)
        ids = torch.as_tensor(m.landmark_ids, dtype=torch.long, device=self.device)
        if ids.numel() == 0:
            raise ValueError('map has no landmarks')
        self.landmark_desc = F.normalize(self.field.features[ids].float(), dim=1)
        self.landmark_xyz = self.field.means[ids].detach().cpu().double().numpy()
        self.sparse = SparseStage(self.detector, self.landmark_desc, self.landmark_xyz,
                                  self.stride, config)
        self.dense = DenseStage(self.field, self.stride, config, train_scale(m.meta))
        view_tensors = getattr(m, 'views', {}) or {}
        self.views = MapViews(view_tensors, getattr(m, 'retrieval', {}) or {}, self.landmark_xyz)
        if not self.views.can_retrieve:
            logger.info('the map has no global descriptors of its views: no retrieval starts')
        self.view_matcher = ViewMatcher(getattr(m, 'points', {}) or {}, view_tensors, self.views)
        self.keypoint_step = KeypointStep(self.view_matcher)
        if not self.view_matcher.available:
            logger.info('the map has no view points: no per-view matching starts')
        logger.info('localizer ready: %d Gaussians, %d landmarks, %s backbone, device %s',
                    self.field.num, ids.numel(), self.extractor.name, self.device)

    @property
    def config(self) -> LocalizerConfig:
        """Return the options; setting them applies from the next query on, to every stage."""
        return self._config

    @config.setter
    def config(self, config: LocalizerConfig) -> None:
        self._config = self.sparse.config = self.dense.config = config

    # ------------------------------------------------------------------ public API

    def localize(self, image_rgb: np.ndarray, camera: Camera,
                 prior_T_cw: Optional[np.ndarray] = None,
                 up: Optional[np.ndarray] = None) -> LocalizationResult:
        """
        Pose of the camera that took ``image_rgb``.

        :param image_rgb: RGB image, uint8 [H, W, 3], the size of ``camera``
        :param camera: intrinsics of the image (distortion allowed)
        :param prior_T_cw: optional world-to-camera prior pose (see ``config.prior.mode``)
        :param up: optional up direction (gravity's opposite) measured in the camera's axes,
            e.g. by an IMU; it tells the roll when there is no prior (:meth:`gravity_turn`)
        :return: the result; a failure has ``success=False``, a ``reason`` and no pose
        :raises ValueError: on an invalid image, camera, prior or up

        The image is described upright (``config.roll``): turned by the prior's roll against
        the map's up when there is a prior, else by the roll ``up`` measures; when that fails,
        turned by the roll hypotheses (:meth:`localize_turned`; not after a measured roll,
        which they cannot better) before the retrieval starts are tried upright; the upright
        failure's reason is kept.
        """
        t0 = time.perf_counter()
        if prior_T_cw is not None:
            prior_T_cw = validate_pose(prior_T_cw, 'prior_T_cw')
        turn, gravity = self.upright_turn(prior_T_cw), self.gravity_turn(up)
        measured = turn is None and gravity is not None
        turn = (gravity if measured else turn) or 0.0
        query = self.describe(image_rgb, camera, turn)
        turns = bool(self.config.roll.hypotheses) and not measured
        result = self.localize_features(query, prior_T_cw, t0, retrieve=not turns)
        if not result.success and turns:
            turned = self.localize_turned(image_rgb, camera, prior_T_cw, turn, t0,
                                          beat=result.sparse_inliers, upright=query)
            if turned is not None:
                result = turned
            elif self.config.retrieval.enabled and self.views.can_retrieve:
                result = self.localize_features(query, prior_T_cw, t0)    # now with them
        result.times['total'] = time.perf_counter() - t0
        return result

    def localize_turned(self, image_rgb: np.ndarray, camera: Camera,
                        prior: Optional[np.ndarray], tried: float,
                        start_time: Optional[float] = None, beat: int = 0,
                        upright: Optional[QueryFeatures] = None
                        ) -> Optional[LocalizationResult]:
        """
        Localize the image turned by each ``roll.hypotheses`` angle but ``tried``.

        The ``roll.max_tries`` turns with the most evidence, more than the turn tried (a cheap
        ranking that puts the upright one first), are tried in that order until one localizes
        (:meth:`localize` after an upright failure; a tracker when relocalizing). The evidence
        is the per-view matches to the retrieved keyframes (:meth:`ViewMatcher.turn_score`)
        where per-view matching runs, else the sparse stage's inliers (too few to tell on far
        views, where the landmarks' matches are mostly wrong).

        :param prior: validated world-to-camera prior, or None
        :param tried: the turn (degrees) already tried
        :param start_time: ``time.perf_counter()`` the query started at (default: now)
        :param beat: the sparse inliers of the turn tried: a turn with no more is not the
            image's upright (the query failed for another reason) and is not localized
        :param upright: the query of the turn tried, whose per-view evidence a turn must beat
            (without it, any turn's does)
        :return: the first successful result (its ``turn_deg`` says which), None when none
        """
        t0 = time.perf_counter() if start_time is None else start_time
        angles = [a for a in self.config.roll.hypotheses
                  if abs((a - tried + 180.0) % 360.0 - 180.0) >= 1.0]
        queries = [self.describe(image_rgb, camera, a) for a in angles]
        scores, beat = self._turn_scores(queries, beat, upright)
        for i in np.argsort(-np.asarray(scores), kind='stable')[:self.config.roll.max_tries]:
            if scores[i] <= beat:
                break
            result = self.localize_features(queries[i], prior, t0)
            if result.success:
                return result
        return None

    def _turn_scores(self, queries: List[QueryFeatures], beat: int,
                     upright: Optional[QueryFeatures]) -> Tuple[List[int], int]:
        """Return the evidence of each turned query and the one to beat (localize_turned)."""
        views = self.config.views
        if views.enabled and self.view_matcher.available:
            return ([self.view_matcher.turn_score(q, views) for q in queries],
                    0 if upright is None else self.view_matcher.turn_score(upright, views))
        scores = []
        for q in queries:
            with torch.inference_mode():
                scores.append(self.sparse.run(q.desc, q.camera, pixel_scale(q.camera),
                                              {k: 0.0 for k in TIME_KEYS})[2])
        return scores, beat

    def upright_turn(self, T_cw: Optional[np.ndarray]) -> Optional[float]:
        """
        Turn (degrees) that makes a camera at ``T_cw`` upright against the map's up.

        None when it cannot be told: without a pose, without the map's mapping views (no up)
        or with ``roll.use_prior`` off; 0 below ``roll.min_deg``.
        """
        rc = self.config.roll
        if T_cw is None or self.views.up is None or not rc.use_prior:
            return None
        turn = roll_deg(T_cw, self.views.up)
        return turn if abs(turn) >= rc.min_deg else 0.0

    def gravity_turn(self, up: Optional[np.ndarray]) -> Optional[float]:
        """
        Turn (degrees) that makes a camera upright by a measured up direction in its axes.

        The map's up is taken to be gravity's opposite (the mapping cameras were held level);
        None without ``up``, with ``roll.use_gravity`` off, or when ``up`` is too close to the
        optical axis to tell a roll; 0 below ``roll.min_deg``.

        :raises ValueError: when ``up`` is not a finite non-zero 3-vector
        """
        if up is None:
            return None
        turn = up_roll(up)
        if turn is None or not self.config.roll.use_gravity:
            return None
        return turn if abs(turn) >= self.config.roll.min_deg else 0.0

    def warm_up(self, camera: Optional[Camera] = None) -> float:
        """Run every stage once on a view of the map (:func:`.warm_up.warm_up`); seconds."""
        return warm_up.warm_up(self, camera)

    def warm_up_view(self, camera: Optional[Camera] = None
                     ) -> Tuple[QueryFeatures, np.ndarray]:
        """Run the single-shot stages once (:func:`.warm_up.warm_up_view`); its view."""
        return warm_up.warm_up_view(self, camera)

    def synthetic_query(self, like: QueryFeatures) -> Tuple[QueryFeatures, np.ndarray]:
        """Features and pose of a view of the map made from the field itself (:mod:`.warm_up`)."""
        return warm_up.synthetic_query(self, like)

    def describe(self, image_rgb: np.ndarray, camera: Camera,
                 turn_deg: float = 0.0) -> QueryFeatures:
        """
        Undistort and resize an image to the working camera and compute its descriptors.

        :param image_rgb: RGB image, uint8 [H, W, 3], the size of ``camera``
        :param camera: intrinsics of the image (distortion allowed)
        :param turn_deg: turn the working image about the optical axis by this much first
            (:func:`~liteloc_ros.localization.upright.turn_image`; see :meth:`upright_turn`)
        :return: the features, for :meth:`localize_features` or :meth:`refine`
        :raises ValueError: on an invalid image or camera
        """
        t0 = time.perf_counter()
        check_inputs(image_rgb, camera)
        with profiling.stage('descriptors'):
            image_w, cam_w = working_view(image_rgb, camera, self.extractor)
        return self._describe_working(image_w, cam_w, turn_deg, t0)

    def _describe_working(self, image_w: np.ndarray, cam_w: Camera, turn_deg: float,
                          t0: float, keypoints: bool = True) -> QueryFeatures:
        """Describe a working image turned by ``turn_deg`` (:func:`.query.describe_working`)."""
        views = self.config.views
        n = views.max_keypoints if keypoints and self.view_matcher.available and \
            views.enabled else 0
        return describe_working(self.extractor, image_w, cam_w, turn_deg, t0, n,
                                texture=self.config.dense.min_texture > 0)

    def localize_features(self, query: QueryFeatures, prior_T_cw: Optional[np.ndarray] = None,
                          start_time: Optional[float] = None,
                          keep_view: bool = False, retrieve: bool = True) -> LocalizationResult:
        """
        Single-shot localization of described features (:meth:`localize` after :meth:`describe`).

        :param query: features of :meth:`describe`
        :param prior_T_cw: optional world-to-camera prior pose (see ``config.prior.mode``)
        :param start_time: ``time.perf_counter()`` at which the query started (for
            ``times['total']``; default: now minus the description time)
        :param keep_view: return the last dense render in ``result.view`` (for a tracker)
        :param retrieve: try the retrieval starts (``config.retrieval``) when every other
            start fails; a tracker skips them while it has just tried them in vain
        :return: the result, ``mode='single_shot'``
        :raises ValueError: on an invalid prior
        """
        t0 = time.perf_counter() - query.seconds if start_time is None else start_time
        if prior_T_cw is not None:
            prior_T_cw = validate_pose(prior_T_cw, 'prior_T_cw')
        times = {k: 0.0 for k in TIME_KEYS}
        times['descriptors'] = query.seconds
        with torch.inference_mode():
            result = self._localize(query, turn_pose(prior_T_cw, query.turn_deg), times,
                                    retrieve)
        turn_result_back(result, query.camera, query.turn_deg)
        if not keep_view:
            result.view = None
        times['total'] = time.perf_counter() - t0
        result.times = times
        return result

    def refine(self, query: QueryFeatures, T_start: np.ndarray,
               first_radius: Optional[int] = None, max_iters: Optional[int] = None,
               first_view: Optional[DenseView] = None,
               max_offset: Optional[Tuple[float, float]] = None,
               stop_shift_px: float = 0.0, warp_px: float = 0.0,
               retry_all: bool = False,
               settle_px: Optional[float] = None) -> LocalizationResult:
        """
        Dense stage only, from a given pose (no sparse stage): tracking's step.

        :param query: features of :meth:`describe`
        :param T_start: world-to-camera pose the first dense iteration starts from
        :param first_radius: search radius (coarse cells) of the first iteration's coarse
            matching, 0: all-vs-all (None: ``dense.coarse.first_radius``). Later iterations
            follow ``dense.coarse.radius``. Unlike :meth:`localize`, a local first iteration
            that is not kept is not retried all-vs-all unless ``retry_all``: the caller
            relocalizes instead.
        :param max_iters: cap of dense iterations (None: ``dense.iters``; at least 1)
        :param first_view: a render to match the first iteration against instead of rendering
            at ``T_start`` (e.g. the previous frame's ``result.view``); its window is centred
            on where its content moves seen from ``T_start`` and widened by how unevenly it
            moves (:meth:`DenseView.image_shift`). Ignored when rendered for another camera.
        :param max_offset: ``(metres, degrees)``: an iteration whose pose is further than this
            from ``T_start`` is not kept (so a tracker's jump gate ends a lost attempt early)
        :param stop_shift_px: stop after a kept iteration whose pose moves the content of the
            render it matched by less than this (render pixels, 90th percentile,
            :meth:`DenseView.shift_px`): a render at the new pose would be nearly the same,
            and so would its matches and pose (0: off)
        :param warp_px: an iteration whose pose moves the content of the last render by less
            than this (render pixels, as ``stop_shift_px``) matches that render warped to the
            pose (:meth:`DenseView.warped`) instead of a new render (0: off)
        :param retry_all: match a local first iteration that is not kept again all-vs-all
            against the same render (one coarse pass, far cheaper than relocalizing)
        :param settle_px: refuse a pose no kept iteration moved by less than this (pixels at
            640 px; None: ``dense.settle_px``; 0: off), see ``dense.settle_px``
        :return: the result (``source='prior'`` on success, ``view`` set to the last render);
            ``times`` has no descriptor time
        :raises ValueError: on an invalid pose, radius, cap or shift
        """
        t0 = time.perf_counter()
        T_start = validate_pose(T_start, 'T_start')
        if first_radius is not None and (isinstance(first_radius, bool) or
                                         not isinstance(first_radius, (int, np.integer)) or
                                         first_radius < 0):
            raise ValueError(f'first_radius must be None or an integer >= 0, got '
                             f'{first_radius!r}')
        iters = self.config.dense.iters if max_iters is None else int(max_iters)
        if iters < 1:
            raise ValueError(f'refine needs at least one dense iteration, got {iters}')
        for name, v in (('stop_shift_px', stop_shift_px), ('warp_px', warp_px),
                        ('settle_px', 0.0 if settle_px is None else settle_px)):
            if not v >= 0:
                raise ValueError(f'{name} must be >= 0, got {v!r}')
        times = {k: 0.0 for k in TIME_KEYS}
        px = pixel_scale(query.camera)
        with torch.inference_mode():
            out = self.dense.run(query.desc, query.camera, turn_pose(T_start, query.turn_deg),
                                 px, times, texture=query.texture,
                                 first_radius=first_radius, iters=iters, retry_all=retry_all,
                                 first_view=first_view, max_offset=max_offset,
                                 stop_shift_px=stop_shift_px, warp_px=warp_px,
                                 settle_px=settle_px)
            if out.best is None:
                result = self._failure(f'dense stage rejected the start pose ({out.reason})')
            else:
                result = self._finish(out.best, query.camera, 'prior', 0)
        turn_result_back(result, query.camera, query.turn_deg)
        result.dense_iterations = out.iterations
        result.view = out.view
        times['total'] = time.perf_counter() - t0
        result.times = times
        return result

    # ------------------------------------------------------------------ internals

    def _failure(self, reason: str, sparse_inliers: int = 0) -> LocalizationResult:
        logger.debug('localization failed: %s', reason)
        return LocalizationResult(False, reason, None, None, 'none', sparse_inliers=sparse_inliers)

    def _localize(self, query: QueryFeatures, prior: Optional[np.ndarray],
                  times: Dict[str, float], retrieve: bool = True) -> LocalizationResult:
        """
        Run steps 2-5 of the pipeline on one described query (in its turned camera).

        Starts, in order, until the dense stage keeps one: the sparse hypotheses (or the
        prior); then, unless the first sparse pose stands alone (supported, ``dense.require``
        off), the retrieved mapping views' starts (:meth:`_retrieved_starts`).
        """
        cfg = self.config
        cam_w = query.camera
        px = pixel_scale(cam_w)
        use_prior = prior is not None and cfg.prior.mode != 'never'
        first, hyps, reason, sparse_inl = self._sparse_starts(query, prior, use_prior, px,
                                                              times)
        if cfg.dense.iters == 0:
            return self._sparse_only(first, reason, sparse_inl, cam_w)
        log = AttemptLog()
        if first is None and use_prior:
            starts = iter([('prior', prior, None)])
        else:   # the next hypotheses are computed only when the dense stage rejects one
            starts = (('sparse', h.estimate.T_cw, h) for h in
                      itertools.chain([] if first is None else [first], hyps))
        best = self._first_kept(query, starts, px, times, log)
        if best is None and first is not None and first.supported and not cfg.dense.require:
            result = self._finish(first.estimate, cam_w, 'sparse', sparse_inl,
                                  first.covariance)
        else:
            if best is None:
                best = self._first_kept(query, matched_starts(self.view_matcher, self.sparse,
                                                              query, px, times), px, times, log)
            if best is None and retrieve:
                best = self._first_kept(query, self._retrieved_starts(query, px, times),
                                        px, times, log)
            if best is not None:
                result = self._finish_dense(query, best[0], 'prior' if best[1] == 'prior'
                                            else 'dense', sparse_inl, times)
            else:
                result = self._failure(log.summary(reason), sparse_inl)
        result.attempts = log.attempts
        result.dense_iterations = log.iterations
        result.view = log.view
        return result

    def _sparse_starts(self, query: QueryFeatures, prior: Optional[np.ndarray],
                       use_prior: bool, px: float, times: Dict[str, float]
                       ) -> Tuple[Optional[Hypothesis], Iterator[Hypothesis], str, int]:
        """
        Run the sparse stage: its first hypothesis and the rest, ``(first, more, reason, inl)``.

        None when the prior is to be used alone (``prior.mode='always'``), when the sparse
        stage finds no pose, or when its pose is far from the prior (``prior.max_*``).
        """
        cfg = self.config
        if use_prior and cfg.prior.mode == 'always':
            return None, iter(()), '', 0
        hyps, reason, sparse_inl = self.sparse.run(query.desc, query.camera, px, times)
        first = next(hyps, None)
        if use_prior and first is not None:
            dt, dr = pose_step(first.estimate.T_cw, prior)
            if dt > cfg.prior.max_translation_m or dr > cfg.prior.max_rotation_deg:
                logger.debug('sparse pose %.2f m / %.1f deg from the prior: using the prior',
                             dt, dr)
                return None, iter(()), f'sparse pose {dt:.2f} m / {dr:.1f} deg from the ' \
                    'prior', sparse_inl
        return first, hyps, reason, sparse_inl

    def _sparse_only(self, first: Optional[Hypothesis], reason: str, sparse_inl: int,
                     cam_w: Camera) -> LocalizationResult:
        """Return the result with ``dense.iters=0``: the first sparse pose, if supported."""
        if first is None:
            return self._failure(reason or 'dense.iters is 0: nothing refines the prior',
                                 sparse_inl)
        if not first.supported:
            return self._failure(f'dense.iters is 0 and the sparse pose is not supported '
                                 f'({first.reason})', sparse_inl)
        return self._finish(first.estimate, cam_w, 'sparse', sparse_inl, first.covariance)

    def _first_kept(self, query: QueryFeatures, starts: Iterator[Start], px: float,
                    times: Dict[str, float], log: AttemptLog) -> Optional[Tuple[Estimate, str]]:
        """
        Run the dense stage from each start in turn: the first kept estimate and its kind.

        A start may be refined on the query turned upright by its own roll
        (:meth:`_upright_for`); its estimate is turned back to the query's camera.
        """
        turned: Dict[int, QueryFeatures] = {}
        for kind, T_start, hyp in starts:
            first_step = None
            if kind == 'view':
                rc = self.config.retrieval
                first_step = (rc.first_step_m, rc.first_step_deg)
            q, turn = self._upright_for(query, kind, T_start, times, turned)
            out = self.dense.run(q.desc, query.camera, turn_pose(T_start, turn), px, times,
                                 texture=q.texture, first_radius=0 if kind == 'view' else None,
                                 first_step=first_step)
            log.add(kind, T_start, hyp, out)
            if out.best is not None:
                if turn:
                    log.view = None             # rendered for the turned camera
                return turn_estimate_back(out.best, query.camera, turn), kind
        return None

    def _upright_for(self, query: QueryFeatures, kind: str, T_start: np.ndarray,
                     times: Dict[str, float], turned: Dict[int, QueryFeatures]
                     ) -> Tuple[QueryFeatures, float]:
        """
        Return the query the dense stage refines a start on, and its turn from ``query``.

        A per-view matching start (``roll.from_matched``) whose roll against the map's up is
        ``roll.min_deg`` or more: the query described again turned upright by that roll
        (whole degrees, once per query and turn, kept in ``turned``); otherwise the query.
        """
        rc = self.config.roll
        if kind != 'matched' or not rc.from_matched or query.image is None or \
                self.views.up is None:
            return query, 0.0
        turn = round(roll_deg(T_start, self.views.up))
        if abs(turn) < rc.min_deg:
            return query, 0.0
        if turn not in turned:
            t0 = time.perf_counter()
            turned[turn] = self._describe_working(query.image, query.camera,
                                                  query.turn_deg + turn, t0, keypoints=False)
            times['descriptors'] += time.perf_counter() - t0
        return turned[turn], float(turn)

    def _retrieved_starts(self, query: QueryFeatures, px: float, times: Dict[str, float]
                          ) -> Iterator[Start]:
        """
        Yield starts from the mapping views nearest the query (``config.retrieval``), lazily.

        First the sparse hypotheses on the landmarks those views see, then each view's pose.
        """
        rc = self.config.retrieval
        if not (rc.enabled and self.views.can_retrieve):
            return
        with Timer(times, 'retrieval'):
            idx = self.views.nearest(query.desc, rc.top_k)
            subset = self.views.visible_landmarks(idx, rc.max_depth_m) if rc.covisible else []
        if len(subset):
            hyps, _, _ = self.sparse.run(query.desc, query.camera, px, times, subset=subset)
            for h in hyps:
                yield 'covisible', h.estimate.T_cw, h
        if rc.view_starts:
            for i in idx:
                yield 'view', self.views.T_cw[i], None

    def _finish_dense(self, query: QueryFeatures, est: Estimate, source: str,
                      sparse_inliers: int, times: Dict[str, float]) -> LocalizationResult:
        """Build a dense estimate's result, refined by the keypoint step where it keeps one."""
        final, why = self.keypoint_step.run(query, est, self.config.keypoints, times)
        if why:
            logger.debug('keypoint step not kept: %s', why)
        result = self._finish(final, query.camera, source, sparse_inliers, dense=est)
        if final is not est:
            result.keypoint_inliers = final.num_inliers
        return result

    def _finish(self, est: Estimate, cam_w: Camera, source: str, sparse_inliers: int,
                cov: Optional[np.ndarray] = None,
                dense: Optional[Estimate] = None) -> LocalizationResult:
        """
        Build the result of a sparse (``source='sparse'``) or dense stage estimate.

        :param cov: the estimate's covariance when it is already known (a sparse hypothesis
            carries its own, scaled by ``sparse.covariance_scale``); else computed here
        :param dense: the dense estimate whose counts the result reports (default: ``est``;
            the keypoint step's estimate replaces its pose and inliers)
        """
        if cov is None:
            cov = self._covariance(est, cam_w)
        z = est.inliers_3d @ est.T_cw[2, :3] + est.T_cw[2, 3]
        depth = float(np.median(z)) if z.size else 0.0
        inliers = {'inliers_uv': est.inliers_2d, 'inliers_xyz': est.inliers_3d,
                   'working_camera': cam_w}
        if source == 'sparse':
            return LocalizationResult(True, '', est.T_cw, cov, source, sparse_inliers, 0, 0, 0,
                                      scene_depth_m=depth, **inliers)
        counts = est if dense is None else dense
        return LocalizationResult(True, '', est.T_cw, cov, source, sparse_inliers,
                                  counts.num_inliers, counts.num_matches, counts.num_pnp,
                                  scene_depth_m=depth, **inliers)

    def _covariance(self, est: Estimate, cam_w: Camera) -> np.ndarray:
        """Covariance of an estimate's pose from its inliers (:func:`pose_covariance`)."""
        return pose_covariance(est.T_cw, est.inliers_2d, est.inliers_3d, cam_w,
                               min_sigma_px=self.config.pose_min_sigma_px)
