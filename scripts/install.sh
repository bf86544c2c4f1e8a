#!/usr/bin/env bash
# Set up GuardVLA on a fresh machine: offscreen-rendering libraries (apt, when missing), a virtual environment
# in .venv, the CPU build of torch 2.13.0 first (a loose torch requirement would pull a CUDA build), then the
# package. Usage: bash scripts/install.sh [--dev]   (--dev adds the test dependencies)
set -euo pipefail
cd "$(dirname "$0")/.."

extras=""
[ "${1:-}" = "--dev" ] && extras="[dev]"

need=()
for pkg in libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
  echo "installing offscreen rendering libraries: ${need[*]}"
  SUDO=""
  [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
fi
# --dev: the headless browser that tests/test_report.py opens reports in (its browser check skips without it)
if [ -n "$extras" ] && ! dpkg -s chromium >/dev/null 2>&1; then
  echo "installing chromium (for the report test)"
  SUDO=""
  [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  { $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq chromium >/dev/null; } \
    || echo "chromium could not be installed: tests/test_report.py's browser check will be skipped"
fi

PY="${PYTHON:-python3}"
"$PY" -c 'import sys; assert sys.version_info >= (3, 11), "GuardVLA needs Python 3.11+"'
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
.venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -e ".${extras}"
# --dev: openpi's own client, for the test that it talks to `guardvla serve --protocol openpi`. Without its
# dependencies: it pins numpy<2 while using only msgpack, websockets and numpy, all installed above.
[ -n "$extras" ] && .venv/bin/python -m pip install -q --no-deps "openpi-client==0.1.2"
.venv/bin/python -c "import torch, guardvla; print('guardvla ready: torch', torch.__version__)"
