# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of the mapping stages and of ``liteloc-map`` end to end on a tiny synthetic scene."""

from dataclasses import replace
from pathlib import Path

from liteloc_ros.camera import Camera
from liteloc_ros.datasets import load_dataset, read_depth
from liteloc_ros.datasets.synthetic import generate_scene
from liteloc_ros.gaussians.gaussian_field import GaussianField, load_field
from liteloc_ros.gaussians.rendering import render
from liteloc_ros.mapfile import decode_points, load_map
from liteloc_ros.mapping import descriptors, init_points, pipeline, train, train_views
from liteloc_ros.mapping.landmarks import visible_projections
from liteloc_ros.networks.detector import SceneDetector
import numpy as np
import pytest
import torch
import torch.nn.functional as F


def _tiny_conf() -> pipeline.MapConf:
    c = pipeline.get_conf('fast')
    return replace(c, descriptors=replace(c.descriptors, long_side=160),
                   train=replace(c.train, steps=150, densify_start=40, densify_every=40,
                                 checkpoint_every=50, grad_threshold=2e-5),
                   landmarks=replace(c.landmarks, num_anchors=1024, max_views=16),
                   detector=replace(c.detector, steps=80, max_views=16))


@pytest.fixture(scope='module')
def mapped(tmp_path_factory):
    root = tmp_path_factory.mktemp('scene')
    generate_scene(root, seed=0, n_train=16, n_test=4, width=160, height=120)
    out = tmp_path_factory.mktemp('map') / 'scene.liteloc'
    conf = _tiny_conf()
    pipeline.main(conf, root, out)
    return root, out, conf


def test_map_file_loads_with_meta(mapped):
    _, out, conf = mapped
    m = load_map(out)
    assert m.meta['preset'] == 'fast'
    assert m.meta['backbone'] == {'name': 'xfeat', 'dim': 64, 'stride': 8, 'long_side': 160}
    tr = m.meta['training']
    assert tr['steps'] == conf.train.steps and tr['num_gaussians'] == m.field.num
    assert set(tr['phase_s']) == {'descriptors', 'init', 'train', 'landmarks', 'detector',
                                  'global_descriptors', 'view_points'}
    assert np.isfinite(tr['final_loss'])
    assert m.meta['detector']['stride'] == 4.0
    assert m.meta['field'] == {'train_scale': 1}
    # the mapping cameras travel with the map, in the dataset's order
    frames = load_dataset(mapped[0]).split('train')
    assert m.views['T_cw'].shape[0] == len(frames) == m.meta['dataset']['train_frames']
    np.testing.assert_allclose(m.views['T_cw'][-1].numpy(), frames[-1].T_cw)
    np.testing.assert_allclose(m.views['K'][0].numpy(), frames[0].camera.K)
    assert m.views['size'][0].tolist() == list(frames[0].camera.size)


def test_rendered_features_match_training_descriptors(mapped):
    """
    Renders of the trained field match the training descriptors and cover the views.

    Over mapping seeds 0-4 x threads {1, 2} (``docs/benchmarks/2026-12-25_test_spread.json``,
    ``tiny_map``; the maps were identical at 1 and 2 threads) the mean cosine was 0.8926-0.8946
    and the coverage 0.988-0.992; seed 0 with another vector ISA's kernels
    (``ATEN_CPU_CAPABILITY`` default or avx2, ``LITELOC_CPU_ISA=avx2``) 0.8935-0.8936 and
    0.989-0.990. The cosine bound 0.88 sits 0.0126 under the worst seen (6x the spread) and
    above a field trained 1 step (0.865, which the former 0.8 let through: it fails now); the
    coverage bound 0.8 stays far under the worst seen (0.988).
    """
    root, out, _ = mapped
    m = load_map(out)
    field = m.field.to(dtype=torch.float32)
    ds = load_dataset(root)
    cache = descriptors.DescriptorCache(Path(str(out) + '.work') / 'descriptors' /
                                        'xfeat-64d-160')
    sims, cover = [], []
    for frame in ds.split('train')[::3]:
        cam = cache.grid_camera(frame)
        with torch.no_grad():
            r = render(field, cam.K, frame.T_cw, cam.width, cam.height)
        gt = cache.load(frame.name).permute(1, 2, 0)
        hit = r.alpha > 0.5
        cover.append(float(hit.float().mean()))
        sims.append(float((r.features * gt).sum(-1)[hit].mean()))
    assert np.mean(sims) > 0.88, sims
    assert np.mean(cover) > 0.8, cover


def test_landmarks_valid_and_detector_fires_near_them(mapped):
    """
    The landmarks are valid Gaussians and the trained detector fires near them above chance.

    Over mapping seeds 0-4 x threads {1, 2} (``docs/benchmarks/2026-12-25_test_spread.json``,
    ``tiny_map``) the share of detections near a landmark less the share of random pixels
    was 0.047-0.137 (seed 3 the lowest: it failed the former bound 0.05; seed 0, the test's,
    0.098; 0.086-0.117 with another ISA's kernels). Bound 0.02: 0.027 under the worst seen;
    an untrained detector (fresh weights) measured -0.059 and fails it.
    """
    root, out, _ = mapped
    m = load_map(out)
    ids = m.landmark_ids
    assert ids.dtype == torch.int64 and ids.numel() > 100
    assert len(torch.unique(ids)) == ids.numel()
    assert int(ids.min()) >= 0 and int(ids.max()) < m.field.num
    det = SceneDetector.from_state_dict(m.detector_state)
    ds = load_dataset(root)
    cache = descriptors.DescriptorCache(Path(str(out) + '.work') / 'descriptors' /
                                        'xfeat-64d-160')
    field = m.field.to(dtype=torch.float32)
    gen = torch.Generator().manual_seed(0)                 # the random pixels of 'chance'
    near, chance = [], []
    for frame in ds.split('train')[::4]:
        cam = cache.grid_camera(frame)
        _, uv = visible_projections(field, cam, frame.T_cw, ids=ids)
        uv_det, _, _ = det.detect(cache.load(frame.name), nms_radius=1, top_k=64)
        uv_in = uv * 8.0                                   # grid pixels -> input pixels
        d = torch.cdist(uv_det, uv_in).min(dim=1).values
        rand = (torch.rand(len(uv_det), 2, generator=gen)
                * torch.tensor([cam.width * 8.0, cam.height * 8.0]))
        near.append(float((d < 8).float().mean()))
        chance.append(float((torch.cdist(rand, uv_in).min(dim=1).values < 8).float().mean()))
    assert np.mean(near) > np.mean(chance) + 0.02, (near, chance)


def test_view_points_lie_on_the_scene_where_the_mapping_views_see_it(mapped):
    root, out, conf = mapped
    m = load_map(out)
    p = m.points
    uv, xyz = decode_points(p, m.views)
    frames = load_dataset(root).split('train')
    # every view is a keyframe here (the views are farther apart than the keyframe spacing)
    assert p['frames'].tolist() == list(range(len(frames)))
    assert int(p['offsets'][-1]) == p['uv'].shape[0] == p['depth'].shape[0] > 50 * len(frames)
    assert p['desc'].dtype == torch.int8 and p['size'][0].tolist() == [160, 128]
    errors = []
    for j, i in enumerate(p['frames'].tolist()):
        a, b = int(p['offsets'][j]), int(p['offsets'][j + 1])
        fr = frames[i]
        X = xyz[a:b] @ fr.T_cw[:3, :3].T + fr.T_cw[:3, 3]
        # the lifted point is where the keypoint's ray meets the scene's true depth
        depth = read_depth(fr)
        s = np.array(depth.shape[::-1]) / p['size'][j].numpy()
        px = np.floor(uv[a:b] * s).astype(int)
        z = depth[px[:, 1], px[:, 0]]
        ok = z > 0
        errors.append(np.abs(X[ok, 2] - z[ok]) / z[ok])
    errors = np.concatenate(errors)
    # this 150-step field: median 2.9 %, 83 % within 10 % (a point lifted from another view's
    # pose or depth is off by tens of percent)
    assert np.median(errors) < 0.05 and np.mean(errors < 0.1) > 0.7


def test_stages_resume_from_their_outputs(mapped, caplog):
    root, out, conf = mapped
    caplog.set_level('INFO')
    work = Path(str(out) + '.work')
    desc_dir = descriptors.main(conf.descriptors, root, work / 'descriptors')
    assert '0 computed, 16 cached' in caplog.text
    assert init_points.main(conf.init, root, desc_dir, work) == work / 'init_points.safetensors'
    assert 'init_points: reusing' in caplog.text
    assert pipeline.main(conf, root, out) == out
    assert 'exists' in caplog.text


def test_training_resume_is_deterministic(mapped):
    root, out, conf = mapped
    work = Path(str(out) + '.work')
    ds = load_dataset(root)
    cache = descriptors.DescriptorCache(work / 'descriptors' / 'xfeat-64d-160')
    frames = ds.split('train')
    views = train_views.load_views(frames, cache, None)
    means, feats = init_points.load(work / 'init_points.safetensors')
    keep = torch.arange(0, len(means), 4)
    c = replace(conf.train, steps=12, densify_start=3, densify_every=4, grad_threshold=1e-6,
                max_gaussians=len(keep) + 200)

    def fresh():
        f = GaussianField.from_points(means[keep], 64, features=feats[keep])
        return train.Trainer(c, f, train.scene_extent(frames))

    def run(t, n):
        for _ in range(n):
            t.train_step(views[train.view_order(len(views), c.seed, t.step)])

    a = fresh()
    run(a, 12)
    b = fresh()
    run(b, 6)
    state = b.state_tensors()
    b2 = fresh()
    b2.load_state_tensors(state, 6)
    run(b2, 6)
    assert a.field.num == b2.field.num > len(keep)
    for k, v in a.field.tensors().items():
        torch.testing.assert_close(v, b2.field.tensors()[k], msg=k)


def test_voxel_downsample_caps_points_and_averages_features():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 1, size=(20000, 3))
    feats = rng.normal(size=(20000, 8))
    p, f, voxel = init_points.voxel_downsample(pts, feats, 1000)
    assert len(p) <= 1000 and voxel > 0 and p.shape[1] == 3
    np.testing.assert_allclose(np.linalg.norm(f, axis=1), 1.0, rtol=1e-5)
    same, fs, v0 = init_points.voxel_downsample(pts[:10], feats[:10], 1000)
    assert v0 == 0.0 and len(same) == 10


def test_points_depth_keeps_the_nearest_point_per_cell():
    cam = Camera.pinhole(8, 6, 4.0, 4.0, 4.0, 3.0)
    T = np.eye(4)
    T[2, 3] = 1.0                               # world z = 1 is 2 m in front of the camera
    u, v = np.meshgrid(np.arange(8) + 0.5, np.arange(6) + 0.5)
    uv = np.stack([u.ravel(), v.ravel()], 1)
    wall = cam.unproject(uv, np.full(len(uv), 2.0)) - [0, 0, 1.0]
    near = cam.unproject(uv[:1], np.array([1.5])) - [0, 0, 1.0]   # occludes cell (0, 0)
    behind = np.array([[0.0, 0.0, -5.0]])                         # behind the camera
    d = train_views.points_depth(np.vstack([wall, near, behind]), cam, T)
    assert d.shape == (6, 8) and d[0, 0] == pytest.approx(1.5)
    np.testing.assert_allclose(d.ravel()[1:], 2.0, rtol=1e-6)
    assert not train_views.points_depth(wall[:3], cam, T)[3:].any()    # no point, no depth
    view = train_views.View('v', cam, T, torch.zeros(6, 8, 4), torch.from_numpy(d))
    c = train.TrainConf(max_gaussians=1000, max_gaussians_per_cell=0.5)
    assert train.gaussian_cap(c, [view, view]) == 48
    assert train.gaussian_cap(replace(c, max_gaussians_per_cell=0.0), [view]) == 1000
    assert train.gaussian_cap(replace(c, max_gaussians=10), [view]) == 10
    with pytest.raises(ValueError, match='depth_source'):
        train.TrainConf(depth_source='lidar')


def test_grid_camera_and_descriptor_sampling():
    cam = descriptors.grid_camera(Camera.pinhole(640, 480, 525, 525, 320, 240), (640, 480))
    assert cam.size == (80, 60)
    np.testing.assert_allclose(cam.K[:2, 2], [40.0, 30.0])
    desc = F.normalize(torch.randn(16, 6, 8), dim=0)
    s = descriptors.sample_descriptors(desc, torch.tensor([[2.5, 3.5]]))   # centre of (3, 2)
    torch.testing.assert_close(s[0], desc[:, 3, 2])


def test_presets_and_overrides():
    assert {'indoor', 'outdoor', 'fast'} <= set(pipeline.confs)
    assert pipeline.get_conf('outdoor').train.grad_threshold == \
        2 * pipeline.get_conf('indoor').train.grad_threshold
    c = pipeline.with_overrides(pipeline.get_conf('indoor'), 'superpoint', '/w.pth', 7, 'cuda')
    assert c.descriptors.backbone == 'superpoint' and c.descriptors.weights == '/w.pth'
    assert c.train.steps == 7
    assert {c.descriptors.device, c.train.device, c.landmarks.device, c.detector.device} == \
        {'cuda'}
    with pytest.raises(ValueError):
        pipeline.get_conf('nope')
    # any field by its dotted path, applied after the named overrides
    c = pipeline.with_overrides(pipeline.get_conf('indoor'), steps=7,
                                fields={'train.depth_weight': 0.2, 'train.steps': 9})
    assert c.train.depth_weight == 0.2 and c.train.steps == 9
    with pytest.raises(ValueError, match='train.nope'):
        pipeline.with_overrides(pipeline.get_conf('indoor'), fields={'train.nope': 1})


def test_set_reaches_the_preset_and_a_bad_path_is_one_line(monkeypatch, tmp_path, capsys):
    seen = {}
    monkeypatch.setattr(pipeline, 'main', lambda conf, *a, **kw: seen.update(conf=conf))
    rc = pipeline.cli(['--dataset', str(tmp_path), '--out', str(tmp_path / 'x.liteloc'),
                       '--conf', 'fast', '--set', 'train.depth_weight=0.5',
                       'init.source="triangulate"'])
    assert rc == 0 and seen['conf'].train.depth_weight == 0.5
    assert seen['conf'].init.source == 'triangulate'
    capsys.readouterr()
    rc = pipeline.cli(['--dataset', str(tmp_path), '--out', str(tmp_path / 'x.liteloc'),
                       '--conf', 'fast', '--set', 'train.nope=1'])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and 'train.nope' in err[0]


def test_every_cli_flag_reaches_main(monkeypatch, tmp_path):
    calls = {}

    def fake_main(conf, dataset_path, out_path, dataset_format='auto', work_dir=None,
                  overwrite=False):
        calls.update(conf=conf, dataset=dataset_path, out=out_path, format=dataset_format,
                     work_dir=work_dir, overwrite=overwrite)
        return out_path

    monkeypatch.setattr(pipeline, 'main', fake_main)
    monkeypatch.setattr(torch.cuda, 'is_available', lambda: True)
    w = tmp_path / 'sp.pth'
    rc = pipeline.cli(['--dataset', str(tmp_path), '--format', 'colmap', '--out',
                       str(tmp_path / 'x.liteloc'), '--conf', 'fast', '--backbone', 'superpoint',
                       '--weights', str(w), '--steps', '123', '--device', 'cuda',
                       '--work-dir', str(tmp_path / 'wd'), '--overwrite'])
    assert rc == 0
    c = calls['conf']
    assert c.name == 'fast' and c.descriptors.backbone == 'superpoint'
    assert c.descriptors.weights == str(w) and c.train.steps == 123
    assert c.train.device == 'cuda' and c.detector.device == 'cuda'
    assert calls['dataset'] == tmp_path and calls['out'] == tmp_path / 'x.liteloc'
    assert calls['format'] == 'colmap' and calls['work_dir'] == tmp_path / 'wd'
    assert calls['overwrite'] is True
    # without --conf the preset follows the format
    pipeline.cli(['--dataset', str(tmp_path), '--format', '7scenes', '--out', 'y.liteloc'])
    assert calls['conf'].name == 'indoor' and calls['overwrite'] is False
    pipeline.cli(['--dataset', str(tmp_path), '--format', 'cambridge', '--out', 'y.liteloc'])
    assert calls['conf'].name == 'outdoor'


def test_unreadable_dataset_is_one_line_and_status_2(tmp_path, capsys):
    argv = ['--dataset', str(tmp_path / 'missing'), '--out', str(tmp_path / 'm')]
    assert pipeline.cli(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count('\n') == 0 and 'missing' in err and 'Traceback' not in err


def test_shape_prior_prefers_flat_opaque_gaussians():
    def field(log_scales, logits):
        n = len(logits)
        return GaussianField(means=torch.zeros(n, 3), quats=torch.tensor([[1.0, 0, 0, 0]] * n),
                             log_scales=torch.tensor(log_scales), features=torch.ones(n, 4),
                             opacity_logits=torch.tensor(logits))
    ball, disc = [[-2.0, -2.0, -2.0]], [[-2.0, -2.0, -6.0]]
    assert float(train.shape_prior(field(disc, [0.0]), 1.0, 0.0)) < 0.02
    assert float(train.shape_prior(field(ball, [0.0]), 1.0, 0.0)) == pytest.approx(1.0)
    # binary entropy: ln 2 at opacity 0.5, near 0 at either end
    assert float(train.shape_prior(field(ball, [0.0]), 0.0, 1.0)) == pytest.approx(np.log(2))
    assert float(train.shape_prior(field(ball * 2, [8.0, -8.0]), 0.0, 1.0)) < 0.01
    assert float(train.shape_prior(field(ball, [0.0]), 0.0, 0.0)) == 0.0
    f = field(ball, [1.0]).requires_grad_()
    train.shape_prior(f, 1.0, 1.0).backward()
    assert float(f.opacity_logits.grad[0]) < 0       # pushes an opacity above 0.5 up
    assert float(f.log_scales.grad[0].sum()) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match='flat_weight'):
        train.TrainConf(flat_weight=-1.0)


def test_depth_of_a_second_camera_reaches_the_colour_grid_through_its_extrinsic(tmp_path):
    # depth rendered from a camera 4 cm right, 2 cm up and 1 cm forward of the colour one
    # (unregistered, as a Kinect's); the same scene with registered depth is the truth
    T_cd = np.eye(4)
    T_cd[:3, 3] = [0.04, -0.02, 0.01]
    kw = {'seed': 1, 'n_train': 2, 'n_test': 1, 'width': 160, 'height': 120}
    frame = load_dataset(generate_scene(tmp_path / 'kinect', T_color_depth=T_cd,
                                        **kw)).split('train')[0]
    ref = load_dataset(generate_scene(tmp_path / 'ref', **kw)).split('train')[0]
    assert frame.depth_camera is not None and ref.depth_camera is None
    cam = Camera.pinhole(80, 60, 131.25 / 2, 131.25 / 2, 40.0, 30.0)
    true = train_views.grid_depth(ref, cam)

    def error(depth):
        m = (depth > 0) & (true > 0)
        assert m.mean() > 0.8
        return float(np.median(np.abs(depth[m] - true[m])))
    registered = error(train_views.grid_depth(replace(frame, T_color_depth=T_cd), cam))
    assert registered < 0.3 * error(train_views.grid_depth(frame, cam))


def test_validation_views_steer_the_schedule(mapped, tmp_path):
    # every 4th training view is held out; the output is the field that scored best on them
    root, out, conf = mapped
    work = Path(str(out) + '.work')
    desc = work / 'descriptors' / 'xfeat-64d-160'
    c = replace(conf.train, steps=60, validation_every=20, validation_stride=4,
                checkpoint_every=0)
    field_path = train.main(c, root, desc, work / 'init_points.safetensors', tmp_path / 'val')
    s = train.summary(tmp_path / 'val')
    assert [step for step, _ in s['validation']] == [20, 40, 60]
    best_step, best = max(s['validation'], key=lambda r: r[1])
    assert s['selected_step'] == best_step
    frames = load_dataset(root).split('train')
    held = train_views.load_views(frames[::4], descriptors.DescriptorCache(desc), None)
    field = load_field(field_path)
    assert train.validation_score(field, held) == pytest.approx(best, abs=1e-5)
    assert not (tmp_path / 'val' / 'field_best.safetensors').exists()
    with pytest.raises(ValueError, match='validation_stride'):
        train.TrainConf(validation_every=10, validation_stride=1)


def test_fine_steps_fit_the_finer_renders_and_the_map_records_their_scale(mapped, tmp_path):
    root, out, conf = mapped
    work = Path(str(out) + '.work')
    frames = load_dataset(root).split('train')
    views = train_views.load_views(frames, descriptors.DescriptorCache(
        work / 'descriptors' / 'xfeat-64d-160'), None)
    v = views[0]
    cam, gt, _ = v.at_scale(2)
    assert (cam.width, cam.height) == (2 * v.camera.width, 2 * v.camera.height)
    torch.testing.assert_close(gt.norm(dim=-1), torch.ones(gt.shape[:2]))
    # the upsampled targets, pooled back onto the grid, are the grid's descriptors
    pooled = F.avg_pool2d(gt.permute(2, 0, 1)[None], 2)[0].permute(1, 2, 0)
    cos = F.cosine_similarity(pooled, v.desc.float(), dim=-1)
    assert float(cos.mean()) > 0.95
    # fine steps are the last ones, and fit the renders at that scale better than before
    c = replace(conf.train, steps=40, fine_steps=30, fine_scale=2, densify=False,
                checkpoint_every=0)
    trainer = train.Trainer(c, load_map(out).field, train.scene_extent(frames))
    before = train.validation_score(trainer.field, views, scale=2)
    scales = []
    for _ in range(c.steps):
        scales.append(trainer.scale)
        trainer.train_step(views[train.view_order(len(views), c.seed, trainer.step)])
    assert scales == [1] * 10 + [2] * 30
    assert train.validation_score(trainer.field, views, scale=2) > before
    with pytest.raises(ValueError, match='fine_scale'):
        train.TrainConf(fine_scale=3)
    with pytest.raises(ValueError, match='fine_steps'):
        train.TrainConf(steps=10, fine_steps=11)
