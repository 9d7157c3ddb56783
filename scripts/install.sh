#!/usr/bin/env bash
# Installs everything sidp needs on a fresh Debian/Ubuntu machine with Python 3.11:
# system libraries (apt-get), a virtual environment in .venv, the CPU build of torch
# (pinned: an unpinned torch pulls a multi-GB CUDA build), and the package itself.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
SUDO=""
if [ "$(id -u)" != "0" ] && command -v sudo >/dev/null 2>&1; then SUDO="sudo"; fi

# Open3D links libusb-1.0 at import time; libgl/libgomp cover minimal images.
if ! ldconfig -p 2>/dev/null | grep -q "libusb-1.0.so.0"; then
  $SUDO apt-get install -y --no-install-recommends libusb-1.0-0 >/dev/null 2>&1 || {
    $SUDO apt-get update >/dev/null && $SUDO apt-get install -y --no-install-recommends libusb-1.0-0 >/dev/null; }
fi

if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
. .venv/bin/activate
python -m pip install --quiet --upgrade pip
python -m pip install --quiet "torch==2.13.0"
python -m pip install --quiet -e ".[${SIDP_EXTRAS:-test}]"
