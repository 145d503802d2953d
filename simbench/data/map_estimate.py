"""`MapEstimate`: a map with its uncertainty, as one stage hands it to the next (numpy only).

A mapper export read back (`simbench.models.predictor.data.PredictionStore`), the corruptor's
observation, the ground truth and the closed-loop env's map estimators all produce one; the
predictor and the env's observation read it. It is a plain value type, so it lives in the data
layer, below the models and the env, and importing it needs no torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class MapEstimate:
    """A map given to the predictor, in one keyframe's ego frame.

    classes: (E,) int64; scores: (E,) float32, confidence in [0, 1];
    mean: (E, N, 2) float32, metres; point_cov: (E, N, 2, 2) float32, m², per-point marginals;
    lowrank: (E, N, 2, R') float32, metres, rows of √κ·L (R' = 0 for heads without a factor).
    invariant: (E, N, 6) float32 or None (zero) — the gauge- and rotation-invariant covariance
        features of `simbench.models.predictor.map_features`.
    """

    classes: np.ndarray
    scores: np.ndarray
    mean: np.ndarray
    point_cov: np.ndarray
    lowrank: np.ndarray
    invariant: np.ndarray | None = None

    @classmethod
    def empty(cls, num_points: int) -> MapEstimate:
        """No map at all: what history alone predicts."""
        n = num_points
        return cls(
            classes=np.zeros(0, np.int64),
            scores=np.zeros(0, np.float32),
            mean=np.zeros((0, n, 2), np.float32),
            point_cov=np.zeros((0, n, 2, 2), np.float32),
            lowrank=np.zeros((0, n, 2, 0), np.float32),
        )

    @classmethod
    def ground_truth(cls, classes: np.ndarray, points: np.ndarray) -> MapEstimate:
        """The GT map: certain (zero covariance), confidence 1. points: (E, N, 2) metres."""
        e, n = points.shape[:2]
        return cls(
            classes=np.asarray(classes, np.int64),
            scores=np.ones(e, np.float32),
            mean=np.asarray(points, np.float32),
            point_cov=np.zeros((e, n, 2, 2), np.float32),
            lowrank=np.zeros((e, n, 2, 0), np.float32),
        )


__all__ = ["MapEstimate"]
