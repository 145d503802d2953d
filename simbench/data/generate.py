"""`generate_dataset`: a scenario → sharded keyframes + `manifest.json`, resumable and parallel.

Work is split into shards of `dataset.scenes_per_shard` consecutive scenes. Each shard is
made by one task of a `simbench.executors` executor (a pool process or a Ray task; libsumo is
per-process, so a worker runs one scene at a time), written atomically, then recorded in the
progress journal. A rerun after a crash or a kill skips the shards whose file matches the
checksum in the journal and makes the rest; the manifest is written last. Because every scene
seeds itself from (root seed, scene index), the bytes of every shard and of the manifest do
not depend on the number of workers, on the executor or on interruptions.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from simbench.config import replace
from simbench.data.journal import JOURNAL_NAME, Journal
from simbench.data.manifest import (
    MANIFEST_NAME,
    ShardRecord,
    build_manifest,
    fingerprint,
    fingerprint_difference,
    keyframe_counts,
    load_manifest,
    shard_name,
    shard_records,
    write_manifest,
)
from simbench.data.pipeline import ScenePipeline
from simbench.data.shard import file_sha256, write_shard
from simbench.errors import ConfigError, DataError
from simbench.executors import ExecutorError, make_executor
from simbench.io import exclusive_dir, writable_dir
from simbench.scenario import Scenario


@dataclass(frozen=True)
class ShardJob:
    """Scenes [start, stop) of `scenario` into shard `index` under `out`."""

    scenario: Scenario
    index: int
    start: int
    stop: int
    out: str
    inputs: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class GenerateReport:
    """What a `generate_dataset` call did: shards written now and reused from before."""

    root: Path
    manifest: dict[str, Any]
    written: int
    reused: int


def with_overrides(
    scenario: Scenario, scenes: int | None = None, seed: int | None = None
) -> Scenario:
    """`scenario` with `dataset.scenes` and the root seed replaced where given."""
    if scenes is not None:
        if scenes <= 0:
            raise ConfigError(f"--scenes must be a positive number of scenes, got {scenes}")
        scenario = replace(scenario, dataset=replace(scenario.dataset, scenes=scenes))
    if seed is not None:
        scenario = replace(scenario, seed=seed)
    return scenario


def plan_shards(
    scenario: Scenario, out: Path, inputs: dict[str, str] | None = None
) -> list[ShardJob]:
    """The shard jobs; `inputs` are the input files' digests that each job checks first."""
    n, per = scenario.dataset.scenes, scenario.dataset.scenes_per_shard
    return [
        ShardJob(scenario, j, start, min(start + per, n), str(out), dict(inputs or {}))
        for j, start in enumerate(range(0, n, per))
    ]


def run_shard_job(job: ShardJob) -> ShardRecord:
    """Make, write and checksum one shard (runs in a worker, a Ray task or inline)."""
    pipeline = ScenePipeline(job.scenario)
    if job.inputs:
        # A file changed since the dataset began: its scenes would mix two networks.
        now = pipeline.input_digests()
        changed = sorted(k for k in job.inputs if now.get(k) != job.inputs[k])
        if changed:
            raise DataError(
                f"{changed[0]} changed while the dataset was generated (sha256 "
                f"{job.inputs[changed[0]][:12]}... -> {now.get(changed[0], '?')[:12]}...): "
                "its scenes would mix two networks; use another --out directory or delete it"
            )
    seed = job.scenario.seed
    keyframes = [kf for i in range(job.start, job.stop) for kf in pipeline.scene_keyframes(i, seed)]
    name = shard_name(job.index)
    path = Path(job.out) / name
    digest = write_shard(path, keyframes)
    return ShardRecord(
        index=job.index,
        file=name,
        scenes=(job.start, job.stop),
        sha256=digest,
        bytes=path.stat().st_size,
        counts=keyframe_counts(keyframes, job.stop - job.start),
    )


def generate_dataset(
    scenario: Scenario,
    out: str | Path,
    *,
    workers: int = 1,
    plugins: Sequence[str] = (),
    progress: bool = True,
    executor: str = "local",
    ray_address: str | None = None,
    scenario_dir: str | Path | None = None,
) -> GenerateReport:
    """Generate (or finish) the dataset of `scenario` in directory `out`.

    scenario: fully resolved, including `dataset.scenes` and the root `seed`.
    workers: shards made at once; 1 with the local executor runs inline. plugins: modules
        imported first in every process, for road sources, traffic backends or noise kernels
        registered outside simbench.
    progress: a tqdm bar on stderr.
    executor: "local" (process pool) or "ray" (Ray tasks; `ray_address` or ``$RAY_ADDRESS``,
        else a local Ray instance), see `simbench.executors`. The bytes do not depend on it.
    scenario_dir: the scenario file's directory: the road's input files are recorded in the
        manifest's config relative to it (and by sha256), so that a dataset moved with its
        scenario and network resumes.
    Raises `InputFileError` if `out` cannot be written and `DataError` if it holds a dataset
    (complete or not) made from a different configuration or a worker died.
    """
    if workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    runner = make_executor(
        executor,
        workers,
        initializer=import_plugins,
        initargs=(tuple(plugins),),
        address=ray_address,
    )
    import_plugins(plugins)
    pipeline = ScenePipeline(scenario)  # validates the whole scenario before touching disk
    inputs = pipeline.input_digests()
    relative_to = None if scenario_dir is None else Path(scenario_dir)
    fp = fingerprint(pipeline.resolved_config(relative_to), scenario.seed, inputs)
    existed = Path(out).exists()
    root = _prepare_dir(Path(out))
    with exclusive_dir(root, f"another `simbench generate` is writing to {root}"):
        _remove_stale_temp_files(root)
        previous = _previous_records(root, fp)
        journal = Journal.open(root, fp)
        previous.update(journal.records)
        jobs = plan_shards(scenario, root.resolve(), inputs)  # absolute: workers may run elsewhere
        done: dict[int, ShardRecord] = {}
        for job in jobs:
            rec = previous.get(job.index)
            if rec is not None and _is_intact(root, rec, job):
                done[job.index] = rec
        pending = [job for job in jobs if job.index not in done]
        bar = tqdm(
            total=scenario.dataset.scenes,
            initial=sum(r.counts["scenes"] for r in done.values()),
            unit="scene",
            desc="generate",
            file=sys.stderr,
            disable=not progress,
        )
        try:
            with bar:
                try:
                    # Journaled as each shard lands, so a rerun after a kill keeps it.
                    for _, rec in runner.as_completed(run_shard_job, pending):
                        journal.record(rec)
                        done[rec.index] = rec
                        bar.update(rec.counts["scenes"])
                except ExecutorError as exc:
                    raise DataError(f"{exc}; rerun the same command to resume") from None
        except BaseException:
            if not done:  # nothing made, now or before: leave no journal (or new folder)
                journal.remove()
                if not existed and not any(root.iterdir()):
                    root.rmdir()
            raise
        records = [done[j.index] for j in jobs]
        manifest = build_manifest(fp["config"], scenario.seed, records, inputs)
        write_manifest(root, manifest)
        journal.remove()
    return GenerateReport(root, manifest, written=len(pending), reused=len(jobs) - len(pending))


def import_plugins(plugins: Sequence[str]) -> None:
    """Import each module of `plugins` (absolute dotted names, e.g. ``mypkg.sources``)."""
    for name in plugins:
        parts = name.split(".")
        if not name or not all(part.isidentifier() for part in parts):
            raise ConfigError(
                f"--plugin {name!r} is not a module name; give an absolute dotted name such as "
                "mypackage.sources"
            )
        try:
            importlib.import_module(name)
        except ImportError as exc:
            raise ConfigError(f"cannot import plugin module {name!r}: {exc}") from None


def _prepare_dir(root: Path) -> Path:
    writable_dir(root)
    ours = {MANIFEST_NAME, JOURNAL_NAME}
    entries = [p.name for p in root.iterdir()]
    if entries and not ours & set(entries):
        raise DataError(f"output directory {root} is not empty and holds no simbench dataset")
    return root


def _remove_stale_temp_files(root: Path) -> None:
    # Temp files of atomic writes that a killed run left behind; never visible as shards.
    for p in root.glob(".*.tmp"):
        p.unlink(missing_ok=True)


def _previous_records(root: Path, fp: dict[str, Any]) -> dict[int, ShardRecord]:
    """Shard records of a complete dataset already in `root` with the same fingerprint."""
    if not (root / MANIFEST_NAME).exists():
        return {}
    manifest = load_manifest(root)
    diff = fingerprint_difference(manifest, fp)
    if diff is not None:
        what = f"{diff} (the file's sha256)" if diff.startswith("inputs.") else diff
        raise DataError(
            f"{root} holds a dataset made with a different {what}; "
            "use another --out directory or delete it"
        )
    return {rec.index: rec for rec in shard_records(manifest)}


def _is_intact(root: Path, rec: ShardRecord, job: ShardJob) -> bool:
    path = root / rec.file
    return (
        rec.file == shard_name(job.index)
        and rec.scenes == (job.start, job.stop)
        and path.is_file()
        and path.stat().st_size == rec.bytes
        and file_sha256(path) == rec.sha256
    )


__all__ = ["GenerateReport", "generate_dataset", "plan_shards", "with_overrides"]
