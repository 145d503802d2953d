"""Ordering-invariant Hungarian matching of predicted to ground-truth polylines (MapTR).

The cost of assigning query q to GT element k is

    cost_class * focal_cost(logits_q, class_k) + cost_points * min_o L1(points_q, gt_k^o)

where o runs over the equivalent orderings of element k (open: forward and reverse; closed:
every cyclic shift in both directions, see `simbench.roads.patch.equivalent_orderings`) and the
L1 is the mean over points of |dx| + |dy| in coordinates normalised by the BEV range.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment


@lru_cache(maxsize=16)
def _ordering_tables(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Point-index tables (O, N) with O = max(2, 2(N-1)): open lines, closed lines.

    Open rows alternate forward/reverse (repeated to O rows, which leaves a min unchanged);
    closed rows are the cyclic shifts of the N-1 distinct points forward, then reversed, each
    re-closed by repeating its first point (the order of `equivalent_orderings`).
    """
    fwd = np.arange(n)
    rev = fwd[::-1]
    m = max(n - 1, 1)
    o = max(2, 2 * m)
    open_idx = np.stack([fwd, rev] * (o // 2))
    shifts = (np.arange(m)[:, None] + np.arange(m)[None, :]) % m  # (m, m)
    ring_rev = (m - 1 - np.arange(m))[shifts]
    both = np.concatenate([shifts, ring_rev])
    closed_idx = np.concatenate([both, both[:, :1]], axis=1) if n > 1 else open_idx
    return open_idx, closed_idx


def ordering_index(closed: torch.Tensor, n: int) -> torch.Tensor:
    """Point-index permutations of every equivalent ordering: closed (...,) bool -> (..., O, N)."""
    open_idx, closed_idx = (torch.from_numpy(t).to(closed.device) for t in _ordering_tables(n))
    return torch.where(closed[..., None, None], closed_idx, open_idx)


def gt_orderings(points: torch.Tensor, closed: torch.Tensor) -> torch.Tensor:
    """All equivalent orderings: points (..., N, 2), closed (...,) -> (..., O, N, 2)."""
    n = points.shape[-2]
    idx = ordering_index(closed, n)  # (..., O, N)
    flat = points.unsqueeze(-3).expand(*idx.shape, 2)
    return torch.gather(flat, -2, idx[..., None].expand(*idx.shape, 2))


def focal_class_cost(
    logits: torch.Tensor, gt_classes: torch.Tensor, alpha: float, gamma: float
) -> torch.Tensor:
    """Deformable-DETR focal matching cost: logits (Q, C), gt_classes (K,) -> (Q, K)."""
    p = logits.sigmoid()
    neg = (1 - alpha) * p.pow(gamma) * -torch.log(1 - p + 1e-8)
    pos = alpha * (1 - p).pow(gamma) * -torch.log(p + 1e-8)
    return pos[:, gt_classes] - neg[:, gt_classes]


def points_cost(
    pred_norm: torch.Tensor, gt_norm_orders: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Min-over-orderings mean point L1: pred (Q, N, 2), gt (K, O, N, 2) -> cost, argmin (Q, K).

    The L1 distance of each pair is the mean over points of |dx| + |dy|.
    """
    q, n, _ = pred_norm.shape
    k, o = gt_norm_orders.shape[:2]
    d = torch.cdist(pred_norm.reshape(1, q, 2 * n), gt_norm_orders.reshape(1, k * o, 2 * n), p=1)
    return (d.reshape(q, k, o) / n).min(dim=-1)


@dataclass
class Match:
    """One frame's assignment: query indices, GT indices and the GT ordering used (each (M,))."""

    query: torch.Tensor
    gt: torch.Tensor
    ordering: torch.Tensor
    cost: float


@torch.no_grad()
def hungarian_match(
    logits: torch.Tensor,
    pred_norm: torch.Tensor,
    gt_classes: torch.Tensor,
    gt_norm: torch.Tensor,
    gt_closed: torch.Tensor,
    cost_class: float,
    cost_points: float,
    alpha: float = 0.25,
    gamma: float = 2.0,
) -> Match:
    """Match one frame's Q queries to its K GT elements: min(Q, K) pairs.

    logits: (Q, C); pred_norm: (Q, N, 2) normalised; gt_classes: (K,) int64; gt_norm: (K, N, 2)
    normalised; gt_closed: (K,) bool. The returned `cost` is the total matched cost.
    """
    k = len(gt_classes)
    empty = torch.zeros(0, dtype=torch.int64)
    if k == 0:
        return Match(empty, empty, empty, 0.0)
    orders = gt_orderings(gt_norm, gt_closed)
    pc, best = points_cost(pred_norm.float(), orders.float())
    cost = cost_class * focal_class_cost(logits.float(), gt_classes, alpha, gamma)
    cost = cost + cost_points * pc
    rows, cols = linear_sum_assignment(cost.cpu().numpy())
    rows_t = torch.from_numpy(rows).long()
    cols_t = torch.from_numpy(cols).long()
    return Match(
        rows_t, cols_t, best[rows_t, cols_t].cpu(), float(cost[rows_t, cols_t].sum().item())
    )


__all__ = [
    "Match",
    "focal_class_cost",
    "gt_orderings",
    "hungarian_match",
    "ordering_index",
    "points_cost",
]
