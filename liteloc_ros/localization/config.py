# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Settings of :class:`liteloc_ros.localization.localizer.Localizer`, nested by pipeline stage.

:class:`LocalizerConfig` holds one sub-config per stage: ``sparse`` (keypoints to landmarks,
coarse pose), ``dense`` (render, ``coarse`` / ``fine`` matching, lifting, ``condense``, PnP
and acceptance of each refinement iteration), ``prior`` (use of a prior pose), ``pnp``
(the RANSAC shared by both PnP stages), ``tracking`` (frame-to-frame tracking,
:class:`liteloc_ros.localization.tracking.Tracker`) and those of what the mapping views give
(``retrieval``, ``views``, ``keypoints``, ``roll``: :mod:`.config_views`). Every sub-config
validates itself on construction; they are frozen, so change them with
:func:`dataclasses.replace` or :func:`with_overrides`.

Pixel thresholds are given for a :data:`REFERENCE_LONG_SIDE` long side and scale with the
working image. Presets (:data:`confs`, :func:`get_conf`): ``'default'``, the defaults below
(dense iterations stop adaptively, at most 4); ``'fine'``, the same and then one more
iteration rendered at half the working resolution (more accurate on maps of few views, at the
cost of one larger render); ``'fixed4'``, always 4 dense iterations (the default before
adaptive stopping, STDLoc's 7-Scenes setting). Why the defaults are what they
are: ``docs/decisions/localization.md``.
"""

from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Dict, Optional

from ._checks import (check_choice, check_ints, check_non_negative, check_positive,
                      check_types, check_unit)
from .condense import BACKENDS as CONDENSE_BACKENDS
from .config_views import KeypointsConf, RetrievalConf, RollConf, ViewsConf
from ..cpu import PRECISIONS
from ..overrides import get_field, with_overrides  # noqa: F401 (this module's API)

PRIOR_MODES = ('auto', 'always', 'never')
MOTION_MODELS = ('constant_velocity', 'static')
RENDER_DOWNSAMPLES = (1, 2, 4, 8)
LIFT_DEPTHS = ('expected', 'median')
#: Pixel thresholds of :class:`LocalizerConfig` are for this long side.
REFERENCE_LONG_SIDE = 640.0


def pixel_scale(camera: Any) -> float:
    """Return the factor that turns reference pixel thresholds into ``camera``'s pixels."""
    return max(camera.width, camera.height) / REFERENCE_LONG_SIDE


@dataclass(frozen=True)
class SparseConf:
    """
    Sparse stage: scene-detector keypoints matched to the map's landmarks, PnP -> coarse pose.

    :param nms_radius_px: detector NMS radius in working-image pixels (STDLoc: 4 px), rounded
        to score-map cells
    :param top_k: most keypoints
    :param min_similarity: cosine floor of a keypoint-to-landmark match
    :param ratio: distance ratio test of the matches (1.0 disables it)
    :param threshold_px: RANSAC threshold of the PnP (pixels at 640 px)
    :param min_inliers: fewest inliers for a coarse pose (and fewest matches to try PnP)
    :param min_inlier_ratio: fewest inliers of a pose as a fraction of the matches
    :param candidates: landmarks matched per keypoint, most similar first (all go to one
        PnP-RANSAC)
    :param mutual: keep a keypoint-landmark pair only when the keypoint is also the
        landmark's most similar keypoint
    :param hypotheses: most sparse poses tried in turn: after a pose the dense stage does not
        confirm, PnP-RANSAC runs again on the matches that were not its inliers
    :param support_min_ratio: a sparse pose is *supported* when its inliers are more than a
        wrong pose gathers (at least this fraction of the matches: images of other scenes
        reach 0.03) and pin it down (the 95 % bounds of its covariance, camera-centre radius
        and rotation angle, within ``support_max_m`` and ``support_max_deg``); only a
        supported pose becomes a result that no dense iteration confirmed
        (``dense.require=False``, ``dense.iters=0``)
    :param support_max_m: see ``support_min_ratio`` (metres)
    :param support_max_deg: see ``support_min_ratio`` (degrees)
    :param covariance_scale: variance factor of a sparse pose's covariance over the dense
        model's: landmarks carry larger errors than the rendered points the model was
        calibrated on (``docs/decisions/localization.md``)
    """

    _PATH: ClassVar[str] = 'sparse'

    nms_radius_px: float = 4.0
    top_k: int = 2048
    min_similarity: float = 0.0
    ratio: float = 1.0
    threshold_px: float = 12.0
    min_inliers: int = 30
    min_inlier_ratio: float = 0.02
    candidates: int = 1
    mutual: bool = False
    hypotheses: int = 3
    support_min_ratio: float = 0.05
    support_max_m: float = 0.15
    support_max_deg: float = 5.0
    covariance_scale: float = 3.0

    def __post_init__(self) -> None:
        check_ints(self, {'top_k': 1, 'min_inliers': 4, 'candidates': 1, 'hypotheses': 1})
        check_positive(self, ('threshold_px', 'nms_radius_px'))
        check_unit(self, ('min_inlier_ratio', 'support_min_ratio'))
        check_positive(self, ('support_max_m', 'support_max_deg', 'covariance_scale'))
        if not -1.0 <= self.min_similarity < 1.0:
            raise ValueError(f'{self._PATH}.min_similarity must be in [-1, 1), got '
                             f'{self.min_similarity!r}')
        if not 0.0 < self.ratio <= 1.0:
            raise ValueError(f'{self._PATH}.ratio must be in (0, 1], got {self.ratio!r}')


@dataclass(frozen=True)
class CoarseConf:
    """
    Coarse dense matching: dual-softmax MNN between the query and rendered 1/8 grids.

    :param temperature: dual-softmax temperature
    :param min_confidence: confidence floor of a match
    :param radius: 0: all-vs-all matching in every dense iteration (STDLoc); R > 0: after the
        first kept iteration, search only within R cells of each query cell
        (:func:`liteloc_ros.localization.matching.coarse_match_local`), a CPU saving
    :param first_radius: search radius of the first iteration around the sparse pose (or
        the prior); 0: all-vs-all (STDLoc, the default: a local first iteration was 0.05-0.09
        cm less accurate on redkitchen, its softmaxes no longer penalising matches that are
        ambiguous across the whole view). A local first iteration must also reach
        ``dense.min_inlier_ratio_local``; one that is not kept is run again all-vs-all. (In
        tracking the radius comes from the predicted motion instead: :class:`TrackingConf`.)
    """

    _PATH: ClassVar[str] = 'dense.coarse'

    temperature: float = 0.1
    min_confidence: float = 0.0
    radius: int = 2
    first_radius: int = 0

    def __post_init__(self) -> None:
        check_ints(self, {'radius': 0, 'first_radius': 0})
        check_positive(self, ('temperature',))
        check_unit(self, ('min_confidence',))


@dataclass(frozen=True)
class FineConf:
    """
    Fine dense matching: dual-softmax MNN inside the windows under each coarse match.

    :param temperature: dual-softmax temperature
    :param min_confidence: confidence floor of a match
    :param subpixel: sub-pixel refinement of the rendered side of the matches
    :param full_res: match in 8x8 windows of full-resolution maps (STDLoc), the rendered
        features bilinearly upsampled from the render resolution; otherwise the fine level is
        the render resolution itself (``8 / render_downsample`` windows)
    """

    _PATH: ClassVar[str] = 'dense.fine'

    temperature: float = 0.1
    min_confidence: float = 0.0
    subpixel: bool = True
    full_res: bool = False

    def __post_init__(self) -> None:
        check_positive(self, ('temperature',))
        check_unit(self, ('min_confidence',))


@dataclass(frozen=True)
class CondenseConf:
    """
    K-means condensing of the dense matches before their PnP (LiteLoc).

    :param enabled: condense (False: every lifted match goes to the PnP, the ablation)
    :param k: number of clusters K, one representative match each (kept when disabled)
    :param kmeans_iters: Lloyd iterations
    :param points_per_centroid: training subsample per cluster
    :param backend: nearest-centroid search, one of
        :data:`liteloc_ros.localization.condense.BACKENDS`
    :param warm_start: start each dense iteration's K-means from the previous one's centroids
    """

    _PATH: ClassVar[str] = 'dense.condense'

    enabled: bool = True
    k: int = 1024
    kmeans_iters: int = 5
    points_per_centroid: int = 4
    backend: str = 'grid'
    warm_start: bool = True

    def __post_init__(self) -> None:
        check_choice(self, 'backend', CONDENSE_BACKENDS)
        check_ints(self, {'k': 4, 'points_per_centroid': 1, 'kmeans_iters': 0})


@dataclass(frozen=True)
class DenseConf:
    """
    Dense refinement: ``iters`` times render, match, lift, condense, PnP, accept.

    An iteration is kept only when its PnP is consistent (enough inliers and inlier ratio, a
    bounded step); otherwise the stage stops. It also stops early (adaptive iterations) after a
    kept iteration that moved the pose by less than both ``stop_step_m`` and
    ``stop_step_deg`` or, with ``stop_no_gain``, that did not raise the best inlier ratio.

    :param iters: most refinement iterations, the cap (0: sparse stage only)
    :param render_downsample: render at ``1 / render_downsample`` of the working resolution
        (1, 2, 4 or 8); 4 is as accurate as 2 or 1 at about half the time of 2
    :param final_downsample: 0, or one more iteration from the converged pose rendered at
        this finer downsampling (1, 2 or 4), kept when its PnP passes the same checks
    :param min_alpha: rendered pixels with a lower accumulated opacity are not matched
    :param depth_max_rel_spread: a rendered depth sample is refused when its four neighbours
        spread by more than this fraction (an occlusion edge)
    :param lift_depth: the rendered depth that lifts matches to 3D: ``'median'`` (the
        Gaussian where the transmittance crosses 0.5: the surface the ray meets) or
        ``'expected'`` (the blend of every Gaussian along the ray, which semi-transparent
        Gaussians in front of a distant facade pull towards the camera)
    :param coarse: coarse matching
    :param fine: fine matching
    :param condense: condensing of the lifted matches
    :param threshold_px: RANSAC threshold of the PnP (pixels at 640 px)
    :param min_inliers: fewest inliers (and fewest lifted matches) for an iteration to be kept
    :param min_inlier_ratio: fewest inliers as a fraction of the PnP input (a right pose
        keeps most of its condensed matches; from a wrong start outside the map's coverage
        the dense stage can settle on a pose that keeps a third or less)
    :param min_inlier_ratio_local: fewest inliers as a fraction of the PnP input for a first
        iteration that matched locally (``coarse.first_radius``, tracking): a local search
        around any pose finds a consistent-looking quarter of inliers even on a random map,
        whereas all-vs-all matching does not
    :param max_step_m: largest camera-centre move an iteration may make (metres)
    :param max_step_deg: largest rotation an iteration may make (degrees)
    :param keep_best: return the kept iteration with the highest inlier ratio instead of the
        last one (later iterations can drift on an imperfect map)
    :param require: with ``iters > 0`` (the default), fail when no iteration is kept: the
        dense stage verifies the sparse pose (on far views, sparse poses it refused stood
        70-80 cm off however well supported); False: the first sparse pose then stands when
        it is supported (``sparse.support_max_m``)
    :param stop_step_m: stop after a kept iteration whose camera-centre step is below this
        and whose rotation step is below ``stop_step_deg`` (0 with 0: always run ``iters``)
    :param stop_step_deg: see ``stop_step_m`` (degrees)
    :param stop_no_gain: also stop after a kept iteration whose PnP inlier ratio is not above
        the best one so far (off: on fountain-P11 the ratio saturates while the pose still
        improves by centimetres per iteration)
    :param settle_px: with two or more iterations allowed, refuse unless some kept iteration
        moved the content of the render it matched by less than this (pixels at 640 px, the
        90th percentile of the rendered surface's motion): a pose the field reproduces when
        re-rendered, to within one descriptor cell (8 px at 640; 0: off)
    :param damping: a kept iteration that moves the view half as much as the one before it
        or more, and by ``settle_px`` or more, is followed this fraction of the way (the next
        render is at that pose): the field's bias makes the stage overshoot back and forth
        about a pose near the truth, which half steps settle and a walk away from it does not
        (in (0, 1]; 1, the default, and without the settle gate: off; at 0.5 the hole-punched
        far views gained two poses, both wrong by 22-28 cm)
    :param min_texture: query cells whose grey levels vary less than this (standard
        deviation over the cell, 0-255 levels) are not matched: a flat patch (an occluder, a
        saturated or black area, the corners a turned image leaves) has no descriptor that
        says where it is, and its matches only lower the inlier ratio (0, the default: off;
        at 0.5 it won one rolled far view and cost two hole-punched ones their 10 cm)
    """

    _PATH: ClassVar[str] = 'dense'

    iters: int = 4
    render_downsample: int = 4
    final_downsample: int = 0
    min_alpha: float = 0.05
    depth_max_rel_spread: float = 0.1
    lift_depth: str = 'median'
    coarse: CoarseConf = field(default_factory=CoarseConf)
    fine: FineConf = field(default_factory=FineConf)
    condense: CondenseConf = field(default_factory=CondenseConf)
    threshold_px: float = 8.0
    min_inliers: int = 50
    min_inlier_ratio: float = 0.3
    min_inlier_ratio_local: float = 0.5
    max_step_m: float = 1.0
    max_step_deg: float = 20.0
    keep_best: bool = True
    require: bool = True
    stop_step_m: float = 0.001
    stop_step_deg: float = 0.05
    stop_no_gain: bool = False
    settle_px: float = 8.0
    damping: float = 1.0
    min_texture: float = 0.0

    def __post_init__(self) -> None:
        check_types(self, {'coarse': CoarseConf, 'fine': FineConf, 'condense': CondenseConf})
        check_choice(self, 'render_downsample', RENDER_DOWNSAMPLES)
        check_choice(self, 'lift_depth', LIFT_DEPTHS)
        if self.final_downsample:
            check_choice(self, 'final_downsample', RENDER_DOWNSAMPLES)
        check_ints(self, {'min_inliers': 4, 'iters': 0})
        check_positive(self, ('threshold_px', 'depth_max_rel_spread', 'max_step_m',
                              'max_step_deg'))
        check_unit(self, ('min_alpha', 'min_inlier_ratio', 'min_inlier_ratio_local'))
        if not 0.0 < self.damping <= 1.0:
            raise ValueError(f'{self._PATH}.damping must be in (0, 1], got {self.damping!r}')
        check_non_negative(self, ('stop_step_m', 'stop_step_deg', 'settle_px', 'min_texture'))


@dataclass(frozen=True)
class PriorConf:
    """
    Use of a prior pose given to :meth:`Localizer.localize`.

    :param mode: 'never' ignores it; 'always' skips the sparse stage and starts the dense
        stage at the prior; 'auto' runs the sparse stage and falls back to the prior as the
        dense start when the sparse pose fails or is far from the prior
    :param max_translation_m: 'auto': farthest a sparse pose may be from the prior
    :param max_rotation_deg: 'auto': largest rotation between sparse pose and prior
    """

    _PATH: ClassVar[str] = 'prior'

    mode: str = 'auto'
    max_translation_m: float = 0.5
    max_rotation_deg: float = 20.0

    def __post_init__(self) -> None:
        check_choice(self, 'mode', PRIOR_MODES)
        check_positive(self, ('max_translation_m', 'max_rotation_deg'))


@dataclass(frozen=True)
class PnPConf:
    """
    PnP-RANSAC of both stages (:func:`liteloc_ros.localization.pnp.estimate_pose`).

    :param backend: PnP backend ('auto', 'poselib', 'opencv' or 'pycolmap')
    :param max_iters: most RANSAC iterations
    :param min_iters: fewest RANSAC iterations
    """

    _PATH: ClassVar[str] = 'pnp'

    backend: str = 'auto'
    max_iters: int = 10000
    min_iters: int = 50

    def __post_init__(self) -> None:
        check_ints(self, {'max_iters': 1, 'min_iters': 0})


@dataclass(frozen=True)
class TrackingConf:
    """
    Frame-to-frame tracking (:class:`liteloc_ros.localization.tracking.Tracker`).

    While tracking, the last good pose, extrapolated by the motion model, starts the dense
    stage and the sparse stage is skipped. The first dense iteration searches only a window
    around each query cell (:func:`liteloc_ros.localization.matching.coarse_match_local`)
    whose radius comes from the predicted motion: ``motion_gain`` times the image motion of the
    predicted step (pixels, at the median depth of the last pose's inliers) plus
    ``margin_px``, in coarse cells, clamped to ``[min_radius, max_radius]``. Without a known
    velocity (the frame after a relocalization) the radius is ``initial_radius``. A frame
    relocalizes with the full single-shot pipeline when there is no pose to track, the last
    one is older than ``max_gap_s`` with no prior to bridge the gap, the dense stage is
    rejected, its inliers are fewer than ``min_inliers``, or the tracked pose is more than
    ``max_jump_m`` / ``max_jump_deg`` from the prediction.

    :param motion_model: 'constant_velocity' (extrapolate the last inter-frame motion over the
        time step) or 'static' (the last pose)
    :param max_gap_s: relocalize when the last good pose is older than this (seconds) and no
        prior (odometry) bridges the gap
    :param dense_iters: most dense iterations while tracking (0: ``dense.iters``); the
        prediction starts closer than a sparse pose does, so fewer are needed (a third one
        moves the pose by a fraction of a render pixel: same recalls, a third more time)
    :param motion_gain: radius per pixel of predicted image motion
    :param margin_px: radius added to the predicted motion (pixels at 640 px)
    :param min_radius: smallest search radius (coarse cells)
    :param max_radius: largest search radius (coarse cells)
    :param initial_radius: search radius when no velocity is known (coarse cells; 0: the first
        iteration matches all-vs-all)
    :param min_inliers: fewest dense inliers of a tracked pose
    :param max_jump_m: largest camera-centre distance of a tracked pose from the prediction
    :param max_jump_deg: largest rotation of a tracked pose from the prediction (degrees)
    :param reuse_render: the first dense iteration matches against the previous frame's last
        render (its window moved by the predicted image shift and widened by its spread)
        instead of rendering at the prediction: one render less per frame, but more
        iterations to converge; as fast overall on redkitchen, so off
    :param stop_shift_px: stop the dense iterations after one whose pose moves the content of
        the render it matched by less than this many render pixels (90th percentile): the
        render at the new pose, and so the next iteration, would change little (0: off;
        on redkitchen it saves a fifth of the time but loses frames at 2 cm / 2 deg)
    :param warp_px: an iteration whose pose moves the last render's content by less than this
        many render pixels matches that render warped to the pose by its depth instead of a
        new render (0: off; on redkitchen 0.5 saves 8 % but loses a frame at 2 cm / 2 deg)
    :param retry_all: when the local first iteration is not kept (the prediction was off,
        e.g. after dropped frames), match the same render all-vs-all before relocalizing:
        one coarse pass instead of a whole single shot
    :param fallback_retry_s: while relocalizing fails, the costly fallbacks of a single
        shot (the retrieval starts, ``retrieval``; the turned tries, ``roll.hypotheses``:
        several localizations' time) run at most once per this many seconds of stream
        time, so that a camera seeing nothing mapped keeps answering its frames
    :param settle_px: the dense stage's settle gate while tracking (``dense.settle_px``; 0:
        off, the default): a tracked pose starts from the prediction and is bounded by
        ``max_jump_*``; after dropped frames the prediction is off by tens of pixels, and two
        iterations that have not yet come within 8 px are a pose still converging, which the
        next frame continues (refusing them sent half a live 10 Hz stream's frames to
        relocalization)
    """

    _PATH: ClassVar[str] = 'tracking'

    motion_model: str = 'constant_velocity'
    max_gap_s: float = 1.0
    dense_iters: int = 2
    motion_gain: float = 1.0
    margin_px: float = 16.0
    min_radius: int = 2
    max_radius: int = 8
    initial_radius: int = 8
    min_inliers: int = 100
    max_jump_m: float = 0.3
    max_jump_deg: float = 15.0
    reuse_render: bool = False
    stop_shift_px: float = 0.0
    warp_px: float = 0.0
    retry_all: bool = True
    fallback_retry_s: float = 5.0
    settle_px: float = 0.0

    def __post_init__(self) -> None:
        check_choice(self, 'motion_model', MOTION_MODELS)
        check_ints(self, {'dense_iters': 0, 'min_radius': 1, 'max_radius': 1,
                          'initial_radius': 0, 'min_inliers': 4})
        check_positive(self, ('max_gap_s', 'max_jump_m', 'max_jump_deg'))
        check_non_negative(self, ('motion_gain', 'margin_px', 'stop_shift_px',
                                  'warp_px', 'fallback_retry_s', 'settle_px'))
        if self.max_radius < self.min_radius:
            raise ValueError(f'{self._PATH}.max_radius ({self.max_radius}) is below '
                             f'{self._PATH}.min_radius ({self.min_radius})')


@dataclass(frozen=True)
class LocalizerConfig:
    """
    Options of :class:`liteloc_ros.localization.localizer.Localizer`; validated on construction.

    :param device: torch device of the map, the networks and the renderer ('cpu' or 'cuda')
    :param descriptor_weights: weights file of the descriptor network (needed for SuperPoint)
    :param render_backend: renderer backend (:func:`liteloc_ros.gaussians.rendering.render`)
    :param precision: of the descriptor network and of the sparse matching product:
        ``'fp32'`` (the default: bfloat16 loses far views), ``'auto'`` (bfloat16 where the
        CPU has it in hardware, :func:`liteloc_ros.cpu.use_bf16`, else float32) or ``'bf16'``
    :param sparse: sparse stage
    :param dense: dense refinement
    :param prior: use of a prior pose
    :param retrieval: starts from the mapping views nearest the query
    :param views: starts from per-view matching against the retrieved keyframes
    :param keypoints: the last step, on real keypoints of the keyframes near the pose
    :param roll: turned cameras
    :param pnp: PnP-RANSAC of both stages
    :param tracking: frame-to-frame tracking (used by
        :class:`liteloc_ros.localization.tracking.Tracker`, not by :meth:`Localizer.localize`)
    :param pose_min_sigma_px: floor of the residual standard deviation of the covariance (px)
    :param reuse_freed_memory: let the localizer make glibc keep freed memory for reuse,
        process-wide (:func:`liteloc_ros.localization.localizer.reuse_freed_memory`): page
        faults of per-query buffers otherwise cost about 10 ms per render
    """

    _PATH: ClassVar[str] = ''

    device: str = 'cpu'
    descriptor_weights: Optional[str] = None
    render_backend: str = 'auto'
    precision: str = 'fp32'
    sparse: SparseConf = field(default_factory=SparseConf)
    dense: DenseConf = field(default_factory=DenseConf)
    prior: PriorConf = field(default_factory=PriorConf)
    retrieval: RetrievalConf = field(default_factory=RetrievalConf)
    views: ViewsConf = field(default_factory=ViewsConf)
    keypoints: KeypointsConf = field(default_factory=KeypointsConf)
    roll: RollConf = field(default_factory=RollConf)
    pnp: PnPConf = field(default_factory=PnPConf)
    tracking: TrackingConf = field(default_factory=TrackingConf)
    pose_min_sigma_px: float = 0.3
    reuse_freed_memory: bool = True

    def __post_init__(self) -> None:
        check_types(self, {'sparse': SparseConf, 'dense': DenseConf, 'prior': PriorConf,
                           'retrieval': RetrievalConf, 'views': ViewsConf, 'roll': RollConf,
                           'keypoints': KeypointsConf, 'pnp': PnPConf,
                           'tracking': TrackingConf})
        check_positive(self, ('pose_min_sigma_px',))
        if self.precision not in PRECISIONS:
            raise ValueError(f'precision must be one of {PRECISIONS}, got {self.precision!r}')


def _default() -> LocalizerConfig:
    return LocalizerConfig()


def _fine() -> LocalizerConfig:
    return with_overrides(LocalizerConfig(), {'dense.final_downsample': 2})


def _fixed4() -> LocalizerConfig:
    return with_overrides(LocalizerConfig(), {'dense.iters': 4, 'dense.stop_step_m': 0.0,
                                              'dense.stop_step_deg': 0.0,
                                              'dense.stop_no_gain': False,
                                              'dense.coarse.first_radius': 0,
                                              'dense.final_downsample': 0})


#: Named presets: name -> factory of a fresh :class:`LocalizerConfig`.
confs: Dict[str, Callable[[], LocalizerConfig]] = {'default': _default, 'fine': _fine,
                                                   'fixed4': _fixed4}


def get_conf(name: str) -> LocalizerConfig:
    """
    Return a fresh copy of a named preset.

    :param name: a key of :data:`confs`
    :return: the preset
    :raises ValueError: for an unknown name
    """
    if name not in confs:
        raise ValueError(f'unknown localizer preset {name!r}; choose from {sorted(confs)}')
    return confs[name]()
