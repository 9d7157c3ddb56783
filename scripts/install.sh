#!/usr/bin/env bash
# Installs everything sidp needs on a fresh Debian/Ubuntu machine with Python 3.11:
# system libraries (apt-get), a virtual environment in .venv, the CPU build of torch
# (pinned: an unpinned torch pulls a multi-GB CUDA build), and the package itself.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
SUDO=""
if [ "$(id -u)" != "0" ] && command -v sudo >/dev/null 2>&1; then SUDO="sudo"; fi

# System libraries Open3D's wheel links at import time (its ldd), as soname:package; only the
# missing ones are installed. libusb-1.0-0 is the one a stock Python image lacks; the GL/X11
# ones are missing on minimal images.
LDCONFIG=$(command -v ldconfig || echo /sbin/ldconfig)  # /sbin is not on every user's PATH
MISSING=""
for pair in libusb-1.0.so.0:libusb-1.0-0 libGL.so.1:libgl1 libEGL.so.1:libegl1 libX11.so.6:libx11-6 \
            libudev.so.1:libudev1 libgomp.so.1:libgomp1; do
  if ! "$LDCONFIG" -p 2>/dev/null | grep -q "${pair%%:*}"; then MISSING="$MISSING ${pair##*:}"; fi
done
# Debian's own Python needs python3-venv for `-m venv` (ensurepip); pyenv/python.org builds have it.
if [ ! -x .venv/bin/python ] && ! "$PY" -c "import ensurepip" >/dev/null 2>&1; then
  MISSING="$MISSING python3-venv"
fi
if [ -n "$MISSING" ]; then
  echo "install.sh: apt-get install$MISSING"
  # shellcheck disable=SC2086
  $SUDO apt-get install -y --no-install-recommends --no-upgrade $MISSING >/dev/null 2>&1 || {
    $SUDO apt-get update >/dev/null && $SUDO apt-get install -y --no-install-recommends --no-upgrade $MISSING >/dev/null; }
fi

if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
. .venv/bin/activate
python -m pip install --quiet --upgrade pip
python -m pip install --quiet "torch==2.13.0"
python -m pip install --quiet -e ".[${SIDP_EXTRAS:-test}]"
