# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Time and accuracy of the PnP-RANSAC backends on synthetic correspondences; prints JSON.

Each trial draws a random camera pose, pixels uniform over a 640x480 image, depths 1-5 m,
1 px Gaussian pixel noise and a fraction of outliers (uniform random pixels). Every
candidate runs through :func:`liteloc_ros.localization.pnp.estimate_pose` on the same data.

Run: ``python bench/pnp.py [--trials 10] [--sizes 1024 20000] [--outliers 0.3]``.
"""

import argparse
import json
import platform
import time

import cv2
from liteloc_ros.camera import Camera
from liteloc_ros.geometry import make_pose, pose_error, so3_exp
from liteloc_ros.localization.pnp import estimate_pose
import numpy as np
import torch

CANDIDATES = {
    'poselib': {'backend': 'poselib', 'min_iters': 50},
    'poselib_min1000': {'backend': 'poselib', 'min_iters': 1000},
    'opencv_ap3p': {'backend': 'opencv'},
    'pycolmap': {'backend': 'pycolmap', 'min_iters': 100},
}


def make_problem(rng: np.random.Generator, n: int, outlier_ratio: float, noise_px: float,
                 camera: Camera):
    """Synthetic correspondences: ``(points2d, points3d, T_cw_gt, outlier_mask)``."""
    T_cw = make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    uv = rng.uniform([0, 0], [camera.width, camera.height], size=(n, 2))
    depth = rng.uniform(1.0, 5.0, size=n)
    X_cam = camera.unproject(uv, depth)
    X_w = (X_cam - T_cw[:3, 3]) @ T_cw[:3, :3]
    obs = uv + rng.normal(scale=noise_px, size=uv.shape)
    out = rng.random(n) < outlier_ratio
    obs[out] = rng.uniform([0, 0], [camera.width, camera.height], size=(out.sum(), 2))
    return obs, X_w, T_cw, out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--trials', type=int, default=10)
    parser.add_argument('--sizes', type=int, nargs='+', default=[1024, 20000])
    parser.add_argument('--outliers', type=float, default=0.3)
    parser.add_argument('--noise', type=float, default=1.0)
    parser.add_argument('--threshold', type=float, default=8.0)
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args()

    camera = Camera.pinhole(640, 480, 500.0, 500.0, 320.0, 240.0)
    results = {}
    for n in args.sizes:
        rng = np.random.default_rng(args.seed)
        problems = [make_problem(rng, n, args.outliers, args.noise, camera)
                    for _ in range(args.trials)]
        for name, kwargs in CANDIDATES.items():
            times, t_err, r_err, recall, precision, ok = [], [], [], [], [], 0
            for p2d, p3d, T_gt, out in problems:
                t0 = time.perf_counter()
                res = estimate_pose(p2d, p3d, camera, threshold_px=args.threshold, **kwargs)
                times.append(time.perf_counter() - t0)
                if not res.success:
                    continue
                ok += 1
                dt, dr = pose_error(res.T_cw, T_gt)
                t_err.append(dt)
                r_err.append(dr)
                recall.append(float(res.inliers[~out].mean()))
                precision.append(float((~out[res.inliers]).mean()))
            results[f'{name}@{n}'] = {
                'n': n, 'candidate': name, 'kwargs': kwargs, 'success': ok / args.trials,
                'ms_median': 1e3 * float(np.median(times)), 'ms_min': 1e3 * float(np.min(times)),
                'cm_median': float(np.median(t_err)) if t_err else None,
                'deg_median': float(np.median(r_err)) if r_err else None,
                'cm_max': float(np.max(t_err)) if t_err else None,
                'inlier_recall': float(np.mean(recall)) if recall else None,
                'inlier_precision': float(np.mean(precision)) if precision else None,
            }
        # OpenCV's SQPnP inside solvePnPRansac, for reference (not a backend of pnp.py).
        times, t_err = [], []
        for p2d, p3d, T_gt, _ in problems:
            t0 = time.perf_counter()
            ok, rvec, tvec, _ = cv2.solvePnPRansac(p3d, p2d, camera.K, None,
                                                   iterationsCount=10000,
                                                   reprojectionError=args.threshold,
                                                   confidence=0.9999, flags=cv2.SOLVEPNP_SQPNP)
            times.append(time.perf_counter() - t0)
            if ok:
                t_err.append(pose_error(make_pose(cv2.Rodrigues(rvec)[0], tvec.ravel()), T_gt)[0])
        results[f'opencv_sqpnp_raw@{n}'] = {
            'n': n, 'candidate': 'opencv_sqpnp_raw', 'ms_median': 1e3 * float(np.median(times)),
            'cm_median': float(np.median(t_err)) if t_err else None,
            'success': len(t_err) / args.trials}
    print(json.dumps({
        'conf': vars(args), 'machine': {'platform': platform.platform(),
                                        'processor': platform.processor(),
                                        'torch_threads': torch.get_num_threads(),
                                        'cv2_threads': cv2.getNumThreads()},
        'results': results}, indent=1))


if __name__ == '__main__':
    main()
