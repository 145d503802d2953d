"""A per-process cache of road builds, so that episodes sharing a road seed build it once.

Procedural and SUMO roads take a netconvert run (about a second); a paired comparison runs
every variant of an episode on the same road, and tests reuse one road across many resets.
Builds are keyed by (source name, resolved params, the sha256 of every file the source reads,
seed): a road depends on nothing else, so a cached build is exactly what a fresh one would
be, and a network file edited between two resets is read again. Their files live in one temporary
directory per process, removed at exit; the least recently used build beyond `CAPACITY` is
dropped with its files (a running SUMO has already read its network).
"""

from __future__ import annotations

import atexit
import json
import shutil
import tempfile
from collections import OrderedDict
from pathlib import Path

import numpy as np

from simbench.config import to_dict
from simbench.data.shard import file_sha256
from simbench.roads.source import RoadBuild, RoadSource

CAPACITY = 4

_builds: OrderedDict[str, tuple[RoadBuild, Path]] = OrderedDict()
_root: Path | None = None


def _workdir() -> Path:
    global _root
    if _root is None or not _root.is_dir():
        _root = Path(tempfile.mkdtemp(prefix="simbench-env-roads-"))
        atexit.register(shutil.rmtree, _root, True)
    return _root


def cached_build(source: RoadSource, seed: int) -> RoadBuild:
    """`source.build(workdir, default_rng(seed))`, memoised per process."""
    files = {k: file_sha256(v) for k, v in sorted(source.input_files().items())}
    key = json.dumps([source.name, to_dict(source.config), files, int(seed)], sort_keys=True)
    hit = _builds.get(key)
    if hit is not None:
        _builds.move_to_end(key)
        return hit[0]
    workdir = Path(tempfile.mkdtemp(prefix="road-", dir=_workdir()))
    try:
        build = source.build(workdir, np.random.default_rng(seed))
    except BaseException:
        shutil.rmtree(workdir, ignore_errors=True)
        raise
    _builds[key] = (build, workdir)
    while len(_builds) > CAPACITY:
        _, (_, old) = _builds.popitem(last=False)
        shutil.rmtree(old, ignore_errors=True)
    return build


__all__ = ["CAPACITY", "cached_build"]
