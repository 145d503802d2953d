"""Experiment: where does map-uncertainty *structure* matter to driving? Oracle maps, paired.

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
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from simbench.env.rollout import (  # noqa: E402
    RolloutSpec,
    bootstrap_ci,
    jsonable,
    run_rollouts,
    variant_config,
)
from simbench.scenario import load_scenario  # noqa: E402

VARIANTS = {"lrpd": "observation-lrpd", "iid": "observation-iid", "none": "observation-det"}
CONTRASTS = (("lrpd", "iid"), ("iid", "none"), ("lrpd", "none"))
METRICS = ("collision", "offroad", "score")
# The noise standard deviations an amplitude factor scales, per [noise.<component>] table.
SIGMAS = {
    "white": ("sigma",),
    "along_line": ("sigma_normal0", "sigma_normal1", "sigma_tangent0", "sigma_tangent1"),
    "rigid": ("sigma_yaw", "sigma_x", "sigma_y"),
}


def cell_noise(scenario: str, length_scale: float, amplitude: float) -> dict[str, Any]:
    """The scenario's [noise] table with ℓ replaced and every standard deviation × amplitude."""
    noise = {
        k: dict(v) if isinstance(v, dict) else v for k, v in load_scenario(scenario).noise.items()
    }
    noise.setdefault("along_line", {})["length_scale"] = float(length_scale)
    for table, keys in SIGMAS.items():
        for key in keys:
            if key in noise.get(table, {}):
                noise[table][key] = float(noise[table][key]) * amplitude
    return noise


def paired(rows: list[dict[str, Any]], a: str, b: str, rng, half_width: float) -> dict[str, Any]:
    """Paired a − b per metric over the episodes where both ran: mean, 95 % CI, n, the n for
    a CI half-width of `half_width`."""
    by = {
        v: {r["episode"]: r for r in rows if r["variant"] == v and "failed" not in r}
        for v in (a, b)
    }
    eps = sorted(set(by[a]) & set(by[b]))
    out = {}
    for m in METRICS:
        d = np.array(
            [
                float(by[a][e][m]) - float(by[b][e][m])
                for e in eps
                if by[a][e].get(m) is not None and by[b][e].get(m) is not None
            ]
        )
        lo, hi = bootstrap_ci(d, rng)
        sd = float(d.std(ddof=1)) if len(d) > 1 else float("nan")
        # sd = 0 (every pair tied): the interval is already a point; n is what was run
        need = int(np.ceil((1.96 * sd / half_width) ** 2)) if np.isfinite(sd) else None
        need = len(d) if sd == 0.0 else need
        out[m] = {
            "mean": float(d.mean()) if len(d) else float("nan"),
            "ci95": [lo, hi],
            "n": len(d),
            "sd": sd,
            "n_for_half_width": need,
        }
    return out


def rates(rows: list[dict[str, Any]], variant: str, rng) -> dict[str, Any]:
    vals = [r for r in rows if r["variant"] == variant and "failed" not in r]
    out = {}
    for m in METRICS:
        x = np.array([float(r[m]) for r in vals if r.get(m) is not None])
        lo, hi = bootstrap_ci(x, rng)
        out[m] = {
            "mean": float(x.mean()) if len(x) else float("nan"),
            "ci95": [lo, hi],
            "n": len(x),
        }
    return out


def heatmap(cells: list[dict[str, Any]], path: Path) -> bool:
    """Δscore(lrpd − iid) per (ℓ, amplitude), one panel per scenario, n and the CI in each
    cell; False when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    scenarios = sorted({c["scenario"] for c in cells})
    fig, axes = plt.subplots(1, len(scenarios), figsize=(5 * len(scenarios), 3.6), squeeze=False)
    for ax, sc in zip(axes[0], scenarios):
        mine = [c for c in cells if c["scenario"] == sc]
        ells = sorted({c["length_scale"] for c in mine})
        amps = sorted({c["amplitude"] for c in mine})
        grid = np.full((len(amps), len(ells)), np.nan)
        for c in mine:
            d = c["paired"]["lrpd-iid"]["score"]
            i, j = amps.index(c["amplitude"]), ells.index(c["length_scale"])
            grid[i, j] = d["mean"]
            lo, hi = d["ci95"]
            label = f"{d['mean']:+.3f}\n[{lo:+.3f}, {hi:+.3f}]\nn={d['n']}"
            ax.text(j, i, label, ha="center", va="center", fontsize=7)
        lim = max(np.nanmax(np.abs(grid)), 1e-3)
        im = ax.imshow(grid, cmap="RdBu", vmin=-lim, vmax=lim, origin="lower", aspect="auto")
        ax.set_xticks(range(len(ells)), [f"{e:g}" for e in ells])
        ax.set_yticks(range(len(amps)), [f"×{a:g}" for a in amps])
        ax.set_xlabel("along-line length scale ℓ (m)")
        ax.set_ylabel("noise amplitude")
        ax.set_title(f"{sc}: Δscore LRPD − iid (paired, 95 % CI)")
        fig.colorbar(im, ax=ax)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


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
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cells = []
    for sc in args.scenarios.split(","):
        for ell in (float(x) for x in args.length_scales.split(",")):
            for amp in (float(x) for x in args.amplitudes.split(",")):
                cache = out / f"{sc}-l{ell:g}-a{amp:g}-n{args.episodes}.json"
                if cache.is_file():
                    cells.append(json.loads(cache.read_text()))
                    continue
                shared = {
                    "scenario": sc,
                    "noise": cell_noise(sc, ell, amp),
                    "episode_s": args.episode_s,
                    "forecaster": "constant_velocity",
                }
                spec = RolloutSpec(
                    variants=tuple((v, variant_config(src)) for v, src in VARIANTS.items()),
                    env_config=shared,
                    episodes=args.episodes,
                    seed=args.seed,
                )
                t0, c0 = time.perf_counter(), time.process_time()
                rows = run_rollouts(spec, workers=args.workers)
                rng = np.random.default_rng(args.seed)
                cell = {
                    "scenario": sc,
                    "length_scale": ell,
                    "amplitude": amp,
                    "episodes": args.episodes,
                    "failed": sorted({r["episode"] for r in rows if "failed" in r}),
                    "rates": {v: rates(rows, v, rng) for v in VARIANTS},
                    "paired": {
                        f"{a}-{b}": paired(rows, a, b, rng, args.half_width) for a, b in CONTRASTS
                    },
                    "wall_s": time.perf_counter() - t0,
                    "cpu_s_main_process": time.process_time() - c0,
                }
                cache.write_text(json.dumps(jsonable(cell), indent=2, sort_keys=True))
                cells.append(jsonable(cell))
                print(
                    json.dumps(
                        {k: cell[k] for k in ("scenario", "length_scale", "amplitude", "wall_s")}
                    ),
                    flush=True,
                )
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
