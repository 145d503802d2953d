"""The per-episode journal of a `simbench rollout --out FILE` run (``FILE.progress.jsonl``).

Line 1 is the run's fingerprint: everything that decides an episode's result (env id, the shared
and per-variant env configs, the planner and its config, the root seed, simbench's version), not
the number of episodes, since episode i does not depend on it. Every further line holds the rows
of one finished episode (all its variants), appended and fsynced as soon as the episode is done,
in whatever order episodes finish. A rerun with the same fingerprint runs only the episodes not
in the journal, so a killed run (or a run that lost a worker) resumes where it stopped, and
asking for more episodes extends a finished one; the results are those of an uninterrupted run,
as every episode takes its seeds from its index. A torn or damaged line is dropped (that episode
runs again); a journal of another run is an error naming the first differing key. The journal is
removed once the results file is written.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from simbench import __version__
from simbench.config import first_difference
from simbench.errors import ConfigError
from simbench.journal import JsonlJournal
from simbench.planning.config import DEFAULT_PLANNER

JOURNAL_SUFFIX = ".progress.jsonl"


def input_digests(spec: Any) -> dict[str, str]:
    """sha256 of every file a variant's road reads (a SUMO .net.xml): {path: digest}. A
    rollout resumed after the network file changed must not mix two networks."""
    from simbench.data.shard import file_sha256
    from simbench.roads.source import make_road_source
    from simbench.scenario import load_scenario

    out = {}
    for _, changes in spec.variants:
        cfg = {**spec.env_config, **changes}
        scenario = load_scenario(cfg.get("scenario", "correlated"))
        if cfg.get("road_source"):
            source = make_road_source(cfg["road_source"], cfg.get("road_params") or {})
        else:
            source = make_road_source(scenario.road.source, scenario.road.params)
        for path in source.input_files().values():
            out[str(Path(path).resolve())] = file_sha256(path)
    return out


def rollout_fingerprint(spec: Any) -> dict[str, Any]:
    """What makes episode i of two runs the same (a `RolloutSpec`, less its episode count,
    plus the digests of the network files it reads)."""
    fingerprint = {
        "simbench_version": __version__,
        "env_id": spec.env_id,
        "env_config": spec.env_config,
        "variants": [list(v) for v in spec.variants],
        "planner": spec.planner,
        "seed": spec.seed,
    }
    if spec.planner_name != DEFAULT_PLANNER:  # journals of the built-in one keep their fingerprint
        fingerprint["planner_name"] = spec.planner_name
    inputs = input_digests(spec)
    if inputs:  # built-in roads read no file: their journals keep their fingerprint
        fingerprint["inputs"] = inputs
    return json.loads(json.dumps(fingerprint, sort_keys=True, default=str))


class RolloutJournal:
    """Append-only record of the finished episodes of one rollout fingerprint."""

    def __init__(self, file: JsonlJournal, done: dict[int, list[dict[str, Any]]]) -> None:
        self.file = file
        self.path = file.path
        self.done = done

    @classmethod
    def open(cls, path: str | Path, fingerprint: dict[str, Any]) -> RolloutJournal:
        path = Path(path)
        if not path.exists():
            return cls(JsonlJournal.create(path, fingerprint), {})
        file = JsonlJournal(path)
        header, entries = file.read(_episode, "rollout journal", ConfigError)
        diff = first_difference(header, fingerprint)
        if diff is not None:
            raise ConfigError(
                f"{path} is the journal of a rollout with a different {diff}; delete it or "
                "choose another --out"
            )
        return cls(file, dict(entries))

    def record(self, episode: int, rows: list[dict[str, Any]]) -> None:
        """Append episode `episode`'s rows durably."""
        self.file.append({"episode": episode, "rows": rows})
        self.done[episode] = rows

    def remove(self) -> None:
        self.file.remove()


def _episode(entry: Any) -> tuple[int, list[dict[str, Any]]]:
    """(episode, rows) of one journal line; a `TypeError` when the rows are not objects."""
    episode, rows = int(entry["episode"]), entry["rows"]
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise TypeError("rows")
    return episode, rows


def journal_path(out: str | Path) -> Path:
    out = Path(out)
    return out.with_name(out.name + JOURNAL_SUFFIX)


__all__ = ["JOURNAL_SUFFIX", "RolloutJournal", "journal_path", "rollout_fingerprint"]
