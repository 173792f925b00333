#!/usr/bin/env bash
# Set up the workbench on a fresh Debian/Ubuntu machine: system libraries, a virtualenv in
# .venv, and the package (with --dev: the test and lint tools too). Safe to run again.
#
#   bash scripts/setup.sh          # to run `workbench demo`
#   bash scripts/setup.sh --dev    # to run the tests
set -euo pipefail
cd "$(dirname "$0")/.."

dev=0
for arg in "$@"; do
  case "$arg" in
    --dev) dev=1 ;;
    *) echo "usage: bash scripts/setup.sh [--dev]" >&2; exit 2 ;;
  esac
done

# Offscreen OpenGL on the CPU (Mesa EGL / OSMesa) for pyrender; Chromium for the browser tests.
apt_pkgs=(libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 libglu1-mesa)
if [ "$dev" = 1 ]; then apt_pkgs+=(chromium fonts-dejavu-core); fi
missing=()
for p in "${apt_pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ "${#missing[@]}" -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    echo "[setup] apt-get install ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  elif command -v sudo >/dev/null; then
    echo "[setup] sudo apt-get install ${missing[*]}"
    sudo apt-get update -qq
    sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  else
    echo "[setup] warning: please install these system packages: ${missing[*]}" >&2
  fi
fi

python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
if [ "$dev" = 1 ]; then
  .venv/bin/python -m pip install -q -e ".[dev]"
else
  .venv/bin/python -m pip install -q -e .
fi
# compile the vision kernels (numba, cached on disk) now rather than in the first run
.venv/bin/python -m workbench.vision.warm
echo "[setup] done: $(.venv/bin/workbench --help | head -1)"
