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
Dataset readers into one common form: 7-Scenes, COLMAP, Cambridge Landmarks, NeRF.

``load_dataset(path)`` detects the layout (:mod:`.loader`, formats :data:`FORMATS`); see
:mod:`.base` for :class:`Frame` and :class:`Dataset`, and each reader module for its layout and
conventions. A robot's rosbag2 recording is read by :func:`.rosbag.read_bag` (``liteloc-map
--bag``), which needs topics and frames rather than a path alone.
"""

from .base import Dataset, DatasetError, Frame, read_depth, read_image
from .loader import detect_format, FORMATS, load_dataset

__all__ = ['Dataset', 'DatasetError', 'detect_format', 'Frame', 'FORMATS', 'load_dataset',
           'read_depth', 'read_image']
