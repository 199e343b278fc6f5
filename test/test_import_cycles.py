# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
No two modules of the package import each other, directly or through others.

A cycle works only while the import order happens to suit it (one side must not use the
other's names at import time), so it breaks when a caller imports the other module first.
The graph is read from the source with :mod:`ast`, not by importing: an edge goes from a
module to every package module an ``import`` or ``from ... import`` of it runs, relative
imports resolved, at any depth (inside functions too). Left out are imports that never run
(under ``if TYPE_CHECKING:``), the packages enclosing the importer (already being imported
when it runs) and, inside functions only, optional imports: those in a ``try`` that catches
``ImportError`` and those marked ``# optional`` on their line.
"""

import ast
from pathlib import Path
from typing import Dict, Iterator, List, Set, Tuple

REPO = Path(__file__).resolve().parents[1]
PACKAGE = 'liteloc_ros'
IMPORT_ERRORS = {'ImportError', 'ModuleNotFoundError'}


def package_modules(root: Path, package: str) -> Dict[str, Tuple[Path, bool]]:
    """
    Find the modules of a package from its source tree.

    :param root: directory that holds the package directory
    :param package: the package's name (its directory under ``root``)
    :return: dotted name -> ``(path, whether it is a package's __init__)``
    """
    modules = {}
    for path in sorted((root / package).rglob('*.py')):
        parts = list(path.relative_to(root).with_suffix('').parts)
        is_package = parts[-1] == '__init__'
        modules['.'.join(parts[:-1] if is_package else parts)] = (path, is_package)
    return modules


def _catches_import_error(node: ast.Try) -> bool:
    """Whether a ``try`` has a handler for ``ImportError`` (or a bare ``except``)."""
    for handler in node.handlers:
        caught = handler.type
        names = caught.elts if isinstance(caught, ast.Tuple) else [caught]
        if caught is None or any(isinstance(n, ast.Name) and n.id in IMPORT_ERRORS
                                 for n in names):
            return True
    return False


def _is_type_checking(node: ast.If) -> bool:
    """Whether an ``if`` tests ``TYPE_CHECKING`` (``typing.TYPE_CHECKING`` too)."""
    test = node.test
    return ((isinstance(test, ast.Name) and test.id == 'TYPE_CHECKING')
            or (isinstance(test, ast.Attribute) and test.attr == 'TYPE_CHECKING'))


def run_imports(tree: ast.AST, lines: List[str]) -> Iterator[ast.stmt]:
    """
    Yield the import statements of a module that count for the graph.

    :param tree: the parsed module
    :param lines: its source lines (for the ``# optional`` marks)
    :return: ``Import`` and ``ImportFrom`` nodes, in source order
    """
    def visit(node: ast.AST, in_function: bool, optional: bool) -> Iterator[ast.stmt]:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            marked = '# optional' in lines[node.lineno - 1]
            if not (in_function and (optional or marked)):
                yield node
            return
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                yield from visit(child, in_function, optional)
            return
        in_function = in_function or isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef,
                                                       ast.Lambda))
        if isinstance(node, ast.Try):
            guarded = optional or _catches_import_error(node)
            for child in node.body:
                yield from visit(child, in_function, guarded)
            for child in node.handlers + node.orelse + node.finalbody:
                yield from visit(child, in_function, optional)
            return
        for child in ast.iter_child_nodes(node):
            yield from visit(child, in_function, optional)
    yield from visit(tree, False, False)


def imported_modules(name: str, is_package: bool, node: ast.stmt,
                     modules: Dict[str, Tuple[Path, bool]]) -> Set[str]:
    """
    Package modules that one import statement runs.

    :param name: the importing module
    :param is_package: whether it is a package's ``__init__``
    :param node: an ``Import`` or ``ImportFrom`` node of it
    :param modules: :func:`package_modules`
    :return: the modules, with the non-enclosing packages on the way to them
    """
    if isinstance(node, ast.Import):
        targets = {alias.name for alias in node.names}
        attribute_of = set()
    else:
        if node.level:
            base = name.split('.')[:len(name.split('.')) - node.level + is_package]
            source = '.'.join(base + ([node.module] if node.module else []))
        else:
            source = node.module or ''
        submodules = {f'{source}.{a.name}' for a in node.names} & set(modules)
        targets = submodules | {source}
        # names that are not submodules are read from the source module's namespace
        attribute_of = {source} if len(submodules) < len(node.names) else set()
    out = set()
    for target in targets:
        parts = target.split('.')
        for i in range(1, len(parts) + 1):
            module = '.'.join(parts[:i])
            encloses = name.startswith(module + '.') and module not in attribute_of
            if module in modules and module != name and not encloses:
                out.add(module)
    return out


def import_graph(root: Path, package: str) -> Dict[str, Set[str]]:
    """
    Build the graph of the package's imports of its own modules.

    :param root: directory that holds the package directory
    :param package: the package's name
    :return: module -> the package modules it imports
    """
    modules = package_modules(root, package)
    graph = {}
    for name, (path, is_package) in modules.items():
        text = path.read_text(encoding='utf-8')
        edges = set()
        for node in run_imports(ast.parse(text), text.split('\n')):
            edges |= imported_modules(name, is_package, node, modules)
        graph[name] = edges
    return graph


def cycles(graph: Dict[str, Set[str]]) -> List[List[str]]:
    """
    Find the cycles of a directed graph as its strongly connected components.

    :param graph: node -> successors
    :return: each component of more than one node (or a node importing itself), sorted
    """
    index: Dict[str, int] = {}
    low: Dict[str, int] = {}
    stack: List[str] = []
    found = []

    def visit(node: str) -> None:
        # Tarjan's algorithm; the package's depth stays far below the recursion limit
        index[node] = low[node] = len(index)
        stack.append(node)
        for succ in sorted(graph.get(node, ())):
            if succ not in index:
                visit(succ)
                low[node] = min(low[node], low[succ])
            elif succ in stack:
                low[node] = min(low[node], index[succ])
        if low[node] == index[node]:
            component = []
            while not component or component[-1] != node:
                component.append(stack.pop())
            if len(component) > 1 or node in graph.get(node, ()):
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(found)


def write_package(root: Path, files: Dict[str, str]) -> None:
    """Write a package's files (relative path -> source) under ``root``."""
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_finds_direct_relative_and_function_level_cycles(tmp_path):
    write_package(tmp_path, {
        'pkg/__init__.py': '',
        'pkg/a.py': 'from . import b\n',
        'pkg/b.py': 'def f():\n    from .sub.c import x\n',
        'pkg/sub/__init__.py': '',
        'pkg/sub/c.py': 'import pkg.a\n',
        'pkg/d.py': 'from .e import y\n',
        'pkg/e.py': 'from pkg.d import z\n',
    })
    graph = import_graph(tmp_path, 'pkg')
    assert graph['pkg.a'] == {'pkg.b'}
    assert graph['pkg.b'] == {'pkg.sub', 'pkg.sub.c'}
    assert cycles(graph) == [['pkg.a', 'pkg.b', 'pkg.sub.c'], ['pkg.d', 'pkg.e']]


def test_leaves_out_imports_that_do_not_run_or_are_optional(tmp_path):
    write_package(tmp_path, {
        'pkg/__init__.py': 'from .a import A\n',
        'pkg/a.py': ('from typing import TYPE_CHECKING\n'
                     'from . import b\n'
                     'A = 1\n'
                     'if TYPE_CHECKING:\n    from .c import C\n'),
        'pkg/b.py': ('def f():\n'
                     '    try:\n        from . import a\n    except ImportError:\n        pass\n'
                     '    from .a import A  # optional: only f needs it\n'),
        'pkg/c.py': 'from .a import A\nfrom .. import pkg\n',
    })
    graph = import_graph(tmp_path, 'pkg')
    assert graph['pkg.b'] == set()
    assert graph['pkg.a'] == {'pkg.b'}
    assert graph['pkg.c'] == {'pkg.a'}
    assert cycles(graph) == []


def test_counts_module_level_optional_imports_and_the_enclosing_package_namespace(tmp_path):
    write_package(tmp_path, {
        'pkg/__init__.py': 'from .a import A\n',
        'pkg/a.py': 'try:\n    from . import b\nexcept ImportError:\n    b = None\nA = 1\n',
        'pkg/b.py': 'from . import A\n',
    })
    graph = import_graph(tmp_path, 'pkg')
    assert graph['pkg.a'] == {'pkg.b'}
    assert graph['pkg.b'] == {'pkg'}
    assert cycles(graph) == [['pkg', 'pkg.a', 'pkg.b']]


def test_the_package_has_no_import_cycle():
    graph = import_graph(REPO, PACKAGE)
    assert 'liteloc_ros.ros.node_eval' in graph['liteloc_ros.ros.live']
    found = cycles(graph)
    assert not found, 'import cycles:\n' + '\n'.join(' <-> '.join(c) for c in found)
