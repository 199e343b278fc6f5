#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors
#
# Install (idempotent, see scripts/install.sh), then run the whole pytest suite with ROS 2
# discovery kept on this machine. Extra arguments go to pytest, e.g.
#   scripts/test.sh -m 'not slow' -x
#   scripts/test.sh test/test_messages.py -v
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${LITELOC_VENV:-$REPO/.venv}"
bash "$REPO/scripts/install.sh"

export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
# Fast DDS shared-memory segments and ports left by killed processes: remove the ones no live
# process holds (segments of running participants are locked and kept).
"$VENV/bin/fastdds" shm clean > /dev/null 2>&1 || echo '[test] fastdds shm clean failed' >&2

cd "$REPO"
exec "$VENV/bin/python" -m pytest "$@"
