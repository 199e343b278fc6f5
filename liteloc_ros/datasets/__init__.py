# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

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
