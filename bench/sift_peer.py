# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
A classical structure-based SIFT localizer: the peer LiteLoc is benchmarked against.

Mapping (:func:`build`), from posed training images:

1. SIFT (OpenCV, up to ``max_keypoints`` per image) on the full-resolution grey image,
   matched as RootSIFT with Lowe's ratio test and a mutual check, exhaustively among few
   images or else with each image's ``num_neighbors`` nearest training cameras (centre
   distance among cameras whose optical axes differ by less than 60 degrees).
2. Geometric verification with the KNOWN poses: Sampson distance to the epipolar geometry of
   the ground-truth relative pose below ``epipolar_px``.
3. Tracks by union-find, triangulated with the known poses by pycolmap's LO-RANSAC multi-view
   triangulation (``estimate_triangulation``, reprojection error below ``reproj_px``); points
   need 2 inlier images and a triangulation angle of at least ``min_angle_deg``.
4. Retrieval without ground truth: a VLAD descriptor per image over a ``vlad_words`` RootSIFT
   codebook (faiss K-means), cosine similarity.

Localization (:meth:`SiftMap.localize`): SIFT on the query, the ``top_k`` most similar training
images by VLAD, ratio-test matches to their triangulated keypoints, 2D-3D correspondences into
:func:`liteloc_ros.localization.pnp.estimate_pose`.

The map (3D points, per image the triangulated keypoints' uint8 SIFT descriptors, pixel
positions and point ids, the VLAD codebook and image descriptors) is one ``.npz`` file;
:meth:`SiftMap.size_bytes` is its size on disk.

OpenCV places pixel centres at integers; keypoints are shifted by +0.5 into the project's
convention (``docs/conventions.md``) as soon as they are detected.

Quick check: ``python bench/sift_peer.py DATASET [--map-every 5] [--queries 10]`` prints JSON
with per-query errors and times, medians and the map size.
"""

import argparse
import json
import logging
from pathlib import Path
import platform
import time
from typing import Any, List, NamedTuple, Sequence, Tuple

import cv2
import faiss
from liteloc_ros.camera import Camera
from liteloc_ros.datasets import load_dataset, read_image
from liteloc_ros.geometry import camera_center, pose_error, recall, skew
from liteloc_ros.localization.pnp import estimate_pose
import numpy as np

logger = logging.getLogger(__name__)


class PosedImage(NamedTuple):
    """A training image: ``(name, image_path, camera, T_cw)``."""

    name: str
    image_path: Path
    camera: Camera
    T_cw: np.ndarray


def _posed(frame: Any) -> PosedImage:
    """Accept a ``(name, image_path, Camera, T_cw)`` tuple or a ``datasets.Frame``."""
    if hasattr(frame, 'image_path'):
        return PosedImage(frame.name, Path(frame.image_path), frame.camera, frame.T_cw)
    name, path, camera, T_cw = frame
    return PosedImage(name, Path(path), camera, np.asarray(T_cw, dtype=np.float64))


def _gray(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def extract_sift(gray: np.ndarray, max_keypoints: int) -> Tuple[np.ndarray, np.ndarray]:
    """
    SIFT keypoints and descriptors.

    :param gray: uint8 ``[H, W]`` image.
    :param max_keypoints: most keypoints kept (strongest first).
    :return: ``(uv [K, 2] float64 pixels, +0.5 convention, descriptors [K, 128] uint8)``.
    """
    sift = cv2.SIFT_create(nfeatures=max_keypoints)
    kps, desc = sift.detectAndCompute(gray, None)
    if desc is None:
        return np.zeros((0, 2)), np.zeros((0, 128), np.uint8)
    uv = np.array([k.pt for k in kps], dtype=np.float64) + 0.5   # OpenCV centres -> ours
    return uv, np.clip(np.round(desc), 0, 255).astype(np.uint8)


def root_sift(desc: np.ndarray) -> np.ndarray:
    """RootSIFT: L1-normalise, square root (Arandjelovic and Zisserman, 2012); float32."""
    d = desc.astype(np.float32)
    d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-6)
    return np.sqrt(d)


def match_ratio(d1: np.ndarray, d2: np.ndarray, ratio: float = 0.8,
                mutual: bool = True) -> np.ndarray:
    """
    Nearest-neighbour matches of RootSIFT descriptors with Lowe's ratio test.

    :return: ``[M, 2]`` int index pairs into ``d1`` and ``d2``.
    """
    if len(d1) < 2 or len(d2) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    sim = d1 @ d2.T
    # squared distance of unit vectors: 2 - 2 sim
    top2 = np.argpartition(-sim, 1, axis=1)[:, :2]
    s = np.take_along_axis(sim, top2, axis=1)
    order = np.argsort(-s, axis=1)
    top2 = np.take_along_axis(top2, order, axis=1)
    s = np.take_along_axis(s, order, axis=1)
    dist = np.sqrt(np.maximum(2.0 - 2.0 * s, 0.0))
    keep = dist[:, 0] < ratio * dist[:, 1]
    i = np.flatnonzero(keep)
    j = top2[keep, 0]
    if mutual:
        back = np.argmax(sim[:, j], axis=0)
        ok = back == i
        i, j = i[ok], j[ok]
    return np.stack([i, j], axis=1)


def _normalised(uv: np.ndarray, camera: Camera) -> np.ndarray:
    return camera.unproject(uv)[:, :2]


def sampson_px(x1: np.ndarray, x2: np.ndarray, T1: np.ndarray, T2: np.ndarray,
               f: float) -> np.ndarray:
    """Sampson distance (pixels, via focal ``f``) of normalised matches to the known poses."""
    T21 = T2 @ np.linalg.inv(T1)
    E = skew(T21[:3, 3]) @ T21[:3, :3]
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], 1)
    h2 = np.concatenate([x2, np.ones((len(x2), 1))], 1)
    Ex1 = h1 @ E.T
    Etx2 = h2 @ E
    num = np.sum(h2 * Ex1, axis=1) ** 2
    den = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-18)) * f


def select_pairs(poses: Sequence[np.ndarray], num_neighbors: int) -> List[Tuple[int, int]]:
    """Image pairs to match: all when few, else each camera's nearest co-oriented cameras."""
    n = len(poses)
    if n <= num_neighbors + 1:
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    centres = np.stack([camera_center(T) for T in poses])
    axes = np.stack([T[2, :3] for T in poses])         # optical axis in the world frame
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    dist[axes @ axes.T < np.cos(np.radians(60.0))] = np.inf
    np.fill_diagonal(dist, np.inf)
    pairs = set()
    for i in range(n):
        for j in np.argsort(dist[i])[:num_neighbors]:
            if np.isfinite(dist[i, j]):
                pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def _union_find_tracks(num_nodes: int, edges: np.ndarray) -> np.ndarray:
    """Connected-component label of each node given ``[E, 2]`` edges."""
    parent = np.arange(num_nodes)

    def find(a):
        root = a
        while parent[root] != root:
            root = parent[root]
        while parent[a] != root:
            parent[a], a = root, parent[a]
        return root

    for a, b in edges:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    return np.array([find(a) for a in range(num_nodes)])


def vlad(desc_rs: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """Intra- and L2-normalised VLAD of RootSIFT descriptors (float32 ``[k * 128]``)."""
    k = len(centroids)
    v = np.zeros((k, desc_rs.shape[1]), np.float32)
    if len(desc_rs):
        a = np.argmin(((desc_rs[:, None] - centroids[None]) ** 2).sum(-1), axis=1)
        np.add.at(v, a, desc_rs - centroids[a])
    v = np.sign(v) * np.sqrt(np.abs(v))
    v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
    v = v.reshape(-1)
    return v / max(float(np.linalg.norm(v)), 1e-12)


class SiftMap:
    """
    A triangulated SIFT map, stored as ``map.npz`` in its work directory.

    :param path: the ``.npz`` file.
    :param data: its arrays (see :func:`build`).
    :param config: localization settings: ``top_k``, ``ratio``, ``max_keypoints``,
        ``pnp_threshold_px``, ``min_inliers``.
    """

    def __init__(self, path: Path, data: dict, **config: Any):
        self.path = Path(path)
        self.points3d = data['points3d'].astype(np.float64)
        self.centroids = data['centroids'].astype(np.float32)
        self.global_desc = data['global_desc'].astype(np.float32)
        offsets = data['offsets']
        self.image_kp_uv = [data['kp_uv'][a:b] for a, b in zip(offsets[:-1], offsets[1:])]
        self.image_kp_desc = [root_sift(data['kp_desc'][a:b])
                              for a, b in zip(offsets[:-1], offsets[1:])]
        self.image_kp_point = [data['kp_point'][a:b] for a, b in zip(offsets[:-1], offsets[1:])]
        self.names = [str(n) for n in data['names']]
        self.config = {'top_k': 5, 'ratio': 0.8, 'max_keypoints': 4000,
                       'pnp_threshold_px': 8.0, 'min_inliers': 20}
        unknown = set(config) - set(self.config)
        if unknown:
            raise ValueError(f'unknown SiftMap settings {sorted(unknown)}')
        self.config.update(config)

    @classmethod
    def load(cls, path: Path, **config: Any) -> 'SiftMap':
        """Open a map file written by :func:`build`."""
        with np.load(path, allow_pickle=False) as data:
            return cls(path, dict(data), **config)

    def size_bytes(self) -> int:
        """Size of the map file on disk."""
        return self.path.stat().st_size

    def size_breakdown(self) -> dict:
        """Bytes of each stored array (uncompressed), by array name."""
        with np.load(self.path, allow_pickle=False) as data:
            return {k: int(data[k].nbytes) for k in data.files}

    def matches(self, image: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """
        Match a query to its ``top_k`` retrieved images and lift through their points.

        :param image: RGB ``[H, W, 3]`` or grey ``[H, W]`` uint8 image.
        :return: ``(p2d [M, 2] pixels, p3d [M, 3] world points)``, pooled over the images.
        """
        cfg = self.config
        uv, desc = extract_sift(_gray(image), cfg['max_keypoints'])
        d = root_sift(desc)
        scores = self.global_desc @ vlad(d, self.centroids)
        p2d, p3d = [np.zeros((0, 2))], [np.zeros((0, 3))]
        for i in np.argsort(-scores)[:cfg['top_k']]:
            m = match_ratio(d, self.image_kp_desc[i], cfg['ratio'], mutual=True)
            p2d.append(uv[m[:, 0]])
            p3d.append(self.points3d[self.image_kp_point[i][m[:, 1]]])
        return np.concatenate(p2d), np.concatenate(p3d)

    def localize(self, image: np.ndarray, camera: Camera) -> Tuple[bool, np.ndarray, float]:
        """
        Localize a query image.

        :param image: RGB ``[H, W, 3]`` or grey ``[H, W]`` uint8 image.
        :param camera: its intrinsics.
        :return: ``(success, T_cw or None, seconds)``.
        """
        t0 = time.perf_counter()
        cfg = self.config
        p2d, p3d = self.matches(image)
        res = estimate_pose(p2d, p3d, camera, threshold_px=cfg['pnp_threshold_px'],
                            min_inliers=cfg['min_inliers'])
        seconds = time.perf_counter() - t0
        logger.debug('query: %d 2D-3D, %d inliers, %.3f s', len(p2d), res.num_inliers,
                     seconds)
        return res.success, res.T_cw, seconds


def build(frames: Sequence[Any], work_dir: Path, *, max_keypoints: int = 4000,
          num_neighbors: int = 8, ratio: float = 0.8, epipolar_px: float = 4.0,
          reproj_px: float = 4.0, min_angle_deg: float = 1.5, vlad_words: int = 32,
          seed: int = 0) -> SiftMap:
    """
    Build a SIFT map from posed training images.

    :param frames: ``(name, image_path, Camera, T_cw)`` tuples or ``datasets.Frame`` objects.
    :param work_dir: directory for ``map.npz`` (created).
    :param max_keypoints: SIFT keypoints per image.
    :param num_neighbors: matched neighbours per image (all pairs when there are few images).
    :param ratio: Lowe's ratio.
    :param epipolar_px: Sampson-distance threshold against the known relative pose.
    :param reproj_px: largest reprojection error of a kept observation.
    :param min_angle_deg: smallest triangulation angle of a kept point.
    :param vlad_words: VLAD codebook size.
    :param seed: K-means seed.
    :return: the map, also written to ``work_dir / 'map.npz'``.
    """
    t0 = time.perf_counter()
    images = [_posed(f) for f in frames]
    if len(images) < 2:
        raise ValueError('a SIFT map needs at least two training images')
    poses = [im.T_cw for im in images]
    uvs, descs, rs = [], [], []
    for im in images:
        uv, desc = extract_sift(_gray(read_image(im.image_path)), max_keypoints)
        uvs.append(uv)
        descs.append(desc)
        rs.append(root_sift(desc))
    xns = [_normalised(uv, im.camera) for uv, im in zip(uvs, images)]
    offsets = np.concatenate([[0], np.cumsum([len(u) for u in uvs])])
    t_extract = time.perf_counter() - t0

    edges = []
    pairs = select_pairs(poses, num_neighbors)
    for i, j in pairs:
        m = match_ratio(rs[i], rs[j], ratio)
        if not len(m):
            continue
        f = 0.5 * (images[i].camera.K[0, 0] + images[j].camera.K[0, 0])
        err = sampson_px(xns[i][m[:, 0]], xns[j][m[:, 1]], poses[i], poses[j], f)
        m = m[err < epipolar_px]
        edges.append(np.stack([offsets[i] + m[:, 0], offsets[j] + m[:, 1]], 1))
    edges = np.concatenate(edges) if edges else np.zeros((0, 2), np.int64)
    t_match = time.perf_counter() - t0 - t_extract

    labels = _union_find_tracks(int(offsets[-1]), edges)
    node_img = np.repeat(np.arange(len(images)), np.diff(offsets))
    node_kp = np.arange(offsets[-1]) - offsets[node_img]
    used = np.zeros(int(offsets[-1]), bool)
    used[edges.reshape(-1)] = True
    nodes = np.flatnonzero(used)
    order = nodes[np.argsort(labels[nodes], kind='stable')]
    _, starts = np.unique(labels[order], return_index=True)
    tracks = np.split(order, starts[1:])
    points, kept_tracks = _triangulate_and_filter(tracks, node_img, node_kp, uvs, images,
                                                  reproj_px, min_angle_deg)

    kp_uv, kp_desc, kp_point, new_offsets = [], [], [], [0]
    per_image = [[] for _ in images]
    for pid, track in enumerate(kept_tracks):
        for node in track:
            per_image[node_img[node]].append((node_kp[node], pid))
    for i, entries in enumerate(per_image):
        entries = np.array(entries, dtype=np.int64).reshape(-1, 2)
        kp_uv.append(uvs[i][entries[:, 0]].astype(np.float32))
        kp_desc.append(descs[i][entries[:, 0]])
        kp_point.append(entries[:, 1].astype(np.int32))
        new_offsets.append(new_offsets[-1] + len(entries))

    all_rs = np.concatenate(rs)
    rng = np.random.default_rng(seed)
    sample = all_rs[rng.choice(len(all_rs), min(len(all_rs), 50000), replace=False)]
    km = faiss.Kmeans(128, vlad_words, niter=20, seed=seed, verbose=False)
    km.train(np.ascontiguousarray(sample))
    global_desc = np.stack([vlad(r, km.centroids) for r in rs]).astype(np.float16)

    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    path = work_dir / 'map.npz'
    data = {'points3d': points.astype(np.float32), 'centroids': km.centroids.astype(np.float32),
            'global_desc': global_desc, 'offsets': np.array(new_offsets, dtype=np.int64),
            'kp_uv': np.concatenate(kp_uv), 'kp_desc': np.concatenate(kp_desc),
            'kp_point': np.concatenate(kp_point), 'names': np.array([im.name for im in images])}
    np.savez(path, **data)
    logger.info('SIFT map: %d images, %d pairs, %d matches, %d points, %d observations; '
                'extract %.1f s, match %.1f s, total %.1f s', len(images), len(pairs),
                len(edges), len(points), new_offsets[-1], t_extract, t_match,
                time.perf_counter() - t0)
    return SiftMap(path, data)


def _triangulate_and_filter(tracks, node_img, node_kp, uvs, images, reproj_px, min_angle_deg):
    """
    Triangulate every track with pycolmap's LO-RANSAC multi-view triangulation.

    Poses are the known ones; an observation is an inlier below ``reproj_px`` reprojection
    error, a point needs two inlier images and a triangulation angle of ``min_angle_deg``, and
    an image keeps its best-reprojecting inlier observation of the point.
    """
    import pycolmap
    opts = pycolmap.EstimateTriangulationOptions()
    opts.residual_type = pycolmap.TriangulationResidualType.REPROJECTION_ERROR
    opts.ransac.max_error = float(reproj_px)
    opts.ransac.random_seed = 0
    opts.min_tri_angle = float(np.radians(min_angle_deg))
    rigs = [pycolmap.Rigid3d(pycolmap.Rotation3d(im.T_cw[:3, :3]), im.T_cw[:3, 3])
            for im in images]
    cams = [pycolmap.Camera(model='PINHOLE', width=im.camera.width, height=im.camera.height,
                            params=[im.camera.K[0, 0], im.camera.K[1, 1], im.camera.K[0, 2],
                                    im.camera.K[1, 2]]) for im in images]
    points, kept = [], []
    for t in tracks:
        img = node_img[t]
        if len(np.unique(img)) < 2:
            continue
        uv = np.stack([uvs[i][k] for i, k in zip(img, node_kp[t])]).astype(np.float64)
        res = pycolmap.estimate_triangulation(uv, [rigs[i] for i in img], [cams[i] for i in img],
                                              opts)
        if res is None:
            continue
        X, inl = res['xyz'], np.asarray(res['inliers'], bool)
        T = np.stack([images[i].T_cw for i in img])
        Xc = np.einsum('lij,j->li', T[:, :3, :3], X) + T[:, :3, 3]
        K = np.stack([images[i].camera.K for i in img])
        with np.errstate(divide='ignore', invalid='ignore'):
            proj = np.einsum('lij,lj->li', K, Xc)
            err = np.linalg.norm(proj[:, :2] / proj[:, 2:] - uv, axis=1)
        keep = [c[np.argmin(err[c])] for i in np.unique(img[inl])
                for c in [np.flatnonzero(inl & (img == i))]]
        if len(keep) >= 2:
            points.append(X)
            kept.append(t[np.array(keep, dtype=np.int64)])
    return np.array(points).reshape(-1, 3), kept


def main():
    parser = argparse.ArgumentParser(description='SIFT structure-based localization peer.')
    parser.add_argument('dataset', type=Path)
    parser.add_argument('--work-dir', type=Path, default=Path('/tmp/sift_peer'))
    parser.add_argument('--map-every', type=int, default=1, help='use every n-th train frame')
    parser.add_argument('--queries', type=int, default=10, help='test frames, evenly spaced')
    parser.add_argument('--top-k', type=int, default=5)
    parser.add_argument('--pnp-threshold', type=float, default=8.0)
    parser.add_argument('--verbose', action='store_true')
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)

    ds = load_dataset(args.dataset)
    train = ds.split('train')[::args.map_every]
    test = ds.split('test')
    test = [test[i] for i in np.unique(np.linspace(0, len(test) - 1, args.queries).astype(int))]
    t0 = time.perf_counter()
    smap = build(train, args.work_dir)
    build_s = time.perf_counter() - t0
    smap.config.update(top_k=args.top_k, pnp_threshold_px=args.pnp_threshold)
    rows, t_err, r_err = [], [], []
    for f in test:
        ok, T_cw, sec = smap.localize(read_image(f.image_path), f.camera)
        dt, dr = pose_error(T_cw, f.T_cw) if ok else (float('inf'), float('inf'))
        t_err.append(dt)
        r_err.append(dr)
        rows.append({'name': f.name, 'success': ok, 'cm': dt, 'deg': dr, 'seconds': sec,
                     'T_cw': T_cw.tolist() if ok else None})
    print(json.dumps({
        'dataset': str(args.dataset), 'conf': {k: str(v) for k, v in vars(args).items()},
        'machine': platform.platform(), 'map_images': len(train), 'queries': len(test),
        'map_points': len(smap.points3d), 'map_bytes': smap.size_bytes(),
        'map_bytes_by_array': smap.size_breakdown(),
        'build_seconds': build_s, 'median_cm': float(np.median(t_err)),
        'median_deg': float(np.median(r_err)), 'recall': recall(t_err, r_err),
        'median_seconds': float(np.median([r['seconds'] for r in rows])), 'per_query': rows,
    }, indent=1))


if __name__ == '__main__':
    main()
