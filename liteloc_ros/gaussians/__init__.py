# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The colour-free Gaussian feature field and its renderer, shared by mapping and localization.

Public API: :class:`GaussianField` with :func:`load_field` / :func:`save_field`, and the
stateless :func:`render` returning :class:`RenderOutput`. Conventions are in
``docs/conventions.md``; the rasterizer backends are private modules behind :func:`render`.
"""

from .constants import EPS2D
from .gaussian_field import GaussianField, load_field, save_field
from .render_types import RenderInfo, RenderOutput
from .rendering import has_gsplat, has_numba, render

__all__ = ['EPS2D', 'GaussianField', 'has_gsplat', 'has_numba', 'load_field', 'render',
           'RenderInfo', 'RenderOutput', 'save_field']
