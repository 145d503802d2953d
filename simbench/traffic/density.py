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
    "traffic is too sparse for this network; {advice}"
)
DEFAULT_ADVICE = (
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


def demand_setting(prefix: str, insertion_rate: float | None, density: float | None) -> str:
    """The demand that is set, as ``<prefix>.<key> = <value>`` (density wins: it replaces the
    rate when given)."""
    if density is not None:
        return f"{prefix}.vehicles_per_lane_km = {density:g}"
    return f"{prefix}.insertion_rate = {0.0 if insertion_rate is None else insertion_rate:g}"


def demand_advice(prefix: str, insertion_rate: float | None, density: float | None) -> str:
    """What to change for denser traffic, given what is set now (messages that advise setting
    a key already set, or lowering one not used, send users in circles)."""
    now = demand_setting(prefix, insertion_rate, density)
    if density is not None:
        return f"{now} is set; raise it for denser traffic"
    return (
        f"{now} is a rate per network, which thins out on a large one; set "
        f"{prefix}.vehicles_per_lane_km for traffic that scales with the network"
    )


def warn_sparse_traffic(advice: str = DEFAULT_ADVICE) -> None:
    """Warn that the traffic was too sparse (the ego alone for `ALONE_WARN_S` or more);
    `advice` says what is set and what to change (`demand_advice`).

    One message raised from this one line, so Python's default filter shows it once per
    process; the executors raise their workers' warnings again in the parent
    (`simbench.executors`), so a run prints it once however many scenes or episodes were
    sparse.
    """
    warnings.warn(SPARSE_TRAFFIC_MESSAGE.format(advice=advice), SparseTrafficWarning, stacklevel=1)


__all__ = [
    "ALONE_WARN_S",
    "DEFAULT_ADVICE",
    "PATCH_HALF_LENGTH_M",
    "PATCH_HALF_WIDTH_M",
    "SPARSE_TRAFFIC_MESSAGE",
    "SparseTrafficWarning",
    "demand_advice",
    "demand_setting",
    "in_patch",
    "warn_sparse_traffic",
]
