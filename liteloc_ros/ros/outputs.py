# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
What the node publishes: pose, status, ``map -> odom``, path, map cloud, debug image, diagnostics.

:class:`Outputs` owns the lifecycle publishers of one configured node (QoS chosen per stream:
the pose and the map cloud are state for late joiners, RELIABLE + TRANSIENT_LOCAL, depth 1;
``/tf`` as tf2 publishes it). Outputs nobody listens to cost nothing: the path and the debug
image are converted only while subscribed.
"""

from collections import deque
import math
import time
from typing import Any, Deque, Dict, Optional

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from liteloc_msgs.msg import LocalizationStatus
from nav_msgs.msg import Path as NavPath
import numpy as np
from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, PointCloud2
from std_msgs.msg import Header
from tf2_msgs.msg import TFMessage
import torch

from .convert import draw_inliers, point_cloud, pose_to_msg, rgb_to_image
from .params import Settings
from .transforms import transform_stamped
from ..camera import Camera

__all__ = ['diagnostic_array', 'LATCHED', 'Outputs', 'PATH_MAX_POSES']

#: ``~/path`` keeps the last this many accepted poses.
PATH_MAX_POSES = 1000
#: Seed of the ``~/map_cloud`` subsample (the same map always gives the same cloud).
MAP_CLOUD_SEED = 0
#: State for late joiners (the pose, the map cloud): RELIABLE + TRANSIENT_LOCAL, depth 1.
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


class Outputs:
    """
    The publishers of one configured node; destroyed by :meth:`destroy`.

    :param node: the lifecycle node that owns them.
    :param settings: its configure-time settings (topics, frames, ``publish_tf``).
    """

    def __init__(self, node: Any, settings: Settings) -> None:
        self._node, self._s = node, settings
        lifecycle = node.create_lifecycle_publisher
        self._pubs = {
            'pose': lifecycle(PoseWithCovarianceStamped, settings['pose_topic'], LATCHED),
            'status': lifecycle(LocalizationStatus, settings['status_topic'], 10),
            'cloud': lifecycle(PointCloud2, '~/map_cloud', LATCHED),
            'path': lifecycle(NavPath, '~/path', 10),
            'debug': lifecycle(Image, '~/debug_image', 1)}
        if settings['publish_tf']:
            self._pubs['tf'] = lifecycle(TFMessage, '/tf', QoSProfile(depth=100))
        self._path: Deque[PoseStamped] = deque(maxlen=PATH_MAX_POSES)
        self._debug_last = -math.inf      # monotonic time of the last ~/debug_image
        self.debug_images = 0             # ~/debug_image messages sent

    def destroy(self) -> None:
        """Destroy every publisher."""
        for pub in self._pubs.values():
            self._node.destroy_lifecycle_publisher(pub)
        self._pubs = {}

    def status(self, msg: LocalizationStatus) -> None:
        """Publish one frame's status."""
        self._pubs['status'].publish(msg)

    def pose(self, T_cw: np.ndarray, covariance: np.ndarray, header: Header) -> None:
        """
        Publish an accepted pose and append it to ``~/path``.

        :param T_cw: world -> published frame (the camera, or the base).
        :param covariance: its 6x6 covariance.
        :param header: stamp (the image's) and ``map_frame``.
        :raises ValueError: for a covariance an EKF cannot use (nothing is published).
        """
        msg = pose_to_msg(T_cw, covariance, header)
        self._pubs['pose'].publish(msg)
        stamped = PoseStamped(header=header)
        stamped.pose = msg.pose.pose
        self._path.append(stamped)
        pub = self._pubs['path']
        if pub.get_subscription_count() > 0:
            pub.publish(NavPath(header=header, poses=list(self._path)))

    def debug(self, image: np.ndarray, camera: Camera, result: Any, header: Header) -> None:
        """``~/debug_image`` of an accepted frame, while subscribed, at most ``debug_rate``."""
        pub, rate = self._pubs['debug'], float(self._node.get_parameter('debug_rate').value)
        now = time.monotonic()
        if (rate <= 0 or now - self._debug_last < 1.0 / rate or pub.get_subscription_count() == 0
                or getattr(result, 'inliers_uv', None) is None):
            return
        self._debug_last = now
        drawn = draw_inliers(image, camera, np.asarray(result.T_cw), result.inliers_uv,
                             result.inliers_xyz, result.working_camera)
        pub.publish(rgb_to_image(drawn, header))
        self.debug_images += 1

    def map_cloud(self, localizer: Any) -> Optional[str]:
        """Publish ``~/map_cloud`` (Gaussian centres, intensity = opacity); what was sent."""
        limit = int(self._s['map_cloud_points'])
        field = getattr(getattr(localizer, 'map', None), 'field', None)
        if limit <= 0 or field is None:
            return None
        xyz = field.means.detach().cpu().numpy()
        opacity = torch.sigmoid(field.opacity_logits.detach()).cpu().numpy()
        if len(xyz) > limit:
            rng = np.random.default_rng(MAP_CLOUD_SEED)
            keep = np.sort(rng.choice(len(xyz), limit, replace=False))
            xyz, opacity = xyz[keep], opacity[keep]
        header = Header(stamp=self._node.get_clock().now().to_msg(),
                        frame_id=self._s['map_frame'])
        self._pubs['cloud'].publish(point_cloud(xyz, opacity, header))
        return f'~/map_cloud: {len(xyz)} of {len(field.means)} Gaussian centres'

    def map_to_odom(self, T_map_odom: Optional[np.ndarray]) -> None:
        """Publish ``map -> odom`` on ``/tf``, stamped now + ``transform_tolerance``."""
        pub = self._pubs.get('tf')
        if pub is None or T_map_odom is None:
            return
        s = self._s
        stamp = self._node.get_clock().now() + Duration(seconds=float(s['transform_tolerance']))
        header = Header(stamp=stamp.to_msg(), frame_id=s['map_frame'])
        pub.publish(TFMessage(transforms=[transform_stamped(T_map_odom, header,
                                                            s['odom_frame'])]))


def diagnostic_array(name: str, level: int, message: str, hardware_id: str,
                     values: Dict[str, Any], stamp: Any) -> DiagnosticArray:
    """
    One ``DiagnosticStatus`` as a ``DiagnosticArray``; floats are written with 4 decimals.

    :param stamp: ``builtin_interfaces/Time`` of the array.
    """
    status = DiagnosticStatus(
        level=level, name=name, message=message, hardware_id=hardware_id,
        values=[KeyValue(key=k, value=f'{v:.4f}' if isinstance(v, float) else str(v))
                for k, v in values.items()])
    array = DiagnosticArray(status=[status])
    array.header.stamp = stamp
    return array
