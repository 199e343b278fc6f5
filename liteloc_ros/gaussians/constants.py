# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Constants of the tile rasterizer that every backend shares (3DGS's values).

Kept in one module so that the backends and :mod:`.render` read the same numbers without
importing each other.
"""

#: Low-pass dilation added to every 2D covariance (pixels^2), as in 3DGS. A field trained at
#: one resolution and rendered at k times it must be rendered with ``eps2d = EPS2D * k^2`` to
#: give the same (smoother) image: the dilation is part of what training fitted.
EPS2D = 0.3
#: Contributions with alpha below this are skipped (3DGS).
ALPHA_MIN = 1.0 / 255.0
#: Alpha is clamped to this value (3DGS).
ALPHA_MAX = 0.99
#: Compositing of a pixel stops once its transmittance would fall below this (3DGS).
T_MIN = 1e-4
#: Median depth: the camera z of the Gaussian after which a pixel's transmittance first falls
#: below this (the surface the ray meets, where an expected depth averages across surfaces).
MEDIAN_T = 0.5
#: Default tile side (pixels) per backend (gsplat's own default for gsplat).
TILE_SIZE = {'torch': 8, 'numba': 16, 'gsplat': 16}
