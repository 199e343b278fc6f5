# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Mapping stage 0 for unposed photos or video: poses and points by SfM (pycolmap, on CPU).

``main(conf, image_dir, out_dir)`` runs pycolmap's sparse pipeline on the images of a folder:
SIFT extraction (one shared camera by default), matching (exhaustive up to
``conf.exhaustive_max_images`` images, else sequential over the name order, which must then
follow the capture order as video frames do), incremental mapping, and keeps the reconstruction
with the most registered images. Fewer than ``min_registered`` or than ``min_registered_fraction``
of the images registered is an :class:`SfMError`; the log names every image that did not
register and why (no features, no verified match, a separate model, or the mapper rejected it).

The frame of the result:

- with ``positions`` (``NAME X Y Z`` lines, :func:`read_positions`) the reconstruction is
  aligned to them by a RANSAC similarity (``pycolmap.align_reconstruction_to_locations``,
  inlier error ``positions_error``; no alignment is an error): metric, the user's frame;
- otherwise it stays in SfM's arbitrary frame and scale, and with ``up='auto'`` is rotated so
  that the mean camera up (the cameras' -y axis) is +z.

The applied ``new_from_sfm`` :class:`~.transform.Sim3` is recorded (:func:`map_meta`); nothing
is rescaled silently. Output in ``out_dir``: ``sparse/0`` (binary COLMAP model, in the final
frame), ``images`` (the image folder, linked when it is elsewhere), so
:func:`liteloc_ros.datasets.load_dataset` reads ``out_dir`` as a COLMAP dataset; ``sfm.json``
(summary); ``database.db`` and ``raw/`` (pycolmap's own outputs, reused by a rerun with the same
images and conf unless ``overwrite``). ``export_dir`` gets the model as COLMAP text.
:func:`video_frames` turns a video into such a folder (``frame-000000.jpg``, ...).
"""

import argparse
import contextlib
from dataclasses import asdict, dataclass
import json
import logging
import math
import os
from pathlib import Path
import shutil
import time
from typing import Any, Dict, List, Optional, Tuple, Union

import cv2
import numpy as np
import pycolmap  # the SfM backend of this stage (a dependency of the package)
from tqdm import tqdm

from .transform import Sim3
from ..datasets.base import DatasetError, IMAGE_EXTENSIONS, NumberParser, read_lines

logger = logging.getLogger(__name__)

PathLike = Union[str, Path]
MATCHING = ('auto', 'exhaustive', 'sequential')
UP = ('auto', 'none')
SUMMARY = 'sfm.json'
_EXTRACT_CHUNK = 8


class SfMError(DatasetError):
    """SfM input that cannot be used, or a reconstruction that failed; names the file."""


@dataclass
class SfMConf:
    """
    Settings of the SfM stage.

    :param matching: ``'auto'`` (exhaustive up to ``exhaustive_max_images``, else sequential),
        ``'exhaustive'`` or ``'sequential'`` (consecutive names, for video or ordered frames).
    :param exhaustive_max_images: largest image count ``'auto'`` matches exhaustively.
    :param sequential_overlap: neighbours each image is matched with in sequential mode (plus
        quadratic steps 2, 4, 8, ...).
    :param camera_model: COLMAP model of the camera (one the dataset reader supports).
    :param single_camera: all images share one camera (same device and zoom).
    :param max_image_size: SIFT runs on images downscaled to this long side.
    :param max_num_features: SIFT features per image.
    :param min_num_matches: verified matches that make a pair usable by the mapper.
    :param min_registered: fewest registered images accepted.
    :param min_registered_fraction: smallest registered fraction of the images accepted.
    :param num_threads: threads of extraction, matching and mapping (-1: all cores).
    :param seed: random seed of the mapper.
    """

    matching: str = 'auto'
    exhaustive_max_images: int = 50
    sequential_overlap: int = 10
    camera_model: str = 'SIMPLE_RADIAL'
    single_camera: bool = True
    max_image_size: int = 1600
    max_num_features: int = 8192
    min_num_matches: int = 15
    min_registered: int = 5
    min_registered_fraction: float = 0.5
    num_threads: int = -1
    seed: int = 0

    def __post_init__(self):
        if self.matching not in MATCHING:
            raise ValueError(f'matching {self.matching!r} is not one of {MATCHING}')
        if self.min_registered < 2 or not 0.0 <= self.min_registered_fraction <= 1.0:
            raise ValueError('need min_registered >= 2 and min_registered_fraction in [0, 1]')


def list_images(image_dir: PathLike) -> List[str]:
    """
    Image files under a folder (recursively), as sorted names relative to it.

    :raises SfMError: when the folder is missing, unreadable or holds no image.
    """
    root = Path(image_dir)
    if not root.is_dir():
        raise SfMError(f'{root}: image folder not found')
    try:
        names = sorted(p.relative_to(root).as_posix() for p in root.rglob('*')
                       if p.suffix in IMAGE_EXTENSIONS and p.is_file())
    except OSError as e:
        raise SfMError(f'{root}: cannot read the image folder ({e})') from e
    if not names:
        raise SfMError(f'{root}: no images ({", ".join(IMAGE_EXTENSIONS)}) in the folder')
    return names


def video_frames(video: PathLike, out_dir: PathLike, fps: float = 2.0,
                 overwrite: bool = False) -> Path:
    """
    Write a video's frames at ``fps`` as ``frame-000000.jpg``, ``frame-000001.jpg``, ...

    Frame ``k`` is the first video frame at or after ``k / fps`` seconds (every frame when the
    video has fewer per second). A folder written from the same video at the same rate is
    reused unless ``overwrite``.

    :param video: a video file OpenCV reads.
    :param out_dir: the folder to write (its old ``frame-*.jpg`` are replaced).
    :param fps: frames per second to keep (> 0).
    :param overwrite: decode again even when the folder matches.
    :return: ``out_dir``.
    :raises SfMError: when the video cannot be opened, has no frame rate or no frames.
    """
    video, out = Path(video), Path(out_dir)
    if not fps > 0:
        raise SfMError(f'{video}: --fps must be positive, got {fps}')
    if not video.is_file():
        raise SfMError(f'{video}: video file not found')
    stamp = {'video': str(video.resolve()), 'size': video.stat().st_size, 'fps': float(fps)}
    record = out / 'frames.json'
    if not overwrite and record.is_file() and json.loads(record.read_text()).get('stamp') == stamp:
        logger.info('video frames: reusing %s', out)
        return out
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise SfMError(f'{video}: cannot open the video (not a video OpenCV can decode)')
    rate = cap.get(cv2.CAP_PROP_FPS)
    total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    if not (math.isfinite(rate) and rate > 0):
        cap.release()
        raise SfMError(f'{video}: the video has no frame rate')
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob('frame-*.jpg'):
        old.unlink()
    kept, index = 0, 0
    with tqdm(total=total or None, desc='video frames', unit='frame') as bar:
        while cap.grab():
            if index / rate + 1e-9 >= kept / fps:
                ok, frame = cap.retrieve()
                if not ok:
                    break
                cv2.imwrite(str(out / f'frame-{kept:06d}.jpg'), frame,
                            [cv2.IMWRITE_JPEG_QUALITY, 95])
                kept += 1
            index += 1
            bar.update(1)
    cap.release()
    if kept == 0:
        raise SfMError(f'{video}: no frame could be decoded')
    record.write_text(json.dumps({'stamp': stamp, 'frames': kept, 'video_frames': index,
                                  'video_fps': rate}, indent=1))
    logger.info('video %s: %d of %d frames (%.3g fps of %.3g) -> %s', video, kept, index, fps,
                rate, out)
    return out


def read_positions(path: PathLike) -> Dict[str, np.ndarray]:
    """
    Read ``NAME X Y Z`` lines (COLMAP ``model_aligner`` convention; ``#`` comments).

    The name is everything before the last three tokens (so it may hold spaces).

    :return: name -> ``[3]`` position.
    :raises SfMError: naming ``file:line`` for a malformed line or a repeated name.
    """
    path = Path(path)
    try:
        lines = read_lines(path)
    except DatasetError as e:
        raise SfMError(str(e)) from None
    parser = NumberParser(path)
    out: Dict[str, np.ndarray] = {}
    for i, line in enumerate(lines, 1):
        s = line.strip()
        if not s or s.startswith('#'):
            continue
        tok = s.split()
        if len(tok) < 4:
            raise SfMError(f'{path}:{i}: expected NAME X Y Z, got {s!r}')
        name = ' '.join(tok[:-3])
        if name in out:
            raise SfMError(f'{path}:{i}: image {name!r} is listed twice')
        try:
            out[name] = np.array(parser.numbers(tok[-3:], i, 'coordinate'))
        except DatasetError as e:
            raise SfMError(str(e)) from None
    if not out:
        raise SfMError(f'{path}: no positions (expected NAME X Y Z lines)')
    return out


def _to_pycolmap(sim: Sim3) -> 'pycolmap.Sim3d':
    x = np.asarray(sim.matrix()[:3], dtype=np.float64)
    return pycolmap.Sim3d(x)


def _from_pycolmap(sim: 'pycolmap.Sim3d') -> Sim3:
    return Sim3(float(sim.scale), np.asarray(sim.rotation.matrix()), np.asarray(sim.translation))


def up_rotation(rec: 'pycolmap.Reconstruction') -> Sim3:
    """
    Rotation (about the origin) taking the mean camera up direction to +z.

    A camera's up is its -y axis (OpenCV axes) in the world. When the ups cancel out (no
    consistent up), the identity is returned with a warning.
    """
    ups = [-np.asarray(im.cam_from_world().rotation.matrix())[1] for im in rec.images.values()
           if im.has_pose]
    u = np.mean(ups, axis=0) if ups else np.zeros(3)
    n = float(np.linalg.norm(u))
    if n < 1e-6:
        logger.warning('sfm: the cameras have no common up direction; frame left as SfM made it')
        return Sim3.identity()
    u /= n
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(u, z)
    s, c = float(np.linalg.norm(axis)), float(u @ z)
    if s < 1e-12:
        R = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        k = axis / s
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = np.eye(3) + s * K + (1 - c) * K @ K
    return Sim3(1.0, R, np.zeros(3))


def _extraction_options(conf: SfMConf) -> 'pycolmap.FeatureExtractionOptions':
    o = pycolmap.FeatureExtractionOptions()
    o.num_threads = conf.num_threads
    o.max_image_size = conf.max_image_size
    o.sift.max_num_features = conf.max_num_features
    return o


def _matching_mode(conf: SfMConf, n: int, ordered: bool) -> str:
    if conf.matching != 'auto':
        return conf.matching
    if n <= conf.exhaustive_max_images:
        return 'exhaustive'
    if not ordered:
        logger.warning('sfm: %d images > %d: matching sequentially, so the file names must '
                       'follow the capture order (--matching exhaustive to match every pair)',
                       n, conf.exhaustive_max_images)
    return 'sequential'


@contextlib.contextmanager
def _colmap_log():
    """Silence pycolmap's own (glog) log unless this module logs at DEBUG: ours says it all."""
    before = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 0 if logger.isEnabledFor(logging.DEBUG) else 3
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = before


def _reconstruct(conf: SfMConf, image_dir: Path, names: List[str], raw: Path, db: Path,
                 mode: str) -> Dict[int, 'pycolmap.Reconstruction']:
    """Extract, match and map incrementally into ``db`` and ``raw``; return all models."""
    for p in (db, raw):
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()
    raw.mkdir(parents=True)
    pycolmap.Database.open(str(db)).close()
    mode_cam = pycolmap.CameraMode.SINGLE if conf.single_camera else pycolmap.CameraMode.AUTO
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = conf.camera_model
    pycolmap.import_images(db, image_dir, camera_mode=mode_cam, image_names=names,
                           options=reader)
    extraction = _extraction_options(conf)
    for i in tqdm(range(0, len(names), _EXTRACT_CHUNK), desc='sfm features', unit='chunk'):
        pycolmap.extract_features(db, image_dir, image_names=names[i:i + _EXTRACT_CHUNK],
                                  camera_mode=mode_cam, reader_options=reader,
                                  extraction_options=extraction, device=pycolmap.Device.cpu)
    t = time.perf_counter()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = conf.num_threads
    if mode == 'exhaustive':
        pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
    else:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = conf.sequential_overlap
        pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing,
                                  device=pycolmap.Device.cpu)
    logger.info('sfm: %s matching of %d images took %.1f s', mode, len(names),
                time.perf_counter() - t)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = conf.num_threads
    opts.random_seed = conf.seed
    opts.min_num_matches = conf.min_num_matches
    opts.min_model_size = conf.min_registered
    with tqdm(total=len(names), desc='sfm registered', unit='image') as bar:
        return pycolmap.incremental_mapping(db, image_dir, raw, opts,
                                            initial_image_pair_callback=lambda: bar.update(2),
                                            next_image_callback=lambda: bar.update(1))


def unregistered_reasons(db: Path, names: List[str], models: List['pycolmap.Reconstruction'],
                         best: int, min_num_matches: int) -> Dict[str, str]:
    """
    Why each image is not in model ``best``, read from the database and the other models.

    :return: image name -> reason, for the images not registered in ``models[best]``.
    """
    registered = [{im.name for im in m.images.values() if im.has_pose} for m in models]
    database = pycolmap.Database.open(str(db))
    try:
        ids = {im.name: im.image_id for im in database.read_all_images()}
        keypoints = {i: database.num_keypoints_for_image(i) for i in ids.values()}
        partners: Dict[int, set] = {i: set() for i in ids.values()}
        for pair, geometry in zip(*database.read_two_view_geometries()):
            if geometry.inlier_matches.shape[0] >= min_num_matches:
                a, b = pycolmap.pair_id_to_image_pair(pair)
                partners[a].add(b)
                partners[b].add(a)
    finally:
        database.close()
    in_best = {ids[n] for n in registered[best] if n in ids}
    reasons = {}
    for name in names:
        if name in registered[best]:
            continue
        if name not in ids:
            reasons[name] = 'not read (undecodable, or another size than the shared camera)'
        elif keypoints[ids[name]] < min_num_matches:
            reasons[name] = f'only {keypoints[ids[name]]} SIFT features'
        elif not partners[ids[name]]:
            reasons[name] = f'no verified match (>= {min_num_matches} inliers) with any image'
        elif any(name in r for k, r in enumerate(registered) if k != best):
            k = next(k for k, r in enumerate(registered) if k != best and name in r)
            reasons[name] = f'registered in a separate model of {len(registered[k])} images'
        elif not partners[ids[name]] & in_best:
            reasons[name] = 'matched only to images outside the model'
        else:
            reasons[name] = 'matched, but the mapper could not register it (too few 2D-3D inliers)'
    return reasons


def _align(rec: 'pycolmap.Reconstruction', positions: Dict[str, np.ndarray], path: Path,
           max_error: float) -> Tuple[Sim3, Dict[str, Any]]:
    """Sim(3) aligning ``rec`` to ``positions`` (RANSAC); raises :class:`SfMError` on failure."""
    names = [im.name for im in rec.images.values() if im.has_pose and im.name in positions]
    if len(names) < 3:
        raise SfMError(f'{path}: only {len(names)} of its names are registered images '
                       '(alignment needs 3)')
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = float(max_error)
    ransac.random_seed = 0
    sim = pycolmap.align_reconstruction_to_locations(
        rec, names, np.stack([positions[n] for n in names]), 3, ransac)
    if sim is None:
        raise SfMError(f'{path}: no similarity aligns the reconstruction to these positions '
                       f'within --positions-error {max_error} ({len(names)} common images)')
    sim = _from_pycolmap(sim)
    centres = {im.name: np.asarray(im.projection_center()) for im in rec.images.values()
               if im.name in names}
    err = np.array([np.linalg.norm(sim.apply(centres[n]) - positions[n]) for n in names])
    info = {'positions': str(path.resolve()), 'error': float(max_error), 'common': len(names),
            'inliers': int((err <= max_error).sum()), 'residual_median': float(np.median(err)),
            'residual_max': float(err.max())}
    logger.info('sfm: aligned to %s: %d common images, %d within %.3g, residual median %.3g, '
                'max %.3g, scale %.4g', path, len(names), info['inliers'], max_error,
                info['residual_median'], info['residual_max'], sim.scale)
    return sim, info


def _link_images(image_dir: Path, out: Path) -> None:
    link = out / 'images'
    if link.resolve() == image_dir.resolve():
        return
    if link.is_symlink() or link.is_file():
        link.unlink()
    elif link.is_dir():
        shutil.rmtree(link)
    os.symlink(image_dir.resolve(), link, target_is_directory=True)


def _models(conf: SfMConf, image_dir: Path, names: List[str], out: Path, mode: str,
            overwrite: bool) -> Tuple[List['pycolmap.Reconstruction'], float]:
    """
    Reconstruct the images, or read the models of a previous run on the same inputs.

    :param conf: settings.
    :param image_dir: the images.
    :param names: their names.
    :param out: the output folder (``raw/`` and ``database.db`` in it).
    :param mode: the matching mode.
    :param overwrite: reconstruct even when ``raw/`` matches the inputs.
    :return: the models, by their mapper index, and the seconds the reconstruction took.
    """
    raw, db = out / 'raw', out / 'database.db'
    key = {'conf': asdict(conf), 'images': str(image_dir.resolve()), 'names': names,
           'mode': mode}
    key_file = raw / 'inputs.json'
    t = time.perf_counter()
    done = json.loads(key_file.read_text()) if key_file.is_file() and not overwrite else {}
    if done.get('key') == key:
        logger.info('sfm: reusing %s', raw)
        models = [pycolmap.Reconstruction(str(d)) for d in sorted(raw.iterdir()) if d.is_dir()]
        return models, done['sfm_s']
    logger.info('sfm: %d images in %s, %s matching, %s camera', len(names), image_dir, mode,
                'one shared' if conf.single_camera else 'per-image')
    with _colmap_log():
        found = _reconstruct(conf, image_dir, names, raw, db, mode)
    models = [found[k] for k in sorted(found)]
    sfm_s = time.perf_counter() - t
    key_file.write_text(json.dumps({'key': key, 'sfm_s': sfm_s}))
    return models, sfm_s


def _write_model(rec: 'pycolmap.Reconstruction', image_dir: Path, out: Path,
                 export_dir: Optional[PathLike]) -> None:
    """Write the final model as ``sparse/0`` (binary) beside an ``images`` link, and export it."""
    model = out / 'sparse' / '0'
    if model.parent.exists():
        shutil.rmtree(model.parent)
    model.mkdir(parents=True)
    rec.write_binary(str(model))
    _link_images(image_dir, out)
    if export_dir is not None:
        Path(export_dir).mkdir(parents=True, exist_ok=True)
        rec.write_text(str(export_dir))
        logger.info('sfm: wrote the COLMAP text model to %s', export_dir)


def main(conf: SfMConf, image_dir: PathLike, out_dir: PathLike, ordered: bool = False,
         positions: Optional[PathLike] = None, positions_error: float = 0.5,
         up: Optional[str] = None, export_dir: Optional[PathLike] = None,
         overwrite: bool = False) -> Path:
    """
    Reconstruct the images of a folder and write a COLMAP dataset (see the module docstring).

    :param conf: settings.
    :param image_dir: the images (searched recursively; names are paths relative to it).
    :param out_dir: output folder, a COLMAP dataset root afterwards.
    :param ordered: the names follow the capture order (video frames): sequential matching
        when there are more than ``conf.exhaustive_max_images``, without a warning.
    :param positions: ``NAME X Y Z`` file to align to (metres of the user's frame).
    :param positions_error: RANSAC inlier error of that alignment (its units).
    :param up: ``'auto'`` or ``'none'``; default ``'auto'`` without positions, ``'none'`` with.
    :param export_dir: also write the final model there as COLMAP text.
    :param overwrite: rerun the reconstruction even when ``raw/`` matches the inputs.
    :return: ``out_dir``.
    :raises SfMError: bad input, too few registered images or a failed alignment.
    """
    image_dir, out = Path(image_dir), Path(out_dir)
    up = up if up is not None else ('none' if positions is not None else 'auto')
    if up not in UP:
        raise ValueError(f'up {up!r} is not one of {UP}')
    if positions is not None and up == 'auto':
        raise SfMError(f'{positions}: --up auto would rotate the frame the positions define')
    names = list_images(image_dir)
    targets = read_positions(positions) if positions is not None else None
    logger.info('sfm conf: %s', asdict(conf))
    out.mkdir(parents=True, exist_ok=True)
    db = out / 'database.db'
    mode = _matching_mode(conf, len(names), ordered)
    models, sfm_s = _models(conf, image_dir, names, out, mode, overwrite)
    counts = [m.num_reg_images() for m in models]
    best = int(np.argmax(counts)) if counts else -1
    n_reg = counts[best] if counts else 0
    need = max(conf.min_registered, math.ceil(conf.min_registered_fraction * len(names)))
    reasons = unregistered_reasons(db, names, models, best, conf.min_num_matches) \
        if models else {n: 'no model was reconstructed' for n in names}
    logger.info('sfm: %d of %d images registered (%d models: %s) in %.1f s', n_reg, len(names),
                len(models), counts, sfm_s)
    for name, why in reasons.items():
        logger.info('sfm: %s not registered: %s', name, why)
    if n_reg < need:
        raise SfMError(f'{image_dir}: SfM registered {n_reg} of {len(names)} images, fewer than '
                       f'{need} (see the log for why the others did not)')
    rec = models[best]
    alignment = None
    if targets is not None:
        sim, alignment = _align(rec, targets, Path(positions), positions_error)
    elif up == 'auto':
        sim = up_rotation(rec)
    else:
        sim = Sim3.identity()
    rec.transform(_to_pycolmap(sim))
    _write_model(rec, image_dir, out, export_dir)
    cam = next(iter(rec.cameras.values()))
    summary = {
        'images': str(image_dir.resolve()), 'num_images': len(names), 'num_registered': n_reg,
        'models': counts, 'matching': mode, 'num_points3d': rec.num_points3D(),
        'mean_reprojection_error_px': rec.compute_mean_reprojection_error(),
        'camera': {'model': cam.model.name, 'width': cam.width, 'height': cam.height,
                   'params': [float(p) for p in cam.params], 'shared': conf.single_camera},
        'unregistered': reasons, 'up': up, 'alignment': alignment, 'metric': targets is not None,
        'new_from_sfm': sim.record(), 'sfm_s': sfm_s, 'conf': asdict(conf),
    }
    (out / SUMMARY).write_text(json.dumps(summary, indent=1))
    if targets is None:
        logger.warning("sfm: no --positions: the map is in SfM's arbitrary frame and scale "
                       '(up %s)', up)
    return out


def summary(out_dir: PathLike) -> Dict[str, Any]:
    """Read the ``sfm.json`` summary of a finished run."""
    return json.loads((Path(out_dir) / SUMMARY).read_text())


def map_meta(summary: Dict[str, Any], source: Dict[str, Any]) -> Dict[str, Any]:
    """
    Return the map metadata of an SfM-built map: ``frame`` and ``sfm``.

    :param summary: :func:`summary` of the SfM run.
    :param source: what the images came from, e.g. ``{'video': path, 'fps': 2}``.
    :return: ``{'frame': {description, metric, new_from_sfm, up, alignment}, 'sfm': {...}}``.
    """
    metric = bool(summary['metric'])
    where = summary['alignment']['positions'] if metric else ''
    frame = {
        'description': (f'metric, aligned to the positions in {where}' if metric else
                        'arbitrary SfM frame and scale (no --positions); up ' + summary['up']),
        'metric': metric, 'new_from_sfm': summary['new_from_sfm'], 'up': summary['up'],
        'alignment': summary['alignment'],
    }
    keys = ('num_images', 'num_registered', 'models', 'matching', 'num_points3d',
            'mean_reprojection_error_px', 'camera', 'unregistered', 'sfm_s')
    return {'frame': frame, 'sfm': dict(source, **{k: summary[k] for k in keys})}


def _parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description='SfM (pycolmap) of an image folder.')
    p.add_argument('--images', type=Path, required=True)
    p.add_argument('--out', type=Path, required=True)
    p.add_argument('--positions', type=Path, default=None)
    p.add_argument('--positions-error', type=float, default=0.5)
    p.add_argument('--up', choices=UP, default=None)
    p.add_argument('--matching', choices=MATCHING, default='auto')
    p.add_argument('--export-sfm', type=Path, default=None)
    p.add_argument('--overwrite', action='store_true')
    return p.parse_args(argv)


if __name__ == '__main__':
    logging.basicConfig(level=logging.INFO)
    a = _parse_args()
    main(SfMConf(matching=a.matching), a.images, a.out, positions=a.positions,
         positions_error=a.positions_error, up=a.up, export_dir=a.export_sfm,
         overwrite=a.overwrite)
