"""Precision gating: a map element's influence on the forecast falls to zero as its Σ grows.

For element e of class c with points i = 1..N, unit tangent t_i and normal n_i of its mean
polyline (central differences, one-sided at the ends, as `map_features.tangents`), the
tangent and normal variances of the point's 2 × 2 marginal C_i are v_t,i = t_iᵀ C_i t_i and
v_n,i = n_iᵀ C_i n_i (m²). They are functions of Σ alone (not of the gauge of a low-rank
factor) and do not change when the scene is rotated. The element's gate is

    u_e = mean_i (a_c · v_t,i + b_c · v_n,i),      log g_e = −u_e

with a_c, b_c > 0 (m⁻², per class, learned in log space): g_e = 1 exactly at Σ = 0, g_e does
not grow when any variance grows, and g_e → 0 as Σ → ∞, exponentially (a Gaussian likelihood
factor in the variance, g = exp(−v/τ²)): scaling Σ by s scales log g_e by s, so an element
that the gate dims at all at s = 1 is removed at s = 100. Training sets the scales, i.e. how
much a given variance is trusted. `tail = True` ("precision-tail", the first version) has
log g_e = −p · log(1 + u_e) with p > 0 learned too: heavy-tailed, so that a trained gate
(p ≈ 0.5) still keeps a tenth of an element's weight at Σ × 100 — not removed, and the
tens of elements of a keyframe then still outweigh the no-map token (see docs/prediction.md).

The predictor adds log g_e to element e's agent–map attention logit, the "no map" token's
staying 0, so its attention weight is ∝ g_e · exp(score_e): an element whose g_e → 0 is
removed, and with every g_e → 0 the attention returns the no-map token alone. The lane
anchor, through which the map reaches the forecast most directly, has the weight w = the mean
gate of the lines it follows (`anchor_weight`), and the forecast is the mixture, with weights w
and 1 − w, of the forecasts with and without the anchor, cut to its K most probable modes
(`model.HiVTPredictor`): a half-trusted anchor is never half followed, and w = 0 is exactly
the network without it. So as Σ → ∞ the network becomes its own no-map path — which map
dropout (`PredictorConfig.map_dropout`) trains.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

NUM_CLASSES = 4


def tangent_frames(mean: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(t, n): (..., N, 2) unit tangents and normals (t rotated by +90°) of polylines `mean`
    (..., N, 2); degenerate polylines (and N < 2) use the tangent (1, 0)."""
    if mean.shape[-2] < 2:
        t = torch.zeros_like(mean)
        t[..., 0] = 1.0
    else:
        d = torch.cat(
            [
                mean[..., 1:2, :] - mean[..., :1, :],
                mean[..., 2:, :] - mean[..., :-2, :],
                mean[..., -1:, :] - mean[..., -2:-1, :],
            ],
            -2,
        )
        norm = d.norm(dim=-1, keepdim=True)
        unit = torch.tensor([1.0, 0.0], dtype=d.dtype, device=d.device)
        t = torch.where(norm < 1e-9, unit, d / norm.clamp_min(1e-9))
    return t, torch.stack([-t[..., 1], t[..., 0]], -1)


def tangent_normal_variances(
    mean: torch.Tensor, cov: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(v_t, v_n): (..., N) m², the variances along each point's tangent and normal.

    mean: (..., N, 2) metres, the polylines; cov: (..., N, 2, 2) m², per-point marginals.
    """
    t, n = tangent_frames(mean)
    v_t = torch.einsum("...i,...ij,...j->...", t, cov, t)
    v_n = torch.einsum("...i,...ij,...j->...", n, cov, n)
    return v_t, v_n


# The gate's few parameters are stored divided by this, so that an optimiser step (of about
# the learning rate, with Adam) moves them this much faster than a weight: at lr 6e-4 a few
# hundred steps can change a scale by orders of magnitude, which training must be able to do.
PARAM_STEP = 20.0


class PrecisionGate(nn.Module):
    """log g_e of every map element (see the module docstring); tail: the heavy-tailed form."""

    def __init__(self, tail: bool = False) -> None:
        super().__init__()
        self.tail = tail
        # log a_c, log b_c in log m⁻² (/ PARAM_STEP): 0 is a scale of 1 m⁻² (a 1 m standard
        # deviation in both directions gives g = e⁻², a 0.3 m one g = 0.83).
        self.raw_scale = nn.Parameter(torch.zeros(NUM_CLASSES, 2))
        if tail:  # softplus⁻¹(1) / PARAM_STEP: p = 1 at initialisation
            self.raw_power = nn.Parameter(torch.tensor(math.log(math.e - 1.0) / PARAM_STEP))

    @property
    def log_scale(self) -> torch.Tensor:
        """(4, 2) log a_c, log b_c, log m⁻² (class; tangent, normal)."""
        return PARAM_STEP * self.raw_scale

    @property
    def power(self) -> torch.Tensor:
        """p of the heavy-tailed form."""
        return F.softplus(PARAM_STEP * self.raw_power)

    def forward(self, mean: torch.Tensor, cov: torch.Tensor, classes: torch.Tensor) -> torch.Tensor:
        """(B, E) log-gates ≤ 0 from mean (B, E, N, 2) metres, cov (B, E, N, 2, 2) m² and
        classes (B, E) int64."""
        v_t, v_n = tangent_normal_variances(mean, cov)
        scale = self.log_scale.exp()[classes.clamp(0, NUM_CLASSES - 1)]  # (B, E, 2)
        # variances cannot be negative; rounding in a marginal may make them slightly so
        u = scale[..., 0] * v_t.clamp_min(0).mean(-1) + scale[..., 1] * v_n.clamp_min(0).mean(-1)
        return -self.power * torch.log1p(u) if self.tail else -u


def anchor_weight(log_gate: torch.Tensor, lines: torch.Tensor | None) -> torch.Tensor | float:
    """(B, A) mean gate of the map elements each agent's lane anchor follows.

    log_gate: (B, E); lines: (B, A, L) int64 element rows, −1 padded (`anchors`), or None
    (not known: weight 1). An agent without any line gets 1 (its anchor is absent anyway).
    """
    if lines is None:
        return 1.0
    used = lines >= 0
    b = log_gate.shape[0]
    rows = torch.arange(b, device=lines.device)[:, None, None]
    gate = log_gate.exp()[rows, lines.clamp_min(0)] * used
    count = used.sum(-1)
    return torch.where(count > 0, gate.sum(-1) / count.clamp_min(1), torch.ones_like(gate[..., 0]))
