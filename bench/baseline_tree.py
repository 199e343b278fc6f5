# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Import the ``liteloc_ros`` package of another source tree (``--baseline-src``) beside this one.

The benchmarks compare this tree with another one (e.g. a ``git archive`` of the previous
commit) in one process, so that both run under the same load. The other tree is imported as
the package ``liteloc_baseline``; its modules are then ``liteloc_baseline.<module>``.
"""

import importlib
import importlib.util
from pathlib import Path
import sys
from types import ModuleType

NAME = 'liteloc_baseline'

#: Resolved source root -> package name, one package per tree imported in this process.
_TREES = {}


def import_tree(src: Path) -> ModuleType:
    """
    Import ``src/liteloc_ros`` as a package of its own (once per tree and process).

    The first tree is the package :data:`NAME`, further ones ``NAME_1``, ``NAME_2``, ...: a
    benchmark can hold several trees side by side (one row per commit of an ablation).

    :param src: root of the other source tree.
    :return: the package; import its modules with :func:`module`.
    :raises SystemExit: naming the missing ``__init__.py``.
    """
    root = Path(src).resolve()
    if root in _TREES:
        return sys.modules[_TREES[root]]
    init = root / 'liteloc_ros' / '__init__.py'
    if not init.is_file():
        raise SystemExit(f'--baseline-src: {init} does not exist')
    name = NAME if not _TREES else f'{NAME}_{len(_TREES)}'
    spec = importlib.util.spec_from_file_location(
        name, init, submodule_search_locations=[str(init.parent)])
    package = importlib.util.module_from_spec(spec)
    sys.modules[name] = package
    _TREES[root] = name
    spec.loader.exec_module(package)
    return package


def module(src: Path, name: str) -> ModuleType:
    """Import module ``name`` (e.g. ``'localization'``) of the tree at ``src``."""
    return importlib.import_module(f'{import_tree(src).__name__}.{name}')
