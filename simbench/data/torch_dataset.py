"""The torch view of a dataset: `MapDataset` (keyframes) and `collate_keyframes` (padded
batches), for the mapper and the predictor.

Usage::

    ds = MapDataset("data/correlated")
    loader = DataLoader(ds, batch_size=8, shuffle=True, collate_fn=collate_keyframes,
                        generator=torch.Generator().manual_seed(0))
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from simbench.data.keyframe import Keyframe
from simbench.data.reader import Dataset, open_dataset


class MapDataset(torch.utils.data.Dataset):
    """A generated dataset as a torch map-style Dataset of `Keyframe`s (numpy arrays);
    batch them with `collate_keyframes`."""

    def __init__(self, dataset: str | Path | Dataset) -> None:
        self.dataset = dataset if isinstance(dataset, Dataset) else open_dataset(dataset)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int) -> Keyframe:
        return self.dataset[i]


# Conversions run in numpy: torch's intra-op threads make small casts slow on busy machines.
def _pad(arrays: Sequence[np.ndarray], fill: float | int | bool, dtype: type) -> torch.Tensor:
    """Stack arrays that differ in their first dim, padding it to the max with `fill`."""
    longest = max(a.shape[0] for a in arrays)
    out = np.full((len(arrays), longest, *arrays[0].shape[1:]), fill, dtype=dtype)
    for b, a in enumerate(arrays):
        out[b, : a.shape[0]] = a
    return torch.from_numpy(out)


def _mask(lengths: Sequence[int]) -> torch.Tensor:
    n = torch.as_tensor(lengths)
    return torch.arange(int(n.max()) if len(n) else 0)[None, :] < n[:, None]


def collate_keyframes(keyframes: Sequence[Keyframe]) -> dict[str, torch.Tensor | list[str]]:
    """Pad and stack keyframes into a batch. B keyframes; K, M, A padded to the batch max;
    N points per element; H = 21 history and F = 30 future steps; all positions in each
    keyframe's ego frame (x forward, y left), metres.

    raster            float32 (B, C, H, W) in [0, 1], C = 5, or 6 with the cue channel
    gt_classes        int64   (B, K), −1 where padded
    gt_points         float32 (B, K, N, 2)
    gt_closed         bool    (B, K)
    gt_mask           bool    (B, K), True for real elements
    obs_classes       int64   (B, M), −1 where padded
    obs_points        float32 (B, M, N, 2)
    obs_visible       bool    (B, M, N)
    obs_false_positive bool   (B, M)
    obs_gt_index      int64   (B, M), row in gt_* of the same keyframe; −1 = FP or padding
    obs_cov           float32 (B, M, 2N, 2N), m², exact Σ_true, coordinates (x1, y1, …)
    obs_mask          bool    (B, M)
    ego_pose          float64 (B, 3), (x, y, yaw) world frame
    agents_history    float32 (B, A, 21, 5), [x, y, yaw, vx, vy]
    agents_history_valid bool (B, A, 21)
    agents_future     float32 (B, A, 30, 2), [x, y]
    agents_future_valid bool  (B, A, 30)
    agents_size       float32 (B, A, 2), (length, width)
    agents_type       int64   (B, A), `AgentType`, −1 where padded
    agents_mask       bool    (B, A)
    ego_agent_index   int64   (B,), the ego's row among the A agents
    frame_id          list[str] of B "<scene>-<step>" ids
    gt_law            float64 (B, K, 4), obs_law float64 (B, M, 4): the noise law of each
                      element (`simbench.perception.law.LAW_COLUMNS`), NaN where padded; only
                      when every keyframe carries it (varied conditions). Not a mapper input.

    Padded entries are zero (False for masks) unless stated otherwise.
    """
    kfs = list(keyframes)
    if not kfs:
        raise ValueError("collate_keyframes needs at least one keyframe")
    f32, i64, b = np.float32, np.int64, np.bool_

    def pad(name: str, fill: float | int | bool, dtype: type) -> torch.Tensor:
        return _pad([getattr(kf, name) for kf in kfs], fill, dtype)

    raster = np.stack([kf.raster for kf in kfs]).astype(np.float32) / np.float32(255.0)
    laws = {}
    for name in ("gt_law", "obs_law"):
        if all(getattr(kf, name) is not None for kf in kfs):
            laws[name] = pad(name, np.nan, np.float64)
    return {
        "raster": torch.from_numpy(raster),
        "gt_classes": pad("gt_classes", -1, i64),
        "gt_points": pad("gt_points", 0.0, f32),
        "gt_closed": pad("gt_closed", False, b),
        "gt_mask": _mask([len(kf.gt_classes) for kf in kfs]),
        "obs_classes": pad("obs_classes", -1, i64),
        "obs_points": pad("obs_points", 0.0, f32),
        "obs_visible": pad("obs_visible", False, b),
        "obs_false_positive": pad("obs_false_positive", False, b),
        "obs_gt_index": pad("obs_gt_index", -1, i64),
        "obs_cov": pad("obs_cov", 0.0, f32),
        "obs_mask": _mask([len(kf.obs_classes) for kf in kfs]),
        "ego_pose": torch.from_numpy(np.stack([kf.ego_pose for kf in kfs]).astype(np.float64)),
        "agents_history": pad("agents_history", 0.0, f32),
        "agents_history_valid": pad("agents_history_valid", False, b),
        "agents_future": _pad([kf.agents_future[..., :2] for kf in kfs], 0.0, f32),
        "agents_future_valid": pad("agents_future_valid", False, b),
        "agents_size": pad("agents_size", 0.0, f32),
        "agents_type": pad("agents_type", -1, i64),
        "agents_mask": _mask([len(kf.agents_type) for kf in kfs]),
        "ego_agent_index": torch.tensor([kf.ego_agent_index for kf in kfs], dtype=torch.int64),
        "frame_id": [kf.frame_id for kf in kfs],
        **laws,
    }
