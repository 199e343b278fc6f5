# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Validation of the localizer's option dataclasses: each check names the offending option."""

from typing import Any, Iterable, Mapping

import numpy as np


def _label(conf: Any, name: str) -> str:
    return f'{conf._PATH}.{name}' if conf._PATH else name


def check_ints(conf: Any, lows: Mapping[str, int]) -> None:
    for name, low in lows.items():
        v = getattr(conf, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise ValueError(f'{_label(conf, name)} must be an integer >= {low}, got {v!r}')


def check_positive(conf: Any, names: Iterable[str]) -> None:
    for name in names:
        v = getattr(conf, name)
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f'{_label(conf, name)} must be positive, got {v!r}')


def check_unit(conf: Any, names: Iterable[str]) -> None:
    for name in names:
        v = getattr(conf, name)
        if not 0.0 <= v < 1.0:
            raise ValueError(f'{_label(conf, name)} must be in [0, 1), got {v!r}')


def check_non_negative(conf: Any, names: Iterable[str]) -> None:
    for name in names:
        v = getattr(conf, name)
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f'{_label(conf, name)} must be >= 0, got {v!r}')


def check_choice(conf: Any, name: str, choices: tuple) -> None:
    v = getattr(conf, name)
    if v not in choices:
        raise ValueError(f'{_label(conf, name)} must be one of {choices}, got {v!r}')


def check_types(conf: Any, types: Mapping[str, type]) -> None:
    for name, cls in types.items():
        v = getattr(conf, name)
        if not isinstance(v, cls):
            raise ValueError(f'{_label(conf, name)} must be a {cls.__name__}, got {v!r}')
