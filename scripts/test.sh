#!/usr/bin/env bash
# The README's test command: pytest over tests/ and nbval over every notebook (CI-sized),
# ending with the 20 slowest tests (where to look when CI grows past its 30-minute aim).
set -euo pipefail
BIN=${1:-.venv/bin}
export OPEN3D_DISABLE_WEB_VISUALIZER=true MPLBACKEND=Agg PYTHONHASHSEED=0
# Nothing can hang CI: each test (and each nbval cell) fails after 900 s (pytest-timeout;
# pyproject sets the same), a notebook cell under nbval after 300 s (a CI-sized notebook runs in
# 10-45 s in all), and the papermill tests pass --execution-timeout 300 per cell.
NB=$(ls notebooks/*.ipynb 2>/dev/null || true)
"$BIN/python" -m pytest -q -p no:cacheprovider --durations=20 --timeout=900 tests $NB \
    ${NB:+--nbval-lax --nbval-cell-timeout=300}
