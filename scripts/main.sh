#!/usr/bin/env bash
# The main job on the built-in default scenario. Usage: bash scripts/main.sh [OUT_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT="${1:-out/default}"
mkdir -p "$OUT"
.venv/bin/simbench roads show --scenario correlated --seed 0 --out "$OUT/roads.png"
.venv/bin/simbench roads stats --scenario correlated --seed 0 --json | tee "$OUT/roads.json"
.venv/bin/simbench scenes simulate --scenario correlated --seed 0 --out "$OUT/scene.npz"
echo "results in $OUT"
