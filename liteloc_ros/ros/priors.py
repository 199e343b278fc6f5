# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Poses that seed the next frames: the prior topic's latest one and RViz's initial pose.

:class:`Priors` keeps them and hands each frame its own (:meth:`Priors.take`): a pending
initial pose once (it restarts tracking and widens the prior gate by its covariance), else the
latest prior when its stamp is close enough to the frame's. Message checks raise
``ValueError`` with the reason, which the node reports.
"""

from dataclasses import dataclass
from typing import Optional, Tuple

from geometry_msgs.msg import PoseWithCovarianceStamped
import numpy as np

from .convert import pose_from_msg, stamp_to_ns
from .params import Settings
from .transforms import fill_unknown, gate_widening, pose_variances, strip_frame
from ..geometry import invert_pose

__all__ = ['Prior', 'Priors']


@dataclass
class Prior:
    """
    A pose in the map for the frames near its stamp.

    :param stamp_ns: its stamp
    :param T_map: the pose in the map of the camera, or of the base (``of_base``)
    :param of_base: whether ``T_map`` is the base's (it then goes through the camera mount)
    :param widen: widening of the prior gate (m, deg): an initial pose's covariance
    :param initial: an initial pose: it seeds the next frame only and restarts tracking
    """

    stamp_ns: int
    T_map: np.ndarray
    of_base: bool
    widen: Optional[Tuple[float, float]] = None
    initial: bool = False


class Priors:
    """The prior topic's latest pose and a pending initial pose of one configured node."""

    def __init__(self) -> None:
        self.latest: Optional[Prior] = None
        self.initial: Optional[Prior] = None

    def clear(self) -> None:
        """Forget both (``~/relocalize``)."""
        self.latest, self.initial = None, None

    def set_prior(self, msg: PoseWithCovarianceStamped, s: Settings) -> None:
        """
        Keep a prior pose message (of the camera, or of the base with ``prior_frame: base``).

        :raises ValueError: for another frame than the map's or a malformed pose; the last
            prior is dropped then.
        """
        self.latest = None
        frame = strip_frame(msg.header.frame_id)
        if frame and frame != s['map_frame']:
            raise ValueError(f"frame_id '{frame}' is not the map frame '{s['map_frame']}'")
        self.latest = Prior(stamp_to_ns(msg.header.stamp), invert_pose(pose_from_msg(msg)),
                            s['prior_frame'] == 'base')

    def set_initial(self, msg: PoseWithCovarianceStamped, s: Settings, prior_mode: str,
                    last_published: Optional[np.ndarray]) -> Prior:
        """
        Keep RViz's "2D Pose Estimate" (the robot in the map frame), as AMCL takes it.

        :param last_published: the last published pose (``T_map_base``), for the components
            the initial pose leaves unknown (infinite variance).
        :return: the initial pose kept.
        :raises ValueError: why it is ignored.
        """
        frame = strip_frame(msg.header.frame_id)
        if not s['base_frame']:
            raise ValueError('base_frame is not set (an initial pose is the pose of the robot '
                             'base; set base_frame and the camera mount)')
        if frame != s['map_frame']:
            raise ValueError(f"its frame_id '{frame}' is not map_frame '{s['map_frame']}' "
                             '(only poses in the map frame are accepted, as AMCL does)')
        if prior_mode == 'never':
            raise ValueError("prior_mode is 'never'")
        variances = pose_variances(msg.pose.covariance)
        T_map_base = fill_unknown(invert_pose(pose_from_msg(msg)), variances, last_published)
        self.initial = Prior(stamp_to_ns(msg.header.stamp), T_map_base, True,
                             gate_widening(variances), initial=True)
        return self.initial

    def take(self, stamp_ns: int, prior_mode: str, timeout_ns: int) -> Optional[Prior]:
        """
        Pick a frame's prior: a pending initial pose (taken once), else a recent prior.

        :param stamp_ns: the frame's stamp.
        :param prior_mode: ``never`` gives none.
        :param timeout_ns: the latest prior is used within this of the frame's stamp.
        """
        if prior_mode == 'never':
            return None
        initial, self.initial = self.initial, None
        if initial is not None:
            return initial
        prior = self.latest
        if prior is None or abs(stamp_ns - prior.stamp_ns) > timeout_ns:
            return None
        return prior
