"""`run_bench`: plan the stages of a preset and run the ones not done yet.

Stages (names as in the journal; outputs relative to the out directory):

====================  =========================  =============================================
stage                 output                     reads
====================  =========================  =============================================
data/train            data/train                 (only when a model is trained)
data/val              data/val
data/sweep-l<ℓ>       data/sweep-l<ℓ>
mapper/<head>         models/mapper-<head>       data/train, or the reference checkpoint
maps/<head>/<data>    maps/<head>/<data>         mapper/<head>, data/<data>
predictor/<variant>   models/predictor-<variant> data/train + maps/<head>/train, or reference
eval/mapping          eval/mapping.json          mappers, data/val
eval/prediction       eval/prediction.json       predictors, maps/*/val, data/val
eval/closed_loop      eval/closed_loop.json      predictors (+ mappers in the loop)
eval/sweep            eval/sweep.json            mappers, predictors, maps/*/sweep-*, sweeps
(map matters)         Table II(a)'s stages: `simbench.bench.map_matters`
report                report/                    every eval stage, mappers, data/val
====================  =========================  =============================================
"""

from __future__ import annotations

import shlex
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from simbench.bench import map_matters as mm
from simbench.bench import stages as st
from simbench.bench.journal import StageJournal, locked, spec_hash
from simbench.bench.plan import Stage
from simbench.bench.presets import (
    HEADS,
    NO_MAP,
    PREDICTION_VARIANTS,
    TABLE2_VARIANTS,
    Preset,
    get_preset,
)
from simbench.bench.reference import (
    REFERENCE_ROOT,
    find_reference,
    install_reference,
    missing_reference_error,
    reference_weights_sha,
    write_reference,
)
from simbench.config import to_dict
from simbench.errors import ConfigError, DataError
from simbench.executors import make_executor
from simbench.io import check_writable_dir

DEFAULT_OUT = "out/bench"


@dataclass
class BenchResult:
    """What `run_bench` did: the report, and which stages ran now or were already done."""

    out: Path
    report: dict[str, Any]
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    references: list[Path] = field(default_factory=list)


def _ell(value: float) -> str:
    return f"{value:g}".replace(".", "p")


class BenchPlan:
    """The stages of one bench run, in execution order; see the module docstring."""

    def __init__(
        self,
        preset: Preset,
        out: Path,
        seed: int,
        device: str,
        make_reference: bool,
        reference_root: Path,
        progress: bool,
        executor: str = "local",
    ) -> None:
        self.preset, self.out, self.seed, self.device = preset, out, seed, device
        self.progress = progress
        self.executor = executor  # how data and episodes run; no stage's spec: same results
        self.model_seed = preset.models_seed(seed)
        self.stages: dict[str, Stage] = {}
        self.recipes: dict[str, dict[str, Any]] = {}
        self.references: dict[str, Path] = {}
        self._plan_models(make_reference, reference_root)
        self._plan_data()
        self._plan_exports()
        self._plan_evals()

    # --- helpers ----------------------------------------------------------------------------
    def path(self, stage: str) -> Path:
        return self.out / self.stages[stage].output

    def _add(self, stage: Stage) -> None:
        self.stages[stage.name] = stage

    def _dataset_stage(self, name: str, scenes: int, seed: int, ell: float | None) -> None:
        self.add_dataset_stage(name, st.bench_scenario(self.preset, scenes, seed, ell))

    @property
    def sweep_names(self) -> list[tuple[float, str]]:
        return [(ell, f"sweep-l{_ell(ell)}") for ell in self.preset.sweep_length_scales]

    # --- models -----------------------------------------------------------------------------
    def _plan_models(self, make_reference: bool, reference_root: Path) -> None:
        p = self.preset
        train_scenario = st.bench_scenario(
            p, p.train_scenes, st.derive_seed(self.model_seed, "data/train")
        )
        train_data = st.data_spec(train_scenario)
        for head in HEADS:
            config = st.mapper_config(p, head)
            spec = {"kind": "mapper", "head": head, "config": to_dict(config)}
            self.recipes[f"mapper-{head}"] = {
                **spec,
                "seed": self.model_seed,
                "threads": p.threads,
                "train_data": train_data,
            }
        for variant in TABLE2_VARIANTS:
            config = st.predictor_config(p, variant, self.model_seed)
            maps = variant if variant in ("gt", NO_MAP) else self.recipes[f"mapper-{variant}"]
            self.recipes[f"predictor-{variant}"] = {
                "kind": "predictor",
                "variant": variant,
                "config": to_dict(config),
                "threads": p.threads,
                "train_data": train_data,
                "maps": maps,
            }
        mm.add_recipes(self)
        for name, recipe in self.recipes.items():
            ref = self._find_reference(reference_root, name, recipe, make_reference)
            optional = name == f"predictor-{NO_MAP}"  # newer than some reference sets
            if ref is None and p.reference == "require" and not optional and not make_reference:
                raise missing_reference_error(reference_root, p.name, name)
            if ref is not None:
                self.references[name] = ref
        main_models = [n for n in self.recipes if n not in mm.model_names()]
        if any(name not in self.references for name in main_models):
            self.add_dataset_stage("train", train_scenario)
        for head in HEADS:
            self._model_stage(f"mapper-{head}", f"mapper/{head}", self._train_mapper(head))
        if any(f"predictor-{v}" not in self.references for v in PREDICTION_VARIANTS if v != "gt"):
            for head in HEADS:
                if f"predictor-{head}" not in self.references:
                    self._export_stage(head, "train")
        for variant in TABLE2_VARIANTS:
            self._model_stage(
                f"predictor-{variant}", f"predictor/{variant}", self._train_predictor(variant)
            )
        mm.plan_map_matters(self)

    def _find_reference(
        self, root: Path, name: str, recipe: dict[str, Any], make_reference: bool
    ) -> Path | None:
        """The reference of model `name` matching `recipe`. With `make_reference` a matching
        one is reused (same recipe, same seed: the same weights) and a stale or damaged one
        is retrained instead of refused."""
        try:
            return find_reference(root, self.preset.name, name, recipe)
        except DataError:
            if make_reference:
                return None
            raise

    # --- what other planners (`simbench.bench.map_matters`) add stages with ----------------
    def add(self, stage: Stage) -> None:
        self._add(stage)

    def add_dataset_stage(self, name: str, scenario: Any) -> None:
        """Stage data/<name>: generate `scenario` (a `Scenario`)."""
        workers = self.preset.workers
        self._add(
            Stage(
                name=f"data/{name}",
                output=f"data/{name}",
                spec=st.data_spec(scenario),
                deps=(),
                run=lambda work: st.generate(scenario, work, workers, self.progress, self.executor),
                resumable=True,
            )
        )

    def add_model_stage(self, name: str, stage: str, train: Stage) -> None:
        self._model_stage(name, stage, train)

    def _model_stage(self, name: str, stage: str, train: Stage) -> None:
        ref = self.references.get(name)
        if ref is None:
            self._add(train)
            return
        self._add(
            Stage(
                name=stage,
                output=f"models/{name}",
                spec={
                    "kind": "reference",
                    "recipe_sha256": spec_hash(self.recipes[name]),
                    "weights_sha256": reference_weights_sha(ref),
                },
                deps=(),
                run=lambda work: install_reference(ref, work),
            )
        )

    def _train_mapper(self, head: str) -> Stage:
        recipe = self.recipes[f"mapper-{head}"]
        config = st.mapper_config(self.preset, head)
        return Stage(
            name=f"mapper/{head}",
            output=f"models/mapper-{head}",
            spec={**{k: v for k, v in recipe.items() if k != "train_data"}, "device": self.device},
            deps=("data/train",),
            run=lambda work: st.train_mapper(
                config, self.path("data/train"), work, self.model_seed, self.device, self.progress
            ),
            resumable=True,
        )

    def _train_predictor(self, variant: str) -> Stage:
        recipe = self.recipes[f"predictor-{variant}"]
        config = st.predictor_config(self.preset, variant, self.model_seed)
        builtin = variant in ("gt", NO_MAP)
        deps = ("data/train",) if builtin else ("data/train", f"maps/{variant}/train")

        def run(work: Path) -> dict[str, Any]:
            maps = variant if builtin else self.path(f"maps/{variant}/train")
            return st.train_predictor(config, self.path("data/train"), maps, work, self.progress)

        return Stage(
            name=f"predictor/{variant}",
            output=f"models/predictor-{variant}",
            spec={k: v for k, v in recipe.items() if k not in ("train_data", "maps")},
            deps=deps,
            run=run,
            resumable=True,
        )

    # --- data, exports, evaluations ---------------------------------------------------------
    def _plan_data(self) -> None:
        p = self.preset
        self._dataset_stage("val", p.val_scenes, st.derive_seed(self.seed, "data/val"), None)
        sweep_seed = st.derive_seed(self.seed, "data/sweep")
        for ell, name in self.sweep_names:
            self._dataset_stage(name, p.sweep_scenes, sweep_seed, ell)

    def _export_stage(self, head: str, data: str) -> None:
        name = f"maps/{head}/{data}"
        self._add(
            Stage(
                name=name,
                output=name,
                spec={"kind": "export", "device": self.device},
                deps=(f"mapper/{head}", f"data/{data}"),
                run=lambda work: st.export_maps(
                    self.path(f"mapper/{head}"), self.path(f"data/{data}"), work, self.device
                ),
            )
        )

    def _plan_exports(self) -> None:
        for head in HEADS:
            for data in ["val", *(name for _, name in self.sweep_names)]:
                self._export_stage(head, data)

    def _maps(self, data: str) -> dict[str, Path | str]:
        return {
            v: "gt" if v == "gt" else self.path(f"maps/{v}/{data}") for v in PREDICTION_VARIANTS
        }

    def _plan_evals(self) -> None:
        p = self.preset
        mappers = tuple(f"mapper/{h}" for h in HEADS)
        predictors = tuple(f"predictor/{v}" for v in PREDICTION_VARIANTS)
        val_maps = tuple(f"maps/{h}/val" for h in HEADS)
        common = {"seed": self.seed, "device": self.device, "threads": p.threads}

        def mapping(work: Path) -> dict[str, Any]:
            runs = {h: self.path(f"mapper/{h}") for h in HEADS}
            result = st.evaluate_mappers(
                runs, self.path("data/val"), p.eval_samples, self.seed, self.device
            )
            st.write_json(work, result)
            return {h: r["mAP"] for h, r in result.items()}

        self._add(
            Stage(
                "eval/mapping",
                "eval/mapping.json",
                {"kind": "eval-mapping", "samples": p.eval_samples, **common},
                (*mappers, "data/val"),
                mapping,
            )
        )

        def prediction(work: Path) -> dict[str, Any]:
            runs = {v: self.path(f"predictor/{v}") for v in TABLE2_VARIANTS}
            maps = {**self._maps("val"), NO_MAP: NO_MAP}
            result = st.evaluate_predictors(runs, self.path("data/val"), maps)
            st.write_json(work, result)
            return {v: r["minADE6"]["all"] for v, r in result.items()}

        self._add(
            Stage(
                "eval/prediction",
                "eval/prediction.json",
                {"kind": "eval-prediction", **common},
                (*predictors, f"predictor/{NO_MAP}", *val_maps, "data/val"),
                prediction,
            )
        )

        def sweep(work: Path) -> dict[str, Any]:
            mrun = {h: self.path(f"mapper/{h}") for h in HEADS}
            prun = {v: self.path(f"predictor/{v}") for v in PREDICTION_VARIANTS}
            rows = []
            for ell, name in self.sweep_names:
                data = self.path(f"data/{name}")
                rows.append(
                    {
                        "length_scale": ell,
                        "mapping": st.evaluate_mappers(
                            mrun, data, p.eval_samples, self.seed, self.device
                        ),
                        "prediction": st.evaluate_predictors(prun, data, self._maps(name)),
                    }
                )
            st.write_json(work, rows)
            return {"length_scales": [r["length_scale"] for r in rows]}

        sweep_deps = [
            *mappers,
            *predictors,
            *(f"data/{n}" for _, n in self.sweep_names),
            *(f"maps/{h}/{n}" for h in HEADS for _, n in self.sweep_names),
        ]
        self._add(
            Stage(
                "eval/sweep",
                "eval/sweep.json",
                {"kind": "eval-sweep", "samples": p.eval_samples, **common},
                tuple(sweep_deps),
                sweep,
            )
        )
        self._plan_closed_loop(common)
        self._plan_structure()
        self._plan_report()

    def _plan_closed_loop(self, common: dict[str, Any]) -> None:
        from simbench.bench import closed_loop as cl

        p = self.preset
        rank = st.predictor_config(p, "lrpd", self.model_seed).model.map_rank
        predictors = {v: self.path(f"predictor/{v}") for v in PREDICTION_VARIANTS}
        mappers = {h: self.path(f"mapper/{h}") for h in HEADS}
        seed = st.derive_seed(self.seed, "closed_loop")
        # Paths are covered by the deps' hashes; the spec keeps only what they do not fix.
        spec = {
            "kind": "eval-closed-loop",
            "env": cl.shared_env_config(p, rank),
            "variants": {v: cl.map_source(p, v, Path(f"mapper-{v}")) for v in PREDICTION_VARIANTS},
            "episodes": p.episodes,
            "sweep_episodes": p.sweep_episodes,
            "length_scales": list(p.sweep_length_scales),
            "planner": p.planner,
            "rollout_seed": seed,
            **common,
        }
        deps = [f"predictor/{v}" for v in PREDICTION_VARIANTS]
        if p.loop_map == "mapper":
            deps += [f"mapper/{h}" for h in HEADS]

        def run(work: Path) -> dict[str, Any]:
            result = cl.evaluate_closed_loop(
                p, predictors, mappers, rank, seed, self.progress, self.executor
            )
            st.write_json(work, result)
            return {v: r["score"] for v, r in result["variants"].items()}

        self._add(Stage("eval/closed_loop", "eval/closed_loop.json", spec, tuple(deps), run))

    def _plan_structure(self) -> None:
        from dataclasses import replace

        from simbench.bench import structure
        from simbench.scenario import load_scenario

        p = self.preset
        grid = replace(p.structure, seed=st.derive_seed(self.seed, "structure"))

        def env(scenario: str) -> dict[str, Any] | None:
            if p.num_blocks is None:
                return None
            road = load_scenario(scenario).road
            params = {**road.params, "num_blocks": p.num_blocks}
            return {"road_source": road.source, "road_params": params}

        def run(work: Path) -> dict[str, Any]:
            log = (lambda msg: print(msg, file=sys.stderr)) if self.progress else None
            result = structure.run_grid(grid, p.workers, self.executor, env, log)
            st.write_json(work, result)
            return {"cells": len(result["cells"])}

        spec = {
            "kind": "eval-structure",
            "grid": to_dict(grid),
            "env": {sc: env(sc) for sc in grid.scenarios},
        }
        self._add(Stage("eval/structure", "eval/structure.json", spec, (), run))

    def _plan_report(self) -> None:
        from simbench.bench import report as rp
        from simbench.bench.report_files import write_report

        p = self.preset

        def run(work: Path) -> dict[str, Any]:
            report = write_report(
                work,
                preset=p,
                seed=self.seed,
                model_seed=self.model_seed,
                evals={k: self.path(f"eval/{k}") for k in rp.EVALS},
                mappers={h: self.path(f"mapper/{h}") for h in HEADS},
                val=self.path("data/val"),
                references=sorted(self.references),
            )
            return {"mapping": {h: r["mAP"] for h, r in report["mapping"].items()}}

        self._add(
            Stage(
                "report",
                "report",
                {
                    "kind": "report",
                    "version": rp.REPORT_VERSION,
                    "references": sorted(self.references),
                },
                (*(f"eval/{k}" for k in rp.EVALS), *(f"mapper/{h}" for h in HEADS), "data/val"),
                run,
            )
        )

    # --- execution --------------------------------------------------------------------------
    def digests(self) -> dict[str, str]:
        out: dict[str, str] = {}
        for name, stage in self.stages.items():
            out[name] = spec_hash({"spec": stage.spec, "deps": {d: out[d] for d in stage.deps}})
        return out


def run_bench(
    preset: str,
    out: str | Path = DEFAULT_OUT,
    seed: int = 0,
    *,
    make_reference: bool = False,
    reference_root: str | Path = REFERENCE_ROOT,
    device: str = "cpu",
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    executor: str = "local",
    stop_after: str | None = None,
) -> BenchResult:
    """Run (or resume) the bench of `preset` in `out` with root `seed`; returns the report.

    make_reference: train every model whose reference is missing or stale (one whose recipe
    matches is reused: the same recipe and seed give the same weights) and write them all to
    `reference_root/<preset>/` with model cards. device: torch device of the mappers.
    executor: "local" or "ray" (``$RAY_ADDRESS``, else a local Ray instance) for dataset
    generation and closed-loop episodes, `simbench.executors`; the results do not depend on it.
    stop_after: the name of a stage (as in the module docstring, e.g. "mapper/det"): run the
    plan up to and including it, then return with an empty report (a later run resumes).
    Raises `SimbenchError` for an unknown preset, an unwritable or foreign out directory, a
    journal of another preset or seed, and a missing (where required) or mismatched reference.
    """
    import torch

    p = get_preset(preset)
    if seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {seed}")
    log = log or (lambda msg: print(msg, file=sys.stderr))
    device = st.check_device(device)
    make_executor(executor, p.workers)  # an unknown name or a missing Ray fails here, first
    out = Path(out)
    reference_root = Path(reference_root)
    if make_reference:  # the references are written last: a read-only root fails first
        check_writable_dir(reference_root / p.name, "reference directory")
    # Planning checks the reference checkpoints before anything touches the disk.
    plan = BenchPlan(p, out, int(seed), device, make_reference, reference_root, progress, executor)
    if stop_after is not None and stop_after not in plan.stages:
        raise ConfigError(
            f"--stop-after {stop_after!r} is no stage of preset {p.name!r}; its stages: "
            f"{', '.join(plan.stages)}"
        )
    if stop_after is not None and make_reference:
        raise ConfigError("--stop-after and --make-reference exclude each other")
    with locked(out):
        journal = StageJournal.open(out, {"preset": p.name, "seed": int(seed)})
        result = BenchResult(out=out, report={})
        threads = torch.get_num_threads()
        torch.set_num_threads(p.threads)
        try:
            _run_stages(plan, journal, result, log, stop_after)
            if make_reference:
                result.references = _write_references(plan, reference_root, seed)
        finally:
            torch.set_num_threads(threads)
    if stop_after is not None:
        return result
    from simbench.bench.report import load_report

    result.report = load_report(plan.path("report"))
    return result


def _run_stages(
    plan: BenchPlan,
    journal: StageJournal,
    result: BenchResult,
    log: Callable[[str], None],
    stop_after: str | None = None,
) -> None:
    """Run every stage of `plan` that the journal does not record as done, in order, up to
    and including `stop_after` (all of them when None)."""
    digests = plan.digests()
    for name, stage in plan.stages.items():
        digest = digests[name]
        if journal.is_done(name, digest, stage.output):
            result.skipped.append(name)
        else:
            _run_stage(name, stage, digest, journal, result, log)
        if name == stop_after:
            break
    journal.tidy()


def _run_stage(
    name: str,
    stage: Stage,
    digest: str,
    journal: StageJournal,
    result: BenchResult,
    log: Callable[[str], None],
) -> None:
    log(f"bench: {name} ...")
    work = journal.begin(name, digest, stage.resumable)
    tic = time.perf_counter()
    summary = stage.run(work)
    summary["seconds"] = round(time.perf_counter() - tic, 1)
    journal.finish(name, digest, stage.output, summary)
    result.ran.append(name)


def _write_references(plan: BenchPlan, root: Path, seed: int) -> list[Path]:
    from simbench.bench.report import model_metrics

    p = plan.preset
    command = f"simbench bench --preset {p.name} --seed {seed} --make-reference"
    if plan.device != "cpu":
        command += f" --device {shlex.quote(plan.device)}"
    if root != REFERENCE_ROOT:
        command += f" --reference-dir {shlex.quote(str(root))}"
    metrics = model_metrics(plan.out / "eval")
    frames = metrics.pop("frames")
    validation = f"bench seed {seed}, {p.val_scenes} scenes, {frames} keyframes"
    written = []
    for name, recipe in plan.recipes.items():
        kind, what = name.split("-", 1)
        run = plan.path(f"{kind}/{what}")
        description = (
            f"The `{what}` uncertainty head of the MapTR-style mapper."
            if kind == "mapper"
            else f"The HiVT-style predictor trained on `{what}` maps."
        )
        written.append(
            write_reference(
                root, p.name, name, run, recipe, metrics[name], command, description, validation
            )
        )
    return written


__all__ = ["DEFAULT_OUT", "BenchPlan", "BenchResult", "Stage", "run_bench"]
