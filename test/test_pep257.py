# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""ament_pep257 docstring checks (reST style: ``:param x:`` and ``:return:``)."""

import os
from pathlib import Path

from ament_pep257.main import main
import pytest

REPO = Path(__file__).resolve().parents[1]
PATHS = ['liteloc_ros', 'test', 'bench', 'setup.py']


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257(monkeypatch):
    monkeypatch.chdir(REPO)
    rc = main(argv=[p for p in PATHS if os.path.exists(p)])
    assert rc == 0, 'Found code style errors / warnings'
