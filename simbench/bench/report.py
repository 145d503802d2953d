"""The bench report: ``report.json`` (a fixed schema), ``report.md`` (tables) and PNG plots.

``report.json`` has exactly the keys::

    {"mapping":     {head: {"mAP", "nll", "cov_only_nll", "coverage90", "ks",
                            "energy_score", "mean_error_to_noise"}},
     "mapping_reference": {"observation": {"mAP", "nll_true", "nll_diagonal", "nll_lrpd",
                            "ks_true", "ks_diagonal", "coverage90_true", "coverage90_diagonal"}},
     "prediction":  {variant: {"minADE6", "minFDE6", "MR"}}, each {"ego": x, "all": y},
                   (the sweep's rows have no "none": it evaluates map-based predictors)
     "map_matters": {"rows": {row: {metric: {"ego", "all", "turning"}}},
                     "gt_gain_percent": {"minADE6", "minFDE6"}: {set: %},
                     "count": {set: agents}}   (Table II(a), `simbench.bench.map_matters`)
     "closed_loop": {variant: {"collision_rate", "offroad_rate", "score", "episodes"}},
     "sweep":       [{"length_scale", "observation_nll", "mapping", "prediction",
                      "closed_loop"}],
     "structure":   {"cells": [{"scenario", "length_scale", "amplitude", "episodes",
                                "rates": {variant: {metric: {"mean", "ci95", "n"}}},
                                "paired": {"lrpd-iid" | "iid-none" | "lrpd-none":
                                           {metric: {"mean", "ci95", "n", "n_for_half_width"}}}}],
                     "pooled": {contrast: {metric: {"mean", "ci95", "n", "cells"}}},
                     "half_width", "episode_s"}   (Table IV, `simbench.bench.structure`)
     "preset": str, "seed": int}

heads det, iid-laplace, lrpd; prediction variants none (no map), gt, det, iid-laplace, lrpd,
constant_velocity; closed-loop variants gt, det, iid-laplace, lrpd. Numbers are rounded to
6 significant digits; null only where a metric is undefined (the det head has no density, so
its NLL, covariance-only NLL, coverage and KS are null). ``mapping_reference.observation`` is
the sensor itself as a mapper (`simbench.models.mapper.observation_reference`): its mAP with
score 1, and the GT's NLL under N(obs, Σ_true), N(obs, diag Σ_true) and N(obs, rank-R fit) —
what a head of each family reaches with the observation's mean. ``observation_nll`` of a sweep
row is the GT's NLL under N(obs, Σ_true) at that ℓ. Nothing in it depends on timing or on the
machine.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from simbench.bench import map_matters as mm
from simbench.bench import structure
from simbench.bench.closed_loop import BASELINE, SWEEP_VARIANTS
from simbench.bench.presets import (
    HEADS,
    MAP_MATTERS_VARIANTS,
    PREDICTION_VARIANTS,
    TABLE2_VARIANTS,
    Preset,
)
from simbench.errors import DataError
from simbench.io import atomic_write_bytes, atomic_write_json

# 2: Table II has the no-map row; 3: proper scores and the observation rows; 4: Table II(a)
# and Table IV; 5: Table IV pooled over its cells
REPORT_VERSION = 5
EVALS = ("mapping", "prediction", "map_matters", "closed_loop", "sweep", "structure")
MAPPING_KEYS = (
    "mAP",
    "nll",
    "cov_only_nll",
    "coverage90",
    "ks",
    "energy_score",
    "mean_error_to_noise",
)
DENSITY_KEYS = ("nll", "cov_only_nll", "coverage90", "ks")  # null for det
REFERENCE_KEYS = (
    "mAP",
    "nll_true",
    "nll_diagonal",
    "nll_lrpd",
    "ks_true",
    "ks_diagonal",
    "coverage90_true",
    "coverage90_diagonal",
)
PREDICTION_KEYS = ("minADE6", "minFDE6", "MR")
CLOSED_LOOP_KEYS = ("collision_rate", "offroad_rate", "score", "episodes")
REPORT_KEYS = (
    "mapping",
    "mapping_reference",
    "prediction",
    "map_matters",
    "closed_loop",
    "sweep",
    "structure",
    "preset",
    "seed",
)
PREDICTION_ROWS = (*TABLE2_VARIANTS, "constant_velocity")
# Fewer paired episodes than this per cell and closed-loop numbers are outcomes, not rates.
MIN_RATE_EPISODES = 5


def number(x: Any) -> float | int | None:
    """`x` rounded to 6 significant digits; None for missing or non-finite values."""
    if x is None:
        return None
    if isinstance(x, bool):
        return int(x)
    if isinstance(x, int):
        return x
    x = float(x)
    if not math.isfinite(x):
        return None
    return float(f"{x:.6g}")


def _mapping_row(r: dict[str, Any]) -> dict[str, Any]:
    coverage = r.get("coverage") or {}
    return {
        **{k: number(r.get(k)) for k in MAPPING_KEYS if k != "coverage90"},
        "coverage90": number(coverage.get("90")),
    }


def _reference_row(obs: dict[str, Any]) -> dict[str, Any]:
    """The observation's reference row from `evaluate_observation`'s output."""
    dens = obs.get("densities") or {}
    lrpd = next((v for k, v in dens.items() if k.startswith("lrpd")), {})

    def get(family: dict[str, Any], key: str) -> float | None:
        if key == "coverage90":
            return number((family.get("coverage") or {}).get("90"))
        return number(family.get(key))

    return {
        "mAP": number(obs["mAP"]),
        "nll_true": get(dens.get("true", {}), "nll"),
        "nll_diagonal": get(dens.get("diagonal", {}), "nll"),
        "nll_lrpd": get(lrpd, "nll"),
        "ks_true": get(dens.get("true", {}), "ks"),
        "ks_diagonal": get(dens.get("diagonal", {}), "ks"),
        "coverage90_true": get(dens.get("true", {}), "coverage90"),
        "coverage90_diagonal": get(dens.get("diagonal", {}), "coverage90"),
    }


def _best_of_k_key(r: dict[str, Any], stem: str) -> str:
    """The best-of-K key (e.g. minADE6) of a prediction result: the largest K present, so
    that the most-probable-mode metric (minADE1) is never reported as minADE6."""
    ks = [int(k[len(stem) :]) for k in r if k.startswith(stem) and k[len(stem) :].isdigit()]
    return f"{stem}{max(ks)}"


def _prediction_row(r: dict[str, Any]) -> dict[str, Any]:
    # K is in the key (minADE6); constant velocity has one mode, so its min over K modes is
    # its single-mode error, whatever K its table is keyed with.
    ade, fde = _best_of_k_key(r, "minADE"), _best_of_k_key(r, "minFDE")
    return {
        "minADE6": {w: number(r[ade][w]) for w in ("ego", "all")},
        "minFDE6": {w: number(r[fde][w]) for w in ("ego", "all")},
        "MR": {w: number(r["MR"][w]) for w in ("ego", "all")},
    }


def _prediction_table(result: dict[str, Any]) -> dict[str, Any]:
    # the sweep evaluates the map-based predictors only; Table II also has no map
    table = {v: _prediction_row(result[v]) for v in TABLE2_VARIANTS if v in result}
    table["constant_velocity"] = _prediction_row(result["gt"]["constant_velocity"])
    return table


def _closed_loop_row(r: dict[str, Any]) -> dict[str, Any]:
    return {k: number(r[k]) for k in CLOSED_LOOP_KEYS}


def build_report(evals: dict[str, Any], preset: str, seed: int) -> dict[str, Any]:
    """The report.json object from the eval stages' outputs (see the module docstring)."""
    mapping, loop = evals["mapping"], evals["closed_loop"]
    sweep_loop = {row["length_scale"]: row["variants"] for row in loop["sweep"]}
    sweep = []
    for row in evals["sweep"]:
        ell = row["length_scale"]
        floors = next(
            (row["mapping"][h]["floors"] for h in HEADS if row["mapping"][h].get("floors")), None
        )
        sweep.append(
            {
                "length_scale": number(ell),
                "observation_nll": number((floors or {}).get("full")),
                "mapping": {h: _mapping_row(row["mapping"][h]) for h in HEADS},
                "prediction": _prediction_table(row["prediction"]),
                "closed_loop": {v: _closed_loop_row(r) for v, r in sweep_loop[ell].items()},
            }
        )
    return {
        "mapping": {h: _mapping_row(mapping[h]) for h in HEADS},
        "mapping_reference": {"observation": _reference_row(mapping["observation"])},
        "prediction": _prediction_table(evals["prediction"]),
        "map_matters": mm.report_block(evals["map_matters"], number),
        "closed_loop": {v: _closed_loop_row(loop["variants"][v]) for v in PREDICTION_VARIANTS},
        "sweep": sweep,
        "structure": structure.report_block(evals["structure"], number),
        "preset": preset,
        "seed": int(seed),
    }


def validate_report(report: dict[str, Any]) -> None:
    """Raise `DataError` unless `report` has exactly the documented schema."""

    def need(cond: bool, what: str) -> None:
        if not cond:
            raise DataError(f"report.json schema: {what}")

    def is_num(x: Any, nullable: bool = False) -> bool:
        return (x is None and nullable) or (
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
        )

    need(tuple(sorted(report)) == tuple(sorted(REPORT_KEYS)), f"top-level keys {sorted(report)}")
    need(isinstance(report["preset"], str), "preset must be a string")
    need(isinstance(report["seed"], int), "seed must be an integer")
    need(sorted(report["mapping"]) == sorted(HEADS), "mapping heads")
    for h, row in report["mapping"].items():
        need(sorted(row) == sorted(MAPPING_KEYS), f"mapping.{h} keys")
        need(is_num(row["mAP"]), f"mapping.{h}.mAP")
        for k in MAPPING_KEYS[1:]:
            nullable = (h == "det" and k in DENSITY_KEYS) or k == "mean_error_to_noise"
            need(is_num(row[k], nullable=nullable), f"mapping.{h}.{k}")
    ref = report["mapping_reference"]
    need(sorted(ref) == ["observation"], "mapping_reference keys")
    need(sorted(ref["observation"]) == sorted(REFERENCE_KEYS), "mapping_reference.observation")
    need(is_num(ref["observation"]["mAP"]), "mapping_reference.observation.mAP")
    need(sorted(report["prediction"]) == sorted(PREDICTION_ROWS), "prediction variants")
    for v, row in report["prediction"].items():
        need(sorted(row) == sorted(PREDICTION_KEYS), f"prediction.{v} keys")
        for k, cell in row.items():
            need(sorted(cell) == ["all", "ego"], f"prediction.{v}.{k} keys")
            need(all(is_num(x) for x in cell.values()), f"prediction.{v}.{k} values")
    block = report["map_matters"]
    need(sorted(block) == ["count", "gt_gain_percent", "rows"], "map_matters keys")
    need(sorted(block["rows"]) == sorted(mm.ROWS), "map_matters rows")
    for v, row in block["rows"].items():
        for k, cell in row.items():
            need(sorted(cell) == sorted(mm.SETS), f"map_matters.rows.{v}.{k} keys")
            # null only for an agent set with no agent in it (no turning agent, say)
            need(
                all(is_num(x, nullable=block["count"][w] == 0) for w, x in cell.items()),
                f"map_matters.rows.{v}.{k} values",
            )
    need(sorted(report["closed_loop"]) == sorted(PREDICTION_VARIANTS), "closed_loop variants")
    for v, row in report["closed_loop"].items():
        need(sorted(row) == sorted(CLOSED_LOOP_KEYS), f"closed_loop.{v} keys")
        need(all(is_num(x) for x in row.values()), f"closed_loop.{v} values")
        need(isinstance(row["episodes"], int) and row["episodes"] > 0, f"closed_loop.{v}.episodes")
    need(isinstance(report["sweep"], list) and report["sweep"], "sweep must be a non-empty list")
    grid = report["structure"]
    need(sorted(grid) == ["cells", "episode_s", "half_width", "pooled"], "structure keys")
    need(isinstance(grid["cells"], list) and grid["cells"], "structure.cells must be non-empty")
    for c in grid["cells"]:
        need(sorted(c["rates"]) == sorted(structure.VARIANTS), "structure cell variants")
        need(isinstance(c["episodes"], int) and c["episodes"] > 0, "structure cell episodes")
    for row in report["sweep"]:
        need(is_num(row["length_scale"]), "sweep length_scale")


def model_metrics(eval_dir: Path) -> dict[str, dict[str, Any]]:
    """Validation metrics per reference model name, for the model cards (and "frames")."""
    mapping = json.loads((eval_dir / "mapping.json").read_text())
    prediction = _prediction_table(json.loads((eval_dir / "prediction.json").read_text()))
    out: dict[str, Any] = {"frames": mapping[HEADS[0]]["num_frames"]}
    for h in HEADS:
        out[f"mapper-{h}"] = _mapping_row(mapping[h])
    for v in TABLE2_VARIANTS:
        out[f"predictor-{v}"] = prediction[v]
    matters = mm.report_block(json.loads((eval_dir / "map_matters.json").read_text()), number)
    for v in MAP_MATTERS_VARIANTS:
        out[f"predictor-map-{v}"] = matters["rows"][v]
    return out


def load_report(root: Path) -> dict[str, Any]:
    path = root / "report.json"
    if not path.is_file():
        raise DataError(f"no report at {path}")
    return json.loads(path.read_text())


# --- report.md ------------------------------------------------------------------------------
def _f(x: Any, digits: int = 3) -> str:
    if x is None:
        return "—"
    if isinstance(x, int):
        return str(x)
    return f"{x:.{digits}f}"


def _ci(value: float, ci: list[float], digits: int = 3, signed: bool = False) -> str:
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
        f"| observation, N(obs, Σ_true) | {_f(ref['mAP'], 4)} | — | {_f(ref['nll_true'], 2)} "
        f"| {_f(ref['coverage90_true'])} | {_f(ref['ks_true'])} | — | 1 |",
        f"| observation, N(obs, diag Σ_true) | {_f(ref['mAP'], 4)} | — "
        f"| {_f(ref['nll_diagonal'], 2)} | {_f(ref['coverage90_diagonal'])} "
        f"| {_f(ref['ks_diagonal'])} | — | 1 |",
        f"| observation, N(obs, rank-R fit) | {_f(ref['mAP'], 4)} | — "
        f"| {_f(ref['nll_lrpd'], 2)} | — | — | — | 1 |",
    ]
    for h in HEADS:
        r = report["mapping"][h]
        lines.append(
            f"| {h} | {_f(r['mAP'], 4)} | {_f(r['nll'], 2)} | {_f(r['cov_only_nll'], 2)} "
            f"| {_f(r['coverage90'])} | {_f(r['ks'])} | {_f(r['energy_score'])} "
            f"| {_f(r['mean_error_to_noise'], 2)} |"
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
        cells = [_f(r[k][w], 4) for w in ("ego", "all") for k in PREDICTION_KEYS]
        lines.append(f"| {v} | " + " | ".join(cells) + " |")
    lines += mm.markdown(report["map_matters"], preset, _f)
    sources = loop["map_sources"]
    observation = any(s.startswith("observation") for s in sources.values())
    lines += [
        "",
        "## Table III — closed-loop safety",
        "",
        f"{report['closed_loop']['gt']['episodes']} episode(s) of {preset.episode_s:g} s per "
        "variant: SUMO traffic, the built-in planner, every variant on the same episodes "
        f"(paired; rollout seed {loop['seed']}). Means with 95 % percentile-bootstrap "
        "intervals over episodes; the composite score is nuPlan-like, in [0, 1]. The last "
        "columns are the paired differences against iid-laplace.",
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
            f"| {v} | {sources[v]} | {_ci(r['collision_rate'], r['collision_rate_ci95'])} | "
            f"{_ci(r['offroad_rate'], r['offroad_rate_ci95'])} | "
            f"{_ci(r['score'], r['score_ci95'])} | {r['episodes']} | "
            + " | ".join(
                _ci(d[k]["mean"], d[k]["ci95"], signed=True) if k in d else "—"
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
        "95 % bootstrap intervals and the paired Δscore LRPD − iid. ℓ = 0 m is iid noise.",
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
            _f(row["observation_nll"], 2),
            _f(m["iid-laplace"]["nll"], 2),
            _f(m["lrpd"]["nll"], 2),
            _f(m["iid-laplace"]["cov_only_nll"], 2),
            _f(m["lrpd"]["cov_only_nll"], 2),
            _f(pr["iid-laplace"]["minFDE6"]["all"]),
            _f(pr["lrpd"]["minFDE6"]["all"]),
            *(
                _ci(cl[v]["collision_rate"], cl[v]["collision_rate_ci95"], 2)
                for v in SWEEP_VARIANTS
            ),
            *(_ci(cl[v]["score"], cl[v]["score_ci95"]) for v in SWEEP_VARIANTS),
            _ci(delta["mean"], delta["ci95"], signed=True) if delta else "—",
            str(cl[SWEEP_VARIANTS[0]]["episodes"]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += structure.markdown(report["structure"], _f, _ci)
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


def write_report(
    work: Path,
    *,
    preset: Preset,
    seed: int,
    model_seed: int,
    evals: dict[str, Path],
    mappers: dict[str, Path],
    val: Path,
    references: list[str],
) -> dict[str, Any]:
    """Write report.json, report.md and the plots into the new directory `work`."""
    from simbench.bench import plots
    from simbench.data.reader import open_dataset

    work.mkdir(parents=True)
    loaded = {k: json.loads(p.read_text()) for k, p in evals.items()}
    report = build_report(loaded, preset.name, seed)
    validate_report(report)
    atomic_write_json(work / "report.json", report)
    files = plots.write_plots(work, report, loaded, mappers, open_dataset(val), seed)
    data = {m.parent.name: n for m, n in _keyframes(val.parent).items()}
    text = markdown(report, loaded, preset, model_seed, references, data, files)
    atomic_write_bytes(work / "report.md", text.encode())
    return report


def _keyframes(data_root: Path) -> dict[Path, int]:
    out = {}
    for manifest in sorted(data_root.glob("*/manifest.json")):
        out[manifest] = int(json.loads(manifest.read_text())["totals"]["keyframes"])
    return out


__all__ = [
    "EVALS",
    "REPORT_KEYS",
    "build_report",
    "load_report",
    "markdown",
    "model_metrics",
    "number",
    "validate_report",
    "write_report",
]
