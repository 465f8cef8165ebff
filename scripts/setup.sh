#!/usr/bin/env bash
# Create or refresh the project's virtual environment; safe to run again.
set -euo pipefail
PY=${1:-python3}
VENV=${2:-.venv}
# open3d needs libusb-1.0 at import time (REFERENCE.md §7); install it when missing.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "[setup] installing system library libusb-1.0-0 for open3d"
    (apt-get update -qq || true) && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0
  else
    echo "[setup] WARNING: libusb-1.0-0 is missing; install it (apt-get install libusb-1.0-0) for open3d" >&2
  fi
fi
if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating $VENV"
  "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null 2>&1 || true
echo "[setup] installing environment.txt (one pip call, torch pinned)"
"$VENV/bin/python" -m pip install -q -r environment.txt
"$VENV/bin/python" -m pip install -q --no-deps -r environment-nodeps.txt
"$VENV/bin/python" -m pip install -q --no-deps -e . >/dev/null
"$VENV/bin/python" - <<'PYEOF'
import torch
assert torch.__version__.startswith("2.13.0"), f"expected torch 2.13.0, got {torch.__version__}"
print(f"[setup] torch {torch.__version__} ok")
PYEOF
