#!/usr/bin/env bash
# tools/install_ros2_tools.sh SRC_DIR: the official ROS 2 command-line tools (`ros2 launch`,
# `ros2 run`, `ros2 param`, `ros2 topic`, `ros2 node`) for registry mode, where the package
# registry has no wheels of them.
#
# SRC_DIR holds the Jazzy sources of ros2/launch, ros2/launch_ros, ros2/ros2cli,
# ros2/rosidl_runtime_py and ros2/rcl_interfaces, in any layout (e.g. a `vcs import` of
# ros2.repos, or one folder per repository): each package is found by the name in its
# package.xml. Nothing is downloaded here but the three Python libraries of
# requirements/ros2tools.lock (pinned and hashed, from the package registry); the ROS code
# comes only from SRC_DIR, and neither it nor what is built from it belongs in the repository.
#
# What it does:
#  1. installs requirements/ros2tools.lock into .venv (--no-deps: it pins only what
#     requirements/jazzy.lock does not, so no version the project runs on moves);
#  2. builds, with the colcon of .venv, the pure-Python packages launch, launch_xml,
#     launch_yaml, launch_ros, ros2launch, ros2cli, ros2pkg, ros2run, ros2service, ros2param,
#     ros2topic, ros2node, rosidl_runtime_py and the interface package composition_interfaces
#     (launch_ros imports it; it has no wheel) into .ros2-tools/install, beside .venv.
# ./omni sources .ros2-tools/install when it exists, so `./omni exec ros2 launch ...` works.
# `rm -rf .ros2-tools` removes them; a new main lock (a rebuilt .venv) needs this run again.
# On a full ROS 2 install (ROS_DISTRO set) the distribution has these tools: nothing to do.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
LOCK="$ROOT/requirements/ros2tools.lock"
BASE="$ROOT/.ros2-tools"

say() { printf 'install_ros2_tools: %s\n' "$*"; }
die() { printf 'install_ros2_tools: error: %s\n' "$*" >&2; exit 1; }

[ $# -eq 1 ] && [ -n "$1" ] || die "usage: tools/install_ros2_tools.sh SRC_DIR (the Jazzy sources of launch, launch_ros, ros2cli, rosidl_runtime_py and rcl_interfaces)"
[ -d "$1" ] || die "SRC_DIR $1 is not a directory"
SRC="$(cd "$1" && pwd)"
if [ -n "${ROS_DISTRO:-}" ]; then
  die "ROS_DISTRO=$ROS_DISTRO is sourced: that distribution already has ros2 launch (this script is for registry mode)"
fi
[ -x "$VENV/bin/python" ] && [ -f "$ROOT/install/.omni-build" ] \
  || die ".venv or the workspace is missing; run 'make setup' first"

# Package name -> the release series of Jazzy it must belong to (the version in package.xml).
PACKAGES=(
  "launch 3.4." "launch_xml 3.4." "launch_yaml 3.4."
  "launch_ros 0.26." "ros2launch 0.26."
  "ros2cli 0.32." "ros2pkg 0.32." "ros2run 0.32." "ros2service 0.32." "ros2param 0.32."
  "ros2topic 0.32." "ros2node 0.32."
  "rosidl_runtime_py 0.13."
  "composition_interfaces 2.0."
)

# --- 1. find every package in SRC_DIR ------------------------------------------------------------
declare -A FOUND=()
while IFS= read -r -d '' xml; do
  name="$(sed -n 's:.*<name>\s*\([A-Za-z0-9_]*\)\s*</name>.*:\1:p' "$xml" | head -n 1)"
  [ -n "$name" ] || continue
  dir="$(dirname "$xml")"
  if [ -n "${FOUND[$name]:-}" ] && [ "${FOUND[$name]}" != "$dir" ]; then
    die "two packages named $name in SRC_DIR: ${FOUND[$name]} and $dir"
  fi
  FOUND[$name]="$dir"
done < <(find "$SRC" \( -name build -o -name install -o -name log -o -name .git \) -prune \
           -o -name package.xml -print0)

paths=()
missing=()
for entry in "${PACKAGES[@]}"; do
  read -r name series <<< "$entry"
  dir="${FOUND[$name]:-}"
  if [ -z "$dir" ]; then
    missing+=("$name")
    continue
  fi
  version="$(sed -n 's:.*<version>\s*\([0-9.]*\)\s*</version>.*:\1:p' "$dir/package.xml" | head -n 1)"
  case "$version" in
    "$series"*) ;;
    *) die "$name in $dir is version ${version:-?}, not Jazzy's ${series}x (check out the jazzy branch)" ;;
  esac
  paths+=("$dir")
done
[ ${#missing[@]} -eq 0 ] || die "not found in $SRC: ${missing[*]} (it needs the Jazzy sources of launch, launch_ros, ros2cli, rosidl_runtime_py and rcl_interfaces)"

# --- 2. the Python libraries they need ------------------------------------------------------------
want="$(cat "$VENV/.omni-lock")-$(sha256sum "$LOCK" | cut -c1-16)"
if [ "$(cat "$VENV/.omni-ros2tools" 2>/dev/null)" != "$want" ]; then
  say "installing ${LOCK#"$ROOT"/} into .venv"
  mkdir -p "$ROOT/log"
  if ! "$VENV/bin/pip" install --disable-pip-version-check --require-hashes --no-deps -r "$LOCK" \
        > "$ROOT/log/omni-pip-ros2tools.txt" 2>&1; then
    grep -v '^WARNING: Location' "$ROOT/log/omni-pip-ros2tools.txt" | tail -n 20 >&2
    die "pip could not install ${LOCK#"$ROOT"/}; the full output is in log/omni-pip-ros2tools.txt"
  fi
  echo "$want" > "$VENV/.omni-ros2tools"
fi

# --- 3. build them beside .venv -------------------------------------------------------------------
say "building ${#paths[@]} packages from $SRC into ${BASE#"$ROOT"/}/install"
rm -rf "$BASE"
mkdir -p "$BASE"
echo "built by tools/install_ros2_tools.sh: not part of the repository" > "$BASE/README"
touch "$BASE/COLCON_IGNORE"
export PATH="$VENV/bin:$PATH"
export CMAKE_PREFIX_PATH="$VENV${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}"
export AMENT_PREFIX_PATH="$VENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
if ! (cd "$BASE" && colcon --log-base "$BASE/log" build --paths "${paths[@]}" \
        --build-base "$BASE/build" --install-base "$BASE/install" \
        --event-handlers console_cohesion- summary+ \
        --cmake-args -DPython3_EXECUTABLE="$VENV/bin/python" -DBUILD_TESTING=OFF) \
      > "$BASE/build.txt" 2>&1; then
  tail -n 40 "$BASE/build.txt" >&2
  die "colcon build failed; the full output is in ${BASE#"$ROOT"/}/build.txt"
fi
tail -n 2 "$BASE/build.txt"

# --- 4. check that the tools run --------------------------------------------------------------------
if ! "$ROOT/omni" exec ros2 launch --help > "$BASE/check.txt" 2>&1; then
  tail -n 20 "$BASE/check.txt" >&2
  die "the tools were built but 'ros2 launch --help' fails; see ${BASE#"$ROOT"/}/check.txt"
fi
say "ready: ./omni exec ros2 launch modelo_omnidireccional omni_ekf.launch.py"
