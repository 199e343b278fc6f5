# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Synthetic textured room with exact ground truth, written in the 7-Scenes layout.

A closed room (floor, ceiling, four walls) with three boxes on the floor; every face carries
a different real photograph shipped with scikit-image (``skimage.data``), stretched over it.
Views are rendered by exact ray-plane intersection (numpy, vectorised) with mip-mapped
bilinear texture lookup, so colour, depth and pose agree exactly. The world frame has z up,
metres; cameras follow a smooth loop around the room centre and look at it.

Layout written (read by :func:`liteloc_ros.datasets.load_dataset`): ``seq-01`` (training
views), ``seq-02`` (test views, placed between training views and slightly off the training
path), ``frame-NNNNNN.color.png``, ``.depth.png`` (uint16 mm, registered to colour, camera z),
``.pose.txt`` (camera-to-world), ``TrainSplit.txt`` / ``TestSplit.txt``,
``camera-intrinsics-color.txt`` (f = 525 * width / 640, c = image centre), the
``registered_depth.txt`` marker and a ``README.md``. With ``T_color_depth`` the depth comes
from a second camera at that offset instead (as a Kinect's), with
``camera-intrinsics-depth.txt`` (the colour intrinsics) and no marker.
"""

from dataclasses import dataclass
import logging
from pathlib import Path
from typing import List, Optional, Tuple, Union

import cv2
import numpy as np
from skimage import data

from ..geometry import make_pose

logger = logging.getLogger(__name__)

ROOM_HALF = 2.5        # room spans [-2.5, 2.5] m in x and y
ROOM_HEIGHT = 2.6
TEXELS_PER_M = 300.0
MAX_TEXTURE = 1536


@dataclass
class _Face:
    """Planar rectangle ``o + s a + r b`` with ``s, r`` in [0, 1] and its texture pyramid."""

    o: np.ndarray
    a: np.ndarray
    b: np.ndarray
    pyramid: List[np.ndarray]

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.a, self.b)
        return n / np.linalg.norm(n)


def _photos() -> List[np.ndarray]:
    """RGB uint8 photographs that ship inside scikit-image (no download)."""
    colour = [data.astronaut(), data.coffee(), data.chelsea(), data.rocket(),
              data.immunohistochemistry(), data.hubble_deep_field(), data.retina(),
              data.stereo_motorcycle()[0]]
    tints = [(1.0, 0.8, 0.55), (0.6, 0.85, 1.0), (0.75, 1.0, 0.7), (1.0, 0.65, 0.8),
             (0.9, 0.9, 0.6)]
    grey = [data.brick(), data.grass(), data.gravel(), data.camera(), data.coins()]
    tinted = [np.clip(g[..., None].astype(np.float32) * np.array(t, np.float32), 0, 255)
              .astype(np.uint8) for g, t in zip(grey, tints)]
    return colour + tinted


def _texture(photo: np.ndarray, variant: int, size_m: Tuple[float, float]) -> List[np.ndarray]:
    """Mip pyramid (float32) of a photo variant resized to the face's texel size."""
    img = photo
    if variant % 2:
        img = img[:, ::-1]
    if (variant // 2) % 2:
        img = img[::-1]
    if (variant // 4) % 2:
        img = img[..., ::-1]
    w = int(np.clip(round(size_m[0] * TEXELS_PER_M), 16, MAX_TEXTURE))
    h = int(np.clip(round(size_m[1] * TEXELS_PER_M), 16, MAX_TEXTURE))
    tex = cv2.resize(np.ascontiguousarray(img), (w, h), interpolation=cv2.INTER_AREA)
    pyramid = [tex.astype(np.float32)]
    while min(pyramid[-1].shape[:2]) >= 8:
        pyramid.append(cv2.pyrDown(pyramid[-1]))
    return pyramid


def _scene_faces(rng: np.random.Generator) -> List[_Face]:
    R, H = ROOM_HALF, ROOM_HEIGHT
    quads = [  # (origin, a, b): a runs along texture columns, b along rows
        ((-R, -R, 0.0), (2 * R, 0, 0), (0, 2 * R, 0)),     # floor
        ((-R, R, H), (2 * R, 0, 0), (0, -2 * R, 0)),       # ceiling
        ((-R, R, H), (0, -2 * R, 0), (0, 0, -H)),          # wall x = -R
        ((R, -R, H), (0, 2 * R, 0), (0, 0, -H)),           # wall x = +R
        ((-R, -R, H), (2 * R, 0, 0), (0, 0, -H)),          # wall y = -R
        ((R, R, H), (-2 * R, 0, 0), (0, 0, -H)),           # wall y = +R
    ]
    phase = rng.uniform(0, 2 * np.pi)
    for k in range(3):
        ang = phase + 2 * np.pi * k / 3 + rng.uniform(-0.15, 0.15)
        cx, cy = 0.55 * np.cos(ang), 0.55 * np.sin(ang)
        hx, hy = rng.uniform(0.15, 0.28, size=2)
        hz = rng.uniform(0.3, 0.8)
        x0, x1, y0, y1 = cx - hx, cx + hx, cy - hy, cy + hy
        quads += [
            ((x0, y0, hz), (2 * hx, 0, 0), (0, 2 * hy, 0)),   # top
            ((x0, y0, hz), (2 * hx, 0, 0), (0, 0, -hz)),
            ((x1, y1, hz), (-2 * hx, 0, 0), (0, 0, -hz)),
            ((x1, y0, hz), (0, 2 * hy, 0), (0, 0, -hz)),
            ((x0, y1, hz), (0, -2 * hy, 0), (0, 0, -hz)),
        ]
    photos = _photos()
    order = rng.permutation(len(photos))
    faces = []
    for k, (o, a, b) in enumerate(quads):
        a, b = np.array(a, float), np.array(b, float)
        photo = photos[order[k % len(photos)]]
        variant = k // len(photos) + 1 if k >= len(photos) else 0
        faces.append(_Face(np.array(o, float), a, b,
                           _texture(photo, variant, (np.linalg.norm(a), np.linalg.norm(b)))))
    return faces


def _bilinear(tex: np.ndarray, s: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Sample ``tex`` ``[h, w, 3]`` at face coordinates ``s, r`` in [0, 1] -> ``[N, 3]``."""
    h, w = tex.shape[:2]
    n = s.size
    cols = 1024
    rows = -(-n // cols)
    # cv2.remap puts texel centres at integers: texel (x, y) covers [x - 0.5, x + 0.5).
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n] = s * w - 0.5
    my[:n] = r * h - 0.5
    out = cv2.remap(tex, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 3)[:n]


def _image_box(f: _Face, K: np.ndarray, T_wc: np.ndarray, width: int,
               height: int) -> Optional[Tuple[int, int, int, int]]:
    """Pixel rows/cols ``(i0, i1, j0, j1)`` that can see face ``f``; ``None`` if none."""
    corners = f.o + np.array([[0, 0], [1, 0], [0, 1], [1, 1]]) @ np.stack([f.a, f.b])
    X = (corners - T_wc[:3, 3]) @ T_wc[:3, :3]       # camera coordinates
    if np.all(X[:, 2] <= 1e-6):
        return None
    if np.any(X[:, 2] <= 1e-6):
        return 0, height, 0, width                    # straddles the camera plane
    uv = X[:, :2] / X[:, 2:] * np.diag(K)[:2] + K[:2, 2]
    j0, i0 = np.maximum(np.floor(uv.min(0)).astype(int) - 1, 0)
    j1, i1 = np.minimum(np.ceil(uv.max(0)).astype(int) + 1, [width, height])
    if j0 >= j1 or i0 >= i1:
        return None
    return int(i0), int(i1), int(j0), int(j1)


def _render(faces: List[_Face], K: np.ndarray, T_wc: np.ndarray, width: int,
            height: int) -> Tuple[np.ndarray, np.ndarray]:
    """RGB uint8 image and camera-z depth (metres) of one view."""
    # Ray of pixel (i, j) in camera coordinates: (xn, yn, 1), pixel centres at +0.5. Its world
    # direction is R_wc (xn, yn, 1), so d . v = (R_wc^T v) . (xn, yn, 1) is affine in xn, yn.
    xn = ((np.arange(width) + 0.5 - K[0, 2]) / K[0, 0])[None, :]
    yn = ((np.arange(height) + 0.5 - K[1, 2]) / K[1, 1])[:, None]
    R, c = T_wc[:3, :3], T_wc[:3, 3]

    def dot(v: np.ndarray) -> np.ndarray:
        p, q, r = R.T @ v
        return p * xn + q * yn + r

    shape = (height, width)
    zbuf = np.full(shape, np.inf)
    face_id = np.full(shape, -1)
    s_buf, r_buf = np.zeros(shape), np.zeros(shape)
    for k, f in enumerate(faces):
        box = _image_box(f, K, T_wc, width, height)
        if box is None:
            continue
        i0, i1, j0, j1 = box
        win = (slice(i0, i1), slice(j0, j1))
        xw, yw = xn[:, j0:j1], yn[i0:i1]

        def dot_w(v: np.ndarray) -> np.ndarray:
            p, q, r = R.T @ v
            return p * xw + q * yw + r

        n = np.cross(f.a, f.b)
        with np.errstate(divide='ignore', invalid='ignore'):
            t = ((f.o - c) @ n) / dot_w(n)
        rel = c - f.o
        s = (rel @ f.a + t * dot_w(f.a)) / (f.a @ f.a)
        r = (rel @ f.b + t * dot_w(f.b)) / (f.b @ f.b)
        hit = (t > 1e-6) & (t < zbuf[win]) & (s >= 0) & (s <= 1) & (r >= 0) & (r <= 1)
        zbuf[win] = np.where(hit, t, zbuf[win])
        face_id[win] = np.where(hit, k, face_id[win])
        s_buf[win] = np.where(hit, s, s_buf[win])
        r_buf[win] = np.where(hit, r, r_buf[win])
    zbuf, face_id, s_buf, r_buf = (x.ravel() for x in (zbuf, face_id, s_buf, r_buf))
    ray_len = np.sqrt(xn ** 2 + yn ** 2 + 1.0).ravel()
    colour = np.zeros((width * height, 3), np.float32)
    f_mean = 0.5 * (K[0, 0] + K[1, 1])
    for k, f in enumerate(faces):
        idx = np.nonzero(face_id == k)[0]
        if idx.size == 0:
            continue
        cos = np.abs(dot(f.normal).ravel()[idx]) / ray_len[idx]
        # Footprint of a pixel on the face (metres, geometric mean of both axes) -> mip level.
        footprint = zbuf[idx] * ray_len[idx] / f_mean / np.sqrt(np.maximum(cos, 1e-3))
        texels_per_m = f.pyramid[0].shape[1] / np.linalg.norm(f.a)
        level = np.clip(np.log2(np.maximum(footprint * texels_per_m, 1e-9)), 0,
                        len(f.pyramid) - 1)
        lo = np.minimum(np.floor(level).astype(np.int64), len(f.pyramid) - 2)
        frac = (level - lo).astype(np.float32)[:, None]
        for lv in np.unique(lo):
            m = lo == lv
            ids = idx[m]
            c0 = _bilinear(f.pyramid[lv], s_buf[ids], r_buf[ids])
            c1 = _bilinear(f.pyramid[lv + 1], s_buf[ids], r_buf[ids])
            colour[ids] = c0 * (1 - frac[m]) + c1 * frac[m]
    image = np.clip(np.round(colour), 0, 255).astype(np.uint8).reshape(height, width, 3)
    depth = np.where(np.isfinite(zbuf), zbuf, 0.0).reshape(height, width)
    return image, depth


def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world pose, OpenCV axes (x right, y down, z forward), world z up."""
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_pose(np.stack([x, y, z], 1), centre)


def _trajectory(theta: np.ndarray, psi: np.ndarray, offset: float) -> List[np.ndarray]:
    poses = []
    for th in theta:
        radius = 1.65 + 0.15 * np.sin(3 * th + psi[0]) + offset
        height = 1.25 + 0.2 * np.sin(2 * th + psi[1]) + offset
        centre = np.array([radius * np.cos(th), radius * np.sin(th), height])
        target = np.array([0.15 * np.cos(th + psi[2]), 0.15 * np.sin(th + psi[2]),
                           0.45 + 0.1 * np.sin(th + psi[3])])
        poses.append(_look_at(centre, target))
    return poses


README = """# Synthetic LiteLoc scene (generated by liteloc_ros.datasets.synthetic)

Textured room with boxes; photographs from scikit-image's bundled data. 7-Scenes layout:
seq-01 = training views, seq-02 = test views. Colour {w}x{h}, intrinsics f = {f:g},
c = ({cx:g}, {cy:g}) (camera-intrinsics-color.txt, pixel centres at +0.5). {depth}:
uint16 millimetres of camera z, 0 = invalid.
pose.txt: camera-to-world 4x4, OpenCV camera axes, world z up, metres. seed = {seed}.
"""


def generate_scene(out_dir: Union[str, Path], seed: int = 0, n_train: int = 60,
                   n_test: int = 12, width: int = 640, height: int = 480,
                   T_color_depth: Optional[np.ndarray] = None,
                   test_span: float = 1.0) -> Path:
    """
    Write a synthetic 7-Scenes-layout scene with exact ground truth.

    The output is a deterministic function of the arguments (same seed, same bytes).

    :param out_dir: directory to write (created; existing frame files are overwritten).
    :param seed: selects box sizes, texture assignment and trajectory phases.
    :param n_train: number of training views (``seq-01``).
    :param n_test: number of test views (``seq-02``), between training views.
    :param width: image width in pixels.
    :param height: image height in pixels.
    :param T_color_depth: depth camera to colour camera (4x4): render the depth from a camera
        there, unregistered (None: registered to colour).
    :param test_span: fraction of the loop the test views cover: 1 spreads them between the
        training views all around; less makes them a video, evenly spaced over that arc (a
        stream a tracker can follow).
    :return: ``out_dir`` as a :class:`~pathlib.Path`.
    """
    if n_train < 1 or n_test < 0 or width < 8 or height < 8 or not 0 < test_span <= 1:
        raise ValueError('need n_train >= 1, n_test >= 0, images of at least 8x8 pixels and '
                         '0 < test_span <= 1')
    root = Path(out_dir)
    rng = np.random.default_rng(seed)
    faces = _scene_faces(rng)
    psi = rng.uniform(0, 2 * np.pi, size=4)
    phase = rng.uniform(0, 2 * np.pi)
    f = 525.0 * width / 640.0
    K = np.array([[f, 0, width / 2.0], [0, f, height / 2.0], [0, 0, 1.0]])

    train_theta = phase + 2 * np.pi * np.arange(n_train) / n_train
    if test_span < 1:
        test_theta = phase + 2 * np.pi * test_span * (np.arange(n_test) + 0.5) / n_test
    else:
        slots = np.floor(np.arange(n_test) * n_train / max(n_test, 1)).astype(int)
        test_theta = phase + 2 * np.pi * (slots + 0.5) / n_train
    sequences = {'seq-01': _trajectory(train_theta, psi, 0.0),
                 'seq-02': _trajectory(test_theta, psi, 0.05)}

    root.mkdir(parents=True, exist_ok=True)
    for seq, poses in sequences.items():
        (root / seq).mkdir(exist_ok=True)
        for k, T_wc in enumerate(poses):
            image, depth = _render(faces, K, T_wc, width, height)
            if T_color_depth is not None:
                depth = _render(faces, K, T_wc @ T_color_depth, width, height)[1]
            stem = root / seq / f'frame-{k:06d}'
            cv2.imwrite(f'{stem}.color.png', cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            depth_mm = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
            cv2.imwrite(f'{stem}.depth.png', depth_mm)
            np.savetxt(f'{stem}.pose.txt', T_wc, fmt='%.18e')
    (root / 'TrainSplit.txt').write_text('sequence1\n')
    (root / 'TestSplit.txt').write_text('sequence2\n')
    np.savetxt(root / 'camera-intrinsics-color.txt', K, fmt='%.18e')
    if T_color_depth is None:
        (root / 'registered_depth.txt').write_text(
            'Depth images are registered to the colour images (same camera).\n')
        depth_note = 'Depth is registered to colour (registered_depth.txt)'
    else:
        (root / 'registered_depth.txt').unlink(missing_ok=True)
        np.savetxt(root / 'camera-intrinsics-depth.txt', K, fmt='%.18e')
        t = np.round(T_color_depth[:3, 3], 4).tolist()
        depth_note = ('Depth comes from a second camera (camera-intrinsics-depth.txt), '
                      f'depth-to-colour translation {t} m')
    (root / 'README.md').write_text(README.format(depth=depth_note, w=width, h=height, f=f,
                                                  cx=K[0, 2], cy=K[1, 2], seed=seed))
    logger.info('wrote synthetic scene %s: %d train, %d test views of %dx%d', root, n_train,
                n_test, width, height)
    return root
