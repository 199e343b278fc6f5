# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

r"""
Write one sequence of a posed dataset as a robot's bag, and the same frames as a COLMAP model.

The bag is what ``liteloc-map --bag`` reads from a robot
(:func:`liteloc_ros.datasets.rosbag_writer.write_robot_bag`): compressed images and
``CameraInfo`` at ``--rate``, ``map -> odom -> base_link`` on ``/tf`` at twice that rate with
stamps between the images', and a non-identity ``base_link -> camera_link ->
camera_optical_frame`` on ``/tf_static``. With ``--colmap DIR`` the same frames, encoded with
the same codec and quality (so the pixels match what the bag mapper decodes), go to a COLMAP
text model with the ground-truth poses and no points: mapping both with the same preset gives
the same initialisation (triangulation, no depth), so the two maps should agree to the
rounding of the bag's poses. Prints one JSON object.

Example (redkitchen seq-01; then map both and localize seq-03 with ``liteloc-eval``)::

    python bench/bag_from_dataset.py --dataset /data/7scenes/redkitchen --sequence seq-01 \
        --out /tmp/redkitchen-seq01 --colmap /tmp/redkitchen-seq01-colmap
    liteloc-map --bag /tmp/redkitchen-seq01 --image-topic /camera/image_raw \
        --keyframe-distance 0 --keyframe-angle 0 --blur-threshold 0 \
        --out /tmp/bag.liteloc --work-dir /tmp/bag.work
    liteloc-map --dataset /tmp/redkitchen-seq01-colmap --conf indoor \
        --out /tmp/colmap.liteloc --work-dir /tmp/colmap.work
"""

import argparse
import json
import logging
from pathlib import Path
import time
from typing import List

import cv2
from liteloc_ros.datasets import Frame, load_dataset, read_image
from liteloc_ros.datasets.rosbag_writer import write_robot_bag
from liteloc_ros.geometry import rotmat_to_quat
from tqdm import tqdm

logger = logging.getLogger('bench.bag_from_dataset')


def write_colmap(frames: List[Frame], out: Path, codec: str, jpeg_quality: int) -> Path:
    """
    Write frames as a COLMAP text model (one PINHOLE camera per frame, no points).

    :param frames: frames with undistorted cameras.
    :param out: directory to create; gets ``sparse/0/*.txt`` and ``images/``.
    :param codec: ``'jpeg'`` or ``'png'``, as in the bag.
    :param jpeg_quality: JPEG quality, as in the bag.
    :return: ``out``.
    """
    model, images = out / 'sparse' / '0', out / 'images'
    model.mkdir(parents=True)
    images.mkdir()
    cams = ['# CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]']
    ims = ['# IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME']
    ext = '.jpg' if codec == 'jpeg' else '.png'
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if codec == 'jpeg' else []
    for i, f in enumerate(tqdm(frames, desc='colmap model', unit='frame'), 1):
        if f.camera.has_distortion:
            raise ValueError(f'frame {f.name}: distortion is not written to the COLMAP model')
        K = f.camera.K      # COLMAP and the core share the +0.5 pixel-centre convention
        cams.append(f'{i} PINHOLE {f.camera.width} {f.camera.height} '
                    f'{K[0, 0]:.17g} {K[1, 1]:.17g} {K[0, 2]:.17g} {K[1, 2]:.17g}')
        q = rotmat_to_quat(f.T_cw[:3, :3])
        name = f'frame-{i - 1:06d}{ext}'
        ims.append(f'{i} ' + ' '.join(f'{v:.17g}' for v in (*q, *f.T_cw[:3, 3]))
                   + f' {i} {name}')
        ims.append('')
        ok, buf = cv2.imencode(ext, cv2.cvtColor(read_image(f.image_path), cv2.COLOR_RGB2BGR),
                               params)
        if not ok:
            raise ValueError(f'{f.image_path}: cannot encode as {codec}')
        (images / name).write_bytes(buf.tobytes())
    (model / 'cameras.txt').write_text('\n'.join(cams) + '\n')
    (model / 'images.txt').write_text('\n'.join(ims) + '\n')
    (model / 'points3D.txt').write_text('# no points: the mapper triangulates\n')
    return out


def main(argv=None) -> int:
    """Write the bag (and the COLMAP model), print a JSON summary."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--dataset', type=Path, required=True)
    p.add_argument('--sequence', default='seq-01', help='frames whose name starts with it')
    p.add_argument('--out', type=Path, required=True, help='bag directory to create')
    p.add_argument('--storage', default='mcap', choices=['mcap', 'sqlite3'])
    p.add_argument('--rate', type=float, default=30.0, help='image rate (Hz)')
    p.add_argument('--codec', default='jpeg', choices=['jpeg', 'png'])
    p.add_argument('--jpeg-quality', type=int, default=95)
    p.add_argument('--limit', type=int, default=None, help='first N frames only')
    p.add_argument('--colmap', type=Path, default=None, help='also write a COLMAP model here')
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    frames = [f for f in load_dataset(args.dataset).frames
              if f.name.startswith(args.sequence + '/')][:args.limit]
    if not frames:
        raise SystemExit(f'{args.dataset}: no frames named {args.sequence}/...')
    t = time.perf_counter()
    write_robot_bag(frames, args.out, rate=args.rate, storage=args.storage, codec=args.codec,
                    jpeg_quality=args.jpeg_quality,
                    progress=lambda it: tqdm(it, desc='bag', unit='frame'))
    bag_s = time.perf_counter() - t
    if args.colmap is not None:
        write_colmap(frames, args.colmap, args.codec, args.jpeg_quality)
    size = sum(f.stat().st_size for f in args.out.rglob('*') if f.is_file())
    print(json.dumps({'dataset': str(args.dataset), 'sequence': args.sequence,
                      'frames': len(frames), 'bag': str(args.out), 'bag_mb': size / 1e6,
                      'write_s': round(bag_s, 1), 'colmap': str(args.colmap or '')}))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
