# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Frame-to-frame tracking: the last good pose seeds the next frame's dense stage.

Usage (one :class:`Tracker` per camera stream; not thread-safe)::

    tracker = Tracker(Localizer('maps/redkitchen.liteloc'))
    for image, stamp in stream:
        result = tracker.step(image, camera, stamp)
        result.mode             # 'tracking' or 'single_shot'
        result.fallback_reason  # why this frame was relocalized ('' when it was tracked)

Per frame (options: :class:`~liteloc_ros.localization.config.TrackingConf`,
``localizer.config.tracking`` by default):

1. The image is described once (:meth:`Localizer.describe`).
2. With a recent good pose, the predicted pose (the last pose moved by the last inter-frame
   motion, scaled to the time step, or the caller's ``prior_T_cw``) starts the dense stage
   (:meth:`Localizer.refine`); its first iteration searches a window around each query cell
   sized from the predicted image motion, in the previous frame's last render
   (``reuse_render``) or in one at the prediction. The sparse stage does not run. With
   ``stop_shift_px`` the iterations end once a pose would move the matched render's content
   by less than that many render pixels; with ``warp_px`` such a small move is matched against
   the last render warped by its depth instead of a new render.
   A local first iteration that is not kept (the prediction was off, e.g. after dropped
   frames) is matched again all-vs-all against the same render (``retry_all``).
3. The frame is relocalized single-shot (:meth:`Localizer.localize_features`, on the same
   descriptors) when there is no pose to track (first frame, after :meth:`reset` or a loss),
   the last pose is older than ``max_gap_s``, the dense stage rejected the prediction, it kept
   fewer than ``min_inliers`` inliers, or the tracked pose jumped more than ``max_jump_m`` /
   ``max_jump_deg`` from the prediction. ``fallback_reason`` says which, with the numbers.
4. A failed relocalization loses the track: the next frame relocalizes too.

``times`` of a result add up both attempts of a relocalized frame (descriptors once);
``times['total']`` is the wall time of the whole step.
"""

import logging
import math
import time
from typing import List, Optional, Tuple

import cv2
import numpy as np

from .config import pixel_scale, TrackingConf
from .dense_view import DenseView
from .localizer import Localizer
from .results import LocalizationResult, QueryFeatures, validate_pose
from ..camera import Camera
from ..geometry import rotation_angle_deg, so3_exp

logger = logging.getLogger(__name__)

#: Image motion is predicted for scene points at this depth when the last pose has none (m).
DEFAULT_DEPTH_M = 2.0
#: Constant-velocity extrapolation covers at most this many inter-frame intervals.
MAX_EXTRAPOLATION = 3.0


def _pose_distance(T_a: np.ndarray, T_b: np.ndarray) -> Tuple[float, float]:
    """Camera-centre distance (m) and rotation angle (deg) between two world-to-camera poses."""
    c_a = -T_a[:3, :3].T @ T_a[:3, 3]
    c_b = -T_b[:3, :3].T @ T_b[:3, 3]
    return float(np.linalg.norm(c_a - c_b)), rotation_angle_deg(T_a[:3, :3] @ T_b[:3, :3].T)


def extrapolate(T_prev: np.ndarray, T_last: np.ndarray, alpha: float) -> np.ndarray:
    """
    Move ``T_last`` on by ``alpha`` times the motion from ``T_prev`` to ``T_last``.

    The relative motion ``D = T_last T_prev^-1`` (camera-to-camera) is scaled as rotation
    vector and translation separately (``R^alpha``, ``alpha t``): exact for pure rotations
    and pure translations, close for the small inter-frame motions of a video.

    :param T_prev: earlier world-to-camera pose (4x4)
    :param T_last: later world-to-camera pose (4x4)
    :param alpha: multiple of the motion to apply (0: ``T_last``; 1: one more step)
    :return: the extrapolated world-to-camera pose (4x4, rotation orthonormal)
    """
    D = T_last @ np.linalg.inv(T_prev)
    rvec = cv2.Rodrigues(np.ascontiguousarray(D[:3, :3]))[0].reshape(3)
    step = np.eye(4)
    step[:3, :3] = so3_exp(alpha * rvec)
    step[:3, 3] = alpha * D[:3, 3]
    return step @ T_last


def image_motion_px(T_from: np.ndarray, T_to: np.ndarray, camera: Camera,
                    depth_m: float) -> float:
    """
    Largest image motion of scene points at ``depth_m`` when the camera moves between poses.

    Points on a 3 x 3 grid over the image (borders and centre), at camera depth ``depth_m`` in
    the first view, are projected into the second.

    :param T_from: world-to-camera pose of the first view (4x4)
    :param T_to: world-to-camera pose of the second view (4x4)
    :param camera: pinhole camera of both views
    :param depth_m: depth of the points in the first view (metres, > 0)
    :return: the largest displacement in pixels (inf when a point goes behind the camera)
    """
    u = np.array([0.0, 0.5, 1.0]) * camera.width
    v = np.array([0.0, 0.5, 1.0]) * camera.height
    uv = np.stack(np.meshgrid(u, v), -1).reshape(-1, 2)
    X = camera.unproject(uv, np.full(len(uv), depth_m))              # first camera's frame
    D = T_to @ np.linalg.inv(T_from)
    Y = X @ D[:3, :3].T + D[:3, 3]
    if np.any(Y[:, 2] <= 1e-6):
        return math.inf
    uv2, _ = camera.project(Y)
    return float(np.max(np.linalg.norm(uv2 - uv, axis=1)))


class Tracker:
    """
    Tracks one camera through a sequence of frames against a :class:`Localizer`'s map.

    :param localizer: the localizer (map, networks, configuration); shared, not modified
    :param conf: tracking options (None: ``localizer.config.tracking``)
    """

    def __init__(self, localizer: Localizer, conf: Optional[TrackingConf] = None):
        if not isinstance(localizer, Localizer):
            raise ValueError(f'localizer must be a Localizer, got {type(localizer)}')
        conf = localizer.config.tracking if conf is None else conf
        if not isinstance(conf, TrackingConf):
            raise ValueError(f'conf must be a TrackingConf, got {type(conf)}')
        self.localizer = localizer
        self.conf = conf
        self._history: List[Tuple[float, np.ndarray]] = []      # (stamp, T_cw), oldest first
        self._depth_m = 0.0
        self._view: Optional[DenseView] = None
        self._turn = 0.0                # turn (degrees) of the frames the track describes
        self._fallbacks_s = -math.inf    # stamp of the last costly fallbacks

    @property
    def tracking(self) -> bool:
        """Return whether there is a pose to track from (the next step may skip sparse)."""
        return bool(self._history)

    @property
    def last_pose(self) -> Optional[np.ndarray]:
        """Return the last good world-to-camera pose (4x4), None when the track is lost."""
        return self._history[-1][1].copy() if self._history else None

    def reset(self) -> None:
        """Forget the track: the next :meth:`step` relocalizes single-shot (on request)."""
        self._history.clear()
        self._depth_m = 0.0
        self._view = None

    def step(self, image_rgb: np.ndarray, camera: Camera, stamp_s: float,
             prior_T_cw: Optional[np.ndarray] = None,
             up: Optional[np.ndarray] = None) -> LocalizationResult:
        """
        Localize the next frame, by tracking when possible, else single-shot.

        :param image_rgb: RGB image, uint8 [H, W, 3], the size of ``camera``
        :param camera: intrinsics of the image (distortion allowed)
        :param stamp_s: capture time of the frame (seconds; any origin, increasing)
        :param prior_T_cw: optional world-to-camera pose from elsewhere (e.g. odometry): while
            tracking it replaces the motion model's prediction; when relocalizing it is the
            single-shot prior (``config.prior.mode``)
        :param up: optional up direction measured in the camera's axes (an IMU's gravity):
            the frame's roll when there is neither a prior nor a track
            (:meth:`Localizer.gravity_turn`)
        :return: the result, with ``mode`` and ``fallback_reason`` set
        :raises ValueError: on an invalid image, camera, stamp, prior or up

        A frame that fails single-shot is tried turned about its optical axis
        (``roll.hypotheses``, :meth:`Localizer.localize_turned`; not when ``up`` gave its
        roll) before the failure stands;
        while relocalizing fails, that and the retrieval starts run at most once per
        ``tracking.fallback_retry_s``.
        """
        t0 = time.perf_counter()
        if not math.isfinite(stamp_s):
            raise ValueError(f'stamp_s must be finite, got {stamp_s!r}')
        if prior_T_cw is not None:
            prior_T_cw = validate_pose(prior_T_cw, 'prior_T_cw')
        last = prior_T_cw if prior_T_cw is not None else \
            (self._history[-1][1] if self._history else None)
        gravity = self.localizer.gravity_turn(up)
        measured = last is None and gravity is not None
        turn = gravity if measured else self._next_turn(last)
        query = self.localizer.describe(image_rgb, camera, turn)
        fallbacks = not stamp_s - self._fallbacks_s < self.conf.fallback_retry_s
        result = self.step_features(query, stamp_s, prior_T_cw, start_time=t0,
                                    fallbacks=fallbacks)
        if not result.success and fallbacks:
            self._fallbacks_s = stamp_s
        if not result.success and fallbacks and not measured and \
                self.localizer.config.roll.hypotheses:
            turned = self.localizer.localize_turned(image_rgb, camera, prior_T_cw,
                                                    query.turn_deg, t0,
                                                    beat=result.sparse_inliers, upright=query)
            if turned is not None:
                turned.mode, turned.fallback_reason = result.mode, result.fallback_reason
                self._remember(stamp_s, turned, turned.turn_deg)
                return turned
        return result

    def step_features(self, query: QueryFeatures, stamp_s: float,
                      prior_T_cw: Optional[np.ndarray] = None,
                      start_time: Optional[float] = None,
                      fallbacks: bool = True) -> LocalizationResult:
        """
        :meth:`step` on features already described (:meth:`Localizer.describe`).

        :param query: the frame's features
        :param stamp_s: capture time of the frame (seconds, increasing)
        :param prior_T_cw: as for :meth:`step` (validated by the caller)
        :param start_time: ``time.perf_counter()`` at which the frame's work began (default
            now): ``times['total']`` counts from there
        :param fallbacks: a relocalization may try the retrieval starts
        :return: the result, with ``mode`` and ``fallback_reason`` set
        """
        t0 = time.perf_counter() if start_time is None else start_time
        reason, tracked = self._why_not_track(stamp_s, prior_T_cw is not None), None
        if not reason:
            T_pred, radius = self._predict(stamp_s, prior_T_cw, query.camera)
            tracked = self.localizer.refine(
                query, T_pred, first_radius=radius, max_iters=self.conf.dense_iters or None,
                first_view=self._view if self.conf.reuse_render and
                query.turn_deg == self._turn else None,
                max_offset=(self.conf.max_jump_m, self.conf.max_jump_deg),
                stop_shift_px=self.conf.stop_shift_px, warp_px=self.conf.warp_px,
                retry_all=self.conf.retry_all, settle_px=self.conf.settle_px)
            reason = self._rejection(tracked, T_pred)
            if not reason:
                tracked.mode = 'tracking'
                tracked.times['descriptors'] = query.seconds
                tracked.times['total'] = time.perf_counter() - t0
                self._remember(stamp_s, tracked, query.turn_deg)
                return tracked
            logger.debug('tracking lost at %.3f s: %s', stamp_s, reason)
        result = self.localizer.localize_features(query, prior_T_cw, start_time=t0,
                                                  keep_view=self.conf.reuse_render,
                                                  retrieve=fallbacks)
        if tracked is not None:
            for k, v in tracked.times.items():
                if k != 'total':
                    result.times[k] += v
            result.dense_iterations += tracked.dense_iterations
        result.mode = 'single_shot'
        result.fallback_reason = reason
        if result.success:
            self._remember(stamp_s, result, query.turn_deg)
        else:
            self.reset()
        return result

    # ------------------------------------------------------------------ internals

    def _why_not_track(self, stamp_s: float, has_prior: bool) -> str:
        """
        Return why this frame cannot be tracked ('' when it can).

        A prior (odometry) bridges any gap; the motion model alone is trusted for
        ``max_gap_s``.
        """
        if not self._history:
            return 'no pose to track (first frame, reset or lost)'
        gap = stamp_s - self._history[-1][0]
        if not has_prior and gap > self.conf.max_gap_s:
            return f'{gap:.2f} s since the last pose, more than tracking.max_gap_s'
        return ''

    def _predict(self, stamp_s: float, prior: Optional[np.ndarray],
                 cam: Camera) -> Tuple[np.ndarray, int]:
        """Return the predicted pose and the first iteration's search radius (coarse cells)."""
        conf = self.conf
        t_last, T_last = self._history[-1]
        velocity = len(self._history) > 1
        if prior is not None:
            T_pred = prior
        elif conf.motion_model == 'constant_velocity' and velocity:
            t_prev, T_prev = self._history[-2]
            dt = t_last - t_prev
            alpha = (stamp_s - t_last) / dt if dt > 0 else 0.0
            T_pred = extrapolate(T_prev, T_last, min(max(alpha, 0.0), MAX_EXTRAPOLATION))
        else:
            T_pred = T_last
        if not velocity and prior is None:
            return T_pred, conf.initial_radius
        # The prediction's error is taken to scale with the motion it predicts: that of the
        # last interval for a constant-velocity prediction, that to the prior otherwise.
        if prior is None and velocity:
            T_a, T_b = self._history[-2][1], T_last
        else:
            T_a, T_b = T_last, T_pred
        depth = self._depth_m if self._depth_m > 0 else DEFAULT_DEPTH_M
        motion = image_motion_px(T_a, T_b, cam, depth)
        scale = pixel_scale(cam)
        cells = (conf.motion_gain * motion + conf.margin_px * scale) / self.localizer.stride
        radius = conf.max_radius if not math.isfinite(cells) else int(math.ceil(cells))
        return T_pred, min(max(radius, conf.min_radius), conf.max_radius)

    def _rejection(self, res: LocalizationResult, T_pred: np.ndarray) -> str:
        """Return why a tracked result is not accepted ('' when it is)."""
        conf = self.conf
        if not res.success:
            return f'tracking lost: {res.reason}'
        if res.dense_inliers < conf.min_inliers:
            return (f'tracking lost: {res.dense_inliers} dense inliers, fewer than '
                    f'tracking.min_inliers={conf.min_inliers}')
        dt, dr = _pose_distance(res.T_cw, T_pred)
        if dt > conf.max_jump_m or dr > conf.max_jump_deg:
            return (f'tracking lost: pose jumped {dt:.3f} m / {dr:.2f} deg from the '
                    f'prediction, beyond tracking.max_jump_m / max_jump_deg')
        return ''

    def _next_turn(self, last: Optional[np.ndarray]) -> float:
        """
        Return the turn (degrees) to describe the next frame with.

        The upright turn of ``last``, but the track's turn while within ``roll.min_deg`` of it,
        so that a render the track reuses stays comparable, or when the map has no up.
        """
        turn = self.localizer.upright_turn(last)
        if turn is None:                    # no up to tell it by: the track's turn stands
            return self._turn if self._history else 0.0
        gap = abs((turn - self._turn + 180.0) % 360.0 - 180.0)
        return self._turn if self._history and gap < self.localizer.config.roll.min_deg \
            else turn

    def _remember(self, stamp_s: float, res: LocalizationResult, turn_deg: float) -> None:
        """Keep a good pose (the last two: the velocity of the motion model)."""
        if self._history and stamp_s <= self._history[-1][0]:
            self._history.clear()               # time went backwards: start a new track
        self._history.append((float(stamp_s), np.array(res.T_cw, dtype=np.float64)))
        del self._history[:-2]
        self._turn = turn_deg
        if res.scene_depth_m > 0:
            self._depth_m = res.scene_depth_m
        self._view = res.view
        res.view = None                 # the tracker keeps it; results stay light


def warm_up(tracker: Tracker, camera: Optional[Camera] = None) -> float:
    """
    Warm a tracker up on this thread: single shot, then two tracked steps on a synthetic view.

    So the first real frame does nothing for the first time: its kernels compiled, this
    thread's pools started, the tracked path's renders, windows and warps run once.

    :param tracker: the tracker (its track is reset afterwards)
    :param camera: camera of the images to come (default: :data:`.warm_up.WARM_UP_CAMERA`)
    :return: seconds it took
    """
    t0 = time.perf_counter()
    query, T_cw = tracker.localizer.warm_up_view(camera)
    tracker.reset()
    for k in range(3):          # single shot, tracked, tracked with a velocity
        tracker.step_features(query, 0.1 * k, T_cw if k == 0 else None)
    tracker.reset()
    return time.perf_counter() - t0
