"""HiVT-style map encoder: lane-segment vectors per point, an MLP before the max over points.

The pooled encoder (`model.MapPointEncoder`) embeds each point with one linear layer and
takes the max over an element's points, which keeps neither the order of the points nor,
therefore, the direction of travel. Here each point of each element is described in the
frame of every agent by

    [x, y, dx, dy, i / (N − 1), |(x, y)| / r, u_1 … u_6]

— its position, the vector to the next point (HiVT's lane vector; the last point repeats the
previous one), its index along the element, its distance scaled by the local radius r, and,
with `map_uncertainty = "invariant"`, the six rotation- and gauge-invariant covariance
features of `map_features` (scalars, so they need no rotation) — and goes through a
two-layer MLP before the max over points. The element embedding then gets the confidence
(FiLM or concatenated) and a class embedding like the pooled encoder's.

The per-agent features are formed explicitly: (B, A, E, N, P) is small for the tens of
agents and about a hundred elements of a keyframe.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from simbench.models.predictor.config import PredictorConfig
from simbench.models.predictor.inputs import PredictorInput
from simbench.models.predictor.map_features import INVARIANT_DIM

GEOMETRY_DIM = 6


def segment_feature_dim(cfg: PredictorConfig) -> int:
    """P, the width of one point's features for `cfg`."""
    extra = INVARIANT_DIM if cfg.map_uncertainty == "invariant" else 0
    return GEOMETRY_DIM + extra + (cfg.confidence == "concat")


class SegmentMapEncoder(nn.Module):
    """(B, A, E, D) element tokens for every agent from lane-segment features; see the module
    docstring."""

    def __init__(self, cfg: PredictorConfig) -> None:
        super().__init__()
        self.cfg = cfg
        de = cfg.map_embed_dim
        self.point = nn.Sequential(
            nn.Linear(segment_feature_dim(cfg), de),
            nn.LayerNorm(de),
            nn.ReLU(),
            nn.Linear(de, de),
        )
        self.class_embed = nn.Embedding(4, de)
        if cfg.confidence == "film":
            self.gamma = nn.Linear(1, de)
            self.beta = nn.Linear(1, de)
        self.proj = nn.Sequential(
            nn.Linear(de, cfg.embed_dim),
            nn.LayerNorm(cfg.embed_dim),
            nn.ReLU(),
            nn.Linear(cfg.embed_dim, cfg.embed_dim),
        )

    def forward(
        self, inp: PredictorInput, origin: torch.Tensor, heading: torch.Tensor
    ) -> torch.Tensor:
        """origin (B, A, 2) metres, heading (B, A) radians -> (B, A, E, D)."""
        cfg = self.cfg
        mean = inp.map_mean  # (B, E, N, 2)
        b, e, n = mean.shape[:3]
        a = origin.shape[1]
        seg = mean[:, :, 1:] - mean[:, :, :-1] if n > 1 else torch.zeros_like(mean)
        seg = torch.cat([seg, seg[:, :, -1:]], 2) if n > 1 else seg  # (B, E, N, 2)
        c = torch.cos(heading)[:, :, None, None]
        s = torch.sin(heading)[:, :, None, None]  # (B, A, 1, 1)

        def local(v: torch.Tensor) -> torch.Tensor:
            """(B, E, N, 2) scene-frame vectors -> (B, A, E, N, 2) in every agent's frame."""
            vx, vy = v[:, None, ..., 0], v[:, None, ..., 1]
            return torch.stack([c * vx + s * vy, -s * vx + c * vy], -1)

        ch, sh = torch.cos(heading), torch.sin(heading)
        ox, oy = origin[..., 0], origin[..., 1]
        own = torch.stack([ch * ox + sh * oy, -sh * ox + ch * oy], -1)  # origin, own frame
        rel = local(mean) - own[:, :, None, None, :]  # (B, A, E, N, 2)
        index = torch.linspace(0.0, 1.0, n, dtype=mean.dtype, device=mean.device)
        parts = [
            rel,
            local(seg),
            index[None, None, None, :, None].expand(b, a, e, n, 1),
            rel.norm(dim=-1, keepdim=True) / cfg.local_radius,
        ]
        if cfg.map_uncertainty == "invariant":
            inv = inp.map_invariant
            if inv is None:
                inv = mean.new_zeros(b, e, n, INVARIANT_DIM)
            parts.append(inv[:, None].expand(b, a, e, n, INVARIANT_DIM))
        if cfg.confidence == "concat":
            parts.append(inp.map_score[:, None, :, None, None].expand(b, a, e, n, 1))
        emb = self.point(torch.cat(parts, -1)).amax(3)  # (B, A, E, De)
        score = inp.map_score[:, None, :, None]
        if cfg.confidence == "film":
            emb = F.relu(self.gamma(score)) * emb + self.beta(score)
        emb = emb + self.class_embed(inp.map_class.clamp(0, 3))[:, None]
        return self.proj(emb)
