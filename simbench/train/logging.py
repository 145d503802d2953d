"""Training logs: a CSV file per run, and TensorBoard scalars when tensorboard is installed."""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from pathlib import Path

from simbench.io import atomic_write_bytes


class RunLogger:
    """Appends one row per step to ``<run>/log.csv``; mirrors scalars to TensorBoard if present.

    On resume, `truncate_after(step)` drops rows logged after the checkpoint being resumed, so
    the CSV of an interrupted-and-resumed run matches an uninterrupted one row for row.
    """

    def __init__(self, run_dir: str | Path, columns: Sequence[str]) -> None:
        self.path = Path(run_dir) / "log.csv"
        self.columns = ["step", *columns]
        if not self.path.exists():
            self._write_rows([])
        self._tb = None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard is optional
            SummaryWriter = None
        if SummaryWriter is not None:
            self._tb = SummaryWriter(str(Path(run_dir) / "tensorboard"))

    def _write_rows(self, rows: list[list[str]]) -> None:
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(self.columns)
        writer.writerows(rows)
        atomic_write_bytes(self.path, buf.getvalue().encode())

    def truncate_after(self, step: int) -> None:
        with self.path.open(newline="") as f:
            rows = list(csv.reader(f))[1:]
        self._write_rows([r for r in rows if r and int(r[0]) <= step])

    def log(self, step: int, values: dict[str, float]) -> None:
        row = [str(step)] + [f"{values[c]:.6g}" for c in self.columns[1:]]
        with self.path.open("a", newline="") as f:
            csv.writer(f, lineterminator="\n").writerow(row)
        if self._tb is not None:
            for key, value in values.items():
                self._tb.add_scalar(key, value, step)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


__all__ = ["RunLogger"]
