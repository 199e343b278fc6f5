# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Shared pytest fixtures: where the shared research data lives, and tiny generated scenes."""

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get('LITELOC_SHARED_DATA', REPO.parent / 'shared' / 'data'))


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
