"""Associating carried elements with the current frame's: a gated, one-to-one polyline matching.

The cost of a pair is the smaller of the two directed mean distances from one polyline's points
to the other polyline (point to segment, after resampling both to `EVAL_POINTS` points with
`simbench.metrics.polyline_match.resample_many`): the symmetric Chamfer distance of MapTR would
charge a clipped piece for the ≈ 6 m it slides per keyframe at each end, and a piece entering
the patch for its growth, while the directed distance from the part both frames see is ≈ 0.
Being point-to-polyline it is ordering-invariant (open lines in either direction, closed lines
from any start point), like MapTR's. Pairs of different classes or above the gate are never
matched; the rest are matched one-to-one at minimum total cost (Hungarian).

`align_order` then puts a carried element's points in the current element's direction (open:
forward or reverse; closed: the cyclic shift and direction nearest point to point), the
ordering-invariant convention of `simbench.roads.patch.equivalent_orderings`.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from simbench.metrics.polyline_match import resample_many
from simbench.roads.patch import equivalent_orderings

EVAL_POINTS = 30  # point-to-segment distances: exact whatever the count; 2 m apart on 60 m
DEFAULT_GATE = 1.0  # metres; neighbouring lane lines are >= 3 m apart


def directed_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P, G) mean distance (m) from the points of a (P, S, 2) to the polylines b (G, T, 2)."""
    out = np.empty((len(a), len(b)))
    seg_a = b[:, :-1]
    seg = b[:, 1:] - seg_a  # (G, T − 1, 2)
    len2 = np.maximum((seg * seg).sum(-1), 1e-18)
    for i, pts in enumerate(a):
        rel = pts[None, :, None, :] - seg_a[:, None]  # (G, S, T − 1, 2)
        f = np.clip((rel * seg[:, None]).sum(-1) / len2[:, None], 0.0, 1.0)
        near = rel - f[..., None] * seg[:, None]
        out[i] = np.sqrt((near * near).sum(-1).min(-1)).mean(-1)
    return out


def association_cost(prev: np.ndarray, cur: np.ndarray) -> np.ndarray:
    """(P, C) min of the two directed distances between prev (P, N, 2) and cur (C, N, 2), m."""
    if len(prev) == 0 or len(cur) == 0:
        return np.zeros((len(prev), len(cur)))
    a = resample_many(prev, EVAL_POINTS)
    b = resample_many(cur, EVAL_POINTS)
    return np.minimum(directed_distance(a, b), directed_distance(b, a).T)


def associate(
    prev: np.ndarray,
    prev_classes: np.ndarray,
    cur: np.ndarray,
    cur_classes: np.ndarray,
    gate: float = DEFAULT_GATE,
) -> np.ndarray:
    """For each current element (C,) the index of its carried element in `prev`, or −1.

    prev: (P, N, 2) carried means, ego frame of the current frame; cur: (C, N, 2); classes
    (P,), (C,) int. One-to-one, same class, cost <= `gate` metres.
    """
    out = np.full(len(cur), -1, np.int64)
    if len(prev) == 0 or len(cur) == 0:
        return out
    cost = association_cost(prev, cur)
    allowed = (np.asarray(prev_classes)[:, None] == np.asarray(cur_classes)[None]) & (cost <= gate)
    big = 1e6
    rows, cols = linear_sum_assignment(np.where(allowed, cost, big))
    ok = allowed[rows, cols]
    out[cols[ok]] = rows[ok]
    return out


def align_order(carried: np.ndarray, target: np.ndarray, closed: bool) -> np.ndarray:
    """The permutation (N,) of the points of `carried` (N, 2) that best follows `target` (N, 2):
    the ordering (2 for open, every cyclic shift both ways for closed lines) nearest point to
    point. Apply it to a law's points with `simbench.fusion.laws`-level indexing."""
    n = len(carried)
    idx = np.arange(n)[:, None].astype(np.float64).repeat(2, 1)
    orders = equivalent_orderings(idx, closed)[..., 0].astype(np.int64)  # (M, N)
    pts = carried[orders]  # (M, N, 2)
    return orders[((pts - target[None]) ** 2).sum((1, 2)).argmin()]
