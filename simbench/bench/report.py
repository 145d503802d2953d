"""The bench report: ``report.json`` (a fixed schema), ``report.md`` (tables, rendered by
`simbench.bench.report_markdown`) and PNG plots (`simbench.bench.plots`), written by
`simbench.bench.report_files.write_report`.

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
from simbench.bench.presets import (
    HEADS,
    MAP_MATTERS_VARIANTS,
    PREDICTION_VARIANTS,
    TABLE2_VARIANTS,
)
from simbench.errors import DataError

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


__all__ = [
    "EVALS",
    "REPORT_KEYS",
    "build_report",
    "load_report",
    "model_metrics",
    "number",
    "validate_report",
]
