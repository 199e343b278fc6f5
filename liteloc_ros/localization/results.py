# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
What a localization returns, and the checks its inputs share.

:class:`LocalizationResult` (with the :class:`DenseAttempt` s it tried), the described query
:class:`QueryFeatures`, the pose with its correspondences :class:`Estimate` that every stage
hands on, and :func:`validate_pose`. Kept apart from the stages so that the ROS layer and the
evaluation read results without importing a stage.
"""

from dataclasses import dataclass, field
from typing import Dict, List, Optional, TYPE_CHECKING

import numpy as np
import torch

from ..camera import Camera
from ..networks.features import LazyKeypoints

if TYPE_CHECKING:  # only for annotations: the dense stage imports this module
    from .dense_view import DenseView

SOURCES = ('sparse', 'dense', 'prior', 'none')
MODES = ('single_shot', 'tracking')
TIME_KEYS = ('descriptors', 'detection', 'sparse_matching', 'sparse_pnp', 'retrieval',
             'view_matching', 'render', 'coarse_match', 'fine_match', 'clustering', 'dense_pnp',
             'keypoint_step', 'total')


@dataclass
class DenseAttempt:
    """
    One start pose the dense stage tried: a sparse hypothesis, the prior or a mapping view.

    Kept on every single-shot result so that a refused query can be diagnosed (how far each
    start was from the truth, and why the dense stage did not keep it).

    :param T_start: world-to-camera start pose (4x4 float64)
    :param source: 'sparse' (a sparse hypothesis), 'prior', 'covisible' (a sparse hypothesis
        on the landmarks the retrieved mapping views see) or 'view' (a retrieved mapping
        view's pose)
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
    :param turn_deg: the turn about the optical axis the image was described with
        (``config.roll``; the pose and the pixels are those of the image given)
    :param keypoint_inliers: inliers of the keypoint step that gave the pose, and its inlier
        pixels and points (``config.keypoints``; 0: the dense stage's pose stands)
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
    turn_deg: float = 0.0
    keypoint_inliers: int = 0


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


@dataclass
class Estimate:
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
class QueryFeatures:
    """
    A query image prepared for matching (:meth:`Localizer.describe`).

    :param camera: working pinhole camera: the input camera undistorted and scaled to the
        map's descriptor input size
    :param desc: L2-normalised dense descriptor map of the working image ``[D, h, w]``
        (turned by ``turn_deg`` when that is not 0)
    :param seconds: time spent preparing and describing the image
    :param turn_deg: the image was turned about the optical axis by this much before it was
        described (:mod:`liteloc_ros.localization.upright`): its poses are those of the
        turned camera until :class:`~liteloc_ros.localization.localizer.Localizer` turns them
        back
    :param keypoints: the working image's XFeat keypoints, for per-view matching, detected on
        first use (None when the map has no view points or per-view matching is off)
    :param image: the working image before its turn, to describe it turned another way
        (None: it cannot be)
    :param texture: grey-level spread of each descriptor cell of the described (turned)
        image ``[h, w]`` (:func:`~liteloc_ros.localization.dense_view.cell_texture`; measured
        only with ``dense.min_texture`` on; None: every cell is matched)
    """

    camera: Camera
    desc: torch.Tensor
    seconds: float
    turn_deg: float = 0.0
    keypoints: Optional[LazyKeypoints] = None
    image: Optional[np.ndarray] = None
    texture: Optional[torch.Tensor] = None
