"""The predictor's input: agent histories and a (predicted) map with its uncertainty."""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch


@dataclass(frozen=True)
class PredictorInput:
    """A padded batch of scenes, every position in one scene frame (the ego frame).

    history: (B, A, H+1, 2) float, metres — positions, the last step is the current one.
    history_valid: (B, A, H+1) bool.
    heading: (B, A) float, radians, the current heading (defines each agent's local frame).
    agent_mask: (B, A) bool, real (non-padding) agents with a valid current state.
    map_mean: (B, E, N, 2) float, metres — element point means.
    map_cov: (B, E, N, 2, 2) float, m² — per-point 2 × 2 marginal covariances (zero for a
        deterministic or ground-truth map).
    map_lowrank: (B, E, N, 2, R) float, metres — per-point rows of the low-rank factor
        √κ·L (zero where a head has none).
    map_score: (B, E) float in [0, 1] — the element's confidence for its class.
    map_class: (B, E) int64 — class index (0..3).
    map_mask: (B, E) bool — real elements.
    map_invariant: (B, E, N, 6) float or None — the rotation- and gauge-invariant covariance
        features of `simbench.models.predictor.map_features` (None: all zero, a certain map).
    lane_anchor: (B, A, F, 2) float, metres, scene frame, or None — each agent's
        lane-following path at its speed (`anchors`); lane_anchor_valid: (B, A) bool;
        lane_anchor_elements: (B, A, L) int64 or None — the map element rows each anchor
        follows, −1 padded (read by a precision gate, `gate`; None: the anchor is not gated).
    """

    history: torch.Tensor
    history_valid: torch.Tensor
    heading: torch.Tensor
    agent_mask: torch.Tensor
    map_mean: torch.Tensor
    map_cov: torch.Tensor
    map_lowrank: torch.Tensor
    map_score: torch.Tensor
    map_class: torch.Tensor
    map_mask: torch.Tensor
    map_invariant: torch.Tensor | None = None
    lane_anchor: torch.Tensor | None = None
    lane_anchor_valid: torch.Tensor | None = None
    lane_anchor_elements: torch.Tensor | None = None

    def to(self, device: torch.device | str) -> PredictorInput:
        moved = {f.name: getattr(self, f.name) for f in fields(self)}
        return PredictorInput(**{k: v if v is None else v.to(device) for k, v in moved.items()})

    def transformed(self, rotation: float, translation: tuple[float, float]) -> PredictorInput:
        """The same scene rotated by `rotation` radians and then translated (for invariance
        tests and augmentation)."""
        c, s = torch.cos(torch.tensor(rotation)), torch.sin(torch.tensor(rotation))
        rot = torch.stack([torch.stack([c, -s]), torch.stack([s, c])]).to(self.history.dtype)
        t = torch.tensor(translation, dtype=self.history.dtype)
        return PredictorInput(
            history=self.history @ rot.T + t,
            history_valid=self.history_valid,
            heading=self.heading + rotation,
            agent_mask=self.agent_mask,
            map_mean=self.map_mean @ rot.T + t,
            map_cov=rot @ self.map_cov @ rot.T,
            map_lowrank=rot @ self.map_lowrank,
            map_score=self.map_score,
            map_class=self.map_class,
            map_mask=self.map_mask,
            map_invariant=self.map_invariant,  # invariant by construction
            lane_anchor=None if self.lane_anchor is None else self.lane_anchor @ rot.T + t,
            lane_anchor_valid=self.lane_anchor_valid,
            lane_anchor_elements=self.lane_anchor_elements,
        )
