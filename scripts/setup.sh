#!/usr/bin/env bash
# Set up hyloc on a fresh machine: system library for open3d, a virtual environment in the repo,
# the CPU build of torch first (so nothing pulls a multi-GB CUDA build), then hyloc editable.
# Idempotent: re-running after an unchanged pyproject.toml does nothing.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null 2>&1 || PYTHON=python3

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "setup: installing libusb-1.0-0 (needed by open3d)"
    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "setup: warning: libusb-1.0 not found and not root; install the Debian package libusb-1.0-0" >&2
  fi
fi

# docker-compose (v1) validates compose.yaml offline in the tests; optional
if ! command -v docker-compose >/dev/null 2>&1 && [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq docker-compose >/dev/null 2>&1 \
    || echo "setup: note: docker-compose not installed; the compose.yaml check will be skipped" >&2
fi

# openssl makes the throwaway CA of the TLS test (tests/integration/test_security.py); usually present
if ! command -v openssl >/dev/null 2>&1 && [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq openssl >/dev/null 2>&1 \
    || echo "setup: note: openssl not installed; the TLS test will be skipped" >&2
fi

stamp="$VENV/.hyloc-installed"
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi
[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
pip() { "$VENV/bin/python" -m pip --disable-pip-version-check -q "$@" 2>&1 | grep -v "^WARNING: Location" || true; }
echo "setup: installing torch==2.13.0 (CPU) and hyloc into $VENV"
pip install torch==2.13.0
"$VENV/bin/python" -c "import torch" || { echo "setup: torch failed to install" >&2; exit 1; }
pip install -e ".[dev]"
"$VENV/bin/python" -c "import zenoh, mcap, open3d, gpytorch, numba" || { echo "setup: dependencies failed to import" >&2; exit 1; }
echo "$want" > "$stamp"
