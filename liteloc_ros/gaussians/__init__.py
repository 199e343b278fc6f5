# Copyright 2026 The liteloc_ros Authors
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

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
