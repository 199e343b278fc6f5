# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Shared pytest fixtures: shared research data, scripted nodes, and a fixed starting state.

Every test module and every test starts from the same state whatever ran before it
(:func:`fixed_module_state`, :func:`fixed_test_state`): torch's, numpy's and Python's global
random generators seeded with 0, and torch's and numba's thread pools at
:data:`TEST_THREADS` threads (a module's own ``TEST_THREADS`` wins), so that a map a fixture
trains does not change with the machine's core count or with a thread count an earlier test
left behind (``docs/conventions.md``, Determinism).
"""

import os
from pathlib import Path
import random

import liteloc_ros  # noqa: F401 - before torch: it sets torch's OpenMP wait policy
import numpy as np
import pytest
import torch

try:  # numba is optional (its kernels have torch fall-backs)
    import numba
except ImportError:  # pragma: no cover - numba is pinned
    numba = None

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get('LITELOC_SHARED_DATA', REPO.parent / 'shared' / 'data'))
#: Threads of torch's and numba's pools in every test and module fixture (numba's at most the
#: cores it found); a module sets its own with a module-level ``TEST_THREADS``.
TEST_THREADS = 2


def fix_state(threads: int) -> None:
    """Seed the global random generators with 0 and size torch's and numba's thread pools."""
    torch.set_num_threads(threads)
    if numba is not None:
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    torch.manual_seed(0)
    np.random.seed(0)
    random.seed(0)


@pytest.fixture(scope='module', autouse=True)
def fixed_module_state(request):
    """Fix the state before the module's fixtures run (they may train a map)."""
    fix_state(getattr(request.module, 'TEST_THREADS', TEST_THREADS))


@pytest.fixture(autouse=True)
def fixed_test_state(request):
    """Fix the state before each test, and restore the thread counts after it."""
    threads = getattr(request.module, 'TEST_THREADS', TEST_THREADS)
    fix_state(threads)
    yield
    fix_state(threads)


def shared_path(*parts: str) -> Path:
    """Path under the shared data root (``LITELOC_SHARED_DATA``); skips the test when absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f'shared data not found: {p}')
    return p


@pytest.fixture
def shared_data():
    """Give tests the shared-data lookup (skips when the data is absent)."""
    return shared_path


@pytest.fixture
def scripted():
    """Make a ``LocalizerNode`` around a scripted localizer (or a factory), with a harness."""
    # imported here, not at the top: only the node tests need rclpy and the ROS messages
    from node_harness import make_scripted
    harnesses = []

    def make(**kwargs):
        return make_scripted(harnesses, **kwargs)
    yield make
    for harness in harnesses:
        harness.close()
