"""HiVT-style trajectory predictor with explicit map-uncertainty encoding and FiLM.

Structure (Zhou et al., HiVT, CVPR 2022), with the map encoding of the LRPD paper:
- local encoder, per agent and in that agent's own frame (origin at its current position,
  x along its current heading), so forecasts are invariant to rotating and translating the
  scene: agent–agent attention at every history step, a temporal transformer over the steps,
  and agent–map attention over the predicted map elements with their uncertainty features
  e = [μx, μy, σ²x, σ²y, σxy, l_x (R), l_y (R)], rotated into the agent frame, embedded to
  D_e and modulated by the element's confidence c through FiLM: ReLU(γ(c))·e + β(c);
- global interactor: attention between agents with relative-pose edge features;
- decoder: a K-mode Laplace mixture of future positions in the agent frame.

Attention is dense with distance masks (no torch-geometric): scenes have tens of agents and
about a thousand map points, so dense tensors are small and fast on a CPU.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from simbench.models.predictor.config import PredictorConfig
from simbench.models.predictor.inputs import PredictorInput


@dataclass(frozen=True)
class Forecast:
    """K-mode forecasts in each agent's local frame.

    loc: (B, A, K, F, 2) metres — mode means of future positions.
    scale: (B, A, K, F, 2) metres — Laplace scales.
    logits: (B, A, K) — mode logits (probabilities by softmax).
    origin: (B, A, 2), heading: (B, A) — the local frames, to map back to the scene frame.
    """

    loc: torch.Tensor
    scale: torch.Tensor
    logits: torch.Tensor
    origin: torch.Tensor
    heading: torch.Tensor

    @property
    def probs(self) -> torch.Tensor:
        return self.logits.softmax(-1)

    def loc_scene(self) -> torch.Tensor:
        """Mode means in the scene frame: (B, A, K, F, 2)."""
        rot = _rotation(self.heading)  # (B, A, 2, 2), local -> scene
        return torch.einsum("baij,bakfj->bakfi", rot, self.loc) + self.origin[:, :, None, None]


def _rotation(theta: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def _mlp(inp: int, out: int, hidden: int | None = None) -> nn.Sequential:
    hidden = hidden or out
    return nn.Sequential(
        nn.Linear(inp, hidden), nn.LayerNorm(hidden), nn.ReLU(), nn.Linear(hidden, out)
    )


class _CrossAttention(nn.Module):
    """Pre-norm multi-head attention of one query per row over masked keys, plus an MLP."""

    def __init__(self, dim: int, heads: int, dropout: float, norm_keys: bool = True) -> None:
        super().__init__()
        self.heads = heads
        self.norm_q = nn.LayerNorm(dim)
        # Key normalisation is skipped where keys are many and already normalised upstream.
        self.norm_kv = nn.LayerNorm(dim) if norm_keys else nn.Identity()
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)
        self.ff = nn.Sequential(
            nn.LayerNorm(dim),
            nn.Linear(dim, 4 * dim),
            nn.ReLU(),
            nn.Dropout(dropout),
            nn.Linear(4 * dim, dim),
        )
        self.drop = nn.Dropout(dropout)

    def forward(self, query: torch.Tensor, keys: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """query (..., D), keys (..., K, D), mask (..., K) bool (at least one True per row)."""
        return self.attend(query, *self.kv(self.norm_kv(keys)).chunk(2, -1), mask)

    def attend(
        self, query: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        """Attention with precomputed keys/values k, v (..., K, D)."""
        *lead, d = query.shape
        h = self.heads
        q = self.q(self.norm_q(query)).reshape(*lead, h, d // h) * (d // h) ** -0.5
        k = k.reshape(*k.shape[:-1], h, d // h)
        v = v.reshape(*v.shape[:-1], h, d // h)
        # One query per row: plain einsums beat the fused kernel's per-row overhead on CPU.
        scores = torch.einsum("...hc,...khc->...kh", q, k)
        scores = scores.masked_fill(~mask[..., None], float("-inf"))
        att = torch.einsum("...kh,...khc->...hc", scores.softmax(-2), v)
        x = query + self.drop(self.out(att.reshape(*lead, d)))
        return x + self.drop(self.ff(x))


class MapPointEncoder(nn.Module):
    """Embeds map elements with their uncertainty, in an agent frame, with confidence FiLM.

    Each point's features (5 + 2R, rotated into the agent frame) get the paper's linear
    D_e embedding and FiLM by the element confidence; an element token is the max over its
    points (PointNet-style), plus a class embedding.
    """

    def __init__(self, cfg: PredictorConfig) -> None:
        super().__init__()
        self.cfg = cfg
        extra = 1 if cfg.confidence == "concat" else 0
        self.point = nn.Linear(cfg.point_feature_dim + extra, cfg.map_embed_dim)
        self.class_embed = nn.Embedding(4, cfg.map_embed_dim)
        if cfg.confidence == "film":
            self.gamma = nn.Linear(1, cfg.map_embed_dim)
            self.beta = nn.Linear(1, cfg.map_embed_dim)
        self.proj = _mlp(cfg.map_embed_dim, cfg.embed_dim)

    def features(
        self, inp: PredictorInput, origin: torch.Tensor, rot: torch.Tensor
    ) -> torch.Tensor:
        """Per agent and point: (B, A, E, N, 5 + 2R) in the agent's frame."""
        cfg = self.cfg
        rel = inp.map_mean[:, None] - origin[:, :, None, None]  # (B, A, E, N, 2)
        # Rotation into the agent frame, written out elementwise: tiny batched matmuls are slow.
        c = rot[:, :, None, None, 0, 0]  # cos θ, (B, A, 1, 1)
        s = rot[:, :, None, None, 1, 0]  # sin θ
        mu_x = c * rel[..., 0] + s * rel[..., 1]
        mu_y = -s * rel[..., 0] + c * rel[..., 1]
        feats = [mu_x[..., None], mu_y[..., None]]
        zeros = mu_x.new_zeros((*mu_x.shape, 1))
        if cfg.map_uncertainty == "none":
            feats += [zeros, zeros, zeros]
        else:
            sxx = inp.map_cov[:, None, ..., 0, 0]
            syy = inp.map_cov[:, None, ..., 1, 1]
            sxy = inp.map_cov[:, None, ..., 0, 1]
            lxx = c * c * sxx + 2 * c * s * sxy + s * s * syy
            lyy = s * s * sxx - 2 * c * s * sxy + c * c * syy
            lxy = (c * c - s * s) * sxy + c * s * (syy - sxx)
            xy = lxy[..., None] if cfg.map_uncertainty != "diag" else zeros
            feats += [lxx[..., None], lyy[..., None], xy]
        r = cfg.map_rank
        if r:
            lr = inp.map_lowrank[..., :r]
            if cfg.map_uncertainty == "lowrank" and lr.shape[-1] > 0:
                lr = F.pad(lr, (0, r - lr.shape[-1]))[:, None]  # (B, 1, E, N, 2, R)
                cr, sr = c[..., None], s[..., None]
                feats += [
                    cr * lr[..., 0, :] + sr * lr[..., 1, :],
                    -sr * lr[..., 0, :] + cr * lr[..., 1, :],
                ]
            else:
                feats.append(mu_x.new_zeros((*mu_x.shape, 2 * r)))
        return torch.cat(feats, -1)

    def forward(self, inp: PredictorInput, origin: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
        """(B, A, E, D) element tokens for every agent."""
        f = self.features(inp, origin, rot)
        score = inp.map_score[:, None, :, None, None]  # (B, 1, E, 1, 1): shared by all agents
        if self.cfg.confidence == "concat":
            f = torch.cat([f, score.expand(*f.shape[:-1], 1)], -1)
        emb = self.point(f).amax(-2)  # (B, A, E, D_e)
        if self.cfg.confidence == "film":
            # ReLU(γ) ≥ 0, so FiLM commutes with the max over points: apply it per element.
            score = score[..., 0, :]
            emb = F.relu(self.gamma(score)) * emb + self.beta(score)
        emb = emb + self.class_embed(inp.map_class.clamp(0, 3))[:, None]
        return self.proj(emb)


class HiVTPredictor(nn.Module):
    """HiVT-style predictor; see the module docstring."""

    def __init__(self, cfg: PredictorConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.embed_dim
        self.center = _mlp(2, d)  # own displacement per step
        # relative position + neighbour displacement; no LayerNorm: A²T tokens dominate the cost
        # (emits keys and values directly, saving a D x D layer on A²T tokens)
        self.neighbor = nn.Sequential(nn.Linear(4, d), nn.ReLU(), nn.Linear(d, 2 * d))
        self.aa = _CrossAttention(d, cfg.num_heads, cfg.dropout, norm_keys=False)
        self.time_pos = nn.Parameter(torch.zeros(cfg.history_steps + 1, d))
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        layer = nn.TransformerEncoderLayer(
            d, cfg.num_heads, 4 * d, cfg.dropout, batch_first=True, norm_first=True
        )
        self.temporal = nn.TransformerEncoder(
            layer, cfg.temporal_layers, enable_nested_tensor=False
        )
        self.map_encoder = MapPointEncoder(cfg)
        self.null_map = nn.Parameter(torch.zeros(d))
        self.al = _CrossAttention(d, cfg.num_heads, cfg.dropout)
        self.edge = _mlp(4, d)
        self.global_layers = nn.ModuleList(
            _CrossAttention(d, cfg.num_heads, cfg.dropout) for _ in range(cfg.global_layers)
        )
        k, f = cfg.num_modes, cfg.future_steps
        self.mode_embed = nn.Parameter(torch.randn(k, d) * 0.02)
        self.loc_head = _mlp(2 * d, f * 2, 2 * d)
        self.scale_head = _mlp(2 * d, f * 2, 2 * d)
        self.logit_head = _mlp(2 * d, 1, d)

    def forward(self, inp: PredictorInput) -> Forecast:
        cfg = self.cfg
        hist = inp.history[:, :, -(cfg.history_steps + 1) :]
        valid = inp.history_valid[:, :, -(cfg.history_steps + 1) :]
        b, a, t, _ = hist.shape
        origin = hist[:, :, -1]
        rot = _rotation(inp.heading)  # local -> scene
        rt = rot.transpose(-1, -2)

        # Displacements, zero where either end is invalid (HiVT's padding convention).
        disp = torch.zeros_like(hist)
        step_ok = valid[:, :, 1:] & valid[:, :, :-1]
        disp[:, :, 1:] = (hist[:, :, 1:] - hist[:, :, :-1]) * step_ok[..., None]
        disp_local = torch.einsum("baij,batj->bati", rt, disp)  # each agent's own frame

        # Agent-agent attention per step, in agent i's frame, laid out (B, A_i, T, A_j, .) on
        # the 2-channel inputs so that the D-channel embeddings are never transposed.
        pos_t = hist.transpose(1, 2)  # (B, T, A, 2)
        rel = pos_t[:, None] - hist[:, :, :, None]  # p_j - p_i at t: (B, A_i, T, A_j, 2)
        rel_local = torch.einsum("bxij,bxtyj->bxtyi", rt, rel)
        nbr_disp = torch.einsum("bxij,btyj->bxtyi", rt, disp.transpose(1, 2))
        k, v = self.neighbor(torch.cat([rel_local, nbr_disp], -1)).chunk(2, -1)
        close = rel.norm(dim=-1) < cfg.local_radius
        valid_t = valid.transpose(1, 2)  # (B, T, A)
        pair_ok = valid[:, :, :, None] & valid_t[:, None] & close
        pair_ok = pair_ok & inp.agent_mask[:, None, None, :]
        # The self pair is always visible so that no attention row is empty.
        eye = torch.eye(a, dtype=torch.bool, device=hist.device)[None, :, None, :]
        mask = pair_ok | eye
        center = self.center(disp_local)  # (B, A, T, D)
        x = self.aa.attend(center, k, v, mask)  # (B, A, T, D)

        # Temporal transformer over steps, with a CLS token.
        x = x + self.time_pos[-t:]
        x = x.reshape(b * a, t, -1)
        seq = torch.cat([self.cls_token.expand(b * a, 1, -1), x], 1)
        pad = ~valid.reshape(b * a, t)
        pad = torch.cat([torch.zeros_like(pad[:, :1]), pad], 1)
        h = self.temporal(seq, src_key_padding_mask=pad)[:, 0].reshape(b, a, -1)

        # Agent-map attention over points within the local radius.
        tokens = self.map_encoder(inp, origin, rot)  # (B, A, E, D)
        dist = (inp.map_mean[:, None] - origin[:, :, None, None]).norm(dim=-1)  # (B, A, E, N)
        map_ok = (dist.amin(-1) < cfg.local_radius) & inp.map_mask[:, None]
        tokens = torch.cat([self.null_map.expand(b, a, 1, -1), tokens], 2)
        map_ok = torch.cat([torch.ones_like(map_ok[..., :1]), map_ok], -1)
        h = self.al(h, tokens, map_ok)

        # Global interaction with relative-pose edges (position and heading of j in i's frame).
        rel_now = origin[:, None] - origin[:, :, None]  # (B, A_i, A_j, 2)
        rel_now = torch.einsum("bxij,bxyj->bxyi", rt, rel_now)
        dtheta = inp.heading[:, None] - inp.heading[:, :, None]
        edges = self.edge(
            torch.cat([rel_now, torch.cos(dtheta)[..., None], torch.sin(dtheta)[..., None]], -1)
        )
        g_ok = inp.agent_mask[:, None] & inp.agent_mask[:, :, None]
        g_ok = g_ok | torch.eye(a, dtype=torch.bool, device=h.device)[None]
        for layer in self.global_layers:
            h = layer(h, h[:, None] + edges, g_ok)

        # Multimodal decoder.
        k = cfg.num_modes
        z = torch.cat([h[:, :, None].expand(b, a, k, -1), self.mode_embed.expand(b, a, k, -1)], -1)
        loc = self.loc_head(z).reshape(b, a, k, cfg.future_steps, 2).cumsum(-2)
        scale = F.softplus(self.scale_head(z)).reshape(b, a, k, cfg.future_steps, 2) + 1e-3
        logits = self.logit_head(z)[..., 0]
        return Forecast(loc, scale.cumsum(-2), logits, origin, inp.heading)
