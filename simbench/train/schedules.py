"""What each step of mapper training sees: the learning rate (warm-up, then cosine), the κ
curriculum and each epoch's frame order over the mixed datasets (`simbench.train.mapper`)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from simbench.models.mapper.config import MapperConfig


def lr_at(step: int, total_steps: int, cfg: MapperConfig) -> float:
    """Linear warm-up over `warmup_steps`, then cosine decay to `min_lr_ratio * lr`."""
    t = cfg.train
    warm = min(t.warmup_steps, max(total_steps - 1, 0))
    if step < warm:
        return t.lr * (step + 1) / warm
    span = max(total_steps - warm, 1)
    progress = min((step - warm) / span, 1.0)
    lo = t.lr * t.min_lr_ratio
    return lo + (t.lr - lo) * 0.5 * (1 + math.cos(math.pi * progress))


def kappa_at(epoch_progress: float, cfg: MapperConfig) -> float:
    """kappa = 0 for `kappa_warmup_epochs`, then a linear ramp to 1 over `kappa_ramp_epochs`."""
    t = cfg.train
    if epoch_progress < t.kappa_warmup_epochs:
        return 0.0
    if t.kappa_ramp_epochs <= 0:
        return 1.0
    return min(1.0, (epoch_progress - t.kappa_warmup_epochs) / t.kappa_ramp_epochs)


def epoch_order(
    sizes: Sequence[int], weights: Sequence[float] | None, frames: int, seed: int, epoch: int
) -> torch.Tensor:
    """Indices into the concatenated datasets for one epoch, (frames,) int64.

    Without weights: a permutation of all frames (truncated or repeated to `frames`). With
    weights (one per dataset): frames drawn with replacement, dataset d with probability
    weights[d] / sum(weights), uniformly within it.
    """
    g = torch.Generator().manual_seed(
        int(np.random.SeedSequence([seed, epoch]).generate_state(1)[0])
    )
    total = sum(sizes)
    if weights is None:
        reps = -(-frames // total)
        return torch.cat([torch.randperm(total, generator=g) for _ in range(reps)])[:frames]
    w = torch.cat(
        [torch.full((n,), float(wd) / n, dtype=torch.float64) for n, wd in zip(sizes, weights)]
    )
    return torch.multinomial(w, frames, replacement=True, generator=g)


__all__ = ["epoch_order", "kappa_at", "lr_at"]
