#!/usr/bin/env bash
# Creates .venv (Python 3.11+) and installs shellpga with its test tools, and builds the web
# viewer (scripts/build_viewer.sh: npm ci + esbuild, skipped when up to date or without npm).
# Safe to re-run.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e ".[dev,dask]"
bash scripts/build_viewer.sh
