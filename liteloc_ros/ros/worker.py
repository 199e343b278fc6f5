# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The node's compute side: one thread that owns the localizer, and what keeps it fed.

:class:`FrameWorker` is that thread: the executor's callbacks only hand it frames through a
:class:`LatestSlot` (a frame that arrives while another waits replaces it and is counted as
dropped), it decodes them (a dropped frame costs no decode), warms the localizer up on
itself, tracks (the last pose moved by odometry, else by the motion model) and hands every
result back through a callback. What else decides whether it gets the CPU when a frame
arrives:

- :func:`apply_thread_budget`: torch's, numba's and faiss' thread pools sized to the cores
  this process may run on (its CPU affinity), not to every core of the machine;
- :func:`freeze_heap`: after the warm-up, every object alive (torch, numba, OpenCV, rclpy and
  the map) is moved out of the collector's reach, so a full collection scans only what frames
  allocate (a full collection took 150-270 ms before, 14 us after, here); then
  :meth:`LatestSlot.get` runs one whenever the worker goes idle;
- :class:`StallWatch`: a frame whose stage takes more than :data:`STALL_FACTOR` times that
  stage's running median is a stall, reported with what the stage did
  (:mod:`liteloc_ros.localization.profiling`).
"""

from collections import deque
from dataclasses import dataclass
import gc
import os
import statistics
import threading
import time
from typing import Any, Callable, Deque, Dict, Optional, Tuple

import numpy as np
import torch

from ..camera import Camera
from ..geometry import invert_pose
from ..localization.config import with_overrides
from ..localization.localizer import Localizer
from ..localization.profiling import FrameUse, profile_frame
from ..localization.tracking import Tracker, warm_up as warm_up_tracker
from ..localization.warm_up import WARM_UP_CAMERA

try:  # optional: numba's kernels and faiss' condensing have fallbacks
    import numba
except ImportError:  # pragma: no cover - numba is pinned
    numba = None
try:
    import faiss
except ImportError:  # pragma: no cover - faiss-cpu is pinned
    faiss = None

__all__ = ['apply_thread_budget', 'available_cores', 'FrameWorker', 'freeze_heap', 'Job',
           'LatestSlot', 'STALL_FACTOR', 'StallWatch']

#: A stage longer than this many times its running median is a stall.
STALL_FACTOR = 3.0
#: Frames in each stage's running median.
STALL_WINDOW = 50
#: Frames a stage must have run before it can stall (its median means something).
STALL_MIN_FRAMES = 5
#: The idle collection runs once the worker has waited this long without a frame.
IDLE_COLLECT_S = 0.02


def available_cores() -> int:
    """Return the number of cores this process may run on (its CPU affinity)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def apply_thread_budget(threads: int = 0) -> int:
    """
    Size torch's, numba's and faiss' thread pools to one budget.

    :param threads: threads per pool; 0: the cores of this process's CPU affinity.
    :return: the budget applied.
    """
    budget = threads if threads > 0 else available_cores()
    torch.set_num_threads(budget)
    if numba is not None:
        numba.set_num_threads(min(budget, numba.config.NUMBA_NUM_THREADS))
    if faiss is not None:
        faiss.omp_set_num_threads(budget)
    return budget


def freeze_heap() -> int:
    """
    Collect once, then freeze every object alive now out of the collector's reach.

    Called after the warm-up: later full collections scan only what frames allocate, so no
    collection stops the worker for the size of torch's and numba's module state.

    :return: the number of objects frozen.
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


class LatestSlot:
    """
    A thread-safe mailbox of length 1: :meth:`put` replaces what has not been taken yet.

    The consumer always gets the newest item; replaced items are counted in :attr:`dropped`.
    With :attr:`collect_when_idle` (set once the heap is frozen, when a full collection costs
    milliseconds), the first :meth:`get` that finds nothing for :data:`IDLE_COLLECT_S` after an
    item runs a full collection, outside the lock, so that none has to run during a frame.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Optional[Any] = None
        self._closed = False
        self._collected = False           # the consumer's: collected since its last item
        self.collect_when_idle = False
        self.dropped = 0

    def put(self, item: Any) -> bool:
        """
        Offer an item, replacing a waiting one.

        :return: ``True`` when a waiting item was replaced (dropped).
        """
        with self._cond:
            replaced = self._item is not None
            self.dropped += int(replaced)
            self._item = item
            self._cond.notify()
            return replaced

    def get(self, timeout: float) -> Optional[Any]:
        """
        Take the waiting item, waiting up to ``timeout`` seconds.

        :return: the item, or ``None`` on timeout, when closed, or after an idle collection.
        """
        collect = self.collect_when_idle and not self._collected
        with self._cond:
            if self._item is None and not self._closed:
                self._cond.wait(min(timeout, IDLE_COLLECT_S) if collect else timeout)
            item, self._item = self._item, None
        if item is not None:
            self._collected = False
        elif collect:
            self._collected = True
            gc.collect()              # idle and unlocked: no frame and no put() waits for it
        return item

    def clear(self) -> None:
        """Drop the waiting item (not counted as dropped) and reopen the slot."""
        with self._cond:
            self._item = None
            self._closed = False

    def close(self) -> None:
        """Wake the consumer; later :meth:`get` calls return at once."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class StallWatch:
    """Running per-stage medians of the worker's frames; says which frames stalled, and why."""

    def __init__(self) -> None:
        self._walls: Dict[str, Deque[float]] = {}
        self.stalls = 0
        self.last_stall = ''
        self.worst_s = 0.0

    def observe(self, use: FrameUse) -> str:
        """
        Add one frame's profile.

        :return: '' or, for a stall, what its slowest over-long stage did.
        """
        over = []
        for name, stage in use.stages.items():
            walls = self._walls.setdefault(name, deque(maxlen=STALL_WINDOW))
            if len(walls) >= STALL_MIN_FRAMES:
                median = statistics.median(walls)
                if stage.wall_s > STALL_FACTOR * median and stage.wall_s > 0.005:
                    over.append((stage.wall_s / median, name, stage, median))
            walls.append(stage.wall_s)
        self.worst_s = max(self.worst_s, use.total.wall_s)
        if not over:
            return ''
        ratio, name, stage, median = max(over, key=lambda o: o[0])
        self.stalls += 1
        self.last_stall = (f'stall: {stage.describe(name)}; {ratio:.1f}x its median of '
                           f'{median * 1e3:.0f} ms')
        return self.last_stall


@dataclass
class Job:
    """
    One frame handed to the worker.

    :param header: the image's header (returned with the result)
    :param stamp_ns: its stamp
    :param decode: returns the RGB image (run by the worker); raises ``ValueError``
    :param camera: the frame's camera (its CameraInfo)
    :param prior_T_cw: a prior pose of the camera (a prior topic, an initial pose) or None
    :param received: ``time.monotonic()`` at receipt
    :param note: text added to the frame's status reason
    :param T_base_cam: the camera mount (None without ``base_frame``)
    :param widen: widening of the prior gate (m, deg) for this frame
    :param restart: restart tracking from the prior (an initial pose)
    :param up: the up direction in the camera's axes (an IMU's gravity) or None
    :param image: the decoded image (set by the worker)
    """

    header: Any
    stamp_ns: int
    decode: Callable[[], np.ndarray]
    camera: Camera
    prior_T_cw: Optional[np.ndarray]
    received: float
    note: str = ''
    T_base_cam: Optional[np.ndarray] = None
    widen: Optional[Tuple[float, float]] = None
    restart: bool = False
    up: Optional[np.ndarray] = None
    image: Optional[np.ndarray] = None


@dataclass
class _Track:
    """The last tracked pose, for the odometry prior of the next frame."""

    stamp_ns: int
    T_cw: np.ndarray
    T_base_cam: np.ndarray


class FrameWorker:
    """
    The compute thread of a node: owns the localizer, localizes one frame at a time.

    :param finish: ``(job, result, use, queue_wait, error)`` for every decoded frame, on the
        worker thread: ``result`` is the ``LocalizationResult`` (None on an error), ``error``
        ``('bad_input' | 'lost', reason)`` or None
    :param reject: ``(job, reason)`` for a frame whose image is unusable
    :param tracking: returns whether frame-to-frame tracking is on (a runtime parameter)
    :param base_motion: ``(from_ns, to_ns) -> T_base(from)_base(to)`` by odometry, or None
    :param log: ``(level, message)``, level ``'info'`` or ``'warning'``
    """

    def __init__(self, finish: Callable[..., None], reject: Callable[[Job, str], None],
                 tracking: Callable[[], bool],
                 base_motion: Callable[[int, int], Optional[np.ndarray]],
                 log: Callable[[str, str], None]) -> None:
        self._finish, self._reject, self._tracking = finish, reject, tracking
        self._base_motion, self._log = base_motion, log
        self.lock = threading.Lock()          # held around each frame and by a map swap
        self.localizer: Optional[Any] = None
        self.slot = LatestSlot()
        self.stalls = StallWatch()
        self.odometry_priors = 0
        self._relocalize = threading.Event()
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._tracker: Optional[Tracker] = None
        self._track: Optional[_Track] = None
        self._warmed: Optional[Tuple[int, int]] = None     # image size warmed up for
        self._ready = threading.Event()                      # the first warm-up is done

    @property
    def running(self) -> bool:
        """Return whether the thread runs (between :meth:`start` and :meth:`stop`)."""
        return self._thread is not None

    @property
    def stopping(self) -> bool:
        """Return whether :meth:`stop` was called (results are then not published)."""
        return self._stop.is_set()

    def start(self, camera: Optional[Camera]) -> None:
        """Start the thread; it warms up for ``camera`` (None: a default) before any frame."""
        self._stop.clear()
        self._ready.clear()
        self.slot.clear()
        self._thread = threading.Thread(target=self._work, args=(camera,),
                                        name='liteloc-worker', daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 30.0) -> None:
        """Stop the thread and wait for it (finishing the frame in progress)."""
        self._stop.set()
        self.slot.close()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
        self._thread = None

    def swap(self, localizer: Optional[Any], relocalize: bool = False) -> None:
        """
        Use another localizer from the next frame on (None frees it); tracking restarts.

        :param relocalize: the next frame also drops its prior and runs the sparse stage
        """
        with self.lock:
            self.localizer, self._tracker, self._track = localizer, None, None
            if relocalize:
                self._relocalize.set()

    def relocalize(self) -> None:
        """Forget the track and the frame's prior: the next frame runs the sparse stage."""
        self._relocalize.set()

    def wait_ready(self, timeout: float) -> bool:
        """Wait for the first warm-up (a subscriber may start sending then); False on timeout."""
        return self._ready.wait(timeout)

    def _work(self, camera: Optional[Camera]) -> None:
        try:
            self._warm_up(camera)
        finally:
            self._ready.set()
        while not self._stop.is_set():
            job = self.slot.get(timeout=0.1)
            if job is not None:
                self._process(job)

    def _warm_up(self, camera: Optional[Camera]) -> None:
        """
        Warm the localizer up on this thread for a camera's image size, once per size.

        The kernels and this thread's pools are the same for every map, so another map
        (``swap``) needs no new warm-up. Then freeze the heap out of the collector's reach
        (:func:`freeze_heap`).
        """
        with self.lock:
            loc = self.localizer
            camera = camera or WARM_UP_CAMERA
            if not isinstance(loc, Localizer) or self._warmed == camera.size:
                return
            t0 = time.monotonic()
            try:
                warm_up_tracker(self._tracker_for(loc), camera)
            except Exception as e:  # noqa: B902 - a failed warm-up must not stop the worker
                self._log('warning', f'warm-up failed: {type(e).__name__}: {e}')
            self._warmed = camera.size
        frozen = freeze_heap()
        self.slot.collect_when_idle = True
        w, h = camera.size
        self._log('info', f'warm-up on the worker thread ({w}x{h}) in '
                          f'{time.monotonic() - t0:.2f} s; {frozen} objects frozen out of the '
                          'garbage collector')

    def _tracker_for(self, localizer: Localizer) -> Tracker:
        if self._tracker is None or self._tracker.localizer is not localizer:
            self._tracker, self._track = Tracker(localizer), None
        return self._tracker

    def _process(self, job: Job) -> None:
        """Decode, localize and hand back one frame."""
        queue_wait = time.monotonic() - job.received
        try:
            job.image = job.decode()
            h, w = job.image.shape[:2]
            if (w, h) != job.camera.size:
                raise ValueError(f'image is {w}x{h} but CameraInfo says '
                                 f'{job.camera.width}x{job.camera.height}')
        except ValueError as e:
            self._reject(job, str(e))
            return
        self._warm_up(job.camera)
        use, result, error = FrameUse(), None, None
        try:
            with self.lock:
                if self.localizer is None:
                    return
                with profile_frame() as use:
                    result = self._run(job)
        except ValueError as e:  # the core rejects an input it cannot use
            error = ('bad_input', str(e))
        except Exception as e:  # noqa: B902 - one bad frame must not stop the node
            self._log('warning', f'localizer raised on a frame: {type(e).__name__}: {e}')
            error = ('lost', f'localizer error: {type(e).__name__}: {e}')
        self._finish(job, result, use, queue_wait, error)

    def _run(self, job: Job) -> Any:
        """
        Localize one frame (the lock held, so a map swap happens between two frames).

        A pending relocalize request forgets the track and drops the prior, so this frame runs
        the sparse stage; an initial pose restarts the track from itself, with the prior gate
        widened by its covariance for this frame.
        """
        prior = job.prior_T_cw
        relocalize = self._relocalize.is_set()
        if relocalize:
            self._relocalize.clear()
            prior = None
        localizer = self.localizer
        base_config = getattr(localizer, 'config', None)
        widened = None
        if job.widen is not None and prior is not None and base_config is not None:
            widened = with_overrides(base_config, {
                'prior.max_translation_m': base_config.prior.max_translation_m + job.widen[0],
                'prior.max_rotation_deg': base_config.prior.max_rotation_deg + job.widen[1]})
            localizer.config = widened
        try:
            return self._localize(localizer, job, prior, relocalize)
        finally:
            if widened is not None and localizer.config is widened:   # not changed meanwhile
                localizer.config = base_config

    def _localize(self, localizer: Any, job: Job, prior: Optional[np.ndarray],
                  relocalize: bool) -> Any:
        """Track (a :class:`Tracker` over a real :class:`Localizer`) or localize single-shot."""
        if not (self._tracking() and isinstance(localizer, Localizer)):
            self._tracker, self._track = None, None
            return localizer.localize(job.image, job.camera, prior_T_cw=prior, up=job.up)
        tracker = self._tracker_for(localizer)
        if relocalize or job.restart:
            tracker.reset()
        tracker.conf = localizer.config.tracking       # tracking_max_gap_s at runtime
        if prior is None:
            prior = self._odometry_prior(tracker, job)
        result = tracker.step(job.image, job.camera, job.stamp_ns * 1e-9, prior_T_cw=prior,
                              up=job.up)
        if result.success and tracker.tracking and job.T_base_cam is not None:
            self._track = _Track(job.stamp_ns, np.asarray(result.T_cw), job.T_base_cam)
        elif not tracker.tracking:
            self._track = None
        if relocalize:
            result.fallback_reason = 'relocalization requested (~/relocalize)'
        elif job.restart:
            result.fallback_reason = 'initial pose (initialpose)'
        return result

    def _odometry_prior(self, tracker: Tracker, job: Job) -> Optional[np.ndarray]:
        """Move the last tracked pose by the base's odometry to this frame (None: no odometry)."""
        track = self._track
        if track is None or job.T_base_cam is None or not tracker.tracking:
            return None
        motion = self._base_motion(track.stamp_ns, job.stamp_ns)
        if motion is None:
            return None
        self.odometry_priors += 1
        T_map_base = invert_pose(track.T_cw) @ invert_pose(track.T_base_cam)
        return invert_pose(T_map_base @ motion @ job.T_base_cam)
