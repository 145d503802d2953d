"""What the uncertainty head reads from the sensor, per point (``model.uncertainty_inputs =
"sensor"``): the point's range, the raster's visibility and cue (return strength) around it,
the sensor's own visibility flag of the point and the query's class probabilities.

All of it is stop-gradient: the trunk is trained by the point and class losses as before, and
the head learns how the covariance follows range, class, visibility and the conditions.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from simbench.perception.raster import CUE_CHANNEL, VISIBILITY_CHANNEL

POOL = 7
"""Pixels of the max-pool over the raster's evidence: a predicted point reads its line's
visibility and cue within ±3 pixels (±0.9 m at 0.3 m), so a mean a little off the observed
line still reads it."""


def num_sensor_features(num_classes: int) -> int:
    """F = 4 + C per point."""
    return 4 + num_classes


def evidence_maps(raster: torch.Tensor) -> torch.Tensor:
    """(B, 2, H, W) from a raster (B, C, H, W): the visibility mask and the cue channel (zeros
    for a 5-channel raster), each max-pooled over `POOL` pixels."""
    vis = raster[:, VISIBILITY_CHANNEL : VISIBILITY_CHANNEL + 1]
    if raster.shape[1] > CUE_CHANNEL:
        cue = raster[:, CUE_CHANNEL : CUE_CHANNEL + 1]
    else:
        cue = torch.zeros_like(vis)
    return F.max_pool2d(torch.cat([vis, cue], dim=1), POOL, stride=1, padding=POOL // 2)


def seen_flags(
    visible: torch.Tensor | None, b: int, q: int, n: int, like: torch.Tensor
) -> torch.Tensor:
    """(B, Q, N) in `like`'s dtype: the sensor's visibility flag of each proposal slot's
    points from `visible` (B, M, N) bool (padding already False), 0 for the learned query
    slots and without proposals (None)."""
    seen = like.new_zeros(b, q, n)
    if visible is not None and visible.shape[1]:
        m = min(visible.shape[1], q)
        seen[:, :m] = visible[:, :m].to(like.dtype)
    return seen


def sensor_features(
    points_norm: torch.Tensor,
    range_norm: torch.Tensor,
    logits: torch.Tensor,
    evidence: torch.Tensor,
    seen: torch.Tensor,
) -> torch.Tensor:
    """Per-point features (B, Q, N, 4 + C), detached: [range, visibility mask, cue, the
    sensor's visibility flag, class probabilities (C)].

    points_norm: (B, Q, N, 2) predicted points normalised over the BEV (x, y in [0, 1]);
    range_norm: (B, Q, N, 1) their range from the ego over the BEV radius; logits: (B, Q, C);
    evidence: (B, 2, H, W) from `evidence_maps`, read by bilinear interpolation; seen:
    (B, Q, N) from `seen_flags`.
    """
    b, q, n, _ = points_norm.shape
    # grid_sample wants (col, row) in [-1, 1]; row 0 is x = x_max, column 0 is y = y_max.
    grid = (1 - 2 * points_norm).flip(-1).reshape(b, q * n, 1, 2)
    read = F.grid_sample(evidence, grid, mode="bilinear", align_corners=False)
    read = read.reshape(b, 2, q, n).permute(0, 2, 3, 1)  # (B, Q, N, 2)
    probs = logits.sigmoid()[:, :, None].expand(b, q, n, -1)
    feats = [range_norm, read[..., :1], read[..., 1:], seen[..., None], probs]
    return torch.cat(feats, dim=-1).detach()


__all__ = ["POOL", "evidence_maps", "num_sensor_features", "seen_flags", "sensor_features"]
