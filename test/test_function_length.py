# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
No function of the package spans more than 80 lines.

A function's span runs from its ``def`` line to the last line of its body, docstring and
comments inside included (decorators left out); nested functions and methods count on their
own and inside the function that holds them. The source is read with :mod:`ast`, not imported.
"""

import ast
from pathlib import Path
from typing import Iterator, Tuple

REPO = Path(__file__).resolve().parents[1]
PACKAGE = 'liteloc_ros'
MAX_LINES = 80


def function_spans(path: Path) -> Iterator[Tuple[str, int, int]]:
    """
    Yield every function of a source file with its span.

    :param path: a Python source file
    :return: ``(qualified name, def line, lines from the def to the end of the body)``
    """
    def visit(node: ast.AST, prefix: str) -> Iterator[Tuple[str, int, int]]:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                name = prefix + child.name
                yield name, child.lineno, child.end_lineno - child.lineno + 1
                yield from visit(child, name + '.')
            elif isinstance(child, ast.ClassDef):
                yield from visit(child, prefix + child.name + '.')
            else:
                yield from visit(child, prefix)
    yield from visit(ast.parse(path.read_text(encoding='utf-8')), '')


def long_functions(root: Path, limit: int = MAX_LINES) -> Iterator[str]:
    """
    Yield the functions under ``root`` that span more than ``limit`` lines.

    :param root: directory searched recursively for ``*.py``
    :param limit: the most lines a function may span
    :return: ``path:line name (N lines)`` for each, by path and line
    """
    for path in sorted(root.rglob('*.py')):
        for name, line, n in function_spans(path):
            if n > limit:
                yield f'{path.relative_to(root.parent)}:{line} {name} ({n} lines)'


def test_spans_count_from_def_to_the_end_of_the_body(tmp_path):
    (tmp_path / 'pkg').mkdir()
    (tmp_path / 'pkg' / 'm.py').write_text(
        '@decorator\n'
        'def short():\n'
        '    """Doc."""\n'
        '    return 1\n'
        '\n'
        '\n'
        'class C:\n'
        '    def method(self):\n'
        + '        x = 1\n' * 4
        + '        def inner():\n'
        '            pass\n')
    spans = {name: (line, n) for name, line, n in function_spans(tmp_path / 'pkg' / 'm.py')}
    assert spans == {'short': (2, 3), 'C.method': (8, 7), 'C.method.inner': (13, 2)}
    assert list(long_functions(tmp_path / 'pkg', limit=6)) == ['pkg/m.py:8 C.method (7 lines)']
    assert list(long_functions(tmp_path / 'pkg', limit=7)) == []


def test_no_function_of_the_package_is_over_80_lines():
    found = list(long_functions(REPO / PACKAGE))
    assert not found, f'functions over {MAX_LINES} lines:\n' + '\n'.join(found)
