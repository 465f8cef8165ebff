#!/usr/bin/env bash
# The README's test command: pytest over tests/ and nbval over every notebook (CI-sized),
# ending with the 20 slowest tests (where to look when CI grows past its 30-minute aim).
set -euo pipefail
BIN=${1:-.venv/bin}
export OPEN3D_DISABLE_WEB_VISUALIZER=true MPLBACKEND=Agg PYTHONHASHSEED=0
NB=$(ls notebooks/*.ipynb 2>/dev/null || true)
"$BIN/python" -m pytest -q -p no:cacheprovider --durations=20 tests $NB ${NB:+--nbval-lax}
