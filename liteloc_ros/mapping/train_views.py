# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The training views of mapping stage 3: descriptor targets, depth and grey images per view.

A :class:`View` holds one mapping frame at the descriptor grid (the teacher's descriptors,
optionally depth from the sensor or from the initial points, optionally the grey image of
the grey-level term); :func:`load_views` builds them for :mod:`.train`.
"""

from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np
import torch
from tqdm import tqdm

from . import grey
from .descriptors import DescriptorCache
from ..camera import Camera
from ..datasets import Frame, read_depth


@dataclass
class View:
    """One training view at the descriptor resolution."""

    name: str
    camera: Camera
    T_cw: np.ndarray
    desc: torch.Tensor                    # [h, w, D] float16
    depth: Optional[torch.Tensor] = None  # [h, w] metres, 0 = invalid
    grey: Optional[torch.Tensor] = None   # [h s, w s] in [0, 1] at TrainConf.grey_scale s

    def at_scale(self, scale: int) -> Tuple[Camera, torch.Tensor, Optional[torch.Tensor]]:
        """
        Camera, float32 target descriptors and depth of this view at ``scale`` x its grid.

        Descriptors are upsampled bilinearly and renormalised (the teacher's map is smooth
        between its cells); depth by nearest neighbour (0 stays "no measurement").
        """
        desc = self.desc.float()
        if scale == 1:
            return self.camera, desc, self.depth
        cam = self.camera.scaled(self.camera.width * scale, self.camera.height * scale)
        up = torch.nn.functional.interpolate(desc.permute(2, 0, 1)[None], scale_factor=scale,
                                             mode='bilinear', align_corners=False)
        desc = torch.nn.functional.normalize(up[0].permute(1, 2, 0), dim=-1).contiguous()
        depth = None if self.depth is None else torch.nn.functional.interpolate(
            self.depth[None, None], scale_factor=scale, mode='nearest')[0, 0]
        return cam, desc, depth


def grid_depth(frame: Frame, cam: Camera) -> Optional[np.ndarray]:
    """
    Measured depth of a frame resampled onto the grid camera ``cam`` (nearest surface wins).

    Depth that is not registered to colour is lifted with the depth camera's intrinsics,
    moved into the colour camera by ``frame.T_color_depth`` (when it has one) and reprojected
    into ``cam``.

    :return: ``[h, w]`` float32 metres, 0 where no measurement falls, or None without depth.
    """
    depth = read_depth(frame)
    if depth is None:
        return None
    dcam = frame.depth_camera or frame.camera
    if (depth.shape[1], depth.shape[0]) != dcam.size:
        dcam = dcam.scaled(depth.shape[1], depth.shape[0])
    ii, jj = np.nonzero(depth > 0)
    X = dcam.unproject(np.stack([jj + 0.5, ii + 0.5], 1), depth[ii, jj])
    T = np.eye(4) if frame.T_color_depth is None else frame.T_color_depth
    return points_depth(X, cam, T)


def points_depth(points: np.ndarray, cam: Camera, T_cw: np.ndarray) -> np.ndarray:
    """
    Sparse depth of a view from 3D points: the nearest point's depth in each grid cell.

    :param points: ``[N, 3]`` world points.
    :param cam: grid camera.
    :param T_cw: world-to-camera pose.
    :return: ``[h, w]`` float32 metres, 0 in cells no point falls in.
    """
    X = points @ T_cw[:3, :3].T + T_cw[:3, 3]
    uv, valid = cam.project(X)
    u, v = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
    valid &= (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    out = np.full(cam.height * cam.width, np.inf, dtype=np.float32)
    np.minimum.at(out, v[valid] * cam.width + u[valid], X[valid, 2].astype(np.float32))
    out[~np.isfinite(out)] = 0.0
    return out.reshape(cam.height, cam.width)


def load_views(frames: List[Frame], cache: DescriptorCache, depth_source: Optional[str],
               points: Optional[np.ndarray] = None, grey_scale: int = 0) -> List[View]:
    """
    Training views with their descriptor maps and, unless ``depth_source`` is None, depth.

    :param depth_source: ``'sensor'``, ``'points'``, ``'auto'`` (:class:`TrainConf`) or None.
    :param points: world points for ``'points'`` depth (``[N, 3]``).
    :param grey_scale: also the grey image at this multiple of the grid (0: none)
    """
    views = []
    for f in tqdm(frames, desc='load views', unit='view', disable=len(frames) < 50):
        cam = cache.grid_camera(f)
        desc = cache.load(f.name, torch.float16).permute(1, 2, 0).contiguous()
        depth = None
        if depth_source in ('sensor', 'auto'):
            depth = grid_depth(f, cam)
        if depth is None and depth_source in ('points', 'auto') and points is not None:
            depth = points_depth(points, cam, f.T_cw)
        g = None
        if grey_scale:
            g = grey.grey_target(f, cam.scaled(cam.width * grey_scale, cam.height * grey_scale))
        views.append(View(f.name, cam, f.T_cw, desc,
                          None if depth is None else torch.from_numpy(depth), g))
    return views
