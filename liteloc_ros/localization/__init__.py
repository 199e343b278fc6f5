# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Localization pipeline: one query image to a camera pose against a LiteLoc map.

Entry point: ``from liteloc_ros.localization import Localizer, LocalizerConfig``; the
configuration nests one sub-config per stage (``config``, presets by :func:`get_conf`). The
stages (sparse matching, dense matching, condensing, PnP, covariance) are modules of their own;
``tracking`` (:class:`Tracker`) localizes a video frame to frame on top of a localizer;
``evaluate`` is ``liteloc-eval``.
"""

from .config import (CoarseConf, CondenseConf, confs, DenseConf, FineConf, get_conf,
                     LocalizerConfig, PnPConf, PriorConf, RetrievalConf, RollConf, SparseConf,
                     TrackingConf, with_overrides)
from .dense_view import DenseView
from .localizer import Localizer
from .results import DenseAttempt, LocalizationResult, QueryFeatures
from .tracking import Tracker

__all__ = ['CoarseConf', 'CondenseConf', 'confs', 'DenseAttempt', 'DenseConf', 'DenseView',
           'FineConf', 'get_conf', 'LocalizationResult', 'Localizer', 'LocalizerConfig',
           'PnPConf', 'PriorConf', 'QueryFeatures', 'RetrievalConf', 'RollConf', 'SparseConf',
           'Tracker', 'TrackingConf', 'with_overrides']
