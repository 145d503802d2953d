"""The bench's stage journal: which stages are done, with a hash of what they were made from.

``<out>/journal.json`` records the preset, the seed and, per finished stage, the sha256 of
its spec (its parameters and the hashes of the stages it reads) and its output path. A stage
writes into a private work path under ``<out>/.work/`` and is renamed into place when it
finishes, then recorded; so a kill at any moment leaves either a finished, recorded output or
an unrecorded work path that the next run resumes (for stages that can) or starts over.

A stage whose recorded hash differs from its current spec is redone, and so is everything
downstream (their specs include its hash). An out directory made with another preset or
seed is refused: mixing them would silently combine two experiments.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from simbench.errors import DataError, InputFileError
from simbench.io import atomic_write_json, exclusive_dir, writable_dir

JOURNAL_NAME = "journal.json"
JOURNAL_VERSION = 1
WORK_DIR = ".work"


def spec_hash(spec: Any) -> str:
    """sha256 of the canonical JSON of `spec` (sorted keys, no whitespace)."""
    text = json.dumps(spec, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


class StageJournal:
    """The journal of one bench out directory; see the module docstring."""

    def __init__(self, root: Path, header: dict[str, Any], stages: dict[str, dict]) -> None:
        self.root = root
        self.header = header
        self.stages = stages

    @classmethod
    def open(cls, root: str | Path, header: dict[str, Any]) -> StageJournal:
        """Open (or start) the journal of `root` for `header` = {"preset", "seed", ...}.

        Raises `InputFileError` when `root` cannot be written or is a non-empty directory
        that is no bench output, and `DataError` when its journal was written for another
        header (naming the first differing key).
        """
        root = writable_dir(root)
        path = root / JOURNAL_NAME
        if not path.is_file():
            if any(p.name != WORK_DIR for p in root.iterdir()):
                raise InputFileError(
                    f"output directory {root} is not empty and holds no bench journal; "
                    "choose another --out"
                )
            journal = cls(root, header, {})
            journal._write()
            return journal
        try:
            saved = json.loads(path.read_text())
            old_header, stages = saved["header"], saved["stages"]
        except (ValueError, KeyError, TypeError, UnicodeDecodeError, RecursionError):
            raise DataError(
                f"unreadable bench journal {path}; delete {root} to start over"
            ) from None
        for key in sorted(set(old_header) | set(header)):
            if old_header.get(key) != header.get(key):
                raise DataError(
                    f"{root} holds a bench run with {key} = {old_header.get(key)!r}, not "
                    f"{header.get(key)!r}; use another --out or delete it"
                )
        return cls(root, header, dict(stages))

    # --- queries ----------------------------------------------------------------------------
    def is_done(self, name: str, digest: str, output: str) -> bool:
        """Whether stage `name` finished with spec hash `digest` and its output still exists."""
        rec = self.stages.get(name)
        return (
            rec is not None
            and rec.get("sha256") == digest
            and rec.get("output") == output
            and (self.root / output).exists()
        )

    def work_path(self, name: str) -> Path:
        """The private work path of stage `name` (not created)."""
        return self.root / WORK_DIR / name.replace("/", "__")

    # --- updates ----------------------------------------------------------------------------
    def begin(self, name: str, digest: str, resumable: bool) -> Path:
        """Prepare the work path of stage `name` with spec hash `digest` and return it.

        A work path left by an interrupted run with the same hash is kept when the stage is
        `resumable` (it continues from it); anything else there is removed. The stage's old
        record is dropped, so a crash now never leaves a stale "done".
        """
        self.stages.pop(name, None)
        self._write()
        work = self.work_path(name)
        stamp = work.parent / f"{work.name}.sha256"
        keep = resumable and stamp.is_file() and stamp.read_text().strip() == digest
        if not keep:
            _remove(work)
            work.parent.mkdir(parents=True, exist_ok=True)
            stamp.write_text(digest + "\n")
        return work

    def finish(self, name: str, digest: str, output: str, summary: dict[str, Any]) -> None:
        """Move the stage's work path to `root/output` and record it as done."""
        work = self.work_path(name)
        if not work.exists():
            raise DataError(f"stage {name} finished without writing {work}")
        final = self.root / output
        final.parent.mkdir(parents=True, exist_ok=True)
        _remove(final)
        os.replace(work, final)
        (work.parent / f"{work.name}.sha256").unlink(missing_ok=True)
        self.stages[name] = {"sha256": digest, "output": output, "summary": summary}
        self._write()

    def tidy(self) -> None:
        """Remove the work directory once no stage has anything left in it."""
        work = self.root / WORK_DIR
        if work.is_dir() and not any(work.iterdir()):
            work.rmdir()

    def _write(self) -> None:
        atomic_write_json(
            self.root / JOURNAL_NAME,
            {"version": JOURNAL_VERSION, "header": self.header, "stages": self.stages},
        )


@contextmanager
def locked(root: str | Path) -> Iterator[None]:
    """Hold an advisory lock on the out directory `root` (created if needed), so that two
    benches never write the same one."""
    root = writable_dir(root)
    with exclusive_dir(root, f"another `simbench bench` is running in {root}"):
        yield


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


__all__ = ["JOURNAL_NAME", "StageJournal", "locked", "spec_hash"]
