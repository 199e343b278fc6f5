# Copyright 2026 The liteloc_ros Authors
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""
Sparse-to-dense localization of one image against a LiteLoc map (the only stateful component).

Pipeline of :meth:`Localizer.localize` (``docs/design.md``, ``../shared/docs/method.md``):

1. The image is undistorted (when the camera has distortion) and resized to the map's
   descriptor input size; everything below works in that pinhole "working" camera, and the
   pose, being independent of the image scale, is reported for the caller's camera.
2. Sparse stage: scene detector keypoints on the query descriptor map, descriptors sampled
   there, cosine top-1 against the map's landmarks, PnP-RANSAC (12 px at 640 px) -> coarse pose.
3. Dense stage, ``dense_iters`` times: render features, depth and alpha at the current pose
   (at ``1 / render_downsample`` of the working resolution), coarse dual-softmax MNN on the
   1/8 grids, fine MNN in the 8x8 windows of the full-resolution maps, rendered pixels lifted to
   3D with the bilinearly interpolated rendered depth, K-means condensing to ``condense_k``
   matches, PnP-RANSAC (8 px). An iteration is kept only when its PnP is consistent (enough
   inliers and inlier ratio, a bounded step); otherwise the stage stops.
4. Covariance of the final pose from its inliers (:func:`liteloc_ros.localization.covariance.pose_covariance`).

Pixel thresholds are given for a 640-pixel long side and scale with the working image.

Threads: the localizer never changes torch's thread count; set ``torch.set_num_threads`` in the
caller (the ROS node, the evaluation CLI). Condensing with ``condense_backend='faiss'`` uses
faiss' OpenMP threads, also left to the caller (``faiss.omp_set_num_threads``). Importing
``liteloc_ros`` sets ``OMP_WAIT_POLICY=PASSIVE`` unless it is already set (see its ``__init__``):
torch's and numba's OpenMP pools spin-waiting against each other made a query take 3-4x more CPU
time here.
"""

from dataclasses import dataclass, field
import logging
from pathlib import Path
import time
from typing import Dict, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from . import matching
from ..camera import Camera
from .condense import BACKENDS as CONDENSE_BACKENDS, condense
from ..geometry import rotation_angle_deg

logger = logging.getLogger(__name__)

PRIOR_MODES = ('auto', 'always', 'never')
SOURCES = ('sparse', 'dense', 'prior', 'none')
TIME_KEYS = ('descriptors', 'detection', 'sparse_matching', 'sparse_pnp', 'render',
             'coarse_match', 'fine_match', 'clustering', 'dense_pnp', 'total')
#: Pixel thresholds in :class:`LocalizerConfig` are for this long side.
REFERENCE_LONG_SIDE = 640.0


@dataclass
class LocalizerConfig:
    """
    Options of :class:`Localizer`; validated on construction.

    :param device: torch device of the map, the networks and the renderer ('cpu' or 'cuda')
    :param descriptor_weights: weights file of the descriptor network (needed for SuperPoint)
    :param render_backend: renderer backend (:func:`liteloc_ros.gaussians.render.render`)
    :param pnp_backend: PnP backend (:func:`liteloc_ros.localization.pnp.estimate_pose`)
    :param nms_radius_px: detector NMS radius in working-image pixels (STDLoc: 4 px), rounded
        to score-map cells
    :param top_k: most keypoints of the sparse stage
    :param sparse_min_similarity: cosine floor of a keypoint-to-landmark match
    :param sparse_ratio: distance ratio test of the sparse matches (1.0 disables it)
    :param sparse_threshold_px: RANSAC threshold of the sparse PnP (pixels at 640 px)
    :param sparse_min_inliers: fewest sparse inliers for a coarse pose
    :param sparse_min_inlier_ratio: fewest sparse inliers as a fraction of the sparse matches
    :param dense_iters: dense refinement iterations (0: sparse only)
    :param render_downsample: the dense stage renders at ``1 / render_downsample`` of the
        working resolution (1, 2, 4 or 8) and upsamples the features for fine matching.
        4 (160x120 at 640x480, twice the descriptor grid) was as accurate as 2 or 1 on
        redkitchen (medians 0.98 / 0.99 cm at 4 / 2 on 70 queries; 1.07 / 1.10 / 1.12 cm at
        4 / 2 / 1 on 35 queries of an earlier map) at 0.55x the time of 2: the map, not the
        fine resolution, sets the accuracy
    :param min_alpha: rendered pixels with a lower accumulated opacity are not matched
    :param coarse_temperature: dual-softmax temperature of the coarse matching
    :param coarse_min_confidence: confidence floor of the coarse matches
    :param coarse_radius: 0: all-vs-all coarse matching in every dense iteration (STDLoc);
        R > 0: after the first kept dense iteration, search only within R cells of each query
        cell (:func:`liteloc_ros.localization.matching.coarse_match_local`), a CPU saving
    :param fine_temperature: dual-softmax temperature of the fine matching
    :param fine_min_confidence: confidence floor of the fine matches
    :param fine_subpixel: sub-pixel refinement of the rendered side of the fine matches
    :param fine_full_res: fine matching in 8x8 windows of full-resolution maps (STDLoc): the
        rendered features are bilinearly upsampled from the render resolution; otherwise the
        fine level is the render resolution itself (``8 / render_downsample`` windows)
    :param depth_max_rel_spread: a rendered depth sample is refused when its four neighbours
        spread by more than this fraction (an occlusion edge)
    :param condense: condense the dense matches by K-means before PnP (LiteLoc)
    :param condense_k: number of clusters K
    :param kmeans_iters: Lloyd iterations of the condensing
    :param condense_points_per_centroid: training subsample per cluster
    :param condense_backend: nearest-centroid search of the condensing ('kdtree' or 'faiss')
    :param condense_warm_start: start each dense iteration's K-means from the previous one's
    :param dense_threshold_px: RANSAC threshold of the dense PnP (pixels at 640 px)
    :param dense_min_inliers: fewest dense inliers for a dense iteration to be kept
    :param dense_min_inlier_ratio: fewest dense inliers as a fraction of the PnP input
    :param dense_max_step_m: largest camera-centre move a dense iteration may make (metres)
    :param dense_max_step_deg: largest rotation a dense iteration may make (degrees)
    :param dense_keep_best: return the kept dense iteration with the highest inlier ratio
        instead of the last one (later iterations can drift on an imperfect map)
    :param require_dense: with ``dense_iters > 0``, fail when no dense iteration is kept
        (the dense stage then verifies the sparse pose; a wrong sparse pose rarely survives)
    :param prior_mode: use of a prior pose: 'never' ignores it; 'always' skips the sparse stage
        and starts the dense stage at the prior; 'auto' runs the sparse stage and falls back
        to the prior as the dense start when the sparse pose fails or is far from the prior
    :param prior_max_translation_m: 'auto': farthest a sparse pose may be from the prior
    :param prior_max_rotation_deg: 'auto': largest rotation between sparse pose and prior
    :param pnp_max_iters: most RANSAC iterations
    :param pnp_min_iters: fewest RANSAC iterations
    :param pose_min_sigma_px: floor of the residual standard deviation of the covariance (px)
    """

    device: str = 'cpu'
    descriptor_weights: Optional[str] = None
    render_backend: str = 'auto'
    pnp_backend: str = 'auto'
    nms_radius_px: float = 4.0
    top_k: int = 2048
    sparse_min_similarity: float = 0.0
    sparse_ratio: float = 1.0
    sparse_threshold_px: float = 12.0
    sparse_min_inliers: int = 30
    sparse_min_inlier_ratio: float = 0.05
    dense_iters: int = 4
    render_downsample: int = 4
    min_alpha: float = 0.05
    coarse_temperature: float = 0.1
    coarse_min_confidence: float = 0.0
    coarse_radius: int = 2
    fine_temperature: float = 0.1
    fine_min_confidence: float = 0.0
    fine_subpixel: bool = True
    fine_full_res: bool = False
    depth_max_rel_spread: float = 0.1
    condense: bool = True
    condense_k: int = 1024
    kmeans_iters: int = 5
    condense_points_per_centroid: int = 4
    condense_backend: str = 'kdtree'
    condense_warm_start: bool = True
    dense_threshold_px: float = 8.0
    dense_min_inliers: int = 50
    dense_min_inlier_ratio: float = 0.1
    dense_max_step_m: float = 1.0
    dense_max_step_deg: float = 20.0
    dense_keep_best: bool = True
    require_dense: bool = True
    prior_mode: str = 'auto'
    prior_max_translation_m: float = 0.5
    prior_max_rotation_deg: float = 20.0
    pnp_max_iters: int = 10000
    pnp_min_iters: int = 50
    pose_min_sigma_px: float = 0.3

    def __post_init__(self) -> None:
        if self.prior_mode not in PRIOR_MODES:
            raise ValueError(f'prior_mode must be one of {PRIOR_MODES}, got {self.prior_mode!r}')
        if self.condense_backend not in CONDENSE_BACKENDS:
            raise ValueError(f'condense_backend must be one of {CONDENSE_BACKENDS}, got '
                             f'{self.condense_backend!r}')
        if self.render_downsample not in (1, 2, 4, 8):
            raise ValueError(f'render_downsample must be 1, 2, 4 or 8, got '
                             f'{self.render_downsample}')
        ints = {'top_k': 1, 'sparse_min_inliers': 4, 'dense_min_inliers': 4, 'condense_k': 4,
                'condense_points_per_centroid': 1, 'pnp_max_iters': 1, 'pnp_min_iters': 0,
                'dense_iters': 0, 'kmeans_iters': 0, 'coarse_radius': 0}
        for name, low in ints.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f'{name} must be an integer >= {low}, got {v!r}')
        positive = ('sparse_threshold_px', 'dense_threshold_px', 'coarse_temperature',
                    'fine_temperature', 'depth_max_rel_spread', 'dense_max_step_m',
                    'dense_max_step_deg', 'prior_max_translation_m', 'prior_max_rotation_deg',
                    'pose_min_sigma_px', 'nms_radius_px')
        for name in positive:
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f'{name} must be positive, got {v!r}')
        unit = ('min_alpha', 'coarse_min_confidence', 'fine_min_confidence',
                'sparse_min_inlier_ratio', 'dense_min_inlier_ratio')
        for name in unit:
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise ValueError(f'{name} must be in [0, 1), got {v!r}')
        if not -1.0 <= self.sparse_min_similarity < 1.0:
            raise ValueError(f'sparse_min_similarity must be in [-1, 1), got '
                             f'{self.sparse_min_similarity!r}')
        if not 0.0 < self.sparse_ratio <= 1.0:
            raise ValueError(f'sparse_ratio must be in (0, 1], got {self.sparse_ratio!r}')


@dataclass
class LocalizationResult:
    """
    Outcome of :meth:`Localizer.localize`.

    :param success: whether a pose was found
    :param reason: '' on success, else a human-readable cause
    :param T_cw: world-to-camera pose (4x4 float64), None on failure
    :param covariance: 6x6 covariance of the camera pose in the world frame, ordered
        ``(x, y, z, rot_x, rot_y, rot_z)`` as ROS ``PoseWithCovariance`` (m^2, rad^2)
    :param source: 'sparse' (sparse PnP pose; dense stage off or not kept), 'dense' (dense
        refinement of the sparse pose), 'prior' (dense refinement started at the prior pose),
        'none' (failure)
    :param sparse_inliers: inliers of the sparse PnP
    :param dense_inliers: inliers of the last kept dense PnP
    :param dense_matches: dense matches of the last dense iteration (before condensing)
    :param condensed_matches: matches given to its PnP (after condensing)
    :param times: seconds per stage (:data:`TIME_KEYS`), summed over dense iterations
    """

    success: bool
    reason: str
    T_cw: Optional[np.ndarray]
    covariance: Optional[np.ndarray]
    source: str
    sparse_inliers: int = 0
    dense_inliers: int = 0
    dense_matches: int = 0
    condensed_matches: int = 0
    times: Dict[str, float] = field(default_factory=lambda: {k: 0.0 for k in TIME_KEYS})


class _Timer:
    """Adds the wall time of a ``with`` block to ``times[key]``."""

    def __init__(self, times: Dict[str, float], key: str):
        self.times, self.key = times, key

    def __enter__(self) -> None:
        self.t0 = time.perf_counter()

    def __exit__(self, *exc) -> None:
        self.times[self.key] += time.perf_counter() - self.t0


def validate_pose(T: np.ndarray, name: str = 'pose', tol: float = 1e-4) -> np.ndarray:
    """
    Check that ``T`` is a finite rigid 4x4 transform.

    :param T: candidate pose
    :param name: name used in the error message
    :param tol: tolerance on ``R R^T = I`` and the last row
    :return: the pose as a float64 array
    :raises ValueError: when it is not
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f'{name} must be a 4x4 matrix, got shape {T.shape}')
    if not np.all(np.isfinite(T)):
        raise ValueError(f'{name} contains NaN or infinite values')
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=tol) or np.linalg.det(R) <= 0 or \
            not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
        raise ValueError(f'{name} is not a rigid transform (rotation not orthonormal or last '
                         f'row not [0, 0, 0, 1])')
    return T


def _pose_step(T_a: np.ndarray, T_b: np.ndarray) -> Tuple[float, float]:
    """Camera-centre distance (m) and rotation angle (deg) between two poses."""
    c_a = -T_a[:3, :3].T @ T_a[:3, 3]
    c_b = -T_b[:3, :3].T @ T_b[:3, 3]
    return float(np.linalg.norm(c_a - c_b)), rotation_angle_deg(T_a[:3, :3] @ T_b[:3, :3].T)


def _cell_centres(idx: torch.Tensor, w: int) -> torch.Tensor:
    """Pixel centres ``[M, 2]`` of flat grid indices in a grid ``w`` cells wide."""
    rows = torch.div(idx, w, rounding_mode='floor')
    return torch.stack([(idx - rows * w).float() + 0.5, rows.float() + 0.5], dim=1)


class Localizer:
    """
    Localizes images against one LiteLoc map, loaded once.

    :param map_or_path: a :class:`liteloc_ros.mapfile.LiteLocMap` or the path of a map file
    :param config: options (:class:`LocalizerConfig`)
    """

    def __init__(self, map_or_path, config: Optional[LocalizerConfig] = None):
        from ..networks.detector import SceneDetector
        from ..networks.features import DescriptorExtractor
        self.config = config if config is not None else LocalizerConfig()
        self.device = torch.device(self.config.device)
        if isinstance(map_or_path, (str, Path)):
            from ..mapfile import load_map
            self.map = load_map(map_or_path, device=self.device)
        else:
            self.map = map_or_path
        m = self.map
        self.field = m.field.to(device=self.device, dtype=torch.float32)
        backbone = m.meta.get('backbone') if isinstance(m.meta, dict) else None
        if not isinstance(backbone, dict):
            raise ValueError('map meta lacks the backbone info {name, dim, stride, long_side}')
        self.extractor = DescriptorExtractor.from_info(
            backbone, weights=self.config.descriptor_weights, device=self.device)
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
        logger.info('localizer ready: %d Gaussians, %d landmarks, %s backbone, device %s',
                    self.field.num, ids.numel(), self.extractor.name, self.device)

    # ------------------------------------------------------------------ public API

    def localize(self, image_rgb: np.ndarray, camera: Camera,
                 prior_T_cw: Optional[np.ndarray] = None) -> LocalizationResult:
        """
        Pose of the camera that took ``image_rgb``.

        :param image_rgb: RGB image, uint8 [H, W, 3], the size of ``camera``
        :param camera: intrinsics of the image (distortion allowed)
        :param prior_T_cw: optional world-to-camera prior pose (see ``prior_mode``)
        :return: the result; a failure has ``success=False``, a ``reason`` and no pose
        :raises ValueError: on an invalid image, camera or prior
        """
        t0 = time.perf_counter()
        self._check_inputs(image_rgb, camera)
        if prior_T_cw is not None:
            prior_T_cw = validate_pose(prior_T_cw, 'prior_T_cw')
        times = {k: 0.0 for k in TIME_KEYS}
        with torch.inference_mode():
            result = self._localize(image_rgb, camera, prior_T_cw, times)
        times['total'] = time.perf_counter() - t0
        result.times = times
        return result

    # ------------------------------------------------------------------ internals

    @staticmethod
    def _check_inputs(image: np.ndarray, camera: Camera) -> None:
        if not isinstance(camera, Camera):
            raise ValueError(f'camera must be a liteloc_ros.camera.Camera, got {type(camera)}')
        if not isinstance(image, np.ndarray):
            raise ValueError(f'image must be a numpy array, got {type(image)}')
        if image.dtype != np.uint8:
            raise ValueError(f'image must be uint8, got {image.dtype}')
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f'image must be RGB [H, W, 3], got shape {image.shape}')
        if image.shape[:2] != (camera.height, camera.width):
            raise ValueError(f'image is {image.shape[1]}x{image.shape[0]} but the camera is '
                             f'{camera.width}x{camera.height}')

    def _working_view(self, image: np.ndarray, camera: Camera) -> Tuple[np.ndarray, Camera]:
        import cv2
        if camera.has_distortion:
            image = camera.undistort_image(image)
            camera = camera.undistorted()
        W, H = self.extractor.input_size(camera.width, camera.height)
        if (W, H) != (camera.width, camera.height):
            interp = cv2.INTER_AREA if W * H < camera.width * camera.height else \
                cv2.INTER_LINEAR
            image = cv2.resize(image, (W, H), interpolation=interp)
            camera = camera.scaled(W, H)
        return np.ascontiguousarray(image), camera

    def _failure(self, reason: str, sparse_inliers: int = 0) -> LocalizationResult:
        logger.debug('localization failed: %s', reason)
        return LocalizationResult(False, reason, None, None, 'none', sparse_inliers=sparse_inliers)

    def _localize(self, image: np.ndarray, camera: Camera, prior: Optional[np.ndarray],
                  times: Dict[str, float]) -> LocalizationResult:
        cfg = self.config
        with _Timer(times, 'descriptors'):
            image_w, cam_w = self._working_view(image, camera)
            desc, _ = self.extractor.describe(image_w)          # [D, h, w]
        px = max(cam_w.width, cam_w.height) / REFERENCE_LONG_SIDE

        use_prior = prior is not None and cfg.prior_mode != 'never'
        start, source, sparse_inl, sparse = None, 'none', 0, None
        reason = ''
        if not (use_prior and cfg.prior_mode == 'always'):
            sparse, reason, sparse_inl = self._sparse(desc, cam_w, px, times)
            if sparse is not None:
                start, source = sparse[0], 'sparse'
                if use_prior:
                    dt, dr = _pose_step(start, prior)
                    if dt > cfg.prior_max_translation_m or dr > cfg.prior_max_rotation_deg:
                        logger.debug('sparse pose %.2f m / %.1f deg from the prior: using the '
                                     'prior', dt, dr)
                        start, source = None, 'none'
                        reason = f'sparse pose {dt:.2f} m / {dr:.1f} deg from the prior'
        if start is None and use_prior:
            start, source = prior, 'prior'
        if start is None:
            return self._failure(reason or 'no pose', sparse_inl)
        if cfg.dense_iters == 0:
            if source == 'prior':
                return self._failure('dense_iters is 0: nothing refines the prior', sparse_inl)
            return self._finish(*sparse, cam_w, 'sparse', sparse_inl, 0, 0, 0)

        dense = self._dense(desc, cam_w, start, px, times)
        if dense is None:
            if source == 'sparse' and not cfg.require_dense:
                return self._finish(*sparse, cam_w, 'sparse', sparse_inl, 0, 0, 0)
            return self._failure(f'dense stage did not confirm the {source} pose', sparse_inl)
        T, p2d, p3d, n_inl, n_dense, n_cond = dense
        return self._finish(T, p2d, p3d, cam_w, 'dense' if source == 'sparse' else 'prior',
                            sparse_inl, n_inl, n_dense, n_cond)

    def _finish(self, T_cw, p2d, p3d, cam_w, source, sparse_inl, dense_inl, n_dense,
                n_cond) -> LocalizationResult:
        from .covariance import pose_covariance
        cov = pose_covariance(T_cw, p2d, p3d, cam_w, min_sigma_px=self.config.pose_min_sigma_px)
        return LocalizationResult(True, '', T_cw, cov, source, sparse_inl, dense_inl, n_dense,
                                  n_cond)

    def _pnp(self, p2d, p3d, cam, threshold, min_inliers, min_ratio):
        from .pnp import estimate_pose
        cfg = self.config
        res = estimate_pose(p2d, p3d, cam, threshold_px=threshold, max_iters=cfg.pnp_max_iters,
                            min_iters=cfg.pnp_min_iters, min_inliers=min_inliers,
                            backend=cfg.pnp_backend)
        if res.success and res.num_inliers < min_ratio * len(p2d):
            res.success = False
            res.reason = (f'{res.num_inliers} inliers of {len(p2d)} matches, below the ratio '
                          f'{min_ratio}')
        return res

    def _sparse(self, desc, cam_w, px, times):
        """Sparse stage: ``((T_cw, inlier 2D, inlier 3D) or None, reason, inliers)``."""
        cfg = self.config
        with _Timer(times, 'detection'):
            nms = int(round(cfg.nms_radius_px / self.detector.stride))
            uv, _, _ = self.detector.detect(desc, nms_radius=nms, top_k=cfg.top_k)
        with _Timer(times, 'sparse_matching'):
            qdesc = matching.sample_descriptors(desc, uv, self.stride)
            m = matching.sparse_match(qdesc, self.landmark_desc, cfg.sparse_min_similarity,
                                      cfg.sparse_ratio)
        if len(m) < cfg.sparse_min_inliers:
            return None, f'{len(m)} sparse matches, fewer than {cfg.sparse_min_inliers}', 0
        p2d = uv[m.query_idx].double().cpu().numpy()
        p3d = self.landmark_xyz[m.landmark_idx.cpu().numpy()]
        with _Timer(times, 'sparse_pnp'):
            res = self._pnp(p2d, p3d, cam_w, cfg.sparse_threshold_px * px,
                            cfg.sparse_min_inliers, cfg.sparse_min_inlier_ratio)
        if not res.success:
            return None, f'sparse PnP: {res.reason}', int(res.num_inliers)
        return (res.T_cw, p2d[res.inliers], p3d[res.inliers]), '', int(res.num_inliers)

    def _render(self, T_cw, cam_render, grid_width):
        from ..gaussians.render import EPS2D, render
        # The field was fitted to renders on the descriptor grid (1 / stride of the working
        # image), dilation included: rendering k times finer needs a k^2 larger dilation to
        # reproduce those renders rather than sharper, untrained ones.
        k = cam_render.width / grid_width
        return render(self.field, cam_render.K, T_cw, cam_render.width, cam_render.height,
                      backend=self.config.render_backend, eps2d=EPS2D * k * k)

    def _dense(self, desc, cam_w, T_start, px, times):
        """
        Dense iterations from ``T_start``.

        The fine level is the render resolution, ``1 / render_downsample`` of the working
        image: the query's fine map is its 1/8 map bilinearly upsampled to that size (STDLoc
        upsamples to full resolution), the fine windows are ``8 / render_downsample`` pixels
        wide, and fine pixels map back to working pixels by the factor ``render_downsample``
        (a fine pixel centre ``(j + 0.5)`` is the centre of an ``r x r`` working block).

        :return: ``(T_cw, inlier 2D, inlier 3D, inliers, dense matches, condensed matches)``
            of the last kept iteration, or None when none was kept
        """
        cfg = self.config
        s = self.stride
        h, w = cam_w.height // s, cam_w.width // s
        r = cfg.render_downsample
        cam_render = cam_w.scaled(w * s // r, h * s // r)
        # fine level: full working resolution, or the render resolution
        f = 1 if cfg.fine_full_res else r
        window = s // f
        query_coarse = desc.permute(1, 2, 0)                      # [h, w, D]
        query_fine = None
        T = T_start
        best, best_ratio = None, 0.0
        centroids = None
        for it in range(cfg.dense_iters):
            with _Timer(times, 'render'):
                out = self._render(T, cam_render, w)
            with _Timer(times, 'coarse_match'):
                feats = out.features.float()
                alpha = out.alpha.float()
                rend_coarse = matching.downsample_map(feats, h, w)
                a_coarse = F.adaptive_avg_pool2d(alpha[None, None], (h, w))[0, 0]
                if cfg.coarse_radius > 0 and best is not None:
                    coarse = matching.coarse_match_local(
                        query_coarse, rend_coarse, a_coarse > cfg.min_alpha, cfg.coarse_radius,
                        cfg.coarse_temperature, cfg.coarse_min_confidence)
                else:
                    coarse = matching.coarse_match(query_coarse, rend_coarse,
                                                   a_coarse > cfg.min_alpha,
                                                   cfg.coarse_temperature,
                                                   cfg.coarse_min_confidence)
            if len(coarse) < 3:
                logger.debug('dense iteration %d: %d coarse matches', it, len(coarse))
                break
            with _Timer(times, 'fine_match'):
                if window == 1:
                    dm = matching.DenseMatches(*[_cell_centres(i, w) for i in
                                                 (coarse.query_idx, coarse.rendered_idx)],
                                               coarse.confidence)
                else:
                    if query_fine is None:
                        query_fine = matching.upsample_map(query_coarse, h * window,
                                                           w * window)
                    rend_fine, a_fine = feats, alpha
                    if f != r:
                        rend_fine = matching.upsample_map(feats, h * window, w * window)
                        a_fine = F.interpolate(alpha[None, None], size=(h * window, w * window),
                                               mode='bilinear', align_corners=False)[0, 0]
                    dm = matching.fine_match(query_fine, rend_fine, coarse, window,
                                             cfg.fine_temperature, cfg.fine_min_confidence,
                                             rendered_valid=a_fine > cfg.min_alpha,
                                             subpixel=cfg.fine_subpixel)
                # fine pixels -> working pixels (factor f) -> render pixels (factor 1 / r)
                r_uv = dm.rendered_uv.double().cpu().numpy() * (f / r)
                X, ok = matching.lift_to_world(r_uv, out.depth.double().cpu().numpy(),
                                               cam_render, T, cfg.depth_max_rel_spread)
                q_uv = dm.query_uv.double().cpu().numpy()[ok] * f
                r_uv = r_uv[ok] * r
                X = X[ok]
            n_dense = len(q_uv)
            if n_dense < cfg.dense_min_inliers:
                logger.debug('dense iteration %d: %d lifted matches', it, n_dense)
                break
            with _Timer(times, 'clustering'):
                if cfg.condense:
                    c = condense(q_uv, r_uv, cfg.condense_k, cfg.kmeans_iters,
                                 init_centroids=centroids if cfg.condense_warm_start else None,
                                 points_per_centroid=cfg.condense_points_per_centroid,
                                 backend=cfg.condense_backend)
                    centroids = c.centroids
                    sel = c.indices
                else:
                    sel = np.arange(n_dense)
            with _Timer(times, 'dense_pnp'):
                res = self._pnp(q_uv[sel], X[sel], cam_w, cfg.dense_threshold_px * px,
                                cfg.dense_min_inliers, cfg.dense_min_inlier_ratio)
            if not res.success:
                logger.debug('dense iteration %d rejected: %s', it, res.reason)
                break
            dt, dr = _pose_step(res.T_cw, T)
            if dt > cfg.dense_max_step_m or dr > cfg.dense_max_step_deg:
                logger.debug('dense iteration %d rejected: step %.3f m / %.2f deg', it, dt, dr)
                break
            T = res.T_cw
            ratio = res.num_inliers / len(sel)
            logger.debug('dense iteration %d: %d / %d inliers, step %.4f m / %.3f deg', it,
                         res.num_inliers, len(sel), dt, dr)
            if best is None or not cfg.dense_keep_best or ratio >= best_ratio:
                inl = res.inliers
                best = (T, q_uv[sel][inl], X[sel][inl], int(res.num_inliers), n_dense, len(sel))
                best_ratio = ratio
        return best
