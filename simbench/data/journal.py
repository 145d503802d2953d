"""The progress journal of an unfinished `generate` run (`progress.jsonl`).

Line 1 is the dataset fingerprint (see `manifest.fingerprint`); every further line records one
finished shard (a `ShardRecord`). Lines are appended and fsynced after the shard file was
renamed into place, so a record never names a shard that is not complete on disk. A torn last
line (the process died mid-write) is dropped on open, and so is a damaged record line anywhere
else: its shard is simply made again (the same bytes, as generation is deterministic); the file
format is `simbench.journal.JsonlJournal`'s.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from simbench.data.manifest import ShardRecord, fingerprint_difference
from simbench.errors import DataError
from simbench.journal import JsonlJournal

JOURNAL_NAME = "progress.jsonl"


class Journal:
    """Append-only record of the shards finished so far for one dataset fingerprint."""

    def __init__(self, file: JsonlJournal, records: dict[int, ShardRecord]) -> None:
        self.file = file
        self.path = file.path
        self.records = records

    @classmethod
    def open(cls, root: Path, fingerprint: dict[str, Any]) -> Journal:
        """Open `root/progress.jsonl`, creating it for `fingerprint`; a journal written for
        another fingerprint raises `DataError` naming the first differing key."""
        path = root / JOURNAL_NAME
        if not path.exists():
            return cls(JsonlJournal.create(path, fingerprint), {})
        file = JsonlJournal(path)
        header, records = file.read(ShardRecord.from_json, "generation journal")
        diff = fingerprint_difference(header, fingerprint)
        if diff is not None:
            raise DataError(
                f"{root} holds an unfinished dataset made with a different {diff}; "
                "use another --out directory or delete it"
            )
        return cls(file, {rec.index: rec for rec in records})

    def record(self, rec: ShardRecord) -> None:
        """Append `rec` durably."""
        self.file.append(rec.to_json())
        self.records[rec.index] = rec

    def remove(self) -> None:
        self.file.remove()
