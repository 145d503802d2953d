#!/usr/bin/env bash
# Set up (if needed) and run the test suite. Extra arguments go to pytest, e.g. -m "not slow"
# for a quick run without the tests marked slow (CI runs them all).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# --durations=20: the 20 slowest tests close every run (CI included), so a slow one shows.
.venv/bin/python -m pytest --durations=20 "$@"
