"""A bench stage, and what a block of the bench adds its stages with.

`simbench.bench.runner.BenchPlan` holds the stages of one run; a block planned in a module of
its own (Table II(a), `simbench.bench.map_matters`) sees the plan as a `PlanBuilder`, so that
it needs nothing of the runner, which imports it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from simbench.bench.presets import Preset


@dataclass(frozen=True)
class Stage:
    """One unit of work: `run(work)` writes `output` (a path under the out directory) and
    returns a JSON summary. `spec` and the hashes of `deps` decide whether it is done."""

    name: str
    output: str
    spec: dict[str, Any]
    deps: tuple[str, ...]
    run: Callable[[Path], dict[str, Any]]
    resumable: bool = False


class PlanBuilder(Protocol):
    """The part of a `BenchPlan` a block reads and adds stages with.

    preset, seed (the run's), model_seed (the models'), progress (show bars); recipes: model
    name -> the recipe its reference must match; references: model name -> the reference
    found for it.
    """

    preset: Preset
    seed: int
    model_seed: int
    progress: bool
    recipes: dict[str, dict[str, Any]]
    references: dict[str, Path]

    def path(self, stage: str) -> Path:
        """The output of stage `stage` under the out directory."""
        ...

    def add(self, stage: Stage) -> None: ...

    def add_dataset_stage(self, name: str, scenario: Any) -> None:
        """Stage data/<name>: generate `scenario` (a `Scenario`)."""
        ...

    def add_model_stage(self, name: str, stage: str, train: Stage) -> None:
        """Stage `stage` of model `name`: its reference when there is one, else `train`."""
        ...


__all__ = ["PlanBuilder", "Stage"]
