"""Append-only JSON-lines journals: the progress of a run that may be killed at any moment.

Line 1 is ``{"fingerprint": ...}``, what the run is made from, written atomically when the
journal is created. Every further line is one finished piece of work (a dataset shard, a
rollout episode), appended and fsynced once that work is safely on disk. On reading, a last
line without its newline is torn (the process died mid-write) and dropped, and so is a line
anywhere that does not parse: its work is simply done again. The file is rewritten without
them, so that later appends start on a line of their own.

`simbench.data.journal` (``generate``) and `simbench.env.rollouts.journal` (``rollout``)
keep their journals in this form; each compares the fingerprint with its own rule.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from simbench.errors import DataError, SimbenchError
from simbench.io import atomic_write_bytes

T = TypeVar("T")


def journal_line(obj: Any) -> bytes:
    """`obj` as one canonical JSON line (sorted keys, no whitespace; values JSON has no type
    for, e.g. paths, as strings)."""
    return (json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str) + "\n").encode()


class JsonlJournal:
    """The journal file at `path`; see the module docstring."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    @classmethod
    def create(cls, path: str | Path, fingerprint: Any) -> JsonlJournal:
        """Start a journal at `path` holding only `fingerprint` (replacing any file there)."""
        journal = cls(path)
        atomic_write_bytes(journal.path, journal_line({"fingerprint": fingerprint}))
        return journal

    def read(
        self,
        parse: Callable[[Any], T],
        what: str,
        error: type[SimbenchError] = DataError,
    ) -> tuple[Any, list[T]]:
        """The fingerprint and the entries, in file order, that `parse` accepts.

        parse: maps one line's JSON value to an entry; a `ValueError`, `TypeError`,
        `KeyError`, `AttributeError` or `DataError` from it marks the line damaged (dropped).
        Raises `error` naming `what` (e.g. "rollout journal") when line 1 is no fingerprint.
        """
        raw = self.path.read_bytes()
        complete = raw[: raw.rfind(b"\n") + 1]
        lines = complete.splitlines()
        try:
            fingerprint = json.loads(lines[0])["fingerprint"]
        except (IndexError, KeyError, TypeError, ValueError, RecursionError):
            raise error(f"unreadable {what} {self.path}; delete it to start over") from None
        entries: list[T] = []
        kept = [lines[0]]
        for line in lines[1:]:
            try:
                entries.append(parse(json.loads(line)))
            except (ValueError, TypeError, KeyError, AttributeError, RecursionError, DataError):
                continue
            kept.append(line)
        if len(complete) != len(raw) or len(kept) != len(lines):
            atomic_write_bytes(self.path, b"".join(line + b"\n" for line in kept))
        return fingerprint, entries

    def append(self, obj: Any) -> None:
        """Append `obj` as one line, durably (fsynced before returning)."""
        with open(self.path, "ab") as f:
            f.write(journal_line(obj))
            f.flush()
            os.fsync(f.fileno())

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


__all__ = ["JsonlJournal", "journal_line"]
