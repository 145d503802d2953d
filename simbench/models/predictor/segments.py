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
        self,
        inp: PredictorInput,
        origin: torch.Tensor,
        heading: torch.Tensor,
        pairs: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """origin (B, A, 2) metres, heading (B, A) radians -> (B, A, E, D).

        pairs: (B, A, E) bool, the (agent, element) pairs whose tokens are used (default all
        real ones); only those go through the point MLP — padding and far elements are most
        of a batch — and the others get the embedding of an empty element.
        """
        cfg = self.cfg
        mean = inp.map_mean  # (B, E, N, 2)
        b, e, n = mean.shape[:3]
        a = origin.shape[1]
        if pairs is None:
            pairs = inp.agent_mask[:, :, None] & inp.map_mask[:, None, :]
        bi, ai, ei = pairs.nonzero(as_tuple=True)
        pts = mean[bi, ei]  # (P, N, 2)
        seg = pts[:, 1:] - pts[:, :-1] if n > 1 else torch.zeros_like(pts)
        seg = torch.cat([seg, seg[:, -1:]], 1) if n > 1 else seg
        c = torch.cos(heading[bi, ai])[:, None]
        s = torch.sin(heading[bi, ai])[:, None]  # (P, 1)

        def local(v: torch.Tensor) -> torch.Tensor:
            """(P, N, 2) scene-frame vectors in each pair's agent frame."""
            return torch.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1)

        rel = local(pts - origin[bi, ai][:, None])  # (P, N, 2)
        index = torch.linspace(0.0, 1.0, n, dtype=mean.dtype, device=mean.device)
        m = len(bi)
        parts = [
            rel,
            local(seg),
            index[None, :, None].expand(m, n, 1),
            rel.norm(dim=-1, keepdim=True) / cfg.local_radius,
        ]
        if cfg.map_uncertainty == "invariant":
            inv = inp.map_invariant
            parts.append(mean.new_zeros(m, n, INVARIANT_DIM) if inv is None else inv[bi, ei])
        if cfg.confidence == "concat":
            parts.append(inp.map_score[bi, ei][:, None, None].expand(m, n, 1))
        de = cfg.map_embed_dim
        emb = mean.new_zeros(b, a, e, de)
        if m:
            emb = emb.index_put((bi, ai, ei), self.point(torch.cat(parts, -1)).amax(1))
        score = inp.map_score[:, None, :, None]
        if cfg.confidence == "film":
            emb = F.relu(self.gamma(score)) * emb + self.beta(score)
        emb = emb + self.class_embed(inp.map_class.clamp(0, 3))[:, None]
        return self.proj(emb)
