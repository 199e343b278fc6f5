# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Every Python file starts with the project's licence header (ament_copyright's rule).

The header is the SPDX identifier of Apache-2.0 and the copyright line; the licence's text is
``LICENSE``. ament_copyright is not on PyPI, so the check is done here: the header of
``docs/license_header.txt`` must open every ``.py`` file of the repository except ``setup.py``
(an optional ``#!`` line may come first).
"""

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
HEADER = (REPO / 'docs' / 'license_header.txt').read_text().strip('\n')
# Directories that hold files which are not ours (virtual env, colcon, caches).
SKIP_DIRS = {'build', 'install', 'log', 'outputs'}


def python_files():
    """Python files of the repository, skipping hidden, underscore and build directories."""
    files = []
    for dirpath, dirnames, filenames in os.walk(REPO):
        dirnames[:] = sorted(d for d in dirnames
                             if not d.startswith(('.', '_')) and d not in SKIP_DIRS)
        for name in sorted(filenames):
            path = Path(dirpath, name)
            if name.endswith('.py') and path != REPO / 'setup.py':
                files.append(path)
    return files


def has_header(text: str) -> bool:
    """
    Return whether ``text`` starts with :data:`HEADER` (after an optional shebang).

    :param text: file contents
    :return: whether the licence header opens the file
    """
    if text.startswith('#!'):
        text = text.split('\n', 1)[1] if '\n' in text else ''
    return text.startswith(HEADER + '\n') or text == HEADER


def test_has_header_detects_missing_and_altered_headers():
    assert has_header(HEADER + '\n\n"""Doc."""\n')
    assert has_header('#!/usr/bin/env python3\n' + HEADER + '\n')
    assert not has_header('"""Doc."""\n' + HEADER + '\n')
    assert not has_header(HEADER.replace('2026', '2025') + '\n')
    assert not has_header(HEADER.replace('Apache-2.0', 'MIT') + '\n')


def test_finds_the_package_and_tests():
    names = {p.relative_to(REPO).as_posix() for p in python_files()}
    assert 'liteloc_ros/__init__.py' in names
    assert 'test/test_copyright.py' in names
    assert 'setup.py' not in names


@pytest.mark.copyright
@pytest.mark.linter
def test_copyright():
    missing = [str(p.relative_to(REPO)) for p in python_files()
               if not has_header(p.read_text(encoding='utf-8'))]
    assert not missing, 'files without the Apache-2.0 header:\n' + '\n'.join(missing)
