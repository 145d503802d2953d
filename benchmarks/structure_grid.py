"""Experiment: where does map-uncertainty *structure* matter to driving? Oracle maps, paired.

The design and the statistics are `simbench.bench.structure` (the bench runs the same grid
at its preset's size, stage ``eval/structure``); this script runs any size, one cell at a
time, cached in ``--out``.

Per cell (ℓ × amplitude, per scenario): the observation with Σ_true, with diag Σ_true and
without uncertainty on the same episodes, their rates and the paired differences with 95 %
intervals and the n a ±`--half-width` interval needs; a heat map of Δscore(lrpd − iid).

The full grid (ℓ ∈ {0, 2, 5, 10, 30} m × a ∈ {1, 2, 4} on correlated and harsh) needs many
episodes per cell; ``--episodes`` sizes it to the time there is. Prints one JSON object and
writes it with the figure to ``--out``.

    python benchmarks/structure_grid.py --out DIR [--scenarios correlated,harsh]
        [--length-scales 0,2,5,10,30] [--amplitudes 1,2,4] [--episodes 50] [--episode-s 20]
        [--workers 1] [--seed 0] [--half-width 0.03] [--map-update-s 0.5]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

from simbench.bench.structure import GridSpec, heatmap, pooled, run_cell  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--scenarios", default="correlated,harsh")
    parser.add_argument("--length-scales", default="0,2,5,10,30")
    parser.add_argument("--amplitudes", default="1,2,4")
    parser.add_argument("--episodes", type=int, default=50, help="paired episodes per cell")
    parser.add_argument("--episode-s", type=float, default=20.0)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--half-width", type=float, default=0.03)
    parser.add_argument("--map-update-s", type=float, default=0.5, help="perception period")
    args = parser.parse_args()
    grid = GridSpec(
        scenarios=tuple(args.scenarios.split(",")),
        length_scales=tuple(float(x) for x in args.length_scales.split(",")),
        amplitudes=tuple(float(x) for x in args.amplitudes.split(",")),
        episodes=args.episodes,
        episode_s=args.episode_s,
        seed=args.seed,
        half_width=args.half_width,
        map_update_s=args.map_update_s,
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cells = []
    for sc, ell, amp in grid.cells:
        tag = f"n{args.episodes}-s{args.episode_s:g}-u{args.map_update_s:g}"
        cache = out / f"{sc}-l{ell:g}-a{amp:g}-{tag}.json"
        if not cache.is_file():
            cell = run_cell(grid, sc, ell, amp, workers=args.workers)
            cache.write_text(json.dumps(cell, indent=2, sort_keys=True))
            print(json.dumps({k: cell[k] for k in ("scenario", "length_scale", "amplitude",
                                                   "wall_s")}), flush=True)  # fmt: skip
        cells.append(json.loads(cache.read_text()))
    figure = heatmap(cells, out / "structure_grid.png")
    report = {
        "cells": cells,
        "pooled": pooled(cells),
        "half_width": args.half_width,
        "episode_s": args.episode_s,
        "seed": args.seed,
        "figure": str(out / "structure_grid.png") if figure else None,
    }
    (out / "structure_grid.json").write_text(json.dumps(report, indent=2, sort_keys=True))
    print(json.dumps(report, sort_keys=True))


if __name__ == "__main__":
    main()
