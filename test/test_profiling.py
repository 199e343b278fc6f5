# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Where a frame's time went: stage profiles, stall detection, the worker's slot and heap."""

import gc
import threading
import time

from liteloc_ros.localization.profiling import FrameUse, profile_frame, stage, StageUse
from liteloc_ros.ros.worker import (apply_thread_budget, available_cores, freeze_heap,
                                    LatestSlot, STALL_FACTOR, StallWatch)
import numpy as np
import torch


def _spin(seconds: float) -> None:
    end = time.thread_time() + seconds
    while time.thread_time() < end:
        pass


def test_profile_frame_splits_computing_waiting_and_collecting():
    with profile_frame() as use:
        with stage('compute'):
            _spin(0.05)
        with stage('wait'):
            time.sleep(0.05)
        with stage('collect'):
            gc.collect()
        with stage('compute'):          # a stage that runs twice adds up
            _spin(0.02)
    compute, wait, collect = (use.stages[k] for k in ('compute', 'wait', 'collect'))
    assert compute.cpu_s >= 0.065 and compute.wall_s >= compute.cpu_s * 0.9
    assert wait.wall_s >= 0.05 and wait.cpu_s < 0.02          # waited, did not compute
    assert wait.voluntary_switches >= 1                       # it gave the CPU up
    assert collect.gc_count >= 1 and collect.gc_s > 0
    assert compute.gc_count == 0
    assert use.total.wall_s >= compute.wall_s + wait.wall_s
    assert use.slowest()[0] == max(use.stages, key=lambda k: use.stages[k].wall_s)
    assert 'collections' in collect.describe('collect')


def test_stages_outside_a_profiled_frame_or_thread_are_not_counted():
    with stage('alone'):                # no frame: nothing recorded, no error
        pass
    seen = []
    with profile_frame() as use:
        t = threading.Thread(target=lambda: seen.append(_in_stage()))
        t.start()
        t.join()
    assert use.stages == {} and seen == [None]              # another thread's stage is not ours


def _in_stage():
    with stage('other thread'):
        return None


def test_stall_watch_names_the_stage_that_took_three_times_its_median():
    watch = StallWatch()
    usual = FrameUse(stages={'render': StageUse(wall_s=0.02, cpu_s=0.02),
                             'pnp': StageUse(wall_s=0.01, cpu_s=0.01)})
    for _ in range(6):
        assert watch.observe(usual) == ''
    slow = FrameUse(stages={'render': StageUse(wall_s=0.02 * (STALL_FACTOR + 1), cpu_s=0.01,
                                               involuntary_switches=40),
                            'pnp': StageUse(wall_s=0.01)})
    report = watch.observe(slow)
    assert report.startswith('stall: render') and '40 preemptions' in report
    assert watch.stalls == 1 and watch.last_stall == report
    # a stage needs a few frames before it can stall
    fresh = StallWatch()
    assert fresh.observe(slow) == ''


def test_latest_slot_collects_once_when_idle_and_keeps_the_newest():
    def full():
        return gc.get_stats()[2]['collections']           # full collections so far

    slot = LatestSlot()
    count = full()
    assert slot.get(timeout=0.05) is None
    assert full() == count                                   # not asked to: no collection
    slot.collect_when_idle = True
    assert slot.get(timeout=0.05) is None
    assert full() == count + 1                               # idle: one full collection
    assert slot.get(timeout=0.05) is None
    assert full() == count + 1                               # not again until an item came
    slot.put(1)
    assert slot.put(2) and slot.dropped == 1
    assert slot.get(timeout=0.1) == 2
    assert slot.get(timeout=0.05) is None and full() == count + 2


def test_freeze_heap_and_thread_budget():
    frozen = freeze_heap()
    assert frozen == gc.get_freeze_count() > 0
    gc.unfreeze()
    assert apply_thread_budget(1) == 1 and torch.get_num_threads() == 1
    assert apply_thread_budget(0) == available_cores() == torch.get_num_threads()
    assert available_cores() >= 1
    np.testing.assert_equal(available_cores(), len(__import__('os').sched_getaffinity(0)))
