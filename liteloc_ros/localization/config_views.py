# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Settings of what a map's mapping views give a query, sub-configs of ``LocalizerConfig``.

``retrieval`` (starts from the views nearest by global descriptor), ``views`` (starts from
per-view matching to the keyframes), ``keypoints`` (the last step, on the keyframes' real
keypoints) and ``roll`` (turned cameras, upright against the views' mean up); re-exported by
:mod:`liteloc_ros.localization.config`.
"""

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ._checks import check_choice, check_ints, check_non_negative, check_positive, check_unit
from ..networks.matchers import MATCHERS


@dataclass(frozen=True)
class RetrievalConf:
    """
    Starts from the mapping views, when the sparse stage's hypotheses (or the prior) fail.

    The map's mapping views nearest the query by global descriptor
    (:mod:`liteloc_ros.retrieval`) give two more kinds of start: a sparse stage on only the
    landmarks inside their frusta (far fewer wrong matches than against the whole map), then
    the dense stage from each view's own pose, all-vs-all, which matches globally in the
    image and so can turn from a view 20-50 deg away. A map without global descriptors
    skips both. Off by default: on the far-view splits measured they found no right pose a
    default start missed, and on views that see no mapped surface they let wrong ones
    (11-34 cm off) through the dense stage's acceptance.

    :param enabled: try them at all
    :param top_k: mapping views retrieved
    :param covisible: the sparse stage on the landmarks those views see
    :param view_starts: the dense stage from each retrieved view's pose
    :param first_step_m: largest camera-centre move of the first dense iteration from a view
        start (metres; the later ones keep ``dense.max_step_m``)
    :param first_step_deg: largest rotation of that first iteration (degrees; the later ones
        keep ``dense.max_step_deg``)
    :param max_depth_m: a landmark farther than this from a view's camera is not counted as
        seen by it
    """

    _PATH: ClassVar[str] = 'retrieval'

    enabled: bool = False
    top_k: int = 3
    covisible: bool = True
    view_starts: bool = True
    first_step_m: float = 1.0
    first_step_deg: float = 60.0
    max_depth_m: float = 10.0

    def __post_init__(self) -> None:
        check_ints(self, {'top_k': 1})
        check_positive(self, ('first_step_m', 'first_step_deg', 'max_depth_m'))


@dataclass(frozen=True)
class ViewsConf:
    """
    Starts from per-view matching, when the sparse stage's hypotheses fail.

    The query's XFeat keypoints are matched to each of the ``top_k`` keyframes of the map
    (:mod:`liteloc_ros.mapping.view_points`) nearest it by global descriptor, one view at a
    time, with a matcher that holds across 30-60 deg of viewpoint (:mod:`..networks.matchers`);
    the matches, lifted through each keyframe's own 3D points, go to one PnP-RANSAC, as hloc
    and the classical localizers do. A map without view points skips them.

    :param enabled: try them at all
    :param top_k: keyframes retrieved and matched
    :param matcher: ``'lighterglue'`` or ``'mnn'`` (:data:`..networks.matchers.MATCHERS`)
    :param min_confidence: least match probability kept (``lighterglue``)
    :param ratio: distance ratio test (``mnn``; 1.0 disables it)
    :param max_keypoints: most query keypoints
    :param threshold_px: RANSAC threshold of the PnP (pixels at 640 px)
    :param min_inliers: fewest inliers of a pose (and fewest matches to try PnP)
    :param min_inlier_ratio: fewest inliers of a pose as a fraction of the pooled matches
    """

    _PATH: ClassVar[str] = 'views'

    enabled: bool = True
    top_k: int = 3
    matcher: str = 'lighterglue'
    min_confidence: float = 0.1
    ratio: float = 0.9
    max_keypoints: int = 1024
    threshold_px: float = 8.0
    min_inliers: int = 20
    min_inlier_ratio: float = 0.1

    def __post_init__(self) -> None:
        check_ints(self, {'top_k': 1, 'max_keypoints': 8, 'min_inliers': 4})
        check_positive(self, ('threshold_px',))
        check_unit(self, ('min_confidence', 'ratio', 'min_inlier_ratio'))
        check_choice(self, 'matcher', tuple(MATCHERS))


@dataclass(frozen=True)
class KeypointsConf:
    """
    The last step of a single-shot query: its keypoints matched to the keyframes' near its pose.

    Real to real (:mod:`liteloc_ros.localization.keypoint_step`): each point of the keyframes
    nearest the dense pose is matched to the query keypoint of the most similar descriptor
    within ``radius_px`` of where that pose projects it (both ways), and the pose is solved
    again on those matches. It needs the query's keypoints: a map with view points and
    ``views.enabled``.

    :param enabled: run it
    :param keyframes: most keyframes matched, the nearest the dense pose first (in keyframe
        spacings of place and angle, 10 cm and 10 deg, summed)
    :param max_spacings: only keyframes within this many spacings are matched (none: the
        step does not run): their points' depth is the field's, whose error moves them in the
        query with the baseline, and beyond one spacing the step cost far views precision
    :param radius_px: search radius about each projected point (pixels at 640 px)
    :param min_similarity: least descriptor cosine of a match
    :param threshold_px: RANSAC threshold of the PnP (pixels at 640 px)
    :param min_inliers: fewest inliers (and fewest matches) of a refined pose
    :param max_move_m: a refined pose further than this from the dense one is not kept
    :param max_move_deg: see ``max_move_m`` (degrees)
    """

    _PATH: ClassVar[str] = 'keypoints'

    enabled: bool = True
    keyframes: int = 2
    max_spacings: float = 1.0
    radius_px: float = 6.0
    min_similarity: float = 0.5
    threshold_px: float = 2.0
    min_inliers: int = 50
    max_move_m: float = 0.05
    max_move_deg: float = 2.0

    def __post_init__(self) -> None:
        check_ints(self, {'keyframes': 1, 'min_inliers': 4})
        check_positive(self, ('max_spacings', 'radius_px', 'threshold_px', 'max_move_m',
                              'max_move_deg'))
        if not -1.0 <= self.min_similarity <= 1.0:
            raise ValueError(f'{self._PATH}.min_similarity must be a cosine in [-1, 1], got '
                             f'{self.min_similarity!r}')


@dataclass(frozen=True)
class RollConf:
    """
    Turned cameras: the query rectified upright before it is described.

    The descriptors (and the field distilled from them) are not invariant to a rotation about
    the optical axis. Upright is the mapping views' mean up. With a prior pose (or a tracked
    one) the query is turned by that pose's roll against it; without one, or when that
    fails, the query is described turned by each roll hypothesis, and the ``max_tries`` whose
    sparse stage finds the most inliers are localized in that order until one succeeds. A
    map without its mapping views has no up: only the hypotheses are tried.

    :param use_prior: turn the query by its prior's roll when it exceeds ``min_deg``
    :param use_gravity: without a prior, turn the query by the roll of a measured up direction
        (an IMU's gravity) when one is given; the roll hypotheses are then not tried
    :param min_deg: a smaller roll is left alone (the descriptors tolerate it)
    :param hypotheses: image rotations (degrees) tried after an upright query fails; every
        45 degrees, since a roll 45 degrees from the nearest one already loses views; empty:
        none
    :param max_tries: most hypotheses localized (after the ranking; each failed try costs
        a whole localization)
    :param from_matched: a per-view matching start whose own roll exceeds ``min_deg`` is
        refined on the query described again, turned upright by that roll: the keypoint
        matcher holds across a roll that the dense descriptors do not
    """

    _PATH: ClassVar[str] = 'roll'

    use_prior: bool = True
    use_gravity: bool = True
    min_deg: float = 10.0
    hypotheses: tuple = (90.0, -90.0, 180.0, 45.0, -45.0, 135.0, -135.0)
    max_tries: int = 2
    from_matched: bool = True

    def __post_init__(self) -> None:
        check_non_negative(self, ('min_deg', 'max_tries'))
        try:
            angles = tuple(float(a) for a in self.hypotheses)
        except (TypeError, ValueError) as e:
            raise ValueError(f'{self._PATH}.hypotheses must be a list of degrees, got '
                             f'{self.hypotheses!r}') from e
        if not all(np.isfinite(angles)):
            raise ValueError(f'{self._PATH}.hypotheses must be finite, got {angles}')
        object.__setattr__(self, 'hypotheses', angles)
