"""Experiment: where does map-uncertainty *structure* matter to driving? Oracle maps, paired.

The design and the statistics are `simbench.bench.structure` (the bench runs the same grid
at its preset's size, stage ``eval/structure``); this script runs any size, one cell at a
time, cached in ``--out``.

In every cell of a grid over the along-line noise length scale ℓ and an amplitude factor a
(every noise standard deviation of the scenario — white, along-line, rigid — times a), the
env's map is the corruptor's observation, the same means in every variant, with

- ``lrpd``: its exact Σ_true as low rank plus diagonal (``observation-lrpd``),
- ``iid``:  diag(Σ_true) (``observation-iid``),
- ``none``: no uncertainty (``observation-det``) — the uncertainty-blind control: the planner
  reads the map's uncertainty only through the observation's covariance, so on these maps it
  is exactly an uncertainty-blind planner on the same means;

same episodes (road, traffic, noise, planner seeds; `simbench.env.rollout`), constant-velocity
forecasts (which ignore the map), the built-in planner. Per cell: the paired differences
lrpd − iid and iid − none of collision, off-road and score with 95 % bootstrap intervals, and
the n at which the interval's half-width would reach `--half-width` (0.03): n = (1.96·sd /
h)², from the per-episode differences' standard deviation; a heat map "where structure
matters" of Δscore(lrpd − iid) with n per cell when matplotlib is there.

The full grid (ℓ ∈ {0, 2, 5, 10, 30} m × a ∈ {1, 2, 4} on correlated and harsh) needs many
episodes per cell; ``--episodes`` sizes it to the time there is. Prints one JSON object and
writes it with the figure to ``--out``.

    python benchmarks/structure_grid.py --out DIR [--scenarios correlated,harsh]
        [--length-scales 0,2,5,10,30] [--amplitudes 1,2,4] [--episodes 50] [--episode-s 20]
        [--workers 1] [--seed 0]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

from simbench.bench.structure import GridSpec, heatmap, run_cell  # noqa: E402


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
        "half_width": args.half_width,
        "episode_s": args.episode_s,
        "seed": args.seed,
        "figure": str(out / "structure_grid.png") if figure else None,
    }
    (out / "structure_grid.json").write_text(json.dumps(report, indent=2, sort_keys=True))
    print(json.dumps(report, sort_keys=True))


if __name__ == "__main__":
    main()
