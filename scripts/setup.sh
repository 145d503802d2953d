#!/usr/bin/env bash
# Create .venv (if missing) and install simbench with its test and optional extras.
# Idempotent: reinstalls only when pyproject.toml, this script or $SIMBENCH_TORCH changed.
#
# Environment:
#   SIMBENCH_VENV   the venv to use (default .venv)
#   PYTHON          the interpreter that creates it (default python3, >= 3.11)
#   SIMBENCH_TORCH  which build of torch (the version is pyproject.toml's pin):
#                     unset  whatever pip resolves: a local or cached wheel where pip is set up
#                            with one, else the package index's build for this platform, which
#                            on Linux x86-64 is the CUDA build (several GB)
#                     cpu    the CPU-only build, from the PyTorch CPU wheel index
#                   A torch of the pinned version that is already installed is kept, whatever
#                   its build (uninstall it first to switch).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
VENV="${SIMBENCH_VENV:-.venv}"
TORCH_BUILD="${SIMBENCH_TORCH:-}"
TORCH_CPU_INDEX="https://download.pytorch.org/whl/cpu"
case "$TORCH_BUILD" in
    "" | cpu) ;;
    *)
        echo "setup.sh: SIMBENCH_TORCH must be unset or 'cpu', got '$TORCH_BUILD'" >&2
        exit 2
        ;;
esac
if [ ! -x "$VENV/bin/python" ]; then
    "$PYTHON" -m venv "$VENV"
fi
STAMP="$VENV/.simbench-installed"
WANT="$( (cat pyproject.toml scripts/setup.sh && echo "torch=$TORCH_BUILD") | sha256sum | cut -d' ' -f1)"
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$WANT" ]; then
    "$VENV/bin/python" -m pip install -q --upgrade pip
    TORCH_REQ="$("$VENV/bin/python" -c '
import re, tomllib
deps = tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]
print(next(d for d in deps if re.match(r"torch\s*[=<>~!]", d)))
')"
    # torch first and on its own, so that the build chosen here is the one installed.
    if [ "$TORCH_BUILD" = cpu ]; then
        echo "setup.sh: installing $TORCH_REQ, CPU-only build ($TORCH_CPU_INDEX)" >&2
        "$VENV/bin/python" -m pip install -q --index-url "$TORCH_CPU_INDEX" "$TORCH_REQ"
    else
        echo "setup.sh: installing $TORCH_REQ as pip resolves it (a local wheel if pip has" \
            "one, else the index's build for this platform: CUDA on Linux x86-64);" \
            "SIMBENCH_TORCH=cpu for the CPU-only build" >&2
        "$VENV/bin/python" -m pip install -q "$TORCH_REQ"
    fi
    "$VENV/bin/python" -m pip install -q -e ".[dev,highway,nuscenes,rl,ray]"
    # The devkit's own pins (numpy<2, shapely~=2.0.3) would downgrade the environment; the
    # parts simbench uses work with current numpy/shapely (see docs/nuscenes.md).
    "$VENV/bin/python" -m pip install -q --no-deps "nuscenes-devkit==1.2.0"
    echo "$WANT" > "$STAMP"
fi
