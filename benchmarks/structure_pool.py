"""Pool runs of the structure grid made on different episodes: every cell of every run a
stratum (`simbench.bench.structure.pooled`).

Each input is a grid's JSON with its ``cells`` (`benchmarks/structure_grid.py`'s
``structure_grid.json``, the bench's ``eval/structure.json``) or the ``--out`` folder of
`benchmarks/structure_grid.py`, whose cached cell files it reads (every cell that script has
run there, whichever invocation ran it). Runs of the same cell on other
episodes are independent strata, so the pooled contrast is the equal-weight mean over all of
them with its normal 95 % interval. Prints one JSON object ({"runs": [per-run pooled],
"pooled": pooled over all}) and a markdown table.

    python benchmarks/structure_pool.py RUN [RUN ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from simbench.bench.structure import pooled

METRIC_COLUMNS = ("collision", "offroad", "score")


def cell_key(cell: dict) -> tuple:
    return cell["scenario"], cell["length_scale"], cell["amplitude"]


def read_cells(path: Path) -> list[dict]:
    """The cells of one run: a grid JSON's ``cells`` or a grid folder's cached cell files."""
    if path.is_dir():
        cells = [json.loads(f.read_text()) for f in sorted(path.glob("*-l*-a*-n*.json"))]
    else:
        data = json.loads(path.read_text()) if path.is_file() else None
        cells = data.get("cells") if isinstance(data, dict) else None
    if not cells:
        raise SystemExit(f"structure_pool: no grid cells in {path}")
    return cells


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="grid JSON files holding 'cells', or grid folders")
    args = parser.parse_args()
    runs = [read_cells(Path(path)) for path in args.runs]
    keys = [{cell_key(c) for c in cells} for cells in runs]
    out = {
        "runs": [
            {"file": p, "cells": len(c), "pooled": pooled(c)}
            for p, c in zip(args.runs, runs, strict=True)
        ],
        "cells_in_every_run": len(set.intersection(*keys)),
        "pooled": pooled([c for cells in runs for c in cells]),
    }
    print(json.dumps(out, sort_keys=True))
    head = " | ".join(
        f"Δ {m}, " + " / ".join(["run"] * len(runs) + ["all"]) for m in METRIC_COLUMNS
    )
    print(f"\n| contrast | {head} |\n|---|" + "---|" * len(METRIC_COLUMNS))
    for contrast, stats in out["pooled"].items():
        cols = []
        for m in METRIC_COLUMNS:
            parts = [
                f"{r['pooled'][contrast][m]['mean']:+.3f}"
                for r in out["runs"]
                if m in r["pooled"][contrast]
            ]
            if m in stats:
                lo, hi = stats[m]["ci95"]
                parts.append(
                    f"**{stats[m]['mean']:+.3f} [{lo:+.3f}, {hi:+.3f}]** (n = {stats[m]['n']})"
                )
            cols.append(" / ".join(parts))
        print(f"| {contrast} | " + " | ".join(cols) + " |")


if __name__ == "__main__":
    main()
