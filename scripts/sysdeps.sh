#!/usr/bin/env bash
# Debian packages the project needs: libusb-1.0-0 (open3d loads it) and colcon with its ROS plugin
# (the test that builds the package the way `colcon build` does on a ROS install).
set -euo pipefail

missing=()
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || missing+=(libusb-1.0-0)
command -v colcon >/dev/null 2>&1 || missing+=(colcon python3-colcon-ros)
[ ${#missing[@]} -eq 0 ] && exit 0

if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" -eq 0 ]; then
  echo "installing Debian packages: ${missing[*]}"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null \
    || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null; }
elif printf '%s\n' "${missing[@]}" | grep -q libusb; then
  echo "open3d needs Debian's libusb-1.0-0: run 'sudo apt-get install libusb-1.0-0', then make again" >&2
  exit 1
else
  echo "note: colcon is not installed ('sudo apt-get install colcon python3-colcon-ros'); the colcon layout test will skip" >&2
fi
