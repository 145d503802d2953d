"""The progress journal of an unfinished `generate` run (`progress.jsonl`).

Line 1 is the dataset fingerprint (see `manifest.fingerprint`); every further line records one
finished shard (a `ShardRecord`). Lines are appended and fsynced after the shard file was
renamed into place, so a record never names a shard that is not complete on disk. A torn last
line (the process died mid-write) is dropped on open, and so is a damaged record line anywhere
else: its shard is simply made again (the same bytes, as generation is deterministic).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from simbench.data.manifest import ShardRecord, fingerprint_difference
from simbench.errors import DataError
from simbench.io import atomic_write_bytes

JOURNAL_NAME = "progress.jsonl"


def _line(obj: dict[str, Any]) -> bytes:
    return (json.dumps(obj, sort_keys=True, separators=(",", ":")) + "\n").encode()


class Journal:
    """Append-only record of the shards finished so far for one dataset fingerprint."""

    def __init__(self, path: Path, records: dict[int, ShardRecord]) -> None:
        self.path = path
        self.records = records

    @classmethod
    def open(cls, root: Path, fingerprint: dict[str, Any]) -> Journal:
        """Open `root/progress.jsonl`, creating it for `fingerprint`; a journal written for
        another fingerprint raises `DataError` naming the first differing key."""
        path = root / JOURNAL_NAME
        if not path.exists():
            atomic_write_bytes(path, _line({"fingerprint": fingerprint}))
            return cls(path, {})
        raw = path.read_bytes()
        complete = raw[: raw.rfind(b"\n") + 1]
        lines = complete.splitlines()
        try:
            header = json.loads(lines[0])["fingerprint"]
        except (IndexError, KeyError, TypeError, ValueError, RecursionError):
            raise DataError(
                f"unreadable generation journal {path}; delete it to start over"
            ) from None
        diff = fingerprint_difference(header, fingerprint)
        if diff is not None:
            raise DataError(
                f"{root} holds an unfinished dataset made with a different {diff}; "
                "use another --out directory or delete it"
            )
        records: dict[int, ShardRecord] = {}
        kept = [lines[0]]
        for line in lines[1:]:
            try:
                rec = ShardRecord.from_json(json.loads(line))
            except (ValueError, TypeError, AttributeError, DataError, RecursionError):
                continue  # damaged: that shard is made again
            records[rec.index] = rec
            kept.append(line)
        if len(complete) != len(raw) or len(kept) != len(lines):
            atomic_write_bytes(path, b"".join(line + b"\n" for line in kept))
        return cls(path, records)

    def record(self, rec: ShardRecord) -> None:
        """Append `rec` durably."""
        with open(self.path, "ab") as f:
            f.write(_line(rec.to_json()))
            f.flush()
            os.fsync(f.fileno())
        self.records[rec.index] = rec

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)
