# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The dense stage: render-and-match refinement of a start pose (:class:`DenseStage`).

Each iteration renders features, depth and alpha at the current pose [``dense``], matches the
query's 1/8 grid against the render pooled to it (coarse dual-softmax MNN, all-vs-all or in a
window [``dense.coarse``]), refines in the windows under the coarse matches [``dense.fine``],
lifts the rendered side to 3D with the rendered depth, condenses the matches by K-means
[``dense.condense``] and solves PnP-RANSAC; a step is kept only when it passes the gates
(:meth:`DenseStage.rejection`). The stage stops once a step is negligible or gains no inliers;
with ``dense.final_downsample`` one more iteration renders finer from the converged pose.
"""

import logging
from typing import Dict, List, NamedTuple, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from . import matching
from .condense import condense
from .config import LocalizerConfig
from .dense_view import cell_centres, DenseGrid, DenseView, lifting_depth, textured_cells
from .pnp import estimate_pose_ratio, PnPResult
from .profiling import Timer
from .results import Estimate
from ..camera import Camera
from ..gaussians.gaussian_field import GaussianField
from ..gaussians.rendering import EPS2D, render
from ..geometry import interpolate_pose, rotation_angle_deg

logger = logging.getLogger(__name__)


def pose_step(T_a: np.ndarray, T_b: np.ndarray) -> Tuple[float, float]:
    """Camera-centre distance (m) and rotation angle (deg) between two poses."""
    c_a = -T_a[:3, :3].T @ T_a[:3, 3]
    c_b = -T_b[:3, :3].T @ T_b[:3, 3]
    return float(np.linalg.norm(c_a - c_b)), rotation_angle_deg(T_a[:3, :3] @ T_b[:3, :3].T)


class Trial(NamedTuple):
    """
    One dense iteration's matches and PnP, before its acceptance checks.

    :param reason: why no PnP ran ('' when one did)
    :param pnp: the PnP result (None when none ran)
    :param q_uv: query pixels of the lifted dense matches [M, 2]
    :param X: their world points [M, 3]
    :param selected: indices of the matches given to the PnP (after condensing)
    :param centroids: the condensing's centroids, for the next iteration's warm start
    """

    reason: str
    pnp: Optional[PnPResult] = None
    q_uv: Optional[np.ndarray] = None
    X: Optional[np.ndarray] = None
    selected: Optional[np.ndarray] = None
    centroids: Optional[np.ndarray] = None

    def estimate(self) -> Estimate:
        """Return the trial's PnP pose with its inlier matches."""
        res, sel = self.pnp, self.selected
        return Estimate(res.T_cw, self.q_uv[sel][res.inliers], self.X[sel][res.inliers],
                        int(res.num_inliers), len(self.q_uv), len(sel))


class _Walk:
    """
    The kept iterations of one dense run: the best estimate, the pose to render next, moves.

    :param T_start: the start pose (rendered first)
    :param keep_best: ``dense.keep_best``
    :param damping: ``dense.damping``
    :param settle_px: the settle gate's threshold (0: off, and no damping): only moves that
        leave the stage unsettled are damped
    """

    def __init__(self, T_start: np.ndarray, keep_best: bool, damping: float,
                 settle_px: float):
        self.T, self.keep_best, self.damping = T_start, keep_best, damping
        self.settle_px = settle_px
        self.best: Optional[Estimate] = None
        self.best_ratio = 0.0
        self.moved: List[float] = []      # 640-px content motion of each kept iteration

    def keep(self, trial: 'Trial', view: DenseView, cell: int, scale: float
             ) -> Tuple[float, float, float, bool]:
        """
        Keep a solved iteration: ``(shift, step_m, step_deg, gained)``.

        :param view: the view it matched (its content's motion is the iteration's move)
        :param cell: render pixels per descriptor cell (the motion's sampling)
        :param scale: 640-px pixels per render pixel
        :return: the move of the view's content (render pixels), the pose step, and whether
            the inlier ratio is the best so far
        """
        res = trial.pnp
        step_m, step_deg = pose_step(res.T_cw, self.T)
        shift = view.shift_px(res.T_cw, cell)
        self.moved.append(shift * scale)
        ratio = res.num_inliers / len(trial.selected)
        gained = self.best is None or ratio > self.best_ratio
        if self.best is None or not self.keep_best or ratio >= self.best_ratio:
            self.best, self.best_ratio = trial.estimate(), ratio
        damp = self.damping < 1.0 and self.settle_px > 0 and len(self.moved) > 1 and \
            self.moved[-1] >= max(0.5 * self.moved[-2], self.settle_px)
        self.T = interpolate_pose(self.T, res.T_cw, self.damping) if damp else res.T_cw
        return shift, step_m, step_deg, gained


class DenseOutcome(NamedTuple):
    """
    What the dense stage ends with.

    :param best: the kept iteration with the best inlier ratio (``dense.keep_best``) or the
        last kept one; None when none was kept
    :param iterations: iterations run (kept or not)
    :param reason: why the last iteration run was not kept ('' when it was)
    :param view: the last render made (None when none was)
    """

    best: Optional[Estimate]
    iterations: int
    reason: str
    view: Optional[DenseView]


def train_scale(meta: dict) -> int:
    """
    Return the render scale a map's field was trained at (``meta['field']['train_scale']``).

    1 when the map does not say (maps made before the scale was recorded).

    :raises ValueError: when the map records one that is not a positive integer
    """
    scale = (meta.get('field') or {}).get('train_scale', 1)
    if isinstance(scale, bool) or not isinstance(scale, int) or scale < 1:
        raise ValueError(f'map meta field.train_scale must be a positive integer, got {scale!r}')
    return scale


class DenseStage:
    """
    The dense stage of one map's field: :meth:`run` refines a start pose.

    :param field: the map's Gaussian field (float32, on the localizer's device)
    :param stride: descriptor grid stride of the map's backbone (working pixels per cell)
    :param config: the localizer's options (``dense``, ``pnp``, ``render_backend``)
    :param train_scale: the render scale the field was last trained at, in multiples of the
        descriptor grid (the map's ``field.train_scale``; 1 for maps that do not say)
    """

    def __init__(self, field: GaussianField, stride: int, config: LocalizerConfig,
                 train_scale: int = 1):
        self.field, self.stride, self.config = field, stride, config
        self.train_scale = train_scale

    @property
    def _pnp_args(self) -> Dict[str, object]:
        pnp = self.config.pnp
        return {'max_iters': pnp.max_iters, 'min_iters': pnp.min_iters, 'backend': pnp.backend}

    def run(self, desc: torch.Tensor, cam_w: Camera, T_start: np.ndarray, px: float,
            times: Dict[str, float], first_radius: Optional[int] = None,
            iters: Optional[int] = None, retry_all: bool = True,
            first_view: Optional[DenseView] = None,
            max_offset: Optional[Tuple[float, float]] = None,
            stop_shift_px: float = 0.0, warp_px: float = 0.0,
            first_step: Optional[Tuple[float, float]] = None,
            settle_px: Optional[float] = None,
            texture: Optional[torch.Tensor] = None) -> DenseOutcome:
        """
        Dense iterations from ``T_start``: each renders, matches, lifts, condenses, solves.

        :param first_radius: coarse search radius of the first iteration, 0: all-vs-all
            (None: ``dense.coarse.first_radius``)
        :param iters: cap of iterations (None: ``dense.iters``)
        :param retry_all: run a local first iteration that is not kept again all-vs-all (not
            counted against the cap)
        :param first_view: a render the first iteration matches against instead of rendering
            at ``T_start`` (see :meth:`refine`)
        :param max_offset: largest distance ``(m, deg)`` of a kept pose from ``T_start``
        :param stop_shift_px: stop after a kept iteration that moves its render's content by
            less than this (render pixels; 0: off; see :meth:`refine`)
        :param warp_px: warp the last render instead of rendering when the pose moves its
            content by less than this (render pixels; 0: off; see :meth:`refine`)
        :param first_step: largest step ``(m, deg)`` until an iteration is kept (None: the
            ``dense.max_step_*`` of every iteration): a start far in angle must turn at once
        :param settle_px: the settle gate (None: ``dense.settle_px``; 0: off; :meth:`_unsettled`)
        :param texture: the query cells' grey-level spread ``[h, w]`` (``dense.min_texture``;
            None: every cell is matched)
        :return: the outcome (:class:`DenseOutcome`; its view is the last real render)
        """
        cfg = self.config.dense
        grid = DenseGrid.of(cam_w, self.stride, cfg.render_downsample, cfg.fine.full_res)
        query_coarse = desc.permute(1, 2, 0)                      # [h, w, D]
        query_fine, textured, centroids = None, self.textured(texture), None
        settle = cfg.settle_px if settle_px is None else settle_px
        walk = _Walk(T_start, cfg.keep_best, cfg.damping, settle)
        n_iters = cfg.iters if iters is None else iters
        radius = cfg.coarse.first_radius if first_radius is None else first_radius
        it, why, n_run, last_render = 0, '', 0, None
        cell = self.stride // cfg.render_downsample                 # render pixels per cell
        view, offset, radius = self._first_window(first_view, grid, walk.T, cell, radius)
        while it < n_iters:
            if view is None or (view.T_cw is not walk.T and view is not first_view):
                view, last_render = self._render_for(walk.T, grid, cell, last_render, warp_px,
                                                     times)
            n_run += 1
            if query_fine is None and grid.window > 1:
                with Timer(times, 'fine_match'):
                    query_fine = matching.upsample_map(query_coarse, grid.h * grid.window,
                                                       grid.w * grid.window)
            trial = self.match_and_solve(query_coarse, query_fine, view, grid, radius, offset,
                                         centroids, cam_w, px, times, textured)
            centroids = trial.centroids
            why = trial.reason or self._gate(trial, walk.T, T_start, it, walk.best is None,
                                             radius, max_offset, first_step)
            if why:
                logger.debug('dense iteration %d (radius %d) not kept: %s', it, radius, why)
                if walk.best is None and radius > 0 and retry_all:
                    radius, centroids, offset = 0, None, (0, 0)  # the same view, all-vs-all
                    continue
                break
            shift, step_m, step_deg, gained = walk.keep(trial, view, cell,
                                                        cfg.render_downsample / px)
            it += 1
            radius, offset = cfg.coarse.radius, (0, 0)
            if (stop_shift_px > 0 and it < n_iters and shift < stop_shift_px) \
                    or self._converged(step_m, step_deg, gained, it - 1):
                why = ''
                break
            if view is first_view:
                view = None                           # render at the new pose next
        best, unsettled = walk.best, self._unsettled(walk.moved, n_iters, settle)
        if best is not None and unsettled:
            best, why = None, unsettled
        if best is not None and cfg.final_downsample:
            best = self.final_iteration(query_coarse, best, cam_w, px, times, textured)
            n_run += 1
        return DenseOutcome(best, n_run, why, last_render)

    def textured(self, texture: Optional[torch.Tensor]) -> Optional[torch.Tensor]:
        """Return which query cells may be matched (flat ``[h w]`` bool; None: all of them)."""
        ok = textured_cells(texture, self.config.dense.min_texture)
        return None if ok is None else ok.reshape(-1)

    @staticmethod
    def _unsettled(moved: List[float], n_iters: int, thr: float) -> str:
        """
        Why the kept iterations do not count as settled ('' when they do, or the gate is off).

        A pose is settled when an iteration that rendered there moved it by less than
        ``thr`` (640-px pixels, ``dense.settle_px`` or the caller's; 0: the gate is off):
        re-rendered, the field reproduces it. In a part of the field no mapping view
        constrained, the iterations keep walking (5-15 cm and 1-3 deg a step) with a third of
        the matches as inliers, towards poses tens of centimetres off; converging iterations
        step by 1-3 cm at most after the first. One iteration (no second render to confirm
        it) is not judged.
        """
        if thr <= 0 or n_iters < 2 or not moved or min(moved) < thr:
            return ''
        return (f'dense stage did not settle: no kept iteration moved the view by less than '
                f'settle_px = {thr:g} px (last {moved[-1]:.1f} px)')

    def _render_for(self, T: np.ndarray, grid: DenseGrid, cell: int,
                    last_render: Optional[DenseView], warp_px: float,
                    times: Dict[str, float]) -> Tuple[DenseView, DenseView]:
        """
        Return the view to match at ``T`` and the last real render: ``(view, last_render)``.

        The last render warped to ``T`` when ``T`` moves its content by less than ``warp_px``
        (cheaper than rendering), else a new render.
        """
        with Timer(times, 'render'):
            if warp_px > 0 and last_render is not None and \
                    last_render.shift_px(T, cell) < warp_px:
                return last_render.warped(T), last_render
            view = self.render_view(T, grid)
            return view, view

    def _converged(self, step_m: float, step_deg: float, gained: bool, it: int) -> bool:
        """Whether a kept iteration ends the stage: a negligible step, or no inlier gain."""
        cfg = self.config.dense
        if step_m < cfg.stop_step_m and step_deg < cfg.stop_step_deg:
            logger.debug('dense iteration %d: step below the stop thresholds', it)
            return True
        if cfg.stop_no_gain and not gained:
            logger.debug('dense iteration %d: no inlier gain', it)
            return True
        return False

    @staticmethod
    def _first_window(first_view: Optional[DenseView], grid: DenseGrid, T: np.ndarray,
                      cell: int, radius: int
                      ) -> Tuple[Optional[DenseView], Tuple[int, int], int]:
        """
        Return the first iteration's render and search window: ``(view, offset, radius)``.

        A given ``first_view`` of the same camera is matched in a window centred on where its
        content moves seen from ``T`` and widened by how unevenly it moves; otherwise the
        first iteration renders at ``T`` and searches around each cell.
        """
        if first_view is None or first_view.camera != grid.cam_render:
            return None, (0, 0), radius
        offset, spread = first_view.image_shift(T, cell)
        if not np.isfinite(spread):
            return None, (0, 0), radius
        return first_view, offset, radius + int(np.ceil(spread)) if radius > 0 else radius

    def _gate(self, trial: Trial, T: np.ndarray, T_start: np.ndarray, it: int, first: bool,
              radius: int, max_offset: Optional[Tuple[float, float]],
              first_step: Optional[Tuple[float, float]]) -> str:
        """Return why a solved iteration is not kept: step, offset, local inlier ratio gates."""
        res, n = trial.pnp, len(trial.selected)
        why = self.rejection(res, T, it, n, first_step if first else None)
        if not why and max_offset is not None:
            dt, dr = pose_step(res.T_cw, T_start)
            if dt > max_offset[0] or dr > max_offset[1]:
                why = (f'pose {dt:.3f} m / {dr:.2f} deg from the start pose, beyond '
                       f'{max_offset[0]:g} m / {max_offset[1]:g} deg')
        if not why and first and radius > 0 and \
                res.num_inliers < self.config.dense.min_inlier_ratio_local * n:
            why = (f'{res.num_inliers} inliers of {n} after a local search, '
                   f'below dense.min_inlier_ratio_local')
        return why

    def final_iteration(self, query_coarse: torch.Tensor, best: Estimate, cam_w: Camera,
                        px: float, times: Dict[str, float],
                        textured: Optional[torch.Tensor] = None) -> Estimate:
        """
        One more iteration from the converged pose at ``dense.final_downsample``.

        Finer renders place the fine matches and their depth reads more precisely; rendering
        only the last iteration that way keeps the cost of the iterations that travel.
        """
        cfg = self.config.dense
        grid = DenseGrid.of(cam_w, self.stride, cfg.final_downsample, cfg.fine.full_res)
        with Timer(times, 'render'):
            view = self.render_view(best.T_cw, grid)
        query_fine = None
        if grid.window > 1:
            with Timer(times, 'fine_match'):
                query_fine = matching.upsample_map(query_coarse, grid.h * grid.window,
                                                   grid.w * grid.window)
        trial = self.match_and_solve(query_coarse, query_fine, view, grid, cfg.coarse.radius,
                                     (0, 0), None, cam_w, px, times, textured)
        why = trial.reason or self.rejection(trial.pnp, best.T_cw, -1, len(trial.selected))
        if why:
            logger.debug('final dense iteration not kept: %s', why)
            return best
        return trial.estimate()

    def render_view(self, T_cw: np.ndarray, grid: DenseGrid) -> DenseView:
        """Render features, alpha and the lifting depth at ``T_cw`` at the render resolution."""
        cam = grid.cam_render
        # The field was fitted to renders at train_scale x the descriptor grid, dilation
        # included: rendering k times finer than that needs a k^2 larger dilation to
        # reproduce those renders rather than sharper, untrained ones.
        k = cam.width / (grid.w * self.train_scale)
        dense = self.config.dense
        out = render(self.field, cam.K, T_cw, cam.width, cam.height,
                     backend=self.config.render_backend, eps2d=EPS2D * k * k,
                     median_depth=dense.lift_depth == 'median')
        return DenseView(T_cw, cam, out.features.float(), out.alpha.float(),
                         lifting_depth(out, dense.lift_depth))

    def match_and_solve(self, query_coarse: torch.Tensor, query_fine: Optional[torch.Tensor],
                        view: DenseView, grid: DenseGrid, radius: int,
                        offset: Tuple[float, float], centroids: Optional[np.ndarray],
                        cam_w: Camera, px: float, times: Dict[str, float],
                        textured: Optional[torch.Tensor] = None) -> 'Trial':
        """
        One dense iteration against ``view``: coarse and fine matches, lifting, condensing, PnP.

        :param textured: the query cells that may be matched (:meth:`textured`; None: all)

        :return: the trial; its ``reason`` is set (and ``pnp`` None) when too few matches
            reached the PnP, else the PnP result still has to pass :meth:`rejection`
        """
        cfg = self.config.dense
        with Timer(times, 'coarse_match'):
            coarse = self.coarse_matches(query_coarse, view, grid, radius, offset)
            if textured is not None:
                keep = textured[coarse.query_idx]
                coarse = matching.CoarseMatches(coarse.query_idx[keep], coarse.rendered_idx[keep],
                                                coarse.confidence[keep])
        if len(coarse) < 3:
            return Trial(f'{len(coarse)} coarse matches', centroids=centroids)
        with Timer(times, 'fine_match'):
            dm = self.fine_matches(query_fine, view, coarse, grid)
            q_uv, r_uv, X = self._lift(dm, view, grid)
        if len(q_uv) < cfg.min_inliers:
            return Trial(f'{len(q_uv)} lifted matches, fewer than dense.min_inliers',
                         centroids=centroids)
        with Timer(times, 'clustering'):
            sel, centroids = self._condense(q_uv, r_uv, centroids)
        with Timer(times, 'dense_pnp'):
            res = estimate_pose_ratio(q_uv[sel], X[sel], cam_w, cfg.threshold_px * px,
                                      cfg.min_inliers, cfg.min_inlier_ratio, **self._pnp_args)
        return Trial('', res, q_uv, X, sel, centroids)

    def coarse_matches(self, query_coarse: torch.Tensor, view: DenseView, grid: DenseGrid,
                       radius: int, offset: Tuple[int, int] = (0, 0)
                       ) -> matching.CoarseMatches:
        """
        Coarse matches between the query grid and the render pooled to it.

        :param radius: search within this many cells of each query cell; 0: all-vs-all
        :param offset: centre of the search window relative to the query cell (cells)
        """
        cfg = self.config.dense
        rend_coarse = matching.downsample_map(view.features, grid.h, grid.w)
        a_coarse = F.adaptive_avg_pool2d(view.alpha[None, None], (grid.h, grid.w))[0, 0]
        if radius > 0:
            return matching.coarse_match_local(
                query_coarse, rend_coarse, a_coarse > cfg.min_alpha, radius,
                cfg.coarse.temperature, cfg.coarse.min_confidence, offset)
        return matching.coarse_match(query_coarse, rend_coarse, a_coarse > cfg.min_alpha,
                                     cfg.coarse.temperature, cfg.coarse.min_confidence)

    def fine_matches(self, query_fine: Optional[torch.Tensor], view: DenseView,
                     coarse: matching.CoarseMatches,
                     grid: DenseGrid) -> matching.DenseMatches:
        """Fine matches in the windows under the coarse matches (cell centres for 1x1 ones)."""
        cfg = self.config.dense
        if grid.window == 1:
            return matching.DenseMatches(*[cell_centres(i, grid.w) for i in
                                           (coarse.query_idx, coarse.rendered_idx)],
                                         coarse.confidence)
        size = (grid.h * grid.window, grid.w * grid.window)
        rend_fine, a_fine = view.features, view.alpha
        if grid.f != grid.r:
            rend_fine = matching.upsample_map(view.features, *size)
            a_fine = F.interpolate(view.alpha[None, None], size=size, mode='bilinear',
                                   align_corners=False)[0, 0]
        return matching.fine_match(query_fine, rend_fine, coarse, grid.window,
                                   cfg.fine.temperature, cfg.fine.min_confidence,
                                   rendered_valid=a_fine > cfg.min_alpha,
                                   subpixel=cfg.fine.subpixel)

    def _lift(self, dm: matching.DenseMatches, view: DenseView,
              grid: DenseGrid) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Lift the rendered side of fine matches to world points with the rendered depth.

        :return: ``(query uv, rendered uv, world points)`` of the matches with a usable depth,
            both pixel sets in working-image pixels
        """
        f, r = grid.f, grid.r
        # fine pixels -> working pixels (factor f) -> render pixels (factor 1 / r)
        r_uv = dm.rendered_uv.double().cpu().numpy() * (f / r)
        X, ok = matching.lift_to_world(r_uv, view.depth.double().cpu().numpy(),
                                       grid.cam_render, view.T_cw,
                                       self.config.dense.depth_max_rel_spread)
        q_uv = dm.query_uv.double().cpu().numpy()[ok] * f
        return q_uv, r_uv[ok] * r, X[ok]

    def _condense(self, q_uv: np.ndarray, r_uv: np.ndarray,
                  centroids: Optional[np.ndarray]) -> Tuple[np.ndarray, Optional[np.ndarray]]:
        """
        Pick the matches for the PnP: K-means representatives, or all when condensing is off.

        :param centroids: the previous iteration's centroids (warm start), or None
        :return: ``(indices into the matches, centroids for the next iteration)``
        """
        cfg = self.config.dense.condense
        if not cfg.enabled:
            return np.arange(len(q_uv)), centroids
        c = condense(q_uv, r_uv, cfg.k, cfg.kmeans_iters,
                     init_centroids=centroids if cfg.warm_start else None,
                     points_per_centroid=cfg.points_per_centroid, backend=cfg.backend)
        return c.indices, c.centroids

    def rejection(self, res: PnPResult, T_prev: np.ndarray, it: int, n_input: int,
                  max_step: Optional[Tuple[float, float]] = None) -> str:
        """
        Return why dense iteration ``it`` is not kept ('' for a bounded, successful PnP).

        :param max_step: largest step ``(m, deg)`` (None: ``dense.max_step_m`` / ``_deg``)
        """
        cfg = self.config.dense
        if not res.success:
            logger.debug('dense iteration %d rejected: %s', it, res.reason)
            return f'dense PnP: {res.reason}'
        dt, dr = pose_step(res.T_cw, T_prev)
        max_m, max_deg = max_step or (cfg.max_step_m, cfg.max_step_deg)
        if dt > max_m or dr > max_deg:
            logger.debug('dense iteration %d rejected: step %.3f m / %.2f deg', it, dt, dr)
            return f'dense step {dt:.3f} m / {dr:.2f} deg beyond dense.max_step_m / _deg'
        logger.debug('dense iteration %d: %d / %d inliers, step %.4f m / %.3f deg', it,
                     res.num_inliers, n_input, dt, dr)
        return ''
