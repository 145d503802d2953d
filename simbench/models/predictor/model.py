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
about a thousand map points, so dense tensors are small. Two exact rewrites keep the dense
form cheap on a CPU (the unfactored forms cost O(A²·T·D²) and O(A·E·N·P·D_e)):
- attention over many keys (`_FeatureAttention`): keys and values are linear in the key
  features f, so the query is projected into feature space and the weighted feature sum is
  projected once per query — O(K·H·D) per query instead of O(K·D²);
- the map point embedding is linear in the agent-frame features, which are polynomials of
  degree ≤ 2 in (cos θ, sin θ) of the agent's heading θ: the embedding of every point for
  every agent is one batched matrix product of at most six heading terms per agent with as
  many agent-independent point embeddings, and the agent's translation is added after the
  max over points, with which it commutes.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from simbench.models.predictor.config import PredictorConfig
from simbench.models.predictor.gate import PrecisionGate, anchor_weight
from simbench.models.predictor.inputs import PredictorInput
from simbench.models.predictor.segments import SegmentMapEncoder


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
        c = torch.cos(self.heading)[:, :, None, None]
        s = torch.sin(self.heading)[:, :, None, None]
        x, y = self.loc[..., 0], self.loc[..., 1]
        out = torch.stack([c * x - s * y, s * x + c * y], -1)
        return out + self.origin[:, :, None, None]


def _mlp(inp: int, out: int, hidden: int | None = None) -> nn.Sequential:
    hidden = hidden or out
    return nn.Sequential(
        nn.Linear(inp, hidden), nn.LayerNorm(hidden), nn.ReLU(), nn.Linear(hidden, out)
    )


def _feed_forward(dim: int, dropout: float) -> nn.Sequential:
    return nn.Sequential(
        nn.LayerNorm(dim),
        nn.Linear(dim, 4 * dim),
        nn.ReLU(),
        nn.Dropout(dropout),
        nn.Linear(4 * dim, dim),
    )


class _FeatureAttention(nn.Module):
    """Pre-norm multi-head attention of one query per row over K key features, plus an MLP.

    Keys and values are k = W_k f + b_k and v = W_v f + b_v of the key features f (width
    `key_dim`). They are never formed: the score of head h is (W_k,hᵀ q_h)·f (the key bias
    only shifts a row's scores, which softmax ignores) and its output W_v,h (Σ_j a_j f_j) +
    b_v,h (the weights sum to one) — standard attention at O(K·H·key_dim) per query instead
    of O(K·D·key_dim).
    """

    def __init__(self, dim: int, heads: int, dropout: float, key_dim: int | None = None) -> None:
        super().__init__()
        self.heads = heads
        key_dim = key_dim or dim
        self.norm_q = nn.LayerNorm(dim)
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(key_dim, dim, bias=False)
        self.v = nn.Linear(key_dim, dim)
        self.out = nn.Linear(dim, dim)
        self.ff = _feed_forward(dim, dropout)
        self.drop = nn.Dropout(dropout)

    def forward(
        self,
        query: torch.Tensor,
        feats: torch.Tensor,
        mask: torch.Tensor,
        bias: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """query (..., D), feats (..., K, key_dim), mask (..., K) bool with at least one True
        per row, bias (..., K) float or None, added to every head's logits -> (..., D)."""
        *lead, d = query.shape
        h, c = self.heads, d // self.heads
        kd = feats.shape[-1]
        n = query.numel() // d
        q = self.q(self.norm_q(query)).reshape(n, h, c) * c**-0.5
        # Per head: q_h W_k,h, a (n, H, key_dim) batch of products over the head's channels.
        qf = torch.bmm(q.transpose(0, 1), self.k.weight.reshape(h, c, kd)).transpose(0, 1)
        f = feats.reshape(n, -1, kd)
        scores = torch.bmm(qf, f.transpose(1, 2))  # (n, H, K)
        if bias is not None:
            scores = scores + bias.reshape(n, 1, -1)
        scores = scores.masked_fill(~mask.reshape(n, 1, -1), float("-inf"))
        pooled = torch.bmm(scores.softmax(-1), f)  # (n, H, key_dim)
        wv = self.v.weight.reshape(h, c, kd).transpose(1, 2)
        att = torch.bmm(pooled.transpose(0, 1), wv).transpose(0, 1).reshape(n, d) + self.v.bias
        x = query + self.drop(self.out(att).reshape(*lead, d))
        return x + self.drop(self.ff(x))


class _TemporalLayer(nn.Module):
    """Pre-norm transformer encoder layer over the steps of each agent's history."""

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.norm = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.ff = _feed_forward(dim, dropout)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, key_bias: torch.Tensor, first_only: bool) -> torch.Tensor:
        """x (S, T, D), key_bias (S, 1, T) float, 0 or −inf per key -> (S, T, D), or (S, 1, D)
        for the first token only (in the last layer only the CLS token's output is used)."""
        s, _, d = x.shape
        h, c = self.heads, d // self.heads
        y = self.norm(x)
        w, b = self.qkv.weight, self.qkv.bias
        if first_only:
            x = x[:, :1]
            q = F.linear(y[:, :1], w[:d], b[:d])
            k, v = F.linear(y, w[d:], b[d:]).chunk(2, -1)
        else:
            q, k, v = F.linear(y, w, b).chunk(3, -1)
        # Explicit attention: on CPU it beats the fused kernel at these tiny head sizes.
        q, k, v = (z.reshape(s, -1, h, c).transpose(1, 2).reshape(s * h, -1, c) for z in (q, k, v))
        bias = key_bias.repeat_interleave(h, 0)  # (S·H, 1, T)
        att = torch.baddbmm(bias, q, k.transpose(1, 2), alpha=c**-0.5).softmax(-1)
        att = torch.bmm(F.dropout(att, self.dropout, self.training), v)
        att = att.reshape(s, h, -1, c).transpose(1, 2).reshape(s, -1, d)
        x = x + self.drop(self.out(att))
        return x + self.drop(self.ff(x))


class _MaxOfMixture(torch.autograd.Function):
    """out[b, a, x] = max_n Σ_m coef[b, a, m] · basis[b, m, n, x], with a lean backward.

    Autograd's max backward rebuilds the arg-max mask and the tie counts from the saved
    (B, A, N, X) product in several passes of boolean and integer tensors, which are slow on a
    CPU; here the forward overwrites the product with its 0/1 arg-max mask in place and keeps
    that, and the backward is one product and two batched matrix products. Ties share the
    gradient equally, as in `torch.amax`.
    """

    @staticmethod
    def forward(ctx, coef: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
        b, m, n, x = basis.shape
        y = torch.bmm(coef, basis.reshape(b, m, n * x)).reshape(b, -1, n, x)
        out = y.amax(2)
        if ctx.needs_input_grad[0] or ctx.needs_input_grad[1]:
            ctx.save_for_backward(coef, basis, y.eq_(out[:, :, None]))
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        coef, basis, mask = ctx.saved_tensors
        b, m, n, x = basis.shape
        share = grad / mask.sum(2)  # (B, A, X): ties split the gradient
        grad_y = (mask * share[:, :, None]).reshape(b, -1, n * x)
        grad_coef = torch.bmm(grad_y, basis.reshape(b, m, n * x).transpose(1, 2))
        grad_basis = torch.bmm(coef.transpose(1, 2), grad_y).reshape(b, m, n, x)
        return grad_coef, grad_basis


def _selection(cfg: PredictorConfig) -> tuple[list[str], torch.Tensor]:
    """The heading terms and the constant matrices S (M, P, Q) such that an agent with heading θ
    at the origin sees the point features Σ_m term_m(θ) · S_m r.

    r (Q = 6 + 2R) = [μx, μy, σ²x, σ²y, σxy, l_x (R), l_y (R), c] in the scene frame; the
    features (P = 5 + 2R, + 1 with concatenated confidence) are [μx, μy, σ²x, σ²y, σxy, l_x,
    l_y] rotated into the agent frame: the means and factor rows are linear in (cos θ, sin θ),
    the covariance entries linear in (cos² θ, sin² θ, cos θ sin θ).
    """
    r = cfg.map_rank
    q_cols = 6 + 2 * r
    p_cols = cfg.point_feature_dim + (cfg.confidence == "concat")
    mx, my, sxx, syy, sxy = range(5)
    lx, ly = slice(5, 5 + r), slice(5 + r, 5 + 2 * r)
    eye = torch.eye(r)
    terms: dict[str, torch.Tensor] = {}

    def term(name: str) -> torch.Tensor:
        return terms.setdefault(name, torch.zeros(p_cols, q_cols))

    c, s = term("c"), term("s")
    c[0, mx], c[1, my], s[0, my], s[1, mx] = 1.0, 1.0, 1.0, -1.0
    if cfg.map_uncertainty != "none":
        cc, ss, cs = term("cc"), term("ss"), term("cs")
        cc[2, sxx], cc[3, syy], ss[2, syy], ss[3, sxx] = 1.0, 1.0, 1.0, 1.0
        cs[2, sxy], cs[3, sxy] = 2.0, -2.0
        if cfg.map_uncertainty != "diag":
            cc[4, sxy], ss[4, sxy], cs[4, syy], cs[4, sxx] = 1.0, -1.0, 1.0, -1.0
    if cfg.map_uncertainty == "lowrank" and r:
        c[lx, lx], c[ly, ly], s[lx, ly], s[ly, lx] = eye, eye, eye, -eye
    if cfg.confidence == "concat":
        term("1")[-1, -1] = 1.0
    names = list(terms)
    return names, torch.stack([terms[k] for k in names])


class MapPointEncoder(nn.Module):
    """Embeds map elements with their uncertainty, in every agent's frame, with confidence FiLM.

    Each point's features (5 + 2R, rotated into the agent frame) get the paper's linear
    D_e embedding; an element's embedding is the max over its points (PointNet-style), then
    FiLM by the element confidence (or the confidence is concatenated to the point features),
    plus a class embedding, and an MLP to D. See the module docstring for how the per-agent
    rotation is folded into one batched product.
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
        self.terms, selection = _selection(cfg)
        self.register_buffer("selection", selection, persistent=False)

    def forward(
        self, inp: PredictorInput, origin: torch.Tensor, heading: torch.Tensor
    ) -> torch.Tensor:
        """(B, A, E, D) element tokens for every agent; origin (B, A, 2), heading (B, A)."""
        cfg = self.cfg
        b, e, n = inp.map_mean.shape[:3]
        a = origin.shape[1]
        de, m, r = cfg.map_embed_dim, len(self.terms), cfg.map_rank
        lowrank = inp.map_lowrank[..., :r]
        lowrank = F.pad(lowrank, (0, r - lowrank.shape[-1])).reshape(b, e, n, 2 * r)
        cov = inp.map_cov.reshape(b, e, n, 4)[..., [0, 3, 1]]  # σ²x, σ²y, σxy
        score = inp.map_score[:, :, None, None].expand(b, e, n, 1)
        raw = torch.cat([inp.map_mean, cov, lowrank, score], -1)
        raw = raw.transpose(1, 2).contiguous()  # (B, N, E, Q)
        w = self.point.weight
        # Point-major (N, E) layout: the max over points then reduces over an outer dimension.
        basis = F.linear(raw, torch.einsum("dp,mpq->mdq", w, self.selection).reshape(m * de, -1))
        basis = basis.reshape(b, n * e, m, de).transpose(1, 2).reshape(b, m, n, e * de)
        cos, sin = torch.cos(heading), torch.sin(heading)
        values = {"1": torch.ones_like(cos), "c": cos, "s": sin}
        values.update(cc=cos * cos, ss=sin * sin, cs=cos * sin)
        coef = torch.stack([values[k] for k in self.terms], -1)  # (B, A, M)
        emb = _MaxOfMixture.apply(coef, basis).reshape(b, a, e, de)
        # The bias and the agent's translation shift every point of an element equally, so
        # they are added after the max over points.
        ox, oy = origin[..., 0], origin[..., 1]
        along, across = cos * ox + sin * oy, cos * oy - sin * ox  # the origin in its own frame
        shift = along[..., None] * w[:, 0] + across[..., None] * w[:, 1]
        emb = emb + (self.point.bias - shift)[:, :, None]
        score = inp.map_score[:, None, :, None]  # (B, 1, E, 1): shared by all agents
        if cfg.confidence == "film":
            emb = F.relu(self.gamma(score)) * emb + self.beta(score)
        emb = emb + self.class_embed(inp.map_class.clamp(0, 3))[:, None]
        return self.proj(emb)


def _drop_maps(inp: PredictorInput, p: float) -> PredictorInput:
    """`inp` with each scene's map (elements and anchors) removed with probability p, drawn
    from torch's global generator (as dropout's masks are)."""
    keep = torch.rand(inp.map_mask.shape[0], device=inp.map_mask.device) >= p
    anchors = inp.lane_anchor_valid
    return dataclasses.replace(
        inp,
        map_mask=inp.map_mask & keep[:, None],
        lane_anchor_valid=None if anchors is None else anchors & keep[:, None],
    )


class HiVTPredictor(nn.Module):
    """HiVT-style predictor; see the module docstring."""

    def __init__(self, cfg: PredictorConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.embed_dim
        self.center = _mlp(2, d)  # own displacement per step
        # Key features of neighbour j at a step: its relative position and displacement in the
        # frame of agent i. One narrow layer of 4 inputs: there are A²·T of them.
        self.neighbor = nn.Sequential(nn.Linear(4, d // 2), nn.ReLU(inplace=True))
        self.aa = _FeatureAttention(d, cfg.num_heads, cfg.dropout, key_dim=d // 2)
        self.time_pos = nn.Parameter(torch.zeros(cfg.history_steps + 1, d))
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.temporal = nn.ModuleList(
            _TemporalLayer(d, cfg.num_heads, cfg.dropout) for _ in range(cfg.temporal_layers)
        )
        self.temporal_norm = nn.LayerNorm(d)
        pooled = cfg.map_encoder == "pooled"
        self.map_encoder = MapPointEncoder(cfg) if pooled else SegmentMapEncoder(cfg)
        self.null_map = nn.Parameter(torch.zeros(d))
        gated = cfg.map_gate != "none"
        self.gate = PrecisionGate(tail=cfg.map_gate == "precision-tail") if gated else None
        self.al = _FeatureAttention(d, cfg.num_heads, cfg.dropout)
        self.edge = _mlp(4, d)
        self.node_norm = nn.ModuleList(nn.LayerNorm(d) for _ in range(cfg.global_layers))
        self.global_layers = nn.ModuleList(
            _FeatureAttention(d, cfg.num_heads, cfg.dropout) for _ in range(cfg.global_layers)
        )
        k, f = cfg.num_modes, cfg.future_steps
        self.mode_embed = nn.Parameter(torch.randn(k, d) * 0.02)
        self.loc_head = _mlp(2 * d, f * 2, 2 * d)
        self.scale_head = _mlp(2 * d, f * 2, 2 * d)
        self.logit_head = _mlp(2 * d, 1, d)
        if cfg.lane_anchor:
            self.anchor_embed = _mlp(2 * f + 1, d)
            self.anchor_gate = _mlp(2 * d, 1, d)

    def forward(self, inp: PredictorInput) -> Forecast:
        cfg = self.cfg
        if self.training and cfg.map_dropout > 0:
            inp = _drop_maps(inp, cfg.map_dropout)
        hist = inp.history[:, :, -(cfg.history_steps + 1) :]
        valid = inp.history_valid[:, :, -(cfg.history_steps + 1) :]
        b, a, t, _ = hist.shape
        origin = hist[:, :, -1]
        cos, sin = torch.cos(inp.heading), torch.sin(inp.heading)

        def local(v: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
            """Scene-frame vectors (..., 2) into a frame of heading (cos c, sin s)."""
            return torch.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1)

        # Displacements, zero where either end is invalid (HiVT's padding convention).
        step_ok = valid[:, :, 1:] & valid[:, :, :-1]
        disp = F.pad((hist[:, :, 1:] - hist[:, :, :-1]) * step_ok[..., None], (0, 0, 1, 0))
        ci, si = cos[:, :, None], sin[:, :, None]  # (B, A, 1)
        center = self.center(local(disp, ci, si))  # (B, A, T, D)

        # Agent-agent attention per step, in agent i's frame, laid out (B, A_i, T, A_j, .).
        pos_t, disp_t = hist.transpose(1, 2)[:, None], disp.transpose(1, 2)[:, None]
        rel = pos_t - hist[:, :, :, None]  # p_j - p_i at each step: (B, A_i, T, A_j, 2)
        cij, sij = ci[..., None], si[..., None]  # (B, A_i, 1, 1)
        nbr = self.neighbor(torch.cat([local(rel, cij, sij), local(disp_t, cij, sij)], -1))
        close = (rel * rel).sum(-1) < cfg.local_radius**2
        pair_ok = valid[:, :, :, None] & valid.transpose(1, 2)[:, None] & close
        pair_ok = pair_ok & inp.agent_mask[:, None, None, :]
        # The self pair is always visible so that no attention row is empty.
        eye = torch.eye(a, dtype=torch.bool, device=hist.device)[None, :, None, :]
        x = self.aa(center, nbr, pair_ok | eye)  # (B, A, T, D)

        # Temporal transformer over steps, with a CLS token; only its output is kept.
        x = (x + self.time_pos[-t:]).reshape(b * a, t, -1)
        x = torch.cat([self.cls_token.expand(b * a, 1, -1), x], 1)
        key_ok = torch.cat([valid.new_ones(b * a, 1), valid.reshape(b * a, t)], 1)
        key_bias = torch.zeros(key_ok.shape, dtype=x.dtype, device=x.device)
        key_bias = key_bias.masked_fill(~key_ok, float("-inf"))[:, None]
        for i, layer in enumerate(self.temporal):
            x = layer(x, key_bias, first_only=i == len(self.temporal) - 1)
        h = self.temporal_norm(x[:, 0]).reshape(b, a, -1)

        # Agent-map attention over elements with a point within the local radius.
        off = inp.map_mean[:, None] - origin[:, :, None, None]  # (B, A, E, N, 2)
        near = (off * off).sum(-1).amin(-1) < cfg.local_radius**2
        map_ok = near & inp.map_mask[:, None]
        if cfg.map_encoder == "pooled":
            tokens = self.map_encoder(inp, origin, inp.heading)  # (B, A, E, D)
        else:  # only the pairs attended to are embedded
            tokens = self.map_encoder(inp, origin, inp.heading, map_ok & inp.agent_mask[..., None])
        tokens = torch.cat([self.null_map.expand(b, a, 1, -1), tokens], 2)
        map_ok = torch.cat([map_ok.new_ones(b, a, 1), map_ok], -1)
        log_gate = bias = None
        if self.gate is not None:  # the no-map token keeps logit bias 0
            log_gate = self.gate(inp.map_mean, inp.map_cov, inp.map_class)  # (B, E)
            bias = F.pad(log_gate, (1, 0))[:, None].expand(b, a, -1)
        h = self.al(h, tokens, map_ok, bias)

        # Global interaction with relative-pose edges (position and heading of j in i's frame).
        rel_now = local(origin[:, None] - origin[:, :, None], cij[:, :, 0], sij[:, :, 0])
        dtheta = inp.heading[:, None] - inp.heading[:, :, None]
        edges = self.edge(torch.cat([rel_now, torch.stack([dtheta.cos(), dtheta.sin()], -1)], -1))
        g_ok = inp.agent_mask[:, None] & inp.agent_mask[:, :, None]
        g_ok = g_ok | torch.eye(a, dtype=torch.bool, device=h.device)[None]
        for norm, layer in zip(self.node_norm, self.global_layers):
            h = layer(h, norm(h)[:, None] + edges, g_ok)

        if not cfg.lane_anchor:
            loc, scale, logits = self._decode(h, None, None)
            return Forecast(loc, scale.cumsum(-2), logits, origin, inp.heading)
        # the lane-following path in each agent's frame (zeros without one)
        f = cfg.future_steps
        anchor, ok = h.new_zeros(b, a, f, 2), h.new_zeros(b, a)
        if inp.lane_anchor is not None and inp.lane_anchor_valid is not None:
            ok = inp.lane_anchor_valid.to(h.dtype)
            rel = inp.lane_anchor[:, :, :f] - origin[:, :, None]
            anchor = local(rel, ci, si) * ok[..., None, None]
        if log_gate is None:
            loc, scale, logits = self._decode(h, anchor, ok)
            return Forecast(loc, scale.cumsum(-2), logits, origin, inp.heading)
        # Gated: the forecast is the mixture, with weights w and 1 − w (w the mean gate of the
        # anchor's lines), of the forecasts with and without the anchor, reduced to its K most
        # probable modes (in mode order): w = 1 gives the anchored forecast, w = 0 exactly the
        # anchor-less one, and in between the modes of both, never a half-followed anchor.
        w = ok * anchor_weight(log_gate, inp.lane_anchor_elements)
        with_anchor = self._decode(h, anchor, ok)
        without = self._decode(h, torch.zeros_like(anchor), torch.zeros_like(ok))
        inf = torch.tensor(float("-inf"), dtype=h.dtype, device=h.device)
        log_w = torch.where(w > 0, torch.log(w.clamp_min(1e-30)), inf)[..., None]
        log_not = torch.where(w < 1, torch.log((1 - w).clamp_min(1e-30)), inf)[..., None]
        mixed = torch.cat([with_anchor[2] + log_w, without[2] + log_not], -1)  # (B, A, 2K)
        keep = mixed.topk(cfg.num_modes, -1).indices.sort(-1).values  # (B, A, K)
        logits = mixed.gather(-1, keep)
        pick = keep[..., None, None].expand(-1, -1, -1, f, 2)
        loc = torch.cat([with_anchor[0], without[0]], 2).gather(2, pick)
        scale = torch.cat([with_anchor[1], without[1]], 2).gather(2, pick)
        return Forecast(loc, scale.cumsum(-2), logits, origin, inp.heading)

    def _decode(
        self, h: torch.Tensor, anchor: torch.Tensor | None, ok: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """K-mode mode means (B, A, K, F, 2), per-step scales before their cumulative sum and
        logits (B, A, K) from agent tokens h (B, A, D) and, with the lane anchor, the anchor
        (B, A, F, 2) in each agent's frame (zero without one) and its weight ok (B, A)."""
        cfg = self.cfg
        b, a = h.shape[:2]
        if anchor is not None and ok is not None:
            emb = torch.cat([anchor.reshape(b, a, -1) * 0.1, ok[..., None]], -1)
            h = h + self.anchor_embed(emb)
        k = cfg.num_modes
        z = torch.cat([h[:, :, None].expand(b, a, k, -1), self.mode_embed.expand(b, a, k, -1)], -1)
        loc = self.loc_head(z).reshape(b, a, k, cfg.future_steps, 2).cumsum(-2)
        if anchor is not None:  # each mode follows the anchor as much as its gate says
            loc = loc + torch.sigmoid(self.anchor_gate(z))[..., None] * anchor[:, :, None]
        scale = F.softplus(self.scale_head(z)).reshape(b, a, k, cfg.future_steps, 2) + 1e-3
        return loc, scale, self.logit_head(z)[..., 0]
