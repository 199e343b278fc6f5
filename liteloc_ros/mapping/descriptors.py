# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Mapping stage 1: dense descriptor maps of the training images, cached on disk.

Cache layout: ``<export_dir>/<backbone>-<dim>d-<long_side>/<name>.safetensors``, one file per
image (``/`` in the frame name becomes ``__``), holding ``desc`` (float16 ``[D, h, w]``,
L2-normalised before the cast) and metadata ``{name, backbone, dim, stride, long_side,
input_width, input_height}``. A file whose metadata matches is reused unless ``overwrite``.
Images are undistorted first (``Camera.undistort_image``): the field is trained on pinhole
views. The descriptor grid of an image of input size ``(W, H)`` has the camera
``camera.undistorted().scaled(W / 8, H / 8)`` (see :func:`grid_camera`).
"""

import argparse
from dataclasses import asdict, dataclass
import json
import logging
from pathlib import Path
import time
from typing import Dict, List, Optional, Sequence, Tuple, Union

from safetensors import safe_open
from safetensors.torch import load_file, save_file
import torch
import torch.nn.functional as F
from tqdm import tqdm

from ._stage import as_dataset
from ..camera import Camera
from ..datasets import Dataset, Frame, read_image
from ..networks.features import DescriptorExtractor

logger = logging.getLogger(__name__)

PathLike = Union[str, Path]


@dataclass
class DescriptorConf:
    """
    Dense descriptor extraction.

    :param backbone: ``'xfeat'`` or ``'superpoint'``.
    :param weights: weights file (required for superpoint), or None.
    :param long_side: long side of the network input (multiple of 32).
    :param device: torch device.
    :param splits: dataset splits to describe (the mapping uses ``train``; the benchmark also
        describes ``test`` for held-out fidelity).
    """

    backbone: str = 'xfeat'
    weights: Optional[str] = None
    long_side: int = 640
    device: str = 'cpu'
    splits: Tuple[str, ...] = ('train',)


def cache_key(name: str) -> str:
    """File stem of a frame name in the cache (``/`` -> ``__``)."""
    return name.replace('/', '__').replace('\\', '__')


def cache_dir(conf: DescriptorConf, export_dir: PathLike, dim: int) -> Path:
    """Directory of the cache for one backbone configuration."""
    return Path(export_dir) / f'{conf.backbone}-{dim}d-{conf.long_side}'


def grid_camera(camera: Camera, input_size: Tuple[int, int], stride: int = 8) -> Camera:
    """
    Pinhole camera of the descriptor grid of an image.

    :param camera: the image's camera (distortion is dropped: images are undistorted).
    :param input_size: network input size ``(W, H)``.
    :param stride: descriptor stride.
    :return: camera of the ``(W / stride) x (H / stride)`` grid.
    """
    W, H = input_size
    return camera.undistorted().scaled(W // stride, H // stride)


class DescriptorCache:
    """
    Read access to a descriptor cache directory.

    :param path: the directory :func:`main` returned.
    """

    def __init__(self, path: PathLike):
        self.path = Path(path)
        info_path = self.path / 'info.json'
        if not info_path.is_file():
            raise FileNotFoundError(f'{info_path}: not a descriptor cache (no info.json)')
        self.info = json.loads(info_path.read_text())

    @property
    def backbone(self) -> Dict:
        """``{name, dim, stride, long_side}`` of the extractor."""
        return self.info['backbone']

    def file(self, name: str) -> Path:
        """Cache file of a frame name."""
        return self.path / f'{cache_key(name)}.safetensors'

    def has(self, name: str) -> bool:
        """Whether a frame is cached."""
        return self.file(name).is_file()

    def load(self, name: str, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """
        Descriptor map of one frame.

        :param name: frame name.
        :param dtype: dtype of the result.
        :return: ``[D, h, w]``.
        """
        path = self.file(name)
        if not path.is_file():
            raise FileNotFoundError(f'{path}: descriptors of {name!r} are not cached')
        return load_file(str(path))['desc'].to(dtype)

    def input_size(self, name: str) -> Tuple[int, int]:
        """Network input size ``(W, H)`` a frame was described at."""
        with safe_open(str(self.file(name)), framework='pt') as f:
            meta = f.metadata()
        return int(meta['input_width']), int(meta['input_height'])

    def grid_camera(self, frame: Frame) -> Camera:
        """Camera of a frame's descriptor grid."""
        return grid_camera(frame.camera, self.input_size(frame.name),
                           int(self.backbone['stride']))

    def load_many(self, frames: Sequence[Frame],
                  dtype: torch.dtype = torch.float16) -> List[torch.Tensor]:
        """Descriptor maps of several frames (float16 by default to save memory)."""
        return [self.load(f.name, dtype) for f in frames]


def sample_descriptors(desc: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """
    Bilinearly sample a descriptor map at continuous grid pixels.

    :param desc: descriptor map ``[D, h, w]``.
    :param uv: grid-pixel coordinates ``[N, 2]`` (+0.5 pixel-centre convention).
    :return: L2-normalised descriptors ``[N, D]`` (float32).
    """
    D, h, w = desc.shape
    uv = torch.as_tensor(uv, dtype=torch.float32)
    grid = torch.stack([uv[:, 0] / w * 2 - 1, uv[:, 1] / h * 2 - 1], dim=1)
    out = F.grid_sample(desc[None].float(), grid[None, None], mode='bilinear',
                        padding_mode='border', align_corners=False)
    return F.normalize(out[0, :, 0].T, dim=1)


def _meta_matches(path: Path, expect: Dict[str, str]) -> bool:
    try:
        with safe_open(str(path), framework='pt') as f:
            meta = f.metadata() or {}
    except Exception:  # noqa: B902 (a corrupt file of any kind is recomputed)
        return False
    return all(meta.get(k) == v for k, v in expect.items())


def main(conf: DescriptorConf, dataset: Union[Dataset, PathLike], export_dir: PathLike,
         overwrite: bool = False, extractor: Optional[DescriptorExtractor] = None) -> Path:
    """
    Describe every frame of the selected splits, skipping cached ones.

    :param conf: extraction settings.
    :param dataset: a dataset or its path (format detected).
    :param export_dir: parent directory of the cache.
    :param overwrite: recompute cached files.
    :param extractor: an already built extractor (must match ``conf``).
    :return: the cache directory (see :class:`DescriptorCache`).
    """
    logger.info('descriptors conf: %s', asdict(conf))
    ds = as_dataset(dataset)
    ext = extractor or DescriptorExtractor(conf.backbone, conf.weights, conf.long_side,
                                           conf.device)
    out = cache_dir(conf, export_dir, ext.dim)
    out.mkdir(parents=True, exist_ok=True)
    info = {'backbone': ext.info, 'dtype': 'float16'}
    (out / 'info.json').write_text(json.dumps(info, indent=1))
    frames = [f for s in conf.splits for f in ds.split(s)]
    t0 = time.perf_counter()
    done = 0
    for frame in tqdm(frames, desc='descriptors', unit='img', disable=len(frames) < 20):
        path = out / f'{cache_key(frame.name)}.safetensors'
        expect = {'name': frame.name, 'backbone': ext.name, 'dim': str(ext.dim),
                  'long_side': str(ext.long_side)}
        if not overwrite and path.is_file() and _meta_matches(path, expect):
            continue
        image = frame.camera.undistort_image(read_image(frame.image_path))
        desc, (W, H) = ext.describe(image)
        meta = dict(expect, stride=str(ext.stride), input_width=str(W), input_height=str(H))
        tmp = path.with_suffix('.tmp')
        save_file({'desc': desc.to(torch.float16).contiguous()}, str(tmp), metadata=meta)
        tmp.replace(path)
        done += 1
    logger.info('descriptors: %d computed, %d cached, %.1f s -> %s', done, len(frames) - done,
                time.perf_counter() - t0, out)
    return out


def _parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    p.add_argument('--dataset', type=Path, required=True)
    p.add_argument('--export_dir', type=Path, required=True)
    p.add_argument('--backbone', default='xfeat', choices=['xfeat', 'superpoint'])
    p.add_argument('--weights', default=None)
    p.add_argument('--long_side', type=int, default=640)
    p.add_argument('--device', default='cpu')
    p.add_argument('--splits', nargs='+', default=['train'])
    p.add_argument('--overwrite', action='store_true')
    return p.parse_args(argv)


if __name__ == '__main__':
    logging.basicConfig(level=logging.INFO)
    a = _parse_args()
    main(DescriptorConf(a.backbone, a.weights, a.long_side, a.device, tuple(a.splits)),
         a.dataset, a.export_dir, overwrite=a.overwrite)
