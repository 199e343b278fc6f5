# Copyright 2026 The liteloc_ros Authors
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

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
