# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Mapping stage 2: initial points of the field, each with an initial feature.

Sources, in order of preference (``conf.source = 'auto'``):

1. ``'sfm'``: the dataset's SfM points (``Dataset.points3d``), when it has some.
2. ``'depth'``: back-projected depth images of the training frames (every ``depth_frame_step``
   th frame, every ``depth_pixel_step`` th pixel), with the depth camera's intrinsics when the
   depth is not registered to colour (7-Scenes) and its extrinsic ``Frame.T_color_depth`` when
   it is a separate camera (a robot bag's depth sensor).
3. ``'triangulate'``: SIFT matches between neighbouring posed training images, filtered by the
   epipolar geometry of the known poses, triangulated (``cv2.triangulatePoints``) and kept when
   in front of both cameras, reprojecting within ``reproj_px`` and with a triangulation angle of
   at least ``min_angle_deg`` (Strecha has poses but no points).

Every raw point carries the descriptor sampled at its projection in a training view (its
source view for depth and triangulation; the mean over up to 8 views it projects into for SfM
points). The cloud is voxel-downsampled (positions and descriptors averaged per voxel) with the
smallest voxel that leaves at most ``max_points``. Output: ``init_points.safetensors`` with
``means`` [N, 3] and ``features`` [N, D] (float32, unit rows) and metadata ``source``.
"""

import argparse
from dataclasses import dataclass
import logging
from pathlib import Path
import time
from typing import List, Optional, Tuple, Union

import cv2
import numpy as np
from safetensors.torch import load_file, save_file
import torch
from tqdm import tqdm

from ._stage import as_dataset, reuse_output
from .descriptors import DescriptorCache, sample_descriptors
from ..camera import Camera
from ..datasets import Dataset, Frame, read_depth, read_image
from ..geometry import camera_center, invert_pose

logger = logging.getLogger(__name__)

PathLike = Union[str, Path]
SOURCES = ('auto', 'sfm', 'depth', 'triangulate')


@dataclass
class InitConf:
    """
    Initial point cloud.

    :param source: ``'auto'``, ``'sfm'``, ``'depth'`` or ``'triangulate'`` (see module doc).
    :param max_points: cap after voxel downsampling.
    :param depth_frame_step: use every n-th training frame's depth.
    :param depth_pixel_step: use every n-th depth pixel along each axis.
    :param max_depth: ignore depth beyond this (metres).
    :param sift_features: SIFT keypoints per image for triangulation.
    :param sift_contrast: SIFT contrast threshold (OpenCV's default 0.04 left only ~5k
        points on Strecha fountain-P11; 0.01 gives ~16k).
    :param neighbours: views each view is matched with (nearest camera centres).
    :param max_view_angle_deg: skip pairs whose optical axes differ by more than this.
    :param epipolar_px: epipolar distance threshold (pixels).
    :param reproj_px: reprojection error threshold (pixels).
    :param min_angle_deg: minimum triangulation angle.
    :param seed: random seed (subsampling).
    """

    source: str = 'auto'
    max_points: int = 40000
    depth_frame_step: int = 10
    depth_pixel_step: int = 4
    max_depth: float = 8.0
    sift_features: int = 8000
    sift_contrast: float = 0.01
    neighbours: int = 4
    max_view_angle_deg: float = 60.0
    epipolar_px: float = 2.0
    reproj_px: float = 2.0
    min_angle_deg: float = 2.0
    seed: int = 0

    def __post_init__(self):
        if self.source not in SOURCES:
            raise ValueError(f'init source {self.source!r} is not one of {SOURCES}')
        if self.max_points < 1:
            raise ValueError('max_points must be positive')


def voxel_downsample(points: np.ndarray, feats: np.ndarray,
                     max_points: int) -> Tuple[np.ndarray, np.ndarray, float]:
    """
    Average points and features per voxel, with the smallest voxel leaving <= max_points.

    :param points: ``[N, 3]``.
    :param feats: ``[N, D]``.
    :param max_points: cap.
    :return: ``(points [M, 3], unit features [M, D], voxel size (0 if none was needed))``.
    """
    if len(points) <= max_points:
        return points, _normalize(feats), 0.0
    lo = points.min(0)
    extent = float(np.max(points.max(0) - lo))
    voxel = extent / max(np.cbrt(max_points), 1.0) / 4.0
    while True:
        keys = np.floor((points - lo) / voxel).astype(np.int64)
        _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        if len(counts) <= max_points:
            break
        voxel *= 1.15
    inv = inv.reshape(-1)
    m = len(counts)
    p = np.zeros((m, 3))
    np.add.at(p, inv, points)
    f = np.zeros((m, feats.shape[1]), dtype=np.float64)
    np.add.at(f, inv, feats)
    return p / counts[:, None], _normalize(f), voxel


def _normalize(f: np.ndarray) -> np.ndarray:
    return (f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def _project(cam: Camera, T_cw: np.ndarray, X: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    Xc = X @ T_cw[:3, :3].T + T_cw[:3, 3]
    uv, valid = cam.project(Xc)
    valid &= (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    return uv, valid


def _sample(cache: DescriptorCache, frame: Frame, X: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    cam = cache.grid_camera(frame)
    uv, valid = _project(cam, frame.T_cw, X)
    feats = np.zeros((len(X), int(cache.backbone['dim'])), dtype=np.float32)
    if valid.any():
        desc = cache.load(frame.name)
        feats[valid] = sample_descriptors(desc, torch.from_numpy(uv[valid])).numpy()
    return feats, valid


def from_sfm(points: np.ndarray, frames: List[Frame], cache: DescriptorCache,
             seed: int = 0, views_per_point: int = 8) -> Tuple[np.ndarray, np.ndarray]:
    """Attach to SfM points the mean descriptor over (up to) ``views_per_point`` views."""
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(frames))
    acc = np.zeros((len(points), int(cache.backbone['dim'])))
    cnt = np.zeros(len(points), dtype=np.int64)
    for i in tqdm(order, desc='init sfm features', unit='view', disable=len(frames) < 20):
        need = cnt < views_per_point
        if not need.any():
            break
        idx = np.nonzero(need)[0]
        f, valid = _sample(cache, frames[i], points[idx])
        acc[idx[valid]] += f[valid]
        cnt[idx[valid]] += 1
    keep = cnt > 0
    return points[keep], acc[keep]


def from_depth(frames: List[Frame], cache: DescriptorCache,
               conf: InitConf) -> Tuple[np.ndarray, np.ndarray]:
    """Back-projected depth of every ``depth_frame_step``-th frame with sampled descriptors."""
    pts, feats = [], []
    sel = frames[::max(1, conf.depth_frame_step)]
    for frame in tqdm(sel, desc='init depth', unit='view', disable=len(sel) < 20):
        depth = read_depth(frame)
        if depth is None:
            continue
        dcam = frame.depth_camera or frame.camera
        if (depth.shape[1], depth.shape[0]) != dcam.size:
            dcam = dcam.scaled(depth.shape[1], depth.shape[0])
        s = max(1, conf.depth_pixel_step)
        d = depth[s // 2::s, s // 2::s]
        ii, jj = np.nonzero((d > 0) & (d < conf.max_depth))
        if len(ii) == 0:
            continue
        uv = np.stack([jj * s + s // 2 + 0.5, ii * s + s // 2 + 0.5], 1)
        Xc = dcam.unproject(uv, d[ii, jj])
        T_wc = invert_pose(frame.T_cw)
        if frame.T_color_depth is not None:     # a depth camera apart from the colour one
            T_wc = T_wc @ frame.T_color_depth
        Xw = Xc @ T_wc[:3, :3].T + T_wc[:3, 3]
        f, valid = _sample(cache, frame, Xw)
        pts.append(Xw[valid])
        feats.append(f[valid])
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, int(cache.backbone['dim'])))
    return np.concatenate(pts), np.concatenate(feats)


def _sift(frame: Frame, n: int, contrast: float) -> Tuple[np.ndarray, np.ndarray, Camera]:
    image = frame.camera.undistort_image(read_image(frame.image_path))
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    sift = cv2.SIFT_create(nfeatures=n, contrastThreshold=contrast)
    kps, desc = sift.detectAndCompute(gray, None)
    # OpenCV keypoints put pixel centres at integers; K uses +0.5 (docs/conventions.md).
    uv = np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2) + 0.5
    return uv, desc, frame.camera.undistorted()


def _pairs(frames: List[Frame], k: int, max_angle: float) -> List[Tuple[int, int]]:
    centres = np.stack([camera_center(f.T_cw) for f in frames])
    axes = np.stack([f.T_cw[2, :3] for f in frames])
    pairs = set()
    for i in range(len(frames)):
        d = np.linalg.norm(centres - centres[i], axis=1)
        cos = np.clip(axes @ axes[i], -1, 1)
        ok = np.degrees(np.arccos(cos)) <= max_angle
        ok[i] = False
        cand = [j for j in np.argsort(d) if ok[j]][:k]
        pairs.update((min(i, j), max(i, j)) for j in cand)
    return sorted(pairs)


def triangulate(frames: List[Frame], cache: DescriptorCache,
                conf: InitConf) -> Tuple[np.ndarray, np.ndarray]:
    """SIFT + known poses triangulation across neighbouring views (see module doc)."""
    feats = [_sift(f, conf.sift_features, conf.sift_contrast) for f in
             tqdm(frames, desc='init sift', unit='img', disable=len(frames) < 20)]
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    pts, src = [], []
    pairs = _pairs(frames, conf.neighbours, conf.max_view_angle_deg)
    for i, j in tqdm(pairs, desc='init triangulate', unit='pair', disable=len(pairs) < 20):
        (uv1, d1, c1), (uv2, d2, c2) = feats[i], feats[j]
        if d1 is None or d2 is None or len(d1) < 8 or len(d2) < 8:
            continue
        knn = matcher.knnMatch(d1, d2, k=2)
        m = np.array([[a.queryIdx, a.trainIdx] for a, b in (p for p in knn if len(p) == 2)
                      if a.distance < 0.8 * b.distance]).reshape(-1, 2)
        if len(m) < 8:
            continue
        x1, x2 = uv1[m[:, 0]], uv2[m[:, 1]]
        T1, T2 = frames[i].T_cw, frames[j].T_cw
        T21 = T2 @ invert_pose(T1)
        t = T21[:3, 3]
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        Fm = np.linalg.inv(c2.K).T @ tx @ T21[:3, :3] @ np.linalg.inv(c1.K)
        h1 = np.concatenate([x1, np.ones((len(x1), 1))], 1)
        h2 = np.concatenate([x2, np.ones((len(x2), 1))], 1)
        l2 = h1 @ Fm.T
        dist = np.abs(np.sum(l2 * h2, 1)) / np.maximum(np.linalg.norm(l2[:, :2], axis=1), 1e-12)
        ok = dist < conf.epipolar_px
        if ok.sum() < 8:
            continue
        x1, x2 = x1[ok], x2[ok]
        P1, P2 = c1.K @ T1[:3], c2.K @ T2[:3]
        Xh = cv2.triangulatePoints(P1, P2, x1.T, x2.T)
        X = (Xh[:3] / np.where(np.abs(Xh[3]) < 1e-12, 1e-12, Xh[3])).T
        good = np.ones(len(X), dtype=bool)
        for T, c, x in ((T1, c1, x1), (T2, c2, x2)):
            Xc = X @ T[:3, :3].T + T[:3, 3]
            uv, valid = c.project(Xc)
            good &= valid & (np.linalg.norm(uv - x, axis=1) < conf.reproj_px)
        r1 = X - camera_center(T1)
        r2 = X - camera_center(T2)
        cosang = np.sum(r1 * r2, 1) / np.maximum(
            np.linalg.norm(r1, axis=1) * np.linalg.norm(r2, axis=1), 1e-12)
        good &= cosang < np.cos(np.radians(conf.min_angle_deg))
        pts.append(X[good])
        src.append(np.full(int(good.sum()), i))
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, int(cache.backbone['dim'])))
    X = np.concatenate(pts)
    src = np.concatenate(src)
    F = np.zeros((len(X), int(cache.backbone['dim'])), dtype=np.float32)
    keep = np.zeros(len(X), dtype=bool)
    for i in np.unique(src):
        sel = np.nonzero(src == i)[0]
        f, valid = _sample(cache, frames[i], X[sel])
        F[sel[valid]] = f[valid]
        keep[sel[valid]] = True
    logger.info('triangulated %d points from %d pairs', int(keep.sum()), len(pairs))
    return X[keep], F[keep]


def choose_source(conf: InitConf, ds: Dataset) -> str:
    """Source used for a dataset (``conf.source`` unless ``'auto'``)."""
    if conf.source != 'auto':
        return conf.source
    if ds.points3d is not None and len(ds.points3d) >= 100:
        return 'sfm'
    if any(f.depth_path is not None for f in ds.split('train')):
        return 'depth'
    return 'triangulate'


def main(conf: InitConf, dataset: Union[Dataset, PathLike], descriptors: PathLike,
         export_dir: PathLike, overwrite: bool = False) -> Path:
    """
    Build the initial point cloud with features.

    :param conf: settings.
    :param dataset: a dataset or its path.
    :param descriptors: descriptor cache directory (stage 1).
    :param export_dir: output directory.
    :param overwrite: recompute an existing output.
    :return: path of ``init_points.safetensors``.
    """
    out = Path(export_dir) / 'init_points.safetensors'
    if reuse_output(logger, 'init_points', conf, out, overwrite):
        return out
    ds = as_dataset(dataset)
    cache = DescriptorCache(descriptors)
    frames = ds.split('train')
    if not frames:
        raise ValueError(f'{ds.root}: no training frames to map')
    t0 = time.perf_counter()
    source = choose_source(conf, ds)
    if source == 'sfm':
        if ds.points3d is None or not len(ds.points3d):
            raise ValueError(f'{ds.root}: init source sfm but the dataset has no SfM points')
        pts, feats = from_sfm(np.asarray(ds.points3d, dtype=np.float64), frames, cache,
                              conf.seed)
    elif source == 'depth':
        pts, feats = from_depth(frames, cache, conf)
    else:
        pts, feats = triangulate(frames, cache, conf)
    n_raw = len(pts)
    if n_raw < 10:
        raise ValueError(f'{ds.root}: initialisation from {source} gave only {n_raw} points')
    pts, feats, voxel = voxel_downsample(pts, feats, conf.max_points)
    Path(export_dir).mkdir(parents=True, exist_ok=True)
    save_file({'means': torch.from_numpy(pts.astype(np.float32)),
               'features': torch.from_numpy(feats)}, str(out),
              metadata={'source': source, 'raw_points': str(n_raw), 'voxel': str(voxel)})
    logger.info('init_points: %s gave %d raw points, %d after voxel %.4f m, %.1f s -> %s',
                source, n_raw, len(pts), voxel, time.perf_counter() - t0, out)
    return out


def load(path: PathLike) -> Tuple[torch.Tensor, torch.Tensor]:
    """``(means [N, 3], features [N, D])`` of an ``init_points.safetensors`` file."""
    t = load_file(str(path))
    return t['means'], t['features']


def _parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description='Initial points of a LiteLoc field.')
    p.add_argument('--dataset', type=Path, required=True)
    p.add_argument('--descriptors', type=Path, required=True)
    p.add_argument('--export_dir', type=Path, required=True)
    p.add_argument('--source', default='auto', choices=SOURCES)
    p.add_argument('--max_points', type=int, default=InitConf.max_points)
    p.add_argument('--overwrite', action='store_true')
    return p.parse_args(argv)


if __name__ == '__main__':
    logging.basicConfig(level=logging.INFO)
    a = _parse_args()
    main(InitConf(source=a.source, max_points=a.max_points), a.dataset, a.descriptors,
         a.export_dir, overwrite=a.overwrite)
