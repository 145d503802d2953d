"""HiVT-style map encoder: lane-segment vectors per point, an MLP before the max over points.

The pooled encoder (`model.MapPointEncoder`) embeds each point with one linear layer and
takes the max over an element's points, which keeps neither the order of the points nor,
therefore, the direction of travel. Here each point of each element is described in the
frame of every agent by

    [x, y, dx, dy, i / (N − 1), |(x, y)| / r, u_1 … u_6]

— its position, the vector to the next point (HiVT's lane vector; the last point repeats the
previous one), its index along the element, its distance scaled by the local radius r, and,
with `map_uncertainty = "invariant"`, the six rotation- and gauge-invariant covariance
features of `map_features` (scalars, so they need no rotation; "correlations": the four of
them that do not change when Σ is scaled) — and goes through a
two-layer MLP before the max over points. The element embedding then gets the confidence
(FiLM or concatenated) and a class embedding like the pooled encoder's.

The per-agent features are formed explicitly: (B, A, E, N, P) is small for the tens of
agents and about a hundred elements of a keyframe.

With `map_samples = K > 0` the encoder reads the uncertainty through draws instead of (or
besides) features: each element is drawn K times from N(μ, Σ) (`draw_offsets`: its low-rank
factor and the per-point residual of its marginals), every draw goes through the same point
MLP and max over points, and the K embeddings are averaged. A draw is a map hypothesis, so
it is shared by all agents. The law of the draws depends on Σ only, not on the gauge of the
factor; in training they come from torch's global generator (like dropout: seeded and
checkpointed by the training loop), in evaluation from a generator seeded with
`EVAL_DRAW_SEED` at every call, so inference is deterministic and Σ·s moves every draw by
exactly √s times its offset (common random numbers).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from simbench.models.predictor.config import PredictorConfig
from simbench.models.predictor.gate import tangent_frames
from simbench.models.predictor.inputs import PredictorInput
from simbench.models.predictor.map_features import INVARIANT_DIM

GEOMETRY_DIM = 6
SCALE_COLUMNS = 2  # s_t, s_n lead `map_features.INVARIANT_NAMES`; the rest are scale-free
EVAL_DRAW_SEED = 0


def _sqrt_psd_2x2(m: torch.Tensor) -> torch.Tensor:
    """The symmetric square root of 2 × 2 matrices m (..., 2, 2), clipped to the PSD cone:
    √M = (M + s·I) / t with s = √det M, t = √(tr M + 2s)."""
    m = 0.5 * (m + m.transpose(-1, -2))
    det = (m[..., 0, 0] * m[..., 1, 1] - m[..., 0, 1] * m[..., 1, 0]).clamp_min(0.0)
    s = det.sqrt()
    tr = (m[..., 0, 0] + m[..., 1, 1]).clamp_min(0.0)
    t = (tr + 2 * s).sqrt()
    eye = torch.eye(2, dtype=m.dtype, device=m.device)
    root = (m + s[..., None, None] * eye) / t.clamp_min(1e-12)[..., None, None]
    return torch.where((t > 1e-12)[..., None, None], root, torch.zeros_like(root))


def draw_offsets(
    inp: PredictorInput, k: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """(B, E, K, N, 2) metres: K draws of δ ~ N(0, L·Lᵀ + R) per element, L the low-rank rows
    `map_lowrank` (B, E, N, 2, R') and R the per-point 2 × 2 residual of the marginals,
    map_cov − (L·Lᵀ)ᵢᵢ (clipped to PSD; the residual's cross-point terms are left out, they
    are zero for D + L·Lᵀ heads). The residual is drawn in each point's tangent–normal frame
    and rotated back, so that for the same standard normals the draws of a rotated scene are
    the rotated draws. generator None: torch's global one."""
    low, cov = inp.map_lowrank, inp.map_cov
    b, e, n = cov.shape[:3]
    r = low.shape[-1]
    opts = {"dtype": cov.dtype, "device": cov.device, "generator": generator}
    out = torch.zeros(b, e, k, n, 2, dtype=cov.dtype, device=cov.device)
    if r:
        z = torch.randn(b, e, k, r, **opts)
        out = out + torch.einsum("benxr,bekr->beknx", low, z)
        cov = cov - torch.einsum("benxr,benyr->benxy", low, low)
    t, nrm = tangent_frames(inp.map_mean)
    frame = torch.stack([t, nrm], -1)  # (B, E, N, 2, 2), columns t and n
    local = frame.transpose(-1, -2) @ cov @ frame
    eps = torch.randn(b, e, k, n, 2, **opts)
    root = frame @ _sqrt_psd_2x2(local)
    return out + torch.einsum("benxy,bekny->beknx", root, eps)


def segment_feature_dim(cfg: PredictorConfig) -> int:
    """P, the width of one point's features for `cfg`."""
    extra = {"invariant": INVARIANT_DIM, "correlations": INVARIANT_DIM - SCALE_COLUMNS}
    extra = extra.get(cfg.map_uncertainty, 0)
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
        k = cfg.map_samples
        if k:  # every pair sees its element's K draws: (P, K, N, 2)
            gen = None
            if not self.training:
                gen = torch.Generator(device=mean.device).manual_seed(EVAL_DRAW_SEED)
            pts = pts[:, None] + draw_offsets(inp, k, gen)[bi, ei]
        lead = pts.shape[:-2]  # (P,) or (P, K)
        seg = pts[..., 1:, :] - pts[..., :-1, :] if n > 1 else torch.zeros_like(pts)
        seg = torch.cat([seg, seg[..., -1:, :]], -2) if n > 1 else seg
        c = torch.cos(heading[bi, ai]).reshape(-1, *[1] * len(lead))
        s = torch.sin(heading[bi, ai]).reshape(-1, *[1] * len(lead))  # (P, 1[, 1])

        def local(v: torch.Tensor) -> torch.Tensor:
            """(*lead, N, 2) scene-frame vectors in each pair's agent frame."""
            return torch.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1)

        rel = local(pts - origin[bi, ai].reshape(-1, *[1] * len(lead), 2))  # (*lead, N, 2)
        index = torch.linspace(0.0, 1.0, n, dtype=mean.dtype, device=mean.device)
        m = len(bi)
        parts = [
            rel,
            local(seg),
            index[:, None].expand(*lead, n, 1),
            rel.norm(dim=-1, keepdim=True) / cfg.local_radius,
        ]
        if cfg.reads_invariant:
            inv = inp.map_invariant
            inv = mean.new_zeros(m, n, INVARIANT_DIM) if inv is None else inv[bi, ei]
            if cfg.map_uncertainty == "correlations":
                inv = inv[..., SCALE_COLUMNS:]
            parts.append(inv[:, None].expand(*lead, n, -1) if k else inv)
        if cfg.confidence == "concat":
            score = inp.map_score[bi, ei].reshape(-1, *[1] * (len(lead) + 1))
            parts.append(score.expand(*lead, n, 1))
        de = cfg.map_embed_dim
        emb = mean.new_zeros(b, a, e, de)
        if m:
            pooled = self.point(torch.cat(parts, -1)).amax(-2)  # (*lead, D_e)
            emb = emb.index_put((bi, ai, ei), pooled.mean(1) if k else pooled)
        score = inp.map_score[:, None, :, None]
        if cfg.confidence == "film":
            emb = F.relu(self.gamma(score)) * emb + self.beta(score)
        emb = emb + self.class_embed(inp.map_class.clamp(0, 3))[:, None]
        return self.proj(emb)
