# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The node's frames (REP 105): the camera mount, the odometry chain and ``map -> odom``.

:class:`Frames` buffers ``/tf``, ``/tf_static`` and ``nav_msgs/Odometry`` and answers, at an
image stamp: the camera mount ``base_frame -> image frame`` (several hops), ``odom -> base``
(a ``/tf`` chain when there is one, else the odometry topic), the base's motion between two
stamps (what seeds tracking), and keeps the latest ``map -> odom``. Every method is cheap
(no waiting): the executor's callbacks call it and never block on the worker.
"""

import threading
from typing import Dict, List, Optional, Tuple

from nav_msgs.msg import Odometry
import numpy as np
from tf2_msgs.msg import TFMessage

from .params import Settings
from .transforms import map_to_odom, odometry_sample, strip_frame, transform_edges
from ..geometry import invert_pose
from ..tf_buffer import TfBuffer, TransformError

__all__ = ['Frames', 'ODOM_BUFFER_S']

#: Time span of odometry kept for lookups at image stamps (poses arrive seconds late on CPU).
ODOM_BUFFER_S = 30.0


class Frames:
    """
    TF and odometry of one configured node.

    :param settings: the node's configure-time settings (frames, mount, tolerances).
    """

    def __init__(self, settings: Settings) -> None:
        self._s = settings
        self._tol_ns = int(settings['odom_tolerance_s'] * 1e9)
        self._tf = TfBuffer(ODOM_BUFFER_S)            # /tf and /tf_static
        self._odom = TfBuffer(ODOM_BUFFER_S)          # odom_topic's odom_frame -> base_frame
        self._lock = threading.Lock()
        self._map_odom: Optional[np.ndarray] = None
        self._note = ''
        self._source = 'none'

    # --- intake (executor callbacks) ------------------------------------------------------------
    def add_transforms(self, msg: TFMessage, static: bool) -> List[Tuple[object, str]]:
        """
        Buffer every edge of a TF message.

        :return: ``(header, reason)`` of each rejected edge.
        """
        rejected = []
        for (parent, child, stamp, T, error), t in zip(transform_edges(msg), msg.transforms):
            try:
                if T is None:
                    raise ValueError(error)
                self._tf.add(parent, child, stamp, T, static=static)
            except ValueError as e:
                topic = '/tf_static' if static else '/tf'
                rejected.append((t.header, f'transform on {topic} rejected: {e}'))
        return rejected

    def add_odometry(self, msg: Odometry) -> None:
        """Buffer one odometry message. :raises ValueError: when it is malformed."""
        s = self._s
        stamp, T = odometry_sample(msg, s['odom_frame'], s['base_frame'])
        self._odom.add(s['odom_frame'], s['base_frame'], stamp, T)

    # --- lookups --------------------------------------------------------------------------------
    def camera_mount(self, image_frame: str, stamp_ns: int
                     ) -> Tuple[Optional[np.ndarray], str, List[str]]:
        """
        ``base_frame -> camera`` of an image.

        :return: ``(T_base_cam, '', chain)``, or ``(None, why, [])`` while TF does not have it
            (``chain`` is empty for a mount given as a parameter).
        """
        s = self._s
        if s.mount != 'tf':
            return s.T_base_cam, '', []
        base, frame = s['base_frame'], strip_frame(image_frame)
        if not frame:
            return None, ('the image has no frame_id, so the camera mount '
                          f'{base} -> camera cannot be looked up on TF'), []
        try:
            T = self._tf.lookup(base, frame, stamp_ns, self._tol_ns)
            return T, '', self._tf.chain(base, frame)
        except TransformError as e:
            return None, f'waiting for the camera mount {base} -> {frame} on TF: {e}', []

    def lookup(self, target: str, source: str, stamp_ns: int) -> np.ndarray:
        """
        ``T_target_source`` on /tf and /tf_static at a stamp (within ``odom_tolerance_s``).

        :raises TransformError: while TF does not have it
        """
        return self._tf.lookup(target, source, stamp_ns, self._tol_ns)

    def odom_base_at(self, stamp_ns: int) -> Tuple[Optional[np.ndarray], str, str]:
        """``(T_odom_base, source, '')`` at a stamp from a /tf chain or odometry; else why not."""
        s = self._s
        reasons = []
        for source, buf in (('tf', self._tf), ('odometry', self._odom)):
            frames = buf.frames()
            if s['odom_frame'] not in frames or s['base_frame'] not in frames:
                continue
            try:
                return buf.lookup(s['odom_frame'], s['base_frame'], stamp_ns,
                                  self._tol_ns), source, ''
            except TransformError as e:
                reasons.append(f'{source}: {e}')
        return None, 'none', '; '.join(reasons) or (
            f"no {s['odom_frame']} -> {s['base_frame']} received on /tf or "
            f"'{s['odom_topic']}'")

    def base_motion(self, from_ns: int, to_ns: int) -> Optional[np.ndarray]:
        """
        Return the base's motion between two stamps by odometry, ``T_base(from)_base(to)``.

        :return: the 4x4 motion, or None when odometry does not cover both stamps.
        """
        if not self._s['base_frame']:
            return None
        T_a, _, _ = self.odom_base_at(from_ns)
        T_b, _, _ = self.odom_base_at(to_ns)
        if T_a is None or T_b is None:
            return None
        return invert_pose(T_a) @ T_b

    # --- map -> odom ----------------------------------------------------------------------------
    def update_map_to_odom(self, stamp_ns: int, T_map_base: np.ndarray) -> str:
        """Recompute ``map -> odom`` from a base pose; the reason when it cannot ('' if done)."""
        T_odom_base, source, why = self.odom_base_at(stamp_ns)
        with self._lock:
            if T_odom_base is None:
                self._note = f'no map -> odom update ({why})'
                return self._note
            self._map_odom = map_to_odom(T_map_base, T_odom_base)
            self._note, self._source = '', source
        return ''

    def map_to_odom(self) -> Optional[np.ndarray]:
        """Return the latest ``map -> odom`` (None before the first update)."""
        with self._lock:
            return self._map_odom

    def diagnostics(self) -> Dict[str, str]:
        """Key-values for ``/diagnostics``: whether map -> odom is published, from what."""
        with self._lock:
            values = {'map_to_odom': 'published' if self._map_odom is not None else 'none',
                      'odom_source': self._source}
            if self._note:
                values['map_to_odom_note'] = self._note
        return values
