# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
A ROS-free TF tree: time-stamped parent -> child edges, looked up as chains of several hops.

It behaves like tf2's buffer for the cases the mapper (reading ``/tf`` and ``/tf_static`` from
a bag) and the node need, without importing ROS: each child frame has one parent; a lookup
walks up from both frames to their common ancestor and composes the edges on the way; a dynamic
edge is interpolated at the query stamp (linear in translation, slerp in rotation); a static
edge is timeless. Frame names lose tf1's leading ``/``.

Transforms are 4x4 float64 matrices named ``T_<to>_<from>`` (``docs/conventions.md``):
``T_parent_child`` maps points in the child frame into the parent frame, i.e. it is the child's
pose in the parent, as a ``geometry_msgs/TransformStamped`` with ``header.frame_id = parent``
and ``child_frame_id = child`` carries it.
"""

import bisect
import threading
from typing import Dict, List, Optional, Set, Tuple

import numpy as np

from .geometry import interpolate_pose, invert_pose


class TransformError(LookupError):
    """A lookup has no answer; the message names the missing edge or frames and the stamp."""


def _frame(name: str) -> str:
    """Frame name without tf1's leading slash and surrounding blanks."""
    return str(name).strip().lstrip('/')


def _stamp_s(stamp_ns: int) -> str:
    return f'{stamp_ns * 1e-9:.9f} s'


class _Edge:
    """Samples of one dynamic parent -> child edge, in stamp order."""

    __slots__ = ('stamps', 'poses')

    def __init__(self) -> None:
        self.stamps: List[int] = []
        self.poses: List[np.ndarray] = []

    def insert(self, stamp_ns: int, T: np.ndarray, max_age_ns: Optional[int]) -> None:
        i = bisect.bisect_left(self.stamps, stamp_ns)
        if i < len(self.stamps) and self.stamps[i] == stamp_ns:
            self.poses[i] = T
        else:
            self.stamps.insert(i, stamp_ns)
            self.poses.insert(i, T)
        if max_age_ns is not None:
            cut = bisect.bisect_left(self.stamps, self.stamps[-1] - max_age_ns)
            if cut:
                del self.stamps[:cut], self.poses[:cut]

    def at(self, stamp_ns: int, tolerance_ns: int) -> Optional[np.ndarray]:
        """Pose at ``stamp_ns`` (interpolated inside the sample range, held within tolerance)."""
        stamps = self.stamps
        i = bisect.bisect_left(stamps, stamp_ns)
        if i < len(stamps) and stamps[i] == stamp_ns:
            return self.poses[i]
        if 0 < i < len(stamps):
            s = (stamp_ns - stamps[i - 1]) / (stamps[i] - stamps[i - 1])
            return interpolate_pose(self.poses[i - 1], self.poses[i], s)
        k = 0 if i == 0 else len(stamps) - 1
        if abs(stamps[k] - stamp_ns) <= tolerance_ns:
            return self.poses[k]
        return None


class TfBuffer:
    """
    Parent -> child transforms, static and time-stamped, composed into chains. Thread-safe.

    :param max_age_s: dynamic samples older than this before the newest sample of their edge
        are dropped; ``None`` keeps everything (a bag read once), a node passes e.g. 10 s.
    """

    def __init__(self, max_age_s: Optional[float] = None) -> None:
        if max_age_s is not None and not max_age_s > 0:
            raise ValueError(f'max_age_s must be positive or None, got {max_age_s}')
        self._max_age_ns = None if max_age_s is None else int(round(max_age_s * 1e9))
        self._parent: Dict[str, str] = {}
        self._static: Dict[str, np.ndarray] = {}
        self._dynamic: Dict[str, _Edge] = {}
        self._lock = threading.Lock()

    def add(self, parent: str, child: str, stamp_ns: int, T_parent_child: np.ndarray,
            static: bool = False) -> None:
        """
        Add one sample of the edge ``parent -> child``.

        :param parent: parent frame (``header.frame_id``).
        :param child: child frame (``child_frame_id``).
        :param stamp_ns: stamp in nanoseconds; ignored for a static edge.
        :param T_parent_child: 4x4 rigid transform, child points -> parent points.
        :param static: a timeless edge (``/tf_static``); a new value replaces the old one.
        :raises ValueError: empty or equal frame names, a matrix that is not a finite 4x4
            rigid transform, a child that already has another parent, or an edge that changes
            between static and dynamic.
        """
        parent, child = _frame(parent), _frame(child)
        if not parent or not child:
            raise ValueError(f"transform with an empty frame name: '{parent}' -> '{child}'")
        if parent == child:
            raise ValueError(f"transform from frame '{child}' to itself")
        T = np.array(T_parent_child, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"transform '{parent}' -> '{child}' is not a finite 4x4 matrix")
        R = T[:3, :3]
        if (not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0])
                or not np.allclose(R.T @ R, np.eye(3), atol=1e-6)):
            raise ValueError(f"transform '{parent}' -> '{child}' is not rigid")
        with self._lock:
            known = self._parent.get(child)
            if known is not None and known != parent:
                raise ValueError(f"frame '{child}' already has parent '{known}', "
                                 f"not '{parent}' (a TF frame has one parent)")
            if known is not None and static != (child in self._static):
                kind = 'static' if child in self._static else 'dynamic'
                raise ValueError(f"edge '{parent}' -> '{child}' is {kind} already")
            self._parent[child] = parent
            if static:
                self._static[child] = T
            else:
                self._dynamic.setdefault(child, _Edge()).insert(int(stamp_ns), T,
                                                                self._max_age_ns)

    def frames(self) -> Set[str]:
        """Return every frame named by an edge, parents and children."""
        with self._lock:
            return set(self._parent) | set(self._parent.values())

    def chain(self, target: str, source: str) -> List[str]:
        """
        Frames from ``target`` to ``source`` through their common ancestor, both included.

        :raises TransformError: a frame is unknown or the two are not connected.
        """
        with self._lock:
            up_t, up_s = self._path(_frame(target), _frame(source))
        return up_t + up_s[::-1][1:]

    def lookup(self, target: str, source: str, stamp_ns: int,
               tolerance_ns: int = 0) -> np.ndarray:
        """
        Transform from ``source`` into ``target`` at a stamp.

        :param target: frame the result maps into (e.g. ``map``).
        :param source: frame the result maps from (e.g. ``camera_optical_frame``).
        :param stamp_ns: query stamp, nanoseconds.
        :param tolerance_ns: how far outside a dynamic edge's sample range the stamp may be;
            there the nearest sample is held (never extrapolated).
        :return: 4x4 ``T_target_source`` (the source frame's pose in the target frame).
        :raises TransformError: an unknown frame, no chain between the two (naming the frame
            where each side's chain ends), or a dynamic edge with no sample near enough
            (naming the edge, its sample range and the stamp).
        """
        target, source = _frame(target), _frame(source)
        stamp_ns, tolerance_ns = int(stamp_ns), int(tolerance_ns)
        with self._lock:
            up_t, up_s = self._path(target, source)
            T_anc_target = self._compose(up_t, stamp_ns, tolerance_ns)
            T_anc_source = self._compose(up_s, stamp_ns, tolerance_ns)
        return invert_pose(T_anc_target) @ T_anc_source

    def can_transform(self, target: str, source: str, stamp_ns: int,
                      tolerance_ns: int = 0) -> bool:
        """Return whether :meth:`lookup` with the same arguments has an answer."""
        try:
            self.lookup(target, source, stamp_ns, tolerance_ns)
        except TransformError:
            return False
        return True

    # -- internals, called with the lock held ----------------------------------------------

    def _up(self, frame: str) -> List[str]:
        """``frame``, its parent, ..., up to the root of its tree."""
        path = [frame]
        while path[-1] in self._parent:
            path.append(self._parent[path[-1]])
        return path

    def _path(self, target: str, source: str) -> Tuple[List[str], List[str]]:
        """Both frames' chains up to their common ancestor (their last element)."""
        if target == source:
            return [target], [source]
        known = set(self._parent) | set(self._parent.values())
        for f in (target, source):
            if f not in known:
                raise TransformError(f"frame '{f}' is not in the TF tree "
                                     f"(known: {', '.join(sorted(known)) or 'none'})")
        up_t, up_s = self._up(target), self._up(source)
        common = set(up_t) & set(up_s)
        if not common:
            raise TransformError(
                f"no TF chain from '{source}' to '{target}': the chain up from '{source}' "
                f"ends at '{up_s[-1]}', the chain up from '{target}' ends at '{up_t[-1]}' "
                f"(an edge to '{up_s[-1]}' or '{up_t[-1]}' is missing)")
        anc = next(f for f in up_t if f in common)
        return up_t[:up_t.index(anc) + 1], up_s[:up_s.index(anc) + 1]

    def _compose(self, up: List[str], stamp_ns: int, tolerance_ns: int) -> np.ndarray:
        """``T_ancestor_frame`` of a chain ``[frame, parent, ..., ancestor]``."""
        T = np.eye(4)
        for child in up[:-1]:
            T = self._edge(child, stamp_ns, tolerance_ns) @ T
        return T

    def _edge(self, child: str, stamp_ns: int, tolerance_ns: int) -> np.ndarray:
        static = self._static.get(child)
        if static is not None:
            return static
        edge = self._dynamic[child]
        T = edge.at(stamp_ns, tolerance_ns)
        if T is None:
            first, last = edge.stamps[0], edge.stamps[-1]
            gap = first - stamp_ns if stamp_ns < first else stamp_ns - last
            raise TransformError(
                f"edge '{self._parent[child]}' -> '{child}' has no sample at stamp "
                f'{_stamp_s(stamp_ns)}: its samples span {_stamp_s(first)} to {_stamp_s(last)}, '
                f'{gap * 1e-9:.3f} s away (tolerance {tolerance_ns * 1e-9:.3f} s)')
        return T
