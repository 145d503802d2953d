#!/usr/bin/env bash
# Create .venv (if missing) and install simbench with its test and optional extras.
# Idempotent: reinstalls only when pyproject.toml or this script changed.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
VENV="${SIMBENCH_VENV:-.venv}"
if [ ! -x "$VENV/bin/python" ]; then
    "$PYTHON" -m venv "$VENV"
fi
STAMP="$VENV/.simbench-installed"
WANT="$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)"
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$WANT" ]; then
    "$VENV/bin/python" -m pip install -q --upgrade pip
    # The CPU build of torch first: a bare `torch` requirement would pull a multi-GB CUDA build.
    "$VENV/bin/python" -m pip install -q "torch==2.13.0"
    "$VENV/bin/python" -m pip install -q -e ".[dev,highway,nuscenes,rl,ray]"
    # The devkit's own pins (numpy<2, shapely~=2.0.3) would downgrade the environment; the
    # parts simbench uses work with current numpy/shapely (see docs/nuscenes.md).
    "$VENV/bin/python" -m pip install -q --no-deps "nuscenes-devkit==1.2.0"
    echo "$WANT" > "$STAMP"
fi
