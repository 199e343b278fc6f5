# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The glibc allocator setting that keeps a query's freed buffers for the next query.

Process-wide, so the localizer calls it once, at construction, when
``config.reuse_freed_memory`` is on.
"""

import ctypes
import sys

#: glibc ``mallopt`` parameters (malloc.h) and the values :func:`reuse_freed_memory` sets.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_THRESHOLD_BYTES = 32 << 20          # glibc's largest allowed value on 64-bit
_TRIM_THRESHOLD_BYTES = 256 << 20


def reuse_freed_memory() -> bool:
    """
    Make glibc keep freed memory for reuse instead of returning it to the system.

    A query allocates and frees buffers of a few MB (renders, correlation blocks, kernel
    outputs); by default glibc maps such buffers fresh and unmaps them on free, so every query
    faults their pages in again (about 2,300 page faults, 10 ms, per render on the 2-core
    development VM). With buffers below 32 MB served from the heap and the heap trimmed only
    above 256 MB free, they are reused. Process-wide; resident memory stays near its peak.

    :return: whether the thresholds were set (False off glibc Linux)
    """
    if not sys.platform.startswith('linux'):
        return False
    try:
        libc = ctypes.CDLL(None)
        return bool(libc.mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_BYTES)) and \
            bool(libc.mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD_BYTES))
    except (OSError, AttributeError):
        return False
