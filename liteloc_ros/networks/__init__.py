# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Networks both pipelines run: the dense descriptor extractor and the scene-specific detector."""

from .detector import detect, SceneDetector
from .features import DescriptorExtractor

__all__ = ['DescriptorExtractor', 'detect', 'SceneDetector']
