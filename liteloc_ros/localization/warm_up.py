# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Warm-ups of a :class:`~liteloc_ros.localization.localizer.Localizer`, and the view they use.

Every stage runs once on a view of the map made from the field itself, so that no real frame
runs one first (compiled kernels, thread pools, first allocations).
"""

import time
from typing import Any, Iterator, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from .dense_view import DenseGrid
from .results import QueryFeatures
from ..camera import Camera
from ..gaussians.rendering import render
from ..geometry import make_pose

#: Mapping cameras :func:`synthetic_query` chooses its view among.
SYNTHETIC_CANDIDATES = 8
#: Camera of :func:`warm_up` when none is given (a 640x480 VGA camera).
WARM_UP_CAMERA = Camera.pinhole(640, 480, 525.0, 525.0, 320.0, 240.0)


def warm_up(loc: Any, camera: Optional[Camera] = None) -> float:
    """
    Run every stage once on a synthetic view of the map, so no real frame runs one first.

    numba compiles the kernels on first use and caches them on disk; in the first process
    after an install that takes tens of seconds on two cores. The thread pools of torch
    and numba (OpenMP) belong to the thread that calls them, so a server calls this on
    the thread that will localize, before it takes frames. The descriptors of the view
    are the field's own render (:func:`synthetic_query`), so the stages that run only
    once a pose is found (condensing, the later dense iterations, the covariance) run
    too. The results are discarded.

    :param loc: the localizer
    :param camera: camera of the images to come (default: :data:`WARM_UP_CAMERA`)
    :return: seconds it took
    """
    t0 = time.perf_counter()
    query, T_cw = warm_up_view(loc, camera)
    with torch.inference_mode():
        loc.refine(query, T_cw, first_radius=0, max_iters=1)
        loc.refine(query, T_cw, first_radius=loc.config.dense.coarse.radius or 2,
                   max_iters=1)
    return time.perf_counter() - t0


def warm_up_view(loc: Any, camera: Optional[Camera] = None
                 ) -> Tuple[QueryFeatures, np.ndarray]:
    """
    Run the single-shot stages once on a noise image and once on a synthetic view.

    The first half of :func:`warm_up`, for callers that go on with tracked steps on the
    same view (``tracking.warm_up``) instead of :func:`warm_up`'s two refinements.

    :param loc: the localizer
    :param camera: camera of the images to come (default: :data:`WARM_UP_CAMERA`)
    :return: ``(query, T_cw)`` of :func:`synthetic_query`
    """
    cam = camera or WARM_UP_CAMERA
    image = np.random.default_rng(0).integers(0, 256, (cam.height, cam.width, 3),
                                              dtype=np.uint8)
    with torch.inference_mode():
        noise = loc.describe(image, cam)
        loc.localize_features(noise)
        query, T_cw = synthetic_query(loc, noise)
        loc.localize_features(query)
    return query, T_cw


def synthetic_query(loc: Any, like: QueryFeatures) -> Tuple[QueryFeatures, np.ndarray]:
    """
    Return the features of a view of the map made from the field itself (warm-ups, checks).

    The pose is the one, of up to :data:`SYNTHETIC_CANDIDATES` of the map's mapping cameras,
    whose render is most covered; a map without its mapping cameras looks from the centre
    of the Gaussians along an axis (or from 2 m in front of the landmarks' median). The
    descriptor map is the field's render on the descriptor grid, L2-normalised.

    :param loc: the localizer
    :param like: features of a real image (``Localizer.describe``): the working camera and
        the descriptor type to use
    :return: ``(query, T_cw)``: the features and the world-to-camera pose they show
    """
    cam_w = like.camera
    grid = DenseGrid.of(cam_w, loc.stride, 1, False)
    cam = cam_w.scaled(grid.w, grid.h)
    best = None
    for T_cw in _candidate_views(loc):
        out = render(loc.field, cam.K, T_cw, cam.width, cam.height,
                     backend=loc.config.render_backend)
        cover = float(out.alpha.mean())
        if best is None or cover > best[0]:
            best = (cover, T_cw, out.features)
    _, T_cw, feats = best
    desc = F.normalize(feats.float().permute(2, 0, 1), dim=0).contiguous()
    return QueryFeatures(cam_w, desc.to(like.desc.dtype), 0.0), T_cw


def _candidate_views(loc: Any) -> Iterator[np.ndarray]:
    """World-to-camera poses that may see the map (see :func:`synthetic_query`)."""
    views = getattr(loc.map, 'views', None)
    if views:
        T = views['T_cw'].numpy()
        for i in np.linspace(0, len(T) - 1, min(len(T), SYNTHETIC_CANDIDATES)).astype(int):
            yield T[i]
        return
    centre = np.median(loc.landmark_xyz, axis=0)
    yield make_pose(np.eye(3), -(centre - np.array([0.0, 0.0, 2.0])))
    inside = loc.field.means.detach().double().cpu().numpy().mean(axis=0)
    for forward in np.vstack([np.eye(3), -np.eye(3)]):
        up = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.9 else np.array([0, 1.0, 0])
        right = np.cross(forward, up)
        right /= np.linalg.norm(right)
        R_wc = np.stack([right, np.cross(forward, right), forward], axis=1)
        yield make_pose(R_wc.T, -R_wc.T @ inside)
