#!/usr/bin/env bash
# The main job on the built-in default scenario. Usage: bash scripts/main.sh [OUT_DIR]
#
# With reference checkpoints in models/reference/quick/ it is `simbench bench --preset quick`
# (the iid-vs-LRPD report). Without them it runs the pipeline stages that need no trained
# model on the default `correlated` scenario: a road map, a dataset with its exactness
# self-check and a Figure-2-style plot, and a paired closed-loop comparison of the
# corruptor's observation reduced to det / iid / LRPD uncertainty against the oracle map.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT="${1:-out/default}"
SB=.venv/bin/simbench
if [ -d models/reference/quick ]; then
    exec "$SB" bench --preset quick --out "$OUT"
fi
mkdir -p "$OUT"
"$SB" roads show --scenario correlated --seed 0 --out "$OUT/roads.png"
"$SB" generate --scenario correlated --scenes 4 --seed 0 --workers 2 --out "$OUT/data"
"$SB" inspect "$OUT/data" | tee "$OUT/inspect.txt"
"$SB" plot "$OUT/data" --frame 10 --out "$OUT/frame.png"
"$SB" rollout --scenario correlated --episodes 10 --workers 2 --seed 0 --json \
    --out "$OUT/rollout" | tee "$OUT/rollout.json"
echo "results in $OUT"
