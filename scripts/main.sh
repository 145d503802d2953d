#!/usr/bin/env bash
# The main job on the built-in default scenario: `simbench bench --preset quick`, the
# iid-vs-LRPD report (data -> mapper -> predictor -> closed loop) from the reference
# checkpoints in models/reference/quick/. Usage: bash scripts/main.sh [OUT_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT="${1:-out/quick}"
"${SIMBENCH_VENV:-.venv}/bin/simbench" bench --preset quick --out "$OUT"
echo "report: $OUT/report/report.md"
