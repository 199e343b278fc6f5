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

Pipeline of :meth:`Localizer.localize` (``docs/design.md``); the options of each step are the
sub-config of :class:`~liteloc_ros.localization.config.LocalizerConfig` named in brackets:

1. The image is undistorted (when the camera has distortion) and resized to the map's
   descriptor input size; everything below works in that pinhole "working" camera, and the
   pose, being independent of the image scale, is reported for the caller's camera.
2. Sparse stage [``sparse``]: scene detector keypoints on the query descriptor map,
   descriptors sampled there, cosine top-k against the map's landmarks, PnP-RANSAC -> up to
   ``sparse.hypotheses`` coarse poses (each next one from the matches the previous ones did
   not explain), tried in turn by the dense stage; without a dense confirmation a sparse pose
   is a result only when its inliers pin it down (``sparse.support_max_m``, and
   ``dense.require`` off).
3. Dense stage [``dense``], at most ``dense.iters`` times from the sparse pose (or the prior,
   [``prior``]): render features, depth and alpha at the current pose, coarse dual-softmax MNN
   on the 1/8 grids [``dense.coarse``], fine MNN in the windows under the coarse matches
   [``dense.fine``], rendered pixels lifted to 3D with the rendered depth, K-means condensing
   [``dense.condense``], PnP-RANSAC, acceptance of the step; it stops early once a step is
   negligible or no longer gains inliers; with ``dense.final_downsample``, one more iteration
   from the converged pose renders at that finer resolution.
4. Covariance of the final pose from its inliers
   (:func:`liteloc_ros.localization.covariance.pose_covariance`).

The steps are also public for frame-to-frame tracking
(:class:`liteloc_ros.localization.tracking.Tracker`): :meth:`Localizer.describe` (step 1 and
the descriptors), :meth:`Localizer.localize_features` (steps 2-4 on described features) and
:meth:`Localizer.refine` (steps 3-4 from a given pose, the first iteration optionally local).

Threads: the localizer never changes torch's thread count; set ``torch.set_num_threads`` in the
caller (the ROS node, the evaluation CLI). Condensing with ``dense.condense.backend='faiss'``
uses faiss' OpenMP threads, also left to the caller (``faiss.omp_set_num_threads``). Importing
``liteloc_ros`` sets ``OMP_WAIT_POLICY=PASSIVE`` unless it is already set, because spinning
OpenMP pools of torch and numba starve each other.
"""

import ctypes
from dataclasses import dataclass, field
import itertools
import logging
from pathlib import Path
import sys
import time
from typing import Dict, Iterator, List, NamedTuple, Optional, Tuple

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from . import matching, profiling
from .condense import condense
from .config import LocalizerConfig, REFERENCE_LONG_SIDE
from .covariance import covariance_bounds, pose_covariance
from .pnp import estimate_pose, PnPResult
from ..camera import Camera
from ..gaussians.render_types import RenderOutput
from ..gaussians.rendering import EPS2D, render
from ..geometry import make_pose, rotation_angle_deg
from ..mapfile import load_map
from ..networks.detector import SceneDetector
from ..networks.features import DescriptorExtractor

logger = logging.getLogger(__name__)

SOURCES = ('sparse', 'dense', 'prior', 'none')
MODES = ('single_shot', 'tracking')
#: Mapping cameras :meth:`Localizer.synthetic_query` chooses its view among.
SYNTHETIC_CANDIDATES = 8
#: Camera of :meth:`Localizer.warm_up` when none is given (a 640x480 VGA camera).
WARM_UP_CAMERA = Camera.pinhole(640, 480, 525.0, 525.0, 320.0, 240.0)
TIME_KEYS = ('descriptors', 'detection', 'sparse_matching', 'sparse_pnp', 'render',
             'coarse_match', 'fine_match', 'clustering', 'dense_pnp', 'total')


@dataclass
class DenseAttempt:
    """
    One start pose the dense stage tried: a sparse hypothesis or the prior.

    Kept on every single-shot result so that a refused query can be diagnosed (how far each
    start was from the truth, and why the dense stage did not keep it).

    :param T_start: world-to-camera start pose (4x4 float64)
    :param source: 'sparse' or 'prior'
    :param sparse_inliers: inliers of its sparse PnP (0 for the prior)
    :param sparse_matches: matches that PnP saw (0 for the prior)
    :param supported: a sparse pose that meets ``sparse.support_*``
    :param kept: the dense stage kept an iteration from it
    :param reason: why the dense stage kept none ('' when it kept one)
    :param covariance: 6x6 covariance of a sparse start from its PnP inliers (as a result's;
        None for the prior)
    """

    T_start: np.ndarray
    source: str
    sparse_inliers: int
    sparse_matches: int
    supported: bool
    kept: bool
    reason: str
    covariance: Optional[np.ndarray] = None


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
        refinement of the sparse pose), 'prior' (dense refinement started at the prior pose,
        or at the predicted pose while tracking), 'none' (failure)
    :param sparse_inliers: inliers of the sparse PnP
    :param dense_inliers: inliers of the returned dense PnP
    :param dense_matches: dense matches of that iteration (before condensing)
    :param condensed_matches: matches given to its PnP (after condensing)
    :param times: seconds per stage (:data:`TIME_KEYS`), summed over dense iterations
    :param mode: 'single_shot' (the full pipeline: sparse stage, or a given prior) or
        'tracking' (dense stage only, from the pose predicted by a
        :class:`~liteloc_ros.localization.tracking.Tracker`)
    :param fallback_reason: why a tracker relocalized this frame single-shot instead of
        tracking it ('' when it tracked, or when no tracker was involved)
    :param dense_iterations: dense iterations run (kept or not)
    :param scene_depth_m: median camera-frame depth of the final pose's inliers (metres; 0
        on failure), what a tracker converts predicted motion into image motion with
    :param view: the last dense render, for the next frame's :meth:`Localizer.refine` to start
        from; set by :meth:`Localizer.refine` and on request by
        :meth:`Localizer.localize_features`, else None
    :param inliers_uv: pixels ``[N, 2]`` in ``working_camera`` of the returned pose's PnP
        inliers (what a debug view draws), None on failure
    :param inliers_xyz: their world points ``[N, 3]``, None on failure
    :param working_camera: the undistorted, scaled camera those pixels are in
    :param attempts: the start poses the dense stage tried, in order (single-shot; empty while
        tracking or with ``dense.iters=0``)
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
    mode: str = 'single_shot'
    fallback_reason: str = ''
    dense_iterations: int = 0
    scene_depth_m: float = 0.0
    view: Optional['DenseView'] = field(default=None, repr=False)
    inliers_uv: Optional[np.ndarray] = field(default=None, repr=False)
    inliers_xyz: Optional[np.ndarray] = field(default=None, repr=False)
    working_camera: Optional[Camera] = field(default=None, repr=False)
    attempts: List[DenseAttempt] = field(default_factory=list, repr=False)


class _Timer:
    """Adds the wall time of a ``with`` block to ``times[key]`` (and to a profiled frame)."""

    def __init__(self, times: Dict[str, float], key: str):
        self.times, self.key = times, key
        self._stage = profiling.stage(key)

    def __enter__(self) -> None:
        self._stage.__enter__()
        self.t0 = time.perf_counter()

    def __exit__(self, *exc) -> None:
        self.times[self.key] += time.perf_counter() - self.t0
        self._stage.__exit__(*exc)


#: glibc ``mallopt`` parameters (malloc.h) and the values :func:`reuse_freed_memory` sets.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_THRESHOLD_BYTES = 32 << 20          # glibc's largest allowed value on 64-bit
_TRIM_THRESHOLD_BYTES = 256 << 20


def reuse_freed_memory() -> bool:
    """
    Make glibc keep freed memory for reuse instead of returning it to the system.

    A query allocates and frees buffers of a few MB (renders, correlation blocks, kernel
    outputs); by default glibc maps such buffers fresh and unmaps them on free, so every query
    faults their pages in again (about 2,300 page faults, 10 ms, per render on the 2-core
    development VM). With buffers below 32 MB served from the heap and the heap trimmed only
    above 256 MB free, they are reused. Process-wide; resident memory stays near its peak.

    :return: whether the thresholds were set (False off glibc Linux)
    """
    if not sys.platform.startswith('linux'):
        return False
    try:
        libc = ctypes.CDLL(None)
        return bool(libc.mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_BYTES)) and \
            bool(libc.mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD_BYTES))
    except (OSError, AttributeError):
        return False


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


def lifting_depth(out: RenderOutput, mode: str) -> torch.Tensor:
    """
    Return the depth of a render that lifts dense matches (``dense.lift_depth``).

    :param out: a render, with its median depth when ``mode`` is ``'median'``
    :param mode: ``'expected'`` or ``'median'`` (:class:`DenseConf`)
    :return: ``[H, W]`` metres, 0 where nothing is hit (and, for the median depth, where the
        transmittance stays above 0.5)
    """
    return out.median_depth if mode == 'median' else out.depth


def _pose_step(T_a: np.ndarray, T_b: np.ndarray) -> Tuple[float, float]:
    """Camera-centre distance (m) and rotation angle (deg) between two poses."""
    c_a = -T_a[:3, :3].T @ T_a[:3, 3]
    c_b = -T_b[:3, :3].T @ T_b[:3, 3]
    return float(np.linalg.norm(c_a - c_b)), rotation_angle_deg(T_a[:3, :3] @ T_b[:3, :3].T)


def _cell_centres(idx: torch.Tensor, w: int) -> torch.Tensor:
    """Pixel centres ``[M, 2]`` of flat grid indices in a grid ``w`` cells wide."""
    rows = torch.div(idx, w, rounding_mode='floor')
    return torch.stack([(idx - rows * w).float() + 0.5, rows.float() + 0.5], dim=1)


@dataclass
class _Estimate:
    """
    A pose and the correspondences that support it.

    :param T_cw: world-to-camera pose
    :param inliers_2d: inlier working-image pixels ``[N, 2]``
    :param inliers_3d: their world points ``[N, 3]``
    :param num_inliers: ``N``
    :param num_matches: matches found (dense: lifted, before condensing)
    :param num_pnp: matches given to the PnP (dense: after condensing)
    """

    T_cw: np.ndarray
    inliers_2d: np.ndarray
    inliers_3d: np.ndarray
    num_inliers: int
    num_matches: int
    num_pnp: int


@dataclass
class _DenseGrid:
    """
    Resolutions of the dense stage for one working camera.

    The fine level is either the working resolution (``dense.fine.full_res``) or the render
    resolution, ``1 / r`` of the working image: the query's fine map is its 1/8 map bilinearly
    upsampled to that size (STDLoc upsamples to full resolution), the fine windows are
    ``stride / f`` pixels wide, and fine pixels map back to working pixels by the factor ``f``
    (a fine pixel centre ``(j + 0.5)`` is the centre of an ``f x f`` working block).

    :param h: coarse grid rows (descriptor map)
    :param w: coarse grid columns
    :param r: render downsampling of the working image
    :param f: fine level downsampling of the working image (1 or ``r``)
    :param window: fine window size in fine pixels
    :param cam_render: camera of the renders
    """

    h: int
    w: int
    r: int
    f: int
    window: int
    cam_render: Camera

    @classmethod
    def of(cls, cam_w: Camera, stride: int, render_downsample: int,
           full_res: bool) -> '_DenseGrid':
        """Grid of the working camera ``cam_w`` with descriptor ``stride``."""
        s, r = stride, render_downsample
        h, w = cam_w.height // s, cam_w.width // s
        f = 1 if full_res else r
        return cls(h, w, r, f, s // f, cam_w.scaled(w * s // r, h * s // r))


@dataclass
class DenseView:
    """
    A dense-stage render: what the matching uses of it, reusable while the camera is the same.

    :param T_cw: the world-to-camera pose rendered (4x4)
    :param camera: the render's pinhole camera (``1 / dense.render_downsample`` of the
        working camera)
    :param features: rendered features, channel last ``[H, W, D]`` float32
    :param alpha: accumulated opacity ``[H, W]`` float32
    :param depth: rendered depth that lifts matches (``dense.lift_depth``) ``[H, W]``
        (metres, 0 where nothing is hit)
    """

    T_cw: np.ndarray
    camera: Camera
    features: torch.Tensor
    alpha: torch.Tensor
    depth: torch.Tensor

    def _surface_motion(self, T_cw: np.ndarray, stride: int) -> Optional[np.ndarray]:
        """
        Image displacement of the rendered surface points when seen from ``T_cw`` instead.

        :param T_cw: the other world-to-camera pose (4x4)
        :param stride: sample the depth at the centres of cells of ``stride`` render pixels
        :return: rendered position minus position seen ``[N, 2]`` (render pixels, u then v),
            None when fewer than 10 rendered points are usable (in front of both cameras)
        """
        depth = self.depth.detach().cpu().numpy()[stride // 2::stride, stride // 2::stride]
        ii, jj = np.nonzero(depth > 0)
        if ii.size < 10:
            return None
        uv = np.stack([jj * stride + stride // 2 + 0.5, ii * stride + stride // 2 + 0.5], 1)
        X = self.camera.unproject(uv, depth[ii, jj])
        D = T_cw @ np.linalg.inv(self.T_cw)
        Y = X @ D[:3, :3].T + D[:3, 3]
        front = Y[:, 2] > 1e-6
        if front.sum() < 10:
            return None
        uv2, _ = self.camera.project(Y[front])
        return uv[front] - uv2

    def image_shift(self, T_cw: np.ndarray, stride: int) -> Tuple[Tuple[int, int], float]:
        """
        Shift of the rendered content when seen from another pose (cells).

        The rendered surface points move, in cells of ``stride`` render pixels, when the
        camera is at ``T_cw`` instead: their median shift (rounded) and the spread around it.

        :param T_cw: the other world-to-camera pose (4x4)
        :param stride: render pixels per cell
        :return: ``((dy, dx), spread)``: the median shift of the rendered surface points (rows,
            columns) and the 90th percentile of their distance to it, in cells; ``((0, 0),
            inf)`` when nothing usable is rendered
        """
        d = self._surface_motion(T_cw, stride)
        if d is None:
            return (0, 0), float('inf')
        med = np.median(d, axis=0)
        spread = float(np.percentile(np.linalg.norm(d - med, axis=1), 90)) / stride
        return (int(np.round(med[1] / stride)), int(np.round(med[0] / stride))), spread

    def warped(self, T_cw: np.ndarray) -> 'DenseView':
        """
        Resample this render as seen from a nearby pose (a backward warp by its depth).

        Each pixel of the new view takes its depth from the same pixel of this one (close for
        sub-pixel to pixel motions away from occlusion edges), is moved into this view and
        samples features, opacity and depth there bilinearly; pixels whose source is outside
        this render get none. It costs a resampling instead of a render.

        :param T_cw: the nearby world-to-camera pose (4x4)
        :return: the warped view at ``T_cw`` (same camera; depth in the new camera)
        """
        H, W = self.depth.shape
        K = self.camera.K
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        depth = self.depth.float()
        vv, uu = torch.meshgrid(torch.arange(H, dtype=torch.float32) + 0.5,
                                torch.arange(W, dtype=torch.float32) + 0.5, indexing='ij')

        def move(u, v, z, T):
            """Pixels with camera depth ``z`` moved by the camera-to-camera motion ``T``."""
            R = torch.as_tensor(T[:3, :3], dtype=torch.float32)
            t = torch.as_tensor(T[:3, 3], dtype=torch.float32)
            X = torch.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1) @ R.T + t
            zc = X[..., 2].clamp_min(1e-6)
            return fx * X[..., 0] / zc + cx, fy * X[..., 1] / zc + cy, X[..., 2]

        valid = depth > 0
        z = torch.where(valid, depth, depth[valid].median() if valid.any() else
                        torch.tensor(1.0))
        su, sv, _ = move(uu, vv, z, self.T_cw @ np.linalg.inv(T_cw))   # new -> this view
        grid = torch.stack([2 * su / W - 1, 2 * sv / H - 1], -1)[None]

        def sample(x):
            return F.grid_sample(x, grid, mode='bilinear', padding_mode='zeros',
                                 align_corners=False)[0]

        feats = sample(self.features.permute(2, 0, 1)[None]).permute(1, 2, 0).contiguous()
        alpha = sample(self.alpha[None, None])[0]
        d_src = sample(depth[None, None])[0]
        _, _, z_new = move(su, sv, d_src, T_cw @ np.linalg.inv(self.T_cw))
        new_depth = torch.where(d_src > 0, z_new, torch.zeros_like(z_new)).to(self.depth.dtype)
        return DenseView(np.array(T_cw, dtype=np.float64), self.camera, feats, alpha, new_depth)

    def shift_px(self, T_cw: np.ndarray, stride: int) -> float:
        """
        How far the rendered content moves when seen from another pose (render pixels).

        A render at ``T_cw`` would differ from this one by about this much, so when it is
        small the render need not be redone.

        :param T_cw: the other world-to-camera pose (4x4)
        :param stride: sample the rendered surface every ``stride`` render pixels
        :return: the 90th percentile of the rendered surface points' displacement (render
            pixels); inf when nothing usable is rendered
        """
        d = self._surface_motion(T_cw, stride)
        if d is None:
            return float('inf')
        return float(np.percentile(np.linalg.norm(d, axis=1), 90))


@dataclass
class QueryFeatures:
    """
    A query image prepared for matching (:meth:`Localizer.describe`).

    :param camera: working pinhole camera: the input camera undistorted and scaled to the
        map's descriptor input size
    :param desc: L2-normalised dense descriptor map of the working image ``[D, h, w]``
    :param seconds: time spent preparing and describing the image
    """

    camera: Camera
    desc: torch.Tensor
    seconds: float


class _Trial(NamedTuple):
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

    def estimate(self) -> '_Estimate':
        """Return the trial's PnP pose with its inlier matches."""
        res, sel = self.pnp, self.selected
        return _Estimate(res.T_cw, self.q_uv[sel][res.inliers], self.X[sel][res.inliers],
                         int(res.num_inliers), len(self.q_uv), len(sel))


class _Hypothesis(NamedTuple):
    """
    One sparse pose for the dense stage to start from.

    :param estimate: the PnP pose with its inliers
    :param covariance: its covariance from those inliers
    :param supported: its inlier ratio and that covariance's 95 % bounds meet
        ``sparse.support_*``: it may be a result without a dense confirmation
    :param reason: its inlier count and bounds, for messages
    """

    estimate: '_Estimate'
    covariance: np.ndarray
    supported: bool
    reason: str


class _DenseOutcome(NamedTuple):
    """
    What the dense stage ends with.

    :param best: the kept iteration with the best inlier ratio (``dense.keep_best``) or the
        last kept one; None when none was kept
    :param iterations: iterations run (kept or not)
    :param reason: why the last iteration run was not kept ('' when it was)
    :param view: the last render made (None when none was)
    """

    best: Optional[_Estimate]
    iterations: int
    reason: str
    view: Optional[DenseView]


class Localizer:
    """
    Localizes images against one LiteLoc map, loaded once.

    With ``config.reuse_freed_memory`` (the default) the constructor calls
    :func:`reuse_freed_memory`, a process-wide allocator setting.

    :param map_or_path: a :class:`liteloc_ros.mapfile.LiteLocMap` or the path of a map file
    :param config: options (:class:`LocalizerConfig`)
    """

    def __init__(self, map_or_path, config: Optional[LocalizerConfig] = None):
        self.config = config if config is not None else LocalizerConfig()
        self.device = torch.device(self.config.device)
        if self.config.reuse_freed_memory:
            reuse_freed_memory()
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
        logger.info('localizer ready: %d Gaussians, %d landmarks, %s backbone, device %s',
                    self.field.num, ids.numel(), self.extractor.name, self.device)

    # ------------------------------------------------------------------ public API

    def localize(self, image_rgb: np.ndarray, camera: Camera,
                 prior_T_cw: Optional[np.ndarray] = None) -> LocalizationResult:
        """
        Pose of the camera that took ``image_rgb``.

        :param image_rgb: RGB image, uint8 [H, W, 3], the size of ``camera``
        :param camera: intrinsics of the image (distortion allowed)
        :param prior_T_cw: optional world-to-camera prior pose (see ``config.prior.mode``)
        :return: the result; a failure has ``success=False``, a ``reason`` and no pose
        :raises ValueError: on an invalid image, camera or prior
        """
        t0 = time.perf_counter()
        if prior_T_cw is not None:
            prior_T_cw = validate_pose(prior_T_cw, 'prior_T_cw')
        return self.localize_features(self.describe(image_rgb, camera), prior_T_cw, t0)

    def warm_up(self, camera: Optional[Camera] = None) -> float:
        """
        Run every stage once on a synthetic view of the map, so no real frame runs one first.

        numba compiles the kernels on first use and caches them on disk; in the first process
        after an install that takes tens of seconds on two cores. The thread pools of torch
        and numba (OpenMP) belong to the thread that calls them, so a server calls this on
        the thread that will localize, before it takes frames. The descriptors of the view
        are the field's own render (:meth:`synthetic_query`), so the stages that run only
        once a pose is found (condensing, the later dense iterations, the covariance) run
        too. The results are discarded.

        :param camera: camera of the images to come (default: :data:`WARM_UP_CAMERA`)
        :return: seconds it took
        """
        t0 = time.perf_counter()
        query, T_cw = self.warm_up_view(camera)
        with torch.inference_mode():
            self.refine(query, T_cw, first_radius=0, max_iters=1)
            self.refine(query, T_cw, first_radius=self.config.dense.coarse.radius or 2,
                        max_iters=1)
        return time.perf_counter() - t0

    def warm_up_view(self, camera: Optional[Camera] = None
                     ) -> Tuple['QueryFeatures', np.ndarray]:
        """
        Run the single-shot stages once on a noise image and once on a synthetic view.

        The first half of :meth:`warm_up`, for callers that go on with tracked steps on the
        same view (``tracking.warm_up``) instead of :meth:`warm_up`'s two refinements.

        :param camera: camera of the images to come (default: :data:`WARM_UP_CAMERA`)
        :return: ``(query, T_cw)`` of :meth:`synthetic_query`
        """
        cam = camera or WARM_UP_CAMERA
        image = np.random.default_rng(0).integers(0, 256, (cam.height, cam.width, 3),
                                                  dtype=np.uint8)
        with torch.inference_mode():
            noise = self.describe(image, cam)
            self.localize_features(noise)
            query, T_cw = self.synthetic_query(noise)
            self.localize_features(query)
        return query, T_cw

    def synthetic_query(self, like: 'QueryFeatures') -> Tuple['QueryFeatures', np.ndarray]:
        """
        Features of a view of the map made from the field itself, for warm-ups and checks.

        The pose is the one, of up to :data:`SYNTHETIC_CANDIDATES` of the map's mapping cameras,
        whose render is most covered; a map without its mapping cameras looks from the centre
        of the Gaussians along an axis (or from 2 m in front of the landmarks' median). The
        descriptor map is the field's render on the descriptor grid, L2-normalised.

        :param like: features of a real image (:meth:`describe`): the working camera and the
            descriptor type to use
        :return: ``(query, T_cw)``: the features and the world-to-camera pose they show
        """
        cam_w = like.camera
        grid = _DenseGrid.of(cam_w, self.stride, 1, False)
        cam = cam_w.scaled(grid.w, grid.h)
        best = None
        for T_cw in self._candidate_views():
            out = render(self.field, cam.K, T_cw, cam.width, cam.height,
                         backend=self.config.render_backend)
            cover = float(out.alpha.mean())
            if best is None or cover > best[0]:
                best = (cover, T_cw, out.features)
        _, T_cw, feats = best
        desc = F.normalize(feats.float().permute(2, 0, 1), dim=0).contiguous()
        return QueryFeatures(cam_w, desc.to(like.desc.dtype), 0.0), T_cw

    def _candidate_views(self) -> Iterator[np.ndarray]:
        """World-to-camera poses that may see the map (see :meth:`synthetic_query`)."""
        views = getattr(self.map, 'views', None)
        if views:
            T = views['T_cw'].numpy()
            for i in np.linspace(0, len(T) - 1, min(len(T), SYNTHETIC_CANDIDATES)).astype(int):
                yield T[i]
            return
        centre = np.median(self.landmark_xyz, axis=0)
        yield make_pose(np.eye(3), -(centre - np.array([0.0, 0.0, 2.0])))
        inside = self.field.means.detach().double().cpu().numpy().mean(axis=0)
        for forward in np.vstack([np.eye(3), -np.eye(3)]):
            up = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.9 else np.array([0, 1.0, 0])
            right = np.cross(forward, up)
            right /= np.linalg.norm(right)
            R_wc = np.stack([right, np.cross(forward, right), forward], axis=1)
            yield make_pose(R_wc.T, -R_wc.T @ inside)

    def describe(self, image_rgb: np.ndarray, camera: Camera) -> QueryFeatures:
        """
        Undistort and resize an image to the working camera and compute its descriptors.

        :param image_rgb: RGB image, uint8 [H, W, 3], the size of ``camera``
        :param camera: intrinsics of the image (distortion allowed)
        :return: the features, for :meth:`localize_features` or :meth:`refine`
        :raises ValueError: on an invalid image or camera
        """
        t0 = time.perf_counter()
        self._check_inputs(image_rgb, camera)
        with torch.inference_mode(), profiling.stage('descriptors'):
            image_w, cam_w = self._working_view(image_rgb, camera)
            desc, _ = self.extractor.describe(image_w)          # [D, h, w]
        return QueryFeatures(cam_w, desc, time.perf_counter() - t0)

    def localize_features(self, query: QueryFeatures, prior_T_cw: Optional[np.ndarray] = None,
                          start_time: Optional[float] = None,
                          keep_view: bool = False) -> LocalizationResult:
        """
        Single-shot localization of described features (:meth:`localize` after :meth:`describe`).

        :param query: features of :meth:`describe`
        :param prior_T_cw: optional world-to-camera prior pose (see ``config.prior.mode``)
        :param start_time: ``time.perf_counter()`` at which the query started (for
            ``times['total']``; default: now minus the description time)
        :param keep_view: return the last dense render in ``result.view`` (for a tracker)
        :return: the result, ``mode='single_shot'``
        :raises ValueError: on an invalid prior
        """
        t0 = time.perf_counter() - query.seconds if start_time is None else start_time
        if prior_T_cw is not None:
            prior_T_cw = validate_pose(prior_T_cw, 'prior_T_cw')
        times = {k: 0.0 for k in TIME_KEYS}
        times['descriptors'] = query.seconds
        with torch.inference_mode():
            result = self._localize(query, prior_T_cw, times)
        if not keep_view:
            result.view = None
        times['total'] = time.perf_counter() - t0
        result.times = times
        return result

    def refine(self, query: QueryFeatures, T_start: np.ndarray,
               first_radius: Optional[int] = None, max_iters: Optional[int] = None,
               first_view: Optional['DenseView'] = None,
               max_offset: Optional[Tuple[float, float]] = None,
               stop_shift_px: float = 0.0, warp_px: float = 0.0,
               retry_all: bool = False) -> LocalizationResult:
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
        for name, v in (('stop_shift_px', stop_shift_px), ('warp_px', warp_px)):
            if not v >= 0:
                raise ValueError(f'{name} must be >= 0, got {v!r}')
        times = {k: 0.0 for k in TIME_KEYS}
        px = max(query.camera.width, query.camera.height) / REFERENCE_LONG_SIDE
        with torch.inference_mode():
            out = self._dense(query.desc, query.camera, T_start, px, times,
                              first_radius=first_radius, iters=iters, retry_all=retry_all,
                              first_view=first_view, max_offset=max_offset,
                              stop_shift_px=stop_shift_px, warp_px=warp_px)
            if out.best is None:
                result = self._failure(f'dense stage rejected the start pose ({out.reason})')
            else:
                result = self._finish(out.best, query.camera, 'prior', 0)
        result.dense_iterations = out.iterations
        result.view = out.view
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

    def _localize(self, query: QueryFeatures, prior: Optional[np.ndarray],
                  times: Dict[str, float]) -> LocalizationResult:
        cfg = self.config
        desc, cam_w = query.desc, query.camera
        px = max(cam_w.width, cam_w.height) / REFERENCE_LONG_SIDE

        use_prior = prior is not None and cfg.prior.mode != 'never'
        hyps, reason, sparse_inl = iter(()), '', 0
        first = None
        if not (use_prior and cfg.prior.mode == 'always'):
            hyps, reason, sparse_inl = self._sparse(desc, cam_w, px, times)
            first = next(hyps, None)
            if use_prior and first is not None:
                dt, dr = _pose_step(first.estimate.T_cw, prior)
                if dt > cfg.prior.max_translation_m or dr > cfg.prior.max_rotation_deg:
                    logger.debug('sparse pose %.2f m / %.1f deg from the prior: using the '
                                 'prior', dt, dr)
                    reason = f'sparse pose {dt:.2f} m / {dr:.1f} deg from the prior'
                    first = None
        if first is None and not use_prior:
            return self._failure(reason or 'no pose', sparse_inl)
        if cfg.dense.iters == 0:
            if first is None:
                return self._failure('dense.iters is 0: nothing refines the prior', sparse_inl)
            if not first.supported:
                return self._failure(f'dense.iters is 0 and the sparse pose is not supported '
                                     f'({first.reason})', sparse_inl)
            return self._finish(first.estimate, cam_w, 'sparse', sparse_inl, first.covariance)

        if first is None:
            source, starts = 'prior', iter([None])
        else:   # the next hypotheses are computed only when the dense stage rejects one
            source, starts = 'sparse', itertools.chain([first], hyps)
        iterations, outcomes, attempts = 0, [], []
        for hyp in starts:
            T_start = prior if hyp is None else hyp.estimate.T_cw
            out = self._dense(desc, cam_w, T_start, px, times)
            iterations += out.iterations
            outcomes.append(out)
            kept = out.best is not None
            T0 = np.array(T_start, dtype=np.float64)
            attempts.append(
                DenseAttempt(T0, 'prior', 0, 0, False, kept, out.reason) if hyp is None else
                DenseAttempt(T0, 'sparse', hyp.estimate.num_inliers, hyp.estimate.num_matches,
                             hyp.supported, kept, out.reason, hyp.covariance))
            if kept:
                result = self._finish(out.best, cam_w, 'dense' if source == 'sparse' else 'prior',
                                      sparse_inl)
                break
        else:
            if source == 'sparse' and not cfg.dense.require and first.supported:
                result = self._finish(first.estimate, cam_w, 'sparse', sparse_inl,
                                      first.covariance)
            else:
                n = len(outcomes)
                what = f'{n} {source} poses' if n > 1 else f'the {source} pose'
                result = self._failure(f'dense stage did not confirm {what} '
                                       f'({outcomes[0].reason})', sparse_inl)
        result.attempts = attempts
        result.dense_iterations = iterations
        result.view = outcomes[-1].view
        return result

    def _finish(self, est: _Estimate, cam_w: Camera, source: str, sparse_inliers: int,
                cov: Optional[np.ndarray] = None) -> LocalizationResult:
        """
        Build the result of a sparse (``source='sparse'``) or dense stage estimate.

        :param cov: the estimate's covariance when it is already known (a sparse hypothesis
            carries its own, scaled by ``sparse.covariance_scale``); else computed here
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
        return LocalizationResult(True, '', est.T_cw, cov, source, sparse_inliers,
                                  est.num_inliers, est.num_matches, est.num_pnp,
                                  scene_depth_m=depth, **inliers)

    def _covariance(self, est: _Estimate, cam_w: Camera) -> np.ndarray:
        """Covariance of an estimate's pose from its inliers (:func:`pose_covariance`)."""
        return pose_covariance(est.T_cw, est.inliers_2d, est.inliers_3d, cam_w,
                               min_sigma_px=self.config.pose_min_sigma_px)

    def _pnp(self, p2d: np.ndarray, p3d: np.ndarray, cam: Camera, threshold: float,
             min_inliers: int, min_ratio: float) -> PnPResult:
        """PnP-RANSAC that also fails below ``min_ratio`` inliers per correspondence."""
        pnp = self.config.pnp
        res = estimate_pose(p2d, p3d, cam, threshold_px=threshold, max_iters=pnp.max_iters,
                            min_iters=pnp.min_iters, min_inliers=min_inliers,
                            backend=pnp.backend)
        if res.success and res.num_inliers < min_ratio * len(p2d):
            res.success = False
            res.reason = (f'{res.num_inliers} inliers of {len(p2d)} matches, below the ratio '
                          f'{min_ratio}')
        return res

    # ------------------------------------------------------------------ sparse stage

    def _sparse(self, desc: torch.Tensor, cam_w: Camera, px: float, times: Dict[str, float]
                ) -> Tuple[Iterator['_Hypothesis'], str, int]:
        """
        Sparse stage: ``(pose hypotheses, best first; why there is none; first PnP inliers)``.

        The first hypothesis is computed here; each next one only when it is asked for.
        """
        cfg = self.config.sparse
        with _Timer(times, 'detection'):
            nms = int(round(cfg.nms_radius_px / self.detector.stride))
            uv, _, _ = self.detector.detect(desc, nms_radius=nms, top_k=cfg.top_k)
        with _Timer(times, 'sparse_matching'):
            qdesc = matching.sample_descriptors(desc, uv, self.stride)
            m = matching.sparse_match(qdesc, self.landmark_desc, cfg.min_similarity, cfg.ratio,
                                      candidates=cfg.candidates, mutual=cfg.mutual,
                                      precision=self.config.precision)
        if len(m) < cfg.min_inliers:
            return iter(()), f'{len(m)} sparse matches, fewer than {cfg.min_inliers}', 0
        p2d = uv[m.query_idx].double().cpu().numpy()
        p3d = self.landmark_xyz[m.landmark_idx.cpu().numpy()]
        first, reason, left, n_inl = self._sparse_pnp(p2d, p3d, np.arange(len(p2d)), cam_w, px,
                                                      times)
        if first is None:
            return iter(()), reason, n_inl

        def more():
            nonlocal left
            yield first
            for _ in range(cfg.hypotheses - 1):
                h, _, left, _ = self._sparse_pnp(p2d, p3d, left, cam_w, px, times)
                if h is None:
                    return
                yield h
        return more(), '', n_inl

    def _sparse_pnp(self, p2d: np.ndarray, p3d: np.ndarray, left: np.ndarray, cam_w: Camera,
                    px: float, times: Dict[str, float]
                    ) -> Tuple[Optional['_Hypothesis'], str, np.ndarray, int]:
        """
        PnP-RANSAC on the matches ``left``: ``(hypothesis, why none, left after it, inliers)``.

        The inlier ratio is taken over all matches, so later hypotheses meet the same gates.
        """
        cfg = self.config.sparse
        n = len(p2d)
        if len(left) < cfg.min_inliers:
            return None, f'{len(left)} sparse matches left', left, 0
        with _Timer(times, 'sparse_pnp'):    # the ratio gate below counts every match
            res = self._pnp(p2d[left], p3d[left], cam_w, cfg.threshold_px * px,
                            cfg.min_inliers, 0.0)
        n_inl = int(res.num_inliers)
        if not res.success:
            return None, f'sparse PnP: {res.reason}', left, n_inl
        if n_inl < cfg.min_inlier_ratio * n:
            return (None, f'sparse PnP: {n_inl} inliers of {n} matches, below the ratio '
                    f'{cfg.min_inlier_ratio}', left, n_inl)
        inl = left[res.inliers]
        est = _Estimate(res.T_cw, p2d[inl], p3d[inl], n_inl, n, n)
        cov = self._covariance(est, cam_w) * cfg.covariance_scale
        bound_m, bound_deg = covariance_bounds(cov)
        supported = (n_inl >= cfg.support_min_ratio * n and bound_m <= cfg.support_max_m
                     and bound_deg <= cfg.support_max_deg)
        why = f'{n_inl} inliers of {n} matches, 95 % bounds {bound_m:.3f} m / {bound_deg:.2f} deg'
        return _Hypothesis(est, cov, supported, why), '', left[~res.inliers], n_inl

    # ------------------------------------------------------------------ dense stage

    def _dense(self, desc: torch.Tensor, cam_w: Camera, T_start: np.ndarray, px: float,
               times: Dict[str, float], first_radius: Optional[int] = None,
               iters: Optional[int] = None, retry_all: bool = True,
               first_view: Optional[DenseView] = None,
               max_offset: Optional[Tuple[float, float]] = None,
               stop_shift_px: float = 0.0, warp_px: float = 0.0) -> _DenseOutcome:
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
        :return: the outcome (:class:`_DenseOutcome`; its view is the last real render)
        """
        cfg = self.config.dense
        grid = _DenseGrid.of(cam_w, self.stride, cfg.render_downsample, cfg.fine.full_res)
        query_coarse = desc.permute(1, 2, 0)                      # [h, w, D]
        query_fine = None
        T = T_start
        best, best_ratio = None, 0.0
        centroids = None
        n_iters = cfg.iters if iters is None else iters
        radius = cfg.coarse.first_radius if first_radius is None else first_radius
        it, why, n_run, view, last_render, offset = 0, '', 0, None, None, (0, 0)
        cell = self.stride // cfg.render_downsample                 # render pixels per cell
        if first_view is not None and first_view.camera == grid.cam_render:
            view = first_view
            offset, spread = first_view.image_shift(T, cell)
            if not np.isfinite(spread):
                view, offset = None, (0, 0)
            elif radius > 0:
                radius += int(np.ceil(spread))
        while it < n_iters:
            if view is None or (view.T_cw is not T and view is not first_view):
                with _Timer(times, 'render'):
                    if warp_px > 0 and last_render is not None and \
                            last_render.shift_px(T, cell) < warp_px:
                        view = last_render.warped(T)
                    else:
                        view = last_render = self._render_view(T, grid)
            n_run += 1
            if query_fine is None and grid.window > 1:
                with _Timer(times, 'fine_match'):
                    query_fine = matching.upsample_map(query_coarse, grid.h * grid.window,
                                                       grid.w * grid.window)
            trial = self._match_and_solve(query_coarse, query_fine, view, grid, radius, offset,
                                          centroids, cam_w, px, times)
            why, res, sel, centroids = trial.reason, trial.pnp, trial.selected, trial.centroids
            if not why:
                why = self._rejection(res, T, it, len(sel))
            if not why and max_offset is not None:
                dt, dr = _pose_step(res.T_cw, T_start)
                if dt > max_offset[0] or dr > max_offset[1]:
                    why = (f'pose {dt:.3f} m / {dr:.2f} deg from the start pose, beyond '
                           f'{max_offset[0]:g} m / {max_offset[1]:g} deg')
            if not why and best is None and radius > 0 and \
                    res.num_inliers < cfg.min_inlier_ratio_local * len(sel):
                why = (f'{res.num_inliers} inliers of {len(sel)} after a local search, '
                       f'below dense.min_inlier_ratio_local')
            if why:
                logger.debug('dense iteration %d (radius %d) not kept: %s', it, radius, why)
                if best is None and radius > 0 and retry_all:
                    radius, centroids, offset = 0, None, (0, 0)  # the same view, all-vs-all
                    continue
                break
            step_m, step_deg = _pose_step(res.T_cw, T)
            T = res.T_cw
            ratio = res.num_inliers / len(sel)
            gained = best is None or ratio > best_ratio
            if best is None or not cfg.keep_best or ratio >= best_ratio:
                best, best_ratio = trial.estimate(), ratio
            it += 1
            radius, offset = cfg.coarse.radius, (0, 0)
            if stop_shift_px > 0 and it < n_iters and \
                    view.shift_px(T, cell) < stop_shift_px:
                logger.debug('dense iteration %d: render shift below %g px', it - 1,
                             stop_shift_px)
                why = ''
                break
            if view is first_view:
                view = None                           # render at the new pose next
            if step_m < cfg.stop_step_m and step_deg < cfg.stop_step_deg:
                logger.debug('dense iteration %d: step below the stop thresholds', it - 1)
                why = ''
                break
            if cfg.stop_no_gain and not gained:
                logger.debug('dense iteration %d: no inlier gain', it - 1)
                why = ''
                break
        if best is not None and cfg.final_downsample:
            best, n_run = self._final_iteration(query_coarse, best, cam_w, px, times), n_run + 1
        return _DenseOutcome(best, n_run, why, last_render)

    def _final_iteration(self, query_coarse: torch.Tensor, best: '_Estimate', cam_w: Camera,
                         px: float, times: Dict[str, float]) -> '_Estimate':
        """
        One more iteration from the converged pose at ``dense.final_downsample``.

        Finer renders place the fine matches and their depth reads more precisely; rendering
        only the last iteration that way keeps the cost of the iterations that travel.
        """
        cfg = self.config.dense
        grid = _DenseGrid.of(cam_w, self.stride, cfg.final_downsample, cfg.fine.full_res)
        with _Timer(times, 'render'):
            view = self._render_view(best.T_cw, grid)
        query_fine = None
        if grid.window > 1:
            with _Timer(times, 'fine_match'):
                query_fine = matching.upsample_map(query_coarse, grid.h * grid.window,
                                                   grid.w * grid.window)
        trial = self._match_and_solve(query_coarse, query_fine, view, grid, cfg.coarse.radius,
                                      (0, 0), None, cam_w, px, times)
        why = trial.reason or self._rejection(trial.pnp, best.T_cw, -1, len(trial.selected))
        if why:
            logger.debug('final dense iteration not kept: %s', why)
            return best
        return trial.estimate()

    def _render_view(self, T_cw: np.ndarray, grid: _DenseGrid) -> DenseView:
        """Render features, alpha and the lifting depth at ``T_cw`` at the render resolution."""
        cam = grid.cam_render
        # The field was fitted to renders on the descriptor grid (1 / stride of the working
        # image), dilation included: rendering k times finer needs a k^2 larger dilation to
        # reproduce those renders rather than sharper, untrained ones.
        k = cam.width / grid.w
        dense = self.config.dense
        out = render(self.field, cam.K, T_cw, cam.width, cam.height,
                     backend=self.config.render_backend, eps2d=EPS2D * k * k,
                     median_depth=dense.lift_depth == 'median')
        return DenseView(T_cw, cam, out.features.float(), out.alpha.float(),
                         lifting_depth(out, dense.lift_depth))

    def _match_and_solve(self, query_coarse: torch.Tensor, query_fine: Optional[torch.Tensor],
                         view: DenseView, grid: _DenseGrid, radius: int,
                         offset: Tuple[float, float], centroids: Optional[np.ndarray],
                         cam_w: Camera, px: float, times: Dict[str, float]) -> '_Trial':
        """
        One dense iteration against ``view``: coarse and fine matches, lifting, condensing, PnP.

        :return: the trial; its ``reason`` is set (and ``pnp`` None) when too few matches
            reached the PnP, else the PnP result still has to pass :meth:`_rejection`
        """
        cfg = self.config.dense
        with _Timer(times, 'coarse_match'):
            coarse = self._coarse_matches(query_coarse, view, grid, radius, offset)
        if len(coarse) < 3:
            return _Trial(f'{len(coarse)} coarse matches', centroids=centroids)
        with _Timer(times, 'fine_match'):
            dm = self._fine_matches(query_fine, view, coarse, grid)
            q_uv, r_uv, X = self._lift(dm, view, grid)
        if len(q_uv) < cfg.min_inliers:
            return _Trial(f'{len(q_uv)} lifted matches, fewer than dense.min_inliers',
                          centroids=centroids)
        with _Timer(times, 'clustering'):
            sel, centroids = self._condense(q_uv, r_uv, centroids)
        with _Timer(times, 'dense_pnp'):
            res = self._pnp(q_uv[sel], X[sel], cam_w, cfg.threshold_px * px, cfg.min_inliers,
                            cfg.min_inlier_ratio)
        return _Trial('', res, q_uv, X, sel, centroids)

    def _coarse_matches(self, query_coarse: torch.Tensor, view: DenseView, grid: _DenseGrid,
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

    def _fine_matches(self, query_fine: Optional[torch.Tensor], view: DenseView,
                      coarse: matching.CoarseMatches,
                      grid: _DenseGrid) -> matching.DenseMatches:
        """Fine matches in the windows under the coarse matches (cell centres for 1x1 ones)."""
        cfg = self.config.dense
        if grid.window == 1:
            return matching.DenseMatches(*[_cell_centres(i, grid.w) for i in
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
              grid: _DenseGrid) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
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

    def _rejection(self, res: PnPResult, T_prev: np.ndarray, it: int, n_input: int) -> str:
        """Return why dense iteration ``it`` is not kept ('' for a bounded, successful PnP)."""
        cfg = self.config.dense
        if not res.success:
            logger.debug('dense iteration %d rejected: %s', it, res.reason)
            return f'dense PnP: {res.reason}'
        dt, dr = _pose_step(res.T_cw, T_prev)
        if dt > cfg.max_step_m or dr > cfg.max_step_deg:
            logger.debug('dense iteration %d rejected: step %.3f m / %.2f deg', it, dt, dr)
            return f'dense step {dt:.3f} m / {dr:.2f} deg beyond dense.max_step_m / _deg'
        logger.debug('dense iteration %d: %d / %d inliers, step %.4f m / %.3f deg', it,
                     res.num_inliers, n_input, dt, dr)
        return ''
