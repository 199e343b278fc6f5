# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Where a frame's time went: per stage, CPU time, context switches, page faults and collections.

A stage that takes three times its usual wall time either computed more (its CPU time grew
with it), waited (voluntary context switches: a lock, the GIL), was preempted (involuntary
switches: another runnable thread or process on the same cores), paged (faults) or stood
still for the garbage collector. :func:`profile_frame` measures all of these for one frame
on the calling thread; the localizer's stage timers report into it while it is active (and
cost nothing when it is not)::

    with profile_frame() as use:
        result = localizer.localize(image, camera)
    use.stages['coarse_match'].wall_s, use.stages['coarse_match'].cpu_s, use.total.gc_count

Thread CPU and the context switches are the calling thread's (``RUSAGE_THREAD``, Linux; zero
elsewhere); ``process_cpu_s`` counts every thread of the process (the kernels' worker pools
too), so ``process_cpu_s / wall_s`` is the number of cores the stage kept busy. Collections
are process-wide (every thread stops for them): those that ran during a stage are its own.
"""

import contextlib
from dataclasses import dataclass, field
import gc
import resource
import threading
import time
from typing import Dict, Iterator, Optional, Tuple

__all__ = ['FrameUse', 'profile_frame', 'stage', 'StageUse', 'gc_totals']

_THREAD = getattr(resource, 'RUSAGE_THREAD', None)


@dataclass
class StageUse:
    """
    What one stage (or a whole frame) used; sums over every time the stage ran.

    :param wall_s: wall time (s)
    :param cpu_s: CPU time of the thread that ran it (s)
    :param process_cpu_s: CPU time of the whole process meanwhile (s, every thread)
    :param voluntary_switches: the thread gave up the CPU (waited on a lock, the GIL, I/O)
    :param involuntary_switches: the thread was preempted (other runnable threads or processes)
    :param page_faults: minor and major page faults of the thread
    :param gc_count: garbage collections that ran meanwhile (any generation, any thread)
    :param gc_s: their time (s)
    """

    wall_s: float = 0.0
    cpu_s: float = 0.0
    process_cpu_s: float = 0.0
    voluntary_switches: int = 0
    involuntary_switches: int = 0
    page_faults: int = 0
    gc_count: int = 0
    gc_s: float = 0.0

    def add(self, other: 'StageUse') -> None:
        """Add another measurement of the same stage."""
        for name in self.__dataclass_fields__:
            setattr(self, name, getattr(self, name) + getattr(other, name))

    def describe(self, name: str) -> str:
        """One line saying what the stage did, e.g. for a status message."""
        cores = self.process_cpu_s / self.wall_s if self.wall_s > 0 else 0.0
        text = (f'{name} {self.wall_s * 1e3:.0f} ms wall, {self.cpu_s * 1e3:.0f} ms thread CPU, '
                f'{cores:.1f} cores busy, {self.voluntary_switches} waits, '
                f'{self.involuntary_switches} preemptions, {self.page_faults} page faults')
        if self.gc_count:
            text += f', {self.gc_count} collections ({self.gc_s * 1e3:.0f} ms)'
        return text


@dataclass
class FrameUse:
    """
    What one profiled frame used: per stage (the localizer's stage keys) and in total.

    :param stages: stage name -> its use (stages that did not run are absent)
    :param total: the whole ``with`` block
    """

    stages: Dict[str, StageUse] = field(default_factory=dict)
    total: StageUse = field(default_factory=StageUse)

    def slowest(self) -> Tuple[str, Optional[StageUse]]:
        """Return the stage with the largest wall time, ``('', None)`` when none ran."""
        if not self.stages:
            return '', None
        name = max(self.stages, key=lambda k: self.stages[k].wall_s)
        return name, self.stages[name]


class _Gc:
    """Process-wide count and time of garbage collections (a ``gc.callbacks`` hook)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.count = 0
        self.seconds = 0.0
        self._start = 0.0

    def __call__(self, phase: str, info: dict) -> None:
        if phase == 'start':
            self._start = time.perf_counter()
            return
        elapsed = time.perf_counter() - self._start
        with self.lock:
            self.count += 1
            self.seconds += elapsed

    def totals(self) -> Tuple[int, float]:
        with self.lock:
            return self.count, self.seconds


_GC = _Gc()
gc.callbacks.append(_GC)
_local = threading.local()


def gc_totals() -> Tuple[int, float]:
    """Return ``(collections, seconds)`` of every garbage collection since import."""
    return _GC.totals()


def _snapshot() -> Tuple[float, ...]:
    gc_count, gc_s = _GC.totals()
    if _THREAD is not None:
        r = resource.getrusage(_THREAD)
        switches = (r.ru_nvcsw, r.ru_nivcsw, r.ru_minflt + r.ru_majflt)
    else:
        switches = (0, 0, 0)
    return (time.perf_counter(), time.thread_time(), time.process_time()) + switches + (
        gc_count, gc_s)


def _use_between(a: Tuple[float, ...], b: Tuple[float, ...]) -> StageUse:
    d = [y - x for x, y in zip(a, b)]
    return StageUse(d[0], d[1], d[2], int(d[3]), int(d[4]), int(d[5]), int(d[6]), d[7])


@contextlib.contextmanager
def profile_frame() -> Iterator[FrameUse]:
    """Measure the ``with`` block on this thread, per localizer stage and in total."""
    use = FrameUse()
    outer = getattr(_local, 'frame', None)
    _local.frame = use
    start = _snapshot()
    try:
        yield use
    finally:
        use.total = _use_between(start, _snapshot())
        _local.frame = outer


@contextlib.contextmanager
def stage(name: str) -> Iterator[None]:
    """Count the ``with`` block as stage ``name`` of the frame profiled on this thread."""
    frame = getattr(_local, 'frame', None)
    if frame is None:
        yield
        return
    start = _snapshot()
    try:
        yield
    finally:
        use = _use_between(start, _snapshot())
        frame.stages.setdefault(name, StageUse()).add(use)


class Timer:
    """Add the wall time of a ``with`` block to ``times[key]`` (and count it as that stage)."""

    def __init__(self, times: Dict[str, float], key: str):
        self.times, self.key = times, key
        self._stage = stage(key)

    def __enter__(self) -> None:
        self._stage.__enter__()
        self.t0 = time.perf_counter()

    def __exit__(self, *exc) -> None:
        self.times[self.key] += time.perf_counter() - self.t0
        self._stage.__exit__(*exc)
