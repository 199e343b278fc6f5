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
LiteLoc visual localization on a compact colour-free Gaussian feature map.

Two pipelines, ``mapping`` and ``localization``, over one Gaussian field and renderer
(``gaussians``), with a thin ROS 2 layer (``ros``), the only subpackage that imports rclpy or
ROS messages. Entry point of the library: ``from liteloc_ros.localization import Localizer``.
"""

import os

# torch's OpenMP workers spin after each parallel region and starve the numba rasterizer's
# threads (docs/decisions/localization.md). It must be set before torch is first imported, so
# this module imports nothing heavy; a value the user set wins.
os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')

__version__ = '0.1.0'
