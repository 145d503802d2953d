"""Table II's "does the map matter" block: predictors on oracle maps that cover the future.

The mappers' rows of Table II live on the scenario's 60 × 30 m patch, which the 3 s future
leaves (docs/prediction.md §6): there no map can matter much. This block has its own
datasets on `Preset.map_patch` and trains the lane-segment predictor with no map, the GT map,
the corruptor's observation with Σ_true and with diag(Σ_true) (`MAP_MATTERS_VARIANTS`); the
GT-map predictor is also evaluated on the GT map shifted left by a lane width and on another
scene's map — if it reads the map, both must hurt.

Stages (added to a `BenchPlan` by `plan_map_matters`):

====================  ============================  ========================================
stage                 output                        reads
====================  ============================  ========================================
data/map-train        data/map-train                (only when a predictor is trained)
data/map-val          data/map-val
predictor/map-<v>     models/predictor-map-<v>      data/map-train, or the reference
eval/map_matters      eval/map_matters.json         predictor/map-*, data/map-val
====================  ============================  ========================================
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from simbench.bench import stages as st
from simbench.bench.plan import PlanBuilder, Stage
from simbench.bench.presets import MAP_MATTERS_VARIANTS, Preset
from simbench.config import to_dict

LANE_WIDTH_M = 3.5
# Evaluations of the GT-map predictor on perturbed maps: {row: evaluate_predictor kwargs}.
PERTURBATIONS: dict[str, dict[str, Any]] = {
    "gt-shift": {"run": "gt", "map_shift": LANE_WIDTH_M},
    "gt-wrong": {"run": "gt", "wrong_map": True},
}
ROWS = (*MAP_MATTERS_VARIANTS, *PERTURBATIONS, "constant_velocity")
LABELS = {
    "none": "no map",
    "gt": "GT map",
    "observation": "observation, Σ_true",
    "observation-diag": "observation, diag Σ_true",
    "gt-shift": f"GT map shifted {LANE_WIDTH_M:g} m left (eval only)",
    "gt-wrong": "another scene's GT map (eval only)",
    "constant_velocity": "constant velocity (1 mode)",
}
METRICS = ("minADE6", "minFDE6", "minADE1", "MR", "NLL")
SETS = ("ego", "all", "turning")


def model_names() -> list[str]:
    return [f"predictor-map-{v}" for v in MAP_MATTERS_VARIANTS]


def train_scenario(preset: Preset, model_seed: int):
    return st.bench_scenario(
        preset,
        preset.map_train_scenes,
        st.derive_seed(model_seed, "data/map-train"),
        bev=preset.map_patch,
    )


def add_recipes(plan: PlanBuilder) -> None:
    """The reference recipes of the map-matters predictors (before references are looked up)."""
    p = plan.preset
    train_data = st.data_spec(train_scenario(p, plan.model_seed))
    for variant, (_, maps) in MAP_MATTERS_VARIANTS.items():
        config = st.map_predictor_config(p, variant, plan.model_seed)
        plan.recipes[f"predictor-map-{variant}"] = {
            "kind": "predictor",
            "variant": f"map-{variant}",
            "config": to_dict(config),
            "threads": p.threads,
            "train_data": train_data,
            "maps": maps,
        }


def plan_map_matters(plan: PlanBuilder) -> None:
    """Add the block's data, model and eval stages to `plan` (after `add_recipes`)."""
    p = plan.preset
    if any(name not in plan.references for name in model_names()):
        scenario = train_scenario(p, plan.model_seed)
        plan.add_dataset_stage("map-train", scenario)
    val = st.bench_scenario(
        p, p.map_val_scenes, st.derive_seed(plan.seed, "data/map-val"), bev=p.map_patch
    )
    plan.add_dataset_stage("map-val", val)
    for variant, (_, maps) in MAP_MATTERS_VARIANTS.items():
        name = f"predictor-map-{variant}"
        recipe = plan.recipes[name]
        config = st.map_predictor_config(p, variant, plan.model_seed)

        def train(work: Path, config=config, maps=maps) -> dict[str, Any]:
            data = plan.path("data/map-train")
            return st.train_predictor(config, data, maps, work, plan.progress)

        plan.add_model_stage(
            name,
            f"predictor/map-{variant}",
            Stage(
                name=f"predictor/map-{variant}",
                output=f"models/{name}",
                # the maps are a built-in source name here, part of what is trained
                spec={k: v for k, v in recipe.items() if k != "train_data"},
                deps=("data/map-train",),
                run=train,
                resumable=True,
            ),
        )
    predictors = tuple(f"predictor/map-{v}" for v in MAP_MATTERS_VARIANTS)

    def evaluate(work: Path) -> dict[str, Any]:
        runs = {v: plan.path(f"predictor/map-{v}") for v in MAP_MATTERS_VARIANTS}
        maps = {v: m for v, (_, m) in MAP_MATTERS_VARIANTS.items()}
        result = st.evaluate_predictors(runs, plan.path("data/map-val"), maps, PERTURBATIONS)
        st.write_json(work, result)
        return {v: r["minADE6"]["all"] for v, r in result.items()}

    plan.add(
        Stage(
            "eval/map_matters",
            "eval/map_matters.json",
            {
                "kind": "eval-map-matters",
                "perturbations": PERTURBATIONS,
                "seed": plan.seed,
                "threads": p.threads,
            },
            (*predictors, "data/map-val"),
            evaluate,
        )
    )


# --- report ---------------------------------------------------------------------------------
def _row(r: dict[str, Any], number) -> dict[str, Any]:
    return {m: {w: number(r[m][w]) for w in SETS} for m in METRICS if m in r}


def _gain(value: Any, floor: Any, number) -> float | None:
    """Percent by which `value` is below `floor` (None when either is undefined)."""
    value, floor = number(value), number(floor)
    if value is None or not floor:
        return None
    return number(100.0 * (1.0 - value / floor))


def report_block(result: dict[str, Any], number) -> dict[str, Any]:
    """report.json's "map_matters": the rows, and the GT map's gain over no map in percent
    (positive: the GT map is better) for minADE6 / minFDE6 of every agent set."""
    rows = {v: _row(result[v], number) for v in (*MAP_MATTERS_VARIANTS, *PERTURBATIONS)}
    # constant velocity has one mode: its min over modes, whatever K it is keyed with
    cv = result["gt"]["constant_velocity"]
    ade = next(k for k in cv if k.startswith("minADE"))
    fde = next(k for k in cv if k.startswith("minFDE"))
    rows["constant_velocity"] = {
        "minADE6": {w: number(cv[ade][w]) for w in SETS},
        "minFDE6": {w: number(cv[fde][w]) for w in SETS},
        "MR": {w: number(cv["MR"][w]) for w in SETS},
    }
    gain = {m: {w: _gain(result["gt"][m][w], result["none"][m][w], number) for w in SETS}
            for m in ("minADE6", "minFDE6")}  # fmt: skip
    count = {w: int(result["gt"]["count"][w]) for w in SETS}
    return {"rows": rows, "gt_gain_percent": gain, "count": count}


def markdown(block: dict[str, Any], preset: Preset, fmt) -> list[str]:
    x0, x1, y0, y1 = preset.map_patch
    count = block["count"]
    lines = [
        "",
        "### Table II(a) — does the map matter? (oracle maps covering the future)",
        "",
        f"The same scenario on a patch x ∈ [{x0:g}, {x1:g}] m, y ∈ [{y0:g}, {y1:g}] m that "
        f"covers the 3 s future; {preset.map_train_scenes} training scenes, "
        f"{preset.map_val_scenes} validation scenes ({count['all']} agents scored, "
        f"{count['ego']} of them the ego, {count['turning']} turning by more than 20°). "
        "Lane-segment predictor with the lane-following anchor; `observation` is the "
        "corruptor's observation with its exact Σ_true (gauge-invariant features) and "
        "`observation-diag` the same means with diag Σ_true. The GT-map predictor is also "
        "evaluated on its map shifted by a lane width and on another scene's map. One model "
        "seed: `benchmarks/map_matters.py` runs the seeds.",
        "",
        "| map | minADE6 all | minFDE6 all | minADE1 all | MR all | NLL all | minADE6 ego "
        "| minFDE6 ego | minADE6 turning | minFDE6 turning |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for v in ROWS:
        r = block["rows"][v]

        def cell(metric: str, who: str, r=r) -> str:
            return fmt(r[metric][who]) if metric in r else "—"

        cells = [
            cell("minADE6", "all"),
            cell("minFDE6", "all"),
            cell("minADE1", "all"),
            cell("MR", "all"),
            cell("NLL", "all"),
            cell("minADE6", "ego"),
            cell("minFDE6", "ego"),
            cell("minADE6", "turning"),
            cell("minFDE6", "turning"),
        ]
        lines.append(f"| {LABELS[v]} | " + " | ".join(cells) + " |")
    g = block["gt_gain_percent"]
    lines += [
        "",
        "GT map vs no map: minADE6 "
        + ", ".join(f"{w} {fmt(g['minADE6'].get(w), 1)} %" for w in SETS)
        + "; minFDE6 "
        + ", ".join(f"{w} {fmt(g['minFDE6'].get(w), 1)} %" for w in SETS)
        + " better.",
    ]
    return lines


__all__ = [
    "LABELS",
    "PERTURBATIONS",
    "ROWS",
    "add_recipes",
    "markdown",
    "model_names",
    "plan_map_matters",
    "report_block",
]
