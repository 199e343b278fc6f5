#!/usr/bin/env bash
# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors
#
# Set up liteloc_ros on a fresh Debian 12 / Python 3.11 machine, with nothing but PyPI:
#   1. a virtual environment (.venv in the repository root, or $LITELOC_VENV);
#   2. the pinned requirements (torch alone first, so nothing pulls a CUDA build);
#   3. the interface packages, built with rosidl into the venv prefix: liteloc_msgs (msg/, srv/)
#      and, only where `import tf2_msgs` fails, a tf2_msgs stand-in (interfaces/tf2_msgs);
#   4. liteloc_ros itself, editable (`pip install -e .`), with its console scripts;
#   5. its numba kernels, compiled once into the venv (python -m liteloc_ros.precompile).
# Idempotent: every step records a stamp of its inputs and is skipped when they did not change.
#
# Usage: scripts/install.sh [--msgs-only] [--force] [--system-ros]
#   --msgs-only   only (re)build the messages into an existing venv (e.g. LITELOC_VENV=/tmp/venv)
#   --force       redo every step
#   --system-ros  beside an apt ROS 2 Jazzy (Ubuntu 24.04, Python 3.12; source
#                 /opt/ros/jazzy/setup.bash first): a venv with --system-site-packages, no
#                 ros-* wheels, the apt numpy, requirements/system-ros.txt; messages built with
#                 the apt rosidl; bin/activate appends the venv to AMENT_PREFIX_PATH and
#                 LD_LIBRARY_PATH
# Environment: PYTHON (interpreter for the venv, default python3.11, python3.12 with
#   --system-ros), LITELOC_VENV.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${LITELOC_VENV:-$REPO/.venv}"
STAMPS="$VENV/.liteloc-stamps"
MSGS_ONLY=0
FORCE=0
SYSTEM_ROS=0
for arg in "$@"; do
  case "$arg" in
    --msgs-only) MSGS_ONLY=1 ;;
    --force) FORCE=1 ;;
    --system-ros) SYSTEM_ROS=1 ;;
    -h|--help) sed -n '16,34p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "install.sh: unknown argument '$arg'" >&2; exit 2 ;;
  esac
done
if [[ "$SYSTEM_ROS" == 1 ]]; then PYTHON="${PYTHON:-python3.12}"; else PYTHON="${PYTHON:-python3.11}"; fi

log() { echo "[install] $*" >&2; }

# Hash of the given files' contents and names (missing files hash as their name only).
inputs_hash() {
  local f
  for f in "$@"; do
    echo "$f"
    if [[ -f "$f" ]]; then cat "$f"; fi
  done | sha256sum | cut -d' ' -f1
}

# The lock without what --system-ros takes from the system: every ros-* wheel and the ROS
# Python packages (rclpy, rosidl_*, *_msgs, *_interfaces, ...), numpy, OpenCV, colcon, cmake.
system_ros_constraints() {
  grep -v -i -E '^(ros[-_]|rclpy=|rcutils=|rmw_|rosidl_|ament_|colcon-|cmake=|catkin-pkg=)' "$1" \
    | grep -v -i -E '^(empy|lark-parser|setuptools|numpy|opencv-python-headless)==' \
    | grep -v -i -E '^[a-z_]+_(msgs|srvs|interfaces)=='
}

stamp_ok() { [[ "$FORCE" == 0 && -f "$STAMPS/$1" && "$(cat "$STAMPS/$1")" == "$2" ]]; }
stamp_write() { mkdir -p "$STAMPS"; echo "$2" > "$STAMPS/$1"; }

# --- 0. with --system-ros: the apt ROS must be there and sourced ------------------------------
APT_HINT='sudo apt-get install ros-jazzy-ros-base ros-jazzy-nav-msgs ros-jazzy-std-srvs
  ros-jazzy-diagnostic-msgs ros-jazzy-lifecycle-msgs ros-jazzy-tf2-msgs
  ros-jazzy-rosidl-default-generators python3-numpy python3-opencv python3-venv python3-dev
  cmake build-essential'
if [[ "$SYSTEM_ROS" == 1 ]]; then
  if [[ "${ROS_DISTRO:-}" != jazzy ]]; then
    echo "install.sh: --system-ros needs a sourced ROS 2 Jazzy (ROS_DISTRO is" \
      "'${ROS_DISTRO:-unset}'): source /opt/ros/jazzy/setup.bash first" >&2
    exit 1
  fi
  command -v "$PYTHON" > /dev/null || { echo "install.sh: $PYTHON not found" >&2; exit 1; }
  if ! "$PYTHON" -c 'import rclpy, numpy, cv2' 2> /dev/null; then
    echo "install.sh: $PYTHON cannot import rclpy, numpy and cv2 from the system; install:" >&2
    echo "  $APT_HINT" >&2
    exit 1
  fi
fi

# --- 1. virtual environment --------------------------------------------------------------------
if [[ ! -x "$VENV/bin/python" ]]; then
  if [[ "$MSGS_ONLY" == 1 ]]; then
    echo "install.sh: --msgs-only needs an existing venv at $VENV" >&2
    exit 1
  fi
  command -v "$PYTHON" > /dev/null || { echo "install.sh: $PYTHON not found" >&2; exit 1; }
  if [[ "$SYSTEM_ROS" == 1 ]]; then
    log "creating $VENV with $PYTHON --system-site-packages (the apt ROS, numpy and cv2)"
    "$PYTHON" -m venv --system-site-packages "$VENV"
    # liteloc_msgs is installed into the venv prefix: ROS finds its type support through
    # AMENT_PREFIX_PATH and the loader its libraries; appended, so the sourced ROS comes first
    cat >> "$VENV/bin/activate" <<'ACTIVATE'
# added by scripts/install.sh --system-ros
export AMENT_PREFIX_PATH="${AMENT_PREFIX_PATH:+$AMENT_PREFIX_PATH:}$VIRTUAL_ENV"
export LD_LIBRARY_PATH="${LD_LIBRARY_PATH:+$LD_LIBRARY_PATH:}$VIRTUAL_ENV/lib"
ACTIVATE
  else
    log "creating $VENV with $PYTHON"
    "$PYTHON" -m venv "$VENV"
  fi
fi
VPY="$VENV/bin/python"
PIP=("$VPY" -m pip --disable-pip-version-check)
if [[ "$SYSTEM_ROS" == 1 ]]; then
  if ! grep -q '^include-system-site-packages = true' "$VENV/pyvenv.cfg"; then
    echo "install.sh: $VENV was not made with --system-site-packages; remove it or set" \
      'LITELOC_VENV to a new path' >&2
    exit 1
  fi
  export AMENT_PREFIX_PATH="${AMENT_PREFIX_PATH:+$AMENT_PREFIX_PATH:}$VENV"
  export LD_LIBRARY_PATH="${LD_LIBRARY_PATH:+$LD_LIBRARY_PATH:}$VENV/lib"
fi

# --- 2. pinned requirements --------------------------------------------------------------------
# --system-ros: requirements/system-ros.txt, constrained by the lock minus what the system gives
# (ros-* wheels, the ROS Python packages, numpy, OpenCV, colcon, cmake); numpy must stay apt's.
if [[ "$MSGS_ONLY" == 0 && "$SYSTEM_ROS" == 1 ]]; then
  REQ_HASH="$(inputs_hash "$REPO/requirements/system-ros.txt" "$REPO/requirements/lock.txt")"
  if stamp_ok requirements "$REQ_HASH"; then
    log 'requirements up to date'
  else
    mkdir -p "$VENV/var"
    CONSTRAINTS="$VENV/var/system-ros-constraints.txt"
    system_ros_constraints "$REPO/requirements/lock.txt" > "$CONSTRAINTS"
    WANT_NP="$(sed -n 's/^numpy==//p' "$REPO/requirements/system-ros.txt")"
    HAVE_NP="$("$VPY" -c 'import numpy; print(numpy.__version__)')"
    if [[ "$HAVE_NP" != "$WANT_NP" ]]; then
      echo "install.sh: the system numpy is $HAVE_NP; requirements/system-ros.txt expects" \
        "$WANT_NP (Ubuntu 24.04's python3-numpy, what the apt ROS is built against)" >&2
      exit 1
    fi
    log 'installing torch==2.13.0 (CPU wheel) alone first'
    "${PIP[@]}" install -q 'torch==2.13.0' "numpy==$WANT_NP"
    log 'installing requirements/system-ros.txt'
    "${PIP[@]}" install -q -r "$REPO/requirements/system-ros.txt" -c "$CONSTRAINTS"
    if ! "$VPY" -c 'import numpy, sys; sys.exit(numpy.__file__.startswith(sys.argv[1]))' "$VENV"
    then
      echo 'install.sh: a numpy got installed into the venv; it must be the apt one' >&2
      exit 1
    fi
    "$VPY" -c 'import rclpy' || { echo 'install.sh: the apt rclpy no longer imports' >&2; exit 1; }
    stamp_write requirements "$REQ_HASH"
  fi
elif [[ "$MSGS_ONLY" == 0 ]]; then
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
  echo "install.sh: Python.h not found in $PY_INC (apt-get install python3-dev for $PYTHON)" >&2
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

# --- 5. the numba kernels, compiled once into the venv ----------------------------------------
# liteloc_ros/__init__.py points NUMBA_CACHE_DIR at $VENV/var/liteloc/numba-cache (unless set);
# compiling into it here is what spares the user's first run (the node's first warm-up,
# liteloc-eval's first query) the compile. Redone when a kernel source changes (contents or
# modification time: numba's own key), or numba, the interpreter, NUMBA_CACHE_DIR or
# LITELOC_CPU_ISA do; a failure only warns (the first run then compiles, as without this step).
KERNEL_CACHE="${NUMBA_CACHE_DIR:-$VENV/var/liteloc/numba-cache}"
KERNELS=("$REPO/liteloc_ros/gaussians/_backend_numba.py" "$REPO/liteloc_ros/localization/_kernels.py")
KERNEL_HASH="$( { inputs_hash "$VENV" "${KERNELS[@]}"; stat -c '%n %Y' "${KERNELS[@]}"
  "$VPY" -c 'import numba, sys; print(numba.__version__, sys.version)'
  echo "$KERNEL_CACHE ${LITELOC_CPU_ISA:-native}"; } | sha256sum | cut -d' ' -f1)"
if stamp_ok kernels "$KERNEL_HASH" && [[ -d "$KERNEL_CACHE" ]]; then
  log "numba kernels up to date ($KERNEL_CACHE)"
else
  log "compiling the numba kernels into $KERNEL_CACHE (once: a minute or two on two cores)"
  mkdir -p "$VENV/var"
  if "$VPY" -m liteloc_ros.precompile --quiet > "$VENV/var/precompile.json"; then
    stamp_write kernels "$KERNEL_HASH"
  else
    log "warning: compiling the kernels failed; the first run will compile them instead"
  fi
fi
log "done: activate with 'source $VENV/bin/activate' (nothing else to source)"
