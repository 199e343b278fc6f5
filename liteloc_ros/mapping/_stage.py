# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Bookkeeping every mapping stage shares: logging its conf, reusing its output, its dataset."""

from dataclasses import asdict
import logging
from pathlib import Path
from typing import Any, Union

from ..datasets import Dataset, load_dataset


def reuse_output(logger: logging.Logger, stage: str, conf: Any, out: Path,
                 overwrite: bool) -> bool:
    """Log the stage's conf; return True (and say so) when ``out`` exists and is kept."""
    logger.info('%s conf: %s', stage, asdict(conf))
    if out.is_file() and not overwrite:
        logger.info('%s: reusing %s', stage, out)
        return True
    return False


def as_dataset(dataset: Union[Dataset, str, Path]) -> Dataset:
    """Return ``dataset`` itself, or load it when given its path."""
    return dataset if isinstance(dataset, Dataset) else load_dataset(dataset)
