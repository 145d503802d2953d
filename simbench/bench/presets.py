"""Bench presets: how much data, how large the models, how many episodes.

A preset fixes everything `simbench bench` does except the root seed. Model architectures
and optimisers start from the repository's configs (``models/mapper-<head>.toml``,
``models/predictor-<variant>.toml``) with the preset's overrides applied on top, so a preset
records only what it changes.

- ``quick``: evaluates the reference checkpoints in ``models/reference/quick/`` (trained once
  by ``simbench bench --preset quick --make-reference``) on small fresh data; ≤ 10 min on 2
  CPU cores.
- ``default``: trains every model on CPU-sized data; ≤ 60 min on 2 CPU cores.
- ``paper``: larger data, the GPU-sized mapper and HiVT-64, the mapper in the loop; unbounded.
- ``test`` (hidden): a tiny end-to-end run for the test suite, seconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from simbench.bench.structure import GridSpec
from simbench.config import check_choice, check_range
from simbench.errors import ConfigError

HEADS = ("det", "iid-laplace", "lrpd")
PREDICTION_VARIANTS = ("gt", "det", "iid-laplace", "lrpd")
# Table II's reference row without any map: what history alone predicts (prediction only,
# it does not drive). Its reference checkpoint is optional: trained when missing.
NO_MAP = "none"
TABLE2_VARIANTS = (NO_MAP, *PREDICTION_VARIANTS)
# The predictor config each variant starts from: the lane-segment encoder with the
# lane-following anchor (docs/prediction.md §6); GT and det maps carry no uncertainty, the
# Gaussian heads' maps enter through the gauge-invariant covariance features.
PREDICTOR_CONFIGS = {
    "none": "predictor-segments",
    "gt": "predictor-segments",
    "det": "predictor-segments",
    "iid-laplace": "predictor-segments-invariant",
    "lrpd": "predictor-segments-invariant",
}
# Table II's "does the map matter" block: oracle maps on a patch that covers the 3 s future
# (`Preset.map_patch`), each with its config and `--maps` source. No mapper is involved: the
# mapper's raster is the scenario's patch, so these rows have their own datasets.
MAP_MATTERS_VARIANTS = {
    "none": ("predictor-segments", "none"),
    "gt": ("predictor-segments", "gt"),
    "observation": ("predictor-segments-invariant", "observation"),
    "observation-diag": ("predictor-segments-invariant", "observation-diag"),
}
# The bird's-eye range of the map-matters datasets (x_min, x_max, y_min, y_max), metres: 71 %
# of ego futures end beyond x = 30 m of the scenario's 60 × 30 m patch.
MAP_PATCH = (-30.0, 70.0, -35.0, 35.0)
# The closed-loop map source of each variant when the mapper is not in the loop: the
# corruptor's observation reduced to the uncertainty that head can express.
OBSERVATION_SOURCES = {
    "gt": "oracle",
    "det": "observation-det",
    "iid-laplace": "observation-iid",
    "lrpd": "observation-lrpd",
}


@dataclass(frozen=True)
class Preset:
    """One bench preset (see the module docstring).

    scenario: the built-in scenario every dataset is made from (``correlated``).
    train_scenes / val_scenes: scenes of the training and validation datasets (different
        seeds). sweep_scenes: scenes per length scale of the sweep; sweep_length_scales: ℓ of
        the along-line noise, metres (all sweep datasets share one seed: same roads and
        traffic, only the noise differs).
    scene_s: traffic.sumo.duration_s of every scene (None: the scenario's); num_blocks:
        road.procedural.num_blocks (None: the scenario's).
    mapper_model / mapper_train: overrides of the [model] / [train] tables of every mapper;
        predictor_model / predictor_train: the same for the predictors.
    episodes: closed-loop episodes per variant; sweep_episodes: per variant and ℓ;
        episode_s: seconds per episode.
    planner: overrides of the built-in planner's `PlannerConfig` (e.g. map_samples).
    loop_map: "mapper" (the trained mapper runs inside the loop) or "observation" (the
        corruptor's observation with the uncertainty each head can express, see
        `OBSERVATION_SOURCES`: cheaper, and it isolates the uncertainty representation from
        the mapper's own errors).
    reference: "require" (load ``models/reference/<preset>/``, error if missing),
        "optional" (load it when present, else train).
    model_seed: the seed every model and the training data use (None: the bench seed). A
        fixed one lets reference checkpoints serve every bench seed.
    threads: torch intra-op threads (fixed, so results do not depend on the machine; one
        thread is also the fastest for these small models on a busy 2-core machine).
    workers: processes for dataset generation (the bytes do not depend on it).
    eval_samples: draws per element for the mapper's energy score.
    map_train_scenes / map_val_scenes: scenes of the map-matters datasets (patch `map_patch`,
        see `MAP_MATTERS_VARIANTS`); map_predictor_train: [train] overrides of those
        predictors (on top of predictor_train); map_predictor_model: their [model] overrides.
    map_update_s: the closed loop's perception period (env `map_update_s`): 0.5 s, the
        datasets' keyframe period, so the noise's temporal correlation and the mappers'
        inputs are those they were trained on, at a fifth of the mapper's cost.
    structure: the closed-loop grid of Table IV (`simbench.bench.structure`), sized to the
        preset's budget; its rollout seed is derived from the bench seed.
    budget: the wall-time target, for the report; note: a caveat the report prints.
    """

    name: str
    budget: str
    train_scenes: int
    val_scenes: int
    sweep_scenes: int
    sweep_length_scales: tuple[float, ...]
    episodes: int
    sweep_episodes: int
    episode_s: float
    loop_map: Literal["mapper", "observation"]
    reference: Literal["require", "optional"] = "optional"
    scenario: str = "correlated"
    scene_s: float | None = None
    num_blocks: int | None = None
    mapper_model: dict[str, Any] = field(default_factory=dict)
    mapper_train: dict[str, Any] = field(default_factory=dict)
    predictor_model: dict[str, Any] = field(default_factory=dict)
    predictor_train: dict[str, Any] = field(default_factory=dict)
    planner: dict[str, Any] = field(default_factory=dict)
    model_seed: int | None = None
    threads: int = 2
    workers: int = 2
    eval_samples: int = 16
    map_train_scenes: int = 32
    map_val_scenes: int = 6
    map_patch: tuple[float, float, float, float] = MAP_PATCH
    map_predictor_model: dict[str, Any] = field(default_factory=lambda: {"max_agents": 32})
    map_predictor_train: dict[str, Any] = field(
        default_factory=lambda: {"epochs": 6, "warmup_steps": 50}
    )
    map_update_s: float = 0.5
    structure: GridSpec = field(
        default_factory=lambda: GridSpec(("correlated",), (0.0, 10.0), (1.0, 4.0), 8, 10.0)
    )
    note: str = ""
    hidden: bool = False

    def __post_init__(self) -> None:
        check_range(f"preset {self.name}: train_scenes", self.train_scenes, 1, 10**6)
        check_range(f"preset {self.name}: val_scenes", self.val_scenes, 1, 10**6)
        check_range(f"preset {self.name}: sweep_scenes", self.sweep_scenes, 1, 10**6)
        if not self.sweep_length_scales:
            raise ConfigError(f"preset {self.name}: sweep_length_scales is empty")
        for ell in self.sweep_length_scales:
            check_range(f"preset {self.name}: sweep length scale", ell, 0.0, 1e4)
        check_range(f"preset {self.name}: episodes", self.episodes, 1, 10**6)
        check_range(f"preset {self.name}: sweep_episodes", self.sweep_episodes, 1, 10**6)
        check_range(f"preset {self.name}: episode_s", self.episode_s, 1.0, 3600.0)
        check_choice(f"preset {self.name}: loop_map", self.loop_map, ("mapper", "observation"))
        check_choice(f"preset {self.name}: reference", self.reference, ("require", "optional"))
        check_range(f"preset {self.name}: threads", self.threads, 1, 1024)
        check_range(f"preset {self.name}: workers", self.workers, 1, 1024)
        check_range(f"preset {self.name}: map_train_scenes", self.map_train_scenes, 1, 10**6)
        check_range(f"preset {self.name}: map_val_scenes", self.map_val_scenes, 1, 10**6)
        x0, x1, y0, y1 = self.map_patch
        if not (x0 < 0.0 < x1 and y0 < 0.0 < y1):
            raise ConfigError(f"preset {self.name}: map_patch {self.map_patch} must hold the ego")

    def models_seed(self, seed: int) -> int:
        """The seed of the models and their training data for bench seed `seed`."""
        return seed if self.model_seed is None else self.model_seed


# Small models that train on 2 CPU cores in minutes and keep the reference checkpoints small
# (≈ 0.1 M parameters each). The raster, N and the heads are the repository's.
_SMALL_MAPPER = {
    "encoder_channels": [16, 24, 32],
    "d_model": 32,
    "num_heads": 4,
    "num_layers": 2,
    "dim_feedforward": 64,
    "num_queries": 100,
}
_SMALL_NOTE = (
    "The models are small and briefly trained on CPU: compare the heads with each other, not "
    "with the paper's absolute numbers (preset `paper` trains at scale)."
)
_SMALL_PREDICTOR = {
    "embed_dim": 32,
    "num_heads": 4,
    "temporal_layers": 2,
    "global_layers": 1,
    "map_embed_dim": 64,
    "max_agents": 16,
}

PRESETS: dict[str, Preset] = {
    "quick": Preset(
        name="quick",
        budget="≤ 10 min on 2 CPU cores (evaluation only; models from models/reference/quick)",
        train_scenes=12,
        val_scenes=2,
        sweep_scenes=1,
        sweep_length_scales=(0.0, 2.0, 5.0, 10.0, 30.0),
        episodes=10,
        sweep_episodes=1,
        episode_s=10.0,
        loop_map="mapper",
        reference="require",
        mapper_model=_SMALL_MAPPER,
        # Seeded from the observation, the mappers need few steps (docs/mapping.md).
        mapper_train={"epochs": 3, "warmup_steps": 30},
        predictor_model=_SMALL_PREDICTOR,
        predictor_train={"epochs": 12, "warmup_steps": 30},
        structure=GridSpec(("correlated",), (0.0, 10.0), (1.0, 4.0), 8, 10.0),
        model_seed=0,
        note=_SMALL_NOTE,
        threads=1,
    ),
    "default": Preset(
        name="default",
        budget="≤ 60 min on 2 CPU cores",
        train_scenes=10,
        val_scenes=3,
        sweep_scenes=1,
        sweep_length_scales=(0.0, 2.0, 5.0, 10.0, 30.0),
        episodes=8,
        sweep_episodes=2,
        episode_s=15.0,
        loop_map="observation",
        mapper_model=_SMALL_MAPPER,
        mapper_train={"epochs": 4, "warmup_steps": 30},
        predictor_model=_SMALL_PREDICTOR,
        predictor_train={"epochs": 10, "warmup_steps": 30},
        map_train_scenes=24,
        # the full grid, 30 cells × 10 paired episodes: 25–90 s per cell on a quiet 2-core
        # machine (docs/closed_loop.md), ≈ 15–25 min
        structure=GridSpec(
            ("correlated", "harsh"), (0.0, 2.0, 5.0, 10.0, 30.0), (1.0, 2.0, 4.0), 10, 10.0
        ),
        note=_SMALL_NOTE,
        threads=1,
    ),
    "paper": Preset(
        name="paper",
        budget="unbounded (a GPU for the mappers: --device cuda)",
        train_scenes=400,
        val_scenes=40,
        sweep_scenes=10,
        sweep_length_scales=(0.0, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0),
        episodes=100,
        sweep_episodes=20,
        episode_s=20.0,
        loop_map="mapper",
        mapper_model={
            "encoder_channels": [64, 128, 256],
            "d_model": 256,
            "num_heads": 8,
            "num_layers": 4,
            "dim_feedforward": 512,
            "num_queries": 100,
            "rank": 12,
            "norm": "batch",
        },
        mapper_train={"epochs": 20, "batch_size": 32, "warmup_steps": 300},
        predictor_train={"epochs": 30},
        map_train_scenes=200,
        map_val_scenes=20,
        map_predictor_train={"epochs": 30},
        structure=GridSpec(
            ("correlated", "harsh"), (0.0, 2.0, 5.0, 10.0, 30.0), (1.0, 2.0, 4.0), 200, 20.0
        ),
        threads=8,
        workers=8,
        eval_samples=32,
    ),
    "test": Preset(
        name="test",
        budget="seconds (the test suite's tiny preset)",
        train_scenes=1,
        val_scenes=1,
        sweep_scenes=1,
        sweep_length_scales=(0.0, 10.0),
        episodes=1,
        sweep_episodes=1,
        episode_s=1.5,
        loop_map="observation",
        scene_s=7.0,
        num_blocks=2,
        mapper_model={
            "encoder_channels": [4, 8],
            "d_model": 16,
            "num_heads": 2,
            "num_layers": 1,
            "dim_feedforward": 16,
            "num_queries": 8,
            "rank": 2,
        },
        mapper_train={
            "epochs": 1,
            "batch_size": 2,
            "warmup_steps": 1,
            "kappa_warmup_epochs": 0.0,
            "kappa_ramp_epochs": 0.0,
        },
        predictor_model={
            "embed_dim": 8,
            "num_heads": 2,
            "temporal_layers": 1,
            "global_layers": 1,
            "map_embed_dim": 8,
            "max_agents": 4,
        },
        predictor_train={"epochs": 1, "batch_size": 4, "warmup_steps": 1},
        planner={"map_samples": 2},
        note=_SMALL_NOTE,
        threads=1,
        workers=1,
        eval_samples=2,
        map_train_scenes=1,
        map_val_scenes=1,
        map_predictor_model={"max_agents": 4},
        map_predictor_train={"epochs": 1},
        structure=GridSpec(("correlated",), (10.0,), (1.0,), 2, 1.5),
        hidden=True,
    ),
}


def get_preset(name: str) -> Preset:
    """The preset `name`; an unknown name raises `ConfigError` listing the public ones."""
    if name not in PRESETS:
        public = ", ".join(n for n, p in PRESETS.items() if not p.hidden)
        raise ConfigError(f"unknown preset {name!r}; choose one of {public}")
    return PRESETS[name]


def public_presets() -> list[str]:
    return [n for n, p in PRESETS.items() if not p.hidden]


__all__ = [
    "HEADS",
    "MAP_MATTERS_VARIANTS",
    "MAP_PATCH",
    "NO_MAP",
    "OBSERVATION_SOURCES",
    "PREDICTION_VARIANTS",
    "PREDICTOR_CONFIGS",
    "PRESETS",
    "TABLE2_VARIANTS",
    "Preset",
    "get_preset",
    "public_presets",
]
