"""The bench's stage bodies: dataset generation, training, export and evaluation.

Each function does one stage's work through the components' Python APIs and writes only to
the `work` path it is given (the runner renames it into place, see `simbench.bench.journal`).
Each returns a small JSON summary for the journal. Configs are built from the model TOMLs
simbench ships (`simbench.resources.models_dir`) plus the preset's overrides
(`mapper_config`, `predictor_config`).
"""

from __future__ import annotations

import zlib
from pathlib import Path
from typing import Any

import numpy as np

from simbench.bench.presets import MAP_MATTERS_VARIANTS, PREDICTOR_CONFIGS, Preset
from simbench.config import from_dict, replace, to_dict
from simbench.io import atomic_write_json
from simbench.models.mapper.config import MapperConfig, load_mapper_config, mapper_config_from_dict
from simbench.models.predictor.run import PredictorRunConfig, load_predictor_config
from simbench.resources import models_dir
from simbench.scenario import Scenario, load_scenario

MODELS_DIR = models_dir()


def derive_seed(seed: int, label: str) -> int:
    """An independent 32-bit seed for `label` (e.g. "data/val") from the root `seed`."""
    ss = np.random.SeedSequence([int(seed), zlib.crc32(label.encode())])
    return int(ss.generate_state(1, np.uint32)[0])


# --- configs --------------------------------------------------------------------------------
def bench_scenario(
    preset: Preset,
    scenes: int,
    seed: int,
    length_scale: float | None = None,
    bev: tuple[float, float, float, float] | None = None,
) -> Scenario:
    """The preset's scenario with `scenes` scenes, root `seed`, and optionally the along-line
    noise length scale ℓ (metres) and the patch's bird's-eye range (x_min, x_max, y_min,
    y_max) replaced."""
    sc = load_scenario(preset.scenario)
    if bev is not None:
        x_min, x_max, y_min, y_max = bev
        patch_bev = replace(sc.patch.bev, x_min=x_min, x_max=x_max, y_min=y_min, y_max=y_max)
        sc = replace(sc, patch=replace(sc.patch, bev=patch_bev))
    traffic = dict(sc.traffic.params)
    if preset.scene_s is not None:
        traffic["duration_s"] = preset.scene_s
    road = dict(sc.road.params)
    if preset.num_blocks is not None:
        road["num_blocks"] = preset.num_blocks
    noise = {k: dict(v) if isinstance(v, dict) else v for k, v in sc.noise.items()}
    if length_scale is not None:
        noise.setdefault("along_line", {})["length_scale"] = float(length_scale)
    return replace(
        sc,
        seed=seed,
        noise=noise,
        road=replace(sc.road, params=road),
        traffic=replace(sc.traffic, params=traffic),
        dataset=replace(sc.dataset, scenes=scenes),
    )


def data_spec(scenario: Scenario) -> dict[str, Any]:
    """What a dataset is made from: the fully resolved scenario (every default filled in)."""
    from simbench.data.pipeline import ScenePipeline

    return {"kind": "dataset", "scenario": ScenePipeline(scenario).resolved_config()}


def _merge(base: dict[str, Any], table: str, overrides: dict[str, Any]) -> None:
    base[table] = {**base.get(table, {}), **overrides}


def mapper_config(preset: Preset, head: str) -> MapperConfig:
    """``models/mapper-<head>.toml`` with the preset's [model] / [train] overrides."""
    data = to_dict(load_mapper_config(MODELS_DIR / f"mapper-{head}.toml"))
    _merge(data, "model", preset.mapper_model)
    _merge(data, "train", {**preset.mapper_train, "num_threads": preset.threads})
    return mapper_config_from_dict(data)


def predictor_config(preset: Preset, variant: str, seed: int) -> PredictorRunConfig:
    """``models/<PREDICTOR_CONFIGS[variant]>.toml`` with the preset's overrides and `seed`;
    map_rank is the LRPD mapper's rank R."""
    base = load_predictor_config(MODELS_DIR / f"{PREDICTOR_CONFIGS[variant]}.toml")
    data = to_dict(base)
    data["name"] = f"predictor-{variant}"
    # An LRPD map's factor columns are the mapper's own basis: the ranks must agree.
    rank = mapper_config(preset, "lrpd").model.rank
    _merge(data, "model", {**preset.predictor_model, "map_rank": rank})
    _merge(data, "train", {**preset.predictor_train, "seed": seed})
    return from_dict(PredictorRunConfig, data)


def map_predictor_config(preset: Preset, variant: str, seed: int) -> PredictorRunConfig:
    """The map-matters predictor of `variant` (`MAP_MATTERS_VARIANTS`): its config with the
    preset's predictor overrides, then the map-matters ones, and `seed`."""
    name, _ = MAP_MATTERS_VARIANTS[variant]
    data = to_dict(load_predictor_config(MODELS_DIR / f"{name}.toml"))
    data["name"] = f"predictor-map-{variant}"
    _merge(data, "model", {**preset.predictor_model, **preset.map_predictor_model})
    _merge(data, "train", {**preset.predictor_train, **preset.map_predictor_train, "seed": seed})
    return from_dict(PredictorRunConfig, data)


# --- stage bodies ---------------------------------------------------------------------------
def generate(
    scenario: Scenario, work: Path, workers: int, progress: bool, executor: str = "local"
) -> dict[str, Any]:
    """Generate (or resume) the dataset of `scenario` into `work` (the bytes do not depend on
    `workers` or `executor`)."""
    from simbench.data.generate import generate_dataset

    report = generate_dataset(scenario, work, workers=workers, progress=progress, executor=executor)
    return {"keyframes": report.manifest["totals"]["keyframes"], "scenes": scenario.dataset.scenes}


def train_mapper(
    config: MapperConfig, data: Path, work: Path, seed: int, device: str, progress: bool
) -> dict[str, Any]:
    """Train (or resume, when `work` holds the interrupted run) one mapper into `work`."""
    from simbench.train.mapper import RUN_FILE
    from simbench.train.mapper import train_mapper as train

    summary = train(
        config,
        [data],
        work,
        seed=seed,
        resume=(work / RUN_FILE).is_file(),
        device=device,
        progress=progress,
    )
    return {"steps": summary["steps"], "loss": summary["last"].get("loss")}


def export_maps(mapper_run: Path, data: Path, work: Path, device: str) -> dict[str, Any]:
    """Frozen predictions of the mapper in `mapper_run` on dataset `data`."""
    from simbench.data.reader import open_dataset
    from simbench.models.mapper.export import export_predictions
    from simbench.models.mapper.run import load_mapper_run

    model, _, meta = load_mapper_run(mapper_run, device)
    info = {"run": mapper_run.name, "step": meta.get("step"), "sha256": meta.get("sha256")}
    manifest = export_predictions(model, open_dataset(data), work, info, device=device)
    return {"keyframes": manifest["totals"]["keyframes"]}


def train_predictor(
    config: PredictorRunConfig, data: Path, maps: Path | str, work: Path, progress: bool
) -> dict[str, Any]:
    """Train (or resume from its checkpoints in `work`) one predictor."""
    from simbench.train.predictor import train_predictor as train

    summary = train(config, data, maps, work, progress=progress)
    return {"epochs": summary["epochs"], "loss": summary.get("loss")}


def evaluate_mappers(
    runs: dict[str, Path], data: Path, samples: int, seed: int, device: str
) -> dict[str, Any]:
    """`evaluate_mapper` of every run on `data`: {head: report}, plus "observation": the
    sensor's reference rows (`evaluate_observation`, at the lrpd run's rank)."""
    from simbench.data.reader import open_dataset
    from simbench.models.mapper.evaluate import evaluate_mapper
    from simbench.models.mapper.observation_reference import evaluate_observation
    from simbench.models.mapper.run import load_mapper_run

    dataset = open_dataset(data)
    out: dict[str, Any] = {}
    rank = 6
    for head, run in runs.items():
        model, config, _ = load_mapper_run(run, device)
        if config.model.head == "lrpd":
            rank = config.model.rank
        out[head] = evaluate_mapper(
            model, config, dataset, samples=samples, seed=seed, device=device
        )
    out["observation"] = evaluate_observation(dataset, rank=rank, samples=samples, seed=seed)
    return out


def evaluate_predictors(
    runs: dict[str, Path],
    data: Path,
    maps: dict[str, Path | str],
    perturbations: dict[str, dict[str, Any]] | None = None,
):
    """`evaluate_predictor` of every run on `data` with its maps: {variant: result}; plus,
    for each `perturbations` entry {name: {"run": variant, **evaluate_predictor kwargs}},
    that variant's run on perturbed maps under `name` (e.g. a map shifted by a lane width)."""
    from simbench.models.predictor.run import load_predictor
    from simbench.train.predictor import evaluate_predictor

    out = {}
    for variant, run in runs.items():
        model, cfg, record = load_predictor(run)
        out[variant] = evaluate_predictor(model, cfg, record, data, maps[variant])
    for name, spec in (perturbations or {}).items():
        kwargs = {k: v for k, v in spec.items() if k != "run"}
        model, cfg, record = load_predictor(runs[spec["run"]])
        out[name] = evaluate_predictor(model, cfg, record, data, maps[spec["run"]], **kwargs)
    return out


def write_json(work: Path, obj: Any) -> None:
    """Write an eval stage's result to its work path."""
    work.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(work, obj)


def check_device(device: str) -> str:
    """The canonical name of torch device `device`; `ConfigError` if unknown or unavailable."""
    from simbench.models.device import parse_device

    return str(parse_device(device))


__all__ = [
    "MODELS_DIR",
    "bench_scenario",
    "check_device",
    "data_spec",
    "derive_seed",
    "evaluate_mappers",
    "evaluate_predictors",
    "export_maps",
    "generate",
    "map_predictor_config",
    "mapper_config",
    "predictor_config",
    "train_mapper",
    "train_predictor",
    "write_json",
]
