# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Dotted-path overrides of nested configuration dataclasses (``--set dense.iters=2``).

One implementation for both pipelines' presets (the localizer's
:class:`~liteloc_ros.localization.config.LocalizerConfig` and the mapping
:class:`~liteloc_ros.mapping.pipeline.MapConf`), and the command-line syntax they share.
"""

from dataclasses import fields, is_dataclass, replace
import json
from typing import Any, Dict, Iterable, Mapping


def parse_overrides(items: Iterable[str]) -> Dict[str, Any]:
    """
    ``['a.b=1', 'c="x"']`` -> ``{'a.b': 1, 'c': 'x'}``: values are JSON, else plain strings.

    :raises ValueError: for an item without ``=`` or without a path
    """
    out: Dict[str, Any] = {}
    for item in items:
        path, eq, text = item.partition('=')
        if not eq or not path:
            raise ValueError(f'--set {item!r}: expected PATH=VALUE, e.g. dense.iters=2')
        try:
            out[path] = json.loads(text)
        except json.JSONDecodeError:
            out[path] = text
    return out


def with_overrides(conf: Any, overrides: Mapping[str, Any]) -> Any:
    """
    Copy of a configuration with some fields replaced, named by dotted paths.

    Every sub-config on a changed path is rebuilt, so its validation runs again.

    :param conf: a configuration dataclass (e.g. a localizer's or a mapping run's)
    :param overrides: path -> new value, e.g. ``{'dense.iters': 1, 'prior.mode': 'never'}``
    :return: the new configuration
    :raises ValueError: for an unknown path or a value the sub-config rejects
    """
    for path in overrides:
        get_field(conf, path)
    return _replace(conf, overrides)


def _replace(conf: Any, overrides: Mapping[str, Any]) -> Any:
    direct: Dict[str, Any] = {}
    nested: Dict[str, Dict[str, Any]] = {}
    for path, value in overrides.items():
        head, _, rest = path.partition('.')
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            direct[head] = value
    for head, sub in nested.items():
        if head in direct:
            raise ValueError(f'{head!r} is overridden both whole and in part')
        direct[head] = _replace(getattr(conf, head), sub)
    return replace(conf, **direct) if direct else conf


def get_field(conf: Any, path: str) -> Any:
    """
    Value of a configuration field named by a dotted path.

    :param conf: a configuration dataclass (e.g. a localizer's or a mapping run's)
    :param path: e.g. ``'dense.condense.k'``
    :return: the value
    :raises ValueError: for an unknown path
    """
    value = conf
    for name in path.split('.'):
        if not is_dataclass(value) or name not in {f.name for f in fields(value)}:
            raise ValueError(f'{type(conf).__name__} has no field {path!r}')
        value = getattr(value, name)
    return value
