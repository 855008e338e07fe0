#!/usr/bin/env bash
# Builds tf2_msgs (TFMessage only) from msgs_adapters/ros_interfaces/tf2_msgs into the venv prefix,
# with the ROS 2 Jazzy PyPI wheels (ament_cmake, rosidl generators) and this machine's cmake + C
# compiler. The PyPI wheels ship no tf2_msgs, and without it the node can neither publish /tf nor
# read /tf_static. Called by bootstrap.sh with the venv active; usable alone the same way.
#   - skipped when a tf2_msgs from outside the venv is importable (a ROS workspace keeps its own);
#   - idempotent: a stamp over the package sources and the generator wheels' versions
#     (DSMNET_REBUILD_TF2_MSGS=1 forces a build).
# Installed into the venv prefix (lib/, share/, lib/python3.X/site-packages/), which rclpy's
# wheels already search, so no setup.bash is needed.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PKG_SRC="$ROOT/msgs_adapters/ros_interfaces/tf2_msgs"
PREFIX="${VIRTUAL_ENV:?build_tf2_msgs.sh: activate the venv first (. .venv/bin/activate)}"
BUILD_DIR="$ROOT/build/tf2_msgs"
STAMP="$PREFIX/.dsmnet_tf2_msgs_stamp"
say() { printf '[build_tf2_msgs] %s\n' "$*"; }

src_hash="$( (cd "$PKG_SRC" && cat package.xml CMakeLists.txt msg/*.msg; \
  python -m pip list --disable-pip-version-check 2>/dev/null | grep -i -e rosidl -e ament-cmake || true) \
  | sha256sum | cut -c1-16)"
# where an importable tf2_msgs lives: outside this prefix it is a ROS install's, and stays
tf2_path="$(python -c 'import tf2_msgs.msg, tf2_msgs; print(tf2_msgs.__path__[0])' 2>/dev/null || true)"
if [ -n "$tf2_path" ] && [[ "$tf2_path" != "$PREFIX"/* ]]; then
  say "a tf2_msgs is importable already ($tf2_path): not building ours"
  exit 0
fi
if [ -n "$tf2_path" ] && [ "$(cat "$STAMP" 2>/dev/null || true)" = "$src_hash" ] && \
   [ -z "${DSMNET_REBUILD_TF2_MSGS:-}" ]; then
  say "tf2_msgs up to date"
  exit 0
fi
for tool in cmake cc; do
  command -v "$tool" >/dev/null 2>&1 || { echo "build_tf2_msgs.sh: '$tool' not found (needs cmake and a C/C++ compiler)" >&2; exit 1; }
done

say "building tf2_msgs into $PREFIX"
export AMENT_PREFIX_PATH="$PREFIX${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
export CMAKE_PREFIX_PATH="$PREFIX${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}"
mkdir -p "$BUILD_DIR" "$ROOT/log"
log="$ROOT/log/build_tf2_msgs.txt"
{
  cmake -S "$PKG_SRC" -B "$BUILD_DIR" -DCMAKE_BUILD_TYPE=Release -DCMAKE_INSTALL_PREFIX="$PREFIX" \
    -DPython3_EXECUTABLE="$(command -v python)" -DBUILD_TESTING=OFF &&
  cmake --build "$BUILD_DIR" -j "${DSMNET_BUILD_JOBS:-2}" &&
  cmake --install "$BUILD_DIR"
} > "$log" 2>&1 || { tail -40 "$log" >&2; echo "build_tf2_msgs.sh: build failed (full log: $log)" >&2; exit 1; }
python -c 'import tf2_msgs.msg' || { echo "build_tf2_msgs.sh: built, but tf2_msgs.msg does not import" >&2; exit 1; }
echo "$src_hash" > "$STAMP"
say "tf2_msgs built and installed ($(python -c 'import tf2_msgs; print(tf2_msgs.__path__[0])'))"
