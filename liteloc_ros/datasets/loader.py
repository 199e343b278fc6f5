# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Load any supported dataset: detect its layout and dispatch to the reader of its format.

Apart from :mod:`.base` so that the readers, which build on :mod:`.base`, and the dispatch over
them do not import each other.
"""

import logging
from pathlib import Path
from typing import Any, Union

from .base import Dataset, DatasetError
from .cambridge import load_cambridge
from .colmap import load_colmap
from .nerf import load_nerf
from .sevenscenes import load_7scenes

logger = logging.getLogger(__name__)

PathLike = Union[str, Path]

_READERS = {'7scenes': load_7scenes, 'colmap': load_colmap, 'cambridge': load_cambridge,
            'nerf': load_nerf}
#: The dataset formats: the values of ``Dataset.format`` and, with ``'auto'``, of ``--format``.
FORMATS = tuple(_READERS)


def detect_format(path: Path) -> str:
    """
    Guess the layout of a dataset directory.

    :param path: dataset root.
    :return: one of :data:`FORMATS`.
    :raises DatasetError: when no known layout is found.
    """
    if not path.is_dir():
        raise DatasetError(f'{path}: dataset directory not found')
    if any((path / n).is_file() for n in
           ('transforms.json', 'transforms_train.json', 'transforms_test.json')):
        return 'nerf'
    if (path / 'dataset_train.txt').is_file() or (path / 'dataset_test.txt').is_file():
        return 'cambridge'
    if ((path / 'TrainSplit.txt').is_file() or (path / 'TestSplit.txt').is_file()
            or any(path.glob('seq-*'))):
        return '7scenes'
    for d in (path / 'sparse' / '0', path / 'sparse', path):
        if (d / 'cameras.txt').is_file() or (d / 'cameras.bin').is_file():
            return 'colmap'
    raise DatasetError(
        f'{path}: no known dataset layout (expected transforms.json, dataset_train.txt, '
        'TrainSplit.txt/seq-XX, or a COLMAP model in sparse/0, sparse or the directory itself)')


def load_dataset(path: PathLike, format: str = 'auto',  # noqa: A002 (docs/design.md)
                 **options: Any) -> Dataset:
    """
    Load a dataset into the common form.

    :param path: dataset root directory (for COLMAP also the model directory itself).
    :param format: ``'auto'`` (detect from the files) or one of :data:`FORMATS`.
    :param options: reader-specific keyword arguments, e.g. ``camera=`` to override the
        default intrinsics of 7-Scenes or Cambridge, ``image_dir=`` for COLMAP.
    :return: the dataset.
    :raises DatasetError: when a file is missing or malformed (the message names it).
    """
    path = Path(path)
    fmt = detect_format(path) if format == 'auto' else format
    if fmt not in _READERS:
        raise ValueError(f'unknown dataset format {fmt!r}, expected auto or one of {FORMATS}')
    ds = _READERS[fmt](path, **options)
    logger.info('loaded %s dataset %s: %d train, %d test frames', fmt, path,
                len(ds.split('train')), len(ds.split('test')))
    return ds
