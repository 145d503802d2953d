"""Forecasting metrics as accumulators (torchmetrics-style: update / compute / reset / merge):
minADE_K, minFDE_K and miss rate, plus the constant-velocity baseline.

Protocol (Argoverse / nuScenes prediction, as in HiVT and the LRPD paper): among the K modes
the best one is the one with the smallest final displacement (FDE); minADE_K is that mode's
average displacement; a miss is minFDE_K > `miss_threshold` (2 m). Only agents whose whole
future is observed are scored.
"""

from __future__ import annotations

import numpy as np

DT = 0.1  # s, the scene step


def min_ade_fde(modes: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """modes: (N, K, F, 2), target: (N, F, 2), metres, same frame -> (minADE, minFDE), (N,)."""
    err = np.linalg.norm(modes - target[:, None], axis=-1)  # (N, K, F)
    fde = err[..., -1]
    best = fde.argmin(-1)
    rows = np.arange(len(modes))
    return err.mean(-1)[rows, best], fde[rows, best]


class ForecastMetrics:
    """Accumulates minADE_K / minFDE_K / MR over batches; `compute()` gives the means.

    Per-agent values are kept (a few floats per agent), so `values()` can feed confidence
    intervals and `merge` combines accumulators of several workers exactly.
    """

    def __init__(self, miss_threshold: float = 2.0) -> None:
        self.miss_threshold = miss_threshold
        self.reset()

    def reset(self) -> None:
        self._ade: list[np.ndarray] = []
        self._fde: list[np.ndarray] = []
        self._count = 0  # kept, not summed: the closed loop asks after every step

    def update(self, modes, target, valid) -> None:
        """modes (N, K, F, 2), target (N, F, 2) metres, valid (N, F) bool (numpy arrays or CPU
        tensors); agents with a partly unobserved future are skipped."""
        modes, target = np.asarray(modes, np.float64), np.asarray(target, np.float64)
        keep = np.asarray(valid, bool).all(-1)
        if keep.any():
            ade, fde = min_ade_fde(modes[keep], target[keep])
            self._ade.append(ade)
            self._fde.append(fde)
            self._count += len(ade)

    def merge(self, other: ForecastMetrics) -> None:
        """Add the agents accumulated by `other` (same threshold)."""
        self._ade.extend(other._ade)
        self._fde.extend(other._fde)
        self._count += other._count

    @property
    def count(self) -> int:
        return self._count

    def latest(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-agent (minADE, minFDE) of the newest update that scored an agent (empty before
        any): what a per-step readout needs, without concatenating the whole history."""
        if not self._ade:
            return np.zeros(0), np.zeros(0)
        return self._ade[-1], self._fde[-1]

    def values(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-agent (minADE, minFDE) arrays, metres."""
        if not self._ade:
            return np.zeros(0), np.zeros(0)
        return np.concatenate(self._ade), np.concatenate(self._fde)

    def compute(self) -> dict[str, float]:
        """{"minADE", "minFDE" (metres), "MR" (fraction), "count"}; NaN when nothing scored."""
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
    history: np.ndarray, history_valid: np.ndarray, future_steps: int, dt: float = DT
) -> np.ndarray:
    """The constant-velocity baseline: (N, 1, F, 2) metres from histories (N, H, 2).

    The velocity is the displacement from the last valid step before the current one, per
    elapsed time; zero when the current step or every earlier step is invalid."""
    history = np.asarray(history, np.float64)
    valid = np.asarray(history_valid, bool)
    h = history.shape[1]
    earlier = valid[:, :-1]
    # Index of the last valid step before the current one (argmax over the reversed mask).
    last = h - 2 - earlier[:, ::-1].argmax(-1)
    ok = earlier.any(-1) & valid[:, -1]
    rows = np.arange(len(history))
    cur = history[:, -1]
    steps = np.maximum(h - 1 - last, 1)
    vel = np.where(ok[:, None], (cur - history[rows, last]) / (steps * dt)[:, None], 0.0)
    t = dt * np.arange(1, future_steps + 1)
    return (cur[:, None] + t[None, :, None] * vel[:, None])[:, None]
