"""Writing a bench report's files: ``report.json`` (`simbench.bench.report`), ``report.md``
(`simbench.bench.report_markdown`) and the plots (`simbench.bench.plots`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from simbench.bench import plots
from simbench.bench.presets import Preset
from simbench.bench.report import build_report, validate_report
from simbench.bench.report_markdown import markdown
from simbench.io import atomic_write_bytes, atomic_write_json


def write_report(
    work: Path,
    *,
    preset: Preset,
    seed: int,
    model_seed: int,
    evals: dict[str, Path],
    mappers: dict[str, Path],
    val: Path,
    references: list[str],
) -> dict[str, Any]:
    """Write report.json, report.md and the plots into the new directory `work`."""
    from simbench.data.reader import open_dataset

    work.mkdir(parents=True)
    loaded = {k: json.loads(p.read_text()) for k, p in evals.items()}
    report = build_report(loaded, preset.name, seed)
    validate_report(report)
    atomic_write_json(work / "report.json", report)
    files = plots.write_plots(work, report, loaded, mappers, open_dataset(val), seed)
    data = {m.parent.name: n for m, n in _keyframes(val.parent).items()}
    text = markdown(report, loaded, preset, model_seed, references, data, files)
    atomic_write_bytes(work / "report.md", text.encode())
    return report


def _keyframes(data_root: Path) -> dict[Path, int]:
    out = {}
    for manifest in sorted(data_root.glob("*/manifest.json")):
        out[manifest] = int(json.loads(manifest.read_text())["totals"]["keyframes"])
    return out


__all__ = ["write_report"]
