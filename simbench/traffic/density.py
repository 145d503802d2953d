"""Whether the ego meets other vehicles: its patch (the default BEV, 60 m × 30 m around the
ego, ego frame) and how long it may stay empty before the traffic counts as too sparse.

Dataset generation (`simbench.traffic.sumo`) and the closed-loop traffic metric
(`simbench.metrics.safety`) both warn by this rule, with `warn_sparse_traffic`, so it lives
with the traffic.
"""

from __future__ import annotations

import warnings

import numpy as np

PATCH_HALF_LENGTH_M = 30.0
PATCH_HALF_WIDTH_M = 15.0
ALONE_WARN_S = 10.0  # seconds with no other vehicle in the patch: the traffic is too sparse
SPARSE_TRAFFIC_MESSAGE = (
    f"the ego's 60 m x 30 m patch held no other vehicle for {ALONE_WARN_S:g} s or more: the "
    "traffic is too sparse for this network (a rate per network thins out on a large one); "
    "set vehicles_per_lane_km (a scenario's [traffic.sumo], the env's traffic config) for "
    "traffic that scales with the network"
)


class SparseTrafficWarning(RuntimeWarning):
    """The ego drove alone in its patch for `ALONE_WARN_S` or more (see the message)."""


def in_patch(ego_box: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Whether points `xy` (A, 2) lie in the patch around `ego_box` (5,): (A,) bool."""
    rel = np.asarray(xy, np.float64).reshape(-1, 2) - ego_box[:2]
    c, s = np.cos(ego_box[2]), np.sin(ego_box[2])
    x = rel[:, 0] * c + rel[:, 1] * s
    y = -rel[:, 0] * s + rel[:, 1] * c
    return (np.abs(x) <= PATCH_HALF_LENGTH_M) & (np.abs(y) <= PATCH_HALF_WIDTH_M)


def warn_sparse_traffic() -> None:
    """Warn that the traffic was too sparse (the ego alone for `ALONE_WARN_S` or more).

    One message raised from this one line, so Python's default filter shows it once per
    process; the executors raise their workers' warnings again in the parent
    (`simbench.executors`), so a run prints it once however many scenes or episodes were
    sparse.
    """
    warnings.warn(SPARSE_TRAFFIC_MESSAGE, SparseTrafficWarning, stacklevel=1)


__all__ = [
    "ALONE_WARN_S",
    "PATCH_HALF_LENGTH_M",
    "PATCH_HALF_WIDTH_M",
    "SPARSE_TRAFFIC_MESSAGE",
    "SparseTrafficWarning",
    "in_patch",
    "warn_sparse_traffic",
]
