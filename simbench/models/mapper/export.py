"""Frozen mapper predictions for the predictor: one shard per dataset shard, plus a manifest.

A prediction directory holds ``manifest.json`` and ``shard-<i>.npz`` files (uncompressed,
pickle-free, byte-deterministic; one per shard of the source dataset, same keyframe order).
Every shard has, for its F keyframes and all Q queries of the mapper:

- ``frame_id`` (F,) str, "<scene>-<step>";
- ``scores`` (F, Q, C) float32, per-class sigmoid confidences c;
- ``mean`` (F, Q, N, 2) float32, metres, ego frame;
- ``raw`` (F, Q, P) float32, the uncertainty head's raw parameters (mean first, lrpd's factor
  after its bound), so ``HEADS.get(head).from_raw(raw, 2N, rank=R, kappa=kappa, floor=floor)``
  with the manifest's ``floor`` rebuilds each distribution;
- ``features`` (F, Q, N, 4 + 2R) float32, [μx, μy, σ²x, σ²y, l_x (R), l_y (R)] per point.

The manifest records the head, N, R, kappa, the source dataset's manifest and shard
checksums, the mapper's weight checksum, and a sha256 per prediction shard.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import torch

from simbench.data.manifest import MANIFEST_NAME, shard_name
from simbench.data.reader import Dataset
from simbench.errors import InputFileError
from simbench.io import atomic_savez, atomic_write_json
from simbench.models.mapper.heads import bounded_extra, head_floor
from simbench.models.mapper.model import Mapper
from simbench.models.mapper.predict import iterate_outputs

PREDICTIONS_VERSION = 1


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def export_predictions(
    model: Mapper,
    dataset: Dataset,
    out: str | Path,
    run_info: dict[str, Any],
    batch_size: int = 8,
    device: str = "cpu",
) -> dict[str, Any]:
    """Write predictions for every keyframe of `dataset` to `out`; returns the manifest.

    `out` must be new or empty. An export that fails part way (a damaged dataset shard, an
    interrupt) removes what it wrote, the directories it made included, so no half export or
    empty folder is left behind.
    """
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise InputFileError(f"output directory {out} is not empty; choose a new --out")
    made = [p for p in (out, *out.parents) if not p.exists()]
    out.mkdir(parents=True, exist_ok=True)
    try:
        return _export(model, dataset, out, run_info, batch_size, device)
    except BaseException:
        for path in out.iterdir():
            if path.is_file():
                path.unlink()
        for path in made:  # innermost first
            if path.is_dir() and not any(path.iterdir()):
                path.rmdir()
        raise


def _export(
    model: Mapper,
    dataset: Dataset,
    out: Path,
    run_info: dict[str, Any],
    batch_size: int,
    device: str,
) -> dict[str, Any]:
    cfg = model.cfg
    kappa = 1.0
    records = []
    offsets = np.cumsum([0] + [s.counts["keyframes"] for s in dataset.shards])
    for pos, shard in enumerate(dataset.shards):
        frames = _ShardView(dataset, int(offsets[pos]), int(offsets[pos + 1]))
        parts: dict[str, list[np.ndarray]] = {k: [] for k in ("scores", "mean", "raw", "features")}
        ids: list[str] = []
        for batch, o in iterate_outputs(model, frames, batch_size, device):
            dist = model.distribution(o, kappa)
            parts["scores"].append(o.logits.sigmoid().numpy())
            parts["mean"].append(o.points.numpy())
            parts["raw"].append(torch.cat([o.mean, bounded_extra(cfg, o.extra)], -1).numpy())
            parts["features"].append(dist.features(cfg.rank).detach().numpy())
            ids.extend(batch["frame_id"])
        arrays = {k: np.concatenate(v).astype(np.float32) for k, v in parts.items() if v}
        arrays["frame_id"] = np.array(ids, dtype=str)
        name = shard_name(shard.index)
        atomic_savez(out / name, arrays)
        records.append(
            {
                "index": shard.index,
                "file": name,
                "keyframes": len(ids),
                "sha256": _sha256(out / name),
                "source_file": shard.file,
                "source_sha256": shard.sha256,
            }
        )
    manifest = {
        "kind": "mapper_predictions",
        "version": PREDICTIONS_VERSION,
        "head": cfg.head,
        "num_points": cfg.num_points,
        "rank": cfg.rank,
        "num_classes": cfg.num_classes,
        "num_queries": cfg.num_queries,
        "kappa": kappa,
        "floor": head_floor(cfg.head, cfg.min_std),
        "mapper": run_info,
        "dataset": {
            "path": str(dataset.root),
            "manifest_sha256": _sha256(dataset.root / MANIFEST_NAME),
        },
        "totals": {"keyframes": int(sum(r["keyframes"] for r in records)), "shards": len(records)},
        "shards": records,
    }
    atomic_write_json(out / MANIFEST_NAME, manifest)
    return manifest


class _ShardView:
    """Keyframes [start, stop) of a dataset as a sequence."""

    def __init__(self, dataset: Dataset, start: int, stop: int) -> None:
        self.dataset, self.start, self.stop = dataset, start, stop

    def __len__(self) -> int:
        return self.stop - self.start

    def __getitem__(self, i: int):
        return self.dataset[self.start + i]


__all__ = ["PREDICTIONS_VERSION", "export_predictions"]
