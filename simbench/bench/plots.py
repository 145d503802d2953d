"""The bench report's figures (PNG, matplotlib's Agg backend).

- ``samples.png``: the paper's Figure 2 in spirit — one validation frame, the iid-Laplace and
  the LRPD mapper side by side, mean polylines and polylines sampled from each head.
- ``sweep_nll.png``: the GT's NLL (left) and the covariance-only NLL at the observation
  (right) of the iid-Laplace and LRPD mappers against ℓ, the right one with N(obs, Σ_true)'s
  as a reference line.
- ``sweep_forecast.png``: minADE6 / minFDE6 (all agents) of every predictor against ℓ.
- ``sweep_safety.png``: closed-loop collision rate and composite score of iid and LRPD
  against ℓ, with 95 % intervals.

The sweep's ℓ values are placed evenly on the x axis (ℓ = 0 has no place on a log axis).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from simbench.bench.closed_loop import SWEEP_VARIANTS
from simbench.bench.presets import PREDICTION_VARIANTS

COLORS = {
    "gt": "black",
    "det": "tab:gray",
    "iid-laplace": "tab:blue",
    "lrpd": "tab:red",
    "constant_velocity": "tab:green",
}
# Frames scanned for the busiest one shown in samples.png.
_SCAN_FRAMES = 200


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def busiest_frame(dataset) -> int:
    """Index of the keyframe with the most GT elements among the first frames (first on ties)."""
    counts = [len(dataset[i].gt_classes) for i in range(min(len(dataset), _SCAN_FRAMES))]
    return int(np.argmax(counts))


def _axis(ax, ells: list[float], ylabel: str) -> np.ndarray:
    x = np.arange(len(ells))
    ax.set_xticks(x, [f"{e:g}" for e in ells])
    ax.set_xlabel("along-line correlation length ℓ (m)")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    return x


def plot_sweep_nll(report: dict[str, Any], out: Path) -> None:
    plt = _pyplot()
    rows = report["sweep"]
    ells = [r["length_scale"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key, label in (
        (axes[0], "nll", "GT's NLL (nats / element)"),
        (axes[1], "cov_only_nll", "covariance-only NLL at the observation (nats)"),
    ):
        x = _axis(ax, ells, label)
        for head in ("iid-laplace", "lrpd"):
            y = [
                np.nan if r["mapping"][head][key] is None else r["mapping"][head][key] for r in rows
            ]
            ax.plot(x, y, "o-", color=COLORS[head], label=head)
        if key == "cov_only_nll":
            y = [np.nan if r["observation_nll"] is None else r["observation_nll"] for r in rows]
            ax.plot(x, y, "k--", label="N(obs, Σ_true)")
        ax.legend(fontsize=8)
    fig.suptitle("Map likelihood against the noise correlation length", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def plot_sweep_forecast(report: dict[str, Any], out: Path) -> None:
    plt = _pyplot()
    rows = report["sweep"]
    ells = [r["length_scale"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key in ((axes[0], "minADE6"), (axes[1], "minFDE6")):
        x = _axis(ax, ells, f"{key}, all agents (m)")
        for v in (*PREDICTION_VARIANTS, "constant_velocity"):
            y = [r["prediction"][v][key]["all"] for r in rows]
            style = "s--" if v == "constant_velocity" else "o-"
            ax.plot(x, y, style, color=COLORS[v], label=v)
        ax.legend(fontsize=8)
    fig.suptitle("Forecast error against the noise correlation length", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def plot_sweep_safety(loop: dict[str, Any], out: Path) -> None:
    plt = _pyplot()
    rows = loop["sweep"]
    ells = [r["length_scale"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key, label in (
        (axes[0], "collision_rate", "collision rate"),
        (axes[1], "score", "composite score"),
    ):
        x = _axis(ax, ells, label)
        for j, v in enumerate(SWEEP_VARIANTS):
            y = np.array([r["variants"][v][key] for r in rows])
            ci = np.array([r["variants"][v][f"{key}_ci95"] for r in rows])
            shift = (j - 0.5) * 0.08  # keep the two error bars apart
            ax.errorbar(
                x + shift,
                y,
                yerr=[y - ci[:, 0], ci[:, 1] - y],
                fmt="o-",
                color=COLORS[v],
                capsize=3,
                label=v,
            )
        if key == "collision_rate":
            ax.set_ylim(-0.02, 1.02)  # a rate: keep the whole [0, 1] in view
        ax.legend(fontsize=8)
    n = rows[0]["variants"][SWEEP_VARIANTS[0]]["episodes"]
    title = f"Closed-loop safety against ℓ (n = {n} paired episode(s) per point, 95 % CI)"
    if n < 5:  # say so on the figure: a point of one episode is an outcome, not a rate
        title += f"\nn = {n}: single outcomes, not rates; no difference here is significant"
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def write_plots(
    work: Path,
    report: dict[str, Any],
    evals: dict[str, Any],
    mappers: dict[str, Path],
    val,
    seed: int,
) -> dict[str, str]:
    """Write every figure into `work`; returns {title: file name} in report order."""
    from simbench.bench.structure import heatmap
    from simbench.models.mapper.plot import plot_predictions
    from simbench.models.mapper.run import load_mapper_run

    frame = busiest_frame(val)
    runs = [(h, load_mapper_run(mappers[h])[0]) for h in ("iid-laplace", "lrpd")]
    plot_predictions(runs, val[frame], work / "samples.png", samples=20, seed=seed)
    plot_sweep_nll(report, work / "sweep_nll.png")
    plot_sweep_forecast(report, work / "sweep_forecast.png")
    plot_sweep_safety(evals["closed_loop"], work / "sweep_safety.png")
    files = {
        f"Samples, iid-Laplace vs LRPD (validation frame {val[frame].frame_id})": "samples.png",
        "GT's NLL and covariance-only NLL against ℓ": "sweep_nll.png",
        "Forecast error against ℓ": "sweep_forecast.png",
        "Closed-loop safety against ℓ": "sweep_safety.png",
    }
    if heatmap(evals["structure"]["cells"], work / "structure_grid.png"):
        files["Where structure matters: Δscore LRPD − iid per cell (Table IV)"] = (
            "structure_grid.png"
        )
    return files


__all__ = [
    "busiest_frame",
    "plot_sweep_forecast",
    "plot_sweep_nll",
    "plot_sweep_safety",
    "write_plots",
]
