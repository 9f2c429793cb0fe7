#!/usr/bin/env bash
# Set up PointVoteNet in ./.venv: system library for Open3D, pinned CPU PyTorch, the package.
# Safe to run again; it installs only what is missing. Usage: ./setup.sh [--dev]
set -euo pipefail
cd "$(dirname "$0")"

# Open3D's Python module links against libusb-1.0.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1\.0\.so\.0'; then
  echo "setup: installing the system library libusb-1.0 (needed by Open3D)"
  SUDO=""
  [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

PYTHON="${PYTHON:-python3.11}"
command -v "$PYTHON" >/dev/null || PYTHON=python3
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $("$PYTHON" --version)"
  "$PYTHON" -m venv .venv
fi
PIP=(.venv/bin/python -m pip --disable-pip-version-check -q)
# The CPU build of PyTorch, pinned: an unpinned 'torch' pulls a multi-GB CUDA build.
if ! .venv/bin/python -c "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '2.13.0')" 2>/dev/null; then
  echo "setup: installing torch==2.13.0 (CPU)"
  "${PIP[@]}" install torch==2.13.0 2> >(grep -v -e '^WARNING: Location' >&2)
fi
EXTRAS="baselines"
[ "${1:-}" = "--dev" ] && EXTRAS="baselines,dev"
echo "setup: installing pointvotenet[$EXTRAS]"
"${PIP[@]}" install -e ".[$EXTRAS]" 2> >(grep -v -e '^WARNING: Location' >&2)
.venv/bin/python -c "import open3d, torch, pointvotenet; print('setup: ok, pointvotenet', pointvotenet.__version__, '| torch', torch.__version__, '| open3d', open3d.__version__)"
