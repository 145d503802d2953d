"""Running a trained mapper over a dataset, and MapTR's post-processing of its outputs."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import torch

from simbench.data.torch_dataset import collate_keyframes
from simbench.models.mapper.model import Mapper, MapperOutput


@dataclass
class Detections:
    """MapTR post-processing of one frame: the top-k (query, class) pairs by sigmoid score.

    classes: (D,) int64; scores: (D,) float; query: (D,) int64 query index;
    points: (D, N, 2) metres, ego frame. D = min(k, Q·C), in descending score.
    """

    classes: torch.Tensor
    scores: torch.Tensor
    query: torch.Tensor
    points: torch.Tensor


def detections(out: MapperOutput, b: int, k: int | None = None) -> Detections:
    """Top-k over all (query, class) scores of frame `b` (MapTR: k = number of queries).

    A query may appear under several classes, as in MapTR's evaluation.
    """
    scores = out.logits[b].sigmoid()  # (Q, C)
    q, c = scores.shape
    k = min(k or q, q * c)
    top, idx = scores.flatten().topk(k)
    query = idx // c
    return Detections(idx % c, top, query, out.points[b, query])


@torch.no_grad()
def iterate_outputs(
    model: Mapper, dataset: Sequence, batch_size: int = 8, device: str = "cpu"
) -> Iterator[tuple[dict, MapperOutput]]:
    """(batch, last-layer output) for consecutive batches of `dataset`, in order."""
    model.eval()
    for start in range(0, len(dataset), batch_size):
        batch = collate_keyframes(
            [dataset[i] for i in range(start, min(start + batch_size, len(dataset)))]
        )
        moved = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        out = model.forward_batch(moved, every_layer=False)[-1]
        yield (
            batch,
            MapperOutput(*(t.cpu() for t in (out.logits, out.points_norm, out.points, out.extra))),
        )


__all__ = ["Detections", "detections", "iterate_outputs"]
