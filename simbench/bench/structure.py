"""Where does the *structure* of map uncertainty matter to driving? Oracle maps, paired.

In every cell of a grid over the along-line noise length scale ℓ and an amplitude factor a
(every noise standard deviation of the scenario — white, along-line, rigid — times a), the
env's map is the corruptor's observation, the same means in every variant, with

- ``lrpd``: its exact Σ_true as low rank plus diagonal (``observation-lrpd``),
- ``iid``:  diag(Σ_true) (``observation-iid``),
- ``none``: no uncertainty (``observation-det``) — the uncertainty-blind control: the planner
  reads the map's uncertainty only through the observation's covariance, so on these maps it
  is exactly an uncertainty-blind planner on the same means;

on the same episodes (road, traffic, noise and planner seeds, `simbench.env.rollouts.rollout`), with
constant-velocity forecasts (which ignore the map: the planner is the only reader of the
uncertainty) and the built-in planner. Per cell: each variant's collision / off-road rates and
score with 95 % intervals, and the paired differences lrpd − iid, iid − none and lrpd − none
with their intervals and the n at which the interval's half-width would reach
`GridSpec.half_width` (`simbench.metrics.intervals`: Wilson / Newcombe score intervals for the
rates, which hold at 0 events, the bootstrap for the score).

Used by the bench (stage ``eval/structure``, sized per preset) and by
``benchmarks/structure_grid.py`` (any size).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from simbench.config import check_range
from simbench.errors import ConfigError
from simbench.metrics.intervals import (
    is_rate,
    mean_interval,
    n_for_half_width,
    newcombe_paired_interval,
    paired_interval,
)

VARIANTS = {"lrpd": "observation-lrpd", "iid": "observation-iid", "none": "observation-det"}
CONTRASTS = (("lrpd", "iid"), ("iid", "none"), ("lrpd", "none"))
METRICS = ("collision", "offroad", "score")
# The noise standard deviations an amplitude factor scales, per [noise.<component>] table.
SIGMAS = {
    "white": ("sigma",),
    "along_line": ("sigma_normal0", "sigma_normal1", "sigma_tangent0", "sigma_tangent1"),
    "rigid": ("sigma_yaw", "sigma_x", "sigma_y"),
}


@dataclass(frozen=True)
class GridSpec:
    """The grid: built-in scenario names × length scales ℓ (m) × amplitude factors, with
    `episodes` paired episodes of `episode_s` seconds per cell, rollout root `seed`, the
    target half-width of a paired 95 % interval (the n each cell would need is reported),
    and the env's perception period `map_update_s` (0.5 s: the datasets' keyframes)."""

    scenarios: tuple[str, ...]
    length_scales: tuple[float, ...]
    amplitudes: tuple[float, ...]
    episodes: int
    episode_s: float
    seed: int = 0
    half_width: float = 0.03
    map_update_s: float = 0.5

    def __post_init__(self) -> None:
        for name in ("scenarios", "length_scales", "amplitudes"):
            if not getattr(self, name):
                raise ConfigError(f"structure grid: {name} is empty")
        for ell in self.length_scales:
            check_range("structure grid: length scale", ell, 0.0, 1e4)
        for amp in self.amplitudes:
            check_range("structure grid: amplitude", amp, 0.0, 100.0, lo_open=True)
        check_range("structure grid: episodes", self.episodes, 2, 10**6)
        check_range("structure grid: episode_s", self.episode_s, 1.0, 3600.0)
        check_range("structure grid: half_width", self.half_width, 0.0, 1.0, lo_open=True)
        check_range("structure grid: map_update_s", self.map_update_s, 0.1, 60.0)

    @property
    def cells(self) -> list[tuple[str, float, float]]:
        return [
            (sc, float(ell), float(amp))
            for sc in self.scenarios
            for ell in self.length_scales
            for amp in self.amplitudes
        ]


def cell_noise(scenario: str, length_scale: float, amplitude: float) -> dict[str, Any]:
    """The scenario's [noise] table with ℓ replaced and every standard deviation × amplitude."""
    from simbench.scenario import load_scenario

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
    """Paired a − b per metric over the episodes where both ran: mean, 95 % CI (Newcombe's
    paired score interval for rates, the bootstrap for scores), n, sd, the n for a CI
    half-width of `half_width` (`simbench.metrics.intervals.n_for_half_width`) and, for rates,
    the 2 × 2 table [both, only a, only b, neither] that `pooled` combines."""
    by = {
        v: {r["episode"]: r for r in rows if r["variant"] == v and "failed" not in r}
        for v in (a, b)
    }
    eps = sorted(set(by[a]) & set(by[b]))
    out = {}
    for m in METRICS:
        both = [e for e in eps if by[a][e].get(m) is not None and by[b][e].get(m) is not None]
        x = np.array([float(by[a][e][m]) for e in both])
        y = np.array([float(by[b][e][m]) for e in both])
        d = x - y
        lo, hi = paired_interval(x, y, rng)
        out[m] = {
            "mean": float(d.mean()) if len(d) else float("nan"),
            "ci95": [lo, hi],
            "n": len(d),
            "sd": float(d.std(ddof=1)) if len(d) > 1 else float("nan"),
            "n_for_half_width": n_for_half_width(x, y, half_width),
        }
        if is_rate(x) and is_rate(y):
            out[m]["table"] = [
                int(np.sum((x == 1) & (y == 1))),
                int(np.sum((x == 1) & (y == 0))),
                int(np.sum((x == 0) & (y == 1))),
                int(np.sum((x == 0) & (y == 0))),
            ]
    return out


def rates(rows: list[dict[str, Any]], variant: str, rng) -> dict[str, Any]:
    """Mean and 95 % interval (Wilson for rates, the bootstrap for scores) of each metric of
    `variant` over its episodes."""
    vals = [r for r in rows if r["variant"] == variant and "failed" not in r]
    out = {}
    for m in METRICS:
        x = np.array([float(r[m]) for r in vals if r.get(m) is not None])
        lo, hi = mean_interval(x, rng)
        mean = float(x.mean()) if len(x) else float("nan")
        out[m] = {"mean": mean, "ci95": [lo, hi], "n": len(x)}
    return out


def pooled(cells: list[dict[str, Any]]) -> dict[str, Any]:
    """Every contrast and metric pooled over `cells` as strata. Scores: the equal-weight mean
    of the cells' paired mean differences, with a normal 95 % interval from the within-cell
    spreads (SE = √Σ sdᵢ²/nᵢ / k). Rates: the cells' 2 × 2 tables summed and Newcombe's paired
    interval on all pairs (the same mean when every cell has the same n), which keeps its width
    where no pair disagreed. More power than any one cell; it answers "on average over this
    grid", not "in this cell"."""
    out: dict[str, Any] = {}
    for a, b in CONTRASTS:
        key = f"{a}-{b}"
        out[key] = {}
        for m in METRICS:
            stats = [c["paired"][key][m] for c in cells if c["paired"][key][m]["n"] > 1]
            if not stats:
                continue
            n = int(sum(d["n"] for d in stats))
            if all("table" in d for d in stats):
                both, only_a, only_b, neither = np.sum([d["table"] for d in stats], axis=0)
                x = np.r_[np.ones(both + only_a), np.zeros(only_b + neither)]
                y = np.r_[np.ones(both), np.zeros(only_a), np.ones(only_b), np.zeros(neither)]
                mean = float((only_a - only_b) / n)
                ci = list(newcombe_paired_interval(x, y))
            else:
                mean = float(np.mean([d["mean"] for d in stats]))
                se = float(np.sqrt(sum(d["sd"] ** 2 / d["n"] for d in stats))) / len(stats)
                ci = [mean - 1.96 * se, mean + 1.96 * se]
            out[key][m] = {"mean": mean, "ci95": ci, "cells": len(stats), "n": n}
    return out


def run_cell(
    grid: GridSpec,
    scenario: str,
    length_scale: float,
    amplitude: float,
    workers: int = 1,
    executor: str = "local",
    env: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """One cell: every variant on the same `grid.episodes` episodes (see the module doc);
    `env`: further env config every variant shares (e.g. road_params)."""
    from simbench.env.rollouts.rollout import RolloutSpec, jsonable, run_rollouts, variant_config

    shared = {
        "scenario": scenario,
        "noise": cell_noise(scenario, length_scale, amplitude),
        "episode_s": grid.episode_s,
        "forecaster": "constant_velocity",
        "map_update_s": grid.map_update_s,
        **(env or {}),
    }
    spec = RolloutSpec(
        variants=tuple((v, variant_config(src)) for v, src in VARIANTS.items()),
        env_config=shared,
        episodes=grid.episodes,
        seed=grid.seed,
    )
    tic = time.perf_counter()
    rows = run_rollouts(spec, workers=workers, executor=executor)
    rng = np.random.default_rng(grid.seed)
    cell = {
        "scenario": scenario,
        "length_scale": length_scale,
        "amplitude": amplitude,
        "episodes": grid.episodes,
        "failed": sorted({r["episode"] for r in rows if "failed" in r}),
        "rates": {v: rates(rows, v, rng) for v in VARIANTS},
        "paired": {f"{a}-{b}": paired(rows, a, b, rng, grid.half_width) for a, b in CONTRASTS},
    }
    return {**jsonable(cell), "wall_s": round(time.perf_counter() - tic, 1)}


def run_grid(
    grid: GridSpec,
    workers: int = 1,
    executor: str = "local",
    env=None,
    log=None,
) -> dict[str, Any]:
    """Every cell of `grid`: {"cells": [...], "half_width", "episode_s", "episodes", "seed"}
    (the pooled contrasts are derived from the cells, `pooled`);
    `env(scenario)`: the extra env config of a scenario's cells (None: none)."""
    cells = []
    for scenario, ell, amp in grid.cells:
        extra = env(scenario) if env is not None else None
        cells.append(run_cell(grid, scenario, ell, amp, workers, executor, extra))
        if log is not None:
            log(f"structure grid: {scenario} ℓ = {ell:g} m × {amp:g}: {cells[-1]['wall_s']} s")
    return {
        "cells": cells,
        "half_width": grid.half_width,
        "episode_s": grid.episode_s,
        "episodes": grid.episodes,
        "seed": grid.seed,
    }


def report_block(result: dict[str, Any], number) -> dict[str, Any]:
    """report.json's "structure": the cells' rates and paired contrasts, timing left out."""

    def stat(d: dict[str, Any]) -> dict[str, Any]:
        out = {"mean": number(d["mean"]), "ci95": [number(x) for x in d["ci95"]], "n": d["n"]}
        if "n_for_half_width" in d:
            out["n_for_half_width"] = d["n_for_half_width"]
        return out

    cells = [
        {
            "scenario": c["scenario"],
            "length_scale": number(c["length_scale"]),
            "amplitude": number(c["amplitude"]),
            "episodes": int(c["episodes"]),
            "rates": {v: {m: stat(c["rates"][v][m]) for m in METRICS} for v in VARIANTS},
            "paired": {k: {m: stat(d[m]) for m in METRICS} for k, d in c["paired"].items()},
        }
        for c in result["cells"]
    ]
    pool = {
        k: {m: {**stat(d), "cells": d["cells"]} for m, d in v.items()}
        for k, v in pooled(result["cells"]).items()
    }
    return {
        "cells": cells,
        "pooled": pool,
        "half_width": number(result["half_width"]),
        "episode_s": number(result["episode_s"]),
    }


def markdown(block: dict[str, Any], fmt, ci) -> list[str]:
    """Table IV of the bench report."""
    h = block["half_width"]
    lines = [
        "",
        "## Table IV — where does the structure of map uncertainty matter? (oracle maps)",
        "",
        "The env's map is the corruptor's observation with its exact Σ_true (`lrpd`), with "
        "diag Σ_true (`iid`) or without uncertainty (`none`: the uncertainty-blind control), "
        "same means and episodes (paired), constant-velocity forecasts, the built-in planner; "
        "the noise's ℓ and every standard deviation × a are set per cell. Rates and paired "
        "differences with 95 % bootstrap intervals; *need* is the n of paired episodes at "
        f"which a difference's interval would be ±{fmt(h, 2)} wide (n = ⌈(1.96·sd/h)²⌉).",
        "",
        "| scenario | ℓ (m) | a | n | off-road none / iid / lrpd | score none / iid / lrpd "
        "| Δ off-road lrpd − iid | Δ score lrpd − iid | Δ score iid − none "
        "| need (Δ off-road, Δ score lrpd − iid) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in block["cells"]:
        r, d = c["rates"], c["paired"]
        off = " / ".join(fmt(r[v]["offroad"]["mean"], 2) for v in ("none", "iid", "lrpd"))
        score = " / ".join(fmt(r[v]["score"]["mean"]) for v in ("none", "iid", "lrpd"))

        def delta(key: str, m: str, d=d) -> str:
            x = d[key][m]
            return "—" if x["mean"] is None else ci(x["mean"], x["ci95"], signed=True)

        need = d["lrpd-iid"]
        lines.append(
            f"| {c['scenario']} | {c['length_scale']:g} | ×{c['amplitude']:g} | {c['episodes']} "
            f"| {off} | {score} | {delta('lrpd-iid', 'offroad')} | {delta('lrpd-iid', 'score')} "
            f"| {delta('iid-none', 'score')} | {need['offroad']['n_for_half_width'] or '—'}, "
            f"{need['score']['n_for_half_width'] or '—'} |"
        )
    pool = block["pooled"]
    lines += [
        "",
        "Pooled over the cells as strata (equal-weight mean of the cells' paired differences, "
        'normal 95 % interval from the within-cell spreads; "on average over this grid"):',
        "",
        "| contrast | Δ collision | Δ off-road | Δ score | paired episodes |",
        "|---|---|---|---|---|",
    ]
    for key, row in pool.items():

        def cell(m: str, row=row) -> str:
            return ci(row[m]["mean"], row[m]["ci95"], signed=True) if m in row else "—"

        n = row["score"]["n"] if "score" in row else 0
        lines.append(f"| {key} | {cell('collision')} | {cell('offroad')} | {cell('score')} | {n} |")
    return lines


def heatmap(cells: list[dict[str, Any]], path: Path) -> bool:
    """Δscore(lrpd − iid) per (ℓ, amplitude), one panel per scenario, with the paired CI, n
    and the n a ±half-width interval needs in each cell; False when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    from simbench.io import atomic_write_bytes

    scenarios = sorted({c["scenario"] for c in cells})
    fig, axes = plt.subplots(1, len(scenarios), figsize=(5 * len(scenarios), 3.8), squeeze=False)
    for ax, sc in zip(axes[0], scenarios):
        mine = [c for c in cells if c["scenario"] == sc]
        ells = sorted({c["length_scale"] for c in mine})
        amps = sorted({c["amplitude"] for c in mine})
        grid = np.full((len(amps), len(ells)), np.nan)
        for c in mine:
            d = c["paired"]["lrpd-iid"]["score"]
            grid[amps.index(c["amplitude"]), ells.index(c["length_scale"])] = d["mean"]
        lim = max(float(np.nanmax(np.abs(grid))) if np.isfinite(grid).any() else 0.0, 1e-3)
        for c in mine:
            d = c["paired"]["lrpd-iid"]["score"]
            lo, hi = d["ci95"]
            label = (
                f"{d['mean']:+.3f}\n[{lo:+.3f}, {hi:+.3f}]\n"
                f"n={d['n']} (need {d['n_for_half_width'] or '—'})"
            )
            dark = abs(d["mean"]) > 0.6 * lim  # white text on the saturated cells
            i, j = amps.index(c["amplitude"]), ells.index(c["length_scale"])
            ax.text(j, i, label, ha="center", va="center", fontsize=6,
                    color="white" if dark else "black")  # fmt: skip
        im = ax.imshow(grid, cmap="RdBu", vmin=-lim, vmax=lim, origin="lower", aspect="auto")
        ax.set_xticks(range(len(ells)), [f"{e:g}" for e in ells])
        ax.set_yticks(range(len(amps)), [f"×{a:g}" for a in amps])
        ax.set_xlabel("along-line length scale ℓ (m)")
        ax.set_ylabel("noise amplitude")
        ax.set_title(f"{sc}: Δscore LRPD − iid (paired, 95 % CI)", fontsize=9)
        fig.colorbar(im, ax=ax)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return True


__all__ = [
    "CONTRASTS",
    "METRICS",
    "VARIANTS",
    "GridSpec",
    "cell_noise",
    "heatmap",
    "markdown",
    "paired",
    "pooled",
    "rates",
    "report_block",
    "run_cell",
    "run_grid",
]
