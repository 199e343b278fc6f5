# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of the SfM stage and of ``liteloc-map --images / --video`` on a synthetic scene."""

import json
import shutil

import cv2
from liteloc_ros.datasets import load_dataset
from liteloc_ros.datasets.synthetic import generate_scene
from liteloc_ros.geometry import camera_center, rotation_angle_deg
from liteloc_ros.mapfile import load_map
from liteloc_ros.mapping import pipeline, sfm
import numpy as np
import pytest

N = 16


@pytest.fixture(scope='module')
def photos(tmp_path_factory):
    """16 synthetic views as a photo folder plus a featureless image; ground-truth poses."""
    root = tmp_path_factory.mktemp('scene')
    generate_scene(root, seed=0, n_train=N, n_test=1, width=320, height=240)
    folder = tmp_path_factory.mktemp('photos')
    gt = {}
    for k, frame in enumerate(load_dataset(root).split('train')):
        shutil.copy(frame.image_path, folder / f'view-{k:02d}.png')
        gt[f'view-{k:02d}.png'] = frame.T_cw
    cv2.imwrite(str(folder / 'blank.png'), np.full((240, 320, 3), 128, np.uint8))
    positions = tmp_path_factory.mktemp('pos') / 'positions.txt'
    positions.write_text('# name x y z\n' + ''.join(
        f'{n} {" ".join(f"{v:.9f}" for v in camera_center(T))}\n' for n, T in gt.items()))
    return folder, gt, positions


@pytest.fixture(scope='module')
def aligned(photos, tmp_path_factory):
    folder, _, positions = photos
    out = tmp_path_factory.mktemp('sfm')
    sfm.main(sfm.SfMConf(), folder, out, positions=positions,
             export_dir=out.parent / 'export')
    return out


def test_alignment_to_positions_recovers_the_metric_frame(photos, aligned):
    _, gt, _ = photos
    ds = load_dataset(aligned)
    assert {f.name for f in ds.frames} == set(gt)
    for f in ds.frames:
        err_m = np.linalg.norm(camera_center(f.T_cw) - camera_center(gt[f.name]))
        assert err_m < 0.02, (f.name, err_m)                     # room of 5 m; measured ~3 mm
        assert rotation_angle_deg(f.T_cw[:3, :3] @ gt[f.name][:3, :3].T) < 0.5
    assert ds.points3d is not None and len(ds.points3d) > 500
    s = sfm.summary(aligned)
    assert s['metric'] and s['up'] == 'none' and s['matching'] == 'exhaustive'
    assert s['num_registered'] == N and s['num_images'] == N + 1
    assert s['alignment']['inliers'] == N and s['alignment']['residual_max'] < 0.02
    assert 'SIFT features' in s['unregistered']['blank.png']
    f = ds.frames[0].camera.K[0, 0]
    assert abs(f - 525.0 * 320 / 640) < 0.02 * f                 # one shared camera, focal found
    assert (aligned.parent / 'export' / 'images.txt').is_file()


def test_without_positions_up_auto_makes_the_mean_camera_up_plus_z(photos, aligned, caplog):
    folder, _, _ = photos
    caplog.set_level('INFO')
    out = aligned.parent / 'again'
    shutil.copytree(aligned / 'raw', out / 'raw')                 # the same SfM, reused
    shutil.copy(aligned / 'database.db', out / 'database.db')
    sfm.main(sfm.SfMConf(), folder, out)
    assert 'sfm: reusing' in caplog.text and 'arbitrary frame and scale' in caplog.text
    ups = [-f.T_cw[1, :3] for f in load_dataset(out).frames]
    up = np.mean(ups, 0)
    assert np.allclose(up / np.linalg.norm(up), [0, 0, 1], atol=1e-6)
    s = sfm.summary(out)
    assert not s['metric'] and s['up'] == 'auto'
    meta = sfm.map_meta(s, {'images': str(folder)})
    assert 'arbitrary' in meta['frame']['description'] and not meta['frame']['metric']


def _write_video(path, images, fps):
    h, w = images[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*'MJPG'), fps, (w, h))
    assert writer.isOpened()
    for im in images:
        writer.write(im)
    writer.release()


def test_video_frames_are_taken_at_the_requested_rate(photos, tmp_path):
    folder, gt, _ = photos
    images = [cv2.imread(str(folder / n)) for n in sorted(gt)]
    _write_video(tmp_path / 'v.avi', images, fps=4)
    out = sfm.video_frames(tmp_path / 'v.avi', tmp_path / 'frames', fps=2)
    names = sorted(p.name for p in out.iterdir() if p.suffix == '.jpg')
    assert names == [f'frame-{k:06d}.jpg' for k in range(N // 2)]
    first = cv2.imread(str(out / 'frame-000001.jpg')).astype(float)
    diff = [np.abs(first - im).mean() for im in images]
    assert int(np.argmin(diff)) == 2                             # frame 1 is at 0.5 s


def test_cli_video_maps_its_frames(photos, tmp_path, monkeypatch):
    folder, gt, _ = photos
    _write_video(tmp_path / 'walk.avi', [cv2.imread(str(folder / n)) for n in sorted(gt)], fps=2)
    calls = {}

    def fake_main(conf, dataset_path, out_path, **kwargs):
        calls.update(conf=conf, dataset=dataset_path, out=out_path, **kwargs)
        return out_path

    monkeypatch.setattr(pipeline, 'main', fake_main)
    rc = pipeline.cli(['--video', str(tmp_path / 'walk.avi'), '--out', str(tmp_path / 'm.liteloc'),
                       '--export-sfm', str(tmp_path / 'txt')])
    assert rc == 0
    assert calls['conf'].name == 'indoor' and calls['dataset_format'] == 'colmap'
    ds = load_dataset(calls['dataset'])
    assert [f.name for f in ds.frames] == [f'frame-{k:06d}.jpg' for k in range(N)]
    meta = calls['extra_meta']
    assert meta['sfm']['video'] == str((tmp_path / 'walk.avi').resolve())
    assert meta['sfm']['fps'] == 2.0 and meta['sfm']['num_registered'] == N
    assert not meta['frame']['metric'] and meta['frame']['up'] == 'auto'
    assert (tmp_path / 'txt' / 'cameras.txt').is_file()


def test_read_positions_names_file_and_line(tmp_path):
    p = tmp_path / 'pos.txt'
    p.write_text('a.jpg 1 2 3\nmy photo.jpg 4 5 6\n')
    pos = sfm.read_positions(p)
    assert np.allclose(pos['my photo.jpg'], [4, 5, 6])
    p.write_text('a.jpg 1 2 3\nb.jpg 1 x 3\n')
    with pytest.raises(sfm.SfMError, match=f'{p}:2'):
        sfm.read_positions(p)
    p.write_text('a.jpg 1 2 3\na.jpg 1 2 3\n')
    with pytest.raises(sfm.SfMError, match='twice'):
        sfm.read_positions(p)


def _cli_error(capsys, argv):
    rc = pipeline.cli(argv)
    err = capsys.readouterr().err.strip()           # progress bars, then the error line
    assert rc == 2 and 'Traceback' not in err, err
    last = err.splitlines()[-1]
    assert last.startswith('liteloc-map: error:'), err
    return last


def test_cli_bad_folder_video_and_positions(tmp_path, capsys, photos):
    folder, _, _ = photos
    out = str(tmp_path / 'm.liteloc')
    assert str(tmp_path / 'none') in _cli_error(capsys, ['--images', str(tmp_path / 'none'),
                                                         '--out', out])
    (tmp_path / 'empty').mkdir()
    assert 'no images' in _cli_error(capsys, ['--images', str(tmp_path / 'empty'), '--out', out])
    bad = tmp_path / 'clip.mp4'
    bad.write_bytes(b'not a video')
    assert str(bad) in _cli_error(capsys, ['--video', str(bad), '--out', out])
    pos = tmp_path / 'pos.txt'
    pos.write_text('view-00.png 1 2\n')
    assert f'{pos}:1' in _cli_error(capsys, ['--images', str(folder), '--positions', str(pos),
                                             '--out', out])
    pos.write_text('view-00.png 1 2 3\n')
    assert 'up auto' in _cli_error(capsys, ['--images', str(folder), '--positions', str(pos),
                                            '--up', 'auto', '--out', out])


def test_cli_too_few_registered_images(tmp_path, capsys):
    noise = tmp_path / 'noise'
    noise.mkdir()
    rng = np.random.default_rng(0)
    for k in range(6):
        cv2.imwrite(str(noise / f'n{k}.png'), rng.integers(0, 256, (120, 160, 3), np.uint8))
    err = _cli_error(capsys, ['--images', str(noise), '--out', str(tmp_path / 'm.liteloc')])
    assert str(noise) in err and 'registered 0 of 6' in err
    assert not (tmp_path / 'm.liteloc').exists()


def test_cli_failed_alignment(photos, aligned, tmp_path, capsys):
    folder, gt, _ = photos
    work = tmp_path / 'work'
    shutil.copytree(aligned / 'raw', work / 'sfm' / 'raw')       # reuse the reconstruction
    shutil.copy(aligned / 'database.db', work / 'sfm' / 'database.db')
    pos = tmp_path / 'random.txt'
    rng = np.random.default_rng(1)
    pos.write_text(''.join(f'{n} {" ".join(str(v) for v in rng.normal(size=3) * 10)}\n'
                           for n in gt))
    err = _cli_error(capsys, ['--images', str(folder), '--positions', str(pos),
                              '--positions-error', '0.001', '--work-dir', str(work),
                              '--out', str(tmp_path / 'm.liteloc')])
    assert str(pos) in err and 'no similarity' in err
    few = tmp_path / 'few.txt'
    few.write_text('view-00.png 0 0 0\nview-01.png 1 0 0\n')
    err = _cli_error(capsys, ['--images', str(folder), '--positions', str(few),
                              '--work-dir', str(work), '--out', str(tmp_path / 'm.liteloc')])
    assert str(few) in err and 'needs 3' in err


def test_cli_options_of_another_input_are_refused(tmp_path):
    with pytest.raises(SystemExit) as e:
        pipeline.cli(['--dataset', str(tmp_path), '--positions', 'p.txt', '--out', 'm.liteloc'])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        pipeline.cli(['--images', str(tmp_path), '--video', 'v.mp4', '--out', 'm.liteloc'])
    assert e.value.code == 2


@pytest.mark.slow
def test_cli_images_with_positions_writes_a_metric_map(photos, aligned, tmp_path):
    folder, _, positions = photos
    work = tmp_path / 'work'
    shutil.copytree(aligned / 'raw', work / 'sfm' / 'raw')       # reuse the reconstruction
    shutil.copy(aligned / 'database.db', work / 'sfm' / 'database.db')
    out = tmp_path / 'yard.liteloc'
    assert pipeline.cli(['--images', str(folder), '--positions', str(positions), '--conf',
                         'fast', '--steps', '30', '--work-dir', str(work),
                         '--out', str(out)]) == 0
    m = load_map(out)
    assert m.meta['frame']['metric'] and 'positions' in m.meta['frame']['description']
    assert m.meta['sfm']['images'] == str(folder.resolve())
    assert m.meta['sfm']['num_registered'] == N
    assert m.meta['dataset']['format'] == 'colmap' and m.meta['dataset']['train_frames'] == N
    lo, hi = np.array(m.meta['bounds']['p01']), np.array(m.meta['bounds']['p99'])
    assert np.all(lo > -3.0) and np.all(hi < 3.0)                # the 5 m room, in metres
    r = json.loads((tmp_path / 'yard_report.json').read_text())      # the map's report
    assert r['frames']['source'] == 'images' and r['frames']['kept'] == N
    assert r['frames']['input'] == m.meta['sfm']['num_images']
    assert (tmp_path / 'yard_report.png').stat().st_size > 0
