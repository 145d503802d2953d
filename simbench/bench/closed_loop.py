"""The bench's closed-loop stage: each variant drives the same episodes, scored for safety.

A variant is a map source plus a forecaster: ``gt`` drives on the oracle map with the
predictor trained on GT maps; ``det`` / ``iid-laplace`` / ``lrpd`` drive on that head's map
with that head's predictor. The map is either the trained mapper itself (preset
``loop_map = "mapper"``, map source ``mapper:RUN``) or (``loop_map = "observation"``,
cheaper, and free of the mapper's own errors) the corruptor's observation reduced to what
each head can express (``observation-det``: means only; ``observation-iid``: per-coordinate
variances; ``observation-lrpd``: the exact low-rank-plus-diagonal covariance). The env's
built-in planner drives.

The episodes are run by `simbench.env.rollouts.rollout` (paired: episode i of every variant has the
same road, traffic, noise and planner seeds; spawned workers, one thread each, so the result
does not depend on their number). Per variant: collision and off-road rates, the composite
score, each with its 95 % interval (Wilson for the rates, which holds at 0 events, the
bootstrap for the score; `simbench.metrics.intervals`), the episode count, and the paired
differences against ``iid-laplace``. The sweep repeats this per length scale ℓ of the
along-line noise for the iid and LRPD variants (one seed for every ℓ: only the noise changes).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from simbench.bench.presets import OBSERVATION_SOURCES, PREDICTION_VARIANTS, Preset
from simbench.bench.stages import bench_scenario

SWEEP_VARIANTS = ("iid-laplace", "lrpd")
BASELINE = "iid-laplace"
# report key -> rollout metric
METRICS = {"collision_rate": "collision", "offroad_rate": "offroad", "score": "score"}


def map_source(preset: Preset, variant: str, mapper: Path | None = None) -> str:
    """The closed-loop map source of `variant` (e.g. "observation-lrpd", "mapper:RUN")."""
    if variant == "gt" or preset.loop_map == "observation":
        return OBSERVATION_SOURCES[variant]
    return f"mapper:{mapper}"


def shared_env_config(
    preset: Preset, map_rank: int, length_scale: float | None = None
) -> dict[str, Any]:
    """The env config every variant shares: the preset's road and noise (ℓ replaced when
    given, metres), the episode length and the map rank R."""
    scenario = bench_scenario(preset, 1, 0, length_scale)
    return {
        "backend": "sumo",
        "scenario": preset.scenario,
        "road_source": scenario.road.source,
        "road_params": dict(scenario.road.params),
        "noise": scenario.noise,
        "episode_s": preset.episode_s,
        "map_rank": map_rank,
        "map_update_s": preset.map_update_s,
    }


def variant_env_config(
    preset: Preset, variant: str, predictor: Path, mapper: Path | None
) -> dict[str, Any]:
    """The env config keys of one variant: its map source and its predictor."""
    from simbench.env.rollouts.rollout import forecaster_config, variant_config

    return {
        **variant_config(map_source(preset, variant, mapper)),
        **forecaster_config(str(predictor)),
    }


def rollout_spec(
    preset: Preset,
    variants: dict[str, tuple[str, float | None]],
    predictors: dict[str, Path],
    mappers: dict[str, Path],
    map_rank: int,
    episodes: int,
    seed: int,
):
    """The `RolloutSpec` of `variants` = {name: (bench variant, ℓ or None)} under `preset`."""
    from simbench.env.rollouts.rollout import RolloutSpec

    rows = []
    for name, (v, ell) in variants.items():
        cfg = variant_env_config(preset, v, predictors[v], mappers.get(v))
        if ell is not None:
            cfg["noise"] = shared_env_config(preset, map_rank, ell)["noise"]
        rows.append((name, cfg))
    return RolloutSpec(
        variants=tuple(rows),
        env_config=shared_env_config(preset, map_rank),
        planner=dict(preset.planner),
        episodes=episodes,
        seed=seed,
    )


def compact(variant: dict[str, Any], baseline: str) -> dict[str, Any]:
    """A rollout summary of one variant reduced to the bench's closed-loop table."""
    m = variant["metrics"]
    out: dict[str, Any] = {"episodes": int(m["score"]["n"])}
    for key, name in METRICS.items():
        out[key] = m[name]["mean"]
        out[f"{key}_ci95"] = m[name]["ci95"]
    paired = variant.get(f"paired_minus_{baseline}") or {}
    out[f"minus_{BASELINE}"] = {
        key: {"mean": paired[name]["mean"], "ci95": paired[name]["ci95"]}
        for key, name in METRICS.items()
        if name in paired
    }
    out["reasons"] = variant["reasons"]
    return out


def run(spec, workers: int, progress: bool, executor: str = "local") -> list[dict[str, Any]]:
    """Every episode of `spec`: by `workers` workers of `executor`, or inline for one local
    worker (a pool's start-up costs more than the tiny runs take; the results are the same)."""
    from simbench.env.rollouts.rollout import run_episode, run_rollouts, validate

    if workers > 1 or executor != "local":
        return run_rollouts(spec, workers=workers, progress=progress, executor=executor)
    validate(spec)
    return [row for i in range(spec.episodes) for row in run_episode(spec, i)]


def _sweep_name(variant: str, ell: float) -> str:
    return f"{variant}@{ell:g}"


def evaluate_closed_loop(
    preset: Preset,
    predictors: dict[str, Path],
    mappers: dict[str, Path],
    map_rank: int,
    seed: int,
    progress: bool = False,
    executor: str = "local",
) -> dict[str, Any]:
    """Closed-loop summaries of every variant, and of the sweep variants per ℓ (the episodes
    run on `executor`, see `run`).

    One rollout for the main table and one for the whole sweep (every (variant, ℓ) a variant
    of it, so all ℓ share their episodes' roads and traffic).
    """
    from simbench.env.rollouts.rollout import summarize

    args = (predictors, mappers, map_rank)
    main = rollout_spec(
        preset, {v: (v, None) for v in PREDICTION_VARIANTS}, *args, preset.episodes, seed
    )
    results = run(main, preset.workers, progress, executor)
    summary = summarize(results, main, baseline=BASELINE)["variants"]
    variants = {v: compact(summary[v], BASELINE) for v in PREDICTION_VARIANTS}

    names = {
        _sweep_name(v, ell): (v, ell) for ell in preset.sweep_length_scales for v in SWEEP_VARIANTS
    }
    spec = rollout_spec(preset, names, *args, preset.sweep_episodes, seed + 1)
    results = run(spec, preset.workers, progress, executor)
    sweep = []
    for ell in preset.sweep_length_scales:
        base = _sweep_name(BASELINE, ell)
        summary = summarize(results, spec, baseline=base)["variants"]
        row = {v: compact(summary[_sweep_name(v, ell)], base) for v in SWEEP_VARIANTS}
        sweep.append({"length_scale": ell, "variants": row})
    return {
        "variants": variants,
        "map_sources": {v: map_source(preset, v, Path(f"mapper-{v}")) for v in PREDICTION_VARIANTS},
        "seed": seed,
        "sweep_seed": seed + 1,
        "sweep": sweep,
    }


__all__ = [
    "BASELINE",
    "SWEEP_VARIANTS",
    "compact",
    "evaluate_closed_loop",
    "map_source",
    "rollout_spec",
    "run",
    "shared_env_config",
    "variant_env_config",
]
