"""The dataset manifest (`manifest.json`): schema version, the fully resolved config, the root
seed, counts per shard and in total, and a sha256 per shard. It is written last, so a
directory with a manifest holds a complete dataset."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from simbench import __version__
from simbench.config import first_difference
from simbench.data.keyframe import Keyframe
from simbench.errors import DataError
from simbench.io import atomic_write_json
from simbench.io import read_json as read_json_value
from simbench.sumo_install import sumo_version

SCHEMA_VERSION = 1
MANIFEST_NAME = "manifest.json"
COUNT_KEYS = ("scenes", "keyframes", "gt_elements", "observed", "false_positives", "agents")
# Every key a manifest and its shard records may hold: an unknown one is a hand edit or the
# manifest of a newer simbench, whose meaning this version cannot know.
MANIFEST_KEYS = frozenset(
    {
        "schema_version",
        "simbench_version",
        "sumo_version",
        "root_seed",
        "config",
        "inputs",
        "totals",
        "shards",
    }
)
RECORD_KEYS = frozenset({"index", "file", "scenes", "sha256", "bytes", "counts"})


def shard_name(index: int) -> str:
    return f"shard-{index:05d}.npz"


def keyframe_counts(keyframes: Sequence[Keyframe], scenes: int) -> dict[str, int]:
    """The `COUNT_KEYS` totals of a shard's keyframes."""
    return {
        "scenes": scenes,
        "keyframes": len(keyframes),
        "gt_elements": sum(len(kf.gt_classes) for kf in keyframes),
        "observed": sum(len(kf.obs_classes) for kf in keyframes),
        "false_positives": int(sum(np.count_nonzero(kf.obs_false_positive) for kf in keyframes)),
        "agents": sum(len(kf.agents_type) for kf in keyframes),
    }


@dataclass(frozen=True)
class ShardRecord:
    """One shard: its file name (relative to the dataset root), scenes [start, stop),
    sha256 hex digest, size in bytes and `COUNT_KEYS` counts."""

    index: int
    file: str
    scenes: tuple[int, int]
    sha256: str
    bytes: int
    counts: dict[str, int]

    def to_json(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "file": self.file,
            "scenes": list(self.scenes),
            "sha256": self.sha256,
            "bytes": self.bytes,
            "counts": dict(self.counts),
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> ShardRecord:
        try:
            return cls(
                index=int(d["index"]),
                file=str(d["file"]),
                scenes=(int(d["scenes"][0]), int(d["scenes"][1])),
                sha256=str(d["sha256"]),
                bytes=int(d["bytes"]),
                counts={k: int(d["counts"][k]) for k in COUNT_KEYS},
            )
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise DataError(f"malformed shard record {d!r}: {exc}") from None


def fingerprint(
    config: dict[str, Any], root_seed: int, inputs: dict[str, str] | None = None
) -> dict[str, Any]:
    """What makes two datasets the same: equal fingerprints give byte-identical shards.

    inputs: sha256 of the files the config reads (e.g. {"road.sumo.net_file": digest}), kept
    under "inputs" when there are any, so that a changed file is a different dataset.
    sumo_version: the SUMO that builds the networks and runs the traffic
    (`simbench.sumo_install.sumo_version`), when one is installed.
    """
    fp = {
        "schema_version": SCHEMA_VERSION,
        "simbench_version": __version__,
        "root_seed": root_seed,
        "config": config,
    }
    sumo = sumo_version()
    if sumo is not None:
        fp["sumo_version"] = sumo
    if inputs:
        fp["inputs"] = dict(sorted(inputs.items()))
    return fp


def fingerprint_difference(old: dict[str, Any], new: dict[str, Any]) -> str | None:
    """The first differing fingerprint key (versions and seed before the config and the
    input files' digests), or None. An input file recorded with the same sha256 on both
    sides is the same input wherever it lies: its path is not compared (a dataset moved with
    its scenario and network, or recorded by an older simbench with an absolute path).

    A `sumo_version` counts only where `old` records one: a dataset (or journal) written
    before it was recorded keeps matching, as it did, and one made with another SUMO does not.
    """
    old, new = _same_inputs_same_paths(old, new)
    keys = ("schema_version", "simbench_version", "sumo_version", "root_seed", "config", "inputs")
    for key in keys:
        if key == "sumo_version" and key not in old:
            continue
        diff = first_difference(old.get(key), new.get(key), key)
        if diff is not None:
            return diff
    return None


def _same_inputs_same_paths(
    old: dict[str, Any], new: dict[str, Any]
) -> tuple[dict[str, Any], dict[str, Any]]:
    """`old` and `new` without the path params ("road.<source>.<param>" of `inputs`) whose
    recorded sha256 is the same on both sides."""
    old_inputs, new_inputs = old.get("inputs"), new.get("inputs")
    if not isinstance(old_inputs, dict) or not isinstance(new_inputs, dict):
        return old, new
    same = [k for k, v in new_inputs.items() if old_inputs.get(k) == v]

    def strip(fp: dict[str, Any]) -> dict[str, Any]:
        config = fp.get("config")
        road = config.get("road") if isinstance(config, dict) else None
        params = road.get("params") if isinstance(road, dict) else None
        if not isinstance(params, dict):
            return fp
        kept = {k: v for k, v in params.items() if f"road.{road.get('source')}.{k}" not in same}
        return {**fp, "config": {**config, "road": {**road, "params": kept}}}

    return (strip(old), strip(new)) if same else (old, new)


def build_manifest(
    config: dict[str, Any],
    root_seed: int,
    shards: Sequence[ShardRecord],
    inputs: dict[str, str] | None = None,
) -> dict[str, Any]:
    totals = {k: sum(s.counts[k] for s in shards) for k in COUNT_KEYS}
    totals["shards"] = len(shards)
    return {
        **fingerprint(config, root_seed, inputs),
        "totals": totals,
        "shards": [s.to_json() for s in sorted(shards, key=lambda s: s.index)],
    }


def write_manifest(root: Path, manifest: dict[str, Any]) -> None:
    atomic_write_json(root / MANIFEST_NAME, manifest)
    (root / MANIFEST_NAME).chmod(0o644)  # atomic_write_json's temp file is 0600


def read_json(path: Path, what: str) -> dict[str, Any]:
    """The JSON object in `path` (`simbench.io.read_json`, which also refuses nesting too deep
    to decode); anything else raises `DataError`."""
    data = read_json_value(path, what)
    if not isinstance(data, dict):
        raise DataError(f"{what} {path} is not a JSON object")
    return data


def load_manifest(root: str | Path) -> dict[str, Any]:
    """Read and check `root/manifest.json`; raises `DataError` if missing or incompatible."""
    path = Path(root) / MANIFEST_NAME
    if not Path(root).is_dir():
        raise DataError(f"dataset directory not found: {root}")
    if not path.is_file():
        raise DataError(f"{root} is not a complete simbench dataset (no {MANIFEST_NAME})")
    manifest = read_json(path, "manifest")
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        raise DataError(
            f"dataset {root} has schema version {version}; this simbench reads {SCHEMA_VERSION}"
        )
    for key in ("config", "root_seed", "shards", "totals"):
        if key not in manifest:
            raise DataError(f"manifest {path} lacks {key!r}")
    check_manifest(manifest, path)
    return manifest


def check_manifest(manifest: dict[str, Any], path: Path) -> None:
    """The manifest's content: types, non-negative counts, shards that tile the scenes, and
    totals equal to the sum over the shards. A hand-edited or damaged manifest that is still
    valid JSON raises `DataError` here instead of misreading the data later."""
    unknown = sorted(set(manifest) - MANIFEST_KEYS)
    if unknown:
        raise DataError(
            f"manifest {path} has an unknown key {unknown[0]!r}; allowed: "
            f"{', '.join(sorted(MANIFEST_KEYS))}"
        )
    config, seed, shards, totals = (
        manifest[k] for k in ("config", "root_seed", "shards", "totals")
    )
    patch = config.get("patch") if isinstance(config, dict) else None
    if not isinstance(patch, dict) or not isinstance(patch.get("bev"), dict):
        raise DataError(f"manifest {path}: 'config' lacks the patch table (patch.bev)")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise DataError(f"manifest {path}: root_seed must be an integer >= 0, got {seed!r}")
    if not isinstance(shards, list) or not isinstance(totals, dict):
        raise DataError(f"manifest {path}: 'shards' must be a list and 'totals' an object")
    records = []
    for d in shards:
        if not isinstance(d, dict):
            raise DataError(f"manifest {path}: shard record {d!r} is not an object")
        counts = d.get("counts")
        extra = sorted(set(d) - RECORD_KEYS)
        extra += sorted(set(counts) - set(COUNT_KEYS)) if isinstance(counts, dict) else []
        if extra:
            raise DataError(f"manifest {path}: shard record has an unknown key {extra[0]!r}")
        records.append(ShardRecord.from_json(d))
    scene = 0
    for i, rec in enumerate(sorted(records, key=lambda r: r.index)):
        bad = [k for k, v in rec.counts.items() if v < 0]
        if bad or rec.bytes < 0:
            raise DataError(f"manifest {path}: shard {rec.file} has a negative count")
        if rec.index != i or rec.scenes != (scene, scene + rec.counts["scenes"]):
            raise DataError(
                f"manifest {path}: shard {rec.file} (index {rec.index}, scenes {list(rec.scenes)}) "
                "does not continue the shards before it"
            )
        if Path(rec.file).name != rec.file:
            raise DataError(f"manifest {path}: shard file {rec.file!r} is not a plain file name")
        scene = rec.scenes[1]
    expected = {k: sum(r.counts[k] for r in records) for k in COUNT_KEYS}
    expected["shards"] = len(records)
    extra = sorted(set(totals) - set(expected))
    if extra:
        raise DataError(f"manifest {path}: totals has an unknown key {extra[0]!r}")
    for key, value in expected.items():
        got = totals.get(key)
        if got != value or isinstance(got, bool):
            raise DataError(f"manifest {path}: totals.{key} is {got!r} but the shards hold {value}")


def shard_records(manifest: dict[str, Any]) -> list[ShardRecord]:
    return [ShardRecord.from_json(d) for d in manifest["shards"]]
