"""``report.md``: the bench report's tables in words and numbers, from ``report.json`` and the
eval stages' outputs (`simbench.bench.report` builds, validates and writes both)."""

from __future__ import annotations

from typing import Any

from simbench.bench import map_matters as mm
from simbench.bench import structure
from simbench.bench.closed_loop import BASELINE, SWEEP_VARIANTS
from simbench.bench.presets import HEADS, PREDICTION_VARIANTS, Preset
from simbench.bench.report import MIN_RATE_EPISODES, PREDICTION_KEYS, PREDICTION_ROWS


def fmt(x: Any, digits: int = 3) -> str:
    """A table cell: "—" for a missing value, an int as it is, a float to `digits` places."""
    if x is None:
        return "—"
    if isinstance(x, int):
        return str(x)
    return f"{x:.{digits}f}"


def fmt_ci(value: float, ci: list[float], digits: int = 3, signed: bool = False) -> str:
    """The value and its interval, `value [lo, hi]`, to `digits` places (signed: with "+")."""
    f = f"+.{digits}f" if signed else f".{digits}f"
    return f"{value:{f}} [{ci[0]:{f}}, {ci[1]:{f}}]"


def markdown(
    report: dict[str, Any],
    evals: dict[str, Any],
    preset: Preset,
    model_seed: int,
    references: list[str],
    data: dict[str, int],
    plots: dict[str, str],
) -> str:
    """The human report: Tables I and II in the paper's manner, closed-loop safety, sweep."""
    loop = evals["closed_loop"]
    lines = [
        f"# simbench bench — preset `{report['preset']}`, seed {report['seed']}",
        "",
        f"Budget: {preset.budget}. Models: "
        + (
            f"reference checkpoints `models/reference/{preset.name}/` ({', '.join(references)})"
            if references
            else "trained in this run"
        )
        + f", model seed {model_seed}, torch threads {preset.threads}.",
        f"Data (scenario `{preset.scenario}`, keyframes): "
        + ", ".join(f"{k} {v}" for k, v in data.items())
        + ".",
    ]
    if preset.note:
        lines += ["", preset.note]
    lines += [
        "",
        "## Table I — online mapping (validation)",
        "",
        "mAP over Chamfer thresholds {0.5, 1.0, 1.5} m (MapTR protocol). On Hungarian-matched "
        "predictions: the GT's NLL (a proper score; nats per element, 2N coordinates), 90 % "
        "coverage of the Mahalanobis region, KS of the GT's Mahalanobis² against χ²(2N) "
        "(0 = calibrated) and the energy score (m). *cov-only NLL*: each head's covariance "
        "at the observation's mean, shared by every head, on the elements the sensor saw "
        "whole — a covariance that absorbs its own mean's errors cannot win it. err/noise: "
        "RMS error of the mean over the RMS sensor noise on those elements. The first rows "
        "are the sensor itself: its observed elements with score 1 (mAP), and the GT under "
        "N(obs, Σ_true), N(obs, diag Σ_true) and N(obs, rank-R fit of Σ_true) — the "
        "covariance-only floor of each family. The det head has no density (—).",
        "",
        "| head | mAP | NLL | cov-only NLL | coverage 90 % | KS | energy | err/noise |",
        "|---|---|---|---|---|---|---|---|",
    ]
    ref = report["mapping_reference"]["observation"]
    lines += [
        f"| observation, N(obs, Σ_true) | {fmt(ref['mAP'], 4)} | — | {fmt(ref['nll_true'], 2)} "
        f"| {fmt(ref['coverage90_true'])} | {fmt(ref['ks_true'])} | — | 1 |",
        f"| observation, N(obs, diag Σ_true) | {fmt(ref['mAP'], 4)} | — "
        f"| {fmt(ref['nll_diagonal'], 2)} | {fmt(ref['coverage90_diagonal'])} "
        f"| {fmt(ref['ks_diagonal'])} | — | 1 |",
        f"| observation, N(obs, rank-R fit) | {fmt(ref['mAP'], 4)} | — "
        f"| {fmt(ref['nll_lrpd'], 2)} | — | — | — | 1 |",
    ]
    for h in HEADS:
        r = report["mapping"][h]
        lines.append(
            f"| {h} | {fmt(r['mAP'], 4)} | {fmt(r['nll'], 2)} | {fmt(r['cov_only_nll'], 2)} "
            f"| {fmt(r['coverage90'])} | {fmt(r['ks'])} | {fmt(r['energy_score'])} "
            f"| {fmt(r['mean_error_to_noise'], 2)} |"
        )
    lines += [
        "",
        "## Table II — motion prediction (validation)",
        "",
        "minADE6 / minFDE6 in metres (best of K = 6 modes by FDE), MR = fraction with "
        "minFDE > 2 m; ego = the ego vehicle, all = every agent. `none` is the predictor "
        "trained and evaluated without any map (what history alone predicts), the floor the "
        "map rows must beat. Constant velocity has one mode, so its min over modes is its "
        "single-mode error.",
        "",
        "| variant | minADE6 ego | minFDE6 ego | MR ego | minADE6 all | minFDE6 all | MR all |",
        "|---|---|---|---|---|---|---|",
    ]
    for v in PREDICTION_ROWS:
        r = report["prediction"][v]
        cells = [fmt(r[k][w], 4) for w in ("ego", "all") for k in PREDICTION_KEYS]
        lines.append(f"| {v} | " + " | ".join(cells) + " |")
    lines += mm.markdown(report["map_matters"], preset, fmt)
    sources = loop["map_sources"]
    observation = any(s.startswith("observation") for s in sources.values())
    lines += [
        "",
        "## Table III — closed-loop safety",
        "",
        f"{report['closed_loop']['gt']['episodes']} episode(s) of {preset.episode_s:g} s per "
        "variant: SUMO traffic, the built-in planner, every variant on the same episodes "
        f"(paired; rollout seed {loop['seed']}). Means with 95 % intervals over episodes "
        "(Wilson for rates, Newcombe's paired score interval for their differences, the "
        "percentile bootstrap for the score); the composite score is nuPlan-like, in [0, 1]. "
        "The last columns are the paired differences against iid-laplace.",
    ]
    if observation:
        lines += [
            "",
            "**Map source**: this preset keeps the mapper out of the loop: "
            "the variants drive on the corruptor's observation reduced to what each head can "
            "express (`observation-det`: means only, `observation-iid`: per-coordinate "
            "variances, `observation-lrpd`: the exact low-rank + diagonal covariance), each "
            "with its own trained predictor.",
        ]
    lines += [
        "",
        "| variant | map source | collision rate | off-road rate | score | episodes "
        "| Δ collision vs iid | Δ score vs iid |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for v in PREDICTION_VARIANTS:
        r = loop["variants"][v]
        d = r[f"minus_{BASELINE}"]
        lines.append(
            f"| {v} | {sources[v]} | {fmt_ci(r['collision_rate'], r['collision_rate_ci95'])} | "
            f"{fmt_ci(r['offroad_rate'], r['offroad_rate_ci95'])} | "
            f"{fmt_ci(r['score'], r['score_ci95'])} | {r['episodes']} | "
            + " | ".join(
                fmt_ci(d[k]["mean"], d[k]["ci95"], signed=True) if k in d else "—"
                for k in ("collision_rate", "score")
            )
            + " |"
        )
    lines += [
        "",
        "## Sweep over the along-line correlation length ℓ",
        "",
        f"Mappers and predictors as above (trained at the scenario's ℓ), evaluated on "
        f"{preset.sweep_scenes} scene(s) per ℓ with the same roads and traffic; closed loop "
        f"{preset.sweep_episodes} episode(s) per ℓ and variant (n below), rates with their "
        "95 % intervals (Wilson) and the paired Δscore LRPD − iid. ℓ = 0 m is iid noise.",
    ]
    if preset.sweep_episodes < MIN_RATE_EPISODES:
        lines += [
            "",
            f"**n = {preset.sweep_episodes} per ℓ**: these closed-loop cells are single "
            "outcomes, not rates, and no difference between them is significant; "
            "`benchmarks/structure_grid.py` runs the paired grid with the n it needs.",
        ]
    lines += [
        "",
        "| ℓ (m) | NLL N(obs, Σ_true) | NLL iid | NLL lrpd | cov-only iid | cov-only lrpd "
        "| minFDE6 iid | "
        "minFDE6 lrpd | collision iid | collision lrpd | score iid | score lrpd "
        "| Δscore lrpd − iid | n |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row, loop_row in zip(report["sweep"], loop["sweep"]):
        m, pr = row["mapping"], row["prediction"]
        cl = loop_row["variants"]
        delta = cl["lrpd"][f"minus_{BASELINE}"].get("score")
        cells = [
            f"{row['length_scale']:g}",
            fmt(row["observation_nll"], 2),
            fmt(m["iid-laplace"]["nll"], 2),
            fmt(m["lrpd"]["nll"], 2),
            fmt(m["iid-laplace"]["cov_only_nll"], 2),
            fmt(m["lrpd"]["cov_only_nll"], 2),
            fmt(pr["iid-laplace"]["minFDE6"]["all"]),
            fmt(pr["lrpd"]["minFDE6"]["all"]),
            *(
                fmt_ci(cl[v]["collision_rate"], cl[v]["collision_rate_ci95"], 2)
                for v in SWEEP_VARIANTS
            ),
            *(fmt_ci(cl[v]["score"], cl[v]["score_ci95"]) for v in SWEEP_VARIANTS),
            fmt_ci(delta["mean"], delta["ci95"], signed=True) if delta else "—",
            str(cl[SWEEP_VARIANTS[0]]["episodes"]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += structure.markdown(report["structure"], fmt, fmt_ci)
    lines += ["", "## Figures", ""]
    for title, file in plots.items():
        lines += [f"**{title}**", "", f"![{title}]({file})", ""]
    lines += [
        "## Files",
        "",
        "`report.json` holds the numbers above (schema in docs/bench.md); the eval stages' "
        "full outputs (per-class AP, family floors, KL to the observation's law, per-variant "
        "reasons of episode "
        "ends, …) are in `../eval/`.",
        "",
    ]
    return "\n".join(lines)


__all__ = ["fmt", "fmt_ci", "markdown"]
