#!/usr/bin/env bash
# Install the Debian packages of DESIGN.md's recipe when any is missing (as root), or say what to run.
# With the argument "bench": the benchmarks' packages too (CGAL's headers for bench_arap.py).
set -euo pipefail
packages="pocl-opencl-icd ocl-icd-libopencl1 python3-openvdb python3-venv libusb-1.0-0 libopenvdb-tools libgl1 libegl1"
# bpy (the Blender venv of `make test`) links these X11 libraries
packages="$packages libx11-6 libxext6 libxrender1 libxfixes3 libxi6 libxkbcommon0 libsm6"
if [ "${1:-}" = "bench" ]; then
  packages="$packages g++ libcgal-dev libeigen3-dev"
fi
missing=""
for p in $packages; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
[ -z "$missing" ] && exit 0
if [ "$(id -u)" -ne 0 ]; then
  echo "spacedeform needs these Debian packages:$missing" >&2
  echo "run as root:  apt-get update && apt-get install -y$missing" >&2
  exit 1
fi
echo "installing Debian packages:$missing"
export DEBIAN_FRONTEND=noninteractive
apt-get update -q
apt-get install -y -q $missing
