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

The modules of this package form a ROS-free core; only ``node`` and ``tools`` import rclpy.
"""

import os

# torch's OpenMP workers spin after each parallel region and then starve the numba rasterizer's
# threads (and every other process on a small robot CPU): measured here, one query took 6.6 s of
# CPU time with the default policy and 1.8 s with PASSIVE. It must be set before torch is first
# imported; a value the user set wins.
os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')

__version__ = '0.1.0'
