"""Forecasting metrics as accumulators: minADE_K, minFDE_K and miss rate.

Protocol (Argoverse / nuScenes prediction, as in HiVT and the LRPD paper): among the K modes
the best one is the one with the smallest final displacement (FDE); minADE_K is that mode's
average displacement; a miss is minFDE_K > `miss_threshold` (2 m). Only agents whose whole
future is observed are scored.
"""

from __future__ import annotations

import numpy as np


def min_ade_fde(modes: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """modes: (N, K, F, 2), target: (N, F, 2), metres, same frame -> (minADE, minFDE), (N,)."""
    err = np.linalg.norm(modes - target[:, None], axis=-1)  # (N, K, F)
    fde = err[..., -1]
    best = fde.argmin(-1)
    rows = np.arange(len(modes))
    return err.mean(-1)[rows, best], fde[rows, best]


class ForecastMetrics:
    """Accumulates minADE_K / minFDE_K / MR over batches; `compute()` gives the means."""

    def __init__(self, miss_threshold: float = 2.0) -> None:
        self.miss_threshold = miss_threshold
        self.reset()

    def reset(self) -> None:
        self._ade: list[np.ndarray] = []
        self._fde: list[np.ndarray] = []

    def update(self, modes: np.ndarray, target: np.ndarray, valid: np.ndarray) -> None:
        """modes (N, K, F, 2), target (N, F, 2), valid (N, F) bool; agents with a partly
        unobserved future are skipped."""
        keep = np.asarray(valid).all(-1)
        if keep.any():
            ade, fde = min_ade_fde(np.asarray(modes)[keep], np.asarray(target)[keep])
            self._ade.append(ade)
            self._fde.append(fde)

    @property
    def count(self) -> int:
        return int(sum(len(a) for a in self._ade))

    def values(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-agent (minADE, minFDE) arrays, for confidence intervals."""
        if not self._ade:
            return np.zeros(0), np.zeros(0)
        return np.concatenate(self._ade), np.concatenate(self._fde)

    def compute(self) -> dict[str, float]:
        ade, fde = self.values()
        if len(ade) == 0:
            return {"minADE": float("nan"), "minFDE": float("nan"), "MR": float("nan"), "count": 0}
        return {
            "minADE": float(ade.mean()),
            "minFDE": float(fde.mean()),
            "MR": float((fde > self.miss_threshold).mean()),
            "count": len(ade),
        }


def constant_velocity_forecast(
    history: np.ndarray, history_valid: np.ndarray, future_steps: int, dt: float = 0.1
) -> np.ndarray:
    """The constant-velocity baseline: (N, 1, F, 2) from histories (N, H+1, 2).

    Velocity from the last two valid steps (zero when fewer than two)."""
    n = len(history)
    out = np.zeros((n, 1, future_steps, 2))
    steps = np.arange(1, future_steps + 1)[:, None]
    for i in range(n):
        idx = np.flatnonzero(history_valid[i])
        cur = history[i, -1]
        vel = np.zeros(2)
        if len(idx) >= 2 and idx[-1] == history.shape[1] - 1:
            j, k = idx[-2], idx[-1]
            vel = (history[i, k] - history[i, j]) / ((k - j) * dt)
        out[i, 0] = cur + steps * dt * vel
    return out
