#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors
#
# Install (idempotent), then run the end-to-end demo; arguments go to liteloc-demo
# (see `scripts/demo.sh --help`).
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${LITELOC_VENV:-$REPO/.venv}"
bash "$REPO/scripts/install.sh"

export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
exec "$VENV/bin/liteloc-demo" "$@"
