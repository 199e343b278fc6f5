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
# Set up liteloc_ros on a fresh Debian 12 / Python 3.11 machine, with nothing but PyPI:
#   1. a virtual environment (.venv in the repository root, or $LITELOC_VENV);
#   2. the pinned requirements (torch alone first, so nothing pulls a CUDA build);
#   3. the interface packages, built with rosidl into the venv prefix: liteloc_msgs (msg/, srv/)
#      and, only where `import tf2_msgs` fails, a tf2_msgs stand-in (interfaces/tf2_msgs);
#   4. liteloc_ros itself, editable (`pip install -e .`), with its console scripts.
# Idempotent: every step records a stamp of its inputs and is skipped when they did not change.
#
# Usage: scripts/install.sh [--msgs-only] [--force]
#   --msgs-only  only (re)build the messages into an existing venv (e.g. LITELOC_VENV=/tmp/venv)
#   --force      redo every step
# Environment: PYTHON (interpreter for the venv, default python3.11), LITELOC_VENV.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${LITELOC_VENV:-$REPO/.venv}"
PYTHON="${PYTHON:-python3.11}"
STAMPS="$VENV/.liteloc-stamps"
MSGS_ONLY=0
FORCE=0
for arg in "$@"; do
  case "$arg" in
    --msgs-only) MSGS_ONLY=1 ;;
    --force) FORCE=1 ;;
    -h|--help) sed -n '16,28p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "install.sh: unknown argument '$arg'" >&2; exit 2 ;;
  esac
done

log() { echo "[install] $*" >&2; }

# Hash of the given files' contents and names (missing files hash as their name only).
inputs_hash() {
  local f
  for f in "$@"; do
    echo "$f"
    if [[ -f "$f" ]]; then cat "$f"; fi
  done | sha256sum | cut -d' ' -f1
}

stamp_ok() { [[ "$FORCE" == 0 && -f "$STAMPS/$1" && "$(cat "$STAMPS/$1")" == "$2" ]]; }
stamp_write() { mkdir -p "$STAMPS"; echo "$2" > "$STAMPS/$1"; }

# --- 1. virtual environment --------------------------------------------------------------------
if [[ ! -x "$VENV/bin/python" ]]; then
  if [[ "$MSGS_ONLY" == 1 ]]; then
    echo "install.sh: --msgs-only needs an existing venv at $VENV" >&2
    exit 1
  fi
  command -v "$PYTHON" > /dev/null || { echo "install.sh: $PYTHON not found" >&2; exit 1; }
  log "creating $VENV with $PYTHON"
  "$PYTHON" -m venv "$VENV"
fi
VPY="$VENV/bin/python"
PIP=("$VPY" -m pip --disable-pip-version-check)

# --- 2. pinned requirements --------------------------------------------------------------------
if [[ "$MSGS_ONLY" == 0 ]]; then
  REQ_HASH="$(inputs_hash "$REPO/requirements/base.txt" "$REPO/requirements/lock.txt")"
  if stamp_ok requirements "$REQ_HASH"; then
    log 'requirements up to date'
  else
    log 'installing torch==2.13.0 (CPU wheel) alone first'
    "${PIP[@]}" install -q 'torch==2.13.0'
    log 'installing pinned requirements'
    "${PIP[@]}" install -q -r "$REPO/requirements/base.txt" -c "$REPO/requirements/lock.txt"
    if "$VPY" -c 'import torch, sys; sys.exit(torch.version.cuda is not None)'; then :; else
      echo 'install.sh: a CUDA torch got installed; expected the CPU wheel' >&2
      exit 1
    fi
    stamp_write requirements "$REQ_HASH"
  fi
fi

# --- 3. interfaces (liteloc_msgs from msg/ and srv/; tf2_msgs where missing) --------------------
# The ROS wheels' exported *rosidl_generator_py cmake files name the wheel build machine's
# Python and numpy include dirs; point them at this venv's (idempotent: only those strings change).
PY_INC="$("$VPY" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')"
NP_INC="$("$VPY" -c 'import numpy; print(numpy.get_include())')"
if [[ ! -f "$PY_INC/Python.h" ]]; then
  echo "install.sh: Python.h not found in $PY_INC (on Debian: apt-get install python3.11-dev)" >&2
  exit 1
fi
"$VPY" - "$VENV/share" "$PY_INC" "$NP_INC" <<'EOF'
import pathlib
import re
import sys

share, py_inc, np_inc = pathlib.Path(sys.argv[1]), sys.argv[2], sys.argv[3]
build_py = re.compile(r'/opt/python/cp\d+-cp\d+/include/python3\.\d+')
build_np = re.compile(r'/opt/python/cp\d+-cp\d+/lib/python3\.\d+/site-packages/numpy/_core/include')
for path in share.glob('*/cmake/*rosidl_generator_py*.cmake'):
    text = path.read_text()
    new = build_np.sub(np_inc, build_py.sub(py_inc, text))
    if new != text:
        path.write_text(new)
EOF

# Build one ament_cmake interface package into the venv prefix (cmake configure, build, install)
# unless the hash of its inputs is the one recorded, and check that it imports.
# Usage: build_interfaces NAME SOURCE_DIR PYTHON_MODULE INPUT_FILE...
build_interfaces() {
  local name="$1" src="$2" module="$3"
  shift 3
  local build="$VENV/var/$name-build"
  local hash
  hash="$(inputs_hash "$VENV" "$@")"
  if stamp_ok "$name" "$hash" && "$VPY" -c "import $module" 2> /dev/null; then
    log "$name up to date"
    return
  fi
  log "building $name into $VENV"
  rm -rf "$build"
  mkdir -p "$build"
  local cmake="$VENV/bin/cmake"
  [[ -x "$cmake" ]] || cmake=cmake
  local gen=()
  if command -v ninja > /dev/null; then gen=(-G Ninja); fi
  AMENT_PREFIX_PATH="$VENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}" \
    CMAKE_PREFIX_PATH="$VENV${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}" PATH="$VENV/bin:$PATH" \
    "$cmake" -S "$src" -B "$build" "${gen[@]}" \
    -DCMAKE_INSTALL_PREFIX="$VENV" -DCMAKE_BUILD_TYPE=Release -DBUILD_TESTING=OFF \
    -DPython3_EXECUTABLE="$VPY" -DPython3_FIND_VIRTUALENV=ONLY > "$build.log" 2>&1 \
    || { cat "$build.log" >&2; exit 1; }
  AMENT_PREFIX_PATH="$VENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}" \
    CMAKE_PREFIX_PATH="$VENV${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}" PATH="$VENV/bin:$PATH" \
    "$cmake" --build "$build" --target install -j "$(nproc)" >> "$build.log" 2>&1 \
    || { cat "$build.log" >&2; exit 1; }
  "$VPY" -c "import $module" \
    || { echo "install.sh: $name built but does not import" >&2; exit 1; }
  stamp_write "$name" "$hash"
}

# liteloc_msgs: msg/*.msg and srv/*.srv of this repository
build_interfaces liteloc_msgs "$REPO/interfaces/liteloc_msgs" 'liteloc_msgs.msg, liteloc_msgs.srv' \
  "$REPO"/msg/*.msg "$REPO"/srv/*.srv "$REPO/interfaces/liteloc_msgs/CMakeLists.txt" \
  "$REPO/interfaces/liteloc_msgs/package.xml"

# tf2_msgs (for map -> odom on /tf) is not on PyPI: where no real one imports, build the stand-in
# of interfaces/tf2_msgs (Jazzy's TFMessage.msg verbatim, so the type hash is upstream's).
# A venv where this script built it before is rebuilt when the stand-in's sources change.
TF2_SRC="$REPO/interfaces/tf2_msgs"
if [[ -f "$STAMPS/tf2_msgs" ]] || ! "$VPY" -c 'import tf2_msgs.msg' 2> /dev/null; then
  build_interfaces tf2_msgs "$TF2_SRC" 'tf2_msgs.msg' "$TF2_SRC/msg/TFMessage.msg" \
    "$TF2_SRC/CMakeLists.txt" "$TF2_SRC/package.xml"
else
  log 'tf2_msgs found (not built here)'
fi
[[ "$MSGS_ONLY" == 1 ]] && exit 0

# --- 4. liteloc_ros, editable -----------------------------------------------------------------
PKG_HASH="$(inputs_hash "$VENV" "$REPO/setup.py" "$REPO/setup.cfg" "$REPO/package.xml")"
if stamp_ok package "$PKG_HASH" && [[ -x "$VENV/bin/liteloc-demo" ]]; then
  log 'liteloc_ros (editable) up to date'
else
  log 'installing liteloc_ros (editable)'
  "${PIP[@]}" install -q --no-deps --no-build-isolation -e "$REPO"
  for exe in localizer liteloc-map liteloc-eval liteloc-bag liteloc-demo; do
    [[ -x "$VENV/bin/$exe" ]] || { echo "install.sh: $VENV/bin/$exe missing" >&2; exit 1; }
  done
  stamp_write package "$PKG_HASH"
fi
log "done: activate with 'source $VENV/bin/activate' (nothing else to source)"
