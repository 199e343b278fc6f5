# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of the Localizer: input validation, clean failures, and end to end on a synthetic map."""

from dataclasses import FrozenInstanceError, replace
import re
from types import SimpleNamespace

import cv2
from liteloc_ros.camera import Camera
from liteloc_ros.datasets import load_dataset, read_image
from liteloc_ros.datasets.synthetic import generate_scene
from liteloc_ros.gaussians.constants import EPS2D
from liteloc_ros.gaussians.gaussian_field import GaussianField
from liteloc_ros.gaussians.render_types import RenderOutput
from liteloc_ros.geometry import make_pose, pose_error, so3_exp
from liteloc_ros.localization import dense as dense_module
from liteloc_ros.localization import (DenseConf, get_conf, LocalizationResult, Localizer,
                                      LocalizerConfig, PriorConf, Tracker, with_overrides)
from liteloc_ros.localization.dense import train_scale, Trial
from liteloc_ros.localization.dense_view import cell_texture, DenseGrid, lifting_depth
from liteloc_ros.localization.keypoint_step import guided_pairs
from liteloc_ros.localization.pnp import PnPResult
from liteloc_ros.localization.results import QueryFeatures, TIME_KEYS, validate_pose
from liteloc_ros.localization.tracking import warm_up as warm_up_tracker
from liteloc_ros.localization.upright import roll_deg, rz, turn_image
from liteloc_ros.mapping import pipeline
from liteloc_ros.networks.detector import SceneDetector
from liteloc_ros.networks.features import DescriptorExtractor
import numpy as np
import pytest
from skimage import data as skimage_data
import torch

CAM = Camera.pinhole(640, 480, 525.0, 525.0, 320.0, 240.0)
#: Accuracy bounds on the synthetic scene mapped with the mapping pipeline's 'fast' preset
#: (``synthetic_map``). A pose refined from a prior and the median over a tracked sequence (not
#: swept) are within 1 cm / 0.5 deg; other tests allow a multiple of it. Over mapping seeds 0-3 x
#: threads {1, 2} (``docs/benchmarks/2026-12-25_test_spread.json``, ``synthetic_map``; maps
#: identical at 1 and 2 threads) a pose from a prior was 0.21-0.67 cm, 0.05-0.10 deg off
#: (seed 0 with AVX2 kernels: 0.60 cm, 0.12 deg).
MAX_T_CM, MAX_R_DEG = 1.0, 0.5
#: Bound on the median camera-centre error over the 3 test views, localized from scratch. Over
#: the same runs it was 0.52-0.73 cm (lift depth 'median', the default) and 0.31-0.49 cm
#: ('expected'), the rotation at most 0.16 deg; one CI run before the thread counts were
#: pinned measured 1.04 cm ('expected': 1.04, 0.47, 1.17 cm); seed 0 with AVX2 kernels
#: (``LITELOC_CPU_ISA=avx2``, another map) 0.63 cm in both modes. 1.5 cm is 44% over the
#: worst seen anywhere and 2x the worst pinned one.
MEDIAN_T_CM = 1.5


@pytest.fixture(scope='module')
def random_map():
    """Build a map of random Gaussians in front of the origin: it matches nothing real."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    pts = rng.uniform([-2, -2, 2], [2, 2, 5], (3000, 3))
    dim = DescriptorExtractor('xfeat').dim
    field = GaussianField.from_points(pts, dim, init_opacity=0.5)
    return SimpleNamespace(field=field, landmark_ids=torch.arange(0, 3000, 3),
                           detector_state=SceneDetector(dim).state_dict(),
                           meta={'backbone': DescriptorExtractor('xfeat').info})


@pytest.fixture(scope='module')
def random_localizer(random_map):
    return Localizer(random_map, with_overrides(LocalizerConfig(), {'dense.iters': 1}))


def test_config_validation():
    LocalizerConfig()
    assert get_conf('default') == LocalizerConfig()
    for path, value in (('prior.mode', 'sometimes'), ('dense.iters', -1),
                        ('dense.condense.k', 0), ('dense.render_downsample', 3),
                        ('sparse.threshold_px', 0.0), ('dense.min_alpha', 1.5),
                        ('dense.condense.backend', 'sklearn'), ('sparse.top_k', 2.5),
                        ('sparse.ratio', 0.0), ('dense.coarse.temperature', -0.1),
                        ('dense.stop_step_m', -0.001), ('dense.coarse.first_radius', -1),
                        ('dense.min_inlier_ratio_local', 1.0), ('dense.lift_depth', 'mean')):
        with pytest.raises(ValueError, match=re.escape(path)):
            with_overrides(LocalizerConfig(), {path: value})
    # sub-configs validate themselves, also when built directly
    with pytest.raises(ValueError, match='dense.iters'):
        LocalizerConfig(dense=DenseConf(iters=-1))
    with pytest.raises(ValueError, match='prior.mode'):
        replace(LocalizerConfig().prior, mode='sometimes')
    with pytest.raises(ValueError, match='must be a PriorConf'):
        LocalizerConfig(prior={'mode': 'never'})
    with pytest.raises(ValueError, match='no field'):
        with_overrides(LocalizerConfig(), {'dense.condense_k': 64})
    with pytest.raises(ValueError, match='unknown localizer preset'):
        get_conf('fastest')
    with pytest.raises(FrozenInstanceError):
        LocalizerConfig().dense.iters = 2


def test_fixed4_preset_runs_every_iteration_all_vs_all():
    d = get_conf('fixed4').dense
    assert d.iters == 4 and d.stop_step_m == 0 and d.stop_step_deg == 0
    assert not d.stop_no_gain and d.coarse.first_radius == 0 and d.final_downsample == 0
    d = LocalizerConfig().dense
    assert d.iters == 4 and d.stop_step_m > 0 and d.stop_step_deg > 0
    assert not d.stop_no_gain and d.coarse.first_radius == 0


def test_config_overrides_rebuild_only_their_path():
    base = LocalizerConfig(prior=PriorConf(mode='never'))
    cfg = with_overrides(base, {'dense.iters': 1, 'dense.condense.enabled': False})
    assert cfg.dense.iters == 1 and cfg.dense.condense.enabled is False
    assert cfg.dense.condense.k == base.dense.condense.k and cfg.prior.mode == 'never'
    assert cfg.sparse is base.sparse and base.dense.iters == 4


def test_invalid_inputs_raise_clear_errors(random_localizer):
    img = np.zeros((480, 640, 3), np.uint8)
    with pytest.raises(ValueError, match='uint8'):
        random_localizer.localize(img.astype(np.float32), CAM)
    with pytest.raises(ValueError, match='RGB'):
        random_localizer.localize(img[:, :, 0], CAM)
    with pytest.raises(ValueError, match='camera is'):
        random_localizer.localize(img[:240], CAM)
    with pytest.raises(ValueError, match='Camera'):
        random_localizer.localize(img, CAM.K)
    with pytest.raises(ValueError, match='NaN'):
        random_localizer.localize(img, CAM, prior_T_cw=np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match='rigid'):
        random_localizer.localize(img, CAM, prior_T_cw=np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match='4x4'):
        random_localizer.localize(img, CAM, prior_T_cw=np.eye(3))


def test_validate_pose():
    T = make_pose(so3_exp([0.1, 0.2, 0.3]), [1, 2, 3])
    assert np.array_equal(validate_pose(T), T)
    T[3, 0] = 1.0
    with pytest.raises(ValueError):
        validate_pose(T)


def test_noise_image_fails_cleanly(random_localizer):
    rng = np.random.default_rng(1)
    noise = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    res = random_localizer.localize(noise, CAM)
    assert isinstance(res, LocalizationResult)
    assert not res.success and res.T_cw is None and res.covariance is None
    assert res.source == 'none' and res.reason
    assert set(res.times) == set(TIME_KEYS) and res.times['total'] > 0


@pytest.mark.parametrize('first_radius', [0, 2, 4, 8])
def test_prior_always_without_agreement_fails(random_map, first_radius):
    # a local search around any pose finds a consistent-looking quarter of inliers even on
    # this random map; dense.min_inlier_ratio_local and the all-vs-all retry refuse it
    loc = Localizer(random_map, with_overrides(LocalizerConfig(), {
        'prior.mode': 'always', 'dense.iters': 2, 'dense.coarse.first_radius': first_radius}))
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    res = loc.localize(img, CAM, prior_T_cw=np.eye(4))
    assert not res.success and res.T_cw is None
    assert res.times['sparse_matching'] == 0.0 and res.times['render'] > 0
    assert res.dense_iterations == (2 if first_radius else 1)   # local, then all-vs-all
    # refine (tracking's step) does not retry all-vs-all: its caller relocalizes
    q = loc.describe(img, CAM)
    res = loc.refine(q, np.eye(4), first_radius=first_radius or None)
    assert not res.success and 'rejected' in res.reason
    assert res.dense_iterations == 1
    # unless asked to: the same render once more, all-vs-all (no second render)
    if first_radius:
        renders, render_view = [], loc.dense.render_view
        loc.dense.render_view = lambda T, grid: renders.append(T) or render_view(T, grid)
        res = loc.refine(q, np.eye(4), first_radius=first_radius, retry_all=True)
        assert not res.success and res.dense_iterations == 2 and len(renders) == 1
    with pytest.raises(ValueError):
        loc.refine(q, np.eye(4), first_radius=-1)


def _scripted_refine(random_map, monkeypatch, steps=(0.05, 1e-4, 1e-4, 1e-4), **overrides):
    """
    Make a 4-iteration localizer whose match-and-solve steps are scripted.

    By default the first step moves the camera 5 cm (the render's content about 2 px), the
    later ones 0.1 mm (hundredths of a pixel).

    :param steps: the camera's step (metres, along x) of each iteration, or a function of
        the rendered pose that gives it
    :param overrides: more localizer options
    :return: the localizer, a query, the list of rendered poses and the list of matched views
    """
    loc = Localizer(random_map, with_overrides(LocalizerConfig(), {
        'dense.iters': 4, 'dense.stop_step_m': 0.0, 'dense.stop_step_deg': 0.0, **overrides}))
    rng = np.random.default_rng(3)
    X = rng.uniform([-1, -1, 2], [1, 1, 4], (200, 3))
    renders, matched = [], []
    steps = steps if callable(steps) else iter(steps)
    render_view = loc.dense.render_view

    def counting_render(T_cw, grid):
        renders.append(T_cw)
        return render_view(T_cw, grid)

    def scripted(query_coarse, query_fine, view, grid, radius, offset, centroids, cam_w, px,
                 times, textured=None):
        matched.append(view)
        step = steps(view.T_cw) if callable(steps) else next(steps)
        T = view.T_cw @ make_pose(np.eye(3), [-step, 0.0, 0.0])
        q_uv, _ = cam_w.project(X @ T[:3, :3].T + T[:3, 3])
        res = PnPResult(True, T, np.ones(len(X), bool), len(X))
        return Trial('', res, q_uv, X, np.arange(len(X)), None)

    monkeypatch.setattr(loc.dense, 'render_view', counting_render)
    monkeypatch.setattr(loc.dense, 'match_and_solve', scripted)
    return loc, QueryFeatures(CAM, torch.zeros(64, 60, 80), 0.0), renders, matched


@pytest.mark.parametrize('stop_shift_px', [0.0, 0.5])
def test_refine_stop_shift_px_skips_renders_that_would_not_move(
        random_map, monkeypatch, stop_shift_px):
    # Only the shift criterion may stop the scripted iterations early.
    loc, q, renders, _ = _scripted_refine(random_map, monkeypatch)
    res = loc.refine(q, np.eye(4), stop_shift_px=stop_shift_px)
    assert res.success
    # off: every iteration renders; 0.5 px: the 0.1 mm step ends it before a third render
    expected = 4 if stop_shift_px == 0 else 2
    assert res.dense_iterations == len(renders) == expected
    assert np.isclose(res.T_cw[0, 3], -(0.05 + 1e-4 * (expected - 1)))
    with pytest.raises(ValueError, match='stop_shift_px'):
        loc.refine(q, np.eye(4), stop_shift_px=-1.0)


@pytest.mark.parametrize('warp_px', [0.0, 0.5, 10.0])
def test_refine_warp_px_warps_the_last_render_for_small_moves(random_map, monkeypatch, warp_px):
    # The scripted iterations always run 4 times: those whose pose moves the last render's
    # content by less than warp_px match it warped, not a new render.
    loc, q, renders, matched = _scripted_refine(random_map, monkeypatch)
    res = loc.refine(q, np.eye(4), warp_px=warp_px)
    assert res.success and res.dense_iterations == 4
    # off: 4 renders; 0.5 px: the 5 cm step (about 2 px) renders, the 0.1 mm ones warp;
    # 10 px: only the start pose is rendered
    assert len(renders) == {0.0: 4, 0.5: 2, 10.0: 1}[warp_px]
    # every iteration matched a view at the pose it starts from, rendered or warped
    assert np.allclose([v.T_cw[0, 3] for v in matched], [0.0, -0.05, -0.0501, -0.0502])
    assert res.view is not None and any(res.view.T_cw is T for T in renders)  # a real render
    with pytest.raises(ValueError, match='warp_px'):
        loc.refine(q, np.eye(4), warp_px=-1.0)


def test_dense_stage_refuses_iterations_that_never_settle(random_map, monkeypatch):
    # Four steps of 30 cm (tens of pixels each) never settle: refused with the reason. A
    # walk that ends in sub-pixel steps settles; a single iteration is not judged; 0 is off.
    walk = (0.3, 0.3, 0.3, 0.3)
    loc, q, _, _ = _scripted_refine(random_map, monkeypatch, walk, **{'dense.settle_px': 8.0})
    res = loc.refine(q, np.eye(4))
    assert not res.success and 'did not settle' in res.reason and 'settle_px' in res.reason
    loc, q, _, _ = _scripted_refine(random_map, monkeypatch, (0.3, 1e-4, 1e-4, 1e-4),
                                    **{'dense.settle_px': 8.0})
    assert loc.refine(q, np.eye(4)).success
    loc, q, _, _ = _scripted_refine(random_map, monkeypatch, walk,
                                    **{'dense.settle_px': 8.0, 'dense.iters': 1})
    res = loc.refine(q, np.eye(4))
    assert res.success and res.dense_iterations == 1
    loc, q, _, _ = _scripted_refine(random_map, monkeypatch, walk, **{'dense.settle_px': 0.0})
    assert loc.refine(q, np.eye(4)).success
    with pytest.raises(ValueError, match='settle_px'):
        with_overrides(LocalizerConfig(), {'dense.settle_px': -1.0})


def test_dense_stage_damps_an_iteration_that_overshoots_back(random_map, monkeypatch):
    # A biased field: from a render at x the PnP answers -x, overshooting the truth (x = 0)
    # back and forth by 60 cm. Undamped it never settles; damped, the second iteration goes
    # half way, to the truth, whose render the PnP reproduces.
    def overshoot(T_view):
        return 2.0 * T_view[0, 3]
    start = make_pose(np.eye(3), [0.3, 0.0, 0.0])
    loc, q, renders, _ = _scripted_refine(random_map, monkeypatch, overshoot,
                                          **{'dense.settle_px': 8.0, 'dense.damping': 0.5})
    res = loc.refine(q, start)
    assert res.success, res.reason
    assert abs(res.T_cw[0, 3]) < 1e-9
    assert np.allclose([T[0, 3] for T in renders[:3]], [0.3, -0.3, 0.0])
    loc, q, _, _ = _scripted_refine(random_map, monkeypatch, overshoot,
                                    **{'dense.settle_px': 8.0, 'dense.damping': 1.0})
    res = loc.refine(q, start)
    assert not res.success and 'did not settle' in res.reason
    # a walk away (steps that do not shrink, one way) is damped too, and still refused
    loc, q, _, _ = _scripted_refine(random_map, monkeypatch, (0.3, 0.3, 0.3, 0.3),
                                    **{'dense.settle_px': 8.0, 'dense.damping': 0.5})
    assert not loc.refine(q, np.eye(4)).success
    with pytest.raises(ValueError, match='damping'):
        with_overrides(LocalizerConfig(), {'dense.damping': 0.0})


def test_refine_settle_px_overrides_the_gate_for_one_call(random_map, monkeypatch):
    # A tracker passes its own threshold: 0 accepts the walk the default gate refuses, a
    # threshold above its steps accepts it too, and a negative one is rejected.
    walk = (0.3, 0.3, 0.3, 0.3)
    loc, q, _, _ = _scripted_refine(random_map, monkeypatch, walk, **{'dense.settle_px': 8.0})
    assert not loc.refine(q, np.eye(4)).success
    loc, q, _, _ = _scripted_refine(random_map, monkeypatch, walk, **{'dense.settle_px': 8.0})
    res = loc.refine(q, np.eye(4), settle_px=0.0)
    assert res.success and np.isclose(res.T_cw[0, 3], -1.2)
    loc, q, _, _ = _scripted_refine(random_map, monkeypatch, walk, **{'dense.settle_px': 8.0})
    assert loc.refine(q, np.eye(4), settle_px=1e6).success
    with pytest.raises(ValueError, match='settle_px'):
        loc.refine(q, np.eye(4), settle_px=-1.0)


@pytest.fixture(scope='module')
def synthetic_map(tmp_path_factory):
    """Build a synthetic scene and its map with the mapping pipeline's fast preset, once."""
    root = tmp_path_factory.mktemp('liteloc_scene')
    scene = generate_scene(root / 'scene', seed=0, n_train=30, n_test=3)
    path = pipeline.main(pipeline.get_conf('fast'), scene, root / 'scene.liteloc')
    return path, scene


@pytest.mark.slow
def test_end_to_end_synthetic(synthetic_map):
    """
    The default localizer finds the synthetic scene's test views, each within 2 cm / 1 deg.

    Bounds: the median of the 3 views within :data:`MEDIAN_T_CM` / :data:`MAX_R_DEG`, no view
    over 2 cm / 1 deg (over mapping seeds 0-3 x threads {1, 2} the worst view was 1.06 cm /
    0.18 deg, with AVX2 kernels 1.32 cm / 0.20 deg, the CI run before pinning 1.17 cm), and
    a pose from a prior within :data:`MAX_T_CM` / :data:`MAX_R_DEG` (worst seen 0.67 cm /
    0.12 deg, AVX2 kernels included). Break check: the dense matches' query pixels shifted
    8 px (a descriptor cell) measured a median of 0.87 cm / 0.72 deg and fail the rotation
    bound.
    """
    path, scene = synthetic_map
    loc = Localizer(path, LocalizerConfig())
    frames = load_dataset(scene).split('test')
    errors = []
    for fr in frames:
        res = loc.localize(read_image(fr.image_path), fr.camera)
        assert res.success, res.reason
        errors.append(pose_error(res.T_cw, fr.T_cw))
        assert res.source == 'dense' and res.dense_inliers >= 50
        assert 0 < res.condensed_matches <= min(1024, res.dense_matches)
        assert res.covariance.shape == (6, 6)
        assert np.all(np.linalg.eigvalsh(res.covariance) >= 0)
        assert all(res.times[k] > 0 for k in ('descriptors', 'render', 'dense_pnp', 'total'))
        assert res.mode == 'single_shot' and res.fallback_reason == ''
        assert 1 <= res.dense_iterations <= 4 and res.scene_depth_m > 0
        # the returned pose's inliers, for a debug view: pixels that their points reproject to
        n = res.keypoint_inliers or res.dense_inliers      # the keypoint step's, if kept
        assert res.inliers_uv.shape == (n, 2)
        assert res.inliers_xyz.shape == (n, 3)
        X = res.inliers_xyz @ res.T_cw[:3, :3].T + res.T_cw[:3, 3]
        uv, _ = res.working_camera.project(X)
        assert np.median(np.linalg.norm(uv - res.inliers_uv, axis=1)) < 3.0
    t_cm, r_deg = np.median(errors, axis=0)
    print('synthetic errors (cm, deg):', np.round(errors, 3).tolist())
    assert t_cm <= MEDIAN_T_CM and r_deg <= MAX_R_DEG, errors
    # no view is far off either
    assert all(t < 2.0 and r < 2 * MAX_R_DEG for t, r in errors), errors
    # a prior close to the truth (dense stage only) gives the same accuracy
    fr = frames[0]
    prior = make_pose(so3_exp([0.02, -0.01, 0.0]) @ fr.T_cw[:3, :3], fr.T_cw[:3, 3] + 0.05)
    res = Localizer(path, LocalizerConfig(prior=PriorConf(mode='always'))).localize(
        read_image(fr.image_path), fr.camera, prior_T_cw=prior)
    assert res.success and res.source == 'prior' and res.times['sparse_matching'] == 0.0
    t_cm, r_deg = pose_error(res.T_cw, fr.T_cw)
    print('synthetic error from a prior (cm, deg):', round(t_cm, 3), round(r_deg, 3))
    assert t_cm <= MAX_T_CM and r_deg <= MAX_R_DEG


def test_lifting_depth_modes():
    expected = torch.tensor([[2.0, 3.0, 0.0, 1.2]])
    median = torch.tensor([[2.05, 4.0, 0.0, 0.0]])
    out = RenderOutput(torch.zeros(1, 4, 2), expected, torch.ones(1, 4), None, median)
    assert torch.equal(lifting_depth(out, 'expected'), expected)
    assert torch.equal(lifting_depth(out, 'median'), median)


@pytest.mark.slow
@pytest.mark.parametrize('mode', ['expected', 'median'])
def test_lift_depth_modes_localize_the_synthetic_scene(synthetic_map, mode):
    """
    Either lifting depth localizes the synthetic scene's test views to about a centimetre.

    Bound :data:`MEDIAN_T_CM` / :data:`MAX_R_DEG` on the median of the 3 views; its constant
    gives the spread it was set from (per mode, over mapping seeds 0-3 x threads {1, 2}).
    Break checks: a lift that finds no depth (zeros) lifts no match and fails; query pixels
    shifted 8 px fail the rotation bound (0.72 deg 'median', 0.66 'expected'). A depth bias
    (3%, 10%) or a depth one cell over does not (medians 0.29-0.84 cm): a depth error along
    the render's viewing rays is a fixed point of the dense iterations.
    """
    path, scene = synthetic_map
    loc = Localizer(path, with_overrides(LocalizerConfig(), {'dense.lift_depth': mode}))
    errors = []
    for fr in load_dataset(scene).split('test'):
        res = loc.localize(read_image(fr.image_path), fr.camera)
        assert res.success and res.source == 'dense', res.reason
        errors.append(pose_error(res.T_cw, fr.T_cw))
    t_cm, r_deg = np.median(errors, axis=0)
    assert t_cm <= MEDIAN_T_CM and r_deg <= MAX_R_DEG, errors


@pytest.mark.slow
def test_other_scene_fails_on_synthetic_map(synthetic_map):
    path, _ = synthetic_map
    loc = Localizer(path, LocalizerConfig())
    # photographs that are not among the synthetic scene's textures, and noise
    photos = [cv2.resize(np.repeat(p[..., None], 3, axis=2), (640, 480))
              for p in (skimage_data.moon(), skimage_data.clock())]
    noise = np.random.default_rng(3).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    for img in photos + [noise]:
        res = loc.localize(img, CAM)
        assert not res.success and res.T_cw is None and res.reason


@pytest.mark.slow
def test_describe_then_localize_features_equals_localize(synthetic_map):
    path, scene = synthetic_map
    loc = Localizer(path, LocalizerConfig())
    fr = load_dataset(scene).split('test')[1]
    image = read_image(fr.image_path)
    a = loc.localize(image, fr.camera)
    b = loc.localize_features(loc.describe(image, fr.camera))
    assert a.success and b.success and np.allclose(a.T_cw, b.T_cw)
    assert b.times['descriptors'] > 0 and b.times['total'] >= b.times['descriptors']
    # fixed 4 iterations run all 4; the adaptive default stops when a step is negligible
    c = Localizer(path, get_conf('fixed4')).localize(image, fr.camera)
    assert c.success and c.dense_iterations == 4 and a.dense_iterations <= 4


@pytest.mark.slow
def test_tracking_the_mapping_sequence(synthetic_map):
    path, scene = synthetic_map
    loc = Localizer(path, LocalizerConfig())
    frames = load_dataset(scene).split('train')[:8]
    tracker = Tracker(loc)
    modes, errors = [], []
    for i, fr in enumerate(frames):
        res = tracker.step(read_image(fr.image_path), fr.camera, 0.2 * i)
        assert res.success, res.reason
        modes.append(res.mode)
        errors.append(pose_error(res.T_cw, fr.T_cw))
        if res.mode == 'tracking':
            assert res.times['sparse_matching'] == 0.0 and res.source == 'prior'
    print('tracking modes', modes, 'errors (cm, deg)', np.round(errors, 3).tolist())
    assert modes[0] == 'single_shot' and modes[1:].count('tracking') >= 5
    t_cm, r_deg = np.median(errors, axis=0)
    assert t_cm <= MAX_T_CM and r_deg <= MAX_R_DEG, errors


def test_warm_up_runs_every_stage_and_changes_no_result(random_localizer):
    cam = Camera.pinhole(64, 48, 50.0, 50.0, 32.0, 24.0)
    image = np.random.default_rng(3).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    before = random_localizer.localize(image, cam)
    assert random_localizer.warm_up(cam) > 0
    after = random_localizer.localize(image, cam)
    assert (before.success, before.reason, before.source) == \
        (after.success, after.reason, after.source)


@pytest.mark.slow
def test_synthetic_query_shows_the_map_so_a_warm_up_runs_the_success_paths(synthetic_map):
    """The field's own view localizes: condensing, the covariance, tracking all run on it."""
    path, _ = synthetic_map
    loc = Localizer(path, LocalizerConfig())
    like = loc.describe(np.zeros((480, 640, 3), np.uint8), CAM)
    query, T_cw = loc.synthetic_query(like)
    assert query.desc.shape == like.desc.shape and query.camera == like.camera
    res = loc.localize_features(query)
    assert res.success, res.reason
    assert res.dense_matches > 0 and res.covariance.shape == (6, 6)
    assert pose_error(res.T_cw, T_cw)[0] < 5.0
    tracker = Tracker(loc)
    assert warm_up_tracker(tracker) > 0 and not tracker.tracking     # reset afterwards
    tracker.step_features(query, 0.0)
    assert tracker.step_features(query, 0.1).mode == 'tracking'


@pytest.mark.slow
def test_unconfirmed_sparse_pose_stands_only_when_supported(synthetic_map):
    path, scene = synthetic_map
    fr = load_dataset(scene).split('test')[0]
    image = read_image(fr.image_path)

    def run(**kw):
        over = {'retrieval.enabled': False, 'roll.hypotheses': ()}
        over.update({k.replace('__', '.'): v for k, v in kw.items()})
        loc = Localizer(path, with_overrides(LocalizerConfig(), over))
        return loc.localize(image, fr.camera)
    # no dense stage: the sparse pose stands when its covariance pins it down
    res = run(dense__iters=0)
    assert res.success and res.source == 'sparse', res.reason
    assert pose_error(res.T_cw, fr.T_cw)[0] < 5 * MAX_T_CM
    # the same pose under bounds it cannot meet is not supported
    res = run(dense__iters=0, sparse__support_max_m=1e-6)
    assert not res.success and 'not supported' in res.reason
    # a dense stage that keeps no iteration: required, nothing stands ...
    res = run(dense__max_step_m=1e-9, dense__require=True)
    assert not res.success and 'did not confirm' in res.reason
    # ... not required: the first sparse pose stands if supported
    res = run(dense__max_step_m=1e-9, dense__require=False)
    assert res.success and res.source == 'sparse'
    assert res.attempts[0].supported and not res.attempts[0].kept
    res = run(dense__max_step_m=1e-9, dense__require=False, sparse__support_max_deg=1e-6)
    assert not res.success and 'did not confirm' in res.reason
    assert not res.attempts[0].supported


@pytest.mark.slow
def test_retrieved_view_start_localizes_when_every_sparse_start_fails(synthetic_map):
    path, scene = synthetic_map
    fr = load_dataset(scene).split('test')[0]
    image = read_image(fr.image_path)
    # a dense step gate no sparse start passes; a view start has its own first-step gate (the
    # gate stops every later iteration, so none can confirm the first: dense.settle_px off)
    cfg = with_overrides(LocalizerConfig(), {'dense.max_step_m': 1e-9, 'dense.require': True,
                                             'dense.settle_px': 0.0, 'roll.hypotheses': (),
                                             'retrieval.enabled': True})
    loc = Localizer(path, cfg)
    assert loc.views.can_retrieve
    res = loc.localize(image, fr.camera)
    assert res.success, res.reason
    kinds = [a.source for a in res.attempts]
    assert kinds[-1] == 'view' and res.attempts[-1].kept
    assert not any(a.kept for a in res.attempts[:-1]) and 'sparse' in kinds
    assert res.times['retrieval'] > 0
    assert pose_error(res.T_cw, fr.T_cw)[0] < 5 * MAX_T_CM
    # without retrieval (the default) the same query fails, and says which starts it tried
    loc.config = with_overrides(cfg, {'retrieval.enabled': LocalizerConfig().retrieval.enabled})
    res = loc.localize(image, fr.camera)
    assert not res.success and 'did not confirm' in res.reason


def test_per_view_matching_start_localizes_when_the_sparse_stage_finds_none(synthetic_map):
    path, scene = synthetic_map
    fr = load_dataset(scene).split('test')[0]
    image = read_image(fr.image_path)
    # no sparse hypothesis has this many inliers; the per-view start has its own gates
    cfg = with_overrides(LocalizerConfig(), {'sparse.min_inliers': 100000,
                                             'roll.hypotheses': ()})
    loc = Localizer(path, cfg)
    assert loc.view_matcher.available
    res = loc.localize(image, fr.camera)
    assert res.success, res.reason
    assert [a.source for a in res.attempts] == ['matched'] and res.attempts[0].kept
    assert res.times['view_matching'] > 0 and res.source == 'dense'
    assert pose_error(res.T_cw, fr.T_cw)[0] < MAX_T_CM
    # without the map's view points the same query has no start at all
    res = Localizer(path, with_overrides(cfg, {'views.enabled': False})).localize(image,
                                                                                  fr.camera)
    assert not res.success and res.attempts == [] and res.times['view_matching'] == 0


def test_matched_start_is_refined_upright_by_its_own_roll(synthetic_map):
    path, scene = synthetic_map
    fr = load_dataset(scene).split('test')[0]
    # the image of a camera rolled 30 deg (between roll.min_deg and the 45 deg hypotheses),
    # no sparse start and no hypotheses: only the per-view start, whose matcher holds
    roll = 30.0
    rolled = turn_image(read_image(fr.image_path), fr.camera, roll)
    T_true = make_pose(rz(roll), np.zeros(3)) @ fr.T_cw
    cfg = with_overrides(LocalizerConfig(), {'sparse.min_inliers': 100000,
                                             'roll.hypotheses': ()})
    loc = Localizer(path, cfg)
    seen, real = [], loc.dense.run

    def spy(desc, cam, T_start, *a, **kw):
        seen.append((desc, T_start))
        return real(desc, cam, T_start, *a, **kw)
    loc.dense.run = spy
    query = loc.describe(rolled, fr.camera)
    res = loc.localize_features(query)
    assert res.success, res.reason
    assert [a.source for a in res.attempts] == ['matched'] and res.attempts[0].kept
    start = res.attempts[0].T_start
    turn = round(roll_deg(start, loc.views.up))
    assert abs(turn + roll) < 10.0, turn
    # the dense stage ran on the query described turned upright, from the start turned so
    desc, T_dense = seen[0]
    assert not torch.equal(desc, query.desc)
    assert np.allclose(T_dense, make_pose(rz(turn), np.zeros(3)) @ start)
    # and the pose and inliers it kept are turned back: the rolled camera's, its pixels
    dt, dr = pose_error(res.T_cw, T_true)
    assert dt < 5 * MAX_T_CM and dr < 5 * MAX_R_DEG, (dt, dr)
    assert _median_residual_px(res) < 3.0
    # with the option off, the dense stage sees the rolled query's own descriptors
    seen.clear()
    loc.config = with_overrides(cfg, {'roll.from_matched': False})
    loc.localize_features(query)
    assert seen and all(d is query.desc for d, _ in seen)


def test_cell_texture_is_the_grey_spread_of_each_cell():
    image = np.full((16, 24, 3), 30, np.uint8)
    image[:8, 8:16] = [[0], [100]] * 4              # rows alternate 0 and 100: spread 50
    tex = cell_texture(image, (2, 3))
    assert tex.shape == (2, 3)
    assert tex[0, 1] == pytest.approx(50.0) and float(tex.sum()) == pytest.approx(50.0)


def test_flat_query_cells_are_not_matched(synthetic_map):
    path, scene = synthetic_map
    fr = load_dataset(scene).split('test')[0]
    image = read_image(fr.image_path).copy()
    h, w = image.shape[:2]
    box = (w // 4, h // 4, w // 2, 3 * h // 4)                  # x0, y0, x1, y1
    image[box[1]:box[3], box[0]:box[2]] = 30                     # a flat occluder
    cfg = with_overrides(LocalizerConfig(), {'roll.hypotheses': (), 'dense.min_texture': 0.5})
    loc = Localizer(path, cfg)

    def inside(res):
        s = res.working_camera.width / fr.camera.width
        x0, y0, x1, y1 = (v * s for v in box)
        uv, cell = res.inliers_uv, loc.stride                 # one cell in from its edges
        return int(np.sum((uv[:, 0] > x0 + cell) & (uv[:, 0] < x1 - cell) &
                          (uv[:, 1] > y0 + cell) & (uv[:, 1] < y1 - cell)))
    res = loc.localize(image, fr.camera)
    assert res.success and res.source == 'dense', res.reason
    assert inside(res) == 0
    assert pose_error(res.T_cw, fr.T_cw)[0] < 2 * MAX_T_CM
    # without the texture gate the occluder's cells are matched, and some pass as inliers
    loc.config = with_overrides(cfg, {'dense.min_texture': 0.0})
    res = loc.localize(image, fr.camera)
    assert res.success and inside(res) > 0, res.reason


def test_guided_pairs_match_within_the_radius_by_mutual_best_descriptor():
    cam = CAM
    rng = np.random.default_rng(0)
    uv = rng.uniform([50, 50], [590, 430], (40, 2))
    X = cam.unproject(uv, np.full(len(uv), 2.0))                 # camera = world frame
    desc = torch.nn.functional.normalize(torch.randn(40, 16, generator=torch.Generator()
                                                     .manual_seed(0)), dim=1)
    # keypoints 2 px off their points, the same descriptors; the last point's keypoint is
    # 20 px off, and the first two points' keypoints have each other's descriptors
    q_uv = torch.from_numpy(uv + 2.0).float()
    q_uv[-1] += 18.0
    q_desc = desc.clone()
    q_desc[[0, 1]] = desc[[1, 0]]
    pairs = guided_pairs(X, desc, np.eye(4), cam, q_uv, q_desc, 6.0, 0.5)
    got = {tuple(p) for p in pairs.tolist()}
    assert got == {(i, i) for i in range(2, 39)}
    assert len(guided_pairs(X, desc, np.eye(4), cam, q_uv, q_desc, 30.0, 0.5)) == 40 - 2


def test_keypoint_step_refines_the_dense_pose_on_the_keyframes_keypoints(synthetic_map):
    path, scene = synthetic_map
    fr = load_dataset(scene).split('test')[0]
    image = read_image(fr.image_path)
    # the synthetic test views are several keyframe spacings from the keyframes
    cfg = with_overrides(LocalizerConfig(), {'roll.hypotheses': (),
                                             'keypoints.max_spacings': 1e3})
    loc = Localizer(path, cfg)
    assert loc.keypoint_step.available
    res = loc.localize(image, fr.camera)
    assert res.success and res.source == 'dense', res.reason
    assert res.keypoint_inliers >= cfg.keypoints.min_inliers
    assert len(res.inliers_uv) == res.keypoint_inliers and res.times['keypoint_step'] > 0
    assert res.dense_inliers > 0 and pose_error(res.T_cw, fr.T_cw)[0] < MAX_T_CM
    assert _median_residual_px(res) < 1.5
    # off, or a pose that may not move: the dense pose stands
    for over in ({'keypoints.enabled': False}, {'keypoints.max_move_m': 1e-9}):
        loc.config = with_overrides(cfg, over)
        off = loc.localize(image, fr.camera)
        assert off.success and off.keypoint_inliers == 0
        assert len(off.inliers_uv) == off.dense_inliers
    assert off.times['keypoint_step'] > 0 and np.allclose(off.T_cw, loc.localize(
        image, fr.camera).T_cw)
    # no keyframe within max_spacings: the step does not run
    loc.config = with_overrides(cfg, {'keypoints.max_spacings': 1e-6})
    res = loc.localize(image, fr.camera)
    assert res.success and res.keypoint_inliers == 0 and res.times['keypoint_step'] == 0


def test_turns_are_ranked_by_their_per_view_matches(synthetic_map):
    path, scene = synthetic_map
    fr = load_dataset(scene).split('test')[0]
    loc = Localizer(path)
    # the image of a camera rolled 90 deg: the turn that makes it upright matches the
    # retrieved keyframes best, by far
    rolled = turn_image(read_image(fr.image_path), fr.camera, 90.0)
    scores = {a: loc.view_matcher.turn_score(loc.describe(rolled, fr.camera, a), loc.config.views)
              for a in (0.0, 90.0, -90.0, 180.0)}
    best = max(scores, key=scores.get)
    assert best == -90.0, scores
    assert scores[best] > 2 * max(v for a, v in scores.items() if a != best), scores


def _median_residual_px(res):
    """Median reprojection residual of a result's inliers at its pose (working pixels)."""
    X = res.inliers_xyz @ res.T_cw[:3, :3].T + res.T_cw[:3, 3]
    uv = X @ res.working_camera.K.T
    return float(np.median(np.linalg.norm(uv[:, :2] / uv[:, 2:] - res.inliers_uv, axis=1)))


@pytest.mark.slow
def test_rolled_camera_localizes_by_its_prior_s_roll_or_a_roll_hypothesis(synthetic_map):
    path, scene = synthetic_map
    fr = load_dataset(scene).split('test')[0]
    image = read_image(fr.image_path)
    loc = Localizer(path)
    upright = loc.localize(image, fr.camera)
    assert upright.success, upright.reason
    for roll in (90.0, 180.0):
        # the image a camera rolled about its optical axis takes, and that camera's pose
        rolled = turn_image(image, fr.camera, roll)
        T_true = make_pose(rz(roll), np.zeros(3)) @ fr.T_cw
        res = loc.localize(rolled, fr.camera)
        assert res.success, (roll, res.reason)
        dt, dr = pose_error(res.T_cw, T_true)
        assert dt < 5 * MAX_T_CM and dr < 5 * MAX_R_DEG, (roll, dt, dr)
        # a prior near the rolled pose uprights the image at once: no hypotheses needed
        loc.config = with_overrides(LocalizerConfig(), {'roll.hypotheses': ()})
        res = loc.localize(rolled, fr.camera, prior_T_cw=T_true)
        assert res.success and pose_error(res.T_cw, T_true)[0] < 5 * MAX_T_CM, res.reason
        # the inliers are pixels of the image given (residuals of a few px, as upright),
        # not of the turned one (tens of px off at the image's rim)
        assert _median_residual_px(res) < 2 * _median_residual_px(upright) + 1.0
        # so does the up direction an IMU measures in the camera, without a prior
        res = loc.localize(rolled, fr.camera, up=T_true[:3, :3] @ loc.views.up)
        assert res.success and pose_error(res.T_cw, T_true)[0] < 5 * MAX_T_CM, res.reason
        assert res.turn_deg == pytest.approx(roll_deg(T_true, loc.views.up), abs=1e-6)
        loc.config = LocalizerConfig()


@pytest.mark.slow
def test_rejected_sparse_pose_hands_over_to_the_next_hypothesis(synthetic_map):
    path, scene = synthetic_map
    fr = load_dataset(scene).split('test')[0]
    cfg = with_overrides(LocalizerConfig(), {
        'sparse.hypotheses': 3, 'sparse.candidates': 3, 'sparse.min_inliers': 6,
        'sparse.min_inlier_ratio': 0.0, 'retrieval.enabled': False, 'views.enabled': False})
    loc = Localizer(path, cfg)
    query = loc.describe(read_image(fr.image_path), fr.camera)
    px = max(query.camera.width, query.camera.height) / 640.0
    hyps = list(loc.sparse.run(query.desc, query.camera, px, {k: 0.0 for k in TIME_KEYS})[0])
    assert 2 <= len(hyps) <= 3
    seen = [set(map(tuple, np.hstack([h.estimate.inliers_2d, h.estimate.inliers_3d]).tolist()))
            for h in hyps]
    # each PnP ran on the matches its predecessors did not explain
    assert all(not (a & b) for i, a in enumerate(seen) for b in seen[i + 1:])
    # the next hypothesis is only computed when the dense stage rejects one
    calls, pnp = [], loc.sparse.hypothesis
    loc.sparse.hypothesis = lambda *a: calls.append(1) or pnp(*a)
    assert loc.localize_features(query).source == 'dense' and len(calls) == 1
    starts, real = [], loc.dense.run

    def first_fails(desc, cam, T_start, *a, **kw):
        starts.append(T_start)
        out = real(desc, cam, T_start, *a, **kw)
        return out._replace(best=None, reason='forced') if len(starts) == 1 else out
    loc.dense.run = first_fails
    res = loc.localize_features(query)
    assert len(starts) >= 2 and not np.allclose(starts[0], starts[1])
    assert (res.success and res.source == 'dense') or 'did not confirm' in res.reason
    # each start is on the result, for a diagnosis: the refused one with its reason
    first = res.attempts[0]
    assert len(res.attempts) == len(starts) and np.allclose(first.T_start, starts[0])
    assert (first.source, first.kept, first.reason) == ('sparse', False, 'forced')
    assert first.supported == hyps[0].supported
    assert np.allclose(first.covariance, hyps[0].covariance)
    assert first.sparse_inliers == hyps[0].estimate.num_inliers
    assert res.attempts[-1].kept == res.success
    loc.dense.run = lambda desc, cam, T_start, *a, **kw: real(
        desc, cam, T_start, *a, **kw)._replace(best=None, reason='forced')
    loc.config = cfg                                    # required: the default
    res = loc.localize_features(query)
    assert not res.success and f'did not confirm {len(hyps)} sparse poses (forced)' in res.reason
    assert [a.kept for a in res.attempts] == [False] * len(hyps)
    # not required: the first sparse pose stands, being supported
    loc.config = with_overrides(cfg, {'dense.require': False})
    res = loc.localize_features(query)
    assert hyps[0].supported and res.success and res.source == 'sparse'
    assert np.allclose(res.T_cw, hyps[0].estimate.T_cw)


@pytest.mark.slow
def test_final_iteration_renders_finer_and_runs_once_more(synthetic_map, monkeypatch):
    path, scene = synthetic_map
    fr = load_dataset(scene).split('test')[1]
    image = read_image(fr.image_path)
    base = Localizer(path, LocalizerConfig()).localize(image, fr.camera)
    loc = Localizer(path, get_conf('fine'))
    assert loc.config.dense.final_downsample == 2 and base.dense_iterations >= 1
    sizes, real = [], loc.dense.render_view
    monkeypatch.setattr(loc.dense, 'render_view', lambda T, grid: sizes.append(
        grid.cam_render.size) or real(T, grid))
    res = loc.localize(image, fr.camera)
    assert res.success and res.dense_iterations == base.dense_iterations + 1
    # every iteration renders at 1/4 of the working image, the last one at 1/2
    assert sizes[-1] == (320, 240) and set(sizes[:-1]) == {(160, 120)}
    assert pose_error(res.T_cw, fr.T_cw)[0] <= 2 * MAX_T_CM
    with pytest.raises(ValueError, match='final_downsample'):
        DenseConf(final_downsample=3)


def test_dense_stage_renders_with_the_dilation_its_field_was_trained_with(monkeypatch):
    class Rendered(Exception):
        pass

    seen = []

    def fake_render(*args, eps2d, **kwargs):
        seen.append(eps2d)
        raise Rendered
    monkeypatch.setattr(dense_module, 'render', fake_render)
    grid = DenseGrid.of(Camera.pinhole(640, 480, 500.0, 500.0, 320.0, 240.0), 8, 4, False)
    # renders at 1/4 of a field trained at 1/8 widen the dilation 4x; trained at 1/4, not at all
    for scale, expected in ((1, 4 * EPS2D), (2, EPS2D)):
        stage = dense_module.DenseStage(None, 8, LocalizerConfig(), train_scale=scale)
        with pytest.raises(Rendered):
            stage.render_view(np.eye(4), grid)
        assert seen[-1] == pytest.approx(expected)
    assert train_scale({}) == 1 and train_scale({'field': {'train_scale': 2}}) == 2
    for bad in (0, 1.5, True, '2'):
        with pytest.raises(ValueError, match='train_scale'):
            train_scale({'field': {'train_scale': bad}})
