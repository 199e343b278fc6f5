#!/usr/bin/env bash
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
