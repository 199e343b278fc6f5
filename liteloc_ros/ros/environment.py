# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
ROS-side command-line tools (``liteloc-bag``, ``liteloc-demo``) and what they share.

Unlike the core, these modules may import rclpy.
"""

import logging
import os
from pathlib import Path
import sys
from typing import Dict, Optional

PACKAGE = 'liteloc_ros'
SHM_PROFILE = 'fastdds_shm.xml'
PROFILE_ENV = 'FASTRTPS_DEFAULT_PROFILES_FILE'


def config_path(name: str) -> Path:
    """
    Path of a file shipped in ``config/``.

    Looks in the source tree (editable installs), then in ``<prefix>/share/liteloc_ros/config``
    (``pip install``, colcon install prefixes on ``AMENT_PREFIX_PATH``).

    :param name: file name, e.g. ``'localizer.yaml'``.
    :return: the existing path.
    :raises FileNotFoundError: when no copy is found.
    """
    prefixes = [sys.prefix] + os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)
    candidates = [Path(__file__).resolve().parents[2] / 'config' / name]
    candidates += [Path(p) / 'share' / PACKAGE / 'config' / name for p in prefixes if p]
    for path in candidates:
        if path.is_file():
            return path
    raise FileNotFoundError(f'{name} not found in: ' + ', '.join(map(str, candidates)))


def ros_environment(env: Optional[Dict[str, str]] = None) -> Dict[str, str]:
    """
    Environment for a ROS process on this machine: the Fast DDS SHM profile unless one is set.

    Start from a copy of the current environment so that the ROS wheels' library path (and
    their re-exec guard, which must travel with it) stays intact.

    :param env: base environment (default: ``os.environ``); not modified.
    :return: a new environment dict.
    """
    out = dict(os.environ if env is None else env)
    if not out.get(PROFILE_ENV):
        try:
            out[PROFILE_ENV] = str(config_path(SHM_PROFILE))
        except FileNotFoundError as e:
            logging.getLogger(__name__).warning('no Fast DDS profile: %s', e)
    return out


def use_shm_profile() -> None:
    """Apply :func:`ros_environment` to this process (call before ``rclpy.init``)."""
    profile = ros_environment().get(PROFILE_ENV)
    if profile:
        os.environ[PROFILE_ENV] = profile
