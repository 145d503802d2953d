"""Sharded synthetic datasets: the keyframe schema, the generator, readers and torch Datasets.

    ds = open_dataset("data/correlated")     # manifest + shards written by `simbench generate`
    kf = ds[0]                                # a Keyframe of numpy arrays
    loader = DataLoader(MapDataset(ds), batch_size=8, collate_fn=collate_keyframes)

`MapDataset` and `collate_keyframes` import torch on first use, so the rest stays light.
"""

from __future__ import annotations

from typing import Any

from simbench.data.generate import GenerateReport, generate_dataset, with_overrides
from simbench.data.keyframe import Keyframe
from simbench.data.manifest import SCHEMA_VERSION, load_manifest
from simbench.data.reader import Dataset, open_dataset

_TORCH_NAMES = ("MapDataset", "collate_keyframes")


def __getattr__(name: str) -> Any:
    if name in _TORCH_NAMES:
        from simbench.data import torch_dataset

        return getattr(torch_dataset, name)
    raise AttributeError(f"module 'simbench.data' has no attribute {name!r}")


__all__ = [
    "SCHEMA_VERSION",
    "Dataset",
    "GenerateReport",
    "Keyframe",
    "MapDataset",
    "collate_keyframes",
    "generate_dataset",
    "load_manifest",
    "open_dataset",
    "with_overrides",
]
