#!/usr/bin/env bash
# The README's test command: pytest over tests/ and nbval over every notebook (CI-sized).
set -euo pipefail
BIN=${1:-.venv/bin}
export OPEN3D_DISABLE_WEB_VISUALIZER=true MPLBACKEND=Agg PYTHONHASHSEED=0
NB=$(ls notebooks/*.ipynb 2>/dev/null || true)
"$BIN/python" -m pytest -q -p no:cacheprovider tests $NB ${NB:+--nbval-lax}
