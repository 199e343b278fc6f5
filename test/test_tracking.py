# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of the frame-to-frame tracker: motion model, search radius, fall-backs and reasons."""

from liteloc_ros.camera import Camera
from liteloc_ros.geometry import make_pose, pose_error, so3_exp
from liteloc_ros.localization import (DenseView, LocalizationResult, Localizer,
                                      LocalizerConfig, QueryFeatures, Tracker, TrackingConf,
                                      with_overrides)
from liteloc_ros.localization.tracking import extrapolate, image_motion_px
from liteloc_ros.localization.upright import rz
import numpy as np
import pytest
import torch

CAM = Camera.pinhole(640, 480, 525.0, 525.0, 320.0, 240.0)
IMAGE = np.zeros((480, 640, 3), np.uint8)


def _pose(rot=(0.0, 0.0, 0.0), t=(0.0, 0.0, 0.0)):
    return make_pose(so3_exp(rot), t)


def test_extrapolate_is_exact_for_constant_motions():
    step = _pose((0.0, 0.02, 0.01), (0.03, -0.01, 0.02))
    T0 = _pose((0.1, 0.2, 0.3), (1.0, 2.0, 3.0))
    T1 = step @ T0
    assert np.allclose(extrapolate(T0, T1, 0.0), T1)
    # pure rotation and pure translation are extrapolated exactly, any multiple
    for s in (_pose((0.0, 0.05, 0.0)), _pose(t=(0.1, 0.0, -0.05))):
        T2 = s @ T1
        assert np.allclose(extrapolate(T1, T2, 1.0), s @ T2)
        assert np.allclose(extrapolate(T1, T2, 2.0), s @ s @ T2)
    # a general small step is close
    t_cm, r_deg = pose_error(extrapolate(T0, T1, 1.0), step @ step @ T0)
    assert t_cm < 0.1 and r_deg < 1e-6
    R = extrapolate(T0, T1, 0.5)[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3))


def test_image_motion_px():
    T = _pose((0.1, -0.2, 0.05), (0.5, 0.1, 1.0))
    assert image_motion_px(T, T, CAM, 2.0) == pytest.approx(0.0, abs=1e-9)
    # a sideways move of 10 cm at 2 m moves every point by f * 0.1 / 2 pixels
    moved = _pose(t=(-0.1, 0.0, 0.0)) @ T
    assert image_motion_px(T, moved, CAM, 2.0) == pytest.approx(525 * 0.1 / 2, rel=1e-6)
    # a point goes behind the camera
    assert image_motion_px(T, _pose(t=(0.0, 0.0, -5.0)) @ T, CAM, 2.0) == np.inf


def test_tracking_conf_validation():
    for path, value in (('tracking.motion_model', 'kalman'), ('tracking.max_gap_s', 0.0),
                        ('tracking.min_radius', 0), ('tracking.max_jump_m', -1.0),
                        ('tracking.margin_px', -1.0), ('tracking.stop_shift_px', -0.5),
                        ('tracking.warp_px', -1.0), ('tracking.settle_px', -1.0)):
        with pytest.raises(ValueError, match=path):
            with_overrides(LocalizerConfig(), {path: value})
    with pytest.raises(ValueError, match='max_radius'):
        TrackingConf(min_radius=5, max_radius=3)


class FakeLocalizer(Localizer):
    """A Localizer without a map: refine and single-shot return scripted results."""

    def __init__(self, config=None):           # noqa: D107 - no map, no networks
        self._config = config or LocalizerConfig()   # no stages to hand it to
        self.stride = 8
        self.calls = []
        self.truth = _pose()
        self.refine_offset = _pose()
        self.refine_ok = True
        self.single_ok = True
        self.turned_ok = False
        self.turns = []

    def describe(self, image_rgb, camera, turn_deg=0.0):
        self.turns.append(turn_deg)
        return QueryFeatures(camera, torch.zeros(1), 0.01, turn_deg)

    def upright_turn(self, T_cw):
        return None                             # no mapping views: no up

    def _result(self, T, source):
        return LocalizationResult(True, '', T, np.eye(6), source, dense_inliers=500,
                                  scene_depth_m=2.0, view=f'view at {T[0, 3]:.2f}')

    def refine(self, query, T_start, first_radius=None, max_iters=None, first_view=None,
               max_offset=None, stop_shift_px=0.0, warp_px=0.0, retry_all=False,
               settle_px=None):
        self.calls.append(('refine', T_start.copy(), first_radius, first_view))
        assert retry_all == self.config.tracking.retry_all
        assert max_offset == (self.config.tracking.max_jump_m, self.config.tracking.max_jump_deg)
        assert stop_shift_px == self.config.tracking.stop_shift_px
        assert warp_px == self.config.tracking.warp_px
        assert settle_px == self.config.tracking.settle_px
        assert max_iters == self.config.tracking.dense_iters
        if not self.refine_ok:
            return LocalizationResult(False, 'dense stage rejected the start pose', None, None,
                                      'none')
        return self._result(self.refine_offset @ self.truth, 'prior')

    def localize_features(self, query, prior_T_cw=None, start_time=None, keep_view=False,
                          retrieve=True):
        self.calls.append(('single', prior_T_cw, query.turn_deg, retrieve))
        if not self.single_ok:
            return LocalizationResult(False, 'no pose', None, None, 'none')
        return self._result(self.truth, 'dense')

    def localize_turned(self, image_rgb, camera, prior, tried, start_time=None, beat=0,
                        upright=None):
        self.calls.append(('turned', tried))
        if not self.turned_ok:
            return None
        res = self._result(self.truth, 'dense')
        res.turn_deg = 90.0
        return res


def test_tracker_falls_back_with_reasons():
    loc = FakeLocalizer(with_overrides(LocalizerConfig(), {'tracking.reuse_render': True}))
    tr = Tracker(loc)
    res = tr.step(IMAGE, CAM, 0.0)
    assert res.success and res.mode == 'single_shot' and 'no pose to track' in res.fallback_reason
    assert tr.tracking
    # tracked: the last pose seeds the dense stage; no velocity yet -> the initial radius
    loc.truth = _pose(t=(0.02, 0.0, 0.0))
    res = tr.step(IMAGE, CAM, 0.1)
    assert res.success and res.mode == 'tracking' and res.fallback_reason == ''
    kind, T_start, radius, view = loc.calls[-1]
    assert kind == 'refine' and np.allclose(T_start, _pose())
    assert radius == tr.conf.initial_radius
    assert view == 'view at 0.00'                    # the last frame's render, reused
    assert res.view is None                          # kept by the tracker, not the result
    assert res.times['descriptors'] > 0 and res.times['total'] > 0
    # constant velocity: the prediction continues the motion, the radius follows it
    loc.truth = _pose(t=(0.04, 0.0, 0.0))
    tr.step(IMAGE, CAM, 0.2)
    _, T_start, radius, view = loc.calls[-1]
    assert view == 'view at 0.02'
    assert np.allclose(T_start, _pose(t=(0.04, 0.0, 0.0)))
    motion = 525 * 0.02 / 2.0
    assert radius == int(np.ceil((motion + tr.conf.margin_px) / 8))
    # a jump beyond the gates relocalizes, and says so
    loc.refine_offset = _pose(t=(1.0, 0.0, 0.0))
    res = tr.step(IMAGE, CAM, 0.3)
    assert res.success and res.mode == 'single_shot' and 'jumped' in res.fallback_reason
    assert loc.calls[-1][0] == 'single'
    loc.refine_offset = _pose()
    # the dense stage rejecting the prediction
    loc.refine_ok = False
    res = tr.step(IMAGE, CAM, 0.4)
    assert res.mode == 'single_shot' and 'tracking lost' in res.fallback_reason
    assert 'rejected' in res.fallback_reason
    loc.refine_ok = True
    # a gap in time
    res = tr.step(IMAGE, CAM, 5.0)
    assert res.mode == 'single_shot' and 'tracking.max_gap_s' in res.fallback_reason
    # a failed relocalization loses the track
    loc.refine_ok, loc.single_ok = False, False
    res = tr.step(IMAGE, CAM, 5.1)
    assert not res.success and not tr.tracking and tr.last_pose is None
    loc.refine_ok, loc.single_ok = True, True
    n = len(loc.calls)
    res = tr.step(IMAGE, CAM, 5.2)
    assert res.mode == 'single_shot' and 'no pose to track' in res.fallback_reason
    assert [c[0] for c in loc.calls[n:]] == ['single']
    # reset() on request
    tr.step(IMAGE, CAM, 5.3)
    assert loc.calls[-1][0] == 'refine'
    tr.reset()
    res = tr.step(IMAGE, CAM, 5.4)
    assert res.mode == 'single_shot' and loc.calls[-1][0] == 'single'


def test_tracker_tries_the_turns_when_relocalizing_fails_and_tracks_on_turned():
    loc = FakeLocalizer(with_overrides(LocalizerConfig(), {'tracking.reuse_render': True}))
    tr = Tracker(loc)
    loc.single_ok = False
    res = tr.step(IMAGE, CAM, 0.0)
    assert not res.success and [c[0] for c in loc.calls] == ['single', 'turned']
    assert loc.calls[-1][1] == 0.0                   # the upright turn was the one tried
    assert loc.calls[0][3]                            # with the retrieval starts
    # the next failures within tracking.fallback_retry_s try neither again
    res = tr.step(IMAGE, CAM, 0.1)
    assert not res.success and [c[0] for c in loc.calls[-2:]] == ['turned', 'single']
    assert not loc.calls[-1][3]
    # a turned image localizes: its pose is tracked, its turn kept for the next frames
    loc.turned_ok = True
    res = tr.step(IMAGE, CAM, 0.1 + tr.conf.fallback_retry_s)
    assert res.success and res.turn_deg == 90.0 and res.mode == 'single_shot'
    assert 'no pose to track' in res.fallback_reason and tr.tracking
    loc.single_ok = True
    res = tr.step(IMAGE, CAM, 0.2 + tr.conf.fallback_retry_s)
    assert res.mode == 'tracking' and loc.turns[-1] == 90.0
    # without roll hypotheses a failure stands as it is
    loc = FakeLocalizer(with_overrides(LocalizerConfig(), {'roll.hypotheses': []}))
    loc.single_ok = False
    assert not Tracker(loc).step(IMAGE, CAM, 0.0).success
    assert [c[0] for c in loc.calls] == ['single']


def test_tracker_turns_a_first_frame_by_gravity_and_searches_no_roll():
    loc = FakeLocalizer()
    tr = Tracker(loc)
    loc.single_ok = False
    up = rz(-60.0).T @ np.array([0.0, -1.0, 0.0])     # a camera rolled: the up seen turned
    res = tr.step(IMAGE, CAM, 0.0, up=up)
    assert not res.success and [c[0] for c in loc.calls] == ['single']
    assert loc.turns[-1] == pytest.approx(-60.0)
    # a track's pose, not the IMU, tells the roll of the frames that follow it
    loc.single_ok = True
    assert tr.step(IMAGE, CAM, 10.0, up=up).success
    tr.step(IMAGE, CAM, 10.1, up=np.array([0.0, -1.0, 0.0]))
    assert loc.turns[-1] == pytest.approx(-60.0) and loc.calls[-1][0] == 'refine'
    with pytest.raises(ValueError, match='up'):
        tr.step(IMAGE, CAM, 10.2, up=np.zeros(3))


def test_tracker_prior_and_few_inliers():
    loc = FakeLocalizer(with_overrides(LocalizerConfig(), {'tracking.min_inliers': 600,
                                                           'tracking.stop_shift_px': 0.5,
                                                           'tracking.warp_px': 0.25}))
    tr = Tracker(loc)
    tr.step(IMAGE, CAM, 0.0)
    prior = _pose(t=(0.01, 0.0, 0.0))
    res = tr.step(IMAGE, CAM, 0.1, prior_T_cw=prior)
    # the prior replaces the prediction; 500 inliers are below tracking.min_inliers
    assert np.allclose(loc.calls[-2][1], prior)
    assert res.mode == 'single_shot' and 'tracking.min_inliers' in res.fallback_reason
    assert np.allclose(loc.calls[-1][1], prior)       # and is the single-shot prior
    with pytest.raises(ValueError):
        tr.step(IMAGE, CAM, float('nan'))
    with pytest.raises(ValueError):
        Tracker(object())


def test_dense_view_image_shift():
    from liteloc_ros.localization import DenseView
    cam = Camera.pinhole(160, 120, 131.25, 131.25, 80.0, 60.0)
    depth = torch.full((120, 160), 2.0)
    view = DenseView(np.eye(4), cam, torch.zeros(120, 160, 4), torch.ones(120, 160), depth)
    assert view.image_shift(np.eye(4), 2) == ((0, 0), 0.0)
    # the camera moves 12 cm to the right: the content moves left by f * 0.12 / 2 = 7.9 px,
    # so the rendered cell of query cell j is about j + 4 cells (of 2 px)
    (dy, dx), spread = view.image_shift(_pose(t=(-0.12, 0.0, 0.0)), 2)
    assert (dy, dx) == (0, 4) and spread < 0.1
    # nothing rendered: no usable shift
    empty = DenseView(np.eye(4), cam, torch.zeros(120, 160, 4), torch.zeros(120, 160),
                      torch.zeros(120, 160))
    assert empty.image_shift(np.eye(4), 2)[1] == np.inf


def test_dense_view_shift_px():
    from liteloc_ros.localization import DenseView
    cam = Camera.pinhole(160, 120, 131.25, 131.25, 80.0, 60.0)
    view = DenseView(np.eye(4), cam, torch.zeros(120, 160, 4), torch.ones(120, 160),
                     torch.full((120, 160), 2.0))
    assert view.shift_px(np.eye(4), 2) == 0.0
    # 12 cm sideways at 2 m: every rendered point moves f * 0.12 / 2 = 7.875 render pixels
    assert np.isclose(view.shift_px(_pose(t=(-0.12, 0.0, 0.0)), 2), 7.875)
    empty = DenseView(np.eye(4), cam, torch.zeros(120, 160, 4), torch.zeros(120, 160),
                      torch.zeros(120, 160))
    assert empty.shift_px(np.eye(4), 2) == np.inf


def _plane_view(T_cw, cam):
    """Exact render of the textured plane z = 2 m (3 smooth feature channels) from ``T_cw``."""
    vv, uu = np.meshgrid(np.arange(cam.height) + 0.5, np.arange(cam.width) + 0.5,
                         indexing='ij')
    R, t = T_cw[:3, :3], T_cw[:3, 3]
    centre = -R.T @ t
    rays = np.stack([(uu - cam.K[0, 2]) / cam.K[0, 0], (vv - cam.K[1, 2]) / cam.K[1, 1],
                     np.ones_like(uu)], -1) @ R                   # world directions
    Xw = centre + ((2.0 - centre[2]) / rays[..., 2])[..., None] * rays
    feats = np.stack([np.sin(3 * Xw[..., 0]), np.cos(2 * Xw[..., 1]), Xw[..., 0] * Xw[..., 1]],
                     -1)
    depth = (Xw @ R.T + t)[..., 2]
    return DenseView(T_cw, cam, torch.tensor(feats, dtype=torch.float32),
                     torch.ones(cam.height, cam.width), torch.tensor(depth, dtype=torch.float32))


def test_dense_view_warped_matches_a_render_at_the_new_pose():
    cam = Camera.pinhole(160, 120, 131.25, 131.25, 80.0, 60.0)
    T_new = _pose(t=(0.01, -0.005, 0.0))
    T_new[:3, :3] = so3_exp(np.array([0.003, 0.002, 0.001]))
    old, new = _plane_view(np.eye(4), cam), _plane_view(T_new, cam)
    assert 1.0 < old.shift_px(T_new, 2) < 2.0                     # a pixel or so of motion
    warped = old.warped(T_new)
    assert np.allclose(warped.T_cw, T_new) and warped.camera == cam
    inside = warped.alpha > 0.999                                  # not from beyond the border
    assert inside.float().mean() > 0.95
    # bilinear resampling of smooth features: equal to the new render within 1e-3; depth
    # within 3 mm (each pixel takes the old depth of the same pixel to find its source)
    assert (warped.features - new.features)[inside].abs().max() < 1e-3
    assert (warped.depth - new.depth)[inside].abs().max() < 3e-3
    assert not np.allclose(old.features[inside], new.features[inside], atol=1e-2)
    # pixels whose source is outside the old render get no opacity and no depth
    outside = warped.alpha == 0
    assert outside.any() and torch.all(warped.depth[outside] == 0)


def test_a_prior_bridges_a_gap_the_motion_model_does_not():
    """Odometry (a prior) keeps the track over a long gap; the motion model alone does not."""
    loc = FakeLocalizer()
    tr = Tracker(loc)
    tr.step(IMAGE, CAM, 0.0)
    prior = _pose(t=(0.05, 0.0, 0.0))
    res = tr.step(IMAGE, CAM, 0.0 + 3 * tr.conf.max_gap_s, prior_T_cw=prior)
    assert res.mode == 'tracking' and res.fallback_reason == ''
    assert loc.calls[-1][0] == 'refine' and np.allclose(loc.calls[-1][1], prior)
    res = tr.step(IMAGE, CAM, 0.0 + 6 * tr.conf.max_gap_s)
    assert res.mode == 'single_shot' and 'tracking.max_gap_s' in res.fallback_reason


def test_step_features_is_step_on_described_features():
    loc = FakeLocalizer()
    tr = Tracker(loc)
    query = loc.describe(IMAGE, CAM)
    first = tr.step_features(query, 0.0)
    assert first.mode == 'single_shot' and tr.tracking
    second = tr.step_features(query, 0.1, start_time=0.0)
    assert second.mode == 'tracking' and second.times['total'] > 1.0    # counted from 0.0
